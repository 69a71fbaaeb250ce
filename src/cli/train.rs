//! `odgpu train`: the paper's training, on given datasets or, with none, on generated synthetic data.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{bail, Context, Result};
use clap::Args;

use odgpu::dist::Comm;
use odgpu::gpu::Gpu;
use odgpu::train::{train, AugmentMode, DataSpec, LossKind, LossWeights, LrSchedule, SilogForm, TrainConfig};

#[derive(Args)]
pub struct TrainArgs {
    /// Run folder: config.json, metrics.jsonl, checkpoint.safetensors, best.safetensors,
    /// optimizer.safetensors, curves.png.
    #[arg(long)]
    out: PathBuf,
    /// Training data as PATH:dense or PATH:sparse (a KITTI-style tree or a manifest), repeatable.
    /// Without any, synthetic street (dense) and orchard (sparse) data is generated in OUT/data.
    #[arg(long = "data")]
    data: Vec<String>,
    /// Validation data, as --data.
    #[arg(long = "val")]
    val: Vec<String>,
    /// The model to fine-tune: tiny-synth (default: odgpu's embedded encoder, pretrained on
    /// synthetic scenes, under a fresh head), a checkpoint (DAv2, DINOv2 backbone, odgpu) or a
    /// preset with random weights (vits, vitb, vitl, tiny).
    #[arg(long)]
    model: Option<String>,
    /// What trains the model: `consistency` (the paper's method: SiLog on the LiDAR points and on
    /// the stereo maps, and the consistency loss between them), `sparse` (the paper's baseline:
    /// SiLog on the LiDAR points alone, stereo maps unused) or `sparse+dense` (SiLog on both, no
    /// consistency loss: the control the paper did not run).
    #[arg(long, default_value = "consistency")]
    loss: String,
    /// The SiLog formula: the paper's (sum d^2 / 2N - 0.3 (sum d)^2 / 2N^2) or Depth Anything V2's
    /// (sqrt(mean d^2 - 0.5 mean(d)^2)).
    #[arg(long, default_value = "paper", value_parser = ["paper", "dav2"])]
    silog: String,
    /// How the consistency loss weighs its terms: learned (the paper's: alpha, beta, gamma from
    /// 1.2, 1.2, 0.5, clamped), fixed (kept at 1.2, 1.2, 0.5) or uncertainty (Kendall et al.'s
    /// homoscedastic uncertainty: exp(-s_i) L_i + s_i with s_i learnt).
    #[arg(long, default_value = "learned", value_parser = ["learned", "fixed", "uncertainty"])]
    loss_weights: String,
    /// Compute L_con from SiLog terms over labels up to this depth (m) only, the paper's
    /// suggested range cap (default: every valid label, as the paper trains).
    #[arg(long)]
    con_max_depth: Option<f32>,
    /// The same as --loss-weights fixed.
    #[arg(long, conflicts_with = "loss_weights")]
    fixed_weights: bool,
    /// Learning rate (default 1e-5 as the paper; 1e-3 for the default synthetic run, whose head
    /// starts random).
    #[arg(long)]
    lr: Option<f32>,
    #[arg(long)]
    epochs: Option<usize>,
    /// Cosine annealing period in epochs (default 35 as the paper; the epoch count for the default run).
    #[arg(long)]
    t_max: Option<f64>,
    /// When the cosine rate moves: once per epoch (the paper's, default) or at every optimiser
    /// step, along the same curve in fractional epochs.
    #[arg(long, value_parser = ["epoch", "step"])]
    lr_schedule: Option<String>,
    /// Optimiser steps over which the rate ramps up linearly from lr / N (default 0: none).
    #[arg(long)]
    warmup: Option<usize>,
    /// Samples per optimiser step (default 8, as the paper; 2 for the default synthetic run, whose
    /// fresh head needs more steps than its 64 frames give in batches of 8: 32 steps an epoch).
    #[arg(long)]
    batch: Option<usize>,
    /// Samples per forward pass (gradients accumulate over batch / micro-batch passes).
    #[arg(long)]
    micro_batch: Option<usize>,
    /// Training crop HxW (multiples of 14).
    #[arg(long)]
    crop: Option<String>,
    /// The augmentation: the paper's (random resize in [0.85, 1.15], random crop, random flip) or
    /// none (the centre crop of each image as it is; an image smaller than the crop is skipped
    /// with a message).
    #[arg(long, default_value = "paper", value_parser = ["paper", "none"])]
    augment: String,
    #[arg(long, default_value_t = 0)]
    unfreeze_last: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 80.0)]
    max_depth: f32,
    /// Continue the run in --out exactly where it stopped: at its last saved step (an epoch's end,
    /// a --save-every step, or the step where Ctrl-C stopped it). Without --data and --model the
    /// run's own config.json is used, with --epochs, --lr, --t-max and --save-every as given.
    #[arg(long, conflicts_with = "overwrite")]
    resume: bool,
    /// Start again in an --out that holds a run: its files (config.json, metrics.jsonl, the
    /// checkpoints, curves.png) are removed first; its data/ is kept. Without it (or --resume)
    /// such a folder is refused.
    #[arg(long)]
    overwrite: bool,
    /// Also save the run every N optimiser steps, not only at the end of each epoch.
    #[arg(long)]
    save_every: Option<usize>,
    /// Synthetic data only (no --data): training sequences per domain (street and orchard;
    /// default 4, each of 8 frames; validation 2 sequences of 3 frames).
    #[arg(long)]
    sequences: Option<usize>,
    /// Synthetic data only: frames per training sequence.
    #[arg(long)]
    frames: Option<usize>,
    /// Synthetic data only: validation sequences per domain.
    #[arg(long)]
    val_sequences: Option<usize>,
    /// Synthetic data only: frames per validation sequence.
    #[arg(long)]
    val_frames: Option<usize>,
}

