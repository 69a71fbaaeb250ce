//! A 2-D convolution (channels last, HWIO weights): its shape, and the choice of kernel for each
//! direction: the implicit-im2col kernels where they fit (conv2d_subgroup.rs), else a GEMM over a
//! packed im2col, the portable tiled GEMM, or shaders/conv2d.wgsl's direct kernels.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::conv2d_shape::Conv2dShape;
use super::conv2d_subgroup::{conv2d_implicit_into, conv2d_weight_grad_implicit_into, implicit_fits};
use super::matmul;
use super::matmul_staging;
use super::matmul_staging::PackParams;
use super::matmul_tile;
use super::matmul_tiled::{matmul_tiled_into, Geometry, OperandA, TiledGemm};
use super::{ensure_numel, ensure_shape, ensure_u32, flag, grid_1d, reduce};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    batch: u32,
    in_h: u32,
    in_w: u32,
    cin: u32,
    out_h: u32,
    out_w: u32,
    cout: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    has_bias: u32,
    accumulate: u32,
    chunk: u32,
    total: u32,
    _pad: u32,
}

/// y = conv2d(x, weight) + bias. Where the adapter takes the subgroup GEMM, this is that GEMM
/// with an implicit-im2col A operand (pixels x (ky, kx, ci)) and the HWIO weight as B
/// ([KH*KW*Cin, Cout]); elsewhere a direct kernel.
pub fn conv2d_forward(
    gpu: &Gpu,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    let s = Conv2dShape::of(x, weight, stride, pad)?;
    if let Some(b) = bias {
        ensure_numel("conv2d bias", b, s.cout)?;
    }
    let y = gpu.empty(&s.out_shape())?;
    if !conv2d_gemm_into(gpu, &s, x, weight, bias, &y, false)? {
        let p = s.params(y.numel(), bias.is_some(), false, 0)?;
        conv2d_direct_into(gpu, &p, x, weight, bias, &y)?;
    }
    Ok(y)
}

/// The geometry fields of the im2col packs.
fn im2col_geometry(s: &Conv2dShape, r: PackParams) -> PackParams {
    PackParams {
        in_h: s.in_h as u32,
        in_w: s.in_w as u32,
        cin: s.cin as u32,
        out_h: s.out_h() as u32,
        out_w: s.out_w() as u32,
        kw: s.kw as u32,
        stride: s.stride as u32,
        pad: s.pad as u32,
        ..r
    }
}

/// y (+)= conv2d(x, weight) + bias as the subgroup GEMM; false where the adapter cannot.
fn conv2d_gemm_into(
    gpu: &Gpu,
    s: &Conv2dShape,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    accumulate: bool,
) -> Result<bool> {
    if gpu.subgroup_size.is_none() {
        conv2d_portable_into(gpu, s, x, weight, bias, y, accumulate, false, None)?;
        return Ok(true);
    }
    if let Some(sg) = implicit_fits(gpu, s) {
        if conv2d_implicit_into(gpu, sg, s, x, weight, bias, y, accumulate, false, None)? {
            return Ok(true);
        }
    }
    let Some(sg) = matmul_tile::subgroup_gemm_fits(gpu, s.cout) else { return Ok(false) };
    let (m, n, k) = (s.batch * s.out_h() * s.out_w(), s.cout, s.kh * s.kw * s.cin);
    let pack_a = |r: PackParams| {
        let entry = if s.cin.is_multiple_of(4) { "matmul_pack_im2col_vec4" } else { "matmul_pack_im2col" };
        matmul_staging::pack(gpu, entry, x, im2col_geometry(s, r))
    };
    let pack_b = |r: PackParams| matmul_staging::pack_matrix_cached(gpu, weight, PackParams { ld: n as u32, ..r });
    let out = matmul::GemmOut::Buffer(y);
    matmul::gemm_tiles(gpu, sg, (m, n, k), 0, bias, out, 1.0, accumulate, &pack_a, &pack_b, None)?;
    Ok(true)
}

