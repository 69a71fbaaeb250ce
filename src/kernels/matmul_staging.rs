//! The subgroup GEMM's operands staged into textures (shaders/matmul_pack.wgsl): regions of a
//! matrix packed per dispatch or once per weight, a model's weights held as textures in place of
//! their buffers (with LayerScale folded in, or as 16-bit copies on the portable kernels), and
//! the weight given back as a buffer for a kernel that reads it some other way.

use std::rc::Rc;

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::matmul_tile::{gemm_tile_for, k_chunk_of, subgroup_gemm_fits};
use crate::gpu::{Bind, Gpu, KernelKey, Tensor, Texture};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
pub(crate) struct PackParams {
    pub base: u32,
    pub ld: u32,
    pub trans: u32,
    pub row0: u32,
    pub rows_end: u32,
    pub col0: u32,
    pub cols_end: u32,
    pub tex_w: u32,
    pub tex_h: u32,
    pub in_h: u32,
    pub in_w: u32,
    pub cin: u32,
    pub out_h: u32,
    pub out_w: u32,
    pub kw: u32,
    pub stride: u32,
    pub pad: u32,
    pub _pad: [u32; 3],
}

/// Packs `src` into a new texture with `entry` of matmul_pack.wgsl (entries ending in `_vec4`
/// read `src` as vec4s).
pub(crate) fn pack(gpu: &Gpu, entry: &'static str, src: &Tensor, p: PackParams) -> Result<Rc<Texture>> {
    pack_with(gpu, entry, src, p, vec![])
}

/// `pack` for an entry point that reads more bindings (`extra`, from binding 3 on).
pub(crate) fn pack_with(
    gpu: &Gpu,
    entry: &'static str,
    src: &Tensor,
    p: PackParams,
    extra: Vec<Bind>,
) -> Result<Rc<Texture>> {
    let tex = gpu.texture(p.tex_w, p.tex_h)?;
    let src_bind = if entry.ends_with("_vec4") { src.ro(4) } else { src.ro(1) };
    let mut binds = vec![src_bind, tex.storage(2)];
    binds.extend(extra);
    gpu.dispatch(
        &KernelKey::new("matmul_pack", entry),
        bytemuck::bytes_of(&p),
        &binds,
        [p.tex_w.div_ceil(16), p.tex_h.div_ceil(16), 1],
    )?;
    Ok(Rc::new(tex))
}

/// Packs a plain matrix region.
pub(crate) fn pack_matrix(gpu: &Gpu, src: &Tensor, p: PackParams) -> Result<Rc<Texture>> {
    pack(gpu, "matmul_pack", src, p)
}

/// Packs a matrix region, reusing the texture from the last call with the same parameters if
/// the tensor has not been written since: the B operand is usually a weight, packed once.
pub(crate) fn pack_matrix_cached(gpu: &Gpu, src: &Tensor, p: PackParams) -> Result<Rc<Texture>> {
    let key = bytemuck::bytes_of(&p).to_vec();
    if let Some(t) = src.staged(&key) {
        return Ok(t);
    }
    if src.is_released() {
        // A weight held only as its texture, asked for as an operand it was not staged into (a
        // fallback for an input past the texture side, another tile): packed from its buffer
        // given back for the purpose, and not cached, so that the staged texture stays the one
        // the usual path reads.
        return pack_matrix(gpu, &restored(gpu, src)?, p);
    }
    let t = pack_matrix(gpu, src, p)?;
    src.set_staged(key, t.clone());
    Ok(t)
}

/// Stages a weight of a model that only infers into `region` and frees its buffer once the
/// pack has run: from then on it is read only through that texture (`restored` gives the buffer
/// back for a kernel that reads it some other way).
pub(crate) fn hold_as_texture(gpu: &Gpu, w: &Tensor, region: PackParams) -> Result<()> {
    pack_matrix_cached(gpu, w, region)?;
    // The pack finished before the buffer goes (and the next weight's texture takes its memory).
    gpu.sync()?;
    w.release_buffer()
}