pub(crate) fn parse_crop(s: &str) -> Result<(usize, usize)> {
    let (h, w) = s.split_once(['x', 'X']).with_context(|| format!("--crop {s}: expected HxW"))?;
    Ok((h.trim().parse().context("--crop height")?, w.trim().parse().context("--crop width")?))
}

/// The shape of the default synthetic data: sequences per domain (street and orchard alike) and
/// frames per sequence, for training and validation.
#[derive(Clone, Copy)]
pub(crate) struct DataLayout {
    pub train_sequences: usize,
    pub train_frames: usize,
    pub val_sequences: usize,
    pub val_frames: usize,
}

/// Many short sequences rather than few long ones: a sequence's frames are one scene seen from
/// nearby poses, and with 2 scenes per domain the head learnt those scenes (training loss 0.12
/// against validation AbsRel 0.39 on orchard). The validation frames are spread over 2 scenes
/// per domain for the same reason, so one scene's quirks do not swing the figure.
pub(crate) const DEFAULT_LAYOUT: DataLayout =
    DataLayout { train_sequences: 4, train_frames: 8, val_sequences: 2, val_frames: 3 };

/// The epochs of the default synthetic run (and of each demo arm).
pub(crate) const SYNTHETIC_EPOCHS: usize = 4;

/// The default data: small synthetic sets in `root`/{train,val}/{street,orchard}, generated once,
/// each domain one dataset of several sequences (so each validation set's figure is over several
/// scenes). Seeds: training street `seed`, orchard `seed` + 500, validation 1000 above those.
pub(crate) fn default_data(
    gpu: &Gpu,
    root: &std::path::Path,
    seed: u64,
    layout: DataLayout,
) -> Result<(Vec<DataSpec>, Vec<DataSpec>)> {
    let sizes = [layout.train_sequences, layout.train_frames, layout.val_sequences, layout.val_frames];
    if sizes.contains(&0) {
        bail!("the synthetic data needs at least 1 sequence of 1 frame for training and for validation");
    }
    let mut specs = (Vec::new(), Vec::new());
    for (split, sequences, frames, split_seed) in [
        ("train", layout.train_sequences, layout.train_frames, seed),
        ("val", layout.val_sequences, layout.val_frames, seed + 1000),
    ] {
        for (domain, offset, supervision) in [("street", 0, "dense"), ("orchard", 500, "sparse")] {
            let dir = root.join(split).join(domain);
            if let Ok(info) = odgpu::synth::read_info(&dir) {
                let frames_of: Vec<usize> = info.sequences.iter().map(|q| q.frames).collect();
                if frames_of != vec![frames; sequences] {
                    bail!(
                        "{} holds synthetic data of {} sequence(s) with {:?} frames, not {sequences} x {frames}: \
                         remove it or choose another --out",
                        dir.display(),
                        frames_of.len(),
                        frames_of
                    );
                }
            } else {
                eprintln!("generating the synthetic {split} {domain} data in {} ...", dir.display());
                let street = domain == "street";
                let cfg = odgpu::synth::SynthConfig {
                    out: dir.clone(),
                    street_sequences: if street { sequences } else { 0 },
                    orchard_sequences: if street { 0 } else { sequences },
                    frames,
                    width: 384,
                    height: 288,
                    seed: split_seed + offset,
                    lidar_faults: odgpu::synth::lidar::LidarFaults::REAL,
                };
                let info = odgpu::synth::generate(&cfg, &|_, _| {})?;
                for q in &info.sequences {
                    let dense = street.then_some((gpu, q.focal, q.baseline, 80.0));
                    odgpu::data::prepare::prepare_sequence(&dir.join(&q.name), q.frames, dense)?;
                }
            }
            let list = if split == "train" { &mut specs.0 } else { &mut specs.1 };
            list.push(DataSpec { path: dir, supervision: supervision.into() });
        }
    }
    Ok(specs)
}

