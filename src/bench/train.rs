//! `odgpu bench train`: the time of one training step of a random preset, split into the forward
//! pass (frozen encoder, recorded head, losses), the backward pass and the optimiser update, with
//! the peak GPU memory; the batch is synthetic (random images, sparse and dense labels).

use std::time::Instant;

use anyhow::{bail, Result};

use crate::autograd::Graph;
use crate::gpu::Gpu;
use crate::rng::Rng;
use crate::train::loader::Batch;
use crate::train::{DataSpec, LossKind, TrainConfig, Trainer};

pub struct TrainBench {
    pub preset: String,
    pub crop: (usize, usize),
    pub micro_batch: usize,
    pub unfreeze_last: usize,
    /// Parameters that train (head, unfrozen blocks, loss weights).
    pub trainable: usize,
    /// Median seconds per micro-batch over the timed steps.
    pub forward_s: f64,
    pub backward_s: f64,
    pub optimizer_s: f64,
    /// Peak bytes of live buffers during one micro-batch's forward and backward, above the weights.
    pub peak: u64,
    pub weights_bytes: u64,
    /// With `profile`: (kernel, dispatches, seconds) of one more step, each dispatch waited for.
    pub kernels: Vec<(&'static str, u32, f64)>,
    /// With `profile`: the configuration each tuned kernel ran at (kernel, shape key, tile and
    /// where it came from: the tuning file or the plan).
    pub tiles: Vec<(crate::tiles::TunedKernel, usize, String)>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// A batch with random images, sparse labels on about 5 % of the pixels for every sample and
/// dense labels for every other sample (as a mix of street and orchard images would have).
fn synthetic_batch(size: usize, h: usize, w: usize, seed: u64) -> Batch {
    let mut rng = Rng::new(seed);
    let plane = h * w;
    let images = (0..size * 3 * plane).map(|_| rng.uniform() as f32 * 4.0 - 2.0).collect();
    let mut sparse = vec![0.0; size * plane];
    let mut dense = vec![0.0; size * plane];
    for b in 0..size {
        for i in 0..plane {
            let depth = 2.0 + 40.0 * (i / w) as f32 / h as f32;
            if rng.uniform() < 0.05 {
                sparse[b * plane + i] = depth;
            }
            if b % 2 == 0 {
                dense[b * plane + i] = depth;
            }
        }
    }
    Batch {
        size,
        height: h,
        width: w,
        images,
        sparse,
        dense,
        has_dense: (0..size).map(|b| b % 2 == 0).collect(),
        focal: vec![700.0; size],
        skipped: Vec::new(),
    }
}

pub fn bench_train(
    gpu: &Gpu,
    preset: &str,
    crop: (usize, usize),
    micro_batch: usize,
    unfreeze_last: usize,
    reps: usize,
    profile: bool,
) -> Result<TrainBench> {
    if micro_batch == 0 || !crop.0.is_multiple_of(14) || !crop.1.is_multiple_of(14) || crop.0 == 0 || crop.1 == 0 {
        bail!("bench train: --micro-batch must be positive and --crop {}x{} positive multiples of 14", crop.0, crop.1);
    }
    let cfg = TrainConfig {
        train: Vec::<DataSpec>::new(),
        val: Vec::new(),
        model: preset.to_string(),
        max_depth: 80.0,
        loss: LossKind::Consistency,
        silog: Default::default(),
        loss_weights: Default::default(),
        con_max_depth: None,
        lr: 1e-5,
        weight_decay: 0.01,
        t_max: 35.0,
        eta_min: 1e-8,
        lr_schedule: crate::train::LrSchedule::Epoch,
        warmup_steps: 0,
        clip: 1.0,
        batch: micro_batch,
        micro_batch,
        epochs: 1,
        crop,
        augment: Default::default(),
        seed: 1,
        unfreeze_last,
        threads: 1,
        save_every: 0,
        train_files: Vec::new(),
    };
    if !crate::model::config::PRESETS.contains(&preset) {
        bail!("bench train: '{preset}' is not a preset ({})", crate::model::config::PRESETS.join(", "));
    }
    let mut t = Trainer::new(gpu, &cfg, 700.0, None)?;
    gpu.sync()?;
    let weights_bytes = gpu.memory().1;
    let batch = synthetic_batch(micro_batch, crop.0, crop.1, 7);
    let (mut fwd, mut bwd, mut opt) = (Vec::new(), Vec::new(), Vec::new());
    let mut peak = 0;
    // One untimed step first: it compiles the pipelines.
    for rep in 0..reps + 1 {
        gpu.sync()?;
        gpu.reset_peak_memory();
        let base = gpu.memory().1;
        let t0 = Instant::now();
        let g = Graph::new(gpu);
        let total = t.loss(&g, &batch, 1.0)?;
        let value = gpu.to_vec(&total.value)?[0];
        let t1 = Instant::now();
        if !value.is_finite() {
            bail!("bench train: the random model's loss is {value}");
        }
        g.backward(&total)?;
        drop(g);
        gpu.sync()?;
        let t2 = Instant::now();
        peak = peak.max(gpu.memory().1 - base);
        t.optimizer_step(1e-5)?;
        gpu.sync()?;
        let t3 = Instant::now();
        if rep > 0 {
            fwd.push((t1 - t0).as_secs_f64());
            bwd.push((t2 - t1).as_secs_f64());
            opt.push((t3 - t2).as_secs_f64());
        }
    }
    let mut kernels = Vec::new();
    let mut tiles = Vec::new();
    if profile {
        gpu.set_profiling(true);
        let g = Graph::new(gpu);
        let total = t.loss(&g, &batch, 1.0)?;
        g.backward(&total)?;
        drop(g);
        t.optimizer_step(1e-5)?;
        gpu.sync()?;
        kernels = gpu.profile();
        tiles = gpu.tiles.tiles_used();
        gpu.set_profiling(false);
    }
    Ok(TrainBench {
        preset: preset.to_string(),
        crop,
        micro_batch,
        unfreeze_last,
        trainable: t.trainable().iter().map(|p| p.value.numel()).sum(),
        forward_s: median(fwd),
        backward_s: median(bwd),
        optimizer_s: median(opt),
        peak,
        weights_bytes,
        kernels,
        tiles,
    })
}
