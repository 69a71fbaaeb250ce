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
