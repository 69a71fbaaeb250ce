//! `odgpu eval` and the metrics under it.

use odgpu::eval::{evaluate, Crop, Metrics};
use odgpu::io::depth_files::{write_npy, write_png16, DepthMap};

#[test]
fn metrics_match_their_definitions() {
    // Valid pixels: (pred 2.5, gt 2) and (pred 4, gt 4); gt 0 and gt 100 (> max 80) are out; a
    // prediction above max_depth is clipped to it.
    let gt = DepthMap { width: 5, height: 1, data: vec![2.0, 4.0, 0.0, 100.0, 10.0] };
    let pred = DepthMap { width: 5, height: 1, data: vec![2.5, 4.0, 1.0, 1.0, 200.0] };
    let m = evaluate(&pred, &gt, 1e-3, 80.0, Crop::None).unwrap();
    let pairs = [(2.5f64, 2.0f64), (4.0, 4.0), (80.0, 10.0)];
    let n = 3.0;
    let want = Metrics {
        d1: 1.0 / n,
        d2: 2.0 / n,
        d3: 2.0 / n,
        abs_rel: pairs.iter().map(|(p, g)| (p - g).abs() / g).sum::<f64>() / n,
        sq_rel: pairs.iter().map(|(p, g)| (p - g).powi(2) / g).sum::<f64>() / n,
        rmse: (pairs.iter().map(|(p, g)| (p - g).powi(2)).sum::<f64>() / n).sqrt(),
        rmse_log: (pairs.iter().map(|(p, g)| (p.ln() - g.ln()).powi(2)).sum::<f64>() / n).sqrt(),
        log10: pairs.iter().map(|(p, g)| (p.log10() - g.log10()).abs()).sum::<f64>() / n,
        silog: {
            let e: Vec<f64> = pairs.iter().map(|(p, g)| p.ln() - g.ln()).collect();
            let m1 = e.iter().sum::<f64>() / n;
            (e.iter().map(|x| x * x).sum::<f64>() / n - m1 * m1).sqrt()
        },
    };
    for (k, (a, b)) in Metrics::NAMES.iter().zip(m.values().iter().zip(want.values())) {
        assert!((a - b).abs() < 1e-12, "{k}: {a} vs {b}");
    }
    // 1.25 exactly is not within d1 (strict), as the reference.
    assert!(evaluate(
        &DepthMap { width: 1, height: 1, data: vec![0.0] },
        &DepthMap { width: 1, height: 1, data: vec![0.0] },
        1e-3,
        80.0,
        Crop::None
    )
    .is_none());
    // The crops of data-formats.md at KITTI's 375x1242.
    assert_eq!(Crop::Garg.window(375, 1242), (153, 371, 44, 1197));
    assert_eq!(Crop::Eigen.window(375, 1242).0, 124);
    // The mean over images averages per-image values.
    let a = Metrics { d1: 1.0, rmse: 2.0, ..Default::default() };
    let b = Metrics { d1: 0.0, rmse: 4.0, ..Default::default() };
    assert_eq!(Metrics::mean(&[a, b]).rmse, 3.0);
}

