//! The DINOv2 ViT encoder, one struct per PyTorch module of the original code
//! (`dinov2.py` / `layers/*.py` in Depth Anything V2), built from `pretrained.*`.

use std::rc::Rc;

use anyhow::{bail, Result};

use super::config::EncoderConfig;
use super::params::{GpuLayout, LayerNorm, Linear, Vb};
use crate::autograd::{Graph, Param, Var};
use crate::gpu::{Gpu, Tensor};
use crate::kernels::{matmul_staging, resample, tokens};

/// `patch_embed`: Conv2d(3, D, k=P, s=P) as patchify + Linear.
pub struct PatchEmbed {
    pub proj: Linear,
    pub patch: usize,
}

impl PatchEmbed {
    pub fn new(vb: &Vb, patch: usize) -> Result<PatchEmbed> {
        let vb = vb.pp("proj");
        let proj = Linear { weight: vb.get("weight", GpuLayout::PatchLinear)?, bias: vb.get("bias", GpuLayout::Same)? };
        Ok(PatchEmbed { proj, patch })
    }
    /// image [B, 3, H, W] -> tokens [B, (H/P)*(W/P), D].
    pub fn forward(&self, g: &Graph, image: &Var) -> Result<Var> {
        let patches = g.patchify(image, self.patch)?;
        self.proj.forward(g, &patches)
    }
}

/// `attn`: fused qkv, multi-head attention, output projection.
pub struct Attention {
    pub qkv: Linear,
    pub proj: Linear,
    pub heads: usize,
}

impl Attention {
    pub fn new(vb: &Vb, heads: usize) -> Result<Attention> {
        Ok(Attention { qkv: Linear::new(&vb.pp("qkv"))?, proj: Linear::new(&vb.pp("proj"))?, heads })
    }
    pub fn forward(&self, g: &Graph, x: &Var) -> Result<Var> {
        let qkv = self.qkv.forward(g, x)?;
        let a = g.attention(&qkv, self.heads)?;
        self.proj.forward(g, &a)
    }
}

/// `mlp`: fc1, exact GELU, fc2.
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    pub fn new(vb: &Vb) -> Result<Mlp> {
        Ok(Mlp { fc1: Linear::new(&vb.pp("fc1"))?, fc2: Linear::new(&vb.pp("fc2"))? })
    }
    pub fn forward(&self, g: &Graph, x: &Var) -> Result<Var> {
        let h = g.gelu(&self.fc1.forward(g, x)?)?;
        self.fc2.forward(g, &h)
    }
}

/// `blocks.{i}`: pre-norm transformer block with LayerScale.
pub struct Block {
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub ls1: Rc<Param>,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: Rc<Param>,
}

