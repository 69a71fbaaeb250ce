//! The autograd graph on the model's two building blocks, a DINOv2 ViT block and a DPT fusion
//! block: the GPU forward against the same composite of CPU references, and every input and
//! parameter gradient from `Graph::backward` against central differences of the f64 composite.
//! Also: frozen parameters record nothing, parameter gradients accumulate across backward calls.

use std::rc::Rc;

use odgpu::autograd::{Graph, Param, Var};
use odgpu::gpu::Gpu;
use odgpu::kernels::matmul::MatmulShape;
use odgpu::reference::{attention as att, conv, elementwise as ew, layernorm as ln, matmul as mm, resample};

use crate::common::*;

/// A parameter set by name, as f64 values (the CPU side) and GPU Params.
struct Params {
    names: Vec<(String, Vec<usize>)>,
    values: Vec<Vec<f64>>,
}

impl Params {
    fn new(spec: &[(&str, &[usize], f64)]) -> Params {
        let mut names = Vec::new();
        let mut values = Vec::new();
        for (i, (name, shape, scale)) in spec.iter().enumerate() {
            let n: usize = shape.iter().product();
            names.push((name.to_string(), shape.to_vec()));
            // LayerNorm weights near 1, everything else small and random.
            let v: Vec<f64> = rand_vec(n, 1000 + i as u64)
                .iter()
                .map(|x| {
                    x * scale + if name.ends_with("norm1.weight") || name.ends_with("norm2.weight") { 1.0 } else { 0.0 }
                })
                .collect();
            values.push(rounded(&v));
        }
        Params { names, values }
    }
    fn get<'a>(&self, values: &'a [Vec<f64>], name: &str) -> &'a [f64] {
        let i = self.names.iter().position(|(n, _)| n == name).unwrap_or_else(|| panic!("no param {name}"));
        &values[i]
    }
    fn upload(&self, gpu: &Gpu) -> Vec<Rc<Param>> {
        self.names.iter().zip(&self.values).map(|((n, s), v)| Param::new(n.clone(), upload(gpu, s, v))).collect()
    }
}

fn find<'a>(ps: &'a [Rc<Param>], name: &str) -> &'a Rc<Param> {
    ps.iter().find(|p| p.name == name).unwrap()
}

// ---- ViT block: x += ls1 * attn(norm1(x)); x += ls2 * mlp(norm2(x)) ----

const D: usize = 8;
const HEADS: usize = 2;
const TOKENS: usize = 5;
const BATCH: usize = 2;
const HIDDEN: usize = 16;

fn vit_params() -> Params {
    Params::new(&[
        ("norm1.weight", &[D], 0.2),
        ("norm1.bias", &[D], 0.2),
        ("attn.qkv.weight", &[3 * D, D], 0.5),
        ("attn.qkv.bias", &[3 * D], 0.2),
        ("attn.proj.weight", &[D, D], 0.5),
        ("attn.proj.bias", &[D], 0.2),
        ("ls1.gamma", &[D], 0.8),
        ("norm2.weight", &[D], 0.2),
        ("norm2.bias", &[D], 0.2),
        ("mlp.fc1.weight", &[HIDDEN, D], 0.5),
        ("mlp.fc1.bias", &[HIDDEN], 0.2),
        ("mlp.fc2.weight", &[D, HIDDEN], 0.5),
        ("mlp.fc2.bias", &[D], 0.2),
        ("ls2.gamma", &[D], 0.8),
    ])
}

fn linear_cpu(x: &[f64], w: &[f64], b: &[f64], n: usize) -> Vec<f64> {
    let k = w.len() / n;
    let s = MatmulShape { trans_b: true, ..MatmulShape::new(x.len() / k, n, k) };
    mm::matmul_forward(&s, x, w, Some(b))
}

fn vit_block_cpu(p: &Params, v: &[Vec<f64>], x: &[f64]) -> Vec<f64> {
    let g = |n: &str| p.get(v, n);
    let h = ln::layernorm_forward(x, g("norm1.weight"), g("norm1.bias"), 1e-6);
    let qkv = linear_cpu(&h, g("attn.qkv.weight"), g("attn.qkv.bias"), 3 * D);
    let a =
        att::attention_forward(&att::Dims { batch: BATCH, tokens: TOKENS, heads: HEADS, head_dim: D / HEADS }, &qkv);
    let a = linear_cpu(&a, g("attn.proj.weight"), g("attn.proj.bias"), D);
    let x = ew::add_forward(x, &ew::mul_forward(&a, g("ls1.gamma")));
    let h = ln::layernorm_forward(&x, g("norm2.weight"), g("norm2.bias"), 1e-6);
    let h = ew::gelu_forward(&linear_cpu(&h, g("mlp.fc1.weight"), g("mlp.fc1.bias"), HIDDEN));
    let h = linear_cpu(&h, g("mlp.fc2.weight"), g("mlp.fc2.bias"), D);
    ew::add_forward(&x, &ew::mul_forward(&h, g("ls2.gamma")))
}

