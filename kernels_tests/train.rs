//! `odgpu train` on a tiny synthetic set: the run folder, metrics.jsonl, resume, and refusals.

use odgpu::data::prepare::prepare_sequence;
use odgpu::dist::Comm;
use odgpu::synth::{generate, Domain, SynthConfig};
use odgpu::train::{
    cosine_lr, scheduled_lr, train, AugmentMode, DataSpec, LossKind, LrSchedule, SilogForm, TrainConfig,
};

use crate::common::with_gpu;

fn no_stop() -> std::sync::atomic::AtomicBool {
    std::sync::atomic::AtomicBool::new(false)
}

#[test]
fn silog_forms_are_the_paper_s_and_depth_anything_v2_s() {
    use odgpu::kernels::loss::SilogVariant;
    let (p, d) = (SilogForm::Paper.config(80.0), SilogForm::Dav2.config(80.0));
    assert_eq!((p.variant, p.lambda), (SilogVariant::Paper, 0.3));
    assert_eq!((d.variant, d.lambda), (SilogVariant::Sqrt, 0.5));
    assert_eq!(serde_json::to_string(&SilogForm::Dav2).unwrap(), "\"dav2\"");
    // A config.json from before the option reads as the paper's form.
    let mut v = serde_json::to_value(tiny_config(Vec::new())).unwrap();
    v.as_object_mut().unwrap().remove("silog");
    assert_eq!(serde_json::from_value::<TrainConfig>(v).unwrap().silog, SilogForm::Paper);
}

#[test]
fn loss_names_say_what_each_arm_trains_on_and_old_runs_still_read() {
    for name in LossKind::NAMES {
        let kind = LossKind::parse(name).unwrap();
        assert_eq!(kind.name(), name);
        assert_eq!(serde_json::to_string(&kind).unwrap(), format!("\"{name}\""));
    }
    // odgpu's old "silog" trained on both depths: a config.json saved with it resumes as the
    // sparse+dense control, while --loss silog is refused with the two names it became.
    let mut v = serde_json::to_value(tiny_config(Vec::new())).unwrap();
    v["loss"] = "silog".into();
    assert_eq!(serde_json::from_value::<TrainConfig>(v).unwrap().loss, LossKind::SparseDense);
    let e = LossKind::parse("silog").unwrap_err().to_string();
    assert!(e.contains("`sparse`") && e.contains("`sparse+dense`"), "{e}");
    let e = LossKind::parse("dense").unwrap_err().to_string();
    assert!(e.contains("sparse, sparse+dense, consistency"), "{e}");
}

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
fn step_schedule_follows_the_cosine_in_fractional_epochs_after_its_warm_up() {
    let per_epoch = TrainConfig { lr: 1e-3, eta_min: 0.0, t_max: 4.0, ..tiny_config(Vec::new()) };
    let per_step = TrainConfig { lr_schedule: LrSchedule::Step, warmup_steps: 4, ..per_epoch.clone() };
    // Per epoch the rate holds for the epoch's 16 steps; per step it falls within the epoch.
    assert_eq!(scheduled_lr(&per_epoch, 1, 16, 16), scheduled_lr(&per_epoch, 1, 31, 16));
    assert!(scheduled_lr(&per_step, 1, 31, 16) < scheduled_lr(&per_step, 1, 16, 16));
    // Half-way through (step 32 of 64) the cosine is at half the rate, as at epoch 2 of 4 (the
    // config's rate is an f32: 1e-3 is 0.0010000000475).
    let half = per_step.lr as f64 / 2.0;
    assert!((scheduled_lr(&per_step, 2, 32, 16) - half).abs() < 1e-12);
    assert!((scheduled_lr(&per_epoch, 2, 32, 16) - half).abs() < 1e-12);
    // The warm-up ramps the first 4 steps from a quarter of the rate; step 4 is on the cosine.
    let cos = |step: u64| half * (1.0 + (std::f64::consts::PI * step as f64 / 64.0).cos());
    assert!((scheduled_lr(&per_step, 0, 0, 16) - 0.25 * cos(0)).abs() < 1e-12);
    assert!((scheduled_lr(&per_step, 0, 2, 16) - 0.75 * cos(2)).abs() < 1e-12);
    assert!((scheduled_lr(&per_step, 0, 4, 16) - cos(4)).abs() < 1e-12);
    // A config.json from before the options reads as the paper's schedule, without warm-up.
    let mut v = serde_json::to_value(&per_step).unwrap();
    v.as_object_mut().unwrap().remove("lr_schedule");
    v.as_object_mut().unwrap().remove("warmup_steps");
    let old: TrainConfig = serde_json::from_value(v).unwrap();
    assert_eq!((old.lr_schedule, old.warmup_steps), (LrSchedule::Epoch, 0));
}

/// Two tiny synthetic sequences (street dense, orchard sparse) of two frames each, prepared, in
/// `root`/data; returns their specs and the mean focal length.
pub(crate) fn tiny_data(gpu: &odgpu::gpu::Gpu, root: &std::path::Path) -> (Vec<DataSpec>, f64) {
    let _ = std::fs::remove_dir_all(root);
    let data = root.join("data");
    let sc = SynthConfig {
        out: data.clone(),
        street_sequences: 1,
        orchard_sequences: 1,
        frames: 2,
        width: 128,
        height: 96,
        seed: 4,
        lidar_faults: odgpu::synth::lidar::LidarFaults::REAL,
    };
    let info = generate(&sc, &|_, _| {}).unwrap();
    let mut specs = Vec::new();
    for s in &info.sequences {
        let dense = (s.domain == Domain::Street).then_some((gpu, s.focal, s.baseline, 80.0));
        prepare_sequence(&data.join(&s.name), s.frames, dense).unwrap();
        let kind = if s.domain == Domain::Street { "dense" } else { "sparse" };
        specs.push(DataSpec { path: data.join(&s.name), supervision: kind.into() });
    }
    let f_mean = (info.sequences[0].focal * 2.0 + info.sequences[1].focal * 2.0) / 4.0;
    (specs, f_mean)
}

