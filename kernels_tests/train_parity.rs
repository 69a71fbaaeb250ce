//! One training step against PyTorch's (tools/make_train_step_fixture.py, float64): the loss, the
//! gradient of every trainable tensor and of the loss weights, the clipped gradients' AdamW
//! moments and the weights after the step; and the head fitting one fixed batch.

use std::path::{Path, PathBuf};

use odgpu::data::dataset::mean_focal;
use odgpu::model::weights::read_safetensors;
use odgpu::train::loader::{make_batch, Batch};
use odgpu::train::{AugmentMode, DataSpec, LossKind, LrSchedule, SilogForm, TrainConfig, Trainer};

use crate::common::with_gpu;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/fixtures/train_step")
}

/// The step the fixture computes: the paper's loss with learnt weights, no augmentation, the
/// whole 56x70 image, one batch of both samples, the last encoder block unfrozen.
fn config(unfreeze_last: usize) -> TrainConfig {
    let d = fixture();
    let spec = |f: &str, kind: &str| DataSpec { path: d.join(f), supervision: kind.into() };
    TrainConfig {
        train: vec![spec("street.txt", "dense"), spec("orchard.txt", "sparse")],
        val: vec![spec("street.txt", "dense")],
        model: d.join("model.safetensors").to_string_lossy().into(),
        max_depth: 80.0,
        loss: LossKind::Consistency,
        silog: SilogForm::Paper,
        loss_weights: Default::default(),
        con_max_depth: None,
        lr: 1e-3,
        weight_decay: 0.01,
        t_max: 1.0,
        eta_min: 1e-8,
        lr_schedule: LrSchedule::Epoch,
        warmup_steps: 0,
        clip: 1.0,
        batch: 2,
        micro_batch: 2,
        epochs: 1,
        crop: (56, 70),
        augment: AugmentMode::None,
        seed: 0,
        unfreeze_last,
        threads: 1,
        save_every: 0,
        train_files: Vec::new(),
    }
}

/// The fixture's batch through odgpu's own loader (labels into the mean canonical camera).
fn batch(cfg: &TrainConfig) -> (Batch, f64) {
    let sets: Vec<_> = cfg.train.iter().map(|d| d.load(&mut Vec::new()).unwrap()).collect();
    let f_mean = mean_focal(&sets).unwrap();
    let b = make_batch(&sets, &[(0, 0), (1, 0)], &cfg.augment.augment(cfg.crop), f_mean, 0);
    assert!(b.skipped.is_empty(), "{:?}", b.skipped);
    assert_eq!((b.size, b.has_dense.as_slice()), (2, [true, false].as_slice()));
    (b, f_mean)
}

/// |got - want| <= tol * max|want| for every element, printing the first mismatches.
fn assert_scaled(what: &str, got: &[f32], want: &[f32], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0f64, |m, v| m.max(v.abs() as f64));
    assert!(scale > 0.0, "{what}: the reference is all zeros, which tests nothing");
    let bad: Vec<String> = got
        .iter()
        .zip(want)
        .enumerate()
        .filter(|(_, (g, w))| ((**g - **w) as f64).abs() > tol * scale)
        .take(5)
        .map(|(i, (g, w))| format!("[{i}] {g} vs {w}"))
        .collect();
    assert!(bad.is_empty(), "{what}: off by more than {tol} x {scale:.3e}: {}", bad.join(", "));
}

