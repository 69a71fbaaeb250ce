//! A training run in its folder: `train` validates, steps through the epochs and saves, and a
//! killed or interrupted run continues exactly with `--resume` from what it saved (config.json,
//! metrics.jsonl, checkpoint.safetensors with optimizer.safetensors, best.safetensors, curves.png).

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};

use super::head_init;
use super::loader::{epoch_batches, micro_batches_per_epoch, LoaderConfig};
use super::run_files::{Position, RunFiles, RUN_FILES};
use super::{scheduled_lr, DataListing, Record, StepTally, TrainConfig, Trainer};
use crate::data::dataset::{mean_focal, Dataset};
use crate::dist::Comm;
use crate::eval::Metrics;
use crate::gpu::Gpu;
use crate::io::{append_line, write_atomic};
use crate::model::load::{open, LoadOptions};

/// Runs (or, with `resume`, continues) training into `out`, calling `report` with progress.
/// When `stop` is set (Ctrl-C), the run saves itself at the next optimiser step and returns
/// (with `stop` set on every rank of a job, whichever rank was asked).
///
/// Under a job of several ranks (`comm`) every rank calls this alike: each trains its share of
/// every batch's micro-batches, the gradients are summed before each step (`exchange`), and
/// rank 0 alone reports and writes the run's files. The run folder and the data must be at the
/// same paths on every machine (a shared file system), since a resumed run reads its checkpoint
/// on every rank.
pub fn train(
    gpu: &Gpu,
    comm: &Comm,
    cfg: &TrainConfig,
    out: &Path,
    resume: bool,
    stop: &AtomicBool,
    report: &dyn Fn(&str),
) -> Result<Vec<Record>> {
    check_shapes(cfg)?;
    check_split(cfg, comm.size())?;
    let report = &|msg: &str| {
        if comm.is_root() {
            report(msg)
        }
    };
    // One process a run folder (rank 0 holds it for a job of several: the others write nothing).
    let _lock = if comm.is_root() { Some(super::RunLock::acquire(out)?) } else { None };
    let files = RunFiles::new(out);
    // Rank 0 alone prepares the folder; the others follow its decision whether to resume.
    let resume = if comm.is_root() { open_folder(cfg, out, &files, resume, report)? } else { resume };
    let resume = comm.broadcast_bool(resume);
    let (train_sets, val_sets, skipped) = load_sets(cfg, report)?;
    let f_mean = mean_focal(&train_sets).context("no training samples")?;
    let (mut t, mut at) = start(gpu, cfg, out, &files, resume, f_mean, &train_sets, report)?;
    if comm.is_distributed() {
        if !comm.all_equal(t.fingerprint()?) {
            return Err(crate::dist::every_rank(format!(
                "the ranks start from different weights: a resumed run reads {} on every rank, so the run \
                 folder must be the same on every machine (a shared file system)",
                files.checkpoint.display()
            )));
        }
        let values = t.exchange_values();
        report(&format!(
            "data-parallel over {} ranks: {} micro-batch(es) of {} per step on each; one all-reduce of {values} \
             values ({:.1} MB) per step",
            comm.size(),
            cfg.batch / cfg.micro_batch / comm.size(),
            cfg.micro_batch,
            values as f64 * 4.0 / 1e6
        ));
    }
    let per_epoch: usize = train_sets.iter().map(|d| d.samples.len()).sum();
    let run = Run {
        cfg,
        comm,
        out,
        files,
        val_sets,
        per_epoch,
        steps_per_epoch: per_epoch.div_ceil(cfg.batch),
        begin: Instant::now(),
        report,
    };
    let mut records = if resume { read_records(&run.files.metrics)? } else { Vec::new() };
    run.catch_up(&t, &at, &mut records)?;
    let loader = LoaderConfig {
        aug: cfg.augment.augment(cfg.crop),
        f_mean,
        batch: cfg.micro_batch,
        seed: cfg.seed,
        threads: cfg.threads,
    };
    let train_sets = Arc::new(train_sets);
    let mut progress = Progress { samples: 0, skipped, clock: Instant::now(), epoch_samples: 0, epoch_seconds: 0.0 };
    while at.epoch < cfg.epochs {
        let Some(lr) = run.epoch(&mut t, &mut at, &train_sets, &loader, stop, &mut progress)? else {
            return Ok(records);
        };
        run.finish_epoch(&t, &mut at, lr, &progress, &mut records)?;
    }
    if progress.skipped > 0 {
        report(&format!("{} sample reads failed and were skipped in all (listed above)", progress.skipped));
    }
    let cost = t.exchange_cost();
    if cost.steps > 0 {
        let ms = |s: f64| 1e3 * s / cost.steps as f64;
        report(&format!(
            "gradient exchange per step: {:.1} ms, of which {:.1} ms waiting for the slowest rank and {:.1} ms in \
             the all-reduce of {} values ({} steps)",
            ms(cost.total_seconds),
            ms(cost.wait_seconds),
            ms(cost.reduce_seconds),
            cost.values,
            cost.steps
        ));
    }
    Ok(records)
}