fn vit_block_gpu(gr: &Graph, ps: &[Rc<Param>], x: &Var) -> Var {
    let p = |n: &str| gr.param(find(ps, n));
    let h = gr.layernorm(x, &p("norm1.weight"), &p("norm1.bias"), 1e-6).unwrap();
    let qkv = gr.linear(&h, &p("attn.qkv.weight"), Some(&p("attn.qkv.bias"))).unwrap();
    let a = gr.attention(&qkv, HEADS).unwrap();
    let a = gr.linear(&a, &p("attn.proj.weight"), Some(&p("attn.proj.bias"))).unwrap();
    let x = gr.add(x, &gr.mul(&a, &p("ls1.gamma")).unwrap()).unwrap();
    let h = gr.layernorm(&x, &p("norm2.weight"), &p("norm2.bias"), 1e-6).unwrap();
    let h = gr.gelu(&gr.linear(&h, &p("mlp.fc1.weight"), Some(&p("mlp.fc1.bias"))).unwrap()).unwrap();
    let h = gr.linear(&h, &p("mlp.fc2.weight"), Some(&p("mlp.fc2.bias"))).unwrap();
    gr.add(&x, &gr.mul(&h, &p("ls2.gamma")).unwrap()).unwrap()
}

/// loss = sum(r * block(x)) on the GPU graph; returns (loss, dx, parameter gradients).
fn gpu_loss_and_grads(
    gpu: &Gpu,
    ps: &[Rc<Param>],
    x: &[f64],
    x_shape: &[usize],
    r: &[f64],
    block: impl Fn(&Graph, &[Rc<Param>], &Var) -> Var,
) -> (f32, Vec<f32>, Vec<Vec<f32>>) {
    let gr = Graph::new(gpu);
    let xv = gr.input(upload(gpu, x_shape, x), true);
    let y = block(&gr, ps, &xv);
    let rv = gr.constant(upload(gpu, y.shape(), r));
    let loss = gr.sum(&gr.mul(&y, &rv).unwrap()).unwrap();
    let grads = gr.backward(&loss).unwrap();
    let dx = read(gpu, grads.get(&xv).expect("input gradient"));
    let dps = ps
        .iter()
        .map(|p| read(gpu, p.grad.borrow().as_ref().unwrap_or_else(|| panic!("no gradient for {}", p.name))))
        .collect();
    (read(gpu, &loss.value)[0], dx, dps)
}

fn check_against_fd(
    p: &Params,
    x: &[f64],
    r: &[f64],
    cpu_block: impl Fn(&[Vec<f64>], &[f64]) -> Vec<f64>,
    got: (f32, Vec<f32>, Vec<Vec<f32>>),
    tol: (f64, f64),
) {
    let (loss, dx, dps) = got;
    let want_loss = dot(r, &cpu_block(&p.values, x));
    assert_close("loss", &[loss], &[want_loss], 1e-4, 1e-4);
    let fd_x = finite_diff(x, 1e-5, |x| dot(r, &cpu_block(&p.values, x)));
    assert_close("d input", &dx, &fd_x, tol.0, tol.1);
    for (i, (name, _)) in p.names.iter().enumerate() {
        let fd = finite_diff(&p.values[i], 1e-5, |w| {
            let mut vals = p.values.clone();
            vals[i] = w.to_vec();
            dot(r, &cpu_block(&vals, x))
        });
        assert_close(&format!("d {name}"), &dps[i], &fd, tol.0, tol.1);
    }
}

#[test]
fn vit_block_gradients_match_finite_differences() {
    with_gpu(|gpu| {
        let p = vit_params();
        let ps = p.upload(gpu);
        let x = rounded(&rand_vec(BATCH * TOKENS * D, 1));
        let r = rounded(&rand_vec(BATCH * TOKENS * D, 2));
        let got = gpu_loss_and_grads(gpu, &ps, &x, &[BATCH, TOKENS, D], &r, vit_block_gpu);
        check_against_fd(&p, &x, &r, |v, x| vit_block_cpu(&p, v, x), got, (2e-4, 2e-3));
    });
}

// ---- DPT fusion block: out = RCU2(x0 + RCU1(x1)); bilinear 2x (align_corners); 1x1 out_conv ----