#[test]
fn eval_cli_matches_files_reports_problems_and_writes_json() {
    let dir = std::env::temp_dir().join(format!("odgpu-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (gt, pred) = (dir.join("gt/drive/proj_depth/groundtruth/image_02"), dir.join("pred"));
    std::fs::create_dir_all(&gt).unwrap();
    std::fs::create_dir_all(&pred).unwrap();
    let (w, h) = (40, 30);
    let depth: Vec<f32> = (0..w * h).map(|i| 2.0 + (i % 97) as f32 * 0.5).collect();
    let map = |d: Vec<f32>| DepthMap { width: w, height: h, data: d };
    for k in 0..4 {
        write_png16(&gt.join(format!("{k:010}.png")), &map(depth.clone())).unwrap();
    }
    // 0: exact (as PNG); 1: 10 % too far, as .npy; 2: missing; 3: the wrong size.
    write_png16(&pred.join("0000000000.png"), &map(depth.clone())).unwrap();
    let far: Vec<f32> = depth.iter().map(|v| (v * 256.0).round() / 256.0 * 1.1).collect();
    write_npy(&pred.join("0000000001.npy"), &map(far)).unwrap();
    write_png16(&pred.join("0000000003.png"), &DepthMap { width: 4, height: 3, data: vec![1.0; 12] }).unwrap();
    let json = dir.join("m.json");
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["eval", "--pred", &s(&pred), "--gt", &s(&dir.join("gt")), "--json", &s(&json), "--crop", "garg"])
        .output()
        .unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{err}");
    assert!(out.contains("AbsRel") && out.contains("2 images") && out.contains("2 of 4"), "{out}");
    assert!(err.contains("0000000002") && err.contains("no prediction"), "{err}");
    assert!(err.contains("0000000003") && err.contains("4x3"), "{err}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for k in Metrics::NAMES {
        assert!(v[k].is_f64(), "{k} in {v}");
    }
    assert_eq!(v["images"], 2);
    // Image 0 is exact, image 1 is 10 % off everywhere: AbsRel averages to 0.05.
    assert!((v["abs_rel"].as_f64().unwrap() - 0.05).abs() < 1e-4, "{v}");
    assert_eq!(v["per_image"][0]["abs_rel"], 0.0);
    // Nothing evaluable is an error.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["eval", "--pred", &s(&dir.join("gt")), "--gt", &s(&pred.join("nope"))])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("not a folder"));
}

#[test]
fn eval_runs_a_model_on_datasets() {
    use odgpu::data::prepare::prepare_sequence;
    use odgpu::model::{DepthAnything, ModelConfig, OutputKind};
    use odgpu::synth::{generate, Domain, SynthConfig};
    crate::common::with_gpu(|gpu| {
        let root = std::env::temp_dir().join(format!("odgpu-evalmodel-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let sc = SynthConfig {
            out: root.join("data"),
            street_sequences: 1,
            orchard_sequences: 1,
            frames: 2,
            width: 96,
            height: 72,
            seed: 2,
            lidar_faults: odgpu::synth::lidar::LidarFaults::REAL,
        };
        let info = generate(&sc, &|_, _| {}).unwrap();
        for s in &info.sequences {
            let dense = (s.domain == Domain::Street).then_some((gpu, s.focal, s.baseline, 80.0));
            prepare_sequence(&sc.out.join(&s.name), s.frames, dense).unwrap();
        }
        let mut cfg = ModelConfig::preset("tiny", OutputKind::Metric { max_depth: 80.0 }).unwrap();
        cfg.f_mean = Some(70.0);
        let ck = root.join("tiny.safetensors");
        DepthAnything::random(gpu, &cfg, 1).unwrap().save(gpu, &ck, &[]).unwrap();
        let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
        let street = format!("{}:dense", s(&sc.out.join(&info.sequences[0].name)));
        let orchard = format!("{}:sparse", s(&sc.out.join(&info.sequences[1].name)));
        let json = root.join("m.json");
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
            .args([
                "eval",
                "--model",
                &s(&ck),
                "--data",
                &street,
                "--data",
                &orchard,
                "--input-size",
                "56",
                "--json",
                &s(&json),
            ])
            .output()
            .unwrap();
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(
            out.contains("00_street (2 images)")
                && out.contains("01_orchard (2 images)")
                && out.contains("mean over datasets"),
            "{out}"
        );
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert!(v["abs_rel"].is_f64() && v["datasets"]["01_orchard"]["d1"].is_f64(), "{v}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("network input lower bound 56 (--input-size)"), "{err}");
        // Without --input-size, a checkpoint odgpu trained runs at its training crop's short side.
        let trained = root.join("trained.safetensors");
        DepthAnything::random(gpu, &cfg, 1).unwrap().save(gpu, &trained, &[("train_crop", "42x70".into())]).unwrap();
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
            .args(["eval", "--model", &s(&trained), "--data", &street])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.success() && err.contains("lower bound 42 (the short side of the crop it was trained on)"),
            "{err}"
        );
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
            .args(["eval", "--model", &s(&ck), "--data", "somewhere:maybe"])
            .output()
            .unwrap();
        assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("dense or sparse"));
    });
}

#[test]
fn gt_disparity_table_is_the_paper_s_second_table() {
    // Stereo (dense) against LiDAR (sparse) depth, per image over the pixels where both are > 0.
    let dir = std::env::temp_dir().join(format!("odgpu-gtdisp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (dense, sparse) = (dir.join("stereo"), dir.join("lidar"));
    std::fs::create_dir_all(&dense).unwrap();
    std::fs::create_dir_all(&sparse).unwrap();
    let map = |d: Vec<f32>| DepthMap { width: 3, height: 2, data: d };
    // a: both valid at (10, 11), (30, 27), (100, 90), (5, 130): e = -1, 3, 10, -125.
    write_png16(&dense.join("a.png"), &map(vec![10.0, 20.0, 0.0, 30.0, 100.0, 5.0])).unwrap();
    write_png16(&sparse.join("a.png"), &map(vec![11.0, 0.0, 7.0, 27.0, 90.0, 130.0])).unwrap();
    // b: e = -1, 1 (dense as .npy).
    write_npy(&dense.join("b.npy"), &map(vec![4.0, 4.0, 4.0, 0.0, 0.0, 0.0])).unwrap();
    write_png16(&sparse.join("b.png"), &map(vec![5.0, 3.0, 0.0, 9.0, 0.0, 0.0])).unwrap();
    // c: no pixel valid in both: reported and skipped.
    write_png16(&dense.join("c.png"), &map(vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0])).unwrap();
    write_png16(&sparse.join("c.png"), &map(vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0])).unwrap();
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let run = |extra: &[&str]| {
        let json = dir.join("t.json");
        let _ = std::fs::remove_file(&json);
        let mut args = vec!["eval", "--table", "gt-disparity"];
        let (d, sp, j) = (s(&dense), s(&sparse), s(&json));
        args.extend(["--pred", &d, "--gt", &sp, "--json", &j]);
        args.extend(extra);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu")).args(&args).output().unwrap();
        let (out, err) =
            (String::from_utf8_lossy(&o.stdout).to_string(), String::from_utf8_lossy(&o.stderr).to_string());
        assert!(o.status.success(), "{err}");
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        (out, err, v)
    };
    let close = |v: &serde_json::Value, want: f64| (v.as_f64().unwrap() - want).abs() < 1e-9 * want.max(1.0);
    let (out, err, v) = run(&[]);
    assert!(out.contains("Minimum") && out.contains("Maximum") && out.contains("Average"), "{out}");
    assert!(err.contains("c.png") && err.contains("no valid pixel"), "{err}");
    assert_eq!((v["images"].as_u64(), v["skipped"].as_u64()), (Some(2), Some(1)), "{v}");
    // a: L1 139/4, MSE (1 + 9 + 100 + 15625)/4, variance MSE - (-113/4)^2; b: 1, 1, 1.
    let (l1, mse) = (139.0 / 4.0, 15735.0 / 4.0);
    let var = mse - (113.0f64 / 4.0).powi(2);
    for (k, hi) in [("l1", l1), ("mse", mse), ("variance", var)] {
        assert!(
            close(&v[k]["min"], 1.0) && close(&v[k]["max"], hi) && close(&v[k]["average"], (1.0 + hi) / 2.0),
            "{k}: {v}"
        );
    }
    assert_eq!(v["per_image"][0]["pixels"], 4);
    // The paper's caps: LiDAR <= 80 m, stereo <= 120 m leave a with e = -1, 3 (L1 2, MSE 5, var 4).
    let (_, _, v) = run(&["--max-depth", "80", "--pred-max-depth", "120"]);
    for (k, hi) in [("l1", 2.0), ("mse", 5.0), ("variance", 4.0)] {
        assert!(close(&v[k]["max"], hi) && close(&v[k]["average"], (1.0 + hi) / 2.0), "{k}: {v}");
    }
    assert_eq!((v["max_sparse"].as_f64(), v["max_dense"].as_f64()), (Some(80.0), Some(120.0)));
    // A cap that is not positive is refused.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["eval", "--table", "gt-disparity", "--pred", &s(&dense), "--gt", &s(&sparse), "--pred-max-depth", "0"])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("must be positive"));
}
