//! Training samples: an image, its sparse depth, optionally dense depth, and the camera's focal
//! length, read from a KITTI-style tree (`odgpu synth` writes one) or from a manifest file.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::io::calib::KeyValues;

#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub image: PathBuf,
    /// Sparse depth, KITTI uint16 PNG (m x 256, 0 = none).
    pub sparse: PathBuf,
    /// Dense depth of the same format, for the dense (KITTI-role) datasets.
    pub dense: Option<PathBuf>,
    /// Focal length in pixels at the image's resolution.
    pub focal: f64,
}

impl Sample {
    /// The label a model is scored against under `supervision`: the dense depth where the
    /// dataset has it (and this sample does), else the sparse.
    pub fn label(&self, supervision: Supervision) -> &Path {
        match (supervision, &self.dense) {
            (Supervision::Dense, Some(d)) => d,
            _ => &self.sparse,
        }
    }
}

/// Whether a dataset supervises with dense depth too.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Supervision {
    /// Sparse + dense (the KITTI role).
    Dense,
    /// Sparse only (the orchard role).
    Sparse,
}

#[derive(Clone, Debug)]
pub struct Dataset {
    pub name: String,
    pub supervision: Supervision,
    pub samples: Vec<Sample>,
}

/// Where the layers of a KITTI-style sequence folder live.
pub const IMAGES: &str = "image_02/data";
pub const SPARSE: &str = "proj_depth/velodyne_raw/image_02";
pub const DENSE: &str = "proj_depth/stereo/image_02";

impl Dataset {
    /// The label `s`, one of this dataset's samples, is scored against (`Sample::label`).
    pub fn label_of<'s>(&self, s: &'s Sample) -> &'s Path {
        s.label(self.supervision)
    }

    /// Every sequence folder under `root` (or `root` itself) with `image_02/data`, sparse depth in
    /// `proj_depth/velodyne_raw/image_02` and, for `Supervision::Dense`, dense depth in
    /// `proj_depth/stereo/image_02`; the focal length from each sequence's calib_cam_to_cam.txt.
    /// A frame lacking a depth file is reported and left out; `skipped` counts them.
    pub fn from_kitti_tree(root: &Path, supervision: Supervision, skipped: &mut Vec<String>) -> Result<Dataset> {
        let mut seqs: Vec<PathBuf> = if root.join(IMAGES).is_dir() {
            vec![root.to_path_buf()]
        } else {
            std::fs::read_dir(root)
                .with_context(|| format!("cannot list {}", root.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join(IMAGES).is_dir())
                .collect()
        };
        seqs.sort();
        if seqs.is_empty() {
            bail!("{}: no sequence folders with {IMAGES}", root.display());
        }
        let mut samples = Vec::new();
        for seq in &seqs {
            let kv = KeyValues::read(&seq.join("calib_cam_to_cam.txt"))?;
            let focal = kv.mat3x4("P_rect_02")?.x_axis.x;
            let mut frames: Vec<PathBuf> = std::fs::read_dir(seq.join(IMAGES))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "png" || e == "jpg"))
                .collect();
            frames.sort();
            for image in frames {
                let name = image.file_stem().unwrap().to_string_lossy().to_string() + ".png";
                let sparse = seq.join(SPARSE).join(&name);
                let dense = seq.join(DENSE).join(&name);
                if !sparse.is_file() {
                    skipped.push(format!("{}: no sparse depth {}", image.display(), sparse.display()));
                    continue;
                }
                if supervision == Supervision::Dense && !dense.is_file() {
                    skipped.push(format!("{}: no dense depth {}", image.display(), dense.display()));
                    continue;
                }
                let dense = (supervision == Supervision::Dense).then_some(dense);
                samples.push(Sample { image, sparse, dense, focal });
            }
        }
        let name = root.file_name().unwrap_or_default().to_string_lossy().to_string();
        Ok(Dataset { name, supervision, samples })
    }

    /// A manifest: one sample per line, `IMAGE SPARSE DENSE|- FOCAL`, paths relative to the
    /// manifest's folder; `#` starts a comment. The dataset is dense when every line has DENSE.
    pub fn from_manifest(path: &Path) -> Result<Dataset> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let mut samples = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap().trim();
            if line.is_empty() {
                continue;
            }
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() != 4 {
                bail!("{}:{}: expected IMAGE SPARSE DENSE|- FOCAL, got {} fields", path.display(), i + 1, f.len());
            }
            let focal: f64 = f[3].parse().ok().filter(|v: &f64| *v > 0.0 && v.is_finite()).with_context(|| {
                format!("{}:{}: focal length '{}' is not a positive number", path.display(), i + 1, f[3])
            })?;
            samples.push(Sample {
                image: base.join(f[0]),
                sparse: base.join(f[1]),
                dense: (f[2] != "-").then(|| base.join(f[2])),
                focal,
            });
        }
        if samples.is_empty() {
            bail!("{}: no samples", path.display());
        }
        let dense = samples.iter().all(|s| s.dense.is_some());
        let name = path.file_stem().unwrap_or_default().to_string_lossy().to_string();
        Ok(Dataset { name, supervision: if dense { Supervision::Dense } else { Supervision::Sparse }, samples })
    }
}

/// f_mean: the mean focal length of every training sample's camera (the paper's mean canonical
/// camera). Labels map to it with D_mc = f_mean / f x D, predictions back with D = f / f_mean x D_mc.
pub fn mean_focal(datasets: &[Dataset]) -> Option<f64> {
    let all: Vec<f64> = datasets.iter().flat_map(|d| d.samples.iter().map(|s| s.focal)).collect();
    (!all.is_empty()).then(|| all.iter().sum::<f64>() / all.len() as f64)
}
