//! Launchers for shaders/elementwise.wgsl.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::{ensure_numel, ensure_u32, flag, grid_1d};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    n: u32,
    nb: u32,
    accumulate: u32,
    scale: f32,
}

fn run(
    gpu: &Gpu,
    entry: &'static str,
    a: &Tensor,
    b: &Tensor,
    nb: usize,
    out: &Tensor,
    accumulate: bool,
    scale: f32,
) -> Result<()> {
    let n = ensure_u32(entry, a.numel())?;
    ensure_numel(entry, out, a.numel())?;
    let p = Params { n, nb: nb.max(1) as u32, accumulate: flag(accumulate), scale };
    gpu.dispatch(
        &KernelKey::new("elementwise", entry),
        bytemuck::bytes_of(&p),
        &[a.ro(1), b.ro(2), out.rw(3)],
        grid_1d(a.numel(), 256),
    )
}

fn unary(gpu: &Gpu, entry: &'static str, x: &Tensor, scale: f32) -> Result<Tensor> {
    let out = gpu.empty(x.shape())?;
    run(gpu, entry, x, x, x.numel(), &out, false, scale)?;
    Ok(out)
}

fn broadcast_len(entry: &str, a: &Tensor, b: &Tensor) -> Result<usize> {
    let nb = b.numel();
    // b is a scalar, a tensor of a's size, or a vector over a's last dimension (or a trailing block).
    let ok =
        nb == 1 || nb == a.numel() || (nb > 0 && a.numel().is_multiple_of(nb) && a.shape().last() == b.shape().last());
    if !ok {
        bail!("{entry}: cannot broadcast {:?} over {:?}", b.shape(), a.shape());
    }
    Ok(nb)
}

/// a + b, with b repeated over a when it is smaller (a per-channel bias, a position embedding).
pub fn add_forward(gpu: &Gpu, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let nb = broadcast_len("add_forward", a, b)?;
    let out = gpu.empty(a.shape())?;
    run(gpu, "add_forward", a, b, nb, &out, false, 1.0)?;
    Ok(out)
}

/// a * b, with b repeated over a (LayerScale: b is the per-channel gamma).
pub fn mul_forward(gpu: &Gpu, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let nb = broadcast_len("mul_forward", a, b)?;
    let out = gpu.empty(a.shape())?;
    run(gpu, "mul_forward", a, b, nb, &out, false, 1.0)?;
    Ok(out)
}

/// `dst (+)= a * b` with b repeated over a; the backward of mul for its first input.
pub fn mul_into(gpu: &Gpu, a: &Tensor, b: &Tensor, dst: &Tensor, accumulate: bool) -> Result<()> {
    let nb = broadcast_len("mul_forward", a, b)?;
    run(gpu, "mul_forward", a, b, nb, dst, accumulate, 1.0)
}

pub fn scale_forward(gpu: &Gpu, x: &Tensor, s: f32) -> Result<Tensor> {
    unary(gpu, "scale_forward", x, s)
}

/// `dst (+)= s * x`: gradient routing and accumulation.
pub fn scale_into(gpu: &Gpu, x: &Tensor, s: f32, dst: &Tensor, accumulate: bool) -> Result<()> {
    run(gpu, "scale_forward", x, x, x.numel(), dst, accumulate, s)
}

pub fn gelu_forward(gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
    unary(gpu, "gelu_forward", x, 1.0)
}

pub fn gelu_backward(gpu: &Gpu, x: &Tensor, dy: &Tensor, dx: &Tensor, accumulate: bool) -> Result<()> {
    ensure_numel("gelu_backward", dy, x.numel())?;
    run(gpu, "gelu_backward", x, dy, x.numel(), dx, accumulate, 1.0)
}

pub fn relu_forward(gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
    unary(gpu, "relu_forward", x, 1.0)
}

pub fn relu_backward(gpu: &Gpu, x: &Tensor, dy: &Tensor, dx: &Tensor, accumulate: bool) -> Result<()> {
    ensure_numel("relu_backward", dy, x.numel())?;
    run(gpu, "relu_backward", x, dy, x.numel(), dx, accumulate, 1.0)
}

pub fn sigmoid_forward(gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
    unary(gpu, "sigmoid_forward", x, 1.0)
}

/// Takes the forward's output y, not its input.
pub fn sigmoid_backward(gpu: &Gpu, y: &Tensor, dy: &Tensor, dx: &Tensor, accumulate: bool) -> Result<()> {
    ensure_numel("sigmoid_backward", dy, y.numel())?;
    run(gpu, "sigmoid_backward", y, dy, y.numel(), dx, accumulate, 1.0)
}

/// A tensor of `shape` filled with `value`, written on the device (no upload).
pub fn fill_forward(gpu: &Gpu, shape: &[usize], value: f32) -> Result<Tensor> {
    let out = gpu.empty(shape)?;
    let p = Params { n: ensure_u32("fill_forward", out.numel())?, nb: 1, accumulate: 0, scale: value };
    gpu.dispatch(
        &KernelKey::new("elementwise", "fill_forward"),
        bytemuck::bytes_of(&p),
        &[out.rw(3)],
        grid_1d(out.numel(), 256),
    )?;
    Ok(out)
}

/// `dst (+)= s * b` with b repeated over dst (b's size divides dst's).
pub fn broadcast_into(gpu: &Gpu, b: &Tensor, s: f32, dst: &Tensor, accumulate: bool) -> Result<()> {
    if b.numel() == 0 || !dst.numel().is_multiple_of(b.numel()) {
        bail!("broadcast_forward: cannot repeat {:?} over {:?}", b.shape(), dst.shape());
    }
    let p = Params {
        n: ensure_u32("broadcast_forward", dst.numel())?,
        nb: b.numel() as u32,
        accumulate: flag(accumulate),
        scale: s,
    };
    gpu.dispatch(
        &KernelKey::new("elementwise", "broadcast_forward"),
        bytemuck::bytes_of(&p),
        &[b.ro(2), dst.rw(3)],
        grid_1d(dst.numel(), 256),
    )
}
