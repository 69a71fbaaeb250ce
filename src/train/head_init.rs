//! Where a fresh head's output starts. `nn.Conv2d`'s default init leaves the last conv's output
//! near 0, so sigmoid x max_depth starts every pixel near max_depth / 2 (40 m at 80 m): several
//! times the depth of a street or an orchard scene, and the first epoch goes to pulling that
//! global scale in. Setting that conv's bias to the logit of the training labels' geometric mean
//! starts the head at the right scale, so the steps go to the structure instead.

use anyhow::Result;

use crate::data::dataset::{Dataset, Supervision};
use crate::io::depth_files::read_png16;

/// The name of the bias that sets a fresh head's output scale (the last conv before the sigmoid).
pub const OUTPUT_BIAS: &str = "depth_head.scratch.output_conv2.2.bias";

/// How many labels the geometric mean reads at most, spread evenly over the training samples.
const SAMPLES: usize = 32;

/// The geometric mean of the training labels in the mean canonical camera (as the loss sees
/// them: D x f_mean / f, over 0 < D_mc < max_depth), each sample's log-mean weighted alike so
/// that dense labels do not outvote sparse ones. Reads the dense label where a sample has one,
/// else the sparse one. `None` when no label has a valid pixel.
pub fn label_geometric_mean(sets: &[Dataset], f_mean: f64, max_depth: f64) -> Result<Option<f64>> {
    let all: Vec<_> = sets.iter().flat_map(|s| s.samples.iter()).collect();
    if all.is_empty() {
        return Ok(None);
    }
    let picks = SAMPLES.min(all.len());
    let mut logs = Vec::with_capacity(picks);
    for k in 0..picks {
        let s = all[k * all.len() / picks];
        let path = s.label(Supervision::Dense);
        let map = read_png16(path)?;
        let to_canonical = f_mean / s.focal;
        let (sum, n) = map
            .data
            .iter()
            .map(|&v| v as f64 * to_canonical)
            .filter(|&v| v > 0.0 && v < max_depth)
            .fold((0.0, 0usize), |(s, n), v| (s + v.ln(), n + 1));
        if n > 0 {
            logs.push(sum / n as f64);
        }
    }
    if logs.is_empty() {
        return Ok(None);
    }
    Ok(Some((logs.iter().sum::<f64>() / logs.len() as f64).exp()))
}

/// The bias that makes sigmoid(bias) x max_depth equal `depth` for a zero conv input.
pub fn output_bias(depth: f64, max_depth: f64) -> f32 {
    let p = (depth / max_depth).clamp(1e-4, 1.0 - 1e-4);
    (p / (1.0 - p)).ln() as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::{Sample, Supervision};
    use crate::io::depth_files::{write_png16, DepthMap};

    /// A dense sample at 10 m (focal 100) and a sparse one at 2 m (focal 200) with f_mean 150 are
    /// 15 m and 1.5 m canonical: sqrt(15 x 1.5) = 4.743 m, each sample weighted alike though the
    /// dense one has 4x the pixels; pixels past max_depth and holes do not count.
    #[test]
    fn label_geometric_mean_weights_each_sample_alike_in_the_canonical_camera() {
        let dir = std::env::temp_dir().join(format!("odgpu-head-init-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let map = |vals: Vec<f32>| DepthMap { width: vals.len(), height: 1, data: vals };
        let dense = dir.join("dense.png");
        let sparse = dir.join("sparse.png");
        write_png16(&dense, &map(vec![10.0, 10.0, 10.0, 10.0, 0.0, 70.0])).unwrap();
        write_png16(&sparse, &map(vec![0.0, 2.0, 0.0, 0.0])).unwrap();
        let sample = |sparse: &std::path::Path, dense: Option<&std::path::Path>, focal| Sample {
            image: dir.join("unused.png"),
            sparse: sparse.to_path_buf(),
            dense: dense.map(|d| d.to_path_buf()),
            focal,
        };
        let sets = [
            Dataset {
                name: "a".into(),
                supervision: Supervision::Dense,
                samples: vec![sample(&sparse, Some(&dense), 100.0)],
            },
            Dataset { name: "b".into(), supervision: Supervision::Sparse, samples: vec![sample(&sparse, None, 200.0)] },
        ];
        let g = label_geometric_mean(&sets, 150.0, 80.0).unwrap().unwrap();
        assert!((g - (15.0f64 * 1.5).sqrt()).abs() < 1e-3, "{g}");
        let none = [Dataset {
            name: "c".into(),
            supervision: Supervision::Sparse,
            samples: vec![sample(&dir.join("zeros.png"), None, 100.0)],
        }];
        write_png16(&dir.join("zeros.png"), &map(vec![0.0; 3])).unwrap();
        assert_eq!(label_geometric_mean(&none, 150.0, 80.0).unwrap(), None);
        let missing = [Dataset {
            name: "d".into(),
            supervision: Supervision::Sparse,
            samples: vec![sample(&dir.join("nope.png"), None, 100.0)],
        }];
        let err = format!("{:#}", label_geometric_mean(&missing, 150.0, 80.0).unwrap_err());
        assert!(err.contains("nope.png"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn output_bias_inverts_the_sigmoid() {
        for (d, m) in [(5.0, 80.0), (40.0, 80.0), (70.0, 80.0), (0.5, 10.0)] {
            let b = output_bias(d, m) as f64;
            let back = m / (1.0 + (-b).exp());
            assert!((back - d).abs() < 1e-4 * m, "{d} {m}: {back}");
        }
        assert_eq!(output_bias(40.0, 80.0), 0.0);
    }
}
