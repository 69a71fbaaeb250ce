//! The same commands on two Vulkan drivers: the default device (lavapipe in CI) and a second
//! driver named by `ODGPU_SECOND_ICD`, the path of its ICD file (CI: SwiftShader's
//! vk_swiftshader_icd.json). Each runs with the kernels its adapter picks (`auto`), so the two
//! differ in family, subgroup width and tiles, and agree only to rounding.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use odgpu::data::prepare::prepare_sequence;
use odgpu::io::depth_files::read_npy;
use odgpu::synth::{generate, Domain, SynthConfig};
use odgpu::train::DataSpec;

use crate::common::*;

/// The second driver's ICD file; without one the cross-driver tests fail under CI=true and say
/// loudly that they did not run elsewhere.
fn second_icd() -> Option<PathBuf> {
    match std::env::var_os("ODGPU_SECOND_ICD") {
        Some(p) => {
            let p = PathBuf::from(p);
            assert!(p.is_file(), "ODGPU_SECOND_ICD={} is not a file", p.display());
            Some(p)
        }
        None => {
            let ci = std::env::var("CI").is_ok_and(|v| v == "true");
            assert!(!ci, "CI runs the cross-driver tests: set ODGPU_SECOND_ICD to a second Vulkan driver's ICD file");
            not_run(
                "the cross-driver test: no ODGPU_SECOND_ICD (a second Vulkan driver's ICD file, e.g. SwiftShader's)",
            );
            None
        }
    }
}

/// `odgpu args` on the default device (`icd` None) or on the driver of the ICD file `icd`, with
/// the kernels the adapter picks.
fn odgpu(icd: Option<&Path>, args: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_odgpu"));
    c.args(args).env_remove("ODGPU_KERNELS").env_remove("ODGPU_ADAPTER");
    if let Some(icd) = icd {
        c.env("VK_ICD_FILENAMES", icd);
    }
    let out = c.output().expect("run odgpu");
    assert!(
        out.status.success(),
        "odgpu {} on {}: {}",
        args.join(" "),
        icd.map_or("the default device".into(), |p| p.display().to_string()),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// One street (dense) and one orchard (sparse) sequence of three 128x96 frames, prepared on the
/// default device; the specs for `--data`.
fn tiny_data(root: &Path) -> Vec<DataSpec> {
    let data = root.join("data");
    let sc = SynthConfig {
        out: data.clone(),
        street_sequences: 1,
        orchard_sequences: 1,
        frames: 3,
        width: 128,
        height: 96,
        seed: 11,
        lidar_faults: odgpu::synth::lidar::LidarFaults::REAL,
    };
    let info = generate(&sc, &|_, _| {}).unwrap();
    with_gpu(|gpu| {
        info.sequences
            .iter()
            .map(|s| {
                let dense = (s.domain == Domain::Street).then_some((gpu, s.focal, s.baseline, 80.0));
                prepare_sequence(&data.join(&s.name), s.frames, dense).unwrap();
                let kind = if s.domain == Domain::Street { "dense" } else { "sparse" };
                DataSpec { path: data.join(&s.name), supervision: kind.into() }
            })
            .collect()
    })
}

fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_training_run_and_a_folder_inference_agree_on_a_second_driver() {
    let Some(icd) = second_icd() else { return };
    let root = std::env::temp_dir().join(format!("odgpu-drivers-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let specs = tiny_data(&root);
    let info = String::from_utf8_lossy(&odgpu(Some(&icd), &["info"]).stdout).to_string();
    eprintln!("second driver: {}", info.lines().find(|l| l.starts_with("chosen")).unwrap_or("?"));
    // One epoch of the default model (odgpu's embedded encoder, frozen, under a fresh head) at
    // the default synthetic run's rate: three optimiser steps of two samples, and a validation
    // before and after.
    let train = |icd: Option<&Path>, run: &Path| {
        let mut args: Vec<String> = ["train", "--out", run.to_str().unwrap(), "--crop", "84x112", "--epochs", "1"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        for s in &specs {
            let spec = format!("{}:{}", s.path.display(), s.supervision);
            args.extend(["--data".into(), spec.clone(), "--val".into(), spec]);
        }
        let rest = ["--batch", "2", "--micro-batch", "2", "--augment", "none", "--lr", "1e-3"];
        args.extend(rest.iter().map(|s| s.to_string()));
        odgpu(icd, &args.iter().map(String::as_str).collect::<Vec<_>>());
    };
    let (first, second) = (root.join("first"), root.join("second"));
    train(None, &first);
    train(Some(&icd), &second);
    // Losses and validation metrics to 1e-5 relative: the drivers differ in summation order
    // (subgroup widths, tiles), and three AdamW steps carry that into the weights. Measured on
    // lavapipe against SwiftShader: the loss equal, AbsRel within 6e-9 relative.
    let (a, b) = (metrics(&first), metrics(&second));
    for (la, lb) in a.iter().zip(&b) {
        let show = |l: &serde_json::Value| format!("loss {} abs_rel {} rmse {}", l["loss"], l["abs_rel"], l["rmse"]);
        eprintln!("step {}: default device {}; second driver {}", la["step"], show(la), show(lb));
    }
    assert_eq!(a.len(), b.len(), "validations");
    assert_eq!(a.len(), 2, "one validation before training and one after its epoch");
    for (la, lb) in a.iter().zip(&b) {
        for k in ["loss", "abs_rel", "rmse", "d1"] {
            let (x, y) = (la[k].as_f64(), lb[k].as_f64());
            match (x, y) {
                (Some(x), Some(y)) => {
                    assert!((x - y).abs() <= 1e-7 + 1e-5 * x.abs(), "{k} at step {}: {x} against {y}", la["step"])
                }
                (None, None) => {}
                _ => panic!("{k} at step {}: {x:?} against {y:?}", la["step"]),
            }
        }
    }
    // The first driver's trained model on both, over a folder of the street frames: depth to
    // 1e-4 m + 1e-5 relative (measured: within 4.3e-6 m).
    let model = first.join("checkpoint.safetensors");
    let frames = specs[0].path.join("image_02/data");
    let (out_a, out_b) = (root.join("depth_first"), root.join("depth_second"));
    for (icd, out) in [(None, &out_a), (Some(icd.as_path()), &out_b)] {
        let args = ["infer", "--model", model.to_str().unwrap(), "--input", frames.to_str().unwrap()];
        let args = [&args[..], &["--output", out.to_str().unwrap(), "--format", "npy", "--focal", "100"]].concat();
        odgpu(icd, &args);
    }
    let mut compared = 0;
    for entry in std::fs::read_dir(&out_a).unwrap() {
        let name = entry.unwrap().file_name();
        let (da, db) = (read_npy(&out_a.join(&name)).unwrap(), read_npy(&out_b.join(&name)).unwrap());
        assert_eq!((da.width, da.height), (db.width, db.height));
        let want: Vec<f64> = da.data.iter().map(|&v| v as f64).collect();
        let worst = da.data.iter().zip(&db.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        eprintln!("{name:?}: depth differs by up to {worst:e} m");
        assert_close(&format!("depth of {name:?} on the second driver"), &db.data, &want, 1e-4, 1e-5);
        compared += 1;
    }
    assert_eq!(compared, 3, "one depth map per frame");
    std::fs::remove_dir_all(&root).ok();
}