#[test]
fn one_training_step_equals_pytorch_s() {
    with_gpu(|gpu| {
        let want = read_safetensors(&fixture().join("expected.safetensors")).unwrap();
        let w = |k: &str| &want.tensors.get(k).unwrap_or_else(|| panic!("fixture has no {k}")).data;
        let cfg = config(1);
        let (b, f_mean) = batch(&cfg);
        assert_eq!(f_mean, 240.0, "the mean of focal lengths 300 and 180");
        let mut t = Trainer::new(gpu, &cfg, f_mean, None).unwrap();

        let loss = t.micro_step(&b, 1.0).unwrap();
        let loss_ref = w("loss")[0] as f64;
        assert!((loss - loss_ref).abs() <= 1e-4 * loss_ref, "loss {loss} vs PyTorch {loss_ref}");

        // Every trainable tensor's gradient, within 1e-3 of its largest element. The same
        // tensors have one: all of the head and the last block but the unused
        // refinenet4.resConfUnit1 (refinenet4 has no skip input), in PyTorch as here.
        let grads = t.model().store.grad_dict(gpu).unwrap();
        let with_grad: Vec<String> = grads.keys().cloned().collect();
        let expected: Vec<String> = want
            .tensors
            .keys()
            .filter_map(|k| k.strip_prefix("grad."))
            .filter(|k| *k != "loss_weights")
            .map(String::from)
            .collect();
        assert_eq!(with_grad, expected, "the tensors with a gradient");
        assert!(with_grad.iter().any(|n| n.starts_with("pretrained.blocks.3.")), "the unfrozen block trains");
        let trainable: Vec<String> =
            t.trainable().iter().map(|p| p.name.clone()).filter(|n| n != "loss_weights").collect();
        assert_eq!(trainable.len(), with_grad.len() + 4, "the four unused tensors are trainable too");
        for name in &with_grad {
            assert_scaled(&format!("grad {name}"), &grads[name].data, w(&format!("grad.{name}")), 1e-3);
        }
        let gw = gpu.to_vec(t.loss_weights().grad.borrow().as_ref().unwrap()).unwrap();
        assert_scaled("grad loss_weights", &gw, w("grad.loss_weights"), 1e-4);

        // Clipping at global norm 1 (the loss weights' gradient counted), then AdamW.
        let norm = t.clip_gradients().unwrap() as f64;
        let norm_ref = w("grad_norm")[0] as f64;
        assert!((norm - norm_ref).abs() <= 1e-4 * norm_ref, "gradient norm {norm} vs PyTorch {norm_ref}");
        let coef = w("clip_coef")[0];
        assert!(coef < 1.0, "the fixture's step clips");
        let before = t.model().store.state_dict(gpu).unwrap();
        t.update(cfg.lr).unwrap();
        let after = t.model().store.state_dict(gpu).unwrap();
        for name in &with_grad {
            let g: Vec<f32> = w(&format!("grad.{name}")).iter().map(|v| v * coef).collect();
            let (m, v) = t.moments(name).unwrap();
            let m = t.model().store.to_torch(gpu, name, m).unwrap();
            let v = t.model().store.to_torch(gpu, name, v).unwrap();
            let m_ref: Vec<f32> = g.iter().map(|x| 0.1 * x).collect();
            let v_ref: Vec<f32> = g.iter().map(|x| 0.001 * x * x).collect();
            assert_scaled(&format!("AdamW m of {name}"), &m.data, &m_ref, 1e-3);
            assert_scaled(&format!("AdamW v of {name}"), &v.data, &v_ref, 2e-3);
            // A first AdamW step moves each weight by lr * g / (|g| + eps) (plus the decay): about
            // lr times the sign of g wherever g is not tiny. Where |g| is above 2e-3 of the
            // largest, the gradient tolerance above fixes the sign and the weights must agree to
            // float32 rounding; below it the signs may differ, and the step is at most lr.
            let a_ref = w(&format!("after.{name}"));
            let (got, w0) = (&after[name].data, &before[name].data);
            let gmax = g.iter().fold(0f32, |m, x| m.max(x.abs()));
            for i in 0..g.len() {
                let tol = if g[i].abs() > 2e-3 * gmax { 1e-6 + 1e-5 * a_ref[i].abs() } else { 2.0 * cfg.lr };
                assert!(
                    (got[i] - a_ref[i]).abs() <= tol,
                    "{name}[{i}] after the step: {} vs PyTorch {} (before {}, g {})",
                    got[i],
                    a_ref[i],
                    w0[i],
                    g[i]
                );
            }
        }
        let lw = gpu.to_vec(&t.loss_weights().value).unwrap();
        assert_scaled("loss weights after the step", &lw, w("after.loss_weights"), 1e-6);
        // The frozen encoder did not move, nor (as in PyTorch's AdamW, which skips a tensor
        // without a gradient, weight decay included) the unused tensors.
        for (name, v) in &before {
            if !with_grad.contains(name) {
                assert_eq!(v.data, after[name].data, "{name} has no gradient but changed");
            }
        }
    });
}

#[test]
fn the_head_fits_one_fixed_batch() {
    with_gpu(|gpu| {
        let cfg = TrainConfig { loss: LossKind::SparseDense, ..config(0) };
        let (b, f_mean) = batch(&cfg);
        let mut t = Trainer::new(gpu, &cfg, f_mean, None).unwrap();
        let mut losses = Vec::new();
        for _ in 0..STEPS {
            losses.push(t.micro_step(&b, 1.0).unwrap());
            t.optimizer_step(cfg.lr).unwrap();
        }
        let (first, last) = (losses[0], *losses.last().unwrap());
        eprintln!("fit one batch: loss {first:.4} -> {last:.4} in {STEPS} steps");
        assert!(last < FRACTION * first, "the loss fell from {first} to only {last} in {STEPS} steps: {losses:?}");
    });
}

const STEPS: usize = 60;
const FRACTION: f64 = 0.05;

/// The sparse arm (the paper's baseline) never reads the stereo maps: its loss on the fixture's
/// batch stays the same when the street sample's dense labels change, and the sparse+dense
/// control's loss moves with them.
#[test]
fn the_sparse_arm_never_reads_the_stereo_maps() {
    with_gpu(|gpu| {
        let (mut b, f_mean) = batch(&config(0));
        let loss = |kind: LossKind, b: &Batch| {
            let t = Trainer::new(gpu, &TrainConfig { loss: kind, ..config(0) }, f_mean, None).unwrap();
            let g = odgpu::autograd::Graph::new(gpu);
            gpu.to_vec(&t.loss(&g, b, 1.0).unwrap().value).unwrap()[0]
        };
        let (sparse, both) = (loss(LossKind::Sparse, &b), loss(LossKind::SparseDense, &b));
        assert!(sparse.is_finite() && both.is_finite() && sparse != both, "sparse {sparse}, sparse+dense {both}");
        // The street sample's stereo labels, halved where they are set.
        let n = b.height * b.width;
        assert!(b.dense[..n].iter().any(|d| *d > 0.0), "the fixture's street sample has no dense label");
        b.dense[..n].iter_mut().for_each(|d| *d *= 0.5);
        assert_eq!(loss(LossKind::Sparse, &b), sparse);
        let moved = loss(LossKind::SparseDense, &b);
        assert!((moved - both).abs() > 1e-3 * both.abs(), "sparse+dense {both} -> {moved} with other dense labels");
    });
}
