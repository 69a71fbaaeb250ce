//! Launchers for shaders/optim.wgsl.

use anyhow::Result;
use bytemuck::{Pod, Zeroable};

use super::{ensure_numel, ensure_u32, grid_1d};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct Params {
    n: u32,
    step: u32,
    _pad0: u32,
    _pad1: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    bias_correction1: f32,
    bias_correction2: f32,
    max_norm: f32,
}

#[derive(Clone, Copy, Debug)]
pub struct AdamW {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
}

impl Default for AdamW {
    /// The paper's settings: lr 1e-5, betas (0.9, 0.999), weight decay 0.01; eps as PyTorch.
    fn default() -> AdamW {
        AdamW { lr: 1e-5, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// One AdamW step (`step` counts from 1) on `param` in place, with moments `m`, `v`.
pub fn adamw_update(
    gpu: &Gpu,
    cfg: &AdamW,
    step: u32,
    param: &Tensor,
    grad: &Tensor,
    m: &Tensor,
    v: &Tensor,
) -> Result<()> {
    let n = param.numel();
    for (what, t) in [("grad", grad), ("m", m), ("v", v)] {
        ensure_numel(&format!("adamw_update {what}"), t, n)?;
    }
    let step = step.max(1);
    let p = Params {
        n: ensure_u32("adamw_update", n)?,
        step,
        lr: cfg.lr,
        beta1: cfg.beta1,
        beta2: cfg.beta2,
        eps: cfg.eps,
        weight_decay: cfg.weight_decay,
        bias_correction1: 1.0 - cfg.beta1.powi(step as i32),
        bias_correction2: 1.0 - cfg.beta2.powi(step as i32),
        ..Default::default()
    };
    gpu.dispatch(
        &KernelKey::new("optim", "adamw_update"),
        bytemuck::bytes_of(&p),
        &[param.rw(1), grad.ro(2), m.rw(3), v.rw(4)],
        grid_1d(n, 256),
    )
}

/// grad *= min(1, max_norm / (sqrt(norm_sq[0]) + 1e-6)), where norm_sq holds the squared global
/// norm (kernels::reduce::sum_squares_into over every gradient).
pub fn clip_grad(gpu: &Gpu, grad: &Tensor, norm_sq: &Tensor, max_norm: f32) -> Result<()> {
    ensure_numel("clip_grad norm", norm_sq, 1)?;
    let p = Params { n: ensure_u32("clip_grad", grad.numel())?, max_norm, ..Default::default() };
    gpu.dispatch(
        &KernelKey::new("optim", "clip_grad"),
        bytemuck::bytes_of(&p),
        &[norm_sq.ro(5), grad.rw(6)],
        grid_1d(grad.numel(), 256),
    )
}
