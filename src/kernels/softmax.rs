//! Launchers for shaders/softmax.wgsl.

use anyhow::Result;
use bytemuck::{Pod, Zeroable};

use super::{ensure_numel, ensure_u32, flag, grid_1d};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    accumulate: u32,
    _pad: u32,
}

fn params(x: &Tensor, accumulate: bool) -> Result<(Params, usize)> {
    let cols = x.dim(-1);
    let rows = x.numel() / cols.max(1);
    Ok((Params { rows: ensure_u32("softmax", rows)?, cols: cols as u32, accumulate: flag(accumulate), _pad: 0 }, rows))
}

/// Softmax over the last dimension.
pub fn softmax_forward(gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
    let (p, rows) = params(x, false)?;
    let y = gpu.empty(x.shape())?;
    gpu.dispatch(
        &KernelKey::new("softmax", "softmax_forward"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), y.rw(3)],
        grid_1d(rows, 1),
    )?;
    Ok(y)
}

/// Takes the forward's output y.
pub fn softmax_backward(gpu: &Gpu, y: &Tensor, dy: &Tensor, dx: &Tensor, accumulate: bool) -> Result<()> {
    ensure_numel("softmax_backward", dy, y.numel())?;
    ensure_numel("softmax_backward", dx, y.numel())?;
    let (p, rows) = params(y, accumulate)?;
    gpu.dispatch(
        &KernelKey::new("softmax", "softmax_backward"),
        bytemuck::bytes_of(&p),
        &[y.ro(1), dy.ro(2), dx.rw(3)],
        grid_1d(rows, 1),
    )
}
