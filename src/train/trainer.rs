//! The trainer: the model, its trainable parameters and their AdamW moments, the learnable loss
//! weights; one optimiser step over a batch of micro-batches, the validation, the exchange of
//! gradients between ranks, and the run's state saved to and restored from its folder.

use std::collections::BTreeMap;
use std::path::Path;
use std::rc::Rc;
use std::time::Instant;

use anyhow::{bail, Context, Result};

use super::config::{LossKind, LossWeights, TrainConfig};
use super::exchange::{ExchangeCost, StepTally};
use super::run_files::{Position, RunFiles};
use super::{head_init, Record};
use crate::autograd::{Graph, Param};
use crate::data::dataset::Dataset;
use crate::dist::{fingerprint, Comm};
use crate::eval::Metrics;
use crate::gpu::{Gpu, Tensor};
use crate::io::depth_files::{read_png16, DepthMap};
use crate::io::{write_atomic, write_atomic_together};
use crate::kernels::loss::{loss_weights_clamp, SilogConfig};
use crate::kernels::{optim, reduce};
use crate::model::host_tensor::HostTensor;
use crate::model::load::{open, Checkpoint, LoadOptions};
use crate::model::preprocess::normalise_chw;
use crate::model::weights::{read_safetensors, safetensors_bytes};
use crate::model::{DepthAnything, ModelConfig, OutputKind};
use crate::scoring::{score_sample, Label, Scoring};

