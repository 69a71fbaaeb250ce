//! `odgpu bench kernels`: time per kernel on the current adapter at ViT-S / DPT sizes, with
//! GFLOP/s for the compute-bound kernels and GB/s for the memory-bound ones.

use anyhow::Result;

use crate::gpu::{Gpu, Tensor};
use crate::kernels::matmul::MatmulShape;
use crate::kernels::{
    attention, attention_shape, conv2d, conv2d_shape, conv_transpose2d, elementwise, layernorm, matmul, resample,
    softmax,
};

pub struct BenchRow {
    pub name: String,
    pub shape: String,
    /// Median host wall time per run, each run waited for (the rate uses this).
    pub seconds: f64,
    /// Median device time between GPU timestamps, where the adapter has them.
    pub gpu_seconds: Option<f64>,
    /// (amount, unit): GFLOP/s or GB/s.
    pub rate: Option<(f64, &'static str)>,
}

fn random(gpu: &Gpu, shape: &[usize], seed: u64) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let data: Vec<f32> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect();
    gpu.upload(shape, &data)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Median wall and GPU-timestamp seconds of `reps` runs after one untimed warm-up (which pays
/// the pipeline compile). Both are shown: on lavapipe the wall clock is the truth (the device is
/// the CPU); on a real GPU the timestamps leave out submit latency.
fn time_it(gpu: &Gpu, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, Option<f64>)> {
    f()?;
    gpu.sync()?;
    let (mut wall, mut dev) = (Vec::with_capacity(reps), Vec::with_capacity(reps));
    for _ in 0..reps {
        let t = std::time::Instant::now();
        let d = gpu.time(&mut f)?;
        wall.push(t.elapsed().as_secs_f64());
        dev.push(d);
    }
    Ok((median(wall), gpu.features.timestamps.then(|| median(dev))))
}

pub fn bench_kernels(gpu: &Gpu, reps: usize, filter: Option<&str>) -> Result<Vec<BenchRow>> {
    let mut rows = Vec::new();
    let want = |name: &str| filter.is_none_or(|f| name.contains(f));
    let mut push = |name: &str, shape: String, t: (f64, Option<f64>), flops: Option<f64>, bytes: Option<f64>| {
        let (seconds, gpu_seconds) = t;
        let rate = flops.map(|f| (f / seconds * 1e-9, "GFLOP/s")).or(bytes.map(|b| (b / seconds * 1e-9, "GB/s")));
        rows.push(BenchRow { name: name.to_string(), shape, seconds, gpu_seconds, rate });
    };

    let matmuls = [
        ("matmul", 1369, 1536, 384, false, "ViT-S fc1, B [K,N]"),
        ("matmul_linear", 1369, 1536, 384, true, "ViT-S fc1, B = W^T"),
        ("matmul_linear", 1369, 384, 1536, true, "ViT-S fc2"),
        ("matmul_linear", 1369, 1152, 384, true, "ViT-S qkv"),
        ("matmul", 1024, 1024, 1024, false, "1024^3"),
    ];
    for (name, m, n, k, tb, what) in matmuls {
        if !want(name) {
            continue;
        }
        let s = MatmulShape { trans_b: tb, ..MatmulShape::new(m, n, k) };
        let a = random(gpu, &[m, k], 1)?;
        let b_shape = if tb { [n, k] } else { [k, n] };
        let b = random(gpu, &b_shape, 2)?;
        let c = gpu.empty(&[m, n])?;
        let t = time_it(gpu, reps, || matmul::matmul_into(gpu, &s, &a, &b, None, &c, 1.0, false))?;
        push(name, format!("{m}x{k} @ {k}x{n} ({what})"), t, Some(s.flops()), None);
    }
    if want("matmul_general") {
        let s = MatmulShape::new(1369, 1536, 384);
        let a = random(gpu, &[1369, 384], 1)?;
        let b = random(gpu, &[384, 1536], 2)?;
        let c = gpu.empty(&[1369, 1536])?;
        let t = time_it(gpu, reps, || matmul::matmul_general_into(gpu, &s, &a, &b, None, &c, 1.0, false))?;
        push("matmul_general", "1369x384 @ 384x1536 (naive kernel)".into(), t, Some(s.flops()), None);
    }
    if want("matmul_portable") {
        let s = MatmulShape { trans_b: true, ..MatmulShape::new(1369, 1536, 384) };
        let a = random(gpu, &[1369, 384], 1)?;
        let b = random(gpu, &[1536, 384], 2)?;
        let c = gpu.empty(&[1369, 1536])?;
        let t = time_it(gpu, reps, || matmul::matmul_portable_into(gpu, &s, &a, &b, None, &c, 1.0, false))?;
        push("matmul_portable", "ViT-S fc1, B = W^T (tiled kernel)".into(), t, Some(s.flops()), None);
    }
    if want("matmul_backward") {
        // Linear backward of fc1: dx = dy @ W and dW = dy^T @ x (transposed A).
        let (m, n, k) = (1369, 1536, 384);
        let dy = random(gpu, &[m, n], 3)?;
        let w = random(gpu, &[n, k], 4)?;
        let x = random(gpu, &[m, k], 5)?;
        let dx = gpu.empty(&[m, k])?;
        let dw = gpu.empty(&[n, k])?;
        let sx = MatmulShape::new(m, k, n);
        let sw = MatmulShape { trans_a: true, ..MatmulShape::new(n, k, m) };
        let t = time_it(gpu, reps, || {
            matmul::matmul_into(gpu, &sx, &dy, &w, None, &dx, 1.0, false)?;
            matmul::matmul_into(gpu, &sw, &dy, &x, None, &dw, 1.0, false)
        })?;
        push("matmul_backward", "fc1 dx + dW".into(), t, Some(sx.flops() + sw.flops()), None);
    }
    if want("attention") {
        let qkv = random(gpu, &[1, 1369, 3 * 384], 6)?;
        let s = attention_shape::AttentionShape::of(&qkv, 6)?;
        let t = time_it(gpu, reps, || attention::attention_forward(gpu, &qkv, 6).map(|_| ()))?;
        push("attention_forward", "1369 tokens, 6 heads x 64".into(), t, Some(s.flops()), None);
        let (out, lse) = attention::attention_forward(gpu, &qkv, 6)?;
        let dout = random(gpu, out.shape(), 7)?;
        let dqkv = gpu.empty(qkv.shape())?;
        let t = time_it(gpu, reps, || attention::attention_backward(gpu, &qkv, &out, &lse, &dout, 6, &dqkv, false))?;
        push("attention_backward", "1369 tokens, 6 heads x 64".into(), t, Some(2.0 * s.flops()), None);
    }
    if want("vit_block") {
        // One ViT-S block at 518 px (1369 tokens, batch 1) through the no-grad graph: a first look
        // at how the kernels add up (12 such blocks are 87 % of a vits forward's FLOPs).
        let (n, d, h) = (1369, 384, 6);
        let p = |shape: &[usize], seed: u64| -> Result<Tensor> {
            let t = random(gpu, shape, seed)?;
            elementwise::scale_forward(gpu, &t, 0.1)
        };
        let (n1w, n1b, n2w, n2b) = (p(&[d], 30)?, p(&[d], 31)?, p(&[d], 32)?, p(&[d], 33)?);
        let (qkv_w, qkv_b, proj_w, proj_b) = (p(&[3 * d, d], 34)?, p(&[3 * d], 35)?, p(&[d, d], 36)?, p(&[d], 37)?);
        let (fc1_w, fc1_b, fc2_w, fc2_b) = (p(&[4 * d, d], 38)?, p(&[4 * d], 39)?, p(&[d, 4 * d], 40)?, p(&[d], 41)?);
        let (ls1, ls2) = (p(&[d], 42)?, p(&[d], 43)?);
        let x = random(gpu, &[1, n, d], 44)?;
        let block = || -> Result<()> {
            let g = crate::autograd::Graph::no_grad(gpu);
            let c = |t: &Tensor| g.constant(t.clone());
            let xv = c(&x);
            let hn = g.layernorm(&xv, &c(&n1w), &c(&n1b), 1e-6)?;
            let qkv = g.linear(&hn, &c(&qkv_w), Some(&c(&qkv_b)))?;
            let a = g.attention(&qkv, h)?;
            let a = g.linear(&a, &c(&proj_w), Some(&c(&proj_b)))?;
            let xv = g.add(&xv, &g.mul(&a, &c(&ls1))?)?;
            let hn = g.layernorm(&xv, &c(&n2w), &c(&n2b), 1e-6)?;
            let m = g.gelu(&g.linear(&hn, &c(&fc1_w), Some(&c(&fc1_b)))?)?;
            let m = g.linear(&m, &c(&fc2_w), Some(&c(&fc2_b)))?;
            g.add(&xv, &g.mul(&m, &c(&ls2))?)?;
            Ok(())
        };
        let flops = 2.0 * (n * d * (3 * d + d + 8 * d)) as f64 + 4.0 * (n * n * d) as f64;
        push(
            "vit_block_forward",
            "ViT-S block, 1369 tokens (no grad)".into(),
            time_it(gpu, reps, block)?,
            Some(flops),
            None,
        );
    }
    if want("layernorm") {
        let x = random(gpu, &[1369, 384], 8)?;
        let w = random(gpu, &[384], 9)?;
        let b = random(gpu, &[384], 10)?;
        let t = time_it(gpu, reps, || layernorm::layernorm_forward(gpu, &x, &w, &b, 1e-6).map(|_| ()))?;
        push("layernorm_forward", "1369x384".into(), t, None, Some(2.0 * x.bytes() as f64));
    }
    if want("gelu") {
        let x = random(gpu, &[1369, 1536], 11)?;
        let t = time_it(gpu, reps, || elementwise::gelu_forward(gpu, &x).map(|_| ()))?;
        push("gelu_forward", "1369x1536".into(), t, None, Some(2.0 * x.bytes() as f64));
    }
    if want("softmax") {
        let x = random(gpu, &[6 * 1369, 1369], 12)?;
        let t = time_it(gpu, reps, || softmax::softmax_forward(gpu, &x).map(|_| ()))?;
        push("softmax_forward", "8214x1369".into(), t, None, Some(2.0 * x.bytes() as f64));
    }
    let convs = [
        ("conv2d_3x3", 148, 148, 64, 64, 3, 1, 1, "refinenet RCU at 1/4"),
        ("conv2d_3x3", 296, 296, 64, 32, 3, 1, 1, "output_conv1"),
        ("conv2d_1x1", 37, 37, 384, 48, 1, 1, 0, "projects[0]"),
        ("conv2d_3x3_s2", 37, 37, 384, 384, 3, 2, 1, "resize_layers[3]"),
    ];
    for (name, h, w, cin, cout, k, stride, pad, what) in convs {
        if !want(name) {
            continue;
        }
        let x = random(gpu, &[1, h, w, cin], 13)?;
        let wt = random(gpu, &[k, k, cin, cout], 14)?;
        let b = random(gpu, &[cout], 15)?;
        let s = conv2d_shape::Conv2dShape::of(&x, &wt, stride, pad)?;
        let t = time_it(gpu, reps, || conv2d::conv2d_forward(gpu, &x, &wt, Some(&b), stride, pad).map(|_| ()))?;
        push(name, format!("{h}x{w}x{cin} -> {cout} ({what})"), t, Some(s.flops()), None);
    }
    if want("conv2d_backward") {
        let x = random(gpu, &[1, 148, 148, 64], 16)?;
        let wt = random(gpu, &[3, 3, 64, 64], 17)?;
        let s = conv2d_shape::Conv2dShape::of(&x, &wt, 1, 1)?;
        let dy = random(gpu, &s.out_shape(), 18)?;
        let dx = gpu.empty(x.shape())?;
        let dw = gpu.empty(wt.shape())?;
        let t = time_it(gpu, reps, || {
            conv2d::conv2d_backward(gpu, &x, &wt, &dy, 1, 1, Some((&dx, false)), Some((&dw, false)), None)
        })?;
        push("conv2d_backward", "148x148x64 -> 64, dx + dW".into(), t, Some(2.0 * s.flops()), None);
    }
    if want("conv_transpose2d") {
        let x = random(gpu, &[1, 37, 37, 48], 19)?;
        let wt = random(gpu, &[48, 4, 4, 48], 20)?;
        let t = time_it(gpu, reps, || conv_transpose2d::conv_transpose2d_forward(gpu, &x, &wt, None).map(|_| ()))?;
        push("conv_transpose2d", "37x37x48 k4 s4 -> 48".into(), t, Some(2.0 * (148 * 148 * 48 * 48) as f64), None);
        let dy = random(gpu, &[1, 148, 148, 48], 30)?;
        let (dx, dw) = (gpu.empty(x.shape())?, gpu.empty(wt.shape())?);
        let t = time_it(gpu, reps, || {
            conv_transpose2d::conv_transpose2d_backward(gpu, &x, &wt, &dy, Some((&dx, false)), Some((&dw, false)), None)
        })?;
        push(
            "conv_transpose2d_backward",
            "37x37x48 k4 s4, dx + dW".into(),
            t,
            Some(4.0 * (148 * 148 * 48 * 48) as f64),
            None,
        );
    }
    if want("resize_bilinear") {
        let x = random(gpu, &[1, 148, 148, 64], 21)?;
        let t = time_it(gpu, reps, || resample::resize_bilinear_forward(gpu, &x, 296, 296, true).map(|_| ()))?;
        push("resize_bilinear", "148x148x64 -> 296x296".into(), t, None, Some(5.0 * x.bytes() as f64));
    }
    Ok(rows)
}
