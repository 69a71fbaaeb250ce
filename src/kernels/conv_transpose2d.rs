//! Launchers for shaders/conv_transpose2d.wgsl (kernel == stride; channels last).

use std::cell::RefCell;
use std::rc::Rc;

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::matmul::{self, GemmOut, PackParams};
use super::matmul_tiled::{matmul_tiled_into, OperandA, TiledGemm};
use super::{ensure_numel, ensure_shape, ensure_u32, flag, grid_1d, reduce};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    batch: u32,
    in_h: u32,
    in_w: u32,
    cin: u32,
    cout: u32,
    k: u32,
    has_bias: u32,
    accumulate: u32,
    chunk: u32,
    total: u32,
    _pad0: u32,
    _pad1: u32,
}

/// x [B, H, W, Cin], weight [K, K, Cin, Cout] -> [B, H*K, W*K, Cout].
#[derive(Clone, Copy, Debug)]
pub struct ConvTransposeShape {
    pub batch: usize,
    pub in_h: usize,
    pub in_w: usize,
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
}

impl ConvTransposeShape {
    pub fn of(x: &Tensor, weight: &Tensor) -> Result<ConvTransposeShape> {
        let (xs, ws) = (x.shape(), weight.shape());
        if xs.len() != 4 || ws.len() != 4 || ws[0] != ws[1] || xs[3] != ws[2] || ws[0] == 0 {
            bail!("conv_transpose2d: x must be [B, H, W, Cin] and weight [K, K, Cin, Cout]; got {:?} and {:?}", xs, ws);
        }
        Ok(ConvTransposeShape { batch: xs[0], in_h: xs[1], in_w: xs[2], cin: xs[3], cout: ws[3], k: ws[0] })
    }
    pub fn out_shape(&self) -> [usize; 4] {
        [self.batch, self.in_h * self.k, self.in_w * self.k, self.cout]
    }
    fn params(&self, total: usize, has_bias: bool, accumulate: bool, chunk: usize) -> Result<Params> {
        ensure_u32("conv_transpose2d", self.out_shape().iter().product::<usize>().max(total))?;
        Ok(Params {
            batch: self.batch as u32,
            in_h: self.in_h as u32,
            in_w: self.in_w as u32,
            cin: self.cin as u32,
            cout: self.cout as u32,
            k: self.k as u32,
            has_bias: flag(has_bias),
            accumulate: flag(accumulate),
            chunk: chunk as u32,
            total: total as u32,
            _pad0: 0,
            _pad1: 0,
        })
    }
}

