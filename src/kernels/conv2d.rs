//! Launchers for shaders/conv2d.wgsl (channels last, HWIO weights).

use std::rc::Rc;

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::matmul::{self, Operands, PackParams};
use super::matmul_tiled::{matmul_tiled_into, Geometry, OperandA, TiledGemm};
use super::{ensure_numel, ensure_shape, ensure_u32, flag, grid_1d, reduce};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};
use crate::tiles::Tunable;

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

/// Geometry of one convolution: x [B, H, W, Cin], weight [KH, KW, Cin, Cout].
#[derive(Clone, Copy, Debug)]
pub struct Conv2dShape {
    pub batch: usize,
    pub in_h: usize,
    pub in_w: usize,
    pub cin: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
}

impl Conv2dShape {
    pub fn of(x: &Tensor, weight: &Tensor, stride: usize, pad: usize) -> Result<Conv2dShape> {
        Conv2dShape::of_dims(x.shape(), weight, stride, pad)
    }
    /// The same for an input of shape `xs` that need not exist as a tensor.
    pub fn of_dims(xs: &[usize], weight: &Tensor, stride: usize, pad: usize) -> Result<Conv2dShape> {
        let ws = weight.shape();
        if xs.len() != 4 || ws.len() != 4 || xs[3] != ws[2] {
            bail!("conv2d: x must be [B, H, W, Cin] and weight [KH, KW, Cin, Cout]; got {:?} and {:?}", xs, ws);
        }
        if stride == 0 || xs[1] + 2 * pad < ws[0] || xs[2] + 2 * pad < ws[1] {
            bail!(
                "conv2d: a {}x{} kernel with stride {stride} and padding {pad} does not fit a {}x{} input",
                ws[0],
                ws[1],
                xs[1],
                xs[2]
            );
        }
        Ok(Conv2dShape {
            batch: xs[0],
            in_h: xs[1],
            in_w: xs[2],
            cin: xs[3],
            cout: ws[3],
            kh: ws[0],
            kw: ws[1],
            stride,
            pad,
        })
    }
    pub fn out_h(&self) -> usize {
        (self.in_h + 2 * self.pad - self.kh) / self.stride + 1
    }
    pub fn out_w(&self) -> usize {
        (self.in_w + 2 * self.pad - self.kw) / self.stride + 1
    }
    pub fn out_shape(&self) -> [usize; 4] {
        [self.batch, self.out_h(), self.out_w(), self.cout]
    }
    pub fn weight_len(&self) -> usize {
        self.kh * self.kw * self.cin * self.cout
    }
    pub fn flops(&self) -> f64 {
        2.0 * (self.batch * self.out_h() * self.out_w() * self.cout * self.kh * self.kw * self.cin) as f64
    }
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
    let Some(sg) = matmul::subgroup_gemm_fits(gpu, s.cout) else { return Ok(false) };
    let (m, n, k) = (s.batch * s.out_h() * s.out_w(), s.cout, s.kh * s.kw * s.cin);
    let pack_a = |r: PackParams| {
        let entry = if s.cin.is_multiple_of(4) { "matmul_pack_im2col_vec4" } else { "matmul_pack_im2col" };
        matmul::pack(gpu, entry, x, im2col_geometry(s, r))
    };
    let pack_b = |r: PackParams| matmul::pack_matrix_cached(gpu, weight, PackParams { ld: n as u32, ..r });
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
    let weight = &matmul::restored(gpu, weight)?;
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

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ImplicitParams {
    m: u32,
    n: u32,
    kpad: u32,
    has_bias: u32,
    accumulate: u32,
    alpha: f32,
    c_base: u32,
    c_row0: u32,
    k4: u32,
    geometry: ImplicitGeometry,
    relu_input: u32,
    texture_out: u32,
    _pad: u32,
}

/// The convolution's geometry as both implicit-im2col shaders read it (the tail of their Params).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ImplicitGeometry {
    cin4: u32,
    kw: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    stride: u32,
    pad: u32,
}

impl ImplicitGeometry {
    fn of(s: &Conv2dShape) -> ImplicitGeometry {
        ImplicitGeometry {
            cin4: (s.cin / 4) as u32,
            kw: s.kw as u32,
            in_h: s.in_h as u32,
            in_w: s.in_w as u32,
            out_h: s.out_h() as u32,
            out_w: s.out_w() as u32,
            stride: s.stride as u32,
            pad: s.pad as u32,
        }
    }
}

