//! What a training run is told: the config (`TrainConfig`, written to the run folder's
//! config.json), its loss, augmentation, learning-rate schedule and data listings.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::data::augment::Augment;
use crate::data::dataset::{Dataset, Supervision};
use crate::kernels::loss::{CombineRule, SilogConfig, SilogVariant};

/// What a run is supervised by: the arms of the paper's ablation and the control it did not run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum LossKind {
    /// alpha L_silog(sparse) + beta L_silog(dense) + gamma L_con (the paper's method).
    #[serde(rename = "consistency")]
    Consistency,
    /// SiLog on the LiDAR points alone in every domain, the stereo maps unused (the paper's
    /// baseline, "SiLog" in its Table 1).
    #[serde(rename = "sparse")]
    Sparse,
    /// SiLog on the LiDAR points plus SiLog on the stereo maps where a sample has them, no L_con:
    /// the control that separates the gain of the stereo maps from that of L_con. Saved runs of
    /// odgpu before the rename call it "silog".
    #[serde(rename = "sparse+dense", alias = "silog")]
    SparseDense,
}

impl LossKind {
    /// The names `--loss` and the demo's arms use.
    pub const NAMES: [&'static str; 3] = ["sparse", "sparse+dense", "consistency"];

    /// The kind a `--loss` name means; the old name `silog` is refused with what it became,
    /// since the paper's "SiLog" is the sparse arm and odgpu's was the sparse+dense one.
    pub fn parse(name: &str) -> Result<LossKind> {
        match name {
            "sparse" => Ok(LossKind::Sparse),
            "sparse+dense" => Ok(LossKind::SparseDense),
            "consistency" => Ok(LossKind::Consistency),
            "silog" => bail!(
                "--loss silog is now two names: `sparse` trains on the LiDAR points alone (the paper's SiLog \
                 baseline), `sparse+dense` on the points and the stereo maps (what --loss silog trained)"
            ),
            _ => bail!("--loss {name:?}: the losses are {}", LossKind::NAMES.join(", ")),
        }
    }

    /// The name `--loss` takes for it.
    pub fn name(self) -> &'static str {
        match self {
            LossKind::Sparse => "sparse",
            LossKind::SparseDense => "sparse+dense",
            LossKind::Consistency => "consistency",
        }
    }
}

/// Which SiLog formula the training losses use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SilogForm {
    /// The paper's: sum(d^2)/(2N) - 0.3 sum(d)^2/(2N^2).
    #[default]
    Paper,
    /// Depth Anything V2's: sqrt(mean(d^2) - 0.5 mean(d)^2).
    Dav2,
}

impl SilogForm {
    pub fn config(self, max_depth: f32) -> SilogConfig {
        let (variant, lambda) = match self {
            SilogForm::Paper => (SilogVariant::Paper, 0.3),
            SilogForm::Dav2 => (SilogVariant::Sqrt, 0.5),
        };
        SilogConfig { variant, lambda, min_depth: 1e-3, max_depth }
    }
}

/// The training augmentation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AugmentMode {
    /// Random resize in [0.85, 1.15], random crop, random flip.
    #[default]
    Paper,
    /// None: the centre crop of each image as it is (pre-cropped data, parity checks).
    None,
}

/// When the cosine learning rate moves.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// Once per epoch, as the paper (PyTorch's CosineAnnealingLR stepped each epoch).
    #[default]
    Epoch,
    /// At every optimiser step, along the same curve in fractional epochs: a short run of few
    /// epochs does not spend a quarter of its steps at the peak rate.
    Step,
}

impl AugmentMode {
    pub fn augment(self, crop: (usize, usize)) -> Augment {
        match self {
            AugmentMode::Paper => Augment::paper(crop),
            AugmentMode::None => Augment::none(crop),
        }
    }
}

/// How the consistency loss's three terms are weighted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossWeights {
    /// The paper's: alpha, beta, gamma learnt from 1.2, 1.2, 0.5 and clamped to [0, 2] x [0, 2] x
    /// [0, 1] after every step.
    #[default]
    Learned,
    /// alpha, beta, gamma kept at 1.2, 1.2, 0.5.
    Fixed,
    /// Homoscedastic uncertainty (Kendall, Gal and Cipolla 2018): each term is exp(-s_i) L_i + s_i
    /// with s_i = log sigma_i^2 learnt, from the values that give the paper's starting factors.
    Uncertainty,
}