/// y = conv_transpose2d(x, weight) + bias. Where the adapter takes the subgroup GEMM: one GEMM
/// per kernel tap, x [pixels, Cin] @ weight[ky, kx] [Cin, Cout], scattered into the interleaved
/// output; on the portable path the same per tap with the tiled GEMM; elsewhere a direct kernel.
pub fn conv_transpose2d_forward(gpu: &Gpu, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let s = ConvTransposeShape::of(x, weight)?;
    if let Some(b) = bias {
        ensure_numel("conv_transpose2d bias", b, s.cout)?;
    }
    let y = gpu.empty(&s.out_shape())?;
    let pixels = s.batch * s.in_h * s.in_w;
    // Adds one tap's GEMM output [pixels, Cout] (and the bias, once) into its places in y.
    let scatter = |t: usize, tap: &Tensor| -> Result<()> {
        let p = Params { chunk: t as u32, ..s.params(tap.numel(), bias.is_some(), false, 0)? };
        gpu.dispatch(
            &KernelKey::new("conv_transpose2d", "conv_transpose2d_scatter_tap"),
            bytemuck::bytes_of(&p),
            &[bias.unwrap_or(weight).ro(3), y.rw(4), tap.rw(7)],
            grid_1d(tap.numel(), 64),
        )
    };
    if gpu.subgroup_size.is_none() {
        // The portable GEMM per tap: x [pixels, Cin] @ weight[ky, kx] [Cin, Cout], read in place.
        let tap = gpu.empty(&[pixels, s.cout])?;
        for t in 0..s.k * s.k {
            let g = TiledGemm { b_base: t * s.cin * s.cout, ..TiledGemm::new(pixels, s.cout, s.cin, x, weight, &tap) };
            matmul_tiled_into(gpu, &g)?;
            scatter(t, &tap)?;
        }
        return Ok(y);
    }
    if let Some(sg) = matmul::subgroup_gemm_fits(gpu, s.cout) {
        let tap = gpu.empty(&[pixels, s.cout])?;
        // x is the A operand of every tap: staged once here (not in the tensor's staging slot,
        // which would keep an activation's texture alive as long as the activation).
        let staged_x: RefCell<Option<(PackParams, Rc<Texture>)>> = RefCell::new(None);
        let pack_a = |r: PackParams| -> Result<Rc<Texture>> {
            let p = PackParams { ld: s.cin as u32, ..r };
            if let Some((q, t)) = &*staged_x.borrow() {
                if bytemuck::bytes_of(q) == bytemuck::bytes_of(&p) {
                    return Ok(t.clone());
                }
            }
            let t = matmul::pack_matrix(gpu, x, p)?;
            staged_x.replace(Some((p, t.clone())));
            Ok(t)
        };
        for t in 0..s.k * s.k {
            let pack_b = |r: PackParams| matmul::pack_matrix(gpu, weight, s.tap_block(t, false, r));
            matmul::gemm_tiles(
                gpu,
                sg,
                (pixels, s.cout, s.cin),
                0,
                None,
                GemmOut::Buffer(&tap),
                1.0,
                false,
                &pack_a,
                &pack_b,
                None,
            )?;
            scatter(t, &tap)?;
        }
        return Ok(y);
    }
    let p = s.params(y.numel(), bias.is_some(), false, 0)?;
    gpu.dispatch(
        &KernelKey::new("conv_transpose2d", "conv_transpose2d_forward"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), weight.ro(2), bias.unwrap_or(weight).ro(3), y.rw(4)],
        grid_1d(y.numel(), 64),
    )?;
    Ok(y)
}

impl ConvTransposeShape {
    /// Pack parameters for tap t's weight block [Cin, Cout]: as B [Cin, Cout] (forward, dW), or
    /// transposed as B [Cout, Cin] (dx).
    fn tap_block(&self, t: usize, transposed: bool, r: PackParams) -> PackParams {
        PackParams { base: (t * self.cin * self.cout) as u32, ld: self.cout as u32, trans: transposed as u32, ..r }
    }
}

/// Backward on a GEMM path (the subgroup one with `Some(sg)`, else the portable one): per tap,
/// gather dy's block [pixels, Cout]; dx (+)= block @ w^T, dw[tap] (+)= x^T @ block.
#[allow(clippy::too_many_arguments)]
fn conv_transpose2d_backward_gemm(
    gpu: &Gpu,
    sg: Option<u32>,
    s: &ConvTransposeShape,
    x: &Tensor,
    weight: &Tensor,
    dy: &Tensor,
    dx: Option<(&Tensor, bool)>,
    dweight: Option<(&Tensor, bool)>,
) -> Result<()> {
    let pixels = s.batch * s.in_h * s.in_w;
    let tap = gpu.empty(&[pixels, s.cout])?;
    for t in 0..s.k * s.k {
        let p = Params { chunk: t as u32, ..s.params(tap.numel(), false, false, 0)? };
        gpu.dispatch(
            &KernelKey::new("conv_transpose2d", "conv_transpose2d_gather_tap"),
            bytemuck::bytes_of(&p),
            &[dy.ro(5), tap.rw(7)],
            grid_1d(tap.numel(), 64),
        )?;
        let Some(sg) = sg else {
            let w_base = t * s.cin * s.cout;
            if let Some((dx, acc)) = dx {
                // dx [pixels, Cin] (+)= block @ w_tap^T, w_tap [Cin, Cout] read transposed.
                let g = TiledGemm {
                    b_base: w_base,
                    trans_b: true,
                    ldb: s.cout,
                    accumulate: acc || t > 0,
                    ..TiledGemm::new(pixels, s.cin, s.cout, &tap, weight, dx)
                };
                matmul_tiled_into(gpu, &g)?;
            }
            if let Some((dw, acc)) = dweight {
                // dw_tap [Cin, Cout] (+)= x^T @ block: x [pixels, Cin] read transposed.
                let g = TiledGemm {
                    op_a: OperandA::Matrix { trans: true, ld: s.cin },
                    c_base: w_base,
                    accumulate: acc,
                    ..TiledGemm::new(s.cin, s.cout, pixels, x, &tap, dw)
                };
                matmul_tiled_into(gpu, &g)?;
            }
            continue;
        };
        let pack_tap = |r: PackParams| matmul::pack_matrix(gpu, &tap, PackParams { ld: s.cout as u32, ..r });
        if let Some((dx, acc)) = dx {
            let pack_w = |r: PackParams| matmul::pack_matrix(gpu, weight, s.tap_block(t, true, r));
            let accumulate = acc || t > 0;
            matmul::gemm_tiles(
                gpu,
                sg,
                (pixels, s.cin, s.cout),
                0,
                None,
                GemmOut::Buffer(dx),
                1.0,
                accumulate,
                &pack_tap,
                &pack_w,
                None,
            )?;
        }
        if let Some((dw, acc)) = dweight {
            // op(A)[ci, pixel] = x[pixel, ci]: x transposed.
            let pack_x = |r: PackParams| matmul::pack_matrix(gpu, x, PackParams { ld: s.cin as u32, trans: 1, ..r });
            let c_base = t * s.cin * s.cout;
            matmul::gemm_tiles(
                gpu,
                sg,
                (s.cin, s.cout, pixels),
                c_base,
                None,
                GemmOut::Buffer(dw),
                1.0,
                acc,
                &pack_x,
                &pack_tap,
                None,
            )?;
        }
    }
    Ok(())
}