/// `conv2d(relu?(x), weight) + bias (+ residual)` in one pass where the implicit-im2col kernel
/// runs (ReLU applied as x is read; the residual copied into y and accumulated onto): a DPT
/// residual conv unit's convolutions with no ReLU or add pass. Inference only (the ReLU output
/// a backward would need is never stored). Elsewhere, separate kernels.
pub fn conv2d_fused_forward(
    gpu: &Gpu,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
    relu_input: bool,
    residual: Option<&Tensor>,
) -> Result<Tensor> {
    let s = Conv2dShape::of(x, weight, stride, pad)?;
    if let Some(b) = bias {
        ensure_numel("conv2d bias", b, s.cout)?;
    }
    if let Some(r) = residual {
        ensure_shape("conv2d residual", r, &s.out_shape())?;
    }
    if gpu.subgroup_size.is_none() {
        let y = gpu.empty(&s.out_shape())?;
        conv2d_portable_into(gpu, &s, x, weight, bias, &y, false, relu_input, residual)?;
        return Ok(y);
    }
    if let Some(sg) = implicit_fits(gpu, &s) {
        let y = gpu.empty(&s.out_shape())?;
        if conv2d_implicit_into(gpu, sg, &s, x, weight, bias, &y, false, relu_input, residual)? {
            return Ok(y);
        }
    }
    let input = if relu_input { super::elementwise::relu_forward(gpu, x)? } else { x.clone() };
    let y = conv2d_forward(gpu, &input, weight, bias, stride, pad)?;
    match residual {
        Some(r) => super::elementwise::add_forward(gpu, &y, r),
        None => Ok(y),
    }
}

impl Conv2dShape {
    /// The direct kernel's Params.
    fn params(&self, total: usize, has_bias: bool, accumulate: bool, chunk: usize) -> Result<Params> {
        ensure_u32("conv2d", (self.batch * self.in_h * self.in_w * self.cin).max(total))?;
        Ok(Params {
            batch: self.batch as u32,
            in_h: self.in_h as u32,
            in_w: self.in_w as u32,
            cin: self.cin as u32,
            out_h: self.out_h() as u32,
            out_w: self.out_w() as u32,
            cout: self.cout as u32,
            kh: self.kh as u32,
            kw: self.kw as u32,
            stride: self.stride as u32,
            pad: self.pad as u32,
            has_bias: flag(has_bias),
            accumulate: flag(accumulate),
            chunk: chunk as u32,
            total: ensure_u32("conv2d", total)?,
            _pad: 0,
        })
    }

    /// The geometry the portable GEMM's implicit im2col reads.
    fn tiled_geometry(&self) -> Geometry {
        Geometry {
            in_h: self.in_h as u32,
            in_w: self.in_w as u32,
            cin: self.cin as u32,
            out_h: self.out_h() as u32,
            out_w: self.out_w() as u32,
            kw: self.kw as u32,
            stride: self.stride as u32,
            pad: self.pad as u32,
        }
    }
}

/// y (+)= conv2d(relu?(x), weight) + bias (+ residual, copied into y first) as the portable GEMM
/// with an implicit-im2col A operand read straight from x (no staging, no im2col buffer).
#[allow(clippy::too_many_arguments)]
fn conv2d_portable_into(
    gpu: &Gpu,
    s: &Conv2dShape,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    accumulate: bool,
    relu_input: bool,
    residual: Option<&Tensor>,
) -> Result<()> {
    let weight = &matmul_staging::restored(gpu, weight)?;
    if let Some(r) = residual {
        gpu.copy(r.buffer(), y.buffer(), r.bytes());
    }
    let (m, n, k) = (s.batch * s.out_h() * s.out_w(), s.cout, s.kh * s.kw * s.cin);
    let g = TiledGemm {
        op_a: OperandA::Im2col(s.tiled_geometry()),
        bias,
        accumulate: accumulate || residual.is_some(),
        relu_a: relu_input,
        ..TiledGemm::new(m, n, k, x, weight, y)
    };
    matmul_tiled_into(gpu, &g)
}

/// The direct kernel, one output element per invocation (adapters without subgroups).
fn conv2d_direct_into(
    gpu: &Gpu,
    p: &Params,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
) -> Result<()> {
    let weight = &matmul_staging::restored(gpu, weight)?;
    gpu.dispatch(
        &KernelKey::new("conv2d", "conv2d_forward"),
        bytemuck::bytes_of(p),
        &[x.ro(1), weight.ro(2), bias.unwrap_or(weight).ro(3), y.rw(4)],
        grid_1d(y.numel(), 64),
    )
}

