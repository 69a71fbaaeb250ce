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

pub fn silog_forward(cfg: &SilogConfig, pred: &[f64], gt: &[f64]) -> f64 {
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

/// CPU twin of loss_combine_forward.
pub fn loss_combine_forward(ls: f64, ld: Option<f64>, w: [f64; 3]) -> f64 {
    match ld {
        None => w[0] * ls,
        Some(ld) => {
            let r = (ls - ld) / (ls + ld + 1e-6);
            w[0] * ls + w[1] * ld + w[2] * r * r
        }
    }
}

/// CPU twin of loss_combine_backward: [dls, dld, dalpha, dbeta, dgamma] for dL = 1.
pub fn loss_combine_backward(ls: f64, ld: Option<f64>, w: [f64; 3]) -> [f64; 5] {
    match ld {
        None => [w[0], 0.0, ls, 0.0, 0.0],
        Some(ld) => {
            let s = ls + ld + 1e-6;
            let r = (ls - ld) / s;
            [
                w[0] + w[2] * 2.0 * r * (2.0 * ld + 1e-6) / (s * s),
                w[1] - w[2] * 2.0 * r * (2.0 * ls + 1e-6) / (s * s),
                ls,
                ld,
                r * r,
            ]
        }
    }
}
