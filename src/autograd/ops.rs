//! The forward side of every graph op: run the kernel, record what the backward needs.

use anyhow::{bail, Result};

use super::{Graph, Var};
use crate::gpu::Tensor;
use crate::kernels::layernorm::LayerNormSaved;
use crate::kernels::loss::SilogConfig;
use crate::kernels::matmul::MatmulShape;
use crate::kernels::{
    attention, conv2d, conv_transpose2d, elementwise, layernorm, loss, matmul, reduce, resample, tokens,
};

/// One recorded op with the tensors its backward reads. Input order is the order of the
/// `inputs` passed to `Graph::record`.
pub enum Op {
    /// y = x @ w^T + b; inputs (x, w, b).
    Linear {
        x: Tensor,
        w: Tensor,
    },
    /// C = op(A) @ op(B); inputs (a, b).
    Matmul {
        s: MatmulShape,
        a: Tensor,
        b: Tensor,
    },
    /// inputs (x, weight, bias).
    LayerNorm {
        x: Tensor,
        weight: Tensor,
        saved: LayerNormSaved,
    },
    Gelu {
        x: Tensor,
    },
    Relu {
        x: Tensor,
    },
    Sigmoid {
        y: Tensor,
    },
    /// a + b with b repeated; inputs (a, b).
    Add {
        nb: usize,
    },
    /// a * b with b repeated; inputs (a, b).
    Mul {
        a: Tensor,
        b: Tensor,
    },
    Scale {
        s: f32,
    },
    Attention {
        qkv: Tensor,
        out: Tensor,
        lse: Tensor,
        heads: usize,
    },
    /// inputs (x, weight, bias).
    Conv2d {
        x: Tensor,
        weight: Tensor,
        stride: usize,
        pad: usize,
    },
    /// inputs (x, weight, bias).
    ConvTranspose2d {
        x: Tensor,
        weight: Tensor,
    },
    ResizeBilinear {
        in_shape: Vec<usize>,
        align_corners: bool,
    },
    Patchify {
        image_shape: Vec<usize>,
        patch: usize,
    },
    SliceRows {
        in_shape: Vec<usize>,
        start: usize,
    },
    /// inputs (a, b); a may be [1, Ra, C] broadcast over the batch.
    ConcatRows {
        a_shape: Vec<usize>,
        b_shape: Vec<usize>,
    },
    Reshape {
        in_shape: Vec<usize>,
    },
    /// inputs (pred); the output is a view of stats' first row (the per-sample losses).
    Silog {
        pred: Tensor,
        gt: Tensor,
        stats: Tensor,
        cfg: SilogConfig,
    },
    Sum {
        shape: Vec<usize>,
    },
    /// The paper's weighted total; inputs (ls, ld or a stand-in, weights [3], the capped sparse
    /// and dense losses or ls and ld again).
    LossCombine {
        ls: Tensor,
        /// The dense SiLog's stats [4, samples] (its losses and valid-pixel counts).
        dense_stats: Option<Tensor>,
        /// The range-capped sparse and dense SiLog stats L_con is computed from, if capped.
        con_stats: Option<(Tensor, Tensor)>,
        w: Tensor,
        rule: crate::kernels::loss::CombineRule,
    },
}

/// A per-sample SiLog loss: the recorded losses and the forward's stats [4, samples] (rows:
/// loss, valid pixels, sum d, sum d^2), which loss_combine reads for the valid-pixel counts.
pub struct SilogLoss {
    pub loss: Var,
    pub stats: Tensor,
}

