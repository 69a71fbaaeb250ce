//! The geometry of one 2-D convolution, which every conv launcher and the tuner share.

use anyhow::{bail, Result};

use crate::gpu::Tensor;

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
}