/// One run's model, trainable parameters, loss weights and AdamW state: a micro-batch's forward
/// and backward (`micro_step`), then `optimizer_step` once per batch.
pub struct Trainer<'g> {
    pub(super) gpu: &'g Gpu,
    pub(super) cfg: TrainConfig,
    pub(super) model: DepthAnything,
    pub(super) weights: Rc<Param>,
    pub(super) trainable: Vec<Rc<Param>>,
    pub(super) moments: Vec<(Tensor, Tensor)>,
    pub(super) step: u64,
    /// The head was initialised here (not read from a checkpoint).
    pub(super) fresh_head: bool,
    /// What the data-parallel gradient exchanges have cost (none for one process).
    pub(super) exchange_cost: std::cell::Cell<ExchangeCost>,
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
    pub(super) fn validate(&self, comm: &Comm, sets: &[Dataset]) -> Result<(Metrics, BTreeMap<String, Metrics>)> {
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

    /// One validation image's metrics (None when it has no valid label): the centre crop of the
    /// training size, in whole patches of the model's, up to the model's max depth.
    fn score(&self, ds: &Dataset, s: &crate::data::dataset::Sample, f_mean: f64) -> Result<Option<Metrics>> {
        let label_path = ds.label_of(s);
        let label = read_png16(label_path)?;
        let name = label_path.display().to_string();
        let scoring = Scoring {
            window: Some(self.cfg.crop),
            patch: self.model.cfg.encoder.patch,
            ..Scoring::whole(self.model_max_depth())
        };
        let mut scores = score_sample(s, &[Label { name: &name, depth: &label }], &scoring, |img, focal| {
            let (h, w) = (img.height, img.width);
            let x = normalise_chw(&img.data, h * w);
            let g = Graph::no_grad(self.gpu);
            let out = self.model.forward(&g, &g.constant(self.gpu.upload(&[1, 3, h, w], &x)?))?;
            let to_camera = (focal / f_mean) as f32;
            let data = self.gpu.to_vec(&out.depth.value)?.iter().map(|v| v * to_camera).collect();
            Ok(DepthMap { width: w, height: h, data })
        })?;
        Ok(scores.pop().flatten())
    }

    /// The depth the model's output stops at (its sigmoid's scale).
    fn model_max_depth(&self) -> f64 {
        match self.model.cfg.output {
            OutputKind::Metric { max_depth } => max_depth as f64,
            OutputKind::Relative => self.cfg.max_depth as f64,
        }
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

impl Trainer<'_> {
    /// Values (f32) one exchange sends: every trainable element, a flag per tensor and the
    /// tallies.
    pub fn exchange_values(&self) -> usize {
        self.trainable.iter().map(|p| p.value.numel()).sum::<usize>() + self.trainable.len() + StepTally::LEN
    }

    /// Sums this rank's gradients and `tally` with every other rank's; returns the job's tally.
    /// One process alone returns `tally` and touches nothing.
    pub fn exchange(&self, comm: &Comm, tally: StepTally) -> Result<StepTally> {
        if !comm.is_distributed() {
            return Ok(tally);
        }
        let begin = Instant::now();
        let gpu = self.gpu;
        let n: usize = self.trainable.iter().map(|p| p.value.numel()).sum();
        // Gathered on the device, read back once: a rank with no gradient for a tensor (every
        // sample of its share unreadable) sends zeros for it.
        let flat = gpu.zeros(&[n.max(1)])?;
        let mut at = 0;
        for p in &self.trainable {
            if let Some(g) = p.grad.borrow().as_ref() {
                gpu.copy_elements(g, 0, &flat, at, g.numel())?;
            }
            at += p.value.numel();
        }
        let mut host = gpu.to_vec(&flat)?;
        host.truncate(n);
        // Which tensors have a gradient here: one that no rank has stays without one (AdamW
        // skips it, as one process would), not a zero gradient that weight decay would act on.
        host.extend(self.trainable.iter().map(|p| p.grad.borrow().is_some() as u8 as f32));
        host.extend_from_slice(&tally.pack());
        // The wait for the slowest rank apart from the transfer itself: the first is load
        // imbalance (or a slower device), only the second is what more ranks or a slower network
        // would cost.
        let wait = Instant::now();
        comm.barrier();
        let wait_seconds = wait.elapsed().as_secs_f64();
        let reduce = Instant::now();
        comm.sum_f32(&mut host);
        let reduce_seconds = reduce.elapsed().as_secs_f64();
        let (grads, rest) = host.split_at(n);
        let (present, job) = rest.split_at(self.trainable.len());
        gpu.overwrite(&flat, if n == 0 { &[0.0] } else { grads })?;
        let mut at = 0;
        for (p, &has) in self.trainable.iter().zip(present) {
            let numel = p.value.numel();
            let mut grad = p.grad.borrow_mut();
            if has > 0.0 {
                if grad.is_none() {
                    *grad = Some(gpu.empty(p.value.shape())?);
                }
                gpu.copy_elements(&flat, at, grad.as_ref().unwrap(), 0, numel)?;
            }
            at += numel;
        }
        let job = StepTally::unpack(job);
        let mut cost = self.exchange_cost.get();
        cost.steps += 1;
        cost.values = self.exchange_values();
        cost.wait_seconds += wait_seconds;
        cost.reduce_seconds += reduce_seconds;
        cost.total_seconds += begin.elapsed().as_secs_f64();
        self.exchange_cost.set(cost);
        Ok(job)
    }

    /// What the exchanges have cost so far.
    pub fn exchange_cost(&self) -> ExchangeCost {
        self.exchange_cost.get()
    }

    /// A fingerprint of the trainable weights, the loss weights and the step: the ranks of a job
    /// must start from the same (a resumed run read from a folder every rank sees).
    pub fn fingerprint(&self) -> Result<u64> {
        let mut h = self.step;
        for p in self.trainable.iter().chain(std::iter::once(&self.weights)) {
            h = h.rotate_left(5) ^ fingerprint(&self.gpu.to_vec(&p.value)?);
        }
        Ok(h)
    }
}

/// A run's state in its folder.
impl Trainer<'_> {
    /// The checkpoint and the optimiser state, each through a temporary file and a rename, both
    /// stamped with the step and position (a resume checks that they agree).
    pub(super) fn save(&self, files: &RunFiles, at: &Position) -> Result<()> {
        let meta = at.metadata(self.step);
        let mut state = BTreeMap::new();
        for (i, p) in self.trainable.iter().enumerate() {
            let (m, v) = &self.moments[i];
            state.insert(format!("{}.m", p.name), HostTensor { shape: m.shape().to_vec(), data: self.gpu.to_vec(m)? });
            state.insert(format!("{}.v", p.name), HostTensor { shape: v.shape().to_vec(), data: self.gpu.to_vec(v)? });
        }
        let w = self.gpu.to_vec(&self.weights.value)?;
        state.insert("loss_weights".into(), HostTensor { shape: vec![3], data: w });
        let optimizer = safetensors_bytes(&state, meta.iter().cloned().collect())?;
        let mut extra: Vec<(&str, String)> = meta.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
        // infer's default network input for this model (see Checkpoint::trained_input_size).
        extra.push((crate::model::load::TRAIN_CROP_KEY, format!("{}x{}", self.cfg.crop.0, self.cfg.crop.1)));
        let checkpoint = self.model.checkpoint_bytes(self.gpu, &extra)?;
        // Both written before either replaces the last pair: a full disk keeps that pair whole.
        write_atomic_together(&[(&files.optimizer, &optimizer), (&files.checkpoint, &checkpoint)])
    }

    /// Copies the checkpoint to best.safetensors when `r` (just validated) has the lowest mean
    /// AbsRel of the run's trained epochs so far (`earlier` are the records before it).
    pub(super) fn keep_best(&self, files: &RunFiles, earlier: &[Record], r: &Record) -> Result<bool> {
        let best_before =
            earlier.iter().filter(|e| e.epoch > 0).map(|e| e.metrics.abs_rel).fold(f64::INFINITY, f64::min);
        // A NaN AbsRel never improves.
        let improves = r.metrics.abs_rel < best_before;
        if r.epoch == 0 || !improves {
            return Ok(false);
        }
        // The checkpoint was saved from these very weights just before this validation (with the
        // step and epoch in its metadata): a copy, not a second readback of every parameter.
        let bytes =
            std::fs::read(&files.checkpoint).with_context(|| format!("cannot read {}", files.checkpoint.display()))?;
        write_atomic(&files.best, &bytes)?;
        Ok(true)
    }

    /// Loads a saved run's moments, loss weights and step (the weights came with the model from
    /// the checkpoint `ck`); returns where the run stood.
    pub(super) fn restore(&mut self, files: &RunFiles, ck: &Checkpoint) -> Result<Position> {
        let opt = read_safetensors(&files.optimizer)?;
        let (step, at) = Position::from_metadata(&opt.metadata, &files.optimizer)?;
        let (ck_step, ck_at) = Position::from_metadata(&ck.metadata, &files.checkpoint)?;
        if (ck_step, ck_at.epoch, ck_at.batch) != (step, at.epoch, at.batch) {
            bail!(
                "--resume: {} is from step {ck_step} but {} from step {step} (the run was stopped while saving); \
                 start a new run or restore the pair from a backup",
                files.checkpoint.display(),
                files.optimizer.display()
            );
        }
        for (i, p) in self.trainable.iter().enumerate() {
            let (m, v) = &self.moments[i];
            for (suffix, dst) in [("m", m), ("v", v)] {
                let k = format!("{}.{suffix}", p.name);
                let h = opt.tensors.get(&k).with_context(|| {
                    format!("{}: no {k} (was the run trained with other --unfreeze-last?)", files.optimizer.display())
                })?;
                self.gpu.overwrite(dst, &h.data)?;
            }
        }
        let w = &opt.tensors.get("loss_weights").context("optimizer state without loss_weights")?.data;
        self.gpu.overwrite(&self.weights.value, w)?;
        self.step = step;
        Ok(at)
    }
}
