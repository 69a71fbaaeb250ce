//! Launchers for shaders/tokens.wgsl.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::{ensure_shape, ensure_u32, flag, grid_1d};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct Params {
    batch: u32,
    channels: u32,
    height: u32,
    width: u32,
    patch: u32,
    rows_a: u32,
    rows_b: u32,
    start: u32,
    batch_a: u32,
    accumulate: u32,
    total: u32,
    _pad: u32,
}

fn run(gpu: &Gpu, entry: &'static str, p: Params, a: &Tensor, b: &Tensor, out: &Tensor) -> Result<()> {
    gpu.dispatch(
        &KernelKey::new("tokens", entry),
        bytemuck::bytes_of(&p),
        &[a.ro(1), b.ro(2), out.rw(3)],
        grid_1d(p.total as usize, 256),
    )
}

fn image_params(image: &[usize], patch: usize) -> Result<Params> {
    let [b, c, h, w] = image else { bail!("patchify: expected an image [B, C, H, W], got {:?}", image) };
    if patch == 0 || h % patch != 0 || w % patch != 0 || *h == 0 || *w == 0 {
        bail!("patchify: image {}x{} is not a positive multiple of the {patch}-pixel patch", h, w);
    }
    Ok(Params {
        batch: *b as u32,
        channels: *c as u32,
        height: *h as u32,
        width: *w as u32,
        patch: patch as u32,
        ..Default::default()
    })
}

/// image [B, C, H, W] -> patches [B, (H/P)*(W/P), C*P*P], columns in (c, ky, kx) order.
pub fn patchify_forward(gpu: &Gpu, image: &Tensor, patch: usize) -> Result<Tensor> {
    let p = image_params(image.shape(), patch)?;
    let s = image.shape();
    let out = gpu.empty(&[s[0], (s[2] / patch) * (s[3] / patch), s[1] * patch * patch])?;
    run(gpu, "patchify_forward", Params { total: ensure_u32("patchify", out.numel())?, ..p }, image, image, &out)?;
    Ok(out)
}

/// Writes (or adds) dimage from dpatches.
pub fn patchify_backward(gpu: &Gpu, dpatches: &Tensor, dimage: &Tensor, patch: usize, accumulate: bool) -> Result<()> {
    let p = image_params(dimage.shape(), patch)?;
    let s = dimage.shape();
    ensure_shape("patchify_backward", dpatches, &[s[0], (s[2] / patch) * (s[3] / patch), s[1] * patch * patch])?;
    let p = Params { total: ensure_u32("patchify", dimage.numel())?, accumulate: flag(accumulate), ..p };
    run(gpu, "patchify_backward", p, dpatches, dpatches, dimage)
}

fn rows3(what: &str, t: &Tensor) -> Result<[usize; 3]> {
    match t.shape() {
        [b, r, c] => Ok([*b, *r, *c]),
        s => bail!("{what}: expected [B, rows, C], got {:?}", s),
    }
}

/// Rows start..start+len of x [B, R, C].
pub fn slice_rows_forward(gpu: &Gpu, x: &Tensor, start: usize, len: usize) -> Result<Tensor> {
    let [b, r, c] = rows3("slice_rows", x)?;
    if start + len > r {
        bail!("slice_rows: rows {start}..{} of a tensor with {r} rows", start + len);
    }
    let out = gpu.empty(&[b, len, c])?;
    let p = Params {
        batch: b as u32,
        channels: c as u32,
        rows_a: r as u32,
        rows_b: len as u32,
        start: start as u32,
        total: ensure_u32("slice_rows", x.numel())?.min(out.numel() as u32),
        ..Default::default()
    };
    run(gpu, "slice_rows_forward", p, x, x, &out)?;
    Ok(out)
}

/// Writes (or adds) dx [B, R, C] from dy [B, len, C], zero outside the slice.
pub fn slice_rows_backward(gpu: &Gpu, dy: &Tensor, dx: &Tensor, start: usize, accumulate: bool) -> Result<()> {
    let [b, r, c] = rows3("slice_rows_backward dx", dx)?;
    let [_, len, _] = rows3("slice_rows_backward dy", dy)?;
    ensure_shape("slice_rows_backward dy", dy, &[b, len, c])?;
    if start + len > r {
        bail!("slice_rows_backward: rows {start}..{} of a tensor with {r} rows", start + len);
    }
    let p = Params {
        batch: b as u32,
        channels: c as u32,
        rows_a: r as u32,
        rows_b: len as u32,
        start: start as u32,
        accumulate: flag(accumulate),
        total: ensure_u32("slice_rows", dx.numel())?,
        ..Default::default()
    };
    run(gpu, "slice_rows_backward", p, dy, dy, dx)
}

/// concat(a, b) along rows: a [B or 1, Ra, C] (1 is broadcast over the batch), b [B, Rb, C].
pub fn concat_rows_forward(gpu: &Gpu, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let [ba, ra, ca] = rows3("concat_rows a", a)?;
    let [bb, rb, cb] = rows3("concat_rows b", b)?;
    if ca != cb || (ba != bb && ba != 1) {
        bail!("concat_rows: cannot join {:?} and {:?}", a.shape(), b.shape());
    }
    let out = gpu.empty(&[bb, ra + rb, cb])?;
    let p = Params {
        batch: bb as u32,
        channels: cb as u32,
        rows_a: ra as u32,
        rows_b: rb as u32,
        batch_a: flag(ba == 1),
        total: ensure_u32("concat_rows", out.numel())?,
        ..Default::default()
    };
    run(gpu, "concat_rows_forward", p, a, b, &out)?;
    Ok(out)
}