/// `odgpu train`'s arguments for a tiny run into `run` on `specs` (training and validation).
pub(crate) fn tiny_cli_args(run: &std::path::Path, specs: &[DataSpec], epochs: &str) -> Vec<String> {
    let mut v: Vec<String> = ["train", "--out", run.to_str().unwrap(), "--model", "tiny", "--crop", "84x112"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    for s in specs {
        let spec = format!("{}:{}", s.path.display(), s.supervision);
        v.extend(["--data".into(), spec.clone(), "--val".into(), spec]);
    }
    v.extend(["--batch", "2", "--micro-batch", "1", "--lr", "1e-3", "--epochs", epochs].iter().map(|s| s.to_string()));
    v
}

fn tiny_config(specs: Vec<DataSpec>) -> TrainConfig {
    TrainConfig {
        train: specs.clone(),
        val: specs,
        model: "tiny".into(),
        max_depth: 80.0,
        loss: LossKind::Consistency,
        silog: SilogForm::Paper,
        loss_weights: Default::default(),
        con_max_depth: None,
        lr: 1e-3,
        weight_decay: 0.01,
        t_max: 2.0,
        eta_min: 1e-8,
        lr_schedule: LrSchedule::Epoch,
        warmup_steps: 0,
        clip: 1.0,
        batch: 2,
        micro_batch: 1,
        epochs: 1,
        crop: (84, 112),
        augment: AugmentMode::Paper,
        seed: 0,
        unfreeze_last: 1,
        threads: 2,
        save_every: 0,
        train_files: Vec::new(),
    }
}

#[test]
fn train_writes_a_run_resumes_it_and_refuses_another_model() {
    with_gpu(|gpu| {
        let root = std::env::temp_dir().join(format!("odgpu-train-{}", std::process::id()));
        let (specs, f_mean) = tiny_data(gpu, &root);
        let cfg = tiny_config(specs);
        let run = root.join("run");
        let recs = train(gpu, &Comm::solo(), &cfg, &run, false, &no_stop(), &|_| {}).unwrap();
        assert_eq!(recs.len(), 2, "one validation before training, one per epoch");
        assert_eq!((recs[0].step, recs[1].step), (0, 2), "4 samples in batches of 2");
        for f in ["config.json", "metrics.jsonl", "checkpoint.safetensors", "optimizer.safetensors", "curves.png"] {
            assert!(run.join(f).is_file(), "{f}");
        }
        let curves = image::open(run.join("curves.png")).unwrap();
        assert_eq!((curves.width(), curves.height()), (960, 1180), "the four-panel chart of the run");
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
        assert_eq!(ck.cfg.f_mean, Some(f_mean));
        // Resume: one more epoch, continuing the step count and the metrics file.
        let more = TrainConfig { epochs: 2, ..cfg.clone() };
        let recs = train(gpu, &Comm::solo(), &more, &run, true, &no_stop(), &|_| {}).unwrap();
        assert_eq!(recs.len(), 3);
        assert_eq!(recs[2].step, 4);
        assert_eq!(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().count(), 3);
        // Resuming with another model is refused.
        let other = TrainConfig { model: "vits".into(), epochs: 3, ..cfg.clone() };
        let e = train(gpu, &Comm::solo(), &other, &run, true, &no_stop(), &|_| {}).err().unwrap().to_string();
        assert!(e.contains("--resume") && e.contains("tiny"), "{e}");
        // Resuming with another batch or seed is refused (the rest of the epoch would not be the same).
        let other = TrainConfig { micro_batch: 2, seed: 3, epochs: 3, ..cfg.clone() };
        let e = train(gpu, &Comm::solo(), &other, &run, true, &no_stop(), &|_| {}).err().unwrap().to_string();
        assert!(e.contains("micro_batch, seed"), "{e}");
        let other = TrainConfig { silog: SilogForm::Dav2, epochs: 3, ..cfg.clone() };
        let e = train(gpu, &Comm::solo(), &other, &run, true, &no_stop(), &|_| {}).err().unwrap().to_string();
        assert!(e.contains("other silog"), "{e}");
        // Depth Anything V2's SiLog is another loss: the same seed and data give another value.
        let dav2 = TrainConfig { silog: SilogForm::Dav2, ..cfg.clone() };
        let recs = train(gpu, &Comm::solo(), &dav2, &root.join("dav2"), false, &no_stop(), &|_| {}).unwrap();
        let (l_paper, l_dav2) = (lines[1]["loss"].as_f64().unwrap(), recs[1].loss.unwrap());
        assert!(l_dav2.is_finite() && l_dav2 != l_paper, "dav2 {l_dav2} against paper {l_paper}");
        // A run killed before its first save (config.json and the first validation only):
        // --resume says so and starts it afresh, without the old validation line.
        let killed = root.join("killed");
        std::fs::create_dir_all(&killed).unwrap();
        std::fs::copy(run.join("config.json"), killed.join("config.json")).unwrap();
        let first = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().next().unwrap().to_string();
        std::fs::write(killed.join("metrics.jsonl"), format!("{first}\n")).unwrap();
        let said = std::cell::RefCell::new(Vec::new());
        let recs =
            train(gpu, &Comm::solo(), &cfg, &killed, true, &no_stop(), &|m| said.borrow_mut().push(m.to_string()))
                .unwrap();
        assert!(said.borrow().iter().any(|m| m.contains("no saved step yet")), "{:?}", said.borrow());
        assert_eq!(recs.len(), 2);
        assert_eq!(std::fs::read_to_string(killed.join("metrics.jsonl")).unwrap().lines().count(), 2);
        // The control (SiLog on both depths, no L_con) runs with fixed weights 1, 1, 0.
        let base = TrainConfig { loss: LossKind::SparseDense, ..cfg.clone() };
        let recs = train(gpu, &Comm::solo(), &base, &root.join("baseline"), false, &no_stop(), &|_| {}).unwrap();
        assert_eq!((recs[1].alpha, recs[1].beta, recs[1].gamma), (1.0, 1.0, 0.0));
        // Bad settings.
        let bad = TrainConfig { crop: (80, 112), ..cfg.clone() };
        assert!(train(gpu, &Comm::solo(), &bad, &root.join("bad"), false, &no_stop(), &|_| {})
            .err()
            .unwrap()
            .to_string()
            .contains("multiples of 14"));
        let bad = TrainConfig { batch: 3, micro_batch: 2, ..cfg };
        assert!(train(gpu, &Comm::solo(), &bad, &root.join("bad"), false, &no_stop(), &|_| {})
            .err()
            .unwrap()
            .to_string()
            .contains("multiple"));
    });
}

fn tensors(path: &std::path::Path) -> std::collections::BTreeMap<String, Vec<f32>> {
    let sd = odgpu::model::weights::read_safetensors(path).unwrap();
    sd.tensors.into_iter().map(|(k, v)| (k, v.data)).collect()
}

#[test]
fn an_interrupted_run_resumes_exactly_and_a_diverging_run_stops_with_its_checkpoint_intact() {
    use std::sync::atomic::{AtomicBool, Ordering};
    with_gpu(|gpu| {
        let root = std::env::temp_dir().join(format!("odgpu-resume-{}", std::process::id()));
        let (specs, _) = tiny_data(gpu, &root);
        // Two epochs of two steps (four samples, batches of two, micro-batches of one).
        let cfg = TrainConfig { epochs: 2, ..tiny_config(specs) };
        let straight = root.join("straight");
        let a = train(gpu, &Comm::solo(), &cfg, &straight, false, &no_stop(), &|_| {}).unwrap();
        // The same run, stopped (as by Ctrl-C) in the middle of the second epoch, then resumed.
        let cut = root.join("cut");
        let stop = AtomicBool::new(false);
        let report = |msg: &str| {
            if msg.starts_with("epoch 1 step 3 ") {
                stop.store(true, Ordering::SeqCst);
            }
        };
        let first = train(gpu, &Comm::solo(), &cfg, &cut, false, &stop, &report).unwrap();
        assert_eq!(first.len(), 2, "stopped before the second epoch's validation");
        let opt = odgpu::model::weights::read_safetensors(&cut.join("optimizer.safetensors")).unwrap();
        let at: Vec<&str> = ["step", "epoch", "batch"].iter().map(|k| opt.metadata[*k].as_str()).collect();
        assert_eq!(at, ["3", "1", "2"], "saved at step 3, two micro-batches into epoch 1");
        let b = train(gpu, &Comm::solo(), &cfg, &cut, true, &no_stop(), &|_| {}).unwrap();
        assert_eq!(b.len(), a.len());
        for (ra, rb) in a.iter().zip(&b) {
            assert_eq!(
                (ra.step, ra.epoch, ra.loss, ra.alpha, ra.gamma),
                (rb.step, rb.epoch, rb.loss, rb.alpha, rb.gamma)
            );
            assert_eq!(ra.metrics.abs_rel, rb.metrics.abs_rel, "epoch {}", ra.epoch);
        }
        let (ta, tb) =
            (tensors(&straight.join("checkpoint.safetensors")), tensors(&cut.join("checkpoint.safetensors")));
        let differ: Vec<&String> = ta.keys().filter(|k| ta[*k] != tb[*k]).collect();
        assert!(differ.is_empty(), "weights differ after the resumed run: {differ:?}");
        assert_eq!(
            tensors(&straight.join("optimizer.safetensors")),
            tensors(&cut.join("optimizer.safetensors")),
            "optimiser state"
        );
        // best.safetensors holds the trained epoch with the lowest validation AbsRel, the same in both.
        let best_epoch = a[1..].iter().min_by(|x, y| x.metrics.abs_rel.total_cmp(&y.metrics.abs_rel)).unwrap().epoch;
        let best = odgpu::model::weights::read_safetensors(&straight.join("best.safetensors")).unwrap();
        assert_eq!(best.metadata["epoch"], best_epoch.to_string());
        assert_eq!(tensors(&straight.join("best.safetensors")), tensors(&cut.join("best.safetensors")));
        // A checkpoint of another model size in the run folder is refused.
        let swapped = root.join("swapped");
        std::fs::create_dir_all(&swapped).unwrap();
        for f in ["config.json", "metrics.jsonl", "optimizer.safetensors"] {
            std::fs::copy(straight.join(f), swapped.join(f)).unwrap();
        }
        let mut other =
            odgpu::model::ModelConfig::preset("tiny", odgpu::model::OutputKind::Metric { max_depth: 80.0 }).unwrap();
        other.head.features = 48;
        let meta = odgpu::model::weights::read_safetensors(&straight.join("checkpoint.safetensors")).unwrap().metadata;
        let extra: Vec<(&str, String)> = meta
            .iter()
            .filter(|(k, _)| !k.starts_with("odgpu") && *k != "format")
            .map(|(k, v)| (k.as_str(), v.clone()))
            .collect();
        odgpu::model::DepthAnything::random(gpu, &other, 1)
            .unwrap()
            .save(gpu, &swapped.join("checkpoint.safetensors"), &extra)
            .unwrap();
        let e = train(gpu, &Comm::solo(), &cfg, &swapped, true, &no_stop(), &|_| {}).err().unwrap().to_string();
        assert!(e.contains("another size"), "{e}");
        // A checkpoint and optimiser state from different steps are refused.
        std::fs::copy(straight.join("optimizer.safetensors"), root.join("opt_step4.safetensors")).unwrap();
        let stop = AtomicBool::new(true);
        let mid = root.join("mid");
        train(gpu, &Comm::solo(), &cfg, &mid, false, &stop, &|_| {}).unwrap();
        std::fs::copy(root.join("opt_step4.safetensors"), mid.join("optimizer.safetensors")).unwrap();
        let e = train(gpu, &Comm::solo(), &cfg, &mid, true, &no_stop(), &|_| {}).err().unwrap().to_string();
        assert!(e.contains("from step 1") && e.contains("from step 4"), "{e}");
        // A learning rate far too high diverges in the third epoch: the run stops with a message and
        // leaves the checkpoint of epoch 2 and the metrics as they were.
        let before = (
            std::fs::read(straight.join("checkpoint.safetensors")).unwrap(),
            std::fs::read_to_string(straight.join("metrics.jsonl")).unwrap(),
        );
        let wild = TrainConfig { epochs: 3, lr: 1e4, t_max: 1e9, ..cfg.clone() };
        let e = train(gpu, &Comm::solo(), &wild, &straight, true, &no_stop(), &|_| {}).err().unwrap().to_string();
        assert!(e.contains("gradient norm is NaN") && e.contains("checkpoint is intact"), "{e}");
        let after = (
            std::fs::read(straight.join("checkpoint.safetensors")).unwrap(),
            std::fs::read_to_string(straight.join("metrics.jsonl")).unwrap(),
        );
        assert!(before == after, "the checkpoint or metrics changed");
        // A model whose last convolution gives NaN stops at the first loss. (NaN further up is
        // laundered to 0 by the ReLUs in the forward pass and caught by the gradient norm.)
        let mut sd = odgpu::model::weights::read_safetensors(&straight.join("checkpoint.safetensors")).unwrap();
        let key = "depth_head.scratch.output_conv2.2.bias".to_string();
        sd.tensors.get_mut(&key).unwrap().data.iter_mut().for_each(|v| *v = f32::NAN);
        let poisoned = root.join("poisoned.safetensors");
        odgpu::model::weights::write_safetensors(&poisoned, &sd.tensors, sd.metadata).unwrap();
        let nan = TrainConfig { model: poisoned.to_string_lossy().into(), ..cfg.clone() };
        let e =
            train(gpu, &Comm::solo(), &nan, &root.join("nan"), false, &no_stop(), &|_| {}).err().unwrap().to_string();
        assert!(e.contains("the loss is NaN at step 1") && e.contains("not finite"), "{e}");
    });
}

#[test]
fn training_from_a_dinov2_backbone_changes_the_head_and_the_unfrozen_blocks_only() {
    use odgpu::model::{DepthAnything, ModelConfig, OutputKind};
    with_gpu(|gpu| {
        let root = std::env::temp_dir().join(format!("odgpu-backbone-{}", std::process::id()));
        let (specs, _) = tiny_data(gpu, &root);
        // A DINOv2 backbone alone (original names, no head), its config in the metadata.
        let mc = ModelConfig::preset("tiny", OutputKind::Metric { max_depth: 80.0 }).unwrap();
        let full = root.join("full.safetensors");
        DepthAnything::random(gpu, &mc, 5).unwrap().save(gpu, &full, &[]).unwrap();
        let sd = odgpu::model::weights::read_safetensors(&full).unwrap();
        let backbone: std::collections::BTreeMap<_, _> = sd
            .tensors
            .into_iter()
            .filter_map(|(k, v)| k.strip_prefix("pretrained.").map(|s| (s.to_string(), v)))
            .collect();
        let file = root.join("dinov2_tiny.safetensors");
        odgpu::model::weights::write_safetensors(&file, &backbone, sd.metadata).unwrap();
        let cfg = TrainConfig { model: file.to_string_lossy().into(), ..tiny_config(specs) };
        let run = root.join("run");
        train(gpu, &Comm::solo(), &cfg, &run, false, &no_stop(), &|_| {}).unwrap();
        let trained = tensors(&run.join("checkpoint.safetensors"));
        let last = format!("blocks.{}.", mc.encoder.depth - 1);
        let (mut changed, mut kept) = (Vec::new(), Vec::new());
        for (k, v) in &backbone {
            let same = trained[&format!("pretrained.{k}")] == v.data;
            if k.starts_with(&last) {
                changed.push((k.clone(), !same));
            } else {
                kept.push((k.clone(), same));
            }
        }
        assert!(kept.iter().all(|(_, same)| *same), "frozen tensors changed: {kept:?}");
        assert!(changed.iter().any(|(_, c)| *c), "the unfrozen block did not train: {changed:?}");
        assert!(trained.keys().any(|k| k.starts_with("depth_head.")), "the fresh head is saved");
    });
}

#[test]
fn ctrl_c_saves_the_cli_run_and_resume_continues_it() {
    let root = std::env::temp_dir().join(format!("odgpu-ctrlc-{}", std::process::id()));
    let specs = with_gpu(|gpu| tiny_data(gpu, &root).0);
    let run = root.join("run");
    let args = |epochs: &str| tiny_cli_args(&run, &specs, epochs);
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(args("500"))
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Interrupt once the first epoch is saved (well before 500 epochs are done).
    let opt = run.join("optimizer.safetensors");
    let t = std::time::Instant::now();
    while !opt.is_file() {
        assert!(t.elapsed().as_secs() < 300, "no checkpoint after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    // Ctrl-C, as a terminal sends it (signalled directly: a minimal system has no `kill` program).
    let pid = libc::pid_t::try_from(child.id()).unwrap();
    // SAFETY: kill(2) reads no memory; the pid is the live child this test started.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGINT) }, 0, "kill -INT {pid}: {}", std::io::Error::last_os_error());
    let o = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "an interrupted run exits with an error: {stderr}");
    assert!(stderr.contains("interrupted") && stderr.contains("--resume"), "{stderr}");
    let meta = odgpu::model::weights::read_safetensors(&opt).unwrap().metadata;
    let step: u64 = meta["step"].parse().unwrap();
    assert!(step >= 2 && meta["epoch"].parse::<usize>().unwrap() < 500, "{meta:?}");
    // Resume to a few epochs past the interruption.
    let epochs = (meta["epoch"].parse::<usize>().unwrap() + 2).to_string();
    let mut resume = args(&epochs);
    resume.push("--resume".into());
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu")).args(&resume).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("step {step}")), "resumes at the saved step: {stderr}");
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(lines.lines().last().unwrap()).unwrap();
    assert_eq!(last["epoch"].to_string(), epochs);
    // --resume with nothing but --out takes the run's config.json: one epoch more, then nothing to do.
    let more = (epochs.parse::<usize>().unwrap() + 1).to_string();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["train", "--out", run.to_str().unwrap(), "--resume", "--epochs", &more])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(lines.lines().last().unwrap()).unwrap();
    assert_eq!(last["epoch"].to_string(), more);
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["train", "--out", run.to_str().unwrap(), "--resume"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && stdout.contains("has finished its"), "{stdout}");
    // A new run into it is refused (it would append to the old metrics); --overwrite starts
    // again, with a metrics.jsonl of its own run only.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu")).args(args("1")).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && stderr.contains("already holds a run") && stderr.contains("--overwrite"),
        "{stderr}"
    );
    let before = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(before.lines().count(), more.parse::<usize>().unwrap() + 1, "the refused run wrote nothing");
    let mut again = args("1");
    again.push("--overwrite".into());
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu")).args(&again).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 2, "before training and epoch 1: {lines}");
    // A folder that is not a run is refused at once (before any data is generated).
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["train", "--out", empty.to_str().unwrap(), "--resume"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("not an odgpu run"), "{stderr}");
    assert!(!empty.join("data").exists());
}