/// x [B, H, W, Cin] staged as the texture both implicit-im2col shaders read (texel
/// (x*cin4 + c4, b*H + y) = channels 4c4.. of pixel (b, y, x)); None where it cannot be (Cin not a
/// multiple of 4, or past the texture side).
pub(crate) fn stage_input(gpu: &Gpu, s: &Conv2dShape, x: &Tensor) -> Result<Option<Rc<Texture>>> {
    let side = gpu.max_texture_side() as usize;
    let (x_w, x_h) = (s.in_w * s.cin / 4, s.batch * s.in_h);
    if !s.cin.is_multiple_of(4) || x_w > side || x_h > side {
        return Ok(None);
    }
    if x_w.is_multiple_of(16) && gpu.can_copy_rows_to_texture() {
        return Ok(Some(Rc::new(gpu.texture_of_rows(x, x_w as u32, x_h as u32)?)));
    }
    let row = PackParams {
        ld: (s.in_w * s.cin) as u32,
        rows_end: x_h as u32,
        cols_end: (s.in_w * s.cin) as u32,
        tex_w: x_w as u32,
        tex_h: x_h as u32,
        ..Default::default()
    };
    Ok(Some(matmul::pack_matrix(gpu, x, row)?))
}

/// The implicit-im2col kernel's key (public for the shader validation test): one pipeline per
/// tile. Whether x is read through a ReLU and whether y goes to a buffer or to the next
/// convolution's staged input (`store_texel`) are parameters.
pub fn implicit_key(sg: u32, rows: u32, cols: u32) -> KernelKey {
    KernelKey::new("conv2d_subgroup", "conv2d_subgroup_forward")
        .with_consts(format!("const SG: u32 = {sg}u;\nconst ROWS: u32 = {rows}u;\n"))
        .with_generated(
            |a| matmul::subgroup_body(a[0], a[1], a[2], Operands::ImplicitA, "store_out", Some("col_terms"), false),
            [sg, rows, cols, 0],
        )
}

