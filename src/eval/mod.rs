//! Depth metrics as data-formats.md defines them (the KITTI / DAv2 / monodepth2 conventions):
//! over valid ground-truth pixels (min_depth <= gt <= max_depth, inside the crop), predictions
//! clipped to [min_depth, max_depth], per image, then averaged over images.

pub mod gt_disparity;
pub mod regions;

use serde::{Deserialize, Serialize};

use crate::io::depth_files::DepthMap;

/// Evaluation crops of the KITTI Eigen split.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Crop {
    None,
    /// Garg et al.: rows [0.40810811 H, 0.99189189 H), cols [0.03594771 W, 0.96405229 W).
    Garg,
    /// Eigen et al.: rows [0.3324324 H, 0.91351351 H), the same columns.
    Eigen,
}

impl std::str::FromStr for Crop {
    type Err = String;
    fn from_str(s: &str) -> Result<Crop, String> {
        match s {
            "none" => Ok(Crop::None),
            "garg" => Ok(Crop::Garg),
            "eigen" => Ok(Crop::Eigen),
            _ => Err(format!("unknown crop '{s}': choose none, garg or eigen")),
        }
    }
}

impl Crop {
    /// (row0, row1, col0, col1) of the evaluated window (int casts, as the reference code).
    pub fn window(self, h: usize, w: usize) -> (usize, usize, usize, usize) {
        let (hf, wf) = (h as f64, w as f64);
        let cols = ((0.03594771 * wf) as usize, (0.96405229 * wf) as usize);
        match self {
            Crop::None => (0, h, 0, w),
            Crop::Garg => ((0.40810811 * hf) as usize, (0.99189189 * hf) as usize, cols.0, cols.1),
            Crop::Eigen => ((0.3324324 * hf) as usize, (0.91351351 * hf) as usize, cols.0, cols.1),
        }
    }
}

/// One image's (or an average's) metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub d1: f64,
    pub d2: f64,
    pub d3: f64,
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    pub rmse_log: f64,
    pub log10: f64,
    /// sqrt(mean(e^2) - mean(e)^2), e = ln p - ln g (BTS reports 100 x this).
    pub silog: f64,
}

impl Metrics {
    pub const NAMES: [&'static str; 9] = ["d1", "d2", "d3", "abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "silog"];

    pub fn values(&self) -> [f64; 9] {
        [self.d1, self.d2, self.d3, self.abs_rel, self.sq_rel, self.rmse, self.rmse_log, self.log10, self.silog]
    }

    /// The mean of `n` images from the sums of their values (in `NAMES` order); all zeros for
    /// none, as `mean`.
    pub fn from_sums(sums: &[f64], n: f64) -> Metrics {
        let v: Vec<f64> = sums.iter().map(|s| s / n.max(1.0)).collect();
        Metrics {
            d1: v[0],
            d2: v[1],
            d3: v[2],
            abs_rel: v[3],
            sq_rel: v[4],
            rmse: v[5],
            rmse_log: v[6],
            log10: v[7],
            silog: v[8],
        }
    }

    /// The mean over images.
    pub fn mean(all: &[Metrics]) -> Metrics {
        let n = all.len().max(1) as f64;
        let mut v = [0.0; 9];
        for m in all {
            for (a, b) in v.iter_mut().zip(m.values()) {
                *a += b / n;
            }
        }
        Metrics {
            d1: v[0],
            d2: v[1],
            d3: v[2],
            abs_rel: v[3],
            sq_rel: v[4],
            rmse: v[5],
            rmse_log: v[6],
            log10: v[7],
            silog: v[8],
        }
    }
}

/// Metrics of `pred` against `gt` (same size), None when no pixel is valid.
pub fn evaluate(pred: &DepthMap, gt: &DepthMap, min_depth: f64, max_depth: f64, crop: Crop) -> Option<Metrics> {
    assert_eq!((pred.width, pred.height), (gt.width, gt.height), "evaluate: sizes differ");
    let (r0, r1, c0, c1) = crop.window(gt.height, gt.width);
    let (mut n, mut t1, mut t2, mut t3) = (0usize, 0usize, 0usize, 0usize);
    let (mut abs_rel, mut sq_rel, mut se, mut sle, mut l10, mut e_sum, mut e2_sum) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for y in r0..r1 {
        for x in c0..c1 {
            let i = y * gt.width + x;
            let g = gt.data[i] as f64;
            if !(g.is_finite() && g >= min_depth && g <= max_depth && g > 0.0) {
                continue;
            }
            let p = (pred.data[i] as f64).clamp(min_depth, max_depth);
            let p = if p.is_finite() { p } else { max_depth };
            n += 1;
            let ratio = (p / g).max(g / p);
            t1 += (ratio < 1.25) as usize;
            t2 += (ratio < 1.25 * 1.25) as usize;
            t3 += (ratio < 1.25 * 1.25 * 1.25) as usize;
            abs_rel += (p - g).abs() / g;
            sq_rel += (p - g) * (p - g) / g;
            se += (p - g) * (p - g);
            let e = p.ln() - g.ln();
            sle += e * e;
            l10 += (p.log10() - g.log10()).abs();
            e_sum += e;
            e2_sum += e * e;
        }
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    Some(Metrics {
        d1: t1 as f64 / nf,
        d2: t2 as f64 / nf,
        d3: t3 as f64 / nf,
        abs_rel: abs_rel / nf,
        sq_rel: sq_rel / nf,
        rmse: (se / nf).sqrt(),
        rmse_log: (sle / nf).sqrt(),
        log10: l10 / nf,
        silog: (e2_sum / nf - (e_sum / nf).powi(2)).max(0.0).sqrt(),
    })
}

/// The terminal table (the paper's Table 1 columns first).
pub fn table(rows: &[(String, Metrics)]) -> String {
    let w = rows.iter().map(|(n, _)| n.len()).max().unwrap_or(0).max(12);
    let mut s = format!(
        "{:<w$} {:>7} {:>7} {:>7} {:>8} {:>8} {:>8} {:>9} {:>7} {:>7}\n",
        "", "d1", "d2", "d3", "AbsRel", "SqRel", "RMSE", "RMSE_log", "log10", "SiLog"
    );
    for (name, m) in rows {
        s.push_str(&format!(
            "{:<w$} {:>7.4} {:>7.4} {:>7.4} {:>8.4} {:>8.4} {:>8.3} {:>9.4} {:>7.4} {:>7.4}\n",
            name, m.d1, m.d2, m.d3, m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.log10, m.silog
        ));
    }
    s
}