/// Each optimiser step's micro-batches must split evenly over the ranks.
fn check_split(cfg: &TrainConfig, ranks: usize) -> Result<()> {
    let passes = cfg.batch / cfg.micro_batch;
    if !passes.is_multiple_of(ranks) {
        // Every rank finds this alike, before any collective.
        return Err(crate::dist::every_rank(format!(
            "--batch {} in micro-batches of {} is {passes} forward pass(es) per step, which do not split evenly \
             over {ranks} ranks: give --batch a multiple of {ranks} x --micro-batch (a resumed run keeps its \
             saved batch and micro-batch, so it runs on a number of ranks that divides {passes})",
            cfg.batch, cfg.micro_batch
        )));
    }
    Ok(())
}

fn check_shapes(cfg: &TrainConfig) -> Result<()> {
    if cfg.batch == 0 || cfg.micro_batch == 0 || !cfg.batch.is_multiple_of(cfg.micro_batch) {
        bail!("--batch {} must be a positive multiple of --micro-batch {}", cfg.batch, cfg.micro_batch);
    }
    if !cfg.crop.0.is_multiple_of(14) || !cfg.crop.1.is_multiple_of(14) || cfg.crop.0 == 0 || cfg.crop.1 == 0 {
        bail!("--crop {}x{} must be positive multiples of 14", cfg.crop.0, cfg.crop.1);
    }
    Ok(())
}

