//! Launchers for shaders/layernorm.wgsl.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::{ensure_numel, ensure_u32, flag, grid_1d, reduce};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
    accumulate: u32,
}

/// What the backward needs from the forward: per-row mean and 1/std.
pub struct LayerNormSaved {
    pub mean: Tensor,
    pub rstd: Tensor,
}

/// LayerNorm over the last dimension.
pub fn layernorm_forward(
    gpu: &Gpu,
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f32,
) -> Result<(Tensor, LayerNormSaved)> {
    let cols = x.dim(-1);
    let rows = x.numel() / cols.max(1);
    ensure_numel("layernorm_forward weight", weight, cols)?;
    ensure_numel("layernorm_forward bias", bias, cols)?;
    let p = Params { rows: ensure_u32("layernorm", rows)?, cols: cols as u32, eps, accumulate: 0 };
    let y = gpu.empty(x.shape())?;
    let mean = gpu.empty(&[rows])?;
    let rstd = gpu.empty(&[rows])?;
    let key = match gpu.subgroup_size {
        Some(sg) if cols.is_multiple_of(4) => subgroup_key(sg),
        _ => KernelKey::new("layernorm", "layernorm_forward"),
    };
    gpu.dispatch(
        &key,
        bytemuck::bytes_of(&p),
        &[x.ro(1), weight.ro(2), bias.ro(3), y.rw(4), mean.rw(5), rstd.rw(6)],
        grid_1d(rows, 1),
    )?;
    Ok((y, LayerNormSaved { mean, rstd }))
}

/// The subgroup forward's key (public for the shader validation test).
pub fn subgroup_key(sg: u32) -> KernelKey {
    KernelKey::new("layernorm_subgroup", "layernorm_subgroup_forward").with_consts(format!("const SG: u32 = {sg}u;"))
}

/// The key of the subgroup forward that stores into a GEMM's operand texture.
pub fn packed_subgroup_key(sg: u32) -> KernelKey {
    KernelKey::new("layernorm_subgroup", "layernorm_subgroup_forward_packed")
        .with_consts(format!("const SG: u32 = {sg}u;"))
}

/// LayerNorm over the last dimension stored straight into `tex` as a GEMM's packed A operand
/// (texel (c, row) = y[row, 4c .. 4c+3], zero past the columns; rows past x's are left as they
/// are). Subgroup adapters and a column count that is a multiple of 4 only.
pub(crate) fn layernorm_packed_into(
    gpu: &Gpu,
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f32,
    tex: &Texture,
) -> Result<()> {
    let cols = x.dim(-1);
    let rows = x.numel() / cols.max(1);
    ensure_numel("layernorm_forward weight", weight, cols)?;
    ensure_numel("layernorm_forward bias", bias, cols)?;
    let (w, h) = tex.size();
    let Some(sg) = gpu.subgroup_size.filter(|_| cols.is_multiple_of(4) && cols / 4 <= w as usize && rows <= h as usize)
    else {
        bail!("layernorm: {rows}x{cols} cannot be stored into a {w}x{h} operand texture on this adapter");
    };
    let p = Params { rows: ensure_u32("layernorm", rows)?, cols: cols as u32, eps, accumulate: 0 };
    gpu.dispatch(
        &packed_subgroup_key(sg),
        bytemuck::bytes_of(&p),
        &[x.ro(1), weight.ro(2), bias.ro(3), tex.storage(8)],
        grid_1d(rows, 1),
    )
}

/// Writes (or adds) dx; adds the weight and bias gradients to `dweight`, `dbias` when given
/// (`accumulate_params` false overwrites them instead).
#[allow(clippy::too_many_arguments)]
pub fn layernorm_backward(
    gpu: &Gpu,
    x: &Tensor,
    weight: &Tensor,
    saved: &LayerNormSaved,
    dy: &Tensor,
    dx: &Tensor,
    accumulate: bool,
    dparams: Option<(&Tensor, &Tensor, bool)>,
) -> Result<()> {
    let cols = x.dim(-1);
    let rows = x.numel() / cols.max(1);
    ensure_numel("layernorm_backward dy", dy, x.numel())?;
    ensure_numel("layernorm_backward dx", dx, x.numel())?;
    let p = Params { rows: ensure_u32("layernorm", rows)?, cols: cols as u32, eps: 0.0, accumulate: flag(accumulate) };
    let dy_xhat = gpu.empty(x.shape())?;
    gpu.dispatch(
        &KernelKey::new("layernorm", "layernorm_backward"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), weight.ro(2), dy.ro(7), saved.mean.ro(8), saved.rstd.ro(9), dx.rw(10), dy_xhat.rw(11)],
        grid_1d(rows, 1),
    )?;
    if let Some((dweight, dbias, acc)) = dparams {
        reduce::sum_rows_into(gpu, &dy_xhat, cols, dweight, acc)?;
        reduce::sum_rows_into(gpu, dy, cols, dbias, acc)?;
    }
    Ok(())
}
