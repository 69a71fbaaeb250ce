//! Launchers for shaders/loss.wgsl. The losses are per sample: a batch of `samples` images gives
//! `samples` SiLog losses, and loss_combine averages the paper's per-sample total over the batch.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::{ensure_numel, ensure_u32, flag, grid_1d};
use crate::gpu::{Bind, Gpu, KernelKey, Tensor};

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

/// How loss_combine weighs its three terms with the three numbers it is given.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CombineRule {
    /// The paper's: alpha L_s + beta L_d + gamma L_con.
    #[default]
    Weights,
    /// Homoscedastic uncertainty (Kendall, Gal and Cipolla 2018): the numbers are s_i = log
    /// sigma_i^2 and each term is exp(-s_i) L_i + s_i.
    Uncertainty,
}

fn combine_params(samples: usize, has_dense: bool, rule: CombineRule, capped: bool) -> Result<Params> {
    Ok(Params {
        n: has_dense as u32,
        variant: (rule == CombineRule::Uncertainty) as u32,
        accumulate: capped as u32,
        samples: ensure_u32("loss_combine samples", samples)?,
        min_depth: 0.0,
        max_depth: 0.0,
        lambda: 0.0,
        _pad1: 0.0,
    })
}

/// What loss_combine adds up, beside the weights: the per-sample sparse losses `ls` [samples],
/// the dense SiLog's stats [4, samples] (silog_forward's output: the losses and each sample's
/// valid pixels) where the batch has dense depth, and, for a range-capped L_con, the stats of
/// the capped sparse and dense SiLog terms it is computed from instead.
#[derive(Clone, Copy)]
pub struct CombineInputs<'a> {
    pub ls: &'a Tensor,
    pub dense_stats: Option<&'a Tensor>,
    pub con_stats: Option<(&'a Tensor, &'a Tensor)>,
}

impl CombineInputs<'_> {
    fn check(&self, w: &Tensor) -> Result<usize> {
        let samples = self.ls.numel();
        if samples == 0 {
            bail!("loss_combine: no samples");
        }
        if let Some(d) = self.dense_stats {
            ensure_numel("loss_combine dense stats", d, 4 * samples)?;
        }
        if let Some((cs, cd)) = self.con_stats {
            if self.dense_stats.is_none() {
                bail!("loss_combine: a capped L_con needs the dense losses");
            }
            ensure_numel("loss_combine capped sparse stats", cs, 4 * samples)?;
            ensure_numel("loss_combine capped dense stats", cd, 4 * samples)?;
        }
        ensure_numel("loss_combine weights", w, 3)?;
        Ok(samples)
    }
    fn params(&self, rule: CombineRule) -> Result<Params> {
        combine_params(self.ls.numel(), self.dense_stats.is_some(), rule, self.con_stats.is_some())
    }
    fn bindings(&self) -> [Bind<'_>; 4] {
        let stand_in = self.ls;
        let (cs, cd) = self.con_stats.unwrap_or((stand_in, stand_in));
        [self.ls.ro(9), self.dense_stats.unwrap_or(stand_in).ro(10), cs.ro(15), cd.ro(16)]
    }
}

/// The mean over samples of alpha ls + beta ld + gamma ((ls - ld) / (ls + ld + 1e-6))^2, or of
/// alpha ls for samples without valid dense depth, with w = (alpha, beta, gamma); under
/// `CombineRule::Uncertainty` each present term is exp(-w_i) L_i + w_i. With `con_stats` the
/// ratio is of the capped losses, and only where both have valid pixels. A one-element tensor.
pub fn loss_combine_forward(gpu: &Gpu, x: &CombineInputs, w: &Tensor, rule: CombineRule) -> Result<Tensor> {
    x.check(w)?;
    let out = gpu.empty(&[1])?;
    let [a, b, c, d] = x.bindings();
    gpu.dispatch(
        &KernelKey::new("loss", "loss_combine_forward"),
        bytemuck::bytes_of(&x.params(rule)?),
        &[a, b, c, d, w.ro(11), out.rw(12)],
        [1, 1, 1],
    )?;
    Ok(out)
}

/// [dL/dls, dL/dld, dL/dcon_s, dL/dcon_d (samples each), dL/dw (3)] times the upstream dL (a new
/// tensor of 4 samples + 3 elements). Without `con_stats`, dL/dcon_s and dL/dcon_d are the ratio
/// term's parts of dL/dls and dL/dld (the caller adds them).
pub fn loss_combine_backward(
    gpu: &Gpu,
    x: &CombineInputs,
    w: &Tensor,
    rule: CombineRule,
    dloss: &Tensor,
) -> Result<Tensor> {
    let samples = x.check(w)?;
    ensure_numel("loss_combine dloss", dloss, 1)?;
    let grads = gpu.empty(&[4 * samples + 3])?;
    let [a, b, c, d] = x.bindings();
    gpu.dispatch(
        &KernelKey::new("loss", "loss_combine_backward"),
        bytemuck::bytes_of(&x.params(rule)?),
        &[dloss.ro(7), a, b, c, d, w.ro(11), grads.rw(13)],
        [1, 1, 1],
    )?;
    Ok(grads)
}

/// Clamps the loss weights in place to the paper's ranges: alpha, beta in [0, 2], gamma in [0, 1].
pub fn loss_weights_clamp(gpu: &Gpu, w: &Tensor) -> Result<()> {
    ensure_numel("loss_weights_clamp", w, 3)?;
    gpu.dispatch(
        &KernelKey::new("loss", "loss_weights_clamp"),
        bytemuck::bytes_of(&combine_params(1, false, CombineRule::Weights, false)?),
        &[w.rw(14)],
        [1, 1, 1],
    )
}
