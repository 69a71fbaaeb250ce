//! shaders/loss.wgsl against reference::loss.

use odgpu::kernels::loss::{self as k, SilogConfig, SilogVariant};
use odgpu::reference::loss as cpu;

use crate::common::*;

fn depths(n: usize, seed: u64) -> Vec<f64> {
    rounded(&rand_vec(n, seed).iter().map(|v| 10.0 * (v + 1.05)).collect::<Vec<_>>())
}

#[test]
fn silog_forward_and_backward_match_reference() {
    with_gpu(|gpu| {
        for variant in [SilogVariant::Paper, SilogVariant::Sqrt] {
            let lambda = if variant == SilogVariant::Paper { 0.3 } else { 0.5 };
            let cfg = SilogConfig { variant, lambda, min_depth: 1e-3, max_depth: 18.0 };
            for &n in &[1usize, 7, 256, 257, 5000, 70_001] {
                let pred = depths(n, 1);
                let mut gt = depths(n, 2);
                // Sparse labels: zeros (no LiDAR return), NaN, infinity and out-of-range values.
                for (i, g) in gt.iter_mut().enumerate() {
                    match i % 7 {
                        0 => *g = 0.0,
                        3 if i % 3 == 0 => *g = f64::NAN,
                        5 if i % 5 == 0 => *g = f64::INFINITY,
                        _ => {}
                    }
                }
                let (tp, tg) = (upload(gpu, &[n], &pred), upload(gpu, &[n], &gt));
                let stats = k::silog_forward(gpu, &tp, &tg, &cfg).unwrap();
                let want = cpu::silog_forward(&cfg, &pred, &gt);
                let got = read(gpu, &stats);
                assert_close(&format!("silog_forward {variant:?} n={n}"), &got[..1], &[want], 1e-5, 1e-4);
                let dloss = upload(gpu, &[1], &[0.7]);
                let dpred = gpu.empty(&[n]).unwrap();
                k::silog_backward(gpu, &tp, &tg, &stats, &dloss, &cfg, &dpred, false).unwrap();
                let want = cpu::silog_backward(&cfg, &pred, &gt, 0.7);
                let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                assert_close(
                    &format!("silog_backward {variant:?} n={n}"),
                    &read(gpu, &dpred),
                    &want,
                    1e-3 * scale + 1e-9,
                    1e-3,
                );
            }
        }
    });
}

#[test]
fn silog_with_no_valid_pixel_is_zero_with_zero_gradient() {
    with_gpu(|gpu| {
        let cfg = SilogConfig { variant: SilogVariant::Paper, lambda: 0.3, min_depth: 1e-3, max_depth: 80.0 };
        let pred = upload(gpu, &[4], &[1.0, 2.0, 3.0, 4.0]);
        let gt = gpu.zeros(&[4]).unwrap();
        let stats = k::silog_forward(gpu, &pred, &gt, &cfg).unwrap();
        assert_eq!(read(gpu, &stats)[..2], [0.0, 0.0]);
        let dpred = gpu.empty(&[4]).unwrap();
        k::silog_backward(gpu, &pred, &gt, &stats, &upload(gpu, &[1], &[1.0]), &cfg, &dpred, false).unwrap();
        assert_eq!(read(gpu, &dpred), vec![0.0; 4]);
    });
}

#[test]
fn silog_cpu_backward_matches_finite_differences() {
    for variant in [SilogVariant::Paper, SilogVariant::Sqrt] {
        let cfg = SilogConfig { variant, lambda: 0.3, min_depth: 1e-3, max_depth: 80.0 };
        let pred = depths(30, 3);
        let mut gt = depths(30, 4);
        gt[3] = 0.0;
        let fd = finite_diff(&pred, 1e-6, |p| cpu::silog_forward(&cfg, p, &gt));
        assert_close64(&format!("silog {variant:?}"), &cpu::silog_backward(&cfg, &pred, &gt, 1.0), &fd, 1e-8, 1e-5);
    }
}

