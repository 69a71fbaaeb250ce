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
