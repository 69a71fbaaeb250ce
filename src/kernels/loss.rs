//! Launchers for shaders/loss.wgsl. The losses are per sample: a batch of `samples` images gives
//! `samples` SiLog losses, and loss_combine averages the paper's per-sample total over the batch.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::{ensure_numel, ensure_u32, flag, grid_1d};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    n: u32,
    variant: u32,
    accumulate: u32,
    samples: u32,
    min_depth: f32,
    max_depth: f32,
    lambda: f32,
    _pad1: f32,
}

/// Which SiLog formula.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SilogVariant {
    /// The paper's: sum(d^2)/(2n) - lambda * sum(d)^2/(2n^2).
    Paper,
    /// Depth Anything V2's: sqrt(mean(d^2) - lambda * mean(d)^2).
    Sqrt,
}

#[derive(Clone, Copy, Debug)]
pub struct SilogConfig {
    pub variant: SilogVariant,
    pub lambda: f32,
    pub min_depth: f32,
    pub max_depth: f32,
}

impl SilogConfig {
    fn params(&self, n: usize, samples: usize, accumulate: bool) -> Result<Params> {
        Ok(Params {
            n: ensure_u32("silog", n)?,
            variant: match self.variant {
                SilogVariant::Paper => 0,
                SilogVariant::Sqrt => 1,
            },
            accumulate: flag(accumulate),
            samples: ensure_u32("silog samples", samples)?,
            min_depth: self.min_depth,
            max_depth: self.max_depth,
            lambda: self.lambda,
            _pad1: 0.0,
        })
    }
}

/// At most this many partial sums per sample.
const PARTIALS: usize = 256;

/// The batch's sample count, checked against the pixel count.
fn pixels_per_sample(what: &str, pred: &Tensor, samples: usize) -> Result<usize> {
    if samples == 0 || !pred.numel().is_multiple_of(samples) {
        bail!("{what}: {} predictions do not split into {samples} samples", pred.numel());
    }
    Ok(pred.numel() / samples)
}

/// Per-sample stats [4, samples] = rows (loss, valid pixels, sum d, sum d^2) for a prediction
/// whose leading dimension is the sample; `stats.prefix(samples)` is the per-sample loss.
pub fn silog_forward(gpu: &Gpu, pred: &Tensor, gt: &Tensor, cfg: &SilogConfig, samples: usize) -> Result<Tensor> {
    ensure_numel("silog_forward gt", gt, pred.numel())?;
    let per = pixels_per_sample("silog_forward", pred, samples)?;
    let groups = per.div_ceil(256).clamp(1, PARTIALS);
    let partials = gpu.empty(&[samples, groups, 4])?;
    let p = cfg.params(pred.numel(), samples, false)?;
    gpu.dispatch(
        &KernelKey::new("loss", "silog_partials"),
        bytemuck::bytes_of(&p),
        &[pred.ro(1), gt.ro(2), partials.rw(3)],
        [groups as u32, samples as u32, 1],
    )?;
    let stats = gpu.empty(&[4, samples])?;
    let p = cfg.params(groups, samples, false)?;
    gpu.dispatch(
        &KernelKey::new("loss", "silog_final"),
        bytemuck::bytes_of(&p),
        &[partials.ro(4), stats.rw(5)],
        [samples as u32, 1, 1],
    )?;
    Ok(stats)
}