const F: usize = 3;
const H: usize = 3;
const W: usize = 4;

fn fusion_params() -> Params {
    let k: &[usize] = &[3, 3, F, F];
    Params::new(&[
        ("resConfUnit1.conv1.weight", k, 0.4),
        ("resConfUnit1.conv1.bias", &[F], 0.2),
        ("resConfUnit1.conv2.weight", k, 0.4),
        ("resConfUnit1.conv2.bias", &[F], 0.2),
        ("resConfUnit2.conv1.weight", k, 0.4),
        ("resConfUnit2.conv1.bias", &[F], 0.2),
        ("resConfUnit2.conv2.weight", k, 0.4),
        ("resConfUnit2.conv2.bias", &[F], 0.2),
        ("out_conv.weight", &[1, 1, F, F], 0.5),
        ("out_conv.bias", &[F], 0.2),
    ])
}

fn conv_cpu(x: &[f64], w: &[f64], b: &[f64], k: usize, h: usize, wd: usize) -> Vec<f64> {
    let d = conv::ConvDims { batch: 1, in_h: h, in_w: wd, cin: F, cout: F, kh: k, kw: k, stride: 1, pad: k / 2 };
    conv::conv2d_forward(&d, x, w, Some(b))
}

fn rcu_cpu(p: &Params, v: &[Vec<f64>], unit: &str, x: &[f64]) -> Vec<f64> {
    let g = |n: &str| p.get(v, &format!("{unit}.{n}"));
    let h = conv_cpu(&ew::relu_forward(x), g("conv1.weight"), g("conv1.bias"), 3, H, W);
    let h = conv_cpu(&ew::relu_forward(&h), g("conv2.weight"), g("conv2.bias"), 3, H, W);
    ew::add_forward(&h, x)
}

/// x holds x0 then x1, each [1, H, W, F].
fn fusion_cpu(p: &Params, v: &[Vec<f64>], x: &[f64]) -> Vec<f64> {
    let (x0, x1) = x.split_at(H * W * F);
    let out = ew::add_forward(x0, &rcu_cpu(p, v, "resConfUnit1", x1));
    let out = rcu_cpu(p, v, "resConfUnit2", &out);
    let out = resample::resize_bilinear_forward([1, H, W, F], &out, 2 * H, 2 * W, true);
    let d = conv::ConvDims { batch: 1, in_h: 2 * H, in_w: 2 * W, cin: F, cout: F, kh: 1, kw: 1, stride: 1, pad: 0 };
    conv::conv2d_forward(&d, &out, p.get(v, "out_conv.weight"), Some(p.get(v, "out_conv.bias")))
}

fn rcu_gpu(gr: &Graph, ps: &[Rc<Param>], unit: &str, x: &Var) -> Var {
    let p = |n: &str| gr.param(find(ps, &format!("{unit}.{n}")));
    let h = gr.conv2d(&gr.relu(x).unwrap(), &p("conv1.weight"), Some(&p("conv1.bias")), 1, 1).unwrap();
    let h = gr.conv2d(&gr.relu(&h).unwrap(), &p("conv2.weight"), Some(&p("conv2.bias")), 1, 1).unwrap();
    gr.add(&h, x).unwrap()
}

fn fusion_gpu(gr: &Graph, ps: &[Rc<Param>], x: &Var) -> Var {
    // x is [2, H, W, F]: the two inputs stacked; split them as rows of a [2, H*W*F] view.
    let flat = gr.reshape(x, &[2, 1, H * W * F]).unwrap();
    let x0 = gr
        .reshape(&gr.slice_rows(&gr.reshape(&flat, &[1, 2, H * W * F]).unwrap(), 0, 1).unwrap(), &[1, H, W, F])
        .unwrap();
    let x1 = gr
        .reshape(&gr.slice_rows(&gr.reshape(&flat, &[1, 2, H * W * F]).unwrap(), 1, 1).unwrap(), &[1, H, W, F])
        .unwrap();
    let out = gr.add(&x0, &rcu_gpu(gr, ps, "resConfUnit1", &x1)).unwrap();
    let out = rcu_gpu(gr, ps, "resConfUnit2", &out);
    let out = gr.resize_bilinear(&out, 2 * H, 2 * W, true).unwrap();
    let p = |n: &str| gr.param(find(ps, n));
    gr.conv2d(&out, &p("out_conv.weight"), Some(&p("out_conv.bias")), 1, 0).unwrap()
}