impl Block {
    pub fn new(vb: &Vb, cfg: &EncoderConfig) -> Result<Block> {
        Ok(Block {
            norm1: LayerNorm::new(&vb.pp("norm1"), cfg.layer_norm_eps)?,
            attn: Attention::new(&vb.pp("attn"), cfg.heads)?,
            ls1: vb.pp("ls1").get("gamma", GpuLayout::Same)?,
            norm2: LayerNorm::new(&vb.pp("norm2"), cfg.layer_norm_eps)?,
            mlp: Mlp::new(&vb.pp("mlp"))?,
            ls2: vb.pp("ls2").get("gamma", GpuLayout::Same)?,
        })
    }
    /// x + ls1 * attn(norm1(x)), then + ls2 * mlp(norm2(x)). Where nothing records, each
    /// LayerNorm writes the next GEMM's operand texture, the attention writes the projection's,
    /// the projection, LayerScale and residual add run as one GEMM, and the MLP as two GEMMs with
    /// the GELU'd hidden layer passed between them as a texture.
    pub fn forward(&self, g: &Graph, x: &Var) -> Result<Var> {
        let p = |t: &Rc<Param>| g.param(t);
        let (n1, qkv) = (&self.norm1, &self.attn.qkv);
        let qkv = g.layernorm_linear(x, (&p(&n1.weight), &p(&n1.bias), n1.eps), &p(&qkv.weight), &p(&qkv.bias))?;
        let pr = &self.attn.proj;
        let x = g.attention_proj_residual(&qkv, self.attn.heads, (&p(&pr.weight), &p(&pr.bias)), &p(&self.ls1), x)?;
        let (n2, fc1, fc2) = (&self.norm2, &self.mlp.fc1, &self.mlp.fc2);
        let norm = Some((&p(&n2.weight), &p(&n2.bias), n2.eps));
        g.mlp_scaled_residual(
            &x,
            norm,
            (&p(&fc1.weight), &p(&fc1.bias)),
            (&p(&fc2.weight), &p(&fc2.bias)),
            &p(&self.ls2),
            &x,
        )
    }
    /// For a model that only infers: stages the block's Linear weights into the textures its
    /// GEMMs read and frees their buffers, so that those weights are held once, not twice (81 of
    /// vits' 96 MiB). Training never calls it: gradients and the optimiser need the buffers.
    /// Weights no subgroup GEMM reads from a texture (the portable kernels) keep their buffers.
    /// Returns the bytes of buffer freed.
    pub fn hold_weights_as_textures(&self, gpu: &Gpu) -> Result<u64> {
        let mut freed = 0;
        // The projection and fc2 with the LayerScale after them folded in (into the bias too).
        let layers = [
            (&self.attn.qkv, None),
            (&self.attn.proj, Some(&self.ls1)),
            (&self.mlp.fc1, None),
            (&self.mlp.fc2, Some(&self.ls2)),
        ];
        for (l, gamma) in layers {
            let w = &l.weight.value;
            if w.is_released() {
                continue;
            }
            let staged = match gamma {
                Some(g) => matmul_staging::stage_scaled_linear(gpu, w, &l.bias.value, &g.value)?,
                None => matmul_staging::stage_linear_weight(gpu, w)?,
            };
            if !staged {
                continue;
            }
            // One weight at a time, its pack finished before its buffer goes: the next
            // weight's texture then takes the memory this buffer leaves (staging them all
            // first and freeing after left the allocator's blocks full of holes).
            gpu.sync()?;
            w.release_buffer()?;
            freed += w.bytes();
        }
        Ok(freed)
    }
    pub fn params(&self) -> Vec<&Rc<Param>> {
        vec![
            &self.norm1.weight,
            &self.norm1.bias,
            &self.attn.qkv.weight,
            &self.attn.qkv.bias,
            &self.attn.proj.weight,
            &self.attn.proj.bias,
            &self.ls1,
            &self.norm2.weight,
            &self.norm2.bias,
            &self.mlp.fc1.weight,
            &self.mlp.fc1.bias,
            &self.mlp.fc2.weight,
            &self.mlp.fc2.bias,
            &self.ls2,
        ]
    }
}

/// `pretrained`: DinoVisionTransformer.
pub struct DinoVisionTransformer {
    pub cfg: EncoderConfig,
    pub cls_token: Rc<Param>,
    pub pos_embed: Rc<Param>,
    pub mask_token: Option<Rc<Param>>,
    pub patch_embed: PatchEmbed,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
}

impl DinoVisionTransformer {
    /// For a model that only infers: stages every block's Linear weights into the textures its
    /// GEMMs read and frees their buffers (`Block::hold_weights_as_textures`). Returns the bytes
    /// of buffer freed.
    pub fn hold_weights_as_textures(&self, gpu: &Gpu) -> Result<u64> {
        self.blocks.iter().map(|b| b.hold_weights_as_textures(gpu)).sum()
    }

