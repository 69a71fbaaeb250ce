//! Launchers for the implicit-im2col convolutions on the subgroup family
//! (shaders/conv2d_subgroup.wgsl forward, shaders/conv2d_subgroup_weight.wgsl the weight
//! gradient): x staged as a texture and gathered by the GEMM's A (or B) operand, so no im2col
//! buffer is written; and the weights they hold as textures. conv2d.rs chooses when they run.

use std::rc::Rc;

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::conv2d_shape::Conv2dShape;
use super::matmul::{self, Operands};
use super::matmul_staging;
use super::matmul_staging::PackParams;
use super::matmul_tile;
use super::{ensure_u32, flag};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};
use crate::tiles::Tunable;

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
    Ok(Some(matmul_staging::pack_matrix(gpu, x, row)?))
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
    let sg = matmul_tile::subgroup_width_fits(gpu, s.cout)?;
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
pub(super) fn conv2d_weight_grad_implicit_into(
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
    let (rows, cols) = matmul_tile::gemm_tile_for(gpu, n);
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
        let ta = matmul_staging::pack_matrix(gpu, dy, a)?;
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
pub(super) fn conv2d_implicit_into(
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
/// (`matmul_staging::restored`). The work recorded before must not read the weight after this.
pub fn hold_weight_as_texture(gpu: &Gpu, weight: &Tensor) -> Result<bool> {
    let &[kh, kw, cin, cout] = weight.shape() else {
        bail!("hold_weight_as_texture: a convolution weight is [KH, KW, Cin, Cout], got {:?}", weight.shape());
    };
    if weight.is_released() {
        return Ok(false);
    }
    let Some(sg) = matmul_tile::subgroup_width_fits(gpu, cout) else { return Ok(false) };
    let region = implicit_weight_region(sg, matmul_tile::conv_tile_for(gpu, cout).1, kh * kw * cin, cout);
    if !cin.is_multiple_of(4) || region.tex_h > gpu.max_texture_side() {
        return Ok(false);
    }
    matmul_staging::hold_as_texture(gpu, weight, region)?;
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
    let (rows, cols) = matmul_tile::conv_tile_for(gpu, s.cout);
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
    let tb = matmul_staging::pack_matrix_cached(gpu, weight, implicit_weight_region(sg, cols, k, n))?;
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
