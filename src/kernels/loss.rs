//! Launchers for shaders/loss.wgsl.

use anyhow::Result;
use bytemuck::{Pod, Zeroable};

use super::{ensure_numel, ensure_u32, flag, grid_1d};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    n: u32,
    variant: u32,
    accumulate: u32,
    _pad: u32,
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
    fn params(&self, n: usize, accumulate: bool) -> Result<Params> {
        Ok(Params {
            n: ensure_u32("silog", n)?,
            variant: match self.variant {
                SilogVariant::Paper => 0,
                SilogVariant::Sqrt => 1,
            },
            accumulate: flag(accumulate),
            _pad: 0,
            min_depth: self.min_depth,
            max_depth: self.max_depth,
            lambda: self.lambda,
            _pad1: 0.0,
        })
    }
}

const PARTIALS: usize = 256;

/// Returns stats [4] = (loss, valid pixels, sum d, sum d^2); `stats.prefix(1)` is the loss.
pub fn silog_forward(gpu: &Gpu, pred: &Tensor, gt: &Tensor, cfg: &SilogConfig) -> Result<Tensor> {
    ensure_numel("silog_forward gt", gt, pred.numel())?;
    let groups = pred.numel().div_ceil(256).clamp(1, PARTIALS);
    let partials = gpu.empty(&[groups, 4])?;
    let p = cfg.params(pred.numel(), false)?;
    gpu.dispatch(
        &KernelKey::new("loss", "silog_partials"),
        bytemuck::bytes_of(&p),
        &[pred.ro(1), gt.ro(2), partials.rw(3)],
        [groups as u32, 1, 1],
    )?;
    let stats = gpu.empty(&[4])?;
    let p = cfg.params(groups, false)?;
    gpu.dispatch(
        &KernelKey::new("loss", "silog_final"),
        bytemuck::bytes_of(&p),
        &[partials.ro(4), stats.rw(5)],
        [1, 1, 1],
    )?;
    Ok(stats)
}

/// Writes (or adds) dpred = dloss[0] * dL/dpred, reading the forward's stats.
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
    ensure_numel("silog_backward gt", gt, pred.numel())?;
    ensure_numel("silog_backward dpred", dpred, pred.numel())?;
    ensure_numel("silog_backward stats", stats, 4)?;
    ensure_numel("silog_backward dloss", dloss, 1)?;
    let p = cfg.params(pred.numel(), accumulate)?;
    gpu.dispatch(
        &KernelKey::new("loss", "silog_backward"),
        bytemuck::bytes_of(&p),
        &[pred.ro(1), gt.ro(2), stats.ro(6), dloss.ro(7), dpred.rw(8)],
        grid_1d(pred.numel(), 256),
    )
}

fn combine_params(has_dense: bool) -> Params {
    Params {
        n: has_dense as u32,
        variant: 0,
        accumulate: 0,
        _pad: 0,
        min_depth: 0.0,
        max_depth: 0.0,
        lambda: 0.0,
        _pad1: 0.0,
    }
}

fn check_combine(ls: &Tensor, ld: Option<&Tensor>, w: &Tensor) -> Result<()> {
    ensure_numel("loss_combine ls", ls, 1)?;
    if let Some(ld) = ld {
        ensure_numel("loss_combine ld", ld, 1)?;
    }
    ensure_numel("loss_combine weights", w, 3)
}

/// alpha ls + beta ld + gamma ((ls - ld) / (ls + ld + 1e-6))^2, or alpha ls without ld; w = (alpha,
/// beta, gamma). A one-element tensor.
pub fn loss_combine_forward(gpu: &Gpu, ls: &Tensor, ld: Option<&Tensor>, w: &Tensor) -> Result<Tensor> {
    check_combine(ls, ld, w)?;
    let out = gpu.empty(&[1])?;
    gpu.dispatch(
        &KernelKey::new("loss", "loss_combine_forward"),
        bytemuck::bytes_of(&combine_params(ld.is_some())),
        &[ls.ro(9), ld.unwrap_or(ls).ro(10), w.ro(11), out.rw(12)],
        [1, 1, 1],
    )?;
    Ok(out)
}

/// [dL/dls, dL/dld, dL/dalpha, dL/dbeta, dL/dgamma] times the upstream dL (a new tensor).
pub fn loss_combine_backward(
    gpu: &Gpu,
    ls: &Tensor,
    ld: Option<&Tensor>,
    w: &Tensor,
    dloss: &Tensor,
) -> Result<Tensor> {
    check_combine(ls, ld, w)?;
    ensure_numel("loss_combine dloss", dloss, 1)?;
    let grads = gpu.empty(&[5])?;
    gpu.dispatch(
        &KernelKey::new("loss", "loss_combine_backward"),
        bytemuck::bytes_of(&combine_params(ld.is_some())),
        &[dloss.ro(7), ls.ro(9), ld.unwrap_or(ls).ro(10), w.ro(11), grads.rw(13)],
        [1, 1, 1],
    )?;
    Ok(grads)
}

/// Clamps the loss weights in place to the paper's ranges: alpha, beta in [0, 2], gamma in [0, 1].
pub fn loss_weights_clamp(gpu: &Gpu, w: &Tensor) -> Result<()> {
    ensure_numel("loss_weights_clamp", w, 3)?;
    gpu.dispatch(
        &KernelKey::new("loss", "loss_weights_clamp"),
        bytemuck::bytes_of(&combine_params(false)),
        &[w.rw(14)],
        [1, 1, 1],
    )
}
