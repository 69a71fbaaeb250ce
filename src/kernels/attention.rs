//! Launchers for shaders/attention.wgsl.

use std::rc::Rc;

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::matmul::{self, PackParams};
use super::{ensure_shape, ensure_u32, flag};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    batch: u32,
    tokens: u32,
    heads: u32,
    accumulate: u32,
    scale: f32,
    b: u32,
    _pad1: u32,
    _pad2: u32,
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
    fn dim(&self) -> usize {
        self.heads * self.head_dim
    }
    fn params(&self, accumulate: bool) -> Result<Params> {
        ensure_u32("attention", self.batch * self.tokens * 3 * self.dim())?;
        Ok(Params {
            batch: self.batch as u32,
            tokens: self.tokens as u32,
            heads: self.heads as u32,
            accumulate: flag(accumulate),
            scale: 1.0 / (self.head_dim as f32).sqrt(),
            b: 0,
            _pad1: 0,
            _pad2: 0,
        })
    }
    fn key(&self, entry: &'static str) -> KernelKey {
        KernelKey::new("attention", entry).with_consts(format!("const HD4: u32 = {}u;", self.head_dim / 4))
    }
    fn groups(&self) -> [u32; 3] {
        [self.tokens.div_ceil(64) as u32, self.heads as u32, 1]
    }
    /// Rows [0, tokens) x columns [col, col + D) of `src` (row length `ld`) for batch entry `b`,
    /// as a texture of D/4 x tokens texels.
    fn rows_texture(&self, gpu: &Gpu, src: &Tensor, b: usize, ld: usize, col: usize) -> Result<Rc<Texture>> {
        let side = gpu.max_texture_side() as usize;
        if self.tokens > side || self.dim() / 4 > side {
            bail!("attention: {} tokens exceed this device's {side}-texel texture side", self.tokens);
        }
        let p = PackParams {
            base: ensure_u32("attention", b * self.tokens * ld + col)?,
            ld: ld as u32,
            rows_end: self.tokens as u32,
            cols_end: self.dim() as u32,
            tex_w: (self.dim() / 4) as u32,
            tex_h: self.tokens as u32,
            ..Default::default()
        };
        matmul::pack_matrix(gpu, src, p)
    }
    pub fn flops(&self) -> f64 {
        4.0 * (self.batch * self.heads * self.tokens * self.tokens * self.head_dim) as f64
    }
}

/// Returns out [B, N, H*hd] and the log-sum-exp of each score row [B, H, N] (the backward's only
/// saved statistic: memory stays linear in N).
pub fn attention_forward(gpu: &Gpu, qkv: &Tensor, heads: usize) -> Result<(Tensor, Tensor)> {
    let s = AttentionShape::of(qkv, heads)?;
    let out = gpu.empty(&[s.batch, s.tokens, s.dim()])?;
    let lse = gpu.empty(&[s.batch, s.heads, s.tokens])?;
    let (d, ld) = (s.dim(), 3 * s.dim());
    for b in 0..s.batch {
        let k = s.rows_texture(gpu, qkv, b, ld, d)?;
        let v = s.rows_texture(gpu, qkv, b, ld, 2 * d)?;
        let p = Params { b: b as u32, ..s.params(false)? };
        gpu.dispatch(
            &s.key("attention_forward"),
            bytemuck::bytes_of(&p),
            &[qkv.ro(1), out.rw(2), lse.rw(3), k.sampled(10), v.sampled(11)],
            s.groups(),
        )?;
    }
    Ok((out, lse))
}

/// Writes (or adds) dqkv from dout, given the forward's qkv, out and lse.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    gpu: &Gpu,
    qkv: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    dout: &Tensor,
    heads: usize,
    dqkv: &Tensor,
    accumulate: bool,
) -> Result<()> {
    let s = AttentionShape::of(qkv, heads)?;
    ensure_shape("attention_backward out", out, &[s.batch, s.tokens, s.dim()])?;
    ensure_shape("attention_backward dout", dout, &[s.batch, s.tokens, s.dim()])?;
    ensure_shape("attention_backward lse", lse, &[s.batch, s.heads, s.tokens])?;
    ensure_shape("attention_backward dqkv", dqkv, qkv.shape())?;
    let delta = gpu.empty(&[s.batch, s.heads, s.tokens])?;
    let (d, ld) = (s.dim(), 3 * s.dim());
    for b in 0..s.batch {
        let p = Params { b: b as u32, ..s.params(accumulate)? };
        let k = s.rows_texture(gpu, qkv, b, ld, d)?;
        let v = s.rows_texture(gpu, qkv, b, ld, 2 * d)?;
        gpu.dispatch(
            &s.key("attention_backward_query"),
            bytemuck::bytes_of(&p),
            &[qkv.ro(1), out.ro(4), dout.ro(5), lse.ro(6), delta.rw(7), dqkv.rw(8), k.sampled(10), v.sampled(11)],
            s.groups(),
        )?;
        drop((k, v));
        let q = s.rows_texture(gpu, qkv, b, ld, 0)?;
        let g = s.rows_texture(gpu, dout, b, d, 0)?;
        gpu.dispatch(
            &s.key("attention_backward_key"),
            bytemuck::bytes_of(&p),
            &[qkv.ro(1), lse.ro(6), dqkv.rw(8), delta.ro(9), q.sampled(10), g.sampled(11)],
            s.groups(),
        )?;
    }
    Ok(())
}
