//! shaders/loss.wgsl against reference::loss.

use odgpu::kernels::loss::{self as k, CombineRule, SilogConfig, SilogVariant};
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
                    (0..samples).map(|b| cpu::silog_forward(&sample(&pred, b), &sample(&gt, b), &cfg)).collect();
                let what = format!("silog_forward {variant:?} {samples}x{per}");
                assert_close(&what, &got[..samples], &want, 1e-5, 1e-4);
                let upstream: Vec<f64> = (0..samples).map(|b| 0.7 - 0.4 * b as f64).collect();
                let dloss = upload(gpu, &[samples], &upstream);
                let dpred = gpu.empty(&[n]).unwrap();
                k::silog_backward(gpu, &tp, &tg, &stats, &dloss, &cfg, &dpred, false).unwrap();
                let want: Vec<f64> = (0..samples)
                    .flat_map(|b| cpu::silog_backward(&sample(&pred, b), &sample(&gt, b), upstream[b], &cfg))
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
            assert!(cpu::silog_forward(&pred[300..600], &gt[300..600], &cfg).is_nan());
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
        let fd = finite_diff(&pred, 1e-6, |p| cpu::silog_forward(p, &gt, &cfg));
        assert_close64(&format!("silog {variant:?}"), &cpu::silog_backward(&pred, &gt, 1.0, &cfg), &fd, 1e-8, 1e-5);
    }
}

/// The stats [4, b] of a SiLog term: its losses, then valid pixels (none where `valid` is off).
fn stats_of(gpu: &odgpu::gpu::Gpu, loss: &[f64], valid: &[bool]) -> odgpu::gpu::Tensor {
    let b = loss.len();
    let mut stats = loss.to_vec();
    stats.extend(valid.iter().map(|&x| if x { 37.0 } else { 0.0 }));
    stats.extend(vec![0.0; 2 * b]);
    upload(gpu, &[4, b], &stats)
}