/// Makes `out` ready for the run and writes its config.json: a new run refuses a folder holding
/// another; a resumed one must keep the saved run's fixed settings. Returns whether it resumes
/// (not when nothing was saved yet).
fn open_folder(cfg: &TrainConfig, out: &Path, files: &RunFiles, resume: bool, report: &dyn Fn(&str)) -> Result<bool> {
    let resume = if resume && !files.checkpoint.is_file() && !files.optimizer.is_file() {
        // Killed before its first save: there is nothing to continue, and its metrics (the
        // validation before training) must not be mixed into the new start.
        report(&format!(
            "--resume: {} has no saved step yet (it stopped before its first save); starting it afresh",
            out.display()
        ));
        remove_run(out)?;
        false
    } else {
        resume
    };
    if !resume {
        check_new_run(out)?;
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let config_path = out.join("config.json");
    // Paths inside the run folder are stored relative to it (the folder can move).
    let mut stored = cfg.stored_in(out);
    stored.train_files = cfg.train.iter().map(|d| d.listing()).collect::<Result<_>>()?;
    if resume {
        let saved = TrainConfig::read(&config_path)?.stored_in(out);
        check_same_training_data(&saved, &stored, out)?;
        if saved.model != stored.model {
            bail!("--resume: {} was trained with model {}, not {}", out.display(), saved.model, stored.model);
        }
        // What the epochs, the schedule and the learning rate may change, these may not: the
        // continuation would not be the same run.
        let (old, new) = (serde_json::to_value(&saved)?, serde_json::to_value(&stored)?);
        let changed: Vec<&str> = FIXED_ON_RESUME.iter().copied().filter(|k| old[*k] != new[*k]).collect();
        if !changed.is_empty() {
            bail!(
                "--resume: {} was trained with other {} (see its config.json); a resumed run keeps them",
                out.display(),
                changed.join(", ")
            );
        }
    }
    write_atomic(&config_path, serde_json::to_string_pretty(&stored)?.as_bytes())?;
    Ok(resume)
}

/// A resume trains on the saved run's training sets: the same supervision in the same order,
/// and the same files (by the listing config.json keeps), wherever they now lie; a run saved
/// without listings must name the same paths.
fn check_same_training_data(saved: &TrainConfig, new: &TrainConfig, out: &Path) -> Result<()> {
    let listed = |d: &DataListing| format!("{} samples, {} bytes", d.samples, d.bytes);
    if saved.train.len() != new.train.len() {
        bail!(
            "--resume: {} was trained on {} training set(s), not {} (see its config.json)",
            out.display(),
            saved.train.len(),
            new.train.len()
        );
    }
    for (i, (a, b)) in saved.train.iter().zip(&new.train).enumerate() {
        let spec = format!("--data {}:{}", b.path.display(), b.supervision);
        if a.supervision != b.supervision {
            bail!("--resume: {spec}: the run trained its set {} with {} supervision", i + 1, a.supervision);
        }
        match (saved.train_files.get(i), new.train_files.get(i)) {
            (Some(was), Some(now)) if was != now => bail!(
                "--resume: {spec}: its files differ from those {} was trained on ({} there, by name, size and \
                 focal length; {} here)",
                out.display(),
                listed(was),
                listed(now)
            ),
            (Some(_), Some(_)) => {}
            _ if a.path != b.path => bail!(
                "--resume: {} was trained on {}, not {} (it keeps no listing of its files to know them elsewhere)",
                out.display(),
                a.path.display(),
                b.path.display()
            ),
            _ => {}
        }
    }
    Ok(())
}

/// The training and validation sets, and how many samples could not be read (each reported).
fn load_sets(cfg: &TrainConfig, report: &dyn Fn(&str)) -> Result<(Vec<Dataset>, Vec<Dataset>, usize)> {
    let mut skipped = Vec::new();
    let train_sets: Vec<Dataset> = cfg.train.iter().map(|d| d.load(&mut skipped)).collect::<Result<_>>()?;
    let val_sets: Vec<Dataset> = cfg.val.iter().map(|d| d.load(&mut skipped)).collect::<Result<_>>()?;
    for s in &skipped {
        report(&format!("skipped {s}"));
    }
    Ok((train_sets, val_sets, skipped.len()))
}

/// The trainer of a new run (a fresh head's output set to the labels' geometric mean) or of a
/// resumed one (its weights, moments and position restored), and where the run stands.
fn start<'g>(
    gpu: &'g Gpu,
    cfg: &TrainConfig,
    out: &Path,
    files: &RunFiles,
    resume: bool,
    f_mean: f64,
    train_sets: &[Dataset],
    report: &dyn Fn(&str),
) -> Result<(Trainer<'g>, Position)> {
    let opts = LoadOptions { max_depth: Some(cfg.max_depth), f_mean: Some(f_mean), ..Default::default() };
    let saved = if resume { Some(open(&files.checkpoint, &opts)?) } else { None };
    let mut t = Trainer::new(gpu, cfg, f_mean, saved.as_ref())?;
    let Some(ck) = &saved else {
        if t.fresh_head() {
            if let Some(depth) = head_init::label_geometric_mean(train_sets, f_mean, cfg.max_depth as f64)? {
                t.init_output_depth(depth)?;
                report(&format!("fresh head: its output starts at {depth:.2} m, the training labels' geometric mean"));
            }
        }
        return Ok((t, Position::default()));
    };
    let at = t.restore(files, ck)?;
    report(&format!(
        "resuming {} at epoch {}{}, step {}",
        out.display(),
        at.epoch,
        if at.batch > 0 { format!(" batch {}", at.batch) } else { String::new() },
        t.step
    ));
    Ok((t, at))
}

