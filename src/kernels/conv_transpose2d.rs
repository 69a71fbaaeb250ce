//! Launchers for shaders/conv_transpose2d.wgsl (kernel == stride; channels last).

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::matmul::{self, GemmOut};
use super::matmul_staging;
use super::matmul_staging::PackParams;
use super::matmul_tile;
use super::matmul_tiled::{matmul_tiled_into, OperandA, TiledGemm};
use super::{ensure_numel, ensure_shape, ensure_u32, flag, grid_1d, reduce};
use crate::gpu::{Bind, Gpu, KernelKey, Tensor};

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

/// x [B, H, W, Cin], weight [Cin, K, K, Cout] -> [B, H*K, W*K, Cout].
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
        if xs.len() != 4 || ws.len() != 4 || ws[1] != ws[2] || xs[3] != ws[0] || ws[1] == 0 {
            bail!("conv_transpose2d: x must be [B, H, W, Cin] and weight [Cin, K, K, Cout]; got {:?} and {:?}", xs, ws);
        }
        Ok(ConvTransposeShape { batch: xs[0], in_h: xs[1], in_w: xs[2], cin: xs[3], cout: ws[3], k: ws[1] })
    }
    pub fn out_shape(&self) -> [usize; 4] {
        [self.batch, self.in_h * self.k, self.in_w * self.k, self.cout]
    }
    fn pixels(&self) -> usize {
        self.batch * self.in_h * self.in_w
    }
    /// The GEMM's width: a row holds the K*K output pixels of one input pixel, (ky, kx, o).
    fn taps_width(&self) -> usize {
        self.k * self.k * self.cout
    }
    /// Moves `numel` elements between the GEMM's [pixels, K*K*Cout] layout and the interleaved
    /// one: `entries` = [scalar, vec4] scatter or gather, the vec4 one (with its bindings) where
    /// Cout is a multiple of 4.
    fn move_taps(
        &self,
        gpu: &Gpu,
        entries: [&'static str; 2],
        numel: usize,
        has_bias: bool,
        scalar_binds: &[Bind],
        vec4_binds: &[Bind],
    ) -> Result<()> {
        let key = |entry| KernelKey::new("conv_transpose2d", entry);
        let (key, n, binds) = if self.cout.is_multiple_of(4) {
            (key(entries[1]), numel / 4, vec4_binds)
        } else {
            (key(entries[0]), numel, scalar_binds)
        };
        let p = self.params(n, has_bias, false, 0)?;
        gpu.dispatch(&key, bytemuck::bytes_of(&p), binds, grid_1d(n, 64))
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

/// y = conv_transpose2d(x, weight) + bias. On a GEMM path the whole layer is one GEMM,
/// x [pixels, Cin] @ weight [Cin, K*K*Cout], scattered (with the bias) into the interleaved
/// output: one multiply of N = K*K*Cout where there were K*K of N = Cout (on lavapipe the k4 s4
/// upsampler's 16 per-tap GEMMs of 48 columns ran at 1.4 GFLOP/s, and a GPU would idle through
/// them). Elsewhere a direct kernel.
pub fn conv_transpose2d_forward(gpu: &Gpu, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let s = ConvTransposeShape::of(x, weight)?;
    if let Some(b) = bias {
        ensure_numel("conv_transpose2d bias", b, s.cout)?;
    }
    let y = gpu.empty(&s.out_shape())?;
    let (pixels, width) = (s.pixels(), s.taps_width());
    let subgroup = matmul_tile::subgroup_gemm_fits(gpu, width);
    // The direct kernel and the portable GEMM read the weight's buffer.
    let restored;
    let weight = if subgroup.is_none() {
        restored = matmul_staging::restored(gpu, weight)?;
        &restored
    } else {
        weight
    };
    if gpu.subgroup_size.is_some() && subgroup.is_none() {
        let p = s.params(y.numel(), bias.is_some(), false, 0)?;
        gpu.dispatch(
            &KernelKey::new("conv_transpose2d", "conv_transpose2d_forward"),
            bytemuck::bytes_of(&p),
            &[x.ro(1), weight.ro(2), bias.unwrap_or(weight).ro(3), y.rw(4)],
            grid_1d(y.numel(), 64),
        )?;
        return Ok(y);
    }
    let taps = gpu.empty(&[pixels, width])?;
    match subgroup {
        // The portable GEMM reads both operands in place.
        None => matmul_tiled_into(gpu, &TiledGemm::new(pixels, width, s.cin, x, weight, &taps))?,
        Some(sg) => {
            let pack_x = |r: PackParams| matmul_staging::pack_matrix(gpu, x, PackParams { ld: s.cin as u32, ..r });
            // The weight is packed once and reused until the optimizer writes it.
            let pack_w =
                |r: PackParams| matmul_staging::pack_matrix_cached(gpu, weight, PackParams { ld: width as u32, ..r });
            matmul::gemm_tiles(
                gpu,
                sg,
                (pixels, width, s.cin),
                0,
                None,
                GemmOut::Buffer(&taps),
                1.0,
                false,
                &pack_x,
                &pack_w,
                None,
            )?;
        }
    }
    // A stand-in where there is no bias: the weight may be held only as its texture.
    let bias_or = matmul::bias_binding(gpu, bias)?;
    s.move_taps(
        gpu,
        ["conv_transpose2d_scatter", "conv_transpose2d_scatter_vec4"],
        taps.numel(),
        bias.is_some(),
        &[bias_or.ro(3), y.rw(4), taps.rw(7)],
        &[bias_or.ro(8), y.rw(9), taps.rw(10)],
    )?;
    Ok(y)
}

/// For a model that only infers: stages a transposed convolution's weight [Cin, K, K, Cout]
/// into the texture its GEMM reads, where the subgroup GEMM takes it (in one K chunk), and frees
/// its buffer, as `conv2d_subgroup::hold_weight_as_texture` does; whether it did. The direct kernel and
/// the portable GEMM get the buffer back (`matmul_staging::restored`).
pub fn hold_weight_as_texture(gpu: &Gpu, weight: &Tensor) -> Result<bool> {
    let &[cin, k, _, cout] = weight.shape() else {
        bail!(
            "hold_weight_as_texture: a transposed convolution's weight is [Cin, K, K, Cout], got {:?}",
            weight.shape()
        );
    };
    let Some(region) = matmul_staging::whole_b_operand_region(gpu, cin, k * k * cout) else { return Ok(false) };
    if weight.is_released() {
        return Ok(false);
    }
    matmul_staging::hold_as_texture(gpu, weight, region)?;
    Ok(true)
}

/// Backward on a GEMM path (the subgroup one with `Some(sg)`, else the portable one): dy gathered
/// into the GEMM's layout G [pixels, K*K*Cout], then dx (+)= G @ w^T and dw (+)= x^T @ G, which
/// is the weight's own layout [Cin, K*K*Cout].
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
    let (pixels, width) = (s.pixels(), s.taps_width());
    let g = gpu.empty(&[pixels, width])?;
    s.move_taps(
        gpu,
        ["conv_transpose2d_gather", "conv_transpose2d_gather_vec4"],
        g.numel(),
        false,
        &[dy.ro(5), g.rw(7)],
        &[dy.ro(11), g.rw(10)],
    )?;
    let Some(sg) = sg else {
        if let Some((dx, acc)) = dx {
            // dx [pixels, Cin] (+)= G @ w^T, w [Cin, K*K*Cout] read transposed.
            let t = TiledGemm {
                trans_b: true,
                ldb: width,
                accumulate: acc,
                ..TiledGemm::new(pixels, s.cin, width, &g, weight, dx)
            };
            matmul_tiled_into(gpu, &t)?;
        }
        if let Some((dw, acc)) = dweight {
            // dw [Cin, K*K*Cout] (+)= x^T @ G: x [pixels, Cin] read transposed.
            let t = TiledGemm {
                op_a: OperandA::Matrix { trans: true, ld: s.cin },
                accumulate: acc,
                ..TiledGemm::new(s.cin, width, pixels, x, &g, dw)
            };
            matmul_tiled_into(gpu, &t)?;
        }
        return Ok(());
    };
    let pack_g = |r: PackParams| matmul_staging::pack_matrix(gpu, &g, PackParams { ld: width as u32, ..r });
    if let Some((dx, acc)) = dx {
        let pack_wt =
            |r: PackParams| matmul_staging::pack_matrix(gpu, weight, PackParams { ld: width as u32, trans: 1, ..r });
        matmul::gemm_tiles(
            gpu,
            sg,
            (pixels, s.cin, width),
            0,
            None,
            GemmOut::Buffer(dx),
            1.0,
            acc,
            &pack_g,
            &pack_wt,
            None,
        )?;
    }
    if let Some((dw, acc)) = dweight {
        // op(A)[ci, pixel] = x[pixel, ci]: x transposed.
        let pack_xt =
            |r: PackParams| matmul_staging::pack_matrix(gpu, x, PackParams { ld: s.cin as u32, trans: 1, ..r });
        matmul::gemm_tiles(
            gpu,
            sg,
            (s.cin, width, pixels),
            0,
            None,
            GemmOut::Buffer(dw),
            1.0,
            acc,
            &pack_xt,
            &pack_g,
            None,
        )?;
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
        // dx is Cin wide, dW K*K*Cout.
        matmul_tile::subgroup_gemm_fits(gpu, s.cin).and(matmul_tile::subgroup_gemm_fits(gpu, s.taps_width())).map(Some)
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
        let chunks = s.pixels().div_ceil(WEIGHT_CHUNK).max(1);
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