/// --lr-schedule and --warmup over the config's.
fn apply_schedule(a: &TrainArgs, cfg: &mut TrainConfig) {
    if let Some(s) = &a.lr_schedule {
        cfg.lr_schedule = if s == "step" { LrSchedule::Step } else { LrSchedule::Epoch };
    }
    cfg.warmup_steps = a.warmup.unwrap_or(cfg.warmup_steps);
}

/// `--resume` with nothing but --out (and what a resume may change): the saved config.json.
fn resume_saved(gpu: &Gpu, comm: &Comm, a: &TrainArgs, config: &std::path::Path) -> Result<()> {
    let mut cfg = TrainConfig::read(config)?;
    cfg.epochs = a.epochs.unwrap_or(cfg.epochs);
    cfg.lr = a.lr.unwrap_or(cfg.lr);
    cfg.t_max = a.t_max.unwrap_or(cfg.t_max);
    apply_schedule(a, &mut cfg);
    cfg.save_every = a.save_every.unwrap_or(cfg.save_every);
    let done = odgpu::train::read_records(&a.out.join("metrics.jsonl")).ok().and_then(|r| r.last().map(|r| r.epoch));
    if done.is_some_and(|e| e >= cfg.epochs) {
        if !comm.is_root() {
            return Ok(());
        }
        println!(
            "{} has finished its {} epochs; give --epochs N (more than that) to train further",
            a.out.display(),
            cfg.epochs
        );
        return Ok(());
    }
    if comm.is_root() {
        eprintln!("resuming with {} (data, model, batch and crop as saved)", config.display());
    }
    run_config(gpu, comm, &cfg, &a.out, true).map(|_| ())
}

/// The default micro-batch: at most 4 samples per forward pass, and under `ranks` processes the
/// largest that splits each batch's passes evenly over them (batch 8 on 2 ranks: 4, one pass
/// each; batch 2 on 2 ranks: 1).
fn default_micro_batch(batch: usize, ranks: usize) -> usize {
    (1..=batch.clamp(1, 4)).rev().find(|m| batch.is_multiple_of(m * ranks)).unwrap_or(batch.clamp(1, 4))
}

