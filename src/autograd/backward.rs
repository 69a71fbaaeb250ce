//! The backward walk: one arm per op, reading what the forward saved and sending each input's
//! gradient to the sink (written first, accumulated after).

use anyhow::Result;

use super::{Op, Sink};
use crate::gpu::{Gpu, Tensor};
use crate::kernels::matmul::MatmulShape;
use crate::kernels::{
    attention, conv2d, conv_transpose2d, elementwise, layernorm, loss, matmul, reduce, resample, tokens,
};

pub(crate) fn backward(gpu: &Gpu, op: &Op, g: &Tensor, sink: &mut Sink) -> Result<()> {
    match op {
        Op::Linear { x, w } => {
            let (n, k) = (w.dim(0), w.dim(1));
            let m = x.numel() / k;
            if sink.wants(0) {
                // dx [M, K] = dy [M, N] @ w [N, K]
                let s = MatmulShape::new(m, k, n);
                sink.add_with(0, x.shape(), |dst, acc| matmul::matmul_into(gpu, &s, g, w, None, dst, 1.0, acc))?;
            }
            if sink.wants(1) {
                // dw [N, K] = dy^T [N, M] @ x [M, K]
                let s = MatmulShape { trans_a: true, ..MatmulShape::new(n, k, m) };
                sink.add_with(1, w.shape(), |dst, acc| matmul::matmul_into(gpu, &s, g, x, None, dst, 1.0, acc))?;
            }
            if sink.wants(2) {
                sink.add_with(2, &[n], |dst, acc| reduce::sum_rows_into(gpu, g, n, dst, acc))?;
            }
        }
        Op::Matmul { s, a, b } => matmul_backward(gpu, s, a, b, g, sink)?,
        Op::LayerNorm { x, weight, saved } => {
            let c = x.dim(-1);
            let dx = if sink.wants(0) { Some(gpu.empty(x.shape())?) } else { None };
            let scratch;
            let dxt = match &dx {
                Some(t) => t,
                None => {
                    scratch = gpu.empty(x.shape())?;
                    &scratch
                }
            };
            // Weight and bias gradients only where wanted (a frozen norm costs one pass, not three).
            let dparams =
                if sink.wants(1) || sink.wants(2) { Some((gpu.empty(&[c])?, gpu.empty(&[c])?)) } else { None };
            layernorm::layernorm_backward(
                gpu,
                x,
                weight,
                saved,
                g,
                dxt,
                false,
                dparams.as_ref().map(|(w, b)| (w, b, false)),
            )?;
            if let Some(dx) = dx {
                sink.add_tensor(0, dx)?;
            }
            if let Some((dw, db)) = dparams {
                sink.add_tensor(1, dw)?;
                sink.add_tensor(2, db)?;
            }
        }
        Op::Gelu { x } => sink.add_with(0, x.shape(), |dst, acc| elementwise::gelu_backward(gpu, x, g, dst, acc))?,
        Op::Relu { x } => sink.add_with(0, x.shape(), |dst, acc| elementwise::relu_backward(gpu, x, g, dst, acc))?,
        Op::Sigmoid { y } => {
            sink.add_with(0, y.shape(), |dst, acc| elementwise::sigmoid_backward(gpu, y, g, dst, acc))?
        }
        Op::Add { nb } => {
            // Input 0 takes g itself; input 1 gets its own copy, since a gradient handed to two
            // inputs would change under one of them when the other accumulates into it.
            if sink.wants(1) {
                if *nb == g.numel() {
                    sink.add_with(1, g.shape(), |dst, acc| elementwise::scale_into(gpu, g, 1.0, dst, acc))?;
                } else {
                    sink.add_with(1, &[*nb], |dst, acc| reduce::sum_rows_into(gpu, g, *nb, dst, acc))?;
                }
            }
            sink.add_tensor(0, g.clone())?;
        }
        Op::Mul { a, b } => {
            if sink.wants(0) {
                sink.add_with(0, a.shape(), |dst, acc| elementwise::mul_into(gpu, g, b, dst, acc))?;
            }
            if sink.wants(1) {
                let ga = elementwise::mul_forward(gpu, g, a)?;
                let nb = b.numel();
                sink.add_with(1, b.shape(), |dst, acc| reduce::sum_rows_into(gpu, &ga, nb, dst, acc))?;
            }
        }
        Op::Scale { s } => sink.add_with(0, g.shape(), |dst, acc| elementwise::scale_into(gpu, g, *s, dst, acc))?,
        Op::Attention { qkv, out, lse, heads } => sink.add_with(0, qkv.shape(), |dst, acc| {
            attention::attention_backward(gpu, qkv, out, lse, g, *heads, dst, acc)
        })?,
        Op::Conv2d { x, weight, stride, pad } => conv_like(gpu, x, weight, sink, |dx, dw, db| {
            conv2d::conv2d_backward(gpu, x, weight, g, *stride, *pad, dx, dw, db)
        })?,
        Op::ConvTranspose2d { x, weight } => conv_like(gpu, x, weight, sink, |dx, dw, db| {
            conv_transpose2d::conv_transpose2d_backward(gpu, x, weight, g, dx, dw, db)
        })?,
        Op::ResizeBilinear { in_shape, align_corners } => {
            sink.add_with(0, in_shape, |dst, acc| resample::resize_bilinear_backward(gpu, g, dst, *align_corners, acc))?
        }
        Op::Patchify { image_shape, patch } => {
            sink.add_with(0, image_shape, |dst, acc| tokens::patchify_backward(gpu, g, dst, *patch, acc))?
        }
        Op::SliceRows { in_shape, start } => {
            sink.add_with(0, in_shape, |dst, acc| tokens::slice_rows_backward(gpu, g, dst, *start, acc))?
        }
        Op::ConcatRows { a_shape, b_shape } => {
            let (ba, ra, c) = (a_shape[0], a_shape[1], a_shape[2]);
            let batch = b_shape[0];
            if sink.wants(0) {
                let da = tokens::slice_rows_forward(gpu, g, 0, ra)?;
                if ba == 1 && batch > 1 {
                    // a was broadcast over the batch: its gradient sums over it.
                    sink.add_with(0, a_shape, |dst, acc| reduce::sum_rows_into(gpu, &da, ra * c, dst, acc))?;
                } else {
                    sink.add_tensor(0, da.reshape(a_shape)?)?;
                }
            }
            if sink.wants(1) {
                sink.add_tensor(1, tokens::slice_rows_forward(gpu, g, ra, b_shape[1])?)?;
            }
        }
        Op::Reshape { in_shape } => sink.add_tensor(0, g.reshape(in_shape)?)?,
        Op::Silog { pred, gt, stats, cfg } => {
            sink.add_with(0, pred.shape(), |dst, acc| loss::silog_backward(gpu, pred, gt, stats, g, cfg, dst, acc))?
        }
        Op::LossCombine { ls, dense_stats, con_stats, w, rule } => {
            let x = loss::CombineInputs {
                ls,
                dense_stats: dense_stats.as_ref(),
                con_stats: con_stats.as_ref().map(|(s, d)| (s, d)),
            };
            let grads = loss::loss_combine_backward(gpu, &x, w, *rule, g)?;
            // grads = [dls, dld, dcon_s, dcon_d (b each), dw (3)]: each input takes its slice
            // (inputs ls, ld, w, con_s, con_d; uncapped, con_s and con_d are ls and ld again).
            let b = ls.numel();
            for (input, start, n) in [(0, 0, b), (1, b, b), (2, 4 * b, 3), (3, 2 * b, b), (4, 3 * b, b)] {
                if (input == 1 || input == 4) && dense_stats.is_none() {
                    continue;
                }
                let shape = if input == 2 { w.shape().to_vec() } else { ls.shape().to_vec() };
                sink.add_with(input, &shape, |dst, acc| {
                    if !acc {
                        return gpu.copy_elements(&grads, start, dst, 0, n);
                    }
                    let part = gpu.empty(&[n])?;
                    gpu.copy_elements(&grads, start, &part, 0, n)?;
                    elementwise::scale_into(gpu, &part, 1.0, &dst.reshape(&[n])?, true)
                })?;
            }
        }
        Op::Sum { shape } => {
            // d(sum)/dx = 1 everywhere: the one-element gradient repeated.
            sink.add_with(0, shape, |dst, acc| elementwise::broadcast_into(gpu, g, 1.0, dst, acc))?;
        }
    }
    Ok(())
}