#[test]
fn loss_combine_matches_reference_and_finite_differences() {
    with_gpu(|gpu| {
        for (ls, ld, w) in
            [(0.3, Some(0.7), [1.2, 1.2, 0.5]), (0.05, Some(0.02), [0.4, 1.9, 0.9]), (0.6, None, [1.2, 1.2, 0.5])]
        {
            let tls = upload(gpu, &[1], &[ls]);
            let tld = ld.map(|v| upload(gpu, &[1], &[v]));
            let tw = upload(gpu, &[3], &w);
            let got = read(gpu, &k::loss_combine_forward(gpu, &tls, tld.as_ref(), &tw).unwrap());
            assert_close("loss_combine_forward", &got, &[cpu::loss_combine_forward(ls, ld, w)], 1e-7, 1e-6);
            let g =
                read(gpu, &k::loss_combine_backward(gpu, &tls, tld.as_ref(), &tw, &upload(gpu, &[1], &[1.0])).unwrap());
            let want = cpu::loss_combine_backward(ls, ld, w);
            assert_close("loss_combine_backward", &g, &want, 1e-6, 1e-5);
            // The CPU backward against central differences in every input.
            let f = |x: &[f64]| cpu::loss_combine_forward(x[0], ld.map(|_| x[1]), [x[2], x[3], x[4]]);
            let x = [ls, ld.unwrap_or(0.0), w[0], w[1], w[2]];
            let mut fd = finite_diff(&x, 1e-6, f);
            if ld.is_none() {
                fd[1] = 0.0;
            }
            assert_close64("loss_combine fd", &want, &fd, 1e-6, 1e-5);
        }
        let w = upload(gpu, &[3], &[-1.0, 3.0, 2.0]);
        k::loss_weights_clamp(gpu, &w).unwrap();
        assert_eq!(read(gpu, &w), vec![0.0, 2.0, 1.0]);
    });
}

#[test]
fn graph_total_loss_gradients_reach_the_prediction_and_the_weights() {
    use odgpu::autograd::{Graph, Param};
    with_gpu(|gpu| {
        let cfg = SilogConfig { variant: SilogVariant::Paper, lambda: 0.3, min_depth: 1e-3, max_depth: 80.0 };
        let n = 64;
        let pred = depths(n, 11);
        let sparse: Vec<f64> =
            depths(n, 12).iter().enumerate().map(|(i, v)| if i % 3 == 0 { *v } else { 0.0 }).collect();
        let dense = depths(n, 13);
        let w0 = [1.2, 1.2, 0.5];
        let composite = |p: &[f64], w: &[f64]| {
            let ls = cpu::silog_forward(&cfg, p, &sparse);
            let ld = cpu::silog_forward(&cfg, p, &dense);
            cpu::loss_combine_forward(ls, Some(ld), [w[0], w[1], w[2]])
        };
        let g = Graph::new(gpu);
        let weights = Param::new("loss_weights", upload(gpu, &[3], &w0));
        let pv = g.input(upload(gpu, &[n], &pred), true);
        let ls = g.silog(&pv, &upload(gpu, &[n], &sparse), &cfg).unwrap();
        let ld = g.silog(&pv, &upload(gpu, &[n], &dense), &cfg).unwrap();
        let total = g.loss_combine(&ls, Some(&ld), &g.param(&weights)).unwrap();
        assert_close("total", &read(gpu, &total.value), &[composite(&pred, &w0)], 1e-6, 1e-5);
        let grads = g.backward(&total).unwrap();
        let dp = read(gpu, grads.get(&pv).unwrap());
        assert_close("d total / d pred", &dp, &finite_diff(&pred, 1e-5, |p| composite(p, &w0)), 1e-6, 1e-3);
        let dw = read(gpu, weights.grad.borrow().as_ref().unwrap());
        assert_close("d total / d weights", &dw, &finite_diff(&w0, 1e-6, |w| composite(&pred, w)), 1e-6, 1e-4);
    });
}