/// What stays fixed through a run's epochs.
struct Run<'a> {
    cfg: &'a TrainConfig,
    comm: &'a Comm,
    out: &'a Path,
    files: RunFiles,
    val_sets: Vec<Dataset>,
    /// Training samples per epoch.
    per_epoch: usize,
    steps_per_epoch: usize,
    begin: Instant,
    report: &'a dyn Fn(&str),
}

/// The throughput so far and the sample reads that failed.
struct Progress {
    samples: usize,
    skipped: usize,
    clock: Instant,
    /// The last epoch's training alone (no validation): samples and seconds.
    epoch_samples: usize,
    epoch_seconds: f64,
}

impl Run<'_> {
    /// The validation record of the model as it stands (every rank validates its share).
    fn record(&self, t: &Trainer, epoch: usize, loss: Option<f64>, lr: f64) -> Result<Record> {
        let (metrics, sets) = t.validate(self.comm, &self.val_sets)?;
        let [alpha, beta, gamma] = t.term_factors()?;
        let seconds = self.begin.elapsed().as_secs_f64();
        Ok(Record { step: t.step, epoch, loss, alpha, beta, gamma, lr, metrics, sets, seconds })
    }

    /// A message of this rank's own (a sample it could not read): rank 0's through `report`, the
    /// others' straight to stderr with their rank.
    fn warn(&self, msg: &str) {
        if self.comm.is_root() {
            (self.report)(msg)
        } else {
            eprintln!("{}{msg}", self.comm.prefix());
        }
    }

    /// The records a (resumed) run lacks before its next step: the validation before training,
    /// or that of an epoch whose end was saved but not yet recorded when the run was killed.
    /// Rank 0's records decide, for every rank (validation is a collective).
    fn catch_up(&self, t: &Trainer, at: &Position, records: &mut Vec<Record>) -> Result<()> {
        let root = self.comm.is_root();
        let unrecorded = at.batch == 0 && at.epoch > 0 && records.last().is_some_and(|r| r.epoch < at.epoch);
        if self.comm.broadcast_bool(unrecorded) {
            let lr = scheduled_lr(self.cfg, at.epoch - 1, t.step.saturating_sub(1), self.steps_per_epoch);
            let r = self.record(t, at.epoch, at.finished_loss, lr)?;
            if root {
                append_line(&self.files.metrics, &serde_json::to_string(&r)?)?;
                t.keep_best(&self.files, records, &r)?;
            }
            records.push(r);
        }
        if self.comm.broadcast_bool(records.is_empty()) {
            let r = self.record(t, 0, None, scheduled_lr(self.cfg, 0, 0, self.steps_per_epoch))?;
            if root {
                append_line(&self.files.metrics, &serde_json::to_string(&r)?)?;
            }
            (self.report)(&format!("before training: {}", per_set_line(&r)));
            records.push(r);
        }
        Ok(())
    }

    /// Trains the rest of epoch `at.epoch` from micro-batch `at.batch`, saving every
    /// `save_every` steps. Returns the rate of its last step, or None when `stop` ended it (saved).
    ///
    /// Each optimiser step takes the next batch / micro-batch micro-batches (the epoch's last
    /// step may take fewer); of those, rank r of n trains the r-th, (r + n)-th, ... A step whose
    /// micro-batches all failed to load is no step.
    fn epoch(
        &self,
        t: &mut Trainer,
        at: &mut Position,
        train_sets: &Arc<Vec<Dataset>>,
        loader: &LoaderConfig,
        stop: &AtomicBool,
        progress: &mut Progress,
    ) -> Result<Option<f64>> {
        let (cfg, epoch, comm) = (self.cfg, at.epoch, self.comm);
        let accum = cfg.batch / cfg.micro_batch;
        let total = micro_batches_per_epoch(train_sets, cfg.micro_batch);
        let steps: Vec<std::ops::Range<usize>> =
            (at.batch..total).step_by(accum).map(|s| s..(s + accum).min(total)).collect();
        let mine = |r: &std::ops::Range<usize>| r.clone().filter(|k| comm.owns(k - r.start)).collect::<Vec<_>>();
        let mut batches =
            epoch_batches(train_sets.clone(), loader, epoch as u64, steps.iter().flat_map(mine).collect());
        // The rate of the step last taken, for the epoch's record.
        let mut lr = scheduled_lr(cfg, epoch, t.step, self.steps_per_epoch);
        let (began, samples_before) = (Instant::now(), progress.samples);
        for range in &steps {
            let mut tally = StepTally::default();
            for k in mine(range) {
                let (got, b) =
                    batches.next().with_context(|| format!("the batch loader ended before micro-batch {k}"))?;
                debug_assert_eq!(got, k);
                for s in &b.skipped {
                    self.warn(&format!("skipped {s}"));
                }
                progress.skipped += b.skipped.len();
                if b.size > 0 {
                    tally.loss_sum += t.micro_step(&b, 1.0 / accum as f32)? * accum as f64;
                    tally.batches += 1;
                    tally.samples += b.size;
                }
            }
            tally.stop = stop.load(Ordering::Relaxed) as usize;
            // The job's gradients and tallies, the same on every rank from here on.
            let job = t.exchange(comm, tally)?;
            at.batch = range.end;
            at.loss_sum += job.loss_sum;
            at.loss_n += job.batches;
            progress.samples += job.samples;
            if job.samples > 0 {
                lr = scheduled_lr(cfg, epoch, t.step, self.steps_per_epoch);
                t.optimizer_step(lr as f32)?;
                let speed = progress.samples as f64 / progress.clock.elapsed().as_secs_f64();
                // Samples still to train (this epoch's rest and the epochs after), at this speed;
                // validation time is not in it.
                let left = (self.per_epoch * (cfg.epochs - epoch))
                    .saturating_sub((at.batch * cfg.micro_batch).min(self.per_epoch));
                (self.report)(&format!(
                    "epoch {epoch} step {} loss {:.4}, {speed:.2} samples/s, about {:.0} min of training left",
                    t.step,
                    at.loss_sum / at.loss_n as f64,
                    left as f64 / speed / 60.0
                ));
            }
            // A process alone stops right after the step that saw Ctrl-C; the ranks of a job
            // stop together, at the step whose exchange carried a rank's request.
            let stopping = job.stop > 0 || (!comm.is_distributed() && stop.load(Ordering::Relaxed));
            let every = cfg.save_every > 0 && t.step.is_multiple_of(cfg.save_every as u64) && job.samples > 0;
            if every || stopping {
                self.save(t, at)?;
            }
            if stopping {
                // Every rank says it stopped, whichever rank was asked.
                stop.store(true, Ordering::Relaxed);
                (self.report)(&format!(
                    "interrupted at epoch {epoch} step {}: saved; continue with --resume --out {}",
                    t.step,
                    self.out.display()
                ));
                return Ok(None);
            }
        }
        progress.epoch_samples = progress.samples - samples_before;
        progress.epoch_seconds = began.elapsed().as_secs_f64();
        Ok(Some(lr))
    }

    /// The run's state saved (by rank 0).
    fn save(&self, t: &Trainer, at: &Position) -> Result<()> {
        if self.comm.is_root() {
            t.save(&self.files, at)?;
        }
        Ok(())
    }

    /// An epoch's end: the state saved, then validated and recorded (a run killed in between
    /// re-validates on resume), best.safetensors and curves.png brought up to date.
    fn finish_epoch(
        &self,
        t: &Trainer,
        at: &mut Position,
        lr: f64,
        progress: &Progress,
        records: &mut Vec<Record>,
    ) -> Result<()> {
        let epoch = at.epoch;
        let mean_loss = at.loss_sum / at.loss_n.max(1) as f64;
        *at = Position { epoch: epoch + 1, finished_loss: Some(mean_loss), ..Default::default() };
        self.save(t, at)?;
        let r = self.record(t, epoch + 1, Some(mean_loss), lr)?;
        if !self.comm.is_root() {
            records.push(r);
            return Ok(());
        }
        append_line(&self.files.metrics, &serde_json::to_string(&r)?)?;
        let best = t.keep_best(&self.files, records, &r)?;
        // (A run resumed at an epoch's very end trained none of it here.)
        let pace = match progress.epoch_samples {
            0 => String::new(),
            n => format!(
                " ({n} samples in {:.1} s, {:.2} samples/s)",
                progress.epoch_seconds,
                n as f64 / progress.epoch_seconds
            ),
        };
        (self.report)(&format!(
            "epoch {} done{pace}: loss {mean_loss:.4}, weights {:.3} {:.3} {:.3}; {}{}",
            epoch + 1,
            r.alpha,
            r.beta,
            r.gamma,
            per_set_line(&r),
            if best { " (best so far)" } else { "" },
        ));
        records.push(r);
        let out = self.out;
        let name = out.file_name().map_or_else(|| out.display().to_string(), |n| n.to_string_lossy().into_owned());
        super::curves::training_curves(&out.join("curves.png"), &name, records)
    }
}

