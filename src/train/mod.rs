//! `odgpu train`: the paper's method. A frozen DINOv2 encoder (optionally its last blocks
//! unfrozen) and a trained DPT head, labels in the mean canonical camera, the SiLog loss on sparse
//! (and dense) depth with the dense-sparse consistency term and learnable clamped weights, AdamW
//! with cosine annealing and gradient clipping, validation before the first step and after every
//! epoch, checkpoints written through temporary files, and an exact resume from any saved step.

pub mod curves;
mod exchange;
pub mod head_init;
pub mod loader;
pub mod lock;
mod run;

pub use exchange::{ExchangeCost, StepTally};
pub use lock::RunLock;
pub use run::{check_new_run, read_records, remove_run, train, RUN_FILES};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::autograd::{Graph, Param};
use crate::data::augment::Augment;
use crate::data::dataset::{Dataset, Supervision};
use crate::dist::Comm;
use crate::eval::{evaluate, Crop, Metrics};
use crate::gpu::{Gpu, Tensor};
use crate::io::depth_files::{read_png16, DepthMap};
use crate::io::image::load_rgb;
use crate::kernels::loss::{loss_weights_clamp, CombineRule, SilogConfig, SilogVariant};
use crate::kernels::{optim, reduce};
use crate::model::load::{open, Checkpoint, LoadOptions};
use crate::model::preprocess::normalise_chw;
use crate::model::{DepthAnything, ModelConfig, OutputKind};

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
    fn rule(self) -> CombineRule {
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

/// One line of metrics.jsonl.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Record {
    pub step: u64,
    pub epoch: usize,
    /// The epoch's mean training loss (null before the first step).
    pub loss: Option<f64>,
    /// The factors of the three loss terms (alpha, beta, gamma; exp(-s_i) under the
    /// uncertainty rule).
    pub alpha: f64,
    pub beta: f64,
    pub gamma: f64,
    pub lr: f64,
    #[serde(flatten)]
    pub metrics: Metrics,
    /// Per validation set.
    pub sets: BTreeMap<String, Metrics>,
    pub seconds: f64,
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

/// One run's model, trainable parameters, loss weights and AdamW state: a micro-batch's forward
/// and backward (`micro_step`), then `optimizer_step` once per batch.
pub struct Trainer<'g> {
    gpu: &'g Gpu,
    cfg: TrainConfig,
    model: DepthAnything,
    weights: Rc<Param>,
    trainable: Vec<Rc<Param>>,
    moments: Vec<(Tensor, Tensor)>,
    step: u64,
    /// The head was initialised here (not read from a checkpoint).
    fresh_head: bool,
    /// What the data-parallel gradient exchanges have cost (none for one process).
    exchange_cost: std::cell::Cell<ExchangeCost>,
}

