//! One candidate configuration of one kernel: which candidates there are, and what the tuner's
//! child process does with one (`odgpu tune-candidate`): run the candidate on a small awkward
//! case against the CPU reference, then time it on each of the model's shapes.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use crate::gpu::{Gpu, Tensor};
use crate::kernels::matmul::{self, MatmulShape};
use crate::kernels::matmul_tile;
use crate::kernels::{attention, conv2d};
use crate::reference;
use crate::tiles::{Config, Tunable, TunedKernel, TunedTiles};

/// The test hook `kernel:config` (e.g. `gemm:16x1`): that candidate's result is corrupted
/// before its check, as a wrong kernel's would be, so that a test sees the tuner refuse it.
pub const WRONG_HOOK_ENV: &str = "ODGPU_TUNE_TEST_WRONG";
/// The test hook `kernel:config`: that candidate reports half its measured times and a compile
/// peak 100 GB higher than it took, so that a test sees the tuner leave a fast tile out for the
/// memory its compile takes.
pub const HEAVY_HOOK_ENV: &str = "ODGPU_TUNE_TEST_HEAVY";
const HEAVY_HOOK_MB: u64 = 100_000;

/// What the kernel plan runs for shape key `key` without a tuning file.
pub fn plan_default(gpu: &Gpu, kernel: TunedKernel, key: usize) -> Config {
    let plan = gpu.tiles.plan();
    match kernel {
        TunedKernel::Gemm => {
            let (r, c) = matmul_tile::plan_gemm_tile_for(gpu, key);
            Config::Tile(r, c)
        }
        TunedKernel::Conv => Config::Tile(plan.conv_tile.0, plan.conv_tile.1),
        TunedKernel::Attention => Config::Rows(plan.attention_rows),
        TunedKernel::AttentionBackward => {
            let groups = gpu.subgroup_size.map_or(1, |sg| (key as u32 / 4 / sg).max(1));
            Config::Rows(plan.attention_backward_rows(groups))
        }
        TunedKernel::PortableGemm => Config::Tiled(plan.tiled_tile),
    }
}

/// The plan's configuration for shapes not tuned: the GEMM's before its narrowing, the others'
/// at `key` (the first shape's).
pub fn plan_default_any(gpu: &Gpu, kernel: TunedKernel, key: usize) -> Config {
    match kernel {
        TunedKernel::Gemm => Config::Tile(gpu.tiles.plan().gemm_tile.0, gpu.tiles.plan().gemm_tile.1),
        k => plan_default(gpu, k, key),
    }
}

/// What runs for shape key `key` when the tuning file says `any` for every shape: the GEMM
/// narrows it where its column groups would leave columns idle.
pub fn runs_at(gpu: &Gpu, kernel: TunedKernel, any: Config, key: usize) -> Config {
    match (kernel, any) {
        (TunedKernel::Gemm, Config::Tile(r, c)) => {
            let (r, c) = matmul_tile::narrowed(gpu, (r, c), key);
            Config::Tile(r, c)
        }
        _ => any,
    }
}

/// One shape's time, as the child prints it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ShapeTime {
    pub shape: Tunable,
    pub ms: f64,
    /// The plan's time on the same shape, taken in turn with the candidate's.
    pub plan_ms: f64,
}

fn random(gpu: &Gpu, shape: &[usize], seed: u64) -> Result<(Tensor, Vec<f64>)> {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15).wrapping_add(1);
    let data: Vec<f64> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            // Rounded to f32 so the reference sees what the GPU sees.
            (((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5) as f64
        })
        .collect();
    let t = gpu.upload(shape, &data.iter().map(|&v| v as f32).collect::<Vec<_>>())?;
    Ok((t, data))
}

/// Compares the GPU's result with the reference: abs + rel * |ref|, naming the first mismatch.
fn compare(what: &str, got: &[f32], want: &[f64], abs: f64, rel: f64) -> Result<()> {
    if got.len() != want.len() {
        bail!("wrong: {what} gave {} values, the reference {}", got.len(), want.len());
    }
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g as f64 - w).abs();
        if !err.is_finite() || err > abs + rel * w.abs() {
            bail!("wrong: {what} element {i} is {g}, the CPU reference {w:.6} (tolerance {abs} + {rel} x |ref|)");
        }
    }
    Ok(())
}

/// Applies the test hook: the GPU result of the named candidate is corrupted.
fn hooked(kernel: TunedKernel, config: &Config, mut got: Vec<f32>) -> Vec<f32> {
    let hook = std::env::var(WRONG_HOOK_ENV).unwrap_or_default();
    if hook == format!("{}:{}", kernel.name(), config.text()) {
        if let Some(v) = got.first_mut() {
            *v += 1.0;
        }
    }
    got
}