const WEIGHT_CHUNK: usize = 1024;

#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d_backward(
    gpu: &Gpu,
    x: &Tensor,
    weight: &Tensor,
    dy: &Tensor,
    dx: Option<(&Tensor, bool)>,
    dweight: Option<(&Tensor, bool)>,
    dbias: Option<(&Tensor, bool)>,
) -> Result<()> {
    let s = ConvTransposeShape::of(x, weight)?;
    ensure_shape("conv_transpose2d_backward dy", dy, &s.out_shape())?;
    if let Some((dx, _)) = dx {
        ensure_shape("conv_transpose2d_backward dx", dx, x.shape())?;
    }
    if let Some((dw, _)) = dweight {
        ensure_shape("conv_transpose2d_backward dweight", dw, weight.shape())?;
    }
    // Some(None): the portable GEMM; Some(Some(sg)): the subgroup one; None: direct kernels.
    let gemm = if gpu.subgroup_size.is_none() {
        Some(None)
    } else {
        // dx is Cin wide, dW Cout wide.
        matmul::subgroup_gemm_fits(gpu, s.cin).and(matmul::subgroup_gemm_fits(gpu, s.cout)).map(Some)
    };
    if let Some(sg) = gemm {
        conv_transpose2d_backward_gemm(gpu, sg, &s, x, weight, dy, dx, dweight)?;
    }
    if let Some((dx, acc)) = dx.filter(|_| gemm.is_none()) {
        let p = s.params(x.numel(), false, acc, 0)?;
        gpu.dispatch(
            &KernelKey::new("conv_transpose2d", "conv_transpose2d_backward_input"),
            bytemuck::bytes_of(&p),
            &[weight.ro(2), dy.ro(5), dx.rw(6)],
            grid_1d(x.numel(), 64),
        )?;
    }
    if let Some((dw, acc)) = dweight.filter(|_| gemm.is_none()) {
        let wn = s.k * s.k * s.cin * s.cout;
        let chunks = (s.batch * s.in_h * s.in_w).div_ceil(WEIGHT_CHUNK).max(1);
        let partials = gpu.empty(&[chunks, wn])?;
        let p = s.params(partials.numel(), false, false, WEIGHT_CHUNK)?;
        gpu.dispatch(
            &KernelKey::new("conv_transpose2d", "conv_transpose2d_backward_weight"),
            bytemuck::bytes_of(&p),
            &[x.ro(1), dy.ro(5), partials.rw(7)],
            grid_1d(partials.numel(), 64),
        )?;
        reduce::sum_rows_into(gpu, &partials, wn, dw, acc)?;
    }
    if let Some((db, acc)) = dbias {
        reduce::sum_rows_into(gpu, dy, s.cout, db, acc)?;
    }
    Ok(())
}