impl<'g> Trainer<'g> {
    /// The model a config names (or, resuming, the saved checkpoint of it), its trainable
    /// parameters (and the loss weights where they learn) with zeroed AdamW moments, at step 0.
    pub fn new(gpu: &'g Gpu, cfg: &TrainConfig, f_mean: f64, saved: Option<&Checkpoint>) -> Result<Trainer<'g>> {
        let (model, fresh_head) = build_model(gpu, cfg, f_mean, saved)?;
        let start = match (cfg.loss, cfg.loss_weights) {
            (LossKind::Sparse | LossKind::SparseDense, LossWeights::Learned | LossWeights::Fixed) => [1.0, 1.0, 0.0],
            (LossKind::Sparse | LossKind::SparseDense, LossWeights::Uncertainty) => bail!(
                "--loss {} has no loss weights to learn: --loss-weights uncertainty needs --loss consistency",
                cfg.loss.name()
            ),
            // s_i = -ln(w_i): exp(-s_i) starts at the paper's 1.2, 1.2, 0.5.
            (LossKind::Consistency, LossWeights::Uncertainty) => [-(1.2f32.ln()), -(1.2f32.ln()), 2f32.ln()],
            (LossKind::Consistency, _) => [1.2, 1.2, 0.5],
        };
        let weights = Param::new("loss_weights", gpu.upload(&[3], &start)?);
        weights.trainable.set(cfg.loss == LossKind::Consistency && cfg.loss_weights != LossWeights::Fixed);
        let mut trainable: Vec<Rc<Param>> = model.store.params().into_iter().filter(|p| p.trainable.get()).collect();
        if weights.trainable.get() {
            trainable.push(weights.clone());
        }
        let moments = trainable
            .iter()
            .map(|p| Ok((gpu.zeros(p.value.shape())?, gpu.zeros(p.value.shape())?)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Trainer {
            gpu,
            cfg: cfg.clone(),
            model,
            weights,
            trainable,
            moments,
            step: 0,
            fresh_head,
            exchange_cost: Default::default(),
        })
    }

    /// Whether the head was initialised for this run rather than read from a checkpoint.
    pub fn fresh_head(&self) -> bool {
        self.fresh_head
    }

    /// Starts the head's output at `depth` metres everywhere (for a zero input to its last conv):
    /// see `head_init`.
    pub fn init_output_depth(&self, depth: f64) -> Result<()> {
        let p = self
            .model
            .store
            .params()
            .into_iter()
            .find(|p| p.name == head_init::OUTPUT_BIAS)
            .with_context(|| format!("the model has no {}", head_init::OUTPUT_BIAS))?;
        let bias = head_init::output_bias(depth, self.cfg.max_depth as f64);
        self.gpu.overwrite(&p.value, &vec![bias; p.value.numel()])
    }

    /// Forward and backward of one micro-batch; returns the (scaled) loss value.
    pub fn micro_step(&self, b: &crate::train::loader::Batch, scale: f32) -> Result<f64> {
        let g = Graph::new(self.gpu);
        let total = self.loss(&g, b, scale)?;
        g.backward(&total)?;
        // Read once the backward is recorded, so the device is not idle while the host records
        // it; a non-finite loss stops the run before an optimiser step uses these gradients.
        let value = self.gpu.to_vec(&total.value)?[0] as f64;
        if !value.is_finite() {
            bail!(
                "the loss is {value} at step {}: training diverged (a prediction is not finite); stopping \
                 (the last saved checkpoint is intact; try a lower --lr and --resume)",
                self.step + 1
            );
        }
        Ok(value)
    }

    /// The forward pass of one micro-batch recorded on `g`, to the scaled total loss.
    pub fn loss(&self, g: &Graph, b: &crate::train::loader::Batch, scale: f32) -> Result<crate::autograd::Var> {
        let x = g.constant(self.gpu.upload(&[b.size, 3, b.height, b.width], &b.images)?);
        let pred = self.model.forward(g, &x)?.depth;
        let cfg = self.cfg.silog.config(self.cfg.max_depth);
        let sparse = self.gpu.upload(&[b.size, b.height, b.width, 1], &b.sparse)?;
        let ls = g.silog(&pred, &sparse, &cfg)?;
        // Sparse-only (orchard) samples carry an empty dense placeholder: loss_combine reads their
        // zero valid-pixel count and gives them the alpha term alone. The sparse arm never reads
        // the stereo maps.
        let total = if self.cfg.loss != LossKind::Sparse && b.has_dense.iter().any(|d| *d) {
            let dense = self.gpu.upload(&[b.size, b.height, b.width, 1], &b.dense)?;
            let ld = g.silog(&pred, &dense, &cfg)?;
            // The range-capped pair L_con is then computed from.
            let con = match (self.cfg.loss, self.cfg.con_max_depth) {
                (LossKind::Consistency, Some(cap)) => {
                    let capped = SilogConfig { max_depth: cap, ..cfg };
                    Some((g.silog(&pred, &sparse, &capped)?, g.silog(&pred, &dense, &capped)?))
                }
                _ => None,
            };
            let con = con.as_ref().map(|(s, d)| (s, d));
            g.loss_combine(&ls.loss, Some(&ld), con, &g.param(&self.weights), self.cfg.loss_weights.rule())?
        } else {
            g.loss_combine(&ls.loss, None, None, &g.param(&self.weights), self.cfg.loss_weights.rule())?
        };
        g.scale(&total, scale)
    }

    /// Scales every trainable gradient by min(1, clip / (norm + 1e-6)), as PyTorch's
    /// clip_grad_norm_, where norm is their global L2 norm (the loss weights' gradient included);
    /// returns the norm before clipping. A non-finite norm is an error, before anything changes.
    pub fn clip_gradients(&self) -> Result<f32> {
        let norm_sq = self.gpu.empty(&[1])?;
        let grads: Vec<std::cell::Ref<'_, Option<Tensor>>> =
            self.trainable.iter().map(|p| p.grad.borrow()).filter(|g| g.is_some()).collect();
        for (k, g) in grads.iter().enumerate() {
            reduce::sum_squares_into(self.gpu, g.as_ref().unwrap(), &norm_sq, k > 0)?;
        }
        // A non-finite gradient would turn every weight into NaN: stop before the update.
        let norm = self.gpu.to_vec(&norm_sq)?[0].sqrt();
        if !norm.is_finite() {
            bail!(
                "the gradient norm is {norm} at step {}: training diverged; stopping before the update \
                 (the last saved checkpoint is intact; try a lower --lr and --resume)",
                self.step + 1
            );
        }
        for g in &grads {
            optim::clip_grad(self.gpu, g.as_ref().unwrap(), &norm_sq, self.cfg.clip)?;
        }
        Ok(norm)
    }

    /// One AdamW step at `lr` from the accumulated gradients (no weight decay on the loss
    /// weights, which are clamped after it), which are then cleared.
    pub fn update(&mut self, lr: f32) -> Result<()> {
        self.step += 1;
        let adam = optim::AdamW { lr, weight_decay: self.cfg.weight_decay, ..Default::default() };
        for (i, p) in self.trainable.iter().enumerate() {
            let g = p.grad.borrow();
            let Some(g) = g.as_ref() else { continue };
            // No weight decay on the loss weights: they are not model weights.
            let cfg = if Rc::ptr_eq(p, &self.weights) { optim::AdamW { weight_decay: 0.0, ..adam } } else { adam };
            let (m, v) = &self.moments[i];
            optim::adamw_update(self.gpu, &cfg, self.step as u32, &p.value, g, m, v)?;
        }
        for p in &self.trainable {
            p.zero_grad();
        }
        // The paper's clamp; log variances are not bounded.
        if self.weights.trainable.get() && self.cfg.loss_weights == LossWeights::Learned {
            loss_weights_clamp(self.gpu, &self.weights.value)?;
        }
        Ok(())
    }

    /// Clipping and the AdamW step: what follows the backward passes of one batch.
    pub fn optimizer_step(&mut self, lr: f32) -> Result<()> {
        self.clip_gradients()?;
        self.update(lr)
    }

    /// The model being trained.
    pub fn model(&self) -> &DepthAnything {
        &self.model
    }

    /// The loss weights (alpha, beta, gamma; or s_i under the uncertainty rule) as a parameter.
    pub fn loss_weights(&self) -> &Rc<Param> {
        &self.weights
    }

    /// The factors the three terms are multiplied by now: alpha, beta, gamma (exp(-s_i) under
    /// the uncertainty rule).
    pub fn term_factors(&self) -> Result<[f64; 3]> {
        let w = self.gpu.to_vec(&self.weights.value)?;
        let f = |x: f32| if self.cfg.loss_weights == LossWeights::Uncertainty { (-(x as f64)).exp() } else { x as f64 };
        Ok([f(w[0]), f(w[1]), f(w[2])])
    }

    /// Every trainable parameter (the loss weights last, where they learn).
    pub fn trainable(&self) -> &[Rc<Param>] {
        &self.trainable
    }

    /// The AdamW moments (m, v) of the trainable parameter named `name`.
    pub fn moments(&self, name: &str) -> Option<&(Tensor, Tensor)> {
        self.trainable.iter().position(|p| p.name == name).map(|i| &self.moments[i])
    }

    /// Optimiser steps taken.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Metrics on every validation set: centre crop, prediction mapped back to the camera
    /// (D = f / f_mean x D_mc), against sparse depth (sparse sets) or dense depth (dense sets).
    /// Each set's figure is the mean over its images; the ranks of a job each score their share
    /// of every set and add up the sums.
    fn validate(&self, comm: &Comm, sets: &[Dataset]) -> Result<(Metrics, BTreeMap<String, Metrics>)> {
        let f_mean = self.model.cfg.f_mean.context("the model has no mean focal length")?;
        const FIELDS: usize = Metrics::NAMES.len();
        // Per set: the sum of each metric over its images, and the image count.
        let mut sums = vec![0.0f64; sets.len() * (FIELDS + 1)];
        for (ds, sum) in sets.iter().zip(sums.chunks_mut(FIELDS + 1)) {
            for (i, s) in ds.samples.iter().enumerate() {
                if !comm.owns(i) {
                    continue;
                }
                if let Some(m) = self.score(ds, s, f_mean)? {
                    for (a, b) in sum.iter_mut().zip(m.values()) {
                        *a += b;
                    }
                    sum[FIELDS] += 1.0;
                }
            }
        }
        comm.sum_f64(&mut sums);
        let mut per_set = BTreeMap::new();
        let mut all = Vec::new();
        for (ds, sum) in sets.iter().zip(sums.chunks(FIELDS + 1)) {
            let mean = Metrics::from_sums(&sum[..FIELDS], sum[FIELDS]);
            all.push(mean);
            per_set.insert(ds.name.clone(), mean);
        }
        Ok((Metrics::mean(&all), per_set))
    }

    /// One validation image's metrics (None when it has no valid label).
    fn score(&self, ds: &Dataset, s: &crate::data::dataset::Sample, f_mean: f64) -> Result<Option<Metrics>> {
        let img = load_rgb(&s.image)?;
        let gt_path = match ds.supervision {
            Supervision::Dense => s.dense.as_ref().unwrap_or(&s.sparse),
            Supervision::Sparse => &s.sparse,
        };
        let gt = read_png16(gt_path)?;
        let (h, w) = (self.cfg.crop.0.min(img.height / 14 * 14), self.cfg.crop.1.min(img.width / 14 * 14));
        let (y0, x0) = ((img.height - h) / 2, (img.width - w) / 2);
        let mut rgb = Vec::with_capacity(3 * h * w);
        let mut gtc = Vec::with_capacity(h * w);
        for y in y0..y0 + h {
            rgb.extend_from_slice(&img.data[(y * img.width + x0) * 3..(y * img.width + x0 + w) * 3]);
            gtc.extend_from_slice(&gt.data[y * img.width + x0..y * img.width + x0 + w]);
        }
        let x = normalise_chw(&rgb, h * w);
        let g = Graph::no_grad(self.gpu);
        let out = self.model.forward(&g, &g.constant(self.gpu.upload(&[1, 3, h, w], &x)?))?;
        let to_camera = (s.focal / f_mean) as f32;
        let pred: Vec<f32> = self.gpu.to_vec(&out.depth.value)?.iter().map(|v| v * to_camera).collect();
        Ok(evaluate(
            &DepthMap { width: w, height: h, data: pred },
            &DepthMap { width: w, height: h, data: gtc },
            1e-3,
            self.cfg.max_depth as f64,
            Crop::None,
        ))
    }
}

/// The checkpoint a config's model names: the embedded encoder (`tiny-synth`) or a file, with a
/// fresh head seeded by the run's seed where it has none.
fn open_model(cfg: &TrainConfig, opts: &LoadOptions) -> Result<Checkpoint> {
    let opts = LoadOptions { head_seed: cfg.seed, ..opts.clone() };
    match crate::model::pretrained::open_embedded(&cfg.model, &opts)? {
        Some(ck) => Ok(ck),
        None => open(Path::new(&cfg.model), &opts),
    }
}

/// Builds the model a config names, or with `saved` (a resume) that run's checkpoint of it, which
/// must be of the same size; every encoder parameter frozen but the last `unfreeze_last` blocks.
/// Also says whether the head was initialised here.
fn build_model(gpu: &Gpu, cfg: &TrainConfig, f_mean: f64, saved: Option<&Checkpoint>) -> Result<(DepthAnything, bool)> {
    let opts = LoadOptions { max_depth: Some(cfg.max_depth), f_mean: Some(f_mean), ..Default::default() };
    let preset = || ModelConfig::preset(&cfg.model, OutputKind::Metric { max_depth: cfg.max_depth });
    let is_preset = crate::model::config::PRESETS.contains(&cfg.model.as_str());
    let (mut model, fresh_head) = match saved {
        Some(ck) => {
            let named = if is_preset { preset()? } else { open_model(cfg, &opts)?.cfg };
            if ck.cfg.encoder != named.encoder || ck.cfg.head != named.head {
                bail!("--resume: {} holds a model of another size than this run's", ck.file.display());
            }
            (ck.build(gpu)?, false)
        }
        None if is_preset => {
            let mut mc = preset()?;
            mc.f_mean = Some(f_mean);
            (DepthAnything::random(gpu, &mc, cfg.seed)?, true)
        }
        None => {
            let ck = open_model(cfg, &opts)?;
            (ck.build(gpu)?, ck.fresh_head)
        }
    };
    model.cfg.f_mean = Some(f_mean);
    let depth = model.pretrained.blocks.len();
    if cfg.unfreeze_last > depth {
        bail!("--unfreeze-last {} is more than the encoder's {depth} blocks", cfg.unfreeze_last);
    }
    for p in model.store.params() {
        let block = p
            .name
            .strip_prefix("pretrained.blocks.")
            .and_then(|r| r.split('.').next())
            .and_then(|i| i.parse::<usize>().ok());
        let train = match (p.name.starts_with("pretrained."), block) {
            (false, _) => true,
            (true, Some(i)) => i + cfg.unfreeze_last >= depth,
            (true, None) => false,
        };
        p.trainable.set(train);
    }
    Ok((model, fresh_head))
}