/// Runs the candidate (installed as the tuned tile for every shape) on a small case whose sizes
/// are multiples of nothing in particular, against the CPU reference; and checks that the kernel
/// did run at the candidate (a case that took another path would check nothing).
pub fn check(gpu: &Gpu, kernel: TunedKernel, config: Config) -> Result<()> {
    gpu.set_profiling(true);
    let key = check_case(gpu, kernel, config);
    let used = gpu.tiles.tiles_used();
    gpu.set_profiling(false);
    let key = key?;
    let ran = used.iter().any(|(k, sk, c)| *k == kernel && *sk == key && c.starts_with(&format!("{} ", config.text())));
    if !ran {
        bail!("the check case did not run {} at {} (ran: {used:?})", kernel.name(), config.text());
    }
    Ok(())
}

/// The check itself; returns the shape key it ran.
fn check_case(gpu: &Gpu, kernel: TunedKernel, config: Config) -> Result<usize> {
    let (abs, rel) = (2e-4, 2e-4);
    match kernel {
        TunedKernel::Gemm | TunedKernel::PortableGemm => {
            let s = MatmulShape { trans_b: true, ..MatmulShape::new(45, 40, 52) };
            let (a, av) = random(gpu, &[s.m, s.k], 1)?;
            let (b, bv) = random(gpu, &[s.n, s.k], 2)?;
            let c = gpu.empty(&[s.m, s.n])?;
            if kernel == TunedKernel::Gemm {
                matmul::matmul_into(gpu, &s, &a, &b, None, &c, 1.0, false)?;
            } else {
                matmul::matmul_portable_into(gpu, &s, &a, &b, None, &c, 1.0, false)?;
            }
            let got = hooked(kernel, &config, gpu.to_vec(&c)?);
            compare("C", &got, &reference::matmul::matmul_forward(&s, &av, &bv, None), abs, rel)?;
            Ok(s.n)
        }
        TunedKernel::Conv => {
            let d = reference::conv::ConvDims {
                batch: 1,
                in_h: 13,
                in_w: 11,
                cin: 8,
                cout: 20,
                kh: 3,
                kw: 3,
                stride: 1,
                pad: 1,
            };
            let (x, xv) = random(gpu, &[1, d.in_h, d.in_w, d.cin], 3)?;
            let (w, wv) = random(gpu, &[3, 3, d.cin, d.cout], 4)?;
            let (b, bv) = random(gpu, &[d.cout], 5)?;
            let y = conv2d::conv2d_forward(gpu, &x, &w, Some(&b), 1, 1)?;
            let got = hooked(kernel, &config, gpu.to_vec(&y)?);
            compare("y", &got, &reference::conv::conv2d_forward(&d, &xv, &wv, Some(&bv)), abs, rel)?;
            Ok(d.cout)
        }
        TunedKernel::Attention | TunedKernel::AttentionBackward => {
            let d = reference::attention::Dims { batch: 1, tokens: 29, heads: 2, head_dim: 64 };
            let (qkv, qv) = random(gpu, &[1, d.tokens, 3 * d.heads * d.head_dim], 6)?;
            let (out, lse) = attention::attention_forward(gpu, &qkv, d.heads)?;
            if kernel == TunedKernel::Attention {
                let got = hooked(kernel, &config, gpu.to_vec(&out)?);
                compare("O", &got, &reference::attention::attention_forward(&d, &qv), abs, rel)?;
            } else {
                let (dout, dv) = random(gpu, out.shape(), 7)?;
                let dqkv = gpu.empty(qkv.shape())?;
                attention::attention_backward(gpu, &qkv, &out, &lse, &dout, d.heads, &dqkv, false)?;
                let got = hooked(kernel, &config, gpu.to_vec(&dqkv)?);
                compare("dqkv", &got, &reference::attention::attention_backward(&d, &qv, &dv), 1e-3, 1e-3)?;
            }
            Ok(d.head_dim)
        }
    }
}

/// The most resident memory one of the candidate's pipelines took to compile, in MB above the
/// process's before that compile: what the child measured, None where /proc does not say.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct CompileCost {
    pub peak_mb: Option<u64>,
}

impl CompileCost {
    /// Takes in the compiles the device measured from index `from` on.
    fn take(&mut self, gpu: &Gpu, from: usize) {
        for c in gpu.compiles().iter().skip(from) {
            if let Some(b) = c.peak_bytes {
                self.peak_mb = Some(self.peak_mb.unwrap_or(0).max(b >> 20));
            }
        }
    }
}

/// Median milliseconds of `reps` runs of `f` at the candidate's tiles and at the plan's, in
/// turn (A B A B ...) after a warm-up run of each, each run waited for. The plan's time taken in
/// the same process and the same seconds is what makes candidates comparable on a machine
/// whose speed drifts (this project's VM: 1.5x within minutes). The compiles of the candidate's
/// warm-up go into `cost` (the plan's are measured in the plan's own child).
fn time_ms(
    gpu: &Gpu,
    reps: usize,
    tiles: &TunedTiles,
    cost: &mut CompileCost,
    mut f: impl FnMut() -> Result<()>,
) -> Result<(f64, f64)> {
    let mut run = |t: &TunedTiles| -> Result<f64> {
        gpu.tiles.set_tuning(t.clone());
        let start = std::time::Instant::now();
        f()?;
        gpu.sync()?;
        Ok(start.elapsed().as_secs_f64() * 1e3)
    };
    let plan = TunedTiles::default();
    let compiled = gpu.compiles().len();
    run(tiles)?;
    cost.take(gpu, compiled);
    run(&plan)?;
    let (mut c, mut p) = (Vec::new(), Vec::new());
    for _ in 0..reps.max(1) {
        c.push(run(tiles)?);
        p.push(run(&plan)?);
    }
    gpu.tiles.set_tuning(tiles.clone());
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    Ok((median(c), median(p)))
}