/// dW (+)= the weight gradient: the implicit-im2col GEMM where it runs, else the GEMM over a
/// packed transposed im2col (subgroups, Cin not a multiple of 4), else partial sums.
fn conv2d_weight_grad_into(gpu: &Gpu, s: &Conv2dShape, x: &Tensor, dy: &Tensor, dw: &Tensor, acc: bool) -> Result<()> {
    let npix = s.batch * s.out_h() * s.out_w();
    if gpu.subgroup_size.is_none() {
        // dW [(ky, kx, ci), co] = im2col(x)^T @ dy [pixels, co], the im2col read from x.
        let g = TiledGemm {
            op_a: OperandA::Im2colTransposed(s.tiled_geometry()),
            accumulate: acc,
            ..TiledGemm::new(s.kh * s.kw * s.cin, s.cout, npix, x, dy, dw)
        };
        return matmul_tiled_into(gpu, &g);
    }
    if let Some(sg) = gpu.subgroup_size {
        if conv2d_weight_grad_implicit_into(gpu, sg, s, x, dy, dw, acc)? {
            return Ok(());
        }
    }
    if let Some(sg) = matmul_tile::subgroup_gemm_fits(gpu, s.cout) {
        // dW [(ky, kx, ci), co] = im2col(x)^T [(ky, kx, ci), pixels] @ dy [pixels, co].
        let pack_a = |r: PackParams| matmul_staging::pack(gpu, "matmul_pack_im2col_t", x, im2col_geometry(s, r));
        let pack_b = |r: PackParams| matmul_staging::pack_matrix(gpu, dy, PackParams { ld: s.cout as u32, ..r });
        let mnk = (s.kh * s.kw * s.cin, s.cout, npix);
        let out = matmul::GemmOut::Buffer(dw);
        return matmul::gemm_tiles(gpu, sg, mnk, 0, None, out, 1.0, acc, &pack_a, &pack_b, None);
    }
    let chunks = npix.div_ceil(WEIGHT_CHUNK).max(1);
    let partials = gpu.empty(&[chunks, s.weight_len()])?;
    let p = s.params(partials.numel(), false, false, WEIGHT_CHUNK)?;
    gpu.dispatch(
        &KernelKey::new("conv2d", "conv2d_backward_weight"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), dy.ro(5), partials.rw(7)],
        grid_1d(partials.numel(), 64),
    )?;
    reduce::sum_rows_into(gpu, &partials, s.weight_len(), dw, acc)
}

/// dy [B, H, W, C] spread onto a [B, out_h, out_w, C] grid of zeros, element (y, x) at
/// (stride*y, stride*x) (elements past the grid dropped): a strided convolution's input
/// gradient is a stride-1 convolution of this with the flipped weight.
pub fn conv2d_dilate(gpu: &Gpu, dy: &Tensor, stride: usize, out_h: usize, out_w: usize) -> Result<Tensor> {
    let &[b, h, w, c] = dy.shape() else {
        bail!("conv2d_dilate: dy must be [B, H, W, C], got {:?}", dy.shape());
    };
    if stride == 0 {
        bail!("conv2d_dilate: stride must be positive");
    }
    let out = gpu.empty(&[b, out_h, out_w, c])?;
    ensure_u32("conv2d_dilate", dy.numel())?;
    let p = Params {
        batch: b as u32,
        in_h: h as u32,
        in_w: w as u32,
        cin: c as u32,
        out_h: out_h as u32,
        out_w: out_w as u32,
        stride: stride as u32,
        total: ensure_u32("conv2d_dilate", out.numel())?,
        ..Params::zeroed()
    };
    gpu.dispatch(
        &KernelKey::new("conv2d", "conv2d_dilate"),
        bytemuck::bytes_of(&p),
        &[dy.ro(5), out.rw(4)],
        grid_1d(out.numel(), 64),
    )?;
    Ok(out)
}

/// Output pixels per partial sum in the weight gradient: the partials stay small and there are
/// enough of them to keep every core busy.
const WEIGHT_CHUNK: usize = 1024;

