//! The shape of a fused attention (batch, tokens, heads, head dims from a qkv tensor) and its
//! operands staged for the subgroup kernels, the parameters every attention shader takes, and whether the subgroup kernels fit a shape: what
//! the forward (`attention`) and the subgroup backward (`attention_subgroup_backward`) share.

use std::rc::Rc;

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::matmul_staging::{self, PackParams};
use super::{ensure_u32, flag};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};
use crate::tiles::{Config, TunedKernel};

/// The Params of the attention shaders (shaders/common/attention_params.wgsl).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct Params {
    pub(crate) batch: u32,
    pub(crate) tokens: u32,
    pub(crate) heads: u32,
    pub(crate) accumulate: u32,
    pub(crate) scale: f32,
    pub(crate) b: u32,
    pub(crate) kblocks: u32,
    pub(crate) _pad: u32,
}

/// Attention over a fused qkv tensor [B, N, 3*H*hd].
#[derive(Clone, Copy, Debug)]
pub struct AttentionShape {
    pub batch: usize,
    pub tokens: usize,
    pub heads: usize,
    pub head_dim: usize,
}

impl AttentionShape {
    pub fn of(qkv: &Tensor, heads: usize) -> Result<AttentionShape> {
        let s = qkv.shape();
        if s.len() != 3 || !s[2].is_multiple_of(3 * heads.max(1)) {
            bail!("attention: qkv must be [B, N, 3*heads*head_dim] with {heads} heads, got {:?}", s);
        }
        let head_dim = s[2] / (3 * heads);
        if !head_dim.is_multiple_of(4) || head_dim == 0 {
            bail!("attention: head dim {head_dim} must be a positive multiple of 4");
        }
        Ok(AttentionShape { batch: s[0], tokens: s[1], heads, head_dim })
    }
    pub(crate) fn dim(&self) -> usize {
        self.heads * self.head_dim
    }
    pub(crate) fn params(&self, accumulate: bool) -> Result<Params> {
        ensure_u32("attention", self.batch * self.tokens * 3 * self.dim())?;
        Ok(Params {
            batch: self.batch as u32,
            tokens: self.tokens as u32,
            heads: self.heads as u32,
            accumulate: flag(accumulate),
            scale: 1.0 / (self.head_dim as f32).sqrt(),
            b: 0,
            kblocks: 0,
            _pad: 0,
        })
    }
    pub(crate) fn key(&self, entry: &'static str) -> KernelKey {
        KernelKey::new("attention", entry).with_consts(format!("const HD4: u32 = {}u;", self.head_dim / 4))
    }
    pub(crate) fn groups(&self) -> [u32; 3] {
        [self.tokens.div_ceil(64) as u32, self.heads as u32, 1]
    }
    /// Rows [0, tokens) x columns [col, col + D) of `src` (row length `ld`) for batch entry `b`,
    /// as a texture of D/4 x tokens texels.
    pub(crate) fn rows_texture(&self, gpu: &Gpu, src: &Tensor, b: usize, ld: usize, col: usize) -> Result<Rc<Texture>> {
        self.rows_texture_padded(gpu, src, b, ld, col, self.tokens)
    }
    /// The same, zero-padded to `height` rows.
    pub(crate) fn rows_texture_padded(
        &self,
        gpu: &Gpu,
        src: &Tensor,
        b: usize,
        ld: usize,
        col: usize,
        height: usize,
    ) -> Result<Rc<Texture>> {
        let side = gpu.max_texture_side() as usize;
        if height > side || self.dim() / 4 > side {
            bail!("attention: {} tokens exceed this device's {side}-texel texture side", self.tokens);
        }
        let p = PackParams {
            base: ensure_u32("attention", b * self.tokens * ld + col)?,
            ld: ld as u32,
            rows_end: self.tokens as u32,
            cols_end: self.dim() as u32,
            tex_w: (self.dim() / 4) as u32,
            tex_h: height as u32,
            ..Default::default()
        };
        matmul_staging::pack_matrix(gpu, src, p)
    }
    /// The same rows transposed: texture of `pad`/4 x D texels, texel (token/4, d) holding
    /// tokens token .. token+3 of column d (zero past the token count).
    pub(crate) fn cols_texture(
        &self,
        gpu: &Gpu,
        src: &Tensor,
        b: usize,
        ld: usize,
        col: usize,
        pad: usize,
    ) -> Result<Rc<Texture>> {
        let p = PackParams {
            base: ensure_u32("attention", b * self.tokens * ld + col)?,
            ld: ld as u32,
            trans: 1,
            rows_end: self.dim() as u32,
            cols_end: self.tokens as u32,
            tex_w: (pad / 4) as u32,
            tex_h: self.dim() as u32,
            ..Default::default()
        };
        matmul_staging::pack_matrix(gpu, src, p)
    }
    /// Query rows per chunk of the portable path, so that `buffers` score buffers of
    /// [heads, rows, tokens] hold at most `chunk_bytes` together (and each fits a binding).
    pub(crate) fn chunk_rows(&self, gpu: &Gpu, chunk_bytes: usize, buffers: usize) -> usize {
        let budget = (chunk_bytes / buffers).min(gpu.max_binding_bytes() as usize) / 4;
        (budget / (self.heads * self.tokens).max(1)).clamp(1, self.tokens.max(1))
    }
    pub fn flops(&self) -> f64 {
        4.0 * (self.batch * self.heads * self.tokens * self.tokens * self.head_dim) as f64
    }
}

/// Whether the subgroup forward runs this attention (the head dim splits evenly over the lanes).
pub(crate) fn subgroup_fits(gpu: &Gpu, s: &AttentionShape) -> Option<u32> {
    let sg = gpu.subgroup_size?;
    let side = gpu.max_texture_side() as usize;
    let (sg_us, rows) = (sg as usize, subgroup_rows(gpu, s.head_dim) as usize);
    let keys_pad = s.tokens.div_ceil(4 * sg_us) * 4 * sg_us;
    let fits = (s.head_dim / 4).is_multiple_of(sg_us) && keys_pad.max(s.dim()) <= side;
    (fits && s.tokens.div_ceil(rows) * rows <= side).then_some(sg)
}

/// Query rows per workgroup of the subgroup forward: more rows amortise each lane's key and
/// value texel loads (the adapter's kernel plan, `tiles::plan`).
pub(crate) fn subgroup_rows(gpu: &Gpu, head_dim: usize) -> u32 {
    let (rows, from) = match gpu.tiles.tuned().attention.get(head_dim) {
        Some((r, exact)) => (r, if exact { "tuned" } else { "tuned, any shape" }),
        None => (gpu.tiles.plan().attention_rows, "plan"),
    };
    gpu.tiles.note_tile(TunedKernel::Attention, head_dim, Config::Rows(rows), from);
    rows
}