#[test]
fn fusion_block_gradients_match_finite_differences() {
    with_gpu(|gpu| {
        let p = fusion_params();
        let ps = p.upload(gpu);
        let x = rounded(&rand_vec(2 * H * W * F, 3));
        let r = rounded(&rand_vec(4 * H * W * F, 4));
        let got = gpu_loss_and_grads(gpu, &ps, &x, &[2, H, W, F], &r, fusion_gpu);
        check_against_fd(&p, &x, &r, |v, x| fusion_cpu(&p, v, x), got, (2e-4, 2e-3));
    });
}

#[test]
fn frozen_parameters_record_nothing_and_trainable_gradients_accumulate() {
    with_gpu(|gpu| {
        let p = vit_params();
        let ps = p.upload(gpu);
        let x = upload(gpu, &[BATCH, TOKENS, D], &rand_vec(BATCH * TOKENS * D, 5));
        // Frozen block, constant input: computed, nothing recorded (no activation memory).
        for q in &ps {
            q.trainable.set(false);
        }
        let gr = Graph::new(gpu);
        let y = vit_block_gpu(&gr, &ps, &gr.constant(x.clone()));
        assert_eq!(gr.tape_len(), 0);
        assert!(!y.requires_grad());
        // A no-grad graph records nothing even for trainable parameters.
        for q in &ps {
            q.trainable.set(true);
        }
        let gr = Graph::no_grad(gpu);
        vit_block_gpu(&gr, &ps, &gr.constant(x.clone()));
        assert_eq!(gr.tape_len(), 0);
        // Two backward passes without zero_grad: every parameter gradient doubles.
        let run = || {
            let gr = Graph::new(gpu);
            let y = vit_block_gpu(&gr, &ps, &gr.constant(x.clone()));
            let loss = gr.sum(&y).unwrap();
            gr.backward(&loss).unwrap();
        };
        run();
        let once: Vec<Vec<f32>> = ps.iter().map(|q| read(gpu, q.grad.borrow().as_ref().unwrap())).collect();
        run();
        for (q, g1) in ps.iter().zip(&once) {
            let twice: Vec<f64> = g1.iter().map(|&v| 2.0 * v as f64).collect();
            assert_close(
                &format!("accumulated {}", q.name),
                &read(gpu, q.grad.borrow().as_ref().unwrap()),
                &twice,
                1e-5,
                1e-5,
            );
        }
        for q in &ps {
            q.zero_grad();
            assert!(q.grad.borrow().is_none());
        }
    });
}

#[test]
fn backward_of_a_constant_is_an_error() {
    with_gpu(|gpu| {
        let gr = Graph::new(gpu);
        let c = gr.constant(gpu.zeros(&[1]).unwrap());
        assert!(gr.backward(&c).is_err());
    });
}

#[test]
fn a_training_step_allocates_nothing_after_the_first() {
    // Forward, backward, clipping and AdamW on a ViT block: from the second step on, every
    // buffer comes back from the pool and nothing crosses between host and device.
    use odgpu::kernels::{optim, reduce};
    with_gpu(|gpu| {
        let p = vit_params();
        let ps = p.upload(gpu);
        let moments: Vec<_> =
            ps.iter().map(|q| (gpu.zeros(q.value.shape()).unwrap(), gpu.zeros(q.value.shape()).unwrap())).collect();
        let x = upload(gpu, &[BATCH, TOKENS, D], &rand_vec(BATCH * TOKENS * D, 6));
        let norm_sq = gpu.empty(&[1]).unwrap();
        let cfg = optim::AdamW::default();
        let step = |t: u32| {
            let gr = Graph::new(gpu);
            let y = vit_block_gpu(&gr, &ps, &gr.constant(x.clone()));
            let loss = gr.sum(&y).unwrap();
            gr.backward(&loss).unwrap();
            for (i, q) in ps.iter().enumerate() {
                reduce::sum_squares_into(gpu, q.grad.borrow().as_ref().unwrap(), &norm_sq, i > 0).unwrap();
            }
            for (q, (m, v)) in ps.iter().zip(&moments) {
                let g = q.grad.borrow();
                optim::clip_grad(gpu, g.as_ref().unwrap(), &norm_sq, 1.0).unwrap();
                optim::adamw_update(gpu, &cfg, t, &q.value, g.as_ref().unwrap(), m, v).unwrap();
            }
            for q in &ps {
                q.zero_grad();
            }
            gpu.sync().unwrap();
        };
        step(1);
        let after_first = gpu.buffers_created();
        let transfers = gpu.host_transfers();
        step(2);
        step(3);
        assert_eq!(gpu.buffers_created(), after_first, "steps 2 and 3 created buffers");
        assert_eq!(gpu.host_transfers(), transfers, "steps 2 and 3 uploaded or read back");
    });
}
