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
    lse_base: u32,
    rows_per_head: u32,
    lse_head_stride: u32,
    _pad: [u32; 2],
}

fn params(x: &Tensor, accumulate: bool) -> Result<(Params, usize)> {
    let cols = x.dim(-1);
    let rows = x.numel() / cols.max(1);
    let p = Params {
        rows: ensure_u32("softmax", rows)?,
        cols: cols as u32,
        accumulate: flag(accumulate),
        lse_base: 0,
        rows_per_head: 1,
        lse_head_stride: 1,
        _pad: [0; 2],
    };
    Ok((p, rows))
}

/// Where `softmax_lse_forward` writes each row's log-sum-exp: row r to
/// `lse[base + (r / rows_per_head) * head_stride + r % rows_per_head]`.
#[derive(Clone, Copy, Debug)]
pub struct LsePlacement {
    pub base: usize,
    pub rows_per_head: usize,
    pub head_stride: usize,
}

/// Softmax in place over the first `rows` rows of `cols` values of `x`, writing each row's
/// log-sum-exp into `lse` as `at` places it (attention scores on the portable path).
pub fn softmax_lse_forward(
    gpu: &Gpu,
    x: &Tensor,
    rows: usize,
    cols: usize,
    lse: &Tensor,
    at: LsePlacement,
) -> Result<()> {
    if rows * cols > x.numel() || at.rows_per_head == 0 {
        anyhow::bail!("softmax_lse: {rows} rows of {cols} do not fit a tensor of {} values", x.numel());
    }
    let last = at.base + (rows - 1) / at.rows_per_head * at.head_stride + (rows - 1) % at.rows_per_head;
    if rows > 0 && last >= lse.numel() {
        anyhow::bail!("softmax_lse: the log-sum-exp of row {} lands at {last}, past {} values", rows - 1, lse.numel());
    }
    let p = Params {
        rows: ensure_u32("softmax", rows)?,
        cols: ensure_u32("softmax", cols)?,
        accumulate: 0,
        lse_base: ensure_u32("softmax", at.base)?,
        rows_per_head: ensure_u32("softmax", at.rows_per_head)?,
        lse_head_stride: ensure_u32("softmax", at.head_stride)?,
        _pad: [0; 2],
    };
    gpu.dispatch(
        &KernelKey::new("softmax", "softmax_lse_forward"),
        bytemuck::bytes_of(&p),
        &[x.rw(3), lse.rw(4)],
        grid_1d(rows, 1),
    )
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
