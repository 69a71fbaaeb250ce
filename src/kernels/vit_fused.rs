//! A ViT block's fused inference ops (called only from `autograd::fused`, where nothing
//! records): the projection or fc2 with LayerScale and the residual add in one GEMM, the whole
//! MLP with the hidden layer kept in the operand texture, the attention storing straight into
//! the projection's operand, and a Linear reading LayerNorm(x) as it stages it.

use std::rc::Rc;

use anyhow::{bail, Result};

use super::attention;
use super::layernorm;
use super::matmul::{gemm_tiles, matmul_forward, GemmOut, MatmulShape};
use super::matmul_staging::{pack, pack_linear_weight, pack_matrix, scaled_linear_weight, PackParams};
use super::matmul_tile::{gemm_tile_for, k_chunk_of, subgroup_gemm_fits};
use super::matmul_tiled::{matmul_tiled_into, TiledGemm};
use crate::gpu::{Gpu, Tensor, Texture};

/// `residual + A @ w^T diag(gamma) + gamma * b` (the residual already in `out`): the end of a ViT
/// block's attention or MLP, on w's LayerScale-folded texture and b's folded values where
/// `stage_scaled_linear` made them (false where it did not: then the caller scales the columns
/// in the GEMM).
#[allow(clippy::too_many_arguments)]
pub(crate) fn folded_scaled_residual(
    gpu: &Gpu,
    sg: u32,
    (m, n, k): (usize, usize, usize),
    w: &Tensor,
    b: &Tensor,
    out: &Tensor,
    pack_a: &dyn Fn(PackParams) -> Result<Rc<Texture>>,
) -> Result<bool> {
    let Some(tb) = scaled_linear_weight(gpu, w)? else {
        return Ok(false);
    };
    let pack_b = |_: PackParams| Ok(tb.clone());
    gemm_tiles(gpu, sg, (m, n, k), 0, Some(b), GemmOut::Buffer(out), 1.0, true, pack_a, &pack_b, None)?;
    Ok(true)
}

/// `residual + gamma * (act(x) @ w^T + b)` over the last dimension of x (w [N, K] as a PyTorch
/// Linear, gamma [N]): a ViT block's projection, LayerScale and residual add in one GEMM (the
/// residual is copied into the output and the GEMM accumulates onto it, scaled per column), with
/// GELU applied as x is staged when `gelu_input` (fc2 reading fc1's pre-activation). Inference
/// only: nothing in between is kept for a backward. Without the subgroup path, separate kernels.
pub fn linear_scaled_residual_forward(
    gpu: &Gpu,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    gamma: &Tensor,
    residual: &Tensor,
    gelu_input: bool,
) -> Result<Tensor> {
    let k = x.dim(-1);
    let m = x.numel() / k.max(1);
    let n = w.shape()[0];
    let s = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, k) };
    if w.numel() != n * k || residual.numel() != m * n || gamma.numel() != n || b.numel() != n {
        bail!(
            "linear_scaled_residual: x {:?}, w {:?}, b {:?}, gamma {:?}, residual {:?} do not fit",
            x.shape(),
            w.shape(),
            b.shape(),
            gamma.shape(),
            residual.shape()
        );
    }
    match subgroup_gemm_fits(gpu, n).filter(|&sg| k <= k_chunk_of(gpu, sg)) {
        Some(sg) => {
            let out = gpu.duplicate(residual)?;
            let entry = if gelu_input { "matmul_pack_gelu" } else { "matmul_pack" };
            let pack_a = |r: PackParams| pack(gpu, entry, x, PackParams { ld: k as u32, ..r });
            if !folded_scaled_residual(gpu, sg, (m, n, k), w, b, &out, &pack_a)? {
                let pack_b = |r: PackParams| pack_linear_weight(gpu, w, k, r);
                let c = GemmOut::Buffer(&out);
                gemm_tiles(gpu, sg, (m, n, k), 0, Some(b), c, 1.0, true, &pack_a, &pack_b, Some(gamma))?;
            }
            Ok(out)
        }
        None if gpu.subgroup_size.is_none() => {
            let out = gpu.duplicate(residual)?;
            let g = TiledGemm {
                trans_b: true,
                ldb: k,
                bias: Some(b),
                col_scale: Some(gamma),
                accumulate: true,
                gelu_a: gelu_input,
                ..TiledGemm::new(m, n, k, x, w, &out)
            };
            matmul_tiled_into(gpu, &g)?;
            Ok(out)
        }
        None => {
            use super::elementwise;
            let h = if gelu_input { elementwise::gelu_forward(gpu, x)? } else { x.clone() };
            let y = matmul_forward(gpu, &s, &h, w, Some(b))?;
            let y = elementwise::mul_forward(gpu, &y.reshape(residual.shape())?, gamma)?;
            elementwise::add_forward(gpu, residual, &y)
        }
    }
}

