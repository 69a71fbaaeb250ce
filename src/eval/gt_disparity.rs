//! The paper's second table ("dense sparse ground truth disparity in meters"): how far stereo
//! depth is from projected LiDAR where both exist. Per image, over the pixels where both maps are
//! valid (d > 0, each under its optional range cap), e = dense - sparse and
//!   L1 = mean |e|,  MSE = mean e^2,  variance = mean e^2 - (mean e)^2;
//! then the minimum, maximum and average of each over the images.

use serde::{Deserialize, Serialize};

use crate::io::depth_files::DepthMap;

/// One image's figures.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GtDisparity {
    pub l1: f64,
    pub mse: f64,
    pub variance: f64,
    /// Pixels where both maps are valid.
    pub pixels: usize,
}

/// Range caps: a sparse (LiDAR) depth above `max_sparse`, or a dense (stereo) depth above
/// `max_dense`, is not counted (the paper's second experiment: 80 m and 120 m).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Caps {
    pub max_sparse: Option<f64>,
    pub max_dense: Option<f64>,
}

fn valid(d: f32, cap: Option<f64>) -> bool {
    d.is_finite() && d > 0.0 && cap.is_none_or(|c| d as f64 <= c)
}

/// The figures of `dense` against `sparse` (the same size); None when no pixel has both.
pub fn gt_disparity(dense: &DepthMap, sparse: &DepthMap, caps: Caps) -> Option<GtDisparity> {
    assert_eq!((dense.width, dense.height), (sparse.width, sparse.height), "gt_disparity: sizes differ");
    let (mut n, mut s1, mut sa, mut s2) = (0usize, 0.0, 0.0, 0.0);
    for (&d, &s) in dense.data.iter().zip(&sparse.data) {
        if valid(d, caps.max_dense) && valid(s, caps.max_sparse) {
            let e = d as f64 - s as f64;
            n += 1;
            s1 += e;
            sa += e.abs();
            s2 += e * e;
        }
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    Some(GtDisparity { l1: sa / nf, mse: s2 / nf, variance: (s2 / nf - (s1 / nf).powi(2)).max(0.0), pixels: n })
}

/// Minimum, maximum and average of one figure over the images.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    pub min: f64,
    pub max: f64,
    pub average: f64,
}

impl Spread {
    fn of(v: impl Iterator<Item = f64> + Clone) -> Spread {
        let n = v.clone().count().max(1) as f64;
        Spread {
            min: v.clone().fold(f64::INFINITY, f64::min),
            max: v.clone().fold(f64::NEG_INFINITY, f64::max),
            average: v.sum::<f64>() / n,
        }
    }
}

/// The table: each figure's spread over the images.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GtDisparityTable {
    pub l1: Spread,
    pub mse: Spread,
    pub variance: Spread,
    pub images: usize,
}

/// The table over `images` (at least one).
pub fn summarise(images: &[GtDisparity]) -> GtDisparityTable {
    GtDisparityTable {
        l1: Spread::of(images.iter().map(|g| g.l1)),
        mse: Spread::of(images.iter().map(|g| g.mse)),
        variance: Spread::of(images.iter().map(|g| g.variance)),
        images: images.len(),
    }
}

impl GtDisparityTable {
    /// The paper's three rows (minimum, maximum, average) under L1, MSE and variance.
    pub fn render(&self) -> String {
        let mut s = format!("{:<8} {:>10} {:>12} {:>12}\n", "d > 0", "L1", "MSE", "Variance");
        let rows: [(&str, fn(&Spread) -> f64); 3] =
            [("Minimum", |x| x.min), ("Maximum", |x| x.max), ("Average", |x| x.average)];
        for (name, f) in rows {
            s.push_str(&format!(
                "{name:<8} {:>10.4} {:>12.4} {:>12.4}\n",
                f(&self.l1),
                f(&self.mse),
                f(&self.variance)
            ));
        }
        s
    }
}