type GradOut<'t> = Option<(&'t Tensor, bool)>;

/// A convolution's backward (inputs x, weight [.., .., .., Cout], bias): fresh tensors for the
/// wanted gradients, written by `run`, then handed to the sink.
fn conv_like(
    gpu: &Gpu,
    x: &Tensor,
    weight: &Tensor,
    sink: &mut Sink,
    run: impl FnOnce(GradOut, GradOut, GradOut) -> Result<()>,
) -> Result<()> {
    let shapes = [x.shape().to_vec(), weight.shape().to_vec(), vec![weight.dim(3)]];
    let mut grads = Vec::new();
    for (i, shape) in shapes.iter().enumerate() {
        grads.push(if sink.wants(i) { Some(gpu.empty(shape)?) } else { None });
    }
    let out = |i: usize| grads[i].as_ref().map(|t| (t, false));
    run(out(0), out(1), out(2))?;
    for (i, t) in grads.into_iter().enumerate() {
        if let Some(t) = t {
            sink.add_tensor(i, t)?;
        }
    }
    Ok(())
}

/// dA and dB of C = op(A) @ op(B); a broadcast operand's gradient is summed over the batch.
fn matmul_backward(gpu: &Gpu, s: &MatmulShape, a: &Tensor, b: &Tensor, g: &Tensor, sink: &mut Sink) -> Result<()> {
    let batched = |broadcast: bool| s.batch > 1 && broadcast;
    if sink.wants(0) {
        // Stored A is [M, K]: dA = dC @ op(B)^T. Stored [K, M]: dA = op(B) @ dC^T.
        let ds = if !s.trans_a {
            MatmulShape {
                batch: s.batch,
                m: s.m,
                n: s.k,
                k: s.n,
                trans_a: false,
                trans_b: !s.trans_b,
                broadcast_a: false,
                broadcast_b: s.broadcast_b,
            }
        } else {
            MatmulShape {
                batch: s.batch,
                m: s.k,
                n: s.m,
                k: s.n,
                trans_a: s.trans_b,
                trans_b: true,
                broadcast_a: s.broadcast_b,
                broadcast_b: false,
            }
        };
        let (x, y) = if !s.trans_a { (g, b) } else { (b, g) };
        reduce_into(gpu, sink, 0, a, &ds, x, y, batched(s.broadcast_a))?;
    }
    if sink.wants(1) {
        // Stored B is [K, N]: dB = op(A)^T @ dC. Stored [N, K]: dB = dC^T @ op(A).
        let ds = if !s.trans_b {
            MatmulShape {
                batch: s.batch,
                m: s.k,
                n: s.n,
                k: s.m,
                trans_a: !s.trans_a,
                trans_b: false,
                broadcast_a: s.broadcast_a,
                broadcast_b: false,
            }
        } else {
            MatmulShape {
                batch: s.batch,
                m: s.n,
                n: s.k,
                k: s.m,
                trans_a: true,
                trans_b: s.trans_a,
                broadcast_a: false,
                broadcast_b: s.broadcast_a,
            }
        };
        let (x, y) = if !s.trans_b { (a, g) } else { (g, a) };
        reduce_into(gpu, sink, 1, b, &ds, x, y, batched(s.broadcast_b))?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn reduce_into(
    gpu: &Gpu,
    sink: &mut Sink,
    i: usize,
    like: &Tensor,
    ds: &MatmulShape,
    x: &Tensor,
    y: &Tensor,
    over_batch: bool,
) -> Result<()> {
    if over_batch {
        let per = gpu.empty(&[ds.batch, ds.m * ds.n])?;
        matmul::matmul_into(gpu, ds, x, y, None, &per, 1.0, false)?;
        sink.add_with(i, like.shape(), |dst, acc| reduce::sum_rows_into(gpu, &per, ds.m * ds.n, dst, acc))
    } else {
        sink.add_with(i, like.shape(), |dst, acc| matmul::matmul_into(gpu, ds, x, y, None, dst, 1.0, acc))
    }
}