impl Graph<'_> {
    /// y = x @ w^T (+ b) over the last dimension of x, w [N, K] as a PyTorch Linear.
    pub fn linear(&self, x: &Var, w: &Var, b: Option<&Var>) -> Result<Var> {
        let k = x.value.dim(-1);
        let (n, wk) = match w.shape() {
            [n, wk] => (*n, *wk),
            s => bail!("linear: weight must be [out, in], got {:?}", s),
        };
        if wk != k {
            bail!("linear: input has {k} features, weight {:?} expects {wk}", w.shape());
        }
        let m = x.value.numel() / k.max(1);
        let s = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, k) };
        let mut shape = x.shape().to_vec();
        *shape.last_mut().unwrap() = n;
        let y = self.gpu.empty(&shape)?;
        matmul::matmul_into(self.gpu, &s, &x.value, &w.value, b.map(|b| &b.value), &y, 1.0, false)?;
        let none = self.constant(x.value.clone());
        let inputs = [x, w, b.unwrap_or(&none)];
        Ok(self.record(y, &inputs, || Op::Linear { x: x.value.clone(), w: w.value.clone() }))
    }

    pub fn matmul(&self, s: &MatmulShape, a: &Var, b: &Var) -> Result<Var> {
        let y = matmul::matmul_forward(self.gpu, s, &a.value, &b.value, None)?;
        Ok(self.record(y, &[a, b], || Op::Matmul { s: *s, a: a.value.clone(), b: b.value.clone() }))
    }

    pub fn layernorm(&self, x: &Var, weight: &Var, bias: &Var, eps: f32) -> Result<Var> {
        let (y, saved) = layernorm::layernorm_forward(self.gpu, &x.value, &weight.value, &bias.value, eps)?;
        Ok(self.record(y, &[x, weight, bias], || Op::LayerNorm {
            x: x.value.clone(),
            weight: weight.value.clone(),
            saved,
        }))
    }

    pub fn gelu(&self, x: &Var) -> Result<Var> {
        let y = elementwise::gelu_forward(self.gpu, &x.value)?;
        Ok(self.record(y, &[x], || Op::Gelu { x: x.value.clone() }))
    }

    pub fn relu(&self, x: &Var) -> Result<Var> {
        let y = elementwise::relu_forward(self.gpu, &x.value)?;
        Ok(self.record(y, &[x], || Op::Relu { x: x.value.clone() }))
    }

    pub fn sigmoid(&self, x: &Var) -> Result<Var> {
        let y = elementwise::sigmoid_forward(self.gpu, &x.value)?;
        let saved = y.clone();
        Ok(self.record(y, &[x], || Op::Sigmoid { y: saved }))
    }

    /// a + b, b repeated over a when smaller (bias, position embedding, residual when equal).
    pub fn add(&self, a: &Var, b: &Var) -> Result<Var> {
        let y = elementwise::add_forward(self.gpu, &a.value, &b.value)?;
        let nb = b.value.numel();
        Ok(self.record(y, &[a, b], || Op::Add { nb }))
    }

    /// a * b, b repeated over a when smaller (LayerScale).
    pub fn mul(&self, a: &Var, b: &Var) -> Result<Var> {
        let y = elementwise::mul_forward(self.gpu, &a.value, &b.value)?;
        Ok(self.record(y, &[a, b], || Op::Mul { a: a.value.clone(), b: b.value.clone() }))
    }

    pub fn scale(&self, x: &Var, s: f32) -> Result<Var> {
        let y = elementwise::scale_forward(self.gpu, &x.value, s)?;
        Ok(self.record(y, &[x], || Op::Scale { s }))
    }

    /// Multi-head attention over a fused qkv [B, N, 3*D].
    pub fn attention(&self, qkv: &Var, heads: usize) -> Result<Var> {
        let (out, lse) = attention::attention_forward(self.gpu, &qkv.value, heads)?;
        let saved = out.clone();
        Ok(self.record(out, &[qkv], || Op::Attention { qkv: qkv.value.clone(), out: saved, lse, heads }))
    }

    pub fn conv2d(&self, x: &Var, weight: &Var, bias: Option<&Var>, stride: usize, pad: usize) -> Result<Var> {
        let y = conv2d::conv2d_forward(self.gpu, &x.value, &weight.value, bias.map(|b| &b.value), stride, pad)?;
        let none = self.constant(weight.value.clone());
        let inputs = [x, weight, bias.unwrap_or(&none)];
        Ok(self.record(y, &inputs, || Op::Conv2d { x: x.value.clone(), weight: weight.value.clone(), stride, pad }))
    }

    pub fn conv_transpose2d(&self, x: &Var, weight: &Var, bias: Option<&Var>) -> Result<Var> {
        let y = conv_transpose2d::conv_transpose2d_forward(self.gpu, &x.value, &weight.value, bias.map(|b| &b.value))?;
        let none = self.constant(weight.value.clone());
        let inputs = [x, weight, bias.unwrap_or(&none)];
        Ok(self.record(y, &inputs, || Op::ConvTranspose2d { x: x.value.clone(), weight: weight.value.clone() }))
    }

    pub fn resize_bilinear(&self, x: &Var, out_h: usize, out_w: usize, align_corners: bool) -> Result<Var> {
        let y = resample::resize_bilinear_forward(self.gpu, &x.value, out_h, out_w, align_corners)?;
        Ok(self.record(y, &[x], || Op::ResizeBilinear { in_shape: x.shape().to_vec(), align_corners }))
    }

    pub fn patchify(&self, image: &Var, patch: usize) -> Result<Var> {
        let y = tokens::patchify_forward(self.gpu, &image.value, patch)?;
        Ok(self.record(y, &[image], || Op::Patchify { image_shape: image.shape().to_vec(), patch }))
    }

    pub fn slice_rows(&self, x: &Var, start: usize, len: usize) -> Result<Var> {
        let y = tokens::slice_rows_forward(self.gpu, &x.value, start, len)?;
        Ok(self.record(y, &[x], || Op::SliceRows { in_shape: x.shape().to_vec(), start }))
    }

    pub fn concat_rows(&self, a: &Var, b: &Var) -> Result<Var> {
        let y = tokens::concat_rows_forward(self.gpu, &a.value, &b.value)?;
        Ok(self.record(y, &[a, b], || Op::ConcatRows { a_shape: a.shape().to_vec(), b_shape: b.shape().to_vec() }))
    }

    pub fn reshape(&self, x: &Var, shape: &[usize]) -> Result<Var> {
        let y = x.value.reshape(shape)?;
        Ok(self.record(y, &[x], || Op::Reshape { in_shape: x.shape().to_vec() }))
    }

    /// The masked SiLog loss of each sample of pred (leading dimension the sample) against a
    /// constant gt: `loss` is a Var of `samples` losses, `stats` the forward's [4, samples].
    pub fn silog(&self, pred: &Var, gt: &Tensor, cfg: &SilogConfig) -> Result<SilogLoss> {
        let samples = pred.shape()[0];
        let stats = loss::silog_forward(self.gpu, &pred.value, gt, cfg, samples)?;
        let l = stats.prefix(samples)?;
        let op_stats = stats.clone();
        let loss = self.record(l, &[pred], || Op::Silog {
            pred: pred.value.clone(),
            gt: gt.clone(),
            stats: op_stats,
            cfg: *cfg,
        });
        Ok(SilogLoss { loss, stats })
    }

    /// The paper's total from the per-sample SiLog losses (`loss_combine_forward`): `ls` against
    /// sparse depth, `dense` against dense depth where the batch has it, and `con` the
    /// range-capped sparse and dense terms L_con is computed from instead of `ls` and `dense`.
    pub fn loss_combine(
        &self,
        ls: &Var,
        dense: Option<&SilogLoss>,
        con: Option<(&SilogLoss, &SilogLoss)>,
        w: &Var,
        rule: loss::CombineRule,
    ) -> Result<Var> {
        let x = loss::CombineInputs {
            ls: &ls.value,
            dense_stats: dense.map(|d| &d.stats),
            con_stats: con.map(|(s, d)| (&s.stats, &d.stats)),
        };
        let y = loss::loss_combine_forward(self.gpu, &x, &w.value, rule)?;
        let stand_in = self.constant(ls.value.clone());
        let ld = dense.map(|d| &d.loss).unwrap_or(&stand_in);
        // Uncapped, the ratio term's gradient goes to ls and ld themselves.
        let (cs, cd) = con.map(|(s, d)| (&s.loss, &d.loss)).unwrap_or((ls, ld));
        let inputs = [ls, ld, w, cs, cd];
        Ok(self.record(y, &inputs, || Op::LossCombine {
            ls: ls.value.clone(),
            dense_stats: dense.map(|d| d.stats.clone()),
            con_stats: con.map(|(s, d)| (s.stats.clone(), d.stats.clone())),
            w: w.value.clone(),
            rule,
        }))
    }

    /// Sum of all elements, a one-element Var.
    pub fn sum(&self, x: &Var) -> Result<Var> {
        let y = reduce::sum_forward(self.gpu, &x.value)?;
        Ok(self.record(y, &[x], || Op::Sum { shape: x.shape().to_vec() }))
    }
}