/// Times the candidate (`tiles`) and the plan on one recorded shape.
pub fn time_shape(
    gpu: &Gpu,
    shape: &Tunable,
    reps: usize,
    tiles: &TunedTiles,
    cost: &mut CompileCost,
) -> Result<(f64, f64)> {
    match *shape {
        Tunable::Gemm { m, n, k } | Tunable::PortableGemm { m, n, k } => {
            let s = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, k) };
            let (a, _) = random(gpu, &[m, k], 1)?;
            let (b, _) = random(gpu, &[n, k], 2)?;
            let c = gpu.empty(&[m, n])?;
            let portable = matches!(shape, Tunable::PortableGemm { .. });
            time_ms(gpu, reps, tiles, cost, || match portable {
                false => matmul::matmul_into(gpu, &s, &a, &b, None, &c, 1.0, false),
                true => matmul::matmul_portable_into(gpu, &s, &a, &b, None, &c, 1.0, false),
            })
        }
        Tunable::Conv { batch, h, w, cin, cout, size, stride, pad } => {
            let (x, _) = random(gpu, &[batch, h, w, cin], 3)?;
            let (wt, _) = random(gpu, &[size, size, cin, cout], 4)?;
            let (b, _) = random(gpu, &[cout], 5)?;
            time_ms(gpu, reps, tiles, cost, || conv2d::conv2d_forward(gpu, &x, &wt, Some(&b), stride, pad).map(|_| ()))
        }
        Tunable::Attention { batch, tokens, heads, head_dim } => {
            let (qkv, _) = random(gpu, &[batch, tokens, 3 * heads * head_dim], 6)?;
            time_ms(gpu, reps, tiles, cost, || attention::attention_forward(gpu, &qkv, heads).map(|_| ()))
        }
        Tunable::AttentionBackward { batch, tokens, heads, head_dim } => {
            let (qkv, _) = random(gpu, &[batch, tokens, 3 * heads * head_dim], 6)?;
            let (out, lse) = attention::attention_forward(gpu, &qkv, heads)?;
            let (dout, _) = random(gpu, out.shape(), 7)?;
            let dqkv = gpu.empty(qkv.shape())?;
            time_ms(gpu, reps, tiles, cost, || {
                attention::attention_backward(gpu, &qkv, &out, &lse, &dout, heads, &dqkv, false)
            })
        }
    }
}

/// The shape key of the check case.
fn check_key(kernel: TunedKernel) -> usize {
    match kernel {
        TunedKernel::Gemm | TunedKernel::PortableGemm => 40,
        TunedKernel::Conv => 20,
        TunedKernel::Attention | TunedKernel::AttentionBackward => 64,
    }
}

/// The child's whole job: install the candidate for every shape key (as is: the GEMM's
/// narrowing applies to the plan and to untuned keys, not to a measured tile), check it, time it
/// on every shape; and measure what its pipelines took to compile (the check compiles the first
/// of them in a fresh process, as a user's first pass would).
pub fn run_candidate(
    gpu: &Gpu,
    kernel: TunedKernel,
    config: Config,
    shapes: &[Tunable],
    reps: usize,
) -> Result<(Vec<ShapeTime>, CompileCost)> {
    let mut tiles = TunedTiles::default();
    tiles.insert(kernel, Some(check_key(kernel)), config)?;
    for s in shapes.iter().filter(|s| s.kernel() == kernel) {
        tiles.insert(kernel, Some(s.key()), config)?;
    }
    gpu.tiles.set_tuning(tiles.clone());
    gpu.set_compile_watch(true);
    let mut cost = CompileCost::default();
    check(gpu, kernel, config)?;
    cost.take(gpu, 0);
    let mut times = shapes
        .iter()
        .filter(|s| s.kernel() == kernel)
        .map(|s| {
            let (ms, plan_ms) = time_shape(gpu, s, reps, &tiles, &mut cost)?;
            Ok(ShapeTime { shape: *s, ms, plan_ms })
        })
        .collect::<Result<Vec<_>>>()?;
    gpu.set_compile_watch(false);
    if std::env::var(HEAVY_HOOK_ENV).unwrap_or_default() == format!("{}:{}", kernel.name(), config.text()) {
        times.iter_mut().for_each(|t| t.ms *= 0.5);
        cost.peak_mb = Some(cost.peak_mb.unwrap_or(0) + HEAVY_HOOK_MB);
    }
    Ok((times, cost))
}