    /// The encoder from `vb`'s tensors; with `hold_as_textures` (a model that only infers) each
    /// block's weights are staged as soon as the block is built, so that no more than one
    /// block's GEMM weights are ever held as buffers (vitl: the allocator's blocks kept 386 MiB
    /// of freed buffers when every block was uploaded before the first was staged).
    pub fn new(
        vb: &Vb,
        cfg: &EncoderConfig,
        has_mask_token: bool,
        hold_as_textures: bool,
    ) -> Result<DinoVisionTransformer> {
        let block = |i: usize| {
            let b = Block::new(&vb.pp("blocks").pp(i), cfg)?;
            if hold_as_textures {
                b.hold_weights_as_textures(vb.gpu)?;
            }
            Ok(b)
        };
        let blocks = (0..cfg.depth).map(block).collect::<Result<Vec<_>>>()?;
        Ok(DinoVisionTransformer {
            cfg: cfg.clone(),
            cls_token: vb.get("cls_token", GpuLayout::Same)?,
            pos_embed: vb.get("pos_embed", GpuLayout::Same)?,
            mask_token: if has_mask_token { Some(vb.get("mask_token", GpuLayout::Same)?) } else { None },
            patch_embed: PatchEmbed::new(&vb.pp("patch_embed"), cfg.patch)?,
            blocks,
            norm: LayerNorm::new(&vb.pp("norm"), cfg.layer_norm_eps)?,
        })
    }

    /// Runs the encoder on a normalised image [B, 3, H, W] (H, W multiples of the patch) and returns
    /// the four taps: the final norm applied to each tapped block's output, cls token dropped,
    /// [B, ph*pw, D] each.
    pub fn forward_taps(&self, g: &Graph, image: &Var) -> Result<Vec<Var>> {
        let s = image.shape();
        let p = self.cfg.patch;
        if s.len() != 4 || s[1] != 3 || !s[2].is_multiple_of(p) || !s[3].is_multiple_of(p) {
            bail!("encoder: the input must be [B, 3, H, W] with H and W multiples of {p}, got {:?}", s);
        }
        let (b, ph, pw) = (s[0], s[2] / p, s[3] / p);
        let n = ph * pw;
        let x = self.patch_embed.forward(g, image)?;
        let x = g.concat_rows(&g.param(&self.cls_token), &x)?;
        let pos = g.constant(self.interpolate_pos_encoding(g.gpu, ph, pw)?);
        let mut x = g.add(&x, &pos)?;
        let mut taps = Vec::with_capacity(4);
        let last = *self.cfg.taps.iter().max().unwrap();
        for (i, blk) in self.blocks.iter().enumerate().take(last + 1) {
            x = blk.forward(g, &x)?;
            for _ in self.cfg.taps.iter().filter(|&&t| t == i) {
                let t = self.norm.forward(g, &x)?;
                let t = g.slice_rows(&t, 1, n)?;
                taps.push(g.reshape(&t, &[b, n, self.cfg.embed_dim])?);
            }
        }
        Ok(taps)
    }

    /// The position embedding for a ph x pw grid [1, 1 + ph*pw, D]: the trained one when the grid
    /// is the trained square, else its patch part resized as the original DINOv2 code does
    /// (bicubic, `scale_factor` = (n + 0.1) / grid, so the source step is grid / (n + 0.1);
    /// current transformers drops the 0.1 and differs slightly). The embeddings stay frozen.
    pub fn interpolate_pos_encoding(&self, dev: &Gpu, ph: usize, pw: usize) -> Result<Tensor> {
        let grid = self.cfg.pos_grid;
        let pos = &self.pos_embed.value;
        if ph == grid && pw == grid {
            return Ok(pos.clone());
        }
        let d = self.cfg.embed_dim;
        let cls = tokens::slice_rows_forward(dev, pos, 0, 1)?;
        let sq = tokens::slice_rows_forward(dev, pos, 1, grid * grid)?.reshape(&[1, grid, grid, d])?;
        let inv_h = grid as f32 / (ph as f32 + 0.1);
        let inv_w = grid as f32 / (pw as f32 + 0.1);
        let resized = resample::resize_bicubic_forward(dev, &sq, ph, pw, inv_h, inv_w)?.reshape(&[1, ph * pw, d])?;
        tokens::concat_rows_forward(dev, &cls, &resized)
    }
}
