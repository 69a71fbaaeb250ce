//! Launchers for shaders/reduce.wgsl.

use anyhow::Result;
use bytemuck::{Pod, Zeroable};

use super::{ensure_numel, ensure_u32, flag};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    n: u32,
    cols: u32,
    chunk: u32,
    accumulate: u32,
    square: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
}

/// Partial sums per workgroup: enough workgroups to fill a device, few enough for one final pass.
const PARTIALS: usize = 256;

fn total(gpu: &Gpu, x: &Tensor, square: bool, scale: f32, out: &Tensor, accumulate: bool) -> Result<()> {
    let n = ensure_u32("sum_partials", x.numel())?;
    let groups = x.numel().div_ceil(256).clamp(1, PARTIALS);
    let partials = gpu.empty(&[groups])?;
    let p = Params { n, cols: 0, chunk: 0, accumulate: 0, square: flag(square), scale: 1.0, _pad0: 0, _pad1: 0 };
    gpu.dispatch(
        &KernelKey::new("reduce", "sum_partials"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), partials.rw(2)],
        [groups as u32, 1, 1],
    )?;
    let p = Params { n: groups as u32, accumulate: flag(accumulate), scale, ..p };
    gpu.dispatch(
        &KernelKey::new("reduce", "sum_final"),
        bytemuck::bytes_of(&p),
        &[partials.ro(1), out.rw(2)],
        [1, 1, 1],
    )
}

/// Sum of all elements, as a [1] tensor.
pub fn sum_forward(gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
    let out = gpu.empty(&[1])?;
    total(gpu, x, false, 1.0, &out, false)?;
    Ok(out)
}

/// Mean of all elements, as a [1] tensor.
pub fn mean_forward(gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
    let out = gpu.empty(&[1])?;
    total(gpu, x, false, 1.0 / x.numel().max(1) as f32, &out, false)?;
    Ok(out)
}

/// `acc[0] (+)= sum(x^2)`: call once per tensor with `accumulate` after the first to get the
/// squared global L2 norm of a parameter set.
pub fn sum_squares_into(gpu: &Gpu, x: &Tensor, acc: &Tensor, accumulate: bool) -> Result<()> {
    ensure_numel("sum_squares_into", acc, 1)?;
    total(gpu, x, true, 1.0, acc, accumulate)
}

/// Rows per chunk in the first pass of `sum_rows`.
const ROW_CHUNK: usize = 256;

fn sum_rows_pass(
    gpu: &Gpu,
    x: &Tensor,
    rows: usize,
    cols: usize,
    chunk: usize,
    out: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let p = Params {
        n: ensure_u32("sum_rows", rows)?,
        cols: ensure_u32("sum_rows", cols)?,
        chunk: chunk as u32,
        accumulate: flag(accumulate),
        square: 0,
        scale: 1.0,
        _pad0: 0,
        _pad1: 0,
    };
    let out_rows = rows.div_ceil(chunk);
    gpu.dispatch(
        &KernelKey::new("reduce", "sum_rows"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), out.rw(2)],
        [cols.div_ceil(64) as u32, out_rows.div_ceil(4) as u32, 1],
    )
}

/// `dst[c] (+)= sum_r x[r, c]` for x viewed as [rows, cols] (bias gradients, batch sums).
pub fn sum_rows_into(gpu: &Gpu, x: &Tensor, cols: usize, dst: &Tensor, accumulate: bool) -> Result<()> {
    let rows = x.numel() / cols.max(1);
    ensure_numel("sum_rows", x, rows * cols)?;
    ensure_numel("sum_rows", dst, cols)?;
    if rows <= ROW_CHUNK {
        return sum_rows_pass(gpu, x, rows, cols, rows.max(1), dst, accumulate);
    }
    let chunks = rows.div_ceil(ROW_CHUNK);
    let partial = gpu.empty(&[chunks, cols])?;
    sum_rows_pass(gpu, x, rows, cols, ROW_CHUNK, &partial, false)?;
    sum_rows_pass(gpu, &partial, chunks, cols, chunks, dst, accumulate)
}

pub fn sum_rows_forward(gpu: &Gpu, x: &Tensor, cols: usize) -> Result<Tensor> {
    let out = gpu.empty(&[cols])?;
    sum_rows_into(gpu, x, cols, &out, false)?;
    Ok(out)
}