/// The weight [KH, KW, Cin, Cout] flipped in both taps and transposed to [KH, KW, Cout, Cin]: the
/// weight of the convolution that gives a stride-1 convolution's input gradient.
fn flip_weight(gpu: &Gpu, s: &Conv2dShape, weight: &Tensor) -> Result<Tensor> {
    let p = s.params(weight.numel(), false, false, 0)?;
    let flipped = gpu.empty(&[s.kh, s.kw, s.cout, s.cin])?;
    gpu.dispatch(
        &KernelKey::new("conv2d", "conv2d_flip_weight"),
        bytemuck::bytes_of(&p),
        &[weight.ro(2), flipped.rw(4)],
        grid_1d(weight.numel(), 64),
    )?;
    Ok(flipped)
}

/// Writes (or adds) dx when given, and adds (or writes) dweight and dbias when given.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_backward(
    gpu: &Gpu,
    x: &Tensor,
    weight: &Tensor,
    dy: &Tensor,
    stride: usize,
    pad: usize,
    dx: Option<(&Tensor, bool)>,
    dweight: Option<(&Tensor, bool)>,
    dbias: Option<(&Tensor, bool)>,
) -> Result<()> {
    let s = Conv2dShape::of(x, weight, stride, pad)?;
    ensure_shape("conv2d_backward dy", dy, &s.out_shape())?;
    if let Some((dx, acc)) = dx {
        ensure_shape("conv2d_backward dx", dx, x.shape())?;
        // Stride 1: dx is the convolution of dy with the flipped, transposed weight; stride 2:
        // the same over dy spread onto every other row and column (conv2d_dilate), 4x the
        // multiplies on the GEMM path, where the direct kernel took 2.2 s of vits' 13 s
        // training step for the head's one stride-2 3x3 convolution.
        let mut done = false;
        if stride <= 2
            && s.pad < s.kh
            && s.pad < s.kw
            && s.kh == s.kw
            // The flipped convolution reads dy (Cout channels) through the implicit im2col only
            // when Cout is a multiple of 4; otherwise it would pack a 9x im2col of dy, and the
            // direct kernel is faster.
            && ((s.cout.is_multiple_of(4) && matmul_tile::subgroup_width_fits(gpu, s.cin).is_some())
                // The portable GEMM reads any im2col straight from dy.
                || gpu.subgroup_size.is_none())
        {
            let flipped = flip_weight(gpu, &s, weight)?;
            // Spread dy over (in + 2 pad - k + 1) rows and columns: the flipped convolution with
            // padding k - 1 - pad then gives exactly the input's size.
            let spread = match stride {
                1 => dy.clone(),
                _ => conv2d_dilate(gpu, dy, stride, s.in_h + 2 * s.pad + 1 - s.kh, s.in_w + 2 * s.pad + 1 - s.kw)?,
            };
            let sf = Conv2dShape::of(&spread, &flipped, 1, s.kh - 1 - s.pad)?;
            ensure_shape("conv2d_backward dx (flipped conv)", dx, &sf.out_shape())?;
            done = conv2d_gemm_into(gpu, &sf, &spread, &flipped, None, dx, acc)?;
        }
        if !done {
            let p = s.params(x.numel(), false, acc, 0)?;
            if s.cin.is_multiple_of(4) {
                let flipped = flip_weight(gpu, &s, weight)?;
                let pointwise = s.kh == 1 && s.kw == 1 && s.stride == 1 && s.pad == 0;
                let (entry, per) = match pointwise {
                    true => ("conv2d_backward_input_1x1", s.cin),
                    false => ("conv2d_backward_input_vec4", 4),
                };
                gpu.dispatch(
                    &KernelKey::new("conv2d", entry),
                    bytemuck::bytes_of(&p),
                    &[flipped.ro(8), dy.ro(5), dx.rw(9)],
                    grid_1d(x.numel() / per, 64),
                )?;
            } else {
                gpu.dispatch(
                    &KernelKey::new("conv2d", "conv2d_backward_input"),
                    bytemuck::bytes_of(&p),
                    &[weight.ro(2), dy.ro(5), dx.rw(6)],
                    grid_1d(x.numel(), 64),
                )?;
            }
        }
    }
    if let Some((dw, acc)) = dweight {
        ensure_shape("conv2d_backward dweight", dw, weight.shape())?;
        conv2d_weight_grad_into(gpu, &s, x, dy, dw, acc)?;
    }
    if let Some((db, acc)) = dbias {
        reduce::sum_rows_into(gpu, dy, s.cout, db, acc)?;
    }
    Ok(())
}