/// A second process on a folder whose run is going is refused at start, naming the first's
/// process id, whether it resumes or overwrites (which would have removed the first's files);
/// once the first is killed (SIGKILL: no chance to clean up) the folder is free again.
#[test]
fn a_second_process_is_refused_while_a_run_trains_and_a_killed_run_holds_nothing() {
    let root = std::env::temp_dir().join(format!("odgpu-lock-{}", std::process::id()));
    let specs = with_gpu(|gpu| tiny_data(gpu, &root).0);
    let run = root.join("run");
    let args = tiny_cli_args(&run, &specs, "500");
    let odgpu = || std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"));
    let mut first = odgpu().args(&args).stderr(std::process::Stdio::null()).spawn().unwrap();
    let opt = run.join("optimizer.safetensors");
    let t = std::time::Instant::now();
    while !opt.is_file() {
        assert!(t.elapsed().as_secs() < 300, "no checkpoint after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    let lock = std::fs::read_to_string(run.join(odgpu::train::lock::LOCK_FILE)).unwrap();
    assert_eq!(lock.trim(), first.id().to_string(), "the lock file names its holder");
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let out = run.to_str().unwrap();
    for second in [
        vec!["train", "--out", out, "--resume"],
        [&args[..], &["--overwrite".to_string()]].concat().iter().map(|s| s.as_str()).collect(),
    ] {
        // Waited for 60 s at most: without the lock it would train beside the first.
        let mut child = odgpu()
            .args(&second)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let t = std::time::Instant::now();
        while child.try_wait().unwrap().is_none() {
            if t.elapsed().as_secs() > 60 {
                child.kill().unwrap();
                first.kill().unwrap();
                panic!("{second:?} ran beside the first run for 60 s");
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let o = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{second:?} ran beside the first run: {stderr}");
        assert!(
            stderr.contains(&format!("process {} is training in this run folder", first.id())),
            "{second:?}: {stderr}"
        );
        assert!(t.elapsed().as_secs() < 30, "refused at start, not after {:?}", t.elapsed());
        assert!(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().starts_with(&metrics));
        assert!(opt.is_file(), "{second:?} removed the first run's files");
    }
    first.kill().unwrap();
    first.wait().unwrap();
    let meta = odgpu::model::weights::read_safetensors(&opt).unwrap().metadata;
    let epochs = (meta["epoch"].parse::<usize>().unwrap() + 1).to_string();
    let o = odgpu().args(["train", "--out", out, "--resume", "--epochs", &epochs]).output().unwrap();
    assert!(o.status.success(), "after SIGKILL the lock is free: {}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn demo_trains_three_arms_per_seed_and_writes_mean_and_spread() {
    let out = std::env::temp_dir().join(format!("odgpu-demo-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args([
            "demo",
            "--out",
            out.to_str().unwrap(),
            "--seeds",
            "2",
            "--epochs",
            "1",
            "--sequences",
            "1",
            "--frames",
            "2",
            "--val-sequences",
            "1",
            "--val-frames",
            "1",
        ])
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{stderr}");
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    for row in [
        "| consistency |",
        "| sparse+dense |",
        "| sparse |",
        "| orchard gaps |",
        " +- ",
        "| sparse+dense - sparse (what the stereo maps add) |",
        "Paired differences of d1",
    ] {
        assert!(table.contains(row), "{row} not in\n{table}");
    }
    assert!(stdout.contains("2 seed(s) (0, 1)"), "{stdout}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    assert_eq!(v["seeds"], serde_json::json!([0, 1]));
    let evals = [
        "street_stereo",
        "street_exact",
        "orchard_lidar",
        "orchard_exact",
        "orchard_gaps",
        "orchard_edges",
        "orchard_near",
    ];
    for arm in ["sparse", "sparse+dense", "consistency"] {
        for e in evals {
            let s = &v["arms"][arm][e]["abs_rel"];
            let values = s["values"].as_array().unwrap_or_else(|| panic!("{arm} {e}: {v}"));
            assert_eq!(values.len(), 2, "one value per seed: {s}");
            let (a, b) = (values[0].as_f64().unwrap(), values[1].as_f64().unwrap());
            assert!((s["mean"].as_f64().unwrap() - (a + b) / 2.0).abs() < 1e-12, "{s}");
            assert!((s["std"].as_f64().unwrap() - (a - b).abs() / 2f64.sqrt()).abs() < 1e-12, "{s}");
        }
    }
    // Paired differences: per seed, one arm's figure minus the other's, with a 95 % t interval
    // (t = 12.706 for two seeds).
    let pairs = v["paired"].as_array().unwrap();
    assert_eq!(pairs.len(), 3, "{v}");
    assert_eq!((&pairs[0]["a"], &pairs[0]["b"]), (&"sparse+dense".into(), &"sparse".into()));
    for e in evals {
        let d = &pairs[0]["a_minus_b"][e]["abs_rel"]["difference"];
        let value = |arm: &str, s: usize| v["arms"][arm][e]["abs_rel"]["values"][s].as_f64().unwrap();
        let want: Vec<f64> = (0..2).map(|s| value("sparse+dense", s) - value("sparse", s)).collect();
        let got: Vec<f64> = d["values"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert_eq!(got, want, "{e}: {d}");
        let (lo, hi) = (d["interval"][0].as_f64().unwrap(), d["interval"][1].as_f64().unwrap());
        let half = 12.706 * (want[0] - want[1]).abs() / 2f64.sqrt() / 2f64.sqrt();
        assert!((hi - lo - 2.0 * half).abs() < 1e-9, "{e}: {d}");
    }
    // One validation frame per domain: image, exact depth, LiDAR points, the three arms.
    let frames = image::open(out.join("frames.png")).expect("frames.png");
    assert_eq!((frames.width(), frames.height()), (6 * 384 + 7 * 6, 2 * (26 + 22 + 288 + 56) + 6));
    // The seeds train on their own scenes.
    let frame = |s: u64| {
        std::fs::read(out.join(format!("data/seed{s}/train/street/00_street/image_02/data/0000000000.png"))).unwrap()
    };
    assert_ne!(frame(0), frame(1));
    for f in ["street_rgb.png", "street_sparse.png", "orchard_sparse+dense.png", "orchard_consistency.png"] {
        assert!(out.join("predictions").join(f).is_file(), "{f}");
    }
    // The chart of the table: three panels of bars.
    let chart = image::open(out.join("comparison.png")).expect("comparison.png");
    assert_eq!((chart.width(), chart.height()), (1100, 3 * 360 + 50));
    let config = |seed: u64, arm: &str| -> serde_json::Value {
        let p = out.join(format!("runs/seed{seed}/{arm}/config.json"));
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    for arm in ["sparse", "sparse+dense", "consistency"] {
        let c = config(1, arm);
        assert_eq!(c["loss"], arm, "{c}");
        assert!(c["model"] == "tiny-synth", "the demo fine-tunes heads on the embedded encoder: {c}");
    }
    // Run again into the same folder: the finished arms are reused, not retrained, and the table
    // is the same; other epochs or another data layout are refused, naming the folder.
    let demo = |extra: &[&str]| {
        let mut args = vec!["demo", "--out", out.to_str().unwrap(), "--seeds", "2", "--sequences", "1"];
        args.extend(["--frames", "2", "--val-sequences", "1", "--val-frames", "1"]);
        args.extend(extra);
        std::process::Command::new(env!("CARGO_BIN_EXE_odgpu")).args(&args).output().unwrap()
    };
    let o = demo(&["--epochs", "1"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert_eq!(stderr.matches("finished run; reusing it").count(), 6, "{stderr}");
    assert_eq!(std::fs::read_to_string(out.join("table.md")).unwrap(), table);
    // The capped arm and a weighting rule as arms: sparse is reused, the others train with their
    // settings, and the table holds the arms asked for.
    let o = demo(&["--epochs", "1", "--arms", "sparse,consistency-capped,consistency-uncertainty"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert_eq!(stderr.matches("finished run; reusing it").count(), 2, "{stderr}");
    assert_eq!(stderr.matches("training the consistency-uncertainty arm").count(), 2, "{stderr}");
    let rows = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(rows.contains("| consistency-uncertainty |") && !rows.contains("| sparse+dense |"), "{rows}");
    let unc = config(0, "consistency-uncertainty");
    assert_eq!((&unc["loss"], &unc["loss_weights"]), (&"consistency".into(), &"uncertainty".into()), "{unc}");
    let capped = config(1, "consistency-capped");
    assert_eq!(capped["con_max_depth"], v["con_max_depth"]);
    for (arms, says) in [
        ("sparse,nope", "no arm \"nope\"; the arms are sparse, sparse+dense, consistency"),
        ("sparse,sparse", "names sparse twice"),
        ("silog", "`sparse` (the LiDAR points alone, the paper's baseline)"),
    ] {
        let o = demo(&["--epochs", "1", "--arms", arms]);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && stderr.contains(says), "{arms}: {stderr}");
    }
    // Without --epochs, each arm trains as long as the default `odgpu train` (4 epochs).
    let o = demo(&[]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && stderr.contains("seed0/sparse") && stderr.contains("epochs 1 there, 4 here"),
        "{stderr}"
    );
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
        .args(["demo", "--out", out.to_str().unwrap(), "--sequences", "1", "--frames", "3", "--epochs", "1"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("not 1 x 3") && stderr.contains("train/street"), "{stderr}");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn train_refuses_a_synthetic_layout_with_real_data_or_an_empty_one() {
    let out = std::env::temp_dir().join("odgpu_train_layout_flags");
    std::fs::remove_dir_all(&out).ok();
    let run = |extra: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
            .args(["train", "--out", out.to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = run(&["--data", "/nonexistent:dense", "--val", "/nonexistent:sparse", "--sequences", "8"]);
    assert!(e.contains("--sequences") && e.contains("with --data they do nothing"), "{e}");
    let e = run(&["--val-frames", "0"]);
    assert!(e.contains("at least 1 sequence of 1 frame"), "{e}");
    assert!(!out.join("data").exists(), "nothing generated before the refusal");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn bench_train_times_the_three_phases_of_a_step() {
    with_gpu(|gpu| {
        let b = odgpu::bench::train::bench_train(gpu, "tiny", (28, 42), 2, 1, 1, true).unwrap();
        assert!(b.forward_s > 0.0 && b.backward_s > 0.0 && b.optimizer_s > 0.0);
        assert!(b.peak > 0 && b.weights_bytes > 0);
        // The head, the last encoder block and the three loss weights train.
        let cfg =
            odgpu::model::ModelConfig::preset("tiny", odgpu::model::OutputKind::Metric { max_depth: 80.0 }).unwrap();
        let model = odgpu::model::DepthAnything::random(gpu, &cfg, 0).unwrap();
        let last = format!("pretrained.blocks.{}.", cfg.encoder.depth - 1);
        let want: usize = model
            .store
            .params()
            .iter()
            .filter(|p| !p.name.starts_with("pretrained.") || p.name.starts_with(&last))
            .map(|p| p.value.numel())
            .sum();
        assert_eq!(b.trainable, want + 3);
        let names: Vec<&str> = b.kernels.iter().map(|k| k.0).collect();
        for k in ["silog_backward", "loss_combine_backward", "adamw_update", "clip_grad"] {
            assert!(names.contains(&k), "{k} not in the profile {names:?}");
        }
        assert!(odgpu::bench::train::bench_train(gpu, "tiny", (30, 42), 2, 0, 1, false).is_err());
    });
}

#[test]
fn the_default_model_is_the_embedded_encoder_frozen_under_a_fresh_head() {
    use odgpu::model::load::LoadOptions;
    use odgpu::model::pretrained::{open_embedded, provenance, TINY_SYNTH};
    with_gpu(|gpu| {
        // It loads as a DINOv2-layout backbone of the tiny preset's size, with a seeded fresh head.
        let opts = |seed| LoadOptions { head_seed: seed, ..Default::default() };
        let ck = open_embedded(TINY_SYNTH, &opts(0)).unwrap().expect("embedded");
        assert!(ck.fresh_head, "{}", ck.describe());
        let tiny =
            odgpu::model::ModelConfig::preset("tiny", odgpu::model::OutputKind::Metric { max_depth: 80.0 }).unwrap();
        assert_eq!((ck.cfg.encoder.clone(), ck.cfg.head.clone()), (tiny.encoder, tiny.head));
        let other = open_embedded(TINY_SYNTH, &opts(1)).unwrap().unwrap();
        let head = "depth_head.scratch.output_conv1.weight";
        let (host, other) = (ck.tensors.to_host().unwrap(), other.tensors.to_host().unwrap());
        assert_ne!(host[head].data, other[head].data, "the head's seed is the run's");
        assert_eq!(host["pretrained.blocks.3.mlp.fc2.weight"].data, other["pretrained.blocks.3.mlp.fc2.weight"].data);
        assert!(open_embedded("tiny", &opts(0)).unwrap().is_none());
        // Its provenance says what it is and how it was made.
        let p = provenance().unwrap();
        assert!(p["command"].as_str().unwrap().contains("odgpu train"), "{p}");
        assert!(p["what"].as_str().unwrap().contains("not a real-world model"), "{p}");
        assert!(p["validation"].as_object().is_some_and(|v| v.len() == 2), "{p}");
        // odgpu train with it trains the head alone.
        let root = std::env::temp_dir().join(format!("odgpu-embedded-{}", std::process::id()));
        let (specs, f_mean) = tiny_data(gpu, &root);
        let cfg = TrainConfig { model: TINY_SYNTH.into(), unfreeze_last: 0, ..tiny_config(specs) };
        let t = odgpu::train::Trainer::new(gpu, &cfg, f_mean, None).unwrap();
        let names: Vec<&str> = t.trainable().iter().map(|p| p.name.as_str()).collect();
        assert!(names.iter().all(|n| n.starts_with("depth_head.") || *n == "loss_weights"), "{names:?}");
        // Its fresh head starts at the training labels' geometric mean (in the canonical camera).
        assert!(t.fresh_head());
        t.init_output_depth(7.0).unwrap();
        let bias = &t.model().store.state_dict(gpu).unwrap()[odgpu::train::head_init::OUTPUT_BIAS];
        let want = (7.0f32 / 73.0).ln();
        assert!(bias.data.iter().all(|b| (b - want).abs() < 1e-5), "{:?} against {want}", bias.data);
        let sets: Vec<_> = cfg.train.iter().map(|d| d.load(&mut Vec::new()).unwrap()).collect();
        let g = odgpu::train::head_init::label_geometric_mean(&sets, f_mean, 80.0).unwrap().unwrap();
        let run = root.join("run");
        let said = std::cell::RefCell::new(Vec::new());
        train(gpu, &Comm::solo(), &cfg, &run, false, &no_stop(), &|m| said.borrow_mut().push(m.to_string())).unwrap();
        let start = format!("fresh head: its output starts at {g:.2} m");
        assert!(said.borrow().iter().any(|m| m.starts_with(&start)), "{start} not in {:?}", said.borrow());
        let trained = tensors(&run.join("checkpoint.safetensors"));
        let saved = odgpu::model::load::open(&run.join("checkpoint.safetensors"), &Default::default()).unwrap();
        assert_eq!(saved.trained_input_size(), Some(cfg.crop.0.min(cfg.crop.1)), "infer's default input");
        for (k, v) in &host {
            if k.starts_with("pretrained.") {
                assert_eq!(&trained[k], &v.data, "frozen {k} changed");
            }
        }
    });
}

/// Copies the folder `from` to `to`, files and subfolders.
fn copy_tree(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

#[test]
fn a_default_run_folder_moved_elsewhere_resumes_to_the_same_weights() {
    // The default run (synthetic data generated into the run's own data/, a small layout), one
    // epoch; a copy of the folder in another place, the original removed, resumes to the very
    // weights the original's own resume gave: config.json names the run's data relative to it.
    let root = std::env::temp_dir().join(format!("odgpu-moved-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (run, moved) = (root.join("here/run"), root.join("elsewhere/run-copy"));
    let odgpu = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu")).args(args).output().unwrap();
        assert!(o.status.success(), "odgpu {args:?}: {}", String::from_utf8_lossy(&o.stderr));
    };
    let small = ["--sequences", "1", "--frames", "2", "--val-sequences", "1", "--val-frames", "1"];
    let first = [&["train", "--out", run.to_str().unwrap(), "--epochs", "1", "--crop", "84x112"][..], &small].concat();
    odgpu(&first);
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    for spec in config["train"].as_array().unwrap().iter().chain(config["val"].as_array().unwrap()) {
        let path = spec["path"].as_str().unwrap();
        assert!(path.starts_with("data/"), "config.json stores {path}, not a path relative to the run");
    }
    copy_tree(&run, &moved);
    odgpu(&["train", "--out", run.to_str().unwrap(), "--resume", "--epochs", "2"]);
    let weights = |p: &std::path::Path| {
        let opt = odgpu::model::weights::read_safetensors(&p.join("optimizer.safetensors")).unwrap();
        assert_eq!(opt.metadata["epoch"], "2", "{:?}", opt.metadata);
        let sd = odgpu::model::weights::read_safetensors(&p.join("checkpoint.safetensors")).unwrap();
        sd.tensors.into_iter().map(|(k, t)| (k, t.data)).collect::<Vec<_>>()
    };
    let unmoved = weights(&run);
    std::fs::remove_dir_all(root.join("here")).unwrap();
    odgpu(&["train", "--out", moved.to_str().unwrap(), "--resume", "--epochs", "2"]);
    assert!(weights(&moved) == unmoved, "the moved run's weights differ from the unmoved run's");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_resume_finds_its_training_data_at_a_new_path_and_refuses_other_files() {
    // A run on data outside its folder; the data moved: --resume with the same command and the
    // new --data paths continues, checked against config.json's listing of the files (names,
    // sizes, focal lengths), and refuses the moved data once one of its files has changed.
    let root = std::env::temp_dir().join(format!("odgpu-data-moved-{}", std::process::id()));
    let specs = with_gpu(|gpu| tiny_data(gpu, &root).0);
    let run = root.join("run");
    let args = |data_root: &std::path::Path, epochs: &str| {
        let mut v: Vec<String> =
            ["train", "--out", run.to_str().unwrap(), "--model", "tiny", "--crop", "84x112", "--batch", "2"]
                .iter()
                .map(|s| s.to_string())
                .collect();
        for s in &specs {
            let moved = data_root.join(s.path.file_name().unwrap());
            v.extend(["--data".into(), format!("{}:{}", moved.display(), s.supervision)]);
            v.extend(["--val".into(), format!("{}:{}", moved.display(), s.supervision)]);
        }
        v.extend(["--micro-batch", "1", "--epochs", epochs].iter().map(|s| s.to_string()));
        v
    };
    let odgpu = |a: Vec<String>| std::process::Command::new(env!("CARGO_BIN_EXE_odgpu")).args(a).output().unwrap();
    let (old_place, new_place) = (root.join("data"), root.join("moved/data"));
    let o = odgpu(args(&old_place, "1"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["train_files"].as_array().unwrap().len(), specs.len(), "{config}");
    copy_tree(&old_place, &new_place);
    std::fs::remove_dir_all(&old_place).unwrap();
    // One image changed (a byte more): not the data the run was trained on.
    let seq = new_place.join(specs[1].path.file_name().unwrap());
    let image = std::fs::read_dir(seq.join("image_02/data")).unwrap().next().unwrap().unwrap().path();
    let bytes = std::fs::read(&image).unwrap();
    std::fs::write(&image, [&bytes[..], &[0u8]].concat()).unwrap();
    let mut resume = args(&new_place, "2");
    resume.push("--resume".into());
    let o = odgpu(resume.clone());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("its files differ from those"), "{stderr}");
    assert!(stderr.contains(&specs[1].path.file_name().unwrap().to_string_lossy().to_string()), "{stderr}");
    std::fs::write(&image, &bytes).unwrap();
    let o = odgpu(resume);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(lines.lines().last().unwrap()).unwrap();
    assert_eq!(last["epoch"], 2);
    std::fs::remove_dir_all(&root).ok();
}