impl LossWeights {
    pub(super) fn rule(self) -> CombineRule {
        match self {
            LossWeights::Uncertainty => CombineRule::Uncertainty,
            _ => CombineRule::Weights,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DataSpec {
    pub path: PathBuf,
    pub supervision: String,
}

impl DataSpec {
    /// `PATH:dense` or `PATH:sparse`, as `--data` and `--val` take them.
    pub fn parse(s: &str) -> Result<DataSpec> {
        let (p, kind) =
            s.rsplit_once(':').with_context(|| format!("--data {s}: expected PATH:dense or PATH:sparse"))?;
        if kind != "dense" && kind != "sparse" {
            bail!("--data {s}: the supervision after ':' must be dense or sparse");
        }
        Ok(DataSpec { path: PathBuf::from(p), supervision: kind.into() })
    }
    fn supervision(&self) -> Result<Supervision> {
        match self.supervision.as_str() {
            "dense" => Ok(Supervision::Dense),
            "sparse" => Ok(Supervision::Sparse),
            s => bail!("{}: supervision '{s}' is neither dense nor sparse", self.path.display()),
        }
    }
    /// The dataset: a manifest file or a KITTI-style tree, with the supervision the spec names
    /// (a manifest's dense column is not used for a `:sparse` dataset).
    pub fn load(&self, skipped: &mut Vec<String>) -> Result<Dataset> {
        if self.path.is_file() {
            let mut ds = Dataset::from_manifest(&self.path)?;
            ds.supervision = self.supervision()?;
            Ok(ds)
        } else {
            Dataset::from_kitti_tree(&self.path, self.supervision()?, skipped)
        }
    }
}

/// What a training set's files are, to know it again at another path: its samples, their files
/// by name (relative to the dataset) and size, and their focal lengths, hashed.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DataListing {
    pub samples: usize,
    pub bytes: u64,
    /// FNV-1a (64 bits, hex) over every sample's file names, sizes and focal length, in order.
    pub hash: String,
}

impl DataSpec {
    /// The listing of the dataset's files (as `load` finds them).
    pub fn listing(&self) -> Result<DataListing> {
        let ds = self.load(&mut Vec::new())?;
        let root = if self.path.is_file() { self.path.parent().unwrap_or(Path::new("")) } else { &self.path };
        let mut hash = 0xcbf2_9ce4_8422_2325u64;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                hash = (hash ^ b as u64).wrapping_mul(0x0100_0000_01b3);
            }
        };
        let mut total = 0u64;
        for s in &ds.samples {
            for file in [Some(&s.image), Some(&s.sparse), s.dense.as_ref()].into_iter().flatten() {
                let size = std::fs::metadata(file).with_context(|| format!("cannot read {}", file.display()))?.len();
                let name = file.strip_prefix(root).unwrap_or(file);
                eat(name.to_string_lossy().as_bytes());
                eat(&[0]);
                eat(&size.to_le_bytes());
                total += size;
            }
            eat(&s.focal.to_bits().to_le_bytes());
        }
        Ok(DataListing { samples: ds.samples.len(), bytes: total, hash: format!("{hash:016x}") })
    }
}

/// Everything a run is, written to `config.json` in the run folder.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    pub train: Vec<DataSpec>,
    pub val: Vec<DataSpec>,
    /// A preset name for a random model, or a checkpoint path.
    pub model: String,
    pub max_depth: f32,
    pub loss: LossKind,
    /// The SiLog formula of every loss term.
    #[serde(default)]
    pub silog: SilogForm,
    /// How the three terms of the consistency loss are weighted.
    #[serde(default)]
    pub loss_weights: LossWeights,
    /// L_con from SiLog terms over labels (in the canonical camera) up to this depth only: the
    /// paper's suggested range cap (None: every valid label, as the paper trains).
    #[serde(default)]
    pub con_max_depth: Option<f32>,
    pub lr: f32,
    pub weight_decay: f32,
    pub t_max: f64,
    pub eta_min: f64,
    /// Whether the cosine moves per epoch or per step (older configs: per epoch).
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Optimiser steps over which the rate ramps linearly up to the cosine's value (0: none).
    #[serde(default)]
    pub warmup_steps: usize,
    pub clip: f32,
    pub batch: usize,
    /// Samples per forward pass; the batch is accumulated from batch / micro_batch passes.
    pub micro_batch: usize,
    pub epochs: usize,
    pub crop: (usize, usize),
    /// The training augmentation (older configs read as the paper's).
    #[serde(default)]
    pub augment: AugmentMode,
    pub seed: u64,
    pub unfreeze_last: usize,
    pub threads: usize,
    /// Also save the run every this many optimiser steps (0: at the end of each epoch only).
    #[serde(default)]
    pub save_every: usize,
    /// The listing of each training set's files when the run was started (config.json: a
    /// resume with the data at another path is checked against it; older runs have none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub train_files: Vec<DataListing>,
}