/// Where the implicit-im2col convolution writes y.
#[derive(Clone, Copy)]
pub(crate) enum ConvOut<'a> {
    /// y [B, OH, OW, Cout], accumulated onto when asked.
    Buffer(&'a Tensor),
    /// The next convolution's staged input (Cout a multiple of 4; never accumulated).
    Texture(&'a Texture),
}

/// Whether the implicit-im2col kernel takes this convolution, reading x staged as a texture.
pub(crate) fn implicit_fits(gpu: &Gpu, s: &Conv2dShape) -> Option<u32> {
    let sg = matmul::subgroup_width_fits(gpu, s.cout)?;
    let side = gpu.max_texture_side() as usize;
    let kpad = (s.kh * s.kw * s.cin).div_ceil(4 * sg as usize).max(1) * 4 * sg as usize;
    let staged = s.in_w * s.cin / 4 <= side && s.batch * s.in_h <= side;
    (s.cin.is_multiple_of(4) && kpad <= side && staged).then_some(sg)
}

/// The (width, height) of x [B, H, W, C] staged as the implicit-im2col kernel reads it.
pub(crate) fn staged_size(batch: usize, h: usize, w: usize, c: usize) -> (u32, u32) {
    ((w * c / 4) as u32, (batch * h) as u32)
}

/// The implicit-im2col weight-gradient kernel's key (public for the shader validation test).
pub fn weight_grad_key(sg: u32, rows: u32, cols: u32) -> KernelKey {
    KernelKey::new("conv2d_subgroup_weight", "conv2d_subgroup_backward_weight")
        .with_consts(format!("const SG: u32 = {sg}u;\nconst ROWS: u32 = {rows}u;\n"))
        .with_generated(
            |a| matmul::subgroup_body(a[0], a[1], a[2], Operands::ImplicitB, "store4", None, false),
            [sg, rows, cols, 0],
        )
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct WeightGradParams {
    m: u32,
    n: u32,
    kpad: u32,
    accumulate: u32,
    c_row0: u32,
    ld: u32,
    k_base: u32,
    k_end: u32,
    n4: u32,
    geometry: ImplicitGeometry,
    _pad: [u32; 3],
}

/// dW (+)= im2col(x)^T @ dy with conv2d_subgroup_weight.wgsl: dy^T packed per chunk of pixels,
/// im2col(x) read from x staged once as a texture; false where it cannot (Cin not a multiple of
/// 4, x past the texture side).
fn conv2d_weight_grad_implicit_into(
    gpu: &Gpu,
    sg: u32,
    s: &Conv2dShape,
    x: &Tensor,
    dy: &Tensor,
    dw: &Tensor,
    accumulate: bool,
) -> Result<bool> {
    let side = gpu.max_texture_side() as usize;
    let (m, n, npix) = (s.cout, s.kh * s.kw * s.cin, s.batch * s.out_h() * s.out_w());
    let (rows, cols) = matmul::gemm_tile_for(gpu, n);
    let (sg_us, rows_us, cols_us) = (sg as usize, rows as usize, cols as usize);
    let m_tex = m.div_ceil(rows_us) * rows_us;
    if m_tex > side {
        return Ok(false);
    }
    let Some(tx) = stage_input(gpu, s, x)? else {
        return Ok(false);
    };
    let n_tex = n.div_ceil(4 * sg_us * cols_us) * sg_us * cols_us;
    let key = weight_grad_key(sg, rows, cols);
    // dy^T's texture is K/4 texels wide: chunks of pixels up to the texture side.
    let k_chunk = (4 * side / (4 * sg_us)) * 4 * sg_us;
    for k0 in (0..npix).step_by(k_chunk) {
        let k_end = (k0 + k_chunk).min(npix);
        let kpad = (k_end - k0).div_ceil(4 * sg_us) * 4 * sg_us;
        // A = dy^T: element (co, q) is dy[q * Cout + co].
        let a = PackParams {
            ld: m as u32,
            trans: 1,
            rows_end: m as u32,
            col0: k0 as u32,
            cols_end: k_end as u32,
            tex_w: (kpad / 4) as u32,
            tex_h: m_tex as u32,
            ..Default::default()
        };
        let ta = matmul::pack_matrix(gpu, dy, a)?;
        let p = WeightGradParams {
            m: m as u32,
            n: n as u32,
            kpad: kpad as u32,
            accumulate: flag(accumulate || k0 > 0),
            c_row0: 0,
            ld: m as u32,
            k_base: k0 as u32,
            k_end: k_end as u32,
            n4: (n / 4) as u32,
            geometry: ImplicitGeometry::of(s),
            _pad: [0; 3],
        };
        gpu.dispatch(
            &key,
            bytemuck::bytes_of(&p),
            &[dw.rw(4), ta.sampled(5), tx.sampled(6)],
            [n_tex.div_ceil(sg_us * cols_us) as u32, m.div_ceil(rows_us) as u32, 1],
        )?;
    }
    Ok(true)
}

/// y (+)= conv2d(relu?(x), weight) + bias (+ residual, copied into y first) with
/// conv2d_subgroup.wgsl, which reads x staged once as a texture instead of a 9x im2col; false,
/// with nothing done, where it cannot (Cin not a multiple of 4, sizes past the texture side).
fn conv2d_implicit_into(
    gpu: &Gpu,
    sg: u32,
    s: &Conv2dShape,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    accumulate: bool,
    relu_input: bool,
    residual: Option<&Tensor>,
) -> Result<bool> {
    if implicit_fits(gpu, s) != Some(sg) {
        return Ok(false);
    }
    let Some(tx) = stage_input(gpu, s, x)? else {
        return Ok(false);
    };
    if let Some(r) = residual {
        gpu.copy(r.buffer(), y.buffer(), r.bytes());
    }
    let accumulate = accumulate || residual.is_some();
    conv2d_implicit_staged(gpu, sg, s, &tx, weight, bias, ConvOut::Buffer(y), accumulate, relu_input)?;
    Ok(true)
}

/// The texture the implicit-im2col kernel reads an HWIO weight [KH*KW*Cin = k, Cout = n] from
/// as its B operand: whole, columns padded to the tile, rows to whole broadcast chunks. It
/// depends on the weight and the tile only, not on the input, so one texture serves every size.
fn implicit_weight_region(sg: u32, cols: u32, k: usize, n: usize) -> PackParams {
    let (sg, cols) = (sg as usize, cols as usize);
    PackParams {
        ld: n as u32,
        rows_end: k as u32,
        cols_end: n as u32,
        tex_w: (n.div_ceil(4 * sg * cols) * sg * cols) as u32,
        tex_h: (k.div_ceil(4 * sg).max(1) * 4 * sg) as u32,
        ..Default::default()
    }
}

/// For a model that only infers: stages an HWIO convolution weight [KH, KW, Cin, Cout] into the
/// texture the implicit-im2col kernel reads, where that kernel takes it (at any input that fits
/// the texture side), and frees its buffer, as the encoder's GEMM weights are; whether it did. A
/// convolution that runs another way (an input past the texture side) gets the buffer back
/// (`matmul::restored`). The work recorded before must not read the weight after this.
pub fn hold_weight_as_texture(gpu: &Gpu, weight: &Tensor) -> Result<bool> {
    let &[kh, kw, cin, cout] = weight.shape() else {
        bail!("hold_weight_as_texture: a convolution weight is [KH, KW, Cin, Cout], got {:?}", weight.shape());
    };
    if weight.is_released() {
        return Ok(false);
    }
    let Some(sg) = matmul::subgroup_width_fits(gpu, cout) else { return Ok(false) };
    let region = implicit_weight_region(sg, matmul::conv_tile_for(gpu, cout).1, kh * kw * cin, cout);
    if !cin.is_multiple_of(4) || region.tex_h > gpu.max_texture_side() {
        return Ok(false);
    }
    matmul::hold_as_texture(gpu, weight, region)?;
    Ok(true)
}

/// The implicit-im2col convolution of x already staged as `tx` (`implicit_fits` holds).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv2d_implicit_staged(
    gpu: &Gpu,
    sg: u32,
    s: &Conv2dShape,
    tx: &Texture,
    weight: &Tensor,
    bias: Option<&Tensor>,
    out: ConvOut,
    accumulate: bool,
    relu_input: bool,
) -> Result<()> {
    let (m, n, k) = (s.batch * s.out_h() * s.out_w(), s.cout, s.kh * s.kw * s.cin);
    gpu.tiles.note_tunable(Tunable::Conv {
        batch: s.batch,
        h: s.in_h,
        w: s.in_w,
        cin: s.cin,
        cout: s.cout,
        size: s.kh,
        stride: s.stride,
        pad: s.pad,
    });
    let (rows, cols) = matmul::conv_tile_for(gpu, s.cout);
    let (sg_us, rows_us, cols_us) = (sg as usize, rows as usize, cols as usize);
    let kpad = k.div_ceil(4 * sg_us).max(1) * 4 * sg_us;
    if tx.size() != staged_size(s.batch, s.in_h, s.in_w, s.cin) || weight.numel() != s.weight_len() {
        bail!("conv2d: a staged input of {:?} and weight {:?} do not fit {:?}", tx.size(), weight.shape(), s);
    }
    if let ConvOut::Texture(t) = out {
        if t.size() != staged_size(s.batch, s.out_h(), s.out_w(), n) || !n.is_multiple_of(4) || accumulate {
            bail!("conv2d: {:?} cannot store its output into a {:?} staged texture", s, t.size());
        }
    }
    let n_tex = n.div_ceil(4 * sg_us * cols_us) * sg_us * cols_us;
    let tb = matmul::pack_matrix_cached(gpu, weight, implicit_weight_region(sg, cols, k, n))?;
    let bias_t = &matmul::bias_binding(gpu, bias)?;
    let key = implicit_key(sg, rows, cols);
    // One pipeline for both outputs binds both, the unused one a stand-in.
    let (stand_in_y, stand_in_tex);
    let (y, y_tex) = match out {
        ConvOut::Buffer(y) => {
            stand_in_tex = gpu.texture(1, 1)?;
            (y, &stand_in_tex)
        }
        ConvOut::Texture(t) => {
            stand_in_y = gpu.empty(&[4])?;
            (&stand_in_y, t)
        }
    };
    let max_groups = gpu.limits.max_compute_workgroups_per_dimension as usize;
    let m_chunk = max_groups * rows_us;
    for m0 in (0..m).step_by(m_chunk) {
        let m_count = m_chunk.min(m - m0);
        let p = ImplicitParams {
            m: m_count as u32,
            n: n as u32,
            kpad: kpad as u32,
            has_bias: flag(bias.is_some()),
            accumulate: flag(accumulate),
            alpha: 1.0,
            c_base: 0,
            c_row0: ensure_u32("conv2d", m0)?,
            k4: (k / 4) as u32,
            geometry: ImplicitGeometry::of(s),
            relu_input: flag(relu_input),
            texture_out: flag(matches!(out, ConvOut::Texture(_))),
            _pad: 0,
        };
        let groups = [n_tex.div_ceil(sg_us * cols_us) as u32, m_count.div_ceil(rows_us) as u32, 1];
        gpu.dispatch(
            &key,
            bytemuck::bytes_of(&p),
            &[bias_t.ro(3), y.rw(4), tx.sampled(5), tb.sampled(6), y_tex.storage(8)],
            groups,
        )?;
    }
    Ok(())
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
    let weight = &matmul::restored(gpu, weight)?;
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
    if let Some(sg) = matmul::subgroup_gemm_fits(gpu, s.cout) {
        // dW [(ky, kx, ci), co] = im2col(x)^T [(ky, kx, ci), pixels] @ dy [pixels, co].
        let pack_a = |r: PackParams| matmul::pack(gpu, "matmul_pack_im2col_t", x, im2col_geometry(s, r));
        let pack_b = |r: PackParams| matmul::pack_matrix(gpu, dy, PackParams { ld: s.cout as u32, ..r });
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
            && ((s.cout.is_multiple_of(4) && matmul::subgroup_width_fits(gpu, s.cin).is_some())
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