pub fn run(gpu: &Gpu, comm: &Comm, a: &TrainArgs) -> Result<()> {
    let loss = LossKind::parse(&a.loss)?;
    let config = a.out.join("config.json");
    if a.resume && !config.is_file() {
        bail!("--resume: {} is not an odgpu run (it has no config.json)", a.out.display());
    }
    // Before anything in the folder is read, cleared or generated: a second process on a folder
    // whose run is going is refused here, naming the other's process id.
    let _lock = if comm.is_root() { Some(odgpu::train::RunLock::acquire(&a.out)?) } else { None };
    if a.resume && a.data.is_empty() && a.model.is_none() {
        return resume_saved(gpu, comm, a, &config);
    }
    // Refused or cleared before any data is generated, by rank 0 alone (the others would race
    // it to the folder).
    if comm.is_root() {
        if a.overwrite {
            odgpu::train::remove_run(&a.out)?;
        } else if !a.resume {
            odgpu::train::check_new_run(&a.out)?;
        }
    }
    let synthetic = a.data.is_empty();
    if !synthetic && [a.sequences, a.frames, a.val_sequences, a.val_frames].iter().any(Option::is_some) {
        bail!("--sequences, --frames, --val-sequences and --val-frames shape the synthetic data; with --data they do nothing");
    }
    let (train_specs, val_specs) = if synthetic {
        let layout = DataLayout {
            train_sequences: a.sequences.unwrap_or(DEFAULT_LAYOUT.train_sequences),
            train_frames: a.frames.unwrap_or(DEFAULT_LAYOUT.train_frames),
            val_sequences: a.val_sequences.unwrap_or(DEFAULT_LAYOUT.val_sequences),
            val_frames: a.val_frames.unwrap_or(DEFAULT_LAYOUT.val_frames),
        };
        // Generated once, by rank 0; the others then find it.
        let made = if comm.is_root() { Some(default_data(gpu, &a.out.join("data"), a.seed, layout)?) } else { None };
        comm.barrier();
        match made {
            Some(specs) => specs,
            None => default_data(gpu, &a.out.join("data"), a.seed, layout)?,
        }
    } else {
        (
            a.data.iter().map(|s| DataSpec::parse(s)).collect::<Result<_>>()?,
            a.val.iter().map(|s| DataSpec::parse(s)).collect::<Result<_>>()?,
        )
    };
    if val_specs.is_empty() {
        bail!("give validation data with --val PATH:dense|sparse (metrics.jsonl records validation)");
    }
    let epochs = a.epochs.unwrap_or(if synthetic { SYNTHETIC_EPOCHS } else { 35 });
    let mut cfg = if synthetic {
        synthetic_config(train_specs, val_specs, loss, epochs, a.seed)
    } else {
        if a.model.is_none() && comm.is_root() {
            eprintln!(
                "no --model: fine-tuning a head on odgpu's embedded tiny-synth encoder (pretrained on \
                 synthetic scenes only); for real images give --model with DINOv2 or Depth Anything V2 weights"
            );
        }
        TrainConfig {
            lr: 1e-5,
            batch: 8,
            t_max: 35.0,
            lr_schedule: LrSchedule::Epoch,
            warmup_steps: 0,
            crop: (518, 518),
            ..synthetic_config(train_specs, val_specs, loss, epochs, a.seed)
        }
    };
    // What the command line says over the defaults.
    if let Some(m) = &a.model {
        cfg.model = m.clone();
    }
    if let Some(c) = &a.crop {
        cfg.crop = parse_crop(c)?;
    }
    cfg.lr = a.lr.unwrap_or(cfg.lr);
    cfg.t_max = a.t_max.unwrap_or(cfg.t_max);
    apply_schedule(a, &mut cfg);
    cfg.max_depth = a.max_depth;
    cfg.silog = if a.silog == "dav2" { SilogForm::Dav2 } else { SilogForm::Paper };
    cfg.augment = if a.augment == "none" { AugmentMode::None } else { AugmentMode::Paper };
    cfg.con_max_depth = a.con_max_depth;
    if let Some(c) = cfg.con_max_depth {
        if !(c > 0.0 && c <= cfg.max_depth) || cfg.loss != LossKind::Consistency {
            bail!("--con-max-depth {c}: needs --loss consistency and a depth in (0, --max-depth {}]", cfg.max_depth);
        }
    }
    cfg.loss_weights = match (a.fixed_weights, a.loss_weights.as_str()) {
        (true, _) | (_, "fixed") => LossWeights::Fixed,
        (_, "uncertainty") => LossWeights::Uncertainty,
        _ => LossWeights::Learned,
    };
    cfg.batch = a.batch.unwrap_or(cfg.batch);
    cfg.micro_batch = a.micro_batch.unwrap_or(default_micro_batch(cfg.batch, comm.size()));
    cfg.unfreeze_last = a.unfreeze_last;
    cfg.save_every = a.save_every.unwrap_or(0);
    run_config(gpu, comm, &cfg, &a.out, a.resume).map(|_| ())
}

