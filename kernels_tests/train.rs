//! `odgpu train` on a tiny synthetic set: the run folder, metrics.jsonl, resume, and refusals.

use odgpu::data::prepare::prepare_sequence;
use odgpu::synth::{generate, Domain, SynthConfig};
use odgpu::train::{cosine_lr, train, DataSpec, LossKind, TrainConfig};

use crate::common::with_gpu;

#[test]
fn cosine_schedule_matches_pytorch() {
    // torch.optim.lr_scheduler.CosineAnnealingLR(T_max=35, eta_min=1e-8) from lr 1e-5.
    assert!((cosine_lr(1e-5, 1e-8, 35.0, 0) - 1e-5).abs() < 1e-15);
    assert!((cosine_lr(1e-5, 1e-8, 35.0, 35) - 1e-8).abs() < 1e-15);
    let half = 1e-8 + (1e-5 - 1e-8) * 0.5;
    assert!((cosine_lr(1e-5, 1e-8, 35.0, 0) - cosine_lr(1e-5, 1e-8, 35.0, 1)) > 0.0);
    assert!((cosine_lr(1e-5, 1e-8, 34.0, 17) - half).abs() < 1e-15);
}

#[test]
fn train_writes_a_run_resumes_it_and_refuses_another_model() {
    with_gpu(|gpu| {
        let root = std::env::temp_dir().join(format!("odgpu-train-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let data = root.join("data");
        let sc = SynthConfig {
            out: data.clone(),
            street_sequences: 1,
            orchard_sequences: 1,
            frames: 2,
            width: 128,
            height: 96,
            seed: 4,
        };
        let info = generate(&sc, &|_, _| {}).unwrap();
        let mut specs = Vec::new();
        for s in &info.sequences {
            let dense = (s.domain == Domain::Street).then_some((gpu, s.focal, s.baseline, 80.0));
            prepare_sequence(&data.join(&s.name), s.frames, dense).unwrap();
            let kind = if s.domain == Domain::Street { "dense" } else { "sparse" };
            specs.push(DataSpec { path: data.join(&s.name), supervision: kind.into() });
        }
        let cfg = TrainConfig {
            train: specs.clone(),
            val: specs,
            model: "tiny".into(),
            max_depth: 80.0,
            loss: LossKind::Consistency,
            fixed_weights: false,
            lr: 1e-3,
            weight_decay: 0.01,
            t_max: 2.0,
            eta_min: 1e-8,
            clip: 1.0,
            batch: 2,
            micro_batch: 1,
            epochs: 1,
            crop: (84, 112),
            seed: 0,
            unfreeze_last: 1,
            threads: 2,
        };
        let run = root.join("run");
        let recs = train(gpu, &cfg, &run, false, &|_| {}).unwrap();
        assert_eq!(recs.len(), 2, "one validation before training, one per epoch");
        assert_eq!((recs[0].step, recs[1].step), (0, 2), "4 samples in batches of 2");
        for f in ["config.json", "metrics.jsonl", "checkpoint.safetensors", "optimizer.safetensors", "curves.png"] {
            assert!(run.join(f).is_file(), "{f}");
        }
        let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert!(lines[0]["loss"].is_null() && lines[1]["loss"].is_f64(), "no training loss before the first step");
        for k in [
            "step", "epoch", "loss", "alpha", "beta", "gamma", "d1", "d2", "d3", "abs_rel", "rmse", "rmse_log", "log10",
        ] {
            assert!(!lines[1][k].is_null(), "{k} missing in {}", lines[1]);
        }
        // The weights learn, inside their clamps.
        let (a, g) = (lines[1]["alpha"].as_f64().unwrap(), lines[1]["gamma"].as_f64().unwrap());
        assert!(a != 1.2 && (0.0..=2.0).contains(&a) && (0.0..=1.0).contains(&g), "{}", lines[1]);
        // The checkpoint carries f_mean and loads for inference.
        let ck = odgpu::model::load::open(&run.join("checkpoint.safetensors"), &Default::default()).unwrap();
        let f_mean = (info.sequences[0].focal * 2.0 + info.sequences[1].focal * 2.0) / 4.0;
        assert_eq!(ck.cfg.f_mean, Some(f_mean));
        // Resume: one more epoch, continuing the step count and the metrics file.
        let more = TrainConfig { epochs: 2, ..cfg.clone() };
        let recs = train(gpu, &more, &run, true, &|_| {}).unwrap();
        assert_eq!(recs.len(), 3);
        assert_eq!(recs[2].step, 4);
        assert_eq!(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().count(), 3);
        // Resuming with another model is refused.
        let other = TrainConfig { model: "vits".into(), epochs: 3, ..cfg.clone() };
        let e = train(gpu, &other, &run, true, &|_| {}).err().unwrap().to_string();
        assert!(e.contains("--resume") && e.contains("tiny"), "{e}");
        // The baseline loss runs with fixed weights 1, 1, 0.
        let base = TrainConfig { loss: LossKind::Silog, ..cfg.clone() };
        let recs = train(gpu, &base, &root.join("baseline"), false, &|_| {}).unwrap();
        assert_eq!((recs[1].alpha, recs[1].beta, recs[1].gamma), (1.0, 1.0, 0.0));
        // Bad settings.
        let bad = TrainConfig { crop: (80, 112), ..cfg.clone() };
        assert!(train(gpu, &bad, &root.join("bad"), false, &|_| {})
            .err()
            .unwrap()
            .to_string()
            .contains("multiples of 14"));
        let bad = TrainConfig { batch: 3, micro_batch: 2, ..cfg };
        assert!(train(gpu, &bad, &root.join("bad"), false, &|_| {}).err().unwrap().to_string().contains("multiple"));
    });
}

#[test]
fn demo_trains_both_losses_and_writes_the_table_and_predictions() {
    let out = std::env::temp_dir().join(format!("odgpu-demo-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["demo", "--out", out.to_str().unwrap(), "--epochs", "1", "--frames", "2", "--val-frames", "1"])
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{stderr}");
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    for row in [
        "street (dense depth) | silog",
        "street (dense depth) | consistency",
        "orchard (sparse depth) | silog",
        "orchard (sparse depth) | consistency",
    ] {
        assert!(table.contains(row), "{row} not in\n{table}");
    }
    assert!(stdout.contains("AbsRel"), "{stdout}");
    for f in ["00_street_rgb.png", "00_street_silog.png", "01_orchard_consistency.png"] {
        assert!(out.join("predictions").join(f).is_file(), "{f}");
    }
    for run in ["silog", "consistency"] {
        assert!(out.join("runs").join(run).join("metrics.jsonl").is_file());
    }
}