/// The weight `w` with a buffer: `w` itself, or where its buffer was released (a model that only
/// infers holds it as its staged texture) a new tensor of the same values unpacked from that
/// texture (`matmul_unpack`; at `--precision f16` its 16-bit values), for a kernel that reads the
/// weight some other way. An error where the texture cannot give the whole weight back.
pub(crate) fn restored(gpu: &Gpu, w: &Tensor) -> Result<Tensor> {
    if !w.is_released() {
        return Ok(w.clone());
    }
    let whole = w.last_staged().and_then(|(key, tex)| {
        let p: PackParams =
            (key.len() == std::mem::size_of::<PackParams>()).then(|| bytemuck::pod_read_unaligned(&key))?;
        let (rows, cols) = (p.rows_end as usize, p.cols_end as usize);
        let ld = if p.trans == 1 { rows } else { cols };
        let covers = p.base == 0 && p.row0 == 0 && p.col0 == 0 && p.ld as usize == ld && rows * cols == w.numel();
        (covers && p.tex_h as usize >= rows && 4 * p.tex_w as usize >= cols).then_some((p, tex))
    });
    let Some((p, tex)) = whole else {
        bail!(
            "a {:?} weight held only as a texture cannot be given its buffer back (it was not staged whole)",
            w.shape()
        );
    };
    let out = gpu.empty(w.shape())?;
    gpu.dispatch(
        &KernelKey::new("matmul_pack", "matmul_unpack"),
        bytemuck::bytes_of(&p),
        &[tex.sampled(5), out.rw(6)],
        [p.tex_w.div_ceil(16), p.tex_h.div_ceil(16), 1],
    )?;
    Ok(out)
}

/// Packs region `r` of a Linear weight w [N, K] as a GEMM's B operand (B = w^T).
pub(crate) fn pack_linear_weight(gpu: &Gpu, w: &Tensor, k: usize, r: PackParams) -> Result<Rc<Texture>> {
    pack_matrix_cached(gpu, w, PackParams { ld: k as u32, trans: 1, ..r })
}

/// The region of B [K, N] that the subgroup GEMM stages for its K chunk k0..k_end: whole
/// columns padded to the tile, rows padded to whole broadcast chunks. It depends on N and K
/// only, not on M, so a weight's texture serves every batch and image size.
pub(crate) fn b_operand_region(gpu: &Gpu, sg: u32, n: usize, (k0, k_end): (usize, usize)) -> PackParams {
    let kpad = (k_end - k0).div_ceil(4 * sg as usize).max(1) * 4 * sg as usize;
    PackParams {
        row0: k0 as u32,
        rows_end: k_end as u32,
        col0: 0,
        cols_end: n as u32,
        tex_w: b_operand_width(gpu, sg, n) as u32,
        tex_h: kpad as u32,
        ..Default::default()
    }
}

/// The region a subgroup GEMM stages all of a row-major B [K, N] as, in one K chunk, where that
/// GEMM takes it (None elsewhere): a transposed convolution's weight [Cin, K*K*Cout].
pub(crate) fn whole_b_operand_region(gpu: &Gpu, k: usize, n: usize) -> Option<PackParams> {
    subgroup_gemm_fits(gpu, n)
        .filter(|&sg| k <= k_chunk_of(gpu, sg))
        .map(|sg| PackParams { ld: n as u32, ..b_operand_region(gpu, sg, n, (0, k)) })
}

/// Texels across B's texture (and C's column groups): N padded to whole column tiles.
pub(crate) fn b_operand_width(gpu: &Gpu, sg: u32, n: usize) -> usize {
    let (sg, cols) = (sg as usize, gemm_tile_for(gpu, n).1 as usize);
    n.div_ceil(4 * sg * cols) * sg * cols
}

/// The region a subgroup GEMM over all of a Linear weight w [N, K] stages it as B = w^T in one K
/// chunk, where that GEMM runs on this device (None elsewhere: the portable kernels, or K over
/// one chunk). `what` names the caller in the shape error.
pub(crate) fn whole_linear_weight_region(gpu: &Gpu, w: &Tensor, what: &str) -> Result<Option<PackParams>> {
    let &[n, k] = w.shape() else {
        bail!("{what}: a Linear weight is [out, in], got {:?}", w.shape());
    };
    Ok(subgroup_gemm_fits(gpu, n).filter(|&sg| k <= k_chunk_of(gpu, sg)).map(|sg| PackParams {
        ld: k as u32,
        trans: 1,
        ..b_operand_region(gpu, sg, n, (0, k))
    }))
}