/// The A operand [m, k] of a Linear: a matrix, or LayerNorm(x), which on the subgroup path is
/// stored straight into the GEMM's operand texture (no normalised copy, no pack pass).
#[derive(Clone, Copy)]
pub enum LinearInput<'a> {
    Plain(&'a Tensor),
    LayerNorm { x: &'a Tensor, weight: &'a Tensor, bias: &'a Tensor, eps: f32 },
}

impl LinearInput<'_> {
    fn x(&self) -> &Tensor {
        match self {
            LinearInput::Plain(x) | LinearInput::LayerNorm { x, .. } => x,
        }
    }
    /// (m, k) of the operand.
    fn dims(&self) -> (usize, usize) {
        let k = self.x().dim(-1);
        (self.x().numel() / k.max(1), k)
    }
    /// The operand as a matrix (the paths without operand textures).
    fn matrix(&self, gpu: &Gpu) -> Result<Tensor> {
        match *self {
            LinearInput::Plain(x) => Ok(x.clone()),
            LinearInput::LayerNorm { x, weight, bias, eps } => {
                Ok(layernorm::layernorm_forward(gpu, x, weight, bias, eps)?.0)
            }
        }
    }
    /// The operand packed for a subgroup GEMM whose tile is `rows` high, in one K chunk.
    fn packed(&self, gpu: &Gpu, sg: u32, rows: usize) -> Result<Rc<Texture>> {
        let (m, k) = self.dims();
        let kpad = k.div_ceil(4 * sg as usize).max(1) * 4 * sg as usize;
        let (w, h) = ((kpad / 4) as u32, (m.div_ceil(rows) * rows) as u32);
        match *self {
            LinearInput::Plain(x) => {
                let p = PackParams {
                    ld: k as u32,
                    rows_end: m as u32,
                    cols_end: k as u32,
                    tex_w: w,
                    tex_h: h,
                    ..Default::default()
                };
                pack_matrix(gpu, x, p)
            }
            LinearInput::LayerNorm { x, weight, bias, eps } => {
                let tex = gpu.texture(w, h)?;
                layernorm::layernorm_packed_into(gpu, x, weight, bias, eps, &tex)?;
                Ok(Rc::new(tex))
            }
        }
    }
    /// Whether `packed` can stage it for a GEMM with `rows`-high tiles on this adapter.
    fn packs(&self, gpu: &Gpu, sg: u32, rows: usize) -> bool {
        let (m, k) = self.dims();
        let normed_ok = match self {
            LinearInput::Plain(_) => true,
            LinearInput::LayerNorm { .. } => k.is_multiple_of(4),
        };
        normed_ok && k <= k_chunk_of(gpu, sg) && m.div_ceil(rows) * rows <= gpu.max_texture_side() as usize
    }
}

