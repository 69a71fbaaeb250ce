//! Fused ops for inference: one kernel where nothing records (a no-grad graph, a frozen
//! encoder), the plain recorded ops otherwise, with the same result either way.

use anyhow::{bail, Result};

use super::{Graph, Var};
use crate::kernels::conv2d;
use crate::kernels::conv_chain::{self, ConvStep, ResizeFirst};
use crate::kernels::vit_fused;
use crate::kernels::vit_fused::LinearInput;

impl Graph<'_> {
    /// residual + gamma * (act(x) @ w^T + b), act = GELU when `gelu_input` else identity:
    /// a ViT block's attention projection (or MLP fc2), LayerScale and residual add.
    pub fn linear_scaled_residual(
        &self,
        x: &Var,
        w: &Var,
        b: &Var,
        gamma: &Var,
        residual: &Var,
        gelu_input: bool,
    ) -> Result<Var> {
        if self.records(&[x, w, b, gamma, residual]) {
            let h = if gelu_input { self.gelu(x)? } else { x.clone() };
            let y = self.linear(&h, w, Some(b))?;
            return self.add(residual, &self.mul(&y, gamma)?);
        }
        let y = vit_fused::linear_scaled_residual_forward(
            self.gpu,
            &x.value,
            &w.value,
            &b.value,
            &gamma.value,
            &residual.value,
            gelu_input,
        )?;
        Ok(self.constant(y))
    }

    /// residual + gamma * (attention(qkv) @ w^T + b): a ViT block's attention, projection,
    /// LayerScale and residual add.
    pub fn attention_proj_residual(
        &self,
        qkv: &Var,
        heads: usize,
        (w, b): (&Var, &Var),
        gamma: &Var,
        residual: &Var,
    ) -> Result<Var> {
        if self.records(&[qkv, w, b, gamma, residual]) {
            let a = self.attention(qkv, heads)?;
            return self.linear_scaled_residual(&a, w, b, gamma, residual, false);
        }
        let (w, b, gamma, r) = (&w.value, &b.value, &gamma.value, &residual.value);
        Ok(self.constant(vit_fused::attention_proj_residual_forward(self.gpu, &qkv.value, heads, w, b, gamma, r)?))
    }

    /// Linear(LayerNorm(x)): a ViT block's norm1 and qkv (`norm` = LayerNorm weight, bias, eps).
    pub fn layernorm_linear(&self, x: &Var, norm: (&Var, &Var, f32), w: &Var, b: &Var) -> Result<Var> {
        let (nw, nb, eps) = norm;
        if self.records(&[x, nw, nb, w, b]) {
            return self.linear(&self.layernorm(x, nw, nb, eps)?, w, Some(b));
        }
        let input = LinearInput::LayerNorm { x: &x.value, weight: &nw.value, bias: &nb.value, eps };
        Ok(self.constant(vit_fused::linear_forward(self.gpu, input, &w.value, &b.value)?))
    }

    /// residual + gamma * fc2(gelu(fc1(LayerNorm(x)))), the LayerNorm only where `norm` is
    /// given (weight, bias, eps): a ViT block's norm2, MLP, LayerScale and residual add (fc1 =
    /// (w1, b1), fc2 = (w2, b2), PyTorch Linears).
    #[allow(clippy::too_many_arguments)]
    pub fn mlp_scaled_residual(
        &self,
        x: &Var,
        norm: Option<(&Var, &Var, f32)>,
        (w1, b1): (&Var, &Var),
        (w2, b2): (&Var, &Var),
        gamma: &Var,
        residual: &Var,
    ) -> Result<Var> {
        let mut inputs = vec![x, w1, b1, w2, b2, gamma, residual];
        if let Some((nw, nb, _)) = norm {
            inputs.extend([nw, nb]);
        }
        if self.records(&inputs) {
            let h = match norm {
                Some((nw, nb, eps)) => self.layernorm(x, nw, nb, eps)?,
                None => x.clone(),
            };
            let pre = self.linear(&h, w1, Some(b1))?;
            return self.linear_scaled_residual(&pre, w2, b2, gamma, residual, true);
        }
        let input = match norm {
            Some((nw, nb, eps)) => LinearInput::LayerNorm { x: &x.value, weight: &nw.value, bias: &nb.value, eps },
            None => LinearInput::Plain(&x.value),
        };
        let (w1, b1, w2, b2) = (&w1.value, &b1.value, &w2.value, &b2.value);
        let y = vit_fused::mlp_scaled_residual_forward(self.gpu, input, w1, b1, w2, b2, &gamma.value, &residual.value)?;
        Ok(self.constant(y))
    }

    /// conv2d(relu?(x), w) + b (+ residual): a DPT residual conv unit's convolutions.
    pub fn conv2d_fused(
        &self,
        x: &Var,
        w: &Var,
        b: Option<&Var>,
        stride: usize,
        pad: usize,
        relu_input: bool,
        residual: Option<&Var>,
    ) -> Result<Var> {
        let mut inputs = vec![x, w];
        inputs.extend(b);
        inputs.extend(residual);
        if self.records(&inputs) {
            let h = if relu_input { self.relu(x)? } else { x.clone() };
            let y = self.conv2d(&h, w, b, stride, pad)?;
            return match residual {
                Some(r) => self.add(&y, r),
                None => Ok(y),
            };
        }
        let y = conv2d::conv2d_fused_forward(
            self.gpu,
            &x.value,
            &w.value,
            b.map(|b| &b.value),
            stride,
            pad,
            relu_input,
            residual.map(|r| &r.value),
        )?;
        Ok(self.constant(y))
    }

    /// `steps[n-1](... steps[0](resize?(x)))` (+ residual on the last), each step
    /// conv2d(relu?(input), w) + b as [`Graph::conv2d_fused`]: the DPT head's convolutions in a
    /// row, with no intermediate map in a buffer where nothing records. A banded resize (a part
    /// of its rows) only where nothing records.
    pub fn conv2d_chain(
        &self,
        x: &Var,
        resize: Option<ResizeFirst>,
        steps: &[ChainStep],
        residual: Option<&Var>,
    ) -> Result<Var> {
        let mut inputs = vec![x];
        for st in steps {
            inputs.push(&st.w);
            inputs.extend(st.b.as_ref());
        }
        inputs.extend(residual);
        if self.records(&inputs) {
            let mut y = match resize {
                Some(r) if r.row0 == 0 && r.rows == r.out_h => {
                    self.resize_bilinear(x, r.out_h, r.out_w, r.align_corners)?
                }
                Some(r) => bail!("a banded resize ({:?}) cannot record a backward", r),
                None => x.clone(),
            };
            for (i, st) in steps.iter().enumerate() {
                let res = if i + 1 == steps.len() { residual } else { None };
                y = self.conv2d_fused(&y, &st.w, st.b.as_ref(), st.stride, st.pad, st.relu_input, res)?;
            }
            return Ok(y);
        }
        let kernel_steps: Vec<ConvStep> = steps
            .iter()
            .map(|st| ConvStep {
                weight: &st.w.value,
                bias: st.b.as_ref().map(|b| &b.value),
                stride: st.stride,
                pad: st.pad,
                relu_input: st.relu_input,
            })
            .collect();
        let y =
            conv_chain::conv2d_chain_forward(self.gpu, &x.value, resize, &kernel_steps, residual.map(|r| &r.value))?;
        Ok(self.constant(y))
    }
}

/// One convolution of [`Graph::conv2d_chain`]: conv2d(relu?(input), w) + b.
pub struct ChainStep {
    pub w: Var,
    pub b: Option<Var>,
    pub stride: usize,
    pub pad: usize,
    pub relu_input: bool,
}