/// Stages a Linear weight w [N, K] into the texture that every subgroup GEMM reading it as B
/// then takes from `pack_matrix_cached`, where there is one (the subgroup path, K in one
/// chunk); whether it did. A model that only infers stages its weights so and frees their
/// buffers (`Tensor::release_buffer`).
pub fn stage_linear_weight(gpu: &Gpu, w: &Tensor) -> Result<bool> {
    let Some(p) = whole_linear_weight_region(gpu, w, "stage_linear_weight")? else {
        return stage_half_weight(gpu, w);
    };
    pack_matrix_cached(gpu, w, p)?;
    Ok(true)
}

/// Stages a Linear weight w [N, K] as `stage_linear_weight` does, with the LayerScale gamma [N]
/// that follows it folded in (B = w^T diag(gamma)), under a key of its own, and folds gamma into
/// the bias b [N] in place (b becomes gamma * b): the projection and fc2 of a model that only
/// infers then compute residual + A @ B + b with no column scale in the GEMM, and lavapipe
/// compiles one unrolled GEMM fewer (17 MB of resident memory for vits). Whether it did; b is
/// changed only where it did, and only the first time, so a folded bias always goes with a
/// folded texture (`folded_scaled_residual`). w's buffer can then be released, and neither may
/// be trained.
pub fn stage_scaled_linear(gpu: &Gpu, w: &Tensor, b: &Tensor, gamma: &Tensor) -> Result<bool> {
    let Some(p) = whole_linear_weight_region(gpu, w, "stage_scaled_linear")? else {
        // The portable GEMM scales its columns itself: nothing to fold.
        return stage_half_weight(gpu, w);
    };
    let n = w.shape()[0];
    if gamma.numel() != n || b.numel() != n {
        bail!("stage_scaled_linear: gamma {:?} and bias {:?} for a {:?} weight", gamma.shape(), b.shape(), w.shape());
    }
    if w.staged(&scaled_staging_key(&p)).is_some() {
        // Staged before: b holds gamma * b already.
        return Ok(true);
    }
    let tex = pack_with(gpu, "matmul_pack_col_scaled", w, p, vec![gamma.ro(3)])?;
    w.set_staged(scaled_staging_key(&p), tex);
    // Once here, where the GEMM took gamma * b from a multiply every pass (24 dispatches of a
    // vits forward).
    let folded = super::elementwise::mul_forward(gpu, b, gamma)?;
    gpu.copy_elements(&folded, 0, b, 0, n)?;
    Ok(true)
}

/// On the portable kernels at `--precision f16`: keeps a Linear weight's 16-bit copy, which the
/// portable GEMM then reads in its place (`matmul_tiled_into`), so that its buffer can be
/// released; whether it did (anywhere else it does nothing).
pub(crate) fn stage_half_weight(gpu: &Gpu, w: &Tensor) -> Result<bool> {
    if gpu.subgroup_size.is_some() || gpu.precision != crate::gpu::Precision::F16 {
        return Ok(false);
    }
    if w.half_copy().is_none() {
        w.set_half_copy(super::half::pack_half_forward(gpu, w)?);
    }
    Ok(true)
}

pub(crate) const LAYERSCALE_KEY: &[u8] = b"layerscale";

pub(crate) fn scaled_staging_key(p: &PackParams) -> Vec<u8> {
    let mut key = bytemuck::bytes_of(p).to_vec();
    key.extend_from_slice(LAYERSCALE_KEY);
    key
}

/// Whether w is held as a texture with a LayerScale folded in (`stage_scaled_linear`).
pub fn holds_folded_layerscale(w: &Tensor) -> bool {
    w.staged_key_ends_with(LAYERSCALE_KEY)
}

/// The texture `stage_scaled_linear` left for a GEMM of w over all of K = `k` in one chunk,
/// if it ran.
pub(crate) fn scaled_linear_weight(gpu: &Gpu, w: &Tensor) -> Result<Option<Rc<Texture>>> {
    let p = whole_linear_weight_region(gpu, w, "scaled_linear_weight")?;
    Ok(p.and_then(|p| w.staged(&scaled_staging_key(&p))))
}