/// A new run may not start in a folder that holds one: it would append its records to the old
/// run's metrics.jsonl and replace its checkpoint half-way, and neither run would be whole.
pub fn check_new_run(out: &Path) -> Result<()> {
    let f = RunFiles::new(out);
    if f.metrics.is_file() || f.checkpoint.is_file() {
        bail!(
            "{} already holds a run (metrics.jsonl, checkpoint.safetensors): continue it with --resume, \
             or start it again with --overwrite (which removes the run's files and keeps its data/)",
            out.display()
        );
    }
    Ok(())
}

/// Removes a run's own files from `out` (for `train --overwrite`), keeping everything else.
pub fn remove_run(out: &Path) -> Result<()> {
    for f in RUN_FILES {
        let p = out.join(f);
        if p.is_file() {
            std::fs::remove_file(&p).with_context(|| format!("cannot remove {}", p.display()))?;
        }
    }
    Ok(())
}

/// A validation's metrics per set and their mean, for the progress lines.
fn per_set_line(r: &Record) -> String {
    let one = |m: &Metrics| format!("AbsRel {:.4} d1 {:.4} RMSE {:.3}", m.abs_rel, m.d1, m.rmse);
    let sets: Vec<String> = r.sets.iter().map(|(name, m)| format!("{name} {}", one(m))).collect();
    if sets.len() == 1 {
        return sets[0].clone();
    }
    format!("{}; mean AbsRel {:.4}", sets.join(", "), r.metrics.abs_rel)
}

/// The records of a run's metrics.jsonl (none when it has none yet).
pub fn read_records(path: &Path) -> Result<Vec<Record>> {
    if !path.is_file() {
        return Ok(Vec::new());
    }
    std::fs::read_to_string(path)?
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).with_context(|| format!("{}: a line is not a metrics record", path.display())))
        .collect()
}

/// The settings a resumed run must share with the saved one (config.json's keys).
const FIXED_ON_RESUME: [&str; 12] = [
    "max_depth",
    "loss",
    "silog",
    "loss_weights",
    "con_max_depth",
    "batch",
    "micro_batch",
    "crop",
    "augment",
    "seed",
    "unfreeze_last",
    "weight_decay",
];