/// Set by Ctrl-C: the run saves itself at the next optimiser step and stops.
static STOP: AtomicBool = AtomicBool::new(false);

/// The first Ctrl-C asks the run to save and stop; a second one quits at once.
fn install_interrupt_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let handler = || {
            if STOP.swap(true, Ordering::SeqCst) {
                eprintln!("\nquitting without saving");
                std::process::exit(130);
            }
            eprintln!("\nstopping: saving the run at the next step (Ctrl-C again quits without saving)");
        };
        if let Err(e) = ctrlc::set_handler(handler) {
            eprintln!("warning: Ctrl-C will not save the run ({e})");
        }
    });
}

/// Trains `cfg` into `out` with a progress line; returns the run's records, or an error when
/// Ctrl-C stopped it (the run is saved and resumable).
pub(crate) fn run_config(
    gpu: &Gpu,
    comm: &Comm,
    cfg: &TrainConfig,
    out: &std::path::Path,
    resume: bool,
) -> Result<Vec<odgpu::train::Record>> {
    let bar = indicatif::ProgressBar::new_spinner();
    let t = std::time::Instant::now();
    // Without a terminal (a log file, nohup) the spinner draws nothing: a step line every 30 s.
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let last_line = std::cell::Cell::new(0u64);
    install_interrupt_handler();
    let records = train(gpu, comm, cfg, out, resume, &STOP, &|msg| {
        if msg.starts_with("epoch") && msg.contains("step") && !msg.contains("done") {
            let secs = t.elapsed().as_secs();
            if terminal {
                bar.set_message(format!("{msg} ({secs} s)"));
                bar.tick();
            } else if secs >= last_line.get() + 30 {
                last_line.set(secs);
                eprintln!("{msg} ({secs} s)");
            }
        } else {
            bar.suspend(|| eprintln!("{msg}"));
        }
    })?;
    bar.finish_and_clear();
    if STOP.load(Ordering::SeqCst) {
        // (train sets STOP on every rank of a job when any rank's request stopped it.)
        return Err(odgpu::dist::every_rank(format!(
            "interrupted: the run in {} is saved; continue it with --resume",
            out.display()
        )));
    }
    if let (Some(first), Some(last), true) = (records.first(), records.last(), comm.is_root()) {
        println!(
            "{} epochs in {:.0} s: AbsRel {:.4} -> {:.4} ({:.2} x), run in {}",
            last.epoch,
            t.elapsed().as_secs_f64(),
            first.metrics.abs_rel,
            last.metrics.abs_rel,
            last.metrics.abs_rel / first.metrics.abs_rel,
            out.display()
        );
    }
    Ok(records)
}

/// The default run's settings on the given data (what `odgpu train` uses without --data; with
/// data, the paper's model, learning rate, schedule and crop replace the first four).
pub(crate) fn synthetic_config(
    train: Vec<DataSpec>,
    val: Vec<DataSpec>,
    loss: LossKind,
    epochs: usize,
    seed: u64,
) -> TrainConfig {
    TrainConfig {
        train,
        val,
        model: odgpu::model::pretrained::TINY_SYNTH.into(),
        max_depth: 80.0,
        loss,
        silog: SilogForm::Paper,
        loss_weights: LossWeights::Learned,
        con_max_depth: None,
        lr: 1e-3,
        weight_decay: 0.01,
        t_max: epochs as f64,
        eta_min: 1e-8,
        lr_schedule: LrSchedule::Epoch,
        warmup_steps: 0,
        clip: 1.0,
        // Measured on seed 0 (final street / orchard AbsRel): batch 4 0.234 / 0.262, its orchard
        // figure jumping to 0.596 after epoch 2; batch 2, the same samples in twice the steps,
        // 0.196 / 0.192, improving every epoch on orchard. lr 5e-4 at batch 4 was worse (0.259 /
        // 0.339), so it is the number of updates, not a gentler rate, that the fresh head needs.
        batch: 2,
        micro_batch: 2,
        epochs,
        crop: (210, 280),
        augment: AugmentMode::Paper,
        seed,
        unfreeze_last: 0,
        threads: 2,
        save_every: 0,
        train_files: Vec::new(),
    }
}
