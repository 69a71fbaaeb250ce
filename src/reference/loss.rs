//! CPU twin of shaders/loss.wgsl.

use crate::kernels::loss::{SilogConfig, SilogVariant};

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
pub fn silog_forward(cfg: &SilogConfig, pred: &[f64], gt: &[f64]) -> f64 {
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

pub fn silog_backward(cfg: &SilogConfig, pred: &[f64], gt: &[f64], dloss: f64) -> Vec<f64> {
    let (n, sd, _) = sums(cfg, pred, gt);
    let loss = silog_forward(cfg, pred, gt);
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

/// CPU twin of loss_combine_forward: the batch mean of each sample's total, where `dense` holds
/// each sample's dense loss and whether it has dense depth.
pub fn loss_combine_forward(ls: &[f64], dense: Option<(&[f64], &[bool])>, w: [f64; 3]) -> f64 {
    let total: f64 = (0..ls.len())
        .map(|b| match dense {
            Some((ld, mask)) if mask[b] => {
                let r = (ls[b] - ld[b]) / (ls[b] + ld[b] + 1e-6);
                w[0] * ls[b] + w[1] * ld[b] + w[2] * r * r
            }
            _ => w[0] * ls[b],
        })
        .sum();
    total / ls.len() as f64
}

/// CPU twin of loss_combine_backward for dL = 1: [dls_b..., dld_b..., dalpha, dbeta, dgamma].
pub fn loss_combine_backward(ls: &[f64], dense: Option<(&[f64], &[bool])>, w: [f64; 3]) -> Vec<f64> {
    let s = ls.len();
    let k = 1.0 / s as f64;
    let mut g = vec![0.0; 2 * s + 3];
    for b in 0..s {
        g[2 * s] += k * ls[b];
        match dense {
            Some((ld, mask)) if mask[b] => {
                let sum = ls[b] + ld[b] + 1e-6;
                let r = (ls[b] - ld[b]) / sum;
                g[b] = k * (w[0] + w[2] * 2.0 * r * (2.0 * ld[b] + 1e-6) / (sum * sum));
                g[s + b] = k * (w[1] - w[2] * 2.0 * r * (2.0 * ls[b] + 1e-6) / (sum * sum));
                g[2 * s + 1] += k * ld[b];
                g[2 * s + 2] += k * r * r;
            }
            _ => g[b] = k * w[0],
        }
    }
    g
}
