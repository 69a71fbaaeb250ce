//! `odgpu bench infer`: time per image and peak GPU memory of a randomly initialised preset,
//! the encoder and the head measured separately.

use std::time::Instant;

use anyhow::Result;

use crate::autograd::Graph;
use crate::gpu::CompileStat;
use crate::gpu::{Gpu, HostCounts};
use crate::model::{DepthAnything, ModelConfig, OutputKind};

pub struct InferBench {
    pub preset: String,
    pub height: usize,
    pub width: usize,
    pub params: usize,
    /// Median seconds over the timed runs.
    pub encoder_s: f64,
    pub head_s: f64,
    /// Peak bytes of live buffers (tensors) and the staging textures held, per part.
    pub encoder_peak: u64,
    pub head_peak: u64,
    pub weights_bytes: u64,
    pub texture_bytes: u64,
    /// Of those, bytes in textures alive after the runs (the weights' staged operands).
    pub texture_weight_bytes: u64,
    /// The most bytes of textures in use at once.
    pub texture_peak_bytes: u64,
    /// Bytes the buffer pool holds after the runs, in use or free.
    pub buffer_bytes: u64,
    /// Bytes of weight buffers freed because their GEMMs read them from textures
    /// (`hold_weights_as_textures`, as `odgpu infer` runs).
    pub released_bytes: u64,
    /// wgpu's allocations and the memory blocks its allocator reserved, after the runs.
    pub allocator: Option<(u64, u64)>,
    /// Peak resident memory of the process before the model was built and after the runs.
    pub rss_before: Option<u64>,
    pub rss_peak: Option<u64>,
    /// The peak by the end of loading: the model built and its weights staged, before a pass
    /// (what `odgpu infer` holds before its first image; before it, the weights' host copy).
    pub rss_loaded: Option<u64>,
    /// The first (compiling) run's total.
    pub first_s: f64,
    /// Pipelines the device made by the end (every one the runs used).
    pub pipelines: usize,
    /// Each pipeline's compile (the driver's time and peak resident memory), in the order made.
    pub compiles: Vec<CompileStat>,
    /// With `profile`: (kernel, dispatches, seconds) of one more run, each dispatch waited for.
    pub kernels: Vec<(&'static str, u32, f64)>,
    /// With `profile`: the configuration each tuned kernel ran at (kernel, shape key, tile and
    /// where it came from: the tuning file or the plan).
    pub tiles: Vec<(crate::tiles::TunedKernel, usize, String)>,
    /// What one whole forward pass and the depth's readback asked of the host (no timing syncs
    /// in between, as `odgpu infer` runs it).
    pub host: HostCounts,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

pub fn bench_infer(
    gpu: &Gpu,
    preset: &str,
    height: usize,
    width: usize,
    reps: usize,
    profile: bool,
) -> Result<InferBench> {
    let cfg = ModelConfig::preset(preset, OutputKind::Metric { max_depth: 80.0 })?;
    let p = cfg.encoder.patch;
    if !height.is_multiple_of(p) || !width.is_multiple_of(p) || height == 0 || width == 0 {
        anyhow::bail!("--size/--width must be positive multiples of {p}, got {height}x{width}");
    }
    let rss_before = super::peak_rss_bytes();
    // Every pipeline the model's building and first run make, measured one by one.
    gpu.set_compile_watch(true);
    // As `odgpu infer` builds a checkpoint (`Checkpoint::into_inference_model`).
    let model = DepthAnything::random_with(gpu, &cfg, 1, true)?;
    gpu.sync()?;
    let (weights_bytes, released_bytes) = model.store.bytes();
    gpu.trace_mark("built");
    let rss_loaded = super::peak_rss_bytes();
    let image: Vec<f32> = (0..3 * height * width).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    let x = gpu.upload(&[1, 3, height, width], &image)?;
    let (ph, pw) = (height / p, width / p);
    let mut enc = Vec::new();
    let mut head = Vec::new();
    let (mut encoder_peak, mut head_peak) = (0, 0);
    let mut first_s = 0.0;
    for rep in 0..reps + 1 {
        let g = Graph::no_grad(gpu);
        let xv = g.constant(x.clone());
        gpu.sync()?;
        gpu.reset_peak_memory();
        let base = gpu.memory().1;
        let t0 = Instant::now();
        gpu.trace_mark(&format!("pass {rep} encoder"));
        let taps = model.pretrained.forward_taps(&g, &xv)?;
        gpu.sync()?;
        let t1 = Instant::now();
        gpu.trace_mark(&format!("pass {rep} head"));
        encoder_peak = encoder_peak.max(gpu.memory().1 - base);
        gpu.reset_peak_memory();
        let base = gpu.memory().1;
        // As `odgpu infer` runs it (`DepthAnything::predict`).
        let depth = model.depth_head.forward_depth(&g, taps, ph, pw, p)?;
        let depth = gpu.to_vec(&depth.value)?;
        let t2 = Instant::now();
        head_peak = head_peak.max(gpu.memory().1 - base);
        if depth.iter().any(|v| !v.is_finite()) {
            anyhow::bail!("bench infer: the random model produced a non-finite depth");
        }
        if rep == 0 {
            gpu.set_compile_watch(false);
            first_s = (t2 - t0).as_secs_f64();
        } else {
            enc.push((t1 - t0).as_secs_f64());
            head.push((t2 - t1).as_secs_f64());
        }
    }
    let before = gpu.host_counts();
    {
        let g = Graph::no_grad(gpu);
        let depth = model.predict(&g, &g.constant(x.clone()))?;
        gpu.to_vec(&depth.value)?;
    }
    let host = gpu.host_counts().since(&before);
    let mut kernels = Vec::new();
    let mut tiles = Vec::new();
    if profile {
        gpu.set_profiling(true);
        let g = Graph::no_grad(gpu);
        let depth = model.predict(&g, &g.constant(x.clone()))?;
        gpu.to_vec(&depth.value)?;
        kernels = gpu.profile();
        tiles = gpu.tiles.tiles_used();
        gpu.set_profiling(false);
    }
    Ok(InferBench {
        preset: preset.to_string(),
        height,
        width,
        params: model.parameter_count(),
        encoder_s: median(enc),
        head_s: median(head),
        encoder_peak,
        head_peak,
        weights_bytes,
        texture_bytes: gpu.texture_bytes(),
        texture_weight_bytes: gpu.texture_live_bytes(),
        texture_peak_bytes: gpu.texture_peak_bytes(),
        buffer_bytes: gpu.memory().0,
        released_bytes,
        allocator: gpu.allocator_bytes(),
        rss_before,
        rss_peak: super::peak_rss_bytes(),
        rss_loaded,
        first_s,
        pipelines: gpu.pipeline_count(),
        compiles: gpu.compiles(),
        kernels,
        tiles,
        host,
    })
}