#[test]
fn loss_combine_matches_reference_and_finite_differences() {
    with_gpu(|gpu| {
        type Case<'a> = (&'a [f64], Option<(&'a [f64], &'a [bool])>, Option<cpu::Capped<'a>>, [f64; 3]);
        let cases: [Case; 6] = [
            (&[0.3], Some((&[0.7], &[true])), None, [1.2, 1.2, 0.5]),
            (&[0.05, 0.4, 0.2], Some((&[0.02, 0.0, 0.5], &[true, false, true])), None, [0.4, 1.9, 0.9]),
            (&[0.6, 0.1], None, None, [1.2, 1.2, 0.5]),
            (&[0.6, 0.1], Some((&[0.3, 0.3], &[false, false])), None, [1.2, 1.2, 0.5]),
            // L_con from range-capped terms; sample 1 has no capped pixel, sample 2 no dense depth.
            (
                &[0.3, 0.5, 0.2],
                Some((&[0.7, 0.1, 0.0], &[true, true, false])),
                Some((&[0.25, 0.0, 0.4], &[0.5, 0.2, 0.3], &[true, false, true])),
                [1.2, 1.2, 0.5],
            ),
            (&[0.3], Some((&[0.7], &[true])), Some((&[0.1], &[0.9], &[true])), [0.4, 1.9, 0.9]),
        ];
        // The uncertainty rule takes log variances, negative ones too.
        let rules = [(CombineRule::Weights, [0.0; 3]), (CombineRule::Uncertainty, [-1.5, 0.2, 0.6])];
        for ((ls, dense, con, w), (rule, shift)) in cases.iter().flat_map(|c| rules.iter().map(move |r| (*c, *r))) {
            let w = if rule == CombineRule::Weights { w } else { [w[0] + shift[0], w[1] + shift[1], w[2] + shift[2]] };
            let b = ls.len();
            let tls = upload(gpu, &[b], ls);
            let dense_t = dense.map(|(ld, m)| stats_of(gpu, ld, m));
            let con_t = con.map(|(cs, cd, m)| (stats_of(gpu, cs, m), stats_of(gpu, cd, m)));
            let x = k::CombineInputs {
                ls: &tls,
                dense_stats: dense_t.as_ref(),
                con_stats: con_t.as_ref().map(|(s, d)| (s, d)),
            };
            let tw = upload(gpu, &[3], &w);
            let what = format!("loss_combine {rule:?} {ls:?} {dense:?} {con:?} {w:?}");
            let got = read(gpu, &k::loss_combine_forward(gpu, &x, &tw, rule).unwrap());
            assert_close(&what, &got, &[cpu::loss_combine_forward(ls, dense, con, w, rule)], 1e-7, 1e-6);
            let one = upload(gpu, &[1], &[1.0]);
            let g = read(gpu, &k::loss_combine_backward(gpu, &x, &tw, rule, &one).unwrap());
            let want = cpu::loss_combine_backward(ls, dense, con, w, rule);
            assert_close(&format!("{what} backward"), &g, &want, 1e-6, 1e-5);
            // The CPU backward against central differences in every input: x = (ls, ld, [cs, cd,]
            // w); uncapped, the ratio term's slots add to dls and dld.
            let ld0: Vec<f64> = dense.map(|(ld, _)| ld.to_vec()).unwrap_or(vec![0.0; b]);
            let mut x = ls.to_vec();
            x.extend(&ld0);
            let analytic: Vec<f64> = match con {
                Some((cs, cd, _)) => {
                    x.extend(cs.iter().chain(cd.iter()));
                    want.clone()
                }
                None => {
                    let mut t: Vec<f64> = (0..2 * b).map(|i| want[i] + want[2 * b + i]).collect();
                    t.extend(&want[4 * b..]);
                    t
                }
            };
            x.extend(w);
            let f = |x: &[f64]| {
                let n = x.len();
                let capped = con.map(|(_, _, m)| (&x[2 * b..3 * b], &x[3 * b..4 * b], m));
                cpu::loss_combine_forward(
                    &x[..b],
                    dense.map(|(_, m)| (&x[b..2 * b], m)),
                    capped,
                    [x[n - 3], x[n - 2], x[n - 1]],
                    rule,
                )
            };
            let fd = finite_diff(&x, 1e-6, f);
            assert_close64(&format!("{what} fd"), &analytic, &fd, 1e-6, 1e-5);
        }
        // Kendall's rule by hand: one sparse-only sample, s = (0.5, *, *): exp(-0.5) 0.3 + 0.5.
        let (l1, s0) = (upload(gpu, &[1], &[0.3]), upload(gpu, &[3], &[0.5, 9.0, 9.0]));
        let x = k::CombineInputs { ls: &l1, dense_stats: None, con_stats: None };
        let got = read(gpu, &k::loss_combine_forward(gpu, &x, &s0, CombineRule::Uncertainty).unwrap());
        assert_close("uncertainty by hand", &got, &[(-0.5f64).exp() * 0.3 + 0.5], 1e-7, 1e-6);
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
        // Uncapped, and L_con from the terms over labels up to 12 m (about half of them).
        for cap in [None, Some(12.0f32)] {
            let capped_cfg = cap.map(|c| SilogConfig { max_depth: c, ..cfg });
            let composite = |p: &[f64], w: &[f64]| {
                let part = |v: &[f64], s: usize| v[s * per..(s + 1) * per].to_vec();
                let loss = |c: &SilogConfig, gt: &[f64]| -> Vec<f64> {
                    (0..b).map(|s| cpu::silog_forward(&part(p, s), &part(gt, s), c)).collect()
                };
                let (ls, ld) = (loss(&cfg, &sparse), loss(&cfg, &dense));
                let w = [w[0], w[1], w[2]];
                let Some(cc) = capped_cfg else {
                    return cpu::loss_combine_forward(&ls, Some((&ld, &mask)), None, w, CombineRule::Weights);
                };
                let (cs, cd) = (loss(&cc, &sparse), loss(&cc, &dense));
                let any = |gt: &[f64], s: usize| part(gt, s).iter().any(|&g| g >= 1e-3 && g <= cc.max_depth as f64);
                let present: Vec<bool> = (0..b).map(|s| any(&sparse, s) && any(&dense, s)).collect();
                assert!(present[0] && !present[1]);
                cpu::loss_combine_forward(&ls, Some((&ld, &mask)), Some((&cs, &cd, &present)), w, CombineRule::Weights)
            };
            let g = Graph::new(gpu);
            let weights = Param::new("loss_weights", upload(gpu, &[3], &w0));
            let pv = g.input(upload(gpu, &[b, per], &pred), true);
            let (sp, de) = (upload(gpu, &[b, per], &sparse), upload(gpu, &[b, per], &dense));
            let ls = g.silog(&pv, &sp, &cfg).unwrap();
            let ld = g.silog(&pv, &de, &cfg).unwrap();
            let con = capped_cfg.map(|cc| (g.silog(&pv, &sp, &cc).unwrap(), g.silog(&pv, &de, &cc).unwrap()));
            // Sample 1's dense map is empty: its zero valid-pixel count leaves it the alpha term alone.
            let total = g
                .loss_combine(
                    &ls.loss,
                    Some(&ld),
                    con.as_ref().map(|(s, d)| (s, d)),
                    &g.param(&weights),
                    CombineRule::Weights,
                )
                .unwrap();
            let what = format!("cap {cap:?}");
            assert_close(&format!("{what} total"), &read(gpu, &total.value), &[composite(&pred, &w0)], 1e-6, 1e-5);
            let grads = g.backward(&total).unwrap();
            let dp = read(gpu, grads.get(&pv).unwrap());
            let fd = finite_diff(&pred, 1e-5, |p| composite(p, &w0));
            assert_close(&format!("{what} d total / d pred"), &dp, &fd, 1e-6, 1e-3);
            let dw = read(gpu, weights.grad.borrow().as_ref().unwrap());
            let fd = finite_diff(&w0, 1e-6, |w| composite(&pred, w));
            assert_close(&format!("{what} d total / d weights"), &dw, &fd, 1e-6, 1e-4);
        }
    });
}
