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
            for &(samples, per) in &[(1usize, 1usize), (1, 7), (3, 256), (2, 257), (3, 5000), (1, 70_001), (5, 301)] {
                let n = samples * per;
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
                let (tp, tg) = (upload(gpu, &[samples, per], &pred), upload(gpu, &[samples, per], &gt));
                let stats = k::silog_forward(gpu, &tp, &tg, &cfg, samples).unwrap();
                let got = read(gpu, &stats);
                let sample = |v: &[f64], b: usize| v[b * per..(b + 1) * per].to_vec();
                let want: Vec<f64> =
                    (0..samples).map(|b| cpu::silog_forward(&cfg, &sample(&pred, b), &sample(&gt, b))).collect();
                let what = format!("silog_forward {variant:?} {samples}x{per}");
                assert_close(&what, &got[..samples], &want, 1e-5, 1e-4);
                let upstream: Vec<f64> = (0..samples).map(|b| 0.7 - 0.4 * b as f64).collect();
                let dloss = upload(gpu, &[samples], &upstream);
                let dpred = gpu.empty(&[n]).unwrap();
                k::silog_backward(gpu, &tp, &tg, &stats, &dloss, &cfg, &dpred, false).unwrap();
                let want: Vec<f64> = (0..samples)
                    .flat_map(|b| cpu::silog_backward(&cfg, &sample(&pred, b), &sample(&gt, b), upstream[b]))
                    .collect();
                let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                assert_close(
                    &format!("silog_backward {variant:?} {samples}x{per}"),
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
fn silog_of_a_sample_with_a_non_finite_prediction_is_nan_and_the_others_are_not() {
    with_gpu(|gpu| {
        let cfg = SilogConfig { variant: SilogVariant::Paper, lambda: 0.3, min_depth: 1e-3, max_depth: 80.0 };
        for bad in [f32::NAN, f32::INFINITY] {
            // Three samples of 300 pixels; sample 1 has one bad prediction where its label is invalid.
            let mut pred: Vec<f64> = depths(900, 5);
            pred[300 + 17] = bad as f64;
            let mut gt = depths(900, 6);
            gt[300 + 17] = 0.0;
            let stats = k::silog_forward(gpu, &upload(gpu, &[3, 300], &pred), &upload(gpu, &[3, 300], &gt), &cfg, 3);
            let got = read(gpu, &stats.unwrap());
            assert!(got[1].is_nan(), "{bad}: sample 1's loss is {}", got[1]);
            assert!(got[0].is_finite() && got[2].is_finite(), "{bad}: {:?}", &got[..3]);
            assert!(cpu::silog_forward(&cfg, &pred[300..600], &gt[300..600]).is_nan());
        }
    });
}

#[test]
fn silog_with_no_valid_pixel_is_zero_with_zero_gradient() {
    with_gpu(|gpu| {
        let cfg = SilogConfig { variant: SilogVariant::Paper, lambda: 0.3, min_depth: 1e-3, max_depth: 80.0 };
        let pred = upload(gpu, &[2, 2], &[1.0, 2.0, 3.0, 4.0]);
        let gt = upload(gpu, &[2, 2], &[0.0, 0.0, 5.0, 0.0]);
        let stats = read(gpu, &k::silog_forward(gpu, &pred, &gt, &cfg, 2).unwrap());
        // Rows (loss, n, sum d, sum d^2): sample 0 has no valid pixel, sample 1 one (a lone pixel
        // has loss (1 - lambda) d^2 / 2).
        let d = (3.0f64 / 5.0).ln();
        assert_eq!(stats[0], 0.0);
        assert!((stats[1] as f64 - 0.35 * d * d).abs() < 1e-6, "{stats:?}");
        assert_eq!([stats[2], stats[3]], [0.0, 1.0]);
        let dpred = gpu.empty(&[4]).unwrap();
        let stats = k::silog_forward(gpu, &pred, &gt, &cfg, 2).unwrap();
        k::silog_backward(gpu, &pred, &gt, &stats, &upload(gpu, &[2], &[1.0, 1.0]), &cfg, &dpred, false).unwrap();
        let g = read(gpu, &dpred);
        assert_eq!([g[0], g[1], g[3]], [0.0; 3]);
        assert!(g[2] != 0.0);
        // A batch that does not split into its samples is refused.
        let e = k::silog_forward(gpu, &pred, &gt, &cfg, 3).err().unwrap().to_string();
        assert!(e.contains("3 samples"), "{e}");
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
        let cases: [(&[f64], Option<(&[f64], &[bool])>, [f64; 3]); 4] = [
            (&[0.3], Some((&[0.7], &[true])), [1.2, 1.2, 0.5]),
            (&[0.05, 0.4, 0.2], Some((&[0.02, 0.0, 0.5], &[true, false, true])), [0.4, 1.9, 0.9]),
            (&[0.6, 0.1], None, [1.2, 1.2, 0.5]),
            (&[0.6, 0.1], Some((&[0.3, 0.3], &[false, false])), [1.2, 1.2, 0.5]),
        ];
        for (ls, dense, w) in cases {
            let b = ls.len();
            let tls = upload(gpu, &[b], ls);
            // The dense SiLog's stats [4, b]: its losses, then valid pixels (none where the mask is off).
            let dense_t = dense.map(|(ld, m)| {
                let mut stats = ld.to_vec();
                stats.extend(m.iter().map(|&x| if x { 37.0 } else { 0.0 }));
                stats.extend(vec![0.0; 2 * b]);
                upload(gpu, &[4, b], &stats)
            });
            let d = dense_t.as_ref();
            let tw = upload(gpu, &[3], &w);
            let what = format!("loss_combine {ls:?} {dense:?}");
            let got = read(gpu, &k::loss_combine_forward(gpu, &tls, d, &tw).unwrap());
            assert_close(&what, &got, &[cpu::loss_combine_forward(ls, dense, w)], 1e-7, 1e-6);
            let g = read(gpu, &k::loss_combine_backward(gpu, &tls, d, &tw, &upload(gpu, &[1], &[1.0])).unwrap());
            let want = cpu::loss_combine_backward(ls, dense, w);
            assert_close(&format!("{what} backward"), &g, &want, 1e-6, 1e-5);
            // The CPU backward against central differences in every input: x = (ls, ld, w).
            let ld0: Vec<f64> = dense.map(|(ld, _)| ld.to_vec()).unwrap_or(vec![0.0; b]);
            let mut x = ls.to_vec();
            x.extend(&ld0);
            x.extend(w);
            let f = |x: &[f64]| {
                cpu::loss_combine_forward(
                    &x[..b],
                    dense.map(|(_, m)| (&x[b..2 * b], m)),
                    [x[2 * b], x[2 * b + 1], x[2 * b + 2]],
                )
            };
            let fd = finite_diff(&x, 1e-6, f);
            assert_close64(&format!("{what} fd"), &want, &fd, 1e-6, 1e-5);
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
        // Two samples of 32 pixels: sample 0 has dense depth, sample 1 (orchard) only sparse.
        let (b, per) = (2, 32);
        let n = b * per;
        let pred = depths(n, 11);
        let sparse: Vec<f64> =
            depths(n, 12).iter().enumerate().map(|(i, v)| if i % 3 == 0 { *v } else { 0.0 }).collect();
        let dense: Vec<f64> = depths(n, 13).iter().enumerate().map(|(i, v)| if i < per { *v } else { 0.0 }).collect();
        let mask = [true, false];
        let w0 = [1.2, 1.2, 0.5];
        let composite = |p: &[f64], w: &[f64]| {
            let part = |v: &[f64], s: usize| v[s * per..(s + 1) * per].to_vec();
            let ls: Vec<f64> = (0..b).map(|s| cpu::silog_forward(&cfg, &part(p, s), &part(&sparse, s))).collect();
            let ld: Vec<f64> = (0..b).map(|s| cpu::silog_forward(&cfg, &part(p, s), &part(&dense, s))).collect();
            cpu::loss_combine_forward(&ls, Some((&ld, &mask)), [w[0], w[1], w[2]])
        };
        let g = Graph::new(gpu);
        let weights = Param::new("loss_weights", upload(gpu, &[3], &w0));
        let pv = g.input(upload(gpu, &[b, per], &pred), true);
        let ls = g.silog(&pv, &upload(gpu, &[b, per], &sparse), &cfg).unwrap();
        let ld = g.silog(&pv, &upload(gpu, &[b, per], &dense), &cfg).unwrap();
        // Sample 1's dense map is empty: its zero valid-pixel count leaves it the alpha term alone.
        let total = g.loss_combine(&ls.loss, Some(&ld), &g.param(&weights)).unwrap();
        assert_close("total", &read(gpu, &total.value), &[composite(&pred, &w0)], 1e-6, 1e-5);
        let grads = g.backward(&total).unwrap();
        let dp = read(gpu, grads.get(&pv).unwrap());
        assert_close("d total / d pred", &dp, &finite_diff(&pred, 1e-5, |p| composite(p, &w0)), 1e-6, 1e-3);
        let dw = read(gpu, weights.grad.borrow().as_ref().unwrap());
        assert_close("d total / d weights", &dw, &finite_diff(&w0, 1e-6, |w| composite(&pred, w)), 1e-6, 1e-4);
    });
}
