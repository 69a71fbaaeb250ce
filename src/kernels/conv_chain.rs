//! Convolutions in a row with no buffer between them (inference): on the implicit-im2col path
//! each convolution but the last stores its output as the next one's staged input texture, and
//! a chain may start from a bilinear resize stored the same way. The DPT head's residual conv
//! units, its fusion blocks' upsampling and output convolution, and its output tail run so: no
//! intermediate map is written to a buffer and packed again.

use std::rc::Rc;

use anyhow::{bail, Result};

use super::conv2d;
use super::conv2d_shape::Conv2dShape;
use super::conv2d_subgroup::{self as implicit, ConvOut};
use super::resample::{self, InputRows};
use super::{ensure_numel, ensure_shape};
use crate::gpu::{Gpu, Tensor};

/// One convolution of a chain: conv2d(relu?(input), weight) + bias.
#[derive(Clone, Copy)]
pub struct ConvStep<'a> {
    pub weight: &'a Tensor,
    pub bias: Option<&'a Tensor>,
    pub stride: usize,
    pub pad: usize,
    pub relu_input: bool,
}

/// Output rows row0 .. row0 + rows of a bilinear resize of the chain's input to (out_h, out_w)
/// (all rows, or one band of them). The chain's input is the resize's whole input, or the rows
/// of it that `input` says (`resample::InputRows`).
#[derive(Clone, Copy, Debug)]
pub struct ResizeFirst {
    pub out_h: usize,
    pub out_w: usize,
    pub row0: usize,
    pub rows: usize,
    pub align_corners: bool,
    pub input: Option<InputRows>,
}

impl ResizeFirst {
    /// All rows of a resize to (out_h, out_w).
    pub fn whole(out_h: usize, out_w: usize, align_corners: bool) -> ResizeFirst {
        ResizeFirst { out_h, out_w, row0: 0, rows: out_h, align_corners, input: None }
    }
}

/// `steps[n-1](... steps[0](resize?(x)))`, plus `residual` on the last output.
pub fn conv2d_chain_forward(
    gpu: &Gpu,
    x: &Tensor,
    resize: Option<ResizeFirst>,
    steps: &[ConvStep],
    residual: Option<&Tensor>,
) -> Result<Tensor> {
    let Some(last) = steps.len().checked_sub(1) else { bail!("conv2d chain: no convolution") };
    let xs = x.shape();
    if xs.len() != 4 {
        bail!("conv2d chain: x must be [B, H, W, C], got {:?}", xs);
    }
    let mut dims = match resize {
        Some(r) => [xs[0], r.rows, r.out_w, xs[3]],
        None => [xs[0], xs[1], xs[2], xs[3]],
    };
    let mut shapes = Vec::with_capacity(steps.len());
    for st in steps {
        let s = Conv2dShape::of_dims(&dims, st.weight, st.stride, st.pad)?;
        if let Some(b) = st.bias {
            ensure_numel("conv2d bias", b, s.cout)?;
        }
        dims = s.out_shape();
        shapes.push(s);
    }
    if let Some(r) = residual {
        ensure_shape("conv2d residual", r, &dims)?;
    }
    let sg = gpu.subgroup_size.filter(|&sg| shapes.iter().all(|s| implicit::implicit_fits(gpu, s) == Some(sg)));
    let Some(sg) = sg else {
        // Separate passes: the resize into a buffer, each convolution reading the one before.
        let mut y = match resize {
            Some(r) => resample::resize_bilinear_rows_forward(
                gpu,
                x,
                r.input,
                r.out_h,
                r.out_w,
                r.row0,
                r.rows,
                r.align_corners,
            )?,
            None => x.clone(),
        };
        for (i, st) in steps.iter().enumerate() {
            let res = if i == last { residual } else { None };
            y = conv2d::conv2d_fused_forward(gpu, &y, st.weight, st.bias, st.stride, st.pad, st.relu_input, res)?;
        }
        return Ok(y);
    };
    let s0 = &shapes[0];
    let mut staged = match resize {
        Some(r) => {
            let (w, h) = implicit::staged_size(s0.batch, s0.in_h, s0.in_w, s0.cin);
            let t = gpu.texture(w, h)?;
            let (rh, rw, a) = (r.out_h, r.out_w, r.align_corners);
            resample::resize_bilinear_rows_into_texture(gpu, x, r.input, rh, rw, r.row0, r.rows, a, &t)?;
            Rc::new(t)
        }
        None => match implicit::stage_input(gpu, s0, x)? {
            Some(t) => t,
            None => bail!("conv2d chain: {:?} cannot be staged", xs),
        },
    };
    for (s, st) in shapes.iter().zip(steps).take(last) {
        let (w, h) = implicit::staged_size(s.batch, s.out_h(), s.out_w(), s.cout);
        let next = gpu.texture(w, h)?;
        implicit::conv2d_implicit_staged(
            gpu,
            sg,
            s,
            &staged,
            st.weight,
            st.bias,
            ConvOut::Texture(&next),
            false,
            st.relu_input,
        )?;
        staged = Rc::new(next);
    }
    let y = gpu.empty(&dims)?;
    if let Some(r) = residual {
        gpu.copy(r.buffer(), y.buffer(), r.bytes());
    }
    let (s, st) = (&shapes[last], &steps[last]);
    implicit::conv2d_implicit_staged(
        gpu,
        sg,
        s,
        &staged,
        st.weight,
        st.bias,
        ConvOut::Buffer(&y),
        residual.is_some(),
        st.relu_input,
    )?;
    Ok(y)
}