/// A GEMM operand already staged: hands out `tex` where its region is exactly the texture.
pub(crate) fn staged_operand<'t>(
    tex: &'t Rc<Texture>,
    what: &'static str,
) -> impl Fn(PackParams) -> Result<Rc<Texture>> + 't {
    move |r: PackParams| {
        if (r.tex_w, r.tex_h) != tex.size() {
            bail!("{what}: the GEMM wants a {}x{} operand, the staged one is {:?}", r.tex_w, r.tex_h, tex.size());
        }
        Ok(tex.clone())
    }
}

/// `input @ w^T + b` (w [N, K], a PyTorch Linear), over the last dimension of the input.
pub fn linear_forward(gpu: &Gpu, input: LinearInput, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (m, k) = input.dims();
    let n = w.shape()[0];
    if w.numel() != n * k || b.numel() != n {
        bail!("linear: input {:?}, w {:?}, b {:?} do not fit", input.x().shape(), w.shape(), b.shape());
    }
    let mut shape = input.x().shape().to_vec();
    *shape.last_mut().unwrap() = n;
    let s = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, k) };
    match subgroup_gemm_fits(gpu, n) {
        Some(sg) if input.packs(gpu, sg, gemm_tile_for(gpu, n).0 as usize) => {
            let ta = input.packed(gpu, sg, gemm_tile_for(gpu, n).0 as usize)?;
            let y = gpu.empty(&shape)?;
            let pack_w = |r: PackParams| pack_linear_weight(gpu, w, k, r);
            let out = GemmOut::Buffer(&y);
            gemm_tiles(gpu, sg, (m, n, k), 0, Some(b), out, 1.0, false, &staged_operand(&ta, "linear"), &pack_w, None)?;
            Ok(y)
        }
        _ => Ok(matmul_forward(gpu, &s, &input.matrix(gpu)?, w, Some(b))?.reshape(&shape)?),
    }
}

/// `residual + gamma * (gelu(input @ w1^T + b1) @ w2^T + b2)` over the last dimension of the
/// input (w1 [H, K], w2 [N, H] as PyTorch Linears, gamma [N]): a ViT block's MLP with its
/// LayerScale and residual add, its LayerNorm too when the input is one. On the subgroup path
/// fc1 stores gelu(fc1) straight into the texture that fc2 reads as its operand, so the hidden
/// layer never exists as a buffer and is never packed. Inference only: nothing in between is
/// kept for a backward.
#[allow(clippy::too_many_arguments)]
pub fn mlp_scaled_residual_forward(
    gpu: &Gpu,
    input: LinearInput,
    w1: &Tensor,
    b1: &Tensor,
    w2: &Tensor,
    b2: &Tensor,
    gamma: &Tensor,
    residual: &Tensor,
) -> Result<Tensor> {
    let (m, k) = input.dims();
    let (hidden, n) = (w1.shape()[0], w2.shape()[0]);
    if w1.numel() != hidden * k || b1.numel() != hidden || w2.numel() != n * hidden {
        bail!(
            "mlp: input {:?}, fc1 {:?} + {:?}, fc2 {:?} do not fit",
            input.x().shape(),
            w1.shape(),
            b1.shape(),
            w2.shape()
        );
    }
    let (rows1, rows2) = (gemm_tile_for(gpu, hidden).0 as usize, gemm_tile_for(gpu, n).0 as usize);
    let fused = subgroup_gemm_fits(gpu, hidden).filter(|&sg| {
        subgroup_gemm_fits(gpu, n).is_some()
            && input.packs(gpu, sg, rows1)
            && hidden <= k_chunk_of(gpu, sg)
            && m.div_ceil(rows2) * rows2 <= gpu.max_texture_side() as usize
    });
    let Some(sg) = fused else {
        let pre = linear_forward(gpu, LinearInput::Plain(&input.matrix(gpu)?), w1, b1)?;
        return linear_scaled_residual_forward(gpu, &pre, w2, b2, gamma, residual, true);
    };
    if residual.numel() != m * n || gamma.numel() != n || b2.numel() != n {
        bail!("mlp: fc2 {:?}, gamma {:?}, residual {:?} do not fit", b2.shape(), gamma.shape(), residual.shape());
    }
    let ta = input.packed(gpu, sg, rows1)?;
    // The hidden layer as fc2's A operand: K = hidden padded to whole broadcast chunks, rows
    // padded to fc2's tile (rows past m are computed by fc2 but never stored).
    let kpad = hidden.div_ceil(4 * sg as usize) * 4 * sg as usize;
    let h = Rc::new(gpu.texture((kpad / 4) as u32, (m.div_ceil(rows2) * rows2) as u32)?);
    let pack_w1 = |r: PackParams| pack_linear_weight(gpu, w1, k, r);
    let into_h = GemmOut::Texture { tex: &h, gelu: true };
    gemm_tiles(
        gpu,
        sg,
        (m, hidden, k),
        0,
        Some(b1),
        into_h,
        1.0,
        false,
        &staged_operand(&ta, "mlp fc1"),
        &pack_w1,
        None,
    )?;
    drop(ta);
    let out = gpu.duplicate(residual)?;
    let pack_h = staged_operand(&h, "mlp fc2");
    if folded_scaled_residual(gpu, sg, (m, n, hidden), w2, b2, &out, &pack_h)? {
        return Ok(out);
    }
    let pack_w2 = |r: PackParams| pack_linear_weight(gpu, w2, hidden, r);
    let c = GemmOut::Buffer(&out);
    gemm_tiles(gpu, sg, (m, n, hidden), 0, Some(b2), c, 1.0, true, &pack_h, &pack_w2, Some(gamma))?;
    Ok(out)
}