/// Writes (or adds) dpred = dloss[b] * dL_b/dpred for each sample b, reading the forward's stats.
#[allow(clippy::too_many_arguments)]
pub fn silog_backward(
    gpu: &Gpu,
    pred: &Tensor,
    gt: &Tensor,
    stats: &Tensor,
    dloss: &Tensor,
    cfg: &SilogConfig,
    dpred: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let samples = dloss.numel();
    pixels_per_sample("silog_backward", pred, samples)?;
    ensure_numel("silog_backward gt", gt, pred.numel())?;
    ensure_numel("silog_backward dpred", dpred, pred.numel())?;
    ensure_numel("silog_backward stats", stats, 4 * samples)?;
    let p = cfg.params(pred.numel(), samples, accumulate)?;
    gpu.dispatch(
        &KernelKey::new("loss", "silog_backward"),
        bytemuck::bytes_of(&p),
        &[pred.ro(1), gt.ro(2), stats.ro(6), dloss.ro(7), dpred.rw(8)],
        grid_1d(pred.numel(), 256),
    )
}

fn combine_params(samples: usize, has_dense: bool) -> Result<Params> {
    Ok(Params {
        n: has_dense as u32,
        variant: 0,
        accumulate: 0,
        samples: ensure_u32("loss_combine samples", samples)?,
        min_depth: 0.0,
        max_depth: 0.0,
        lambda: 0.0,
        _pad1: 0.0,
    })
}

fn check_combine(ls: &Tensor, dense_stats: Option<&Tensor>, w: &Tensor) -> Result<usize> {
    let samples = ls.numel();
    if samples == 0 {
        bail!("loss_combine: no samples");
    }
    if let Some(d) = dense_stats {
        ensure_numel("loss_combine dense stats", d, 4 * samples)?;
    }
    ensure_numel("loss_combine weights", w, 3)?;
    Ok(samples)
}

/// The mean over samples of alpha ls + beta ld + gamma ((ls - ld) / (ls + ld + 1e-6))^2, or of
/// alpha ls for samples without valid dense depth; `dense_stats` is the dense SiLog's stats
/// [4, samples] (silog_forward's output: the losses and each sample's valid pixels), w = (alpha,
/// beta, gamma). A one-element tensor.
pub fn loss_combine_forward(gpu: &Gpu, ls: &Tensor, dense_stats: Option<&Tensor>, w: &Tensor) -> Result<Tensor> {
    let samples = check_combine(ls, dense_stats, w)?;
    let out = gpu.empty(&[1])?;
    gpu.dispatch(
        &KernelKey::new("loss", "loss_combine_forward"),
        bytemuck::bytes_of(&combine_params(samples, dense_stats.is_some())?),
        &[ls.ro(9), dense_stats.unwrap_or(ls).ro(10), w.ro(11), out.rw(12)],
        [1, 1, 1],
    )?;
    Ok(out)
}

/// [dL/dls (samples), dL/dld (samples), dL/dalpha, dL/dbeta, dL/dgamma] times the upstream dL
/// (a new tensor of 2 samples + 3 elements).
pub fn loss_combine_backward(
    gpu: &Gpu,
    ls: &Tensor,
    dense_stats: Option<&Tensor>,
    w: &Tensor,
    dloss: &Tensor,
) -> Result<Tensor> {
    let samples = check_combine(ls, dense_stats, w)?;
    ensure_numel("loss_combine dloss", dloss, 1)?;
    let grads = gpu.empty(&[2 * samples + 3])?;
    gpu.dispatch(
        &KernelKey::new("loss", "loss_combine_backward"),
        bytemuck::bytes_of(&combine_params(samples, dense_stats.is_some())?),
        &[dloss.ro(7), ls.ro(9), dense_stats.unwrap_or(ls).ro(10), w.ro(11), grads.rw(13)],
        [1, 1, 1],
    )?;
    Ok(grads)
}

/// Clamps the loss weights in place to the paper's ranges: alpha, beta in [0, 2], gamma in [0, 1].
pub fn loss_weights_clamp(gpu: &Gpu, w: &Tensor) -> Result<()> {
    ensure_numel("loss_weights_clamp", w, 3)?;
    gpu.dispatch(
        &KernelKey::new("loss", "loss_weights_clamp"),
        bytemuck::bytes_of(&combine_params(1, false)?),
        &[w.rw(14)],
        [1, 1, 1],
    )
}
