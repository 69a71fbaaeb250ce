//! CPU twin of shaders/loss.wgsl.

use crate::kernels::loss::{CombineRule, SilogConfig, SilogVariant};

fn valid(cfg: &SilogConfig, g: f64, p: f64) -> bool {
    g.is_finite() && g >= cfg.min_depth as f64 && g <= cfg.max_depth as f64 && p > 0.0 && p.is_finite()
}

fn sums(cfg: &SilogConfig, pred: &[f64], gt: &[f64]) -> (f64, f64, f64) {
    let (mut n, mut sd, mut sd2) = (0.0, 0.0, 0.0);
    for (&p, &g) in pred.iter().zip(gt) {
        if valid(cfg, g, p) {
            let d = p.ln() - g.ln();
            n += 1.0;
            sd += d;
            sd2 += d * d;
        }
    }
    (n, sd, sd2)
}

/// One sample's loss; NaN when any prediction is not finite (the shader's divergence signal).
pub fn silog_forward(pred: &[f64], gt: &[f64], cfg: &SilogConfig) -> f64 {
    if pred.iter().any(|p| !p.is_finite()) {
        return f64::NAN;
    }
    let (n, sd, sd2) = sums(cfg, pred, gt);
    let l = cfg.lambda as f64;
    if n == 0.0 {
        return 0.0;
    }
    match cfg.variant {
        SilogVariant::Paper => sd2 / (2.0 * n) - l * sd * sd / (2.0 * n * n),
        SilogVariant::Sqrt => (sd2 / n - l * (sd / n).powi(2)).max(0.0).sqrt(),
    }
}

/// One sample's dL/dpred times the upstream `dloss`.
pub fn silog_backward(pred: &[f64], gt: &[f64], dloss: f64, cfg: &SilogConfig) -> Vec<f64> {
    let (n, sd, _) = sums(cfg, pred, gt);
    let loss = silog_forward(pred, gt, cfg);
    let l = cfg.lambda as f64;
    pred.iter()
        .zip(gt)
        .map(|(&p, &g)| {
            if n == 0.0 || !valid(cfg, g, p) {
                return 0.0;
            }
            let d = p.ln() - g.ln();
            let dd = match cfg.variant {
                SilogVariant::Paper => d / n - l * sd / (n * n),
                SilogVariant::Sqrt if loss > 0.0 => (d / n - l * sd / (n * n)) / loss,
                SilogVariant::Sqrt => 0.0,
            };
            dloss * dd / p
        })
        .collect()
}

/// The factor and offset of a term weighted by `w` under `rule`.
fn term(rule: CombineRule, w: f64) -> (f64, f64) {
    match rule {
        CombineRule::Weights => (w, 0.0),
        CombineRule::Uncertainty => ((-w).exp(), w),
    }
}

/// The (sparse, dense) losses L_con compares for sample `b`, if it has the term: the capped pair
/// where there is one, else ls and ld where the sample has dense depth.
fn con_pair(b: usize, ls: &[f64], dense: Option<(&[f64], &[bool])>, con: Option<Capped>) -> Option<(f64, f64)> {
    let has_dense = dense.is_some_and(|(_, m)| m[b]);
    match con {
        Some((cs, cd, present)) => (has_dense && present[b]).then(|| (cs[b], cd[b])),
        None => has_dense.then(|| (ls[b], dense.unwrap().0[b])),
    }
}

/// The range-capped sparse and dense losses L_con is computed from, and which samples have
/// valid pixels in both.
pub type Capped<'a> = (&'a [f64], &'a [f64], &'a [bool]);

/// CPU twin of loss_combine_forward: the batch mean of each sample's total, where `dense` holds
/// each sample's dense loss and whether it has dense depth, and `con` the capped pair.
pub fn loss_combine_forward(
    ls: &[f64],
    dense: Option<(&[f64], &[bool])>,
    con: Option<Capped>,
    w: [f64; 3],
    rule: CombineRule,
) -> f64 {
    let t = w.map(|x| term(rule, x));
    let total: f64 = (0..ls.len())
        .map(|b| {
            let mut l = t[0].0 * ls[b] + t[0].1;
            if let Some((ld, mask)) = dense {
                if mask[b] {
                    l += t[1].0 * ld[b] + t[1].1;
                }
            }
            if let Some((cs, cd)) = con_pair(b, ls, dense, con) {
                let r = (cs - cd) / (cs + cd + 1e-6);
                l += t[2].0 * r * r + t[2].1;
            }
            l
        })
        .sum();
    total / ls.len() as f64
}

/// CPU twin of loss_combine_backward for dL = 1: [dls_b..., dld_b..., dcon_s_b..., dcon_d_b...,
/// dw0, dw1, dw2] (uncapped, the con slots hold the ratio term's parts of dls and dld).
pub fn loss_combine_backward(
    ls: &[f64],
    dense: Option<(&[f64], &[bool])>,
    con: Option<Capped>,
    w: [f64; 3],
    rule: CombineRule,
) -> Vec<f64> {
    let s = ls.len();
    let k = 1.0 / s as f64;
    let f = w.map(|x| term(rule, x).0);
    // d(f_i L + offset_i)/dw_i.
    let dw = |i: usize, l: f64| match rule {
        CombineRule::Weights => l,
        CombineRule::Uncertainty => 1.0 - f[i] * l,
    };
    let mut g = vec![0.0; 4 * s + 3];
    for b in 0..s {
        g[b] = k * f[0];
        g[4 * s] += k * dw(0, ls[b]);
        if let Some((ld, mask)) = dense {
            if mask[b] {
                g[s + b] = k * f[1];
                g[4 * s + 1] += k * dw(1, ld[b]);
            }
        }
        if let Some((cs, cd)) = con_pair(b, ls, dense, con) {
            let sum = cs + cd + 1e-6;
            let r = (cs - cd) / sum;
            g[2 * s + b] = k * f[2] * 2.0 * r * (2.0 * cd + 1e-6) / (sum * sum);
            g[3 * s + b] = -k * f[2] * 2.0 * r * (2.0 * cs + 1e-6) / (sum * sum);
            g[4 * s + 2] += k * dw(2, r * r);
        }
    }
    g
}