impl TrainConfig {
    /// A run's config.json, its relative paths (the run folder's own data) resolved against the
    /// folder it lies in. One written before `loss_weights` existed says `fixed_weights`
    /// instead, which is read as `fixed` or `learned`.
    pub fn read(path: &Path) -> Result<TrainConfig> {
        let folder = absolute_lexical(path.parent().unwrap_or(Path::new(".")));
        Ok(TrainConfig::read_stored(path)?.resolved_in(&folder))
    }

    /// The config as config.json in run folder `out` stores it: a path inside the folder (its
    /// `data/`, say) relative to it, so the folder can be copied or moved and resumed there;
    /// any other path absolute, as it must be found from wherever the run is resumed.
    pub fn stored_in(&self, out: &Path) -> TrainConfig {
        let out = absolute_lexical(out);
        let store = |p: &Path| {
            let p = absolute_lexical(p);
            match p.strip_prefix(&out) {
                Ok(inside) if !inside.as_os_str().is_empty() => inside.to_path_buf(),
                _ => p,
            }
        };
        let mut c = self.clone();
        for d in c.train.iter_mut().chain(c.val.iter_mut()) {
            d.path = store(&d.path);
        }
        if Path::new(&c.model).is_file() {
            c.model = store(Path::new(&c.model)).to_string_lossy().into_owned();
        }
        c
    }

    /// A stored config's relative paths joined to its run folder `out` (absolute).
    fn resolved_in(mut self, out: &Path) -> TrainConfig {
        for d in self.train.iter_mut().chain(self.val.iter_mut()) {
            if d.path.is_relative() {
                d.path = out.join(&d.path);
            }
        }
        let model = Path::new(&self.model);
        if model.is_relative() && out.join(model).is_file() {
            self.model = out.join(model).to_string_lossy().into_owned();
        }
        self
    }

    /// config.json as it is written, paths untouched.
    fn read_stored(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
        if let Some(obj) = v.as_object_mut() {
            if let Some(fixed) = obj.remove("fixed_weights") {
                let rule = if fixed.as_bool() == Some(true) { "fixed" } else { "learned" };
                obj.entry("loss_weights").or_insert(rule.into());
            }
        }
        serde_json::from_value(v).with_context(|| format!("{}: not an odgpu run config", path.display()))
    }
}

/// `p` made absolute against the working directory, with `.` and `..` folded away (without
/// touching the file system: the folder may not exist yet), so that two spellings of one folder
/// compare equal.
pub fn absolute_lexical(p: &Path) -> PathBuf {
    use std::path::Component;
    let p = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            other => out.push(other),
        }
    }
    out
}

/// Cosine annealing per epoch: eta_min + (lr - eta_min) (1 + cos(pi e / T_max)) / 2.
pub fn cosine_lr(lr: f64, eta_min: f64, t_max: f64, epoch: usize) -> f64 {
    cosine_at(lr, eta_min, t_max, epoch as f64)
}

/// The cosine at `e` epochs, fractional ones included.
fn cosine_at(lr: f64, eta_min: f64, t_max: f64, e: f64) -> f64 {
    eta_min + (lr - eta_min) * (1.0 + (std::f64::consts::PI * e / t_max).cos()) / 2.0
}

/// The learning rate of the optimiser step numbered `step` (from 0) in `epoch`, an epoch
/// having `steps_per_epoch` steps: the cosine per epoch or per step, times the warm-up ramp.
pub fn scheduled_lr(cfg: &TrainConfig, epoch: usize, step: u64, steps_per_epoch: usize) -> f64 {
    let lr = cfg.lr as f64;
    let cosine = match cfg.lr_schedule {
        LrSchedule::Epoch => cosine_lr(lr, cfg.eta_min, cfg.t_max, epoch),
        LrSchedule::Step => cosine_at(lr, cfg.eta_min, cfg.t_max, step as f64 / steps_per_epoch.max(1) as f64),
    };
    if cfg.warmup_steps > 0 {
        cosine * ((step + 1) as f64 / cfg.warmup_steps as f64).min(1.0)
    } else {
        cosine
    }
}
