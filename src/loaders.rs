//! Every file loader odgpu has, fed from bytes: what the fuzz targets (`fuzz/`) drive and what
//! the replay test (`kernels_tests/fuzz_corpora.rs`) runs over their corpora in CI. Each writes
//! the bytes to a scratch file and calls the reader a user's file reaches, so the code fuzzed is
//! the code that runs. A loader may refuse the bytes (an error naming the file and the problem);
//! it must never panic, hang or allocate without bound.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// The loaders by name (the fuzz targets' names and the corpus folders').
pub const LOADERS: [&str; 13] = [
    "image",
    "safetensors",
    "config_json",
    "depth_png",
    "depth_npy",
    "depth_pfm",
    "kitti_calib",
    "velodyne",
    "rig",
    "manifest",
    "run_config",
    "metrics",
    "tuning",
];

/// The two files of a KITTI calibration are fed as one input, split at the first line `----`.
pub const CALIB_SEPARATOR: &str = "\n----\n";

/// A scratch folder of this process and thread (the fuzzer runs one input at a time per thread).
fn scratch() -> Result<PathBuf> {
    let d = std::env::temp_dir().join(
        format!("odgpu-loaders-{}-{:?}", std::process::id(), std::thread::current().id()).replace(['(', ')'], ""),
    );
    std::fs::create_dir_all(&d).with_context(|| format!("cannot create {}", d.display()))?;
    Ok(d)
}

fn put(dir: &Path, name: &str, bytes: &[u8]) -> Result<PathBuf> {
    let p = dir.join(name);
    std::fs::write(&p, bytes).with_context(|| format!("cannot write {}", p.display()))?;
    Ok(p)
}

/// Runs loader `name` on `bytes`: Ok when the file loads, the loader's error when it refuses it.
pub fn load(name: &str, bytes: &[u8]) -> Result<()> {
    let dir = scratch()?;
    match name {
        // A photo as `odgpu infer`, the training loaders, stereo and Python's read_image read it:
        // PNG or JPEG by its bytes whatever the name, its EXIF orientation applied.
        "image" => crate::io::image::load_rgb(&put(&dir, "image.png", bytes)?).map(|_| ()),
        "safetensors" => {
            // What `--model FILE.safetensors` does: parse, detect the layout, read the config
            // from the metadata (or infer it from the shapes), rename and check every tensor.
            let p = put(&dir, "model.safetensors", bytes)?;
            crate::model::load::open(&p, &Default::default()).map(|_| ())
        }
        "config_json" => {
            // A Hugging Face config.json, and odgpu's own config in a checkpoint's metadata.
            let text = std::str::from_utf8(bytes).context("config.json: not UTF-8")?;
            let hf = crate::model::ModelConfig::from_hf_json(text);
            let ours = crate::model::ModelConfig::from_json(text);
            hf.or(ours).map(|_| ())
        }
        "depth_png" => crate::io::depth_files::read_png16(&put(&dir, "depth.png", bytes)?).map(|_| ()),
        "depth_npy" => crate::io::depth_files::read_npy(&put(&dir, "depth.npy", bytes)?).map(|_| ()),
        "depth_pfm" => crate::io::depth_files::read_pfm(&put(&dir, "depth.pfm", bytes)?).map(|_| ()),
        "kitti_calib" => {
            let text = String::from_utf8_lossy(bytes);
            let (c2c, v2c) = text.split_once(CALIB_SEPARATOR).unwrap_or((&text, ""));
            put(&dir, "calib_cam_to_cam.txt", c2c.as_bytes())?;
            put(&dir, "calib_velo_to_cam.txt", v2c.as_bytes())?;
            crate::io::calib::KittiCalib::read(&dir, 2).map(|_| ())
        }
        "velodyne" => crate::lidar::velodyne::read_bin(&put(&dir, "scan.bin", bytes)?).map(|_| ()),
        "rig" => crate::io::calib::Rig::read(&put(&dir, "rig.txt", bytes)?).map(|_| ()),
        "manifest" => crate::data::dataset::Dataset::from_manifest(&put(&dir, "train.txt", bytes)?).map(|_| ()),
        // A run folder's own files, as `odgpu train --resume` reads them.
        "run_config" => crate::train::TrainConfig::read(&put(&dir, "config.json", bytes)?).map(|_| ()),
        "metrics" => crate::train::read_records(&put(&dir, "metrics.jsonl", bytes)?).map(|_| ()),
        // The tuning file every device opening reads: parsed, then each choice's tile checked.
        "tuning" => match crate::tiles::TuningFile::read(&put(&dir, "tune.json", bytes)?)? {
            Some(f) => f.tiles(Some(8), &crate::tiles::TileLimits::WEBGPU).map(|_| ()),
            None => bail!("the tuning file vanished"),
        },
        other => bail!("no loader {other:?}; the loaders are {}", LOADERS.join(", ")),
    }
}