/// `residual + gamma * (attention(qkv) @ w^T + b)` (qkv [B, N, 3D], w [N', D]): a ViT block's
/// attention, projection, LayerScale and residual add. On the subgroup path the attention
/// stores O straight into the texture the projection reads as its operand (no O buffer, no
/// pack pass). Inference only.
pub fn attention_proj_residual_forward(
    gpu: &Gpu,
    qkv: &Tensor,
    heads: usize,
    w: &Tensor,
    b: &Tensor,
    gamma: &Tensor,
    residual: &Tensor,
) -> Result<Tensor> {
    let qs = qkv.shape();
    let (m, k, n) = (qs[..qs.len().saturating_sub(1)].iter().product::<usize>(), qkv.dim(-1) / 3, w.shape()[0]);
    let rows = gemm_tile_for(gpu, n).0 as usize;
    let fits = subgroup_gemm_fits(gpu, n).filter(|&sg| {
        k <= k_chunk_of(gpu, sg) && m.div_ceil(rows) * rows <= gpu.max_texture_side() as usize && k.is_multiple_of(4)
    });
    if let Some(sg) = fits {
        if w.numel() != n * k || b.numel() != n || gamma.numel() != n || residual.numel() != m * n {
            bail!("attention projection: qkv {:?}, w {:?}, residual {:?} do not fit", qs, w.shape(), residual.shape());
        }
        // Asked before the texture is taken: the pool keeps every size it ever creates.
        if attention::stores_into_texture(gpu, qkv, heads, 4 * sg as usize)? {
            let o = Rc::new(gpu.texture((k / 4) as u32, (m.div_ceil(rows) * rows) as u32)?);
            attention::attention_into_texture(gpu, qkv, heads, &o)?;
            let out = gpu.duplicate(residual)?;
            let pack_o = staged_operand(&o, "attention projection");
            if folded_scaled_residual(gpu, sg, (m, n, k), w, b, &out, &pack_o)? {
                return Ok(out);
            }
            let pack_w = |r: PackParams| pack_linear_weight(gpu, w, k, r);
            let c = GemmOut::Buffer(&out);
            gemm_tiles(gpu, sg, (m, n, k), 0, Some(b), c, 1.0, true, &pack_o, &pack_w, Some(gamma))?;
            return Ok(out);
        }
    }
    let (o, _lse) = attention::attention_forward(gpu, qkv, heads)?;
    linear_scaled_residual_forward(gpu, &o, w, b, gamma, residual, false)
}
