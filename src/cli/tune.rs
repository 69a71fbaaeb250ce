//! `odgpu tune`: measure the tiled kernels on this device and write the winners to its tuning
//! file; and `odgpu tune-candidate`, the child process that checks and times one candidate.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use odgpu::gpu::Gpu;
use odgpu::tiles::{Config, Tunable, TunedKernel};
use odgpu::tune::candidate::run_candidate;
use odgpu::tune::run::{tune, TuneOptions};

#[derive(Args)]
pub struct TuneArgs {
    /// Model size whose shapes are tuned: tiny, vits, vitb, vitl.
    #[arg(long, default_value = "vits")]
    preset: String,
    /// Network input height (a multiple of 14).
    #[arg(long, default_value_t = 518)]
    size: usize,
    /// Network input width (default: --size).
    #[arg(long)]
    width: Option<usize>,
    /// Also a training step's shapes (the backward's GEMMs and the attention backward).
    #[arg(long)]
    train: bool,
    /// Stop trying candidates after this many seconds (the defaults are tried first).
    #[arg(long, default_value_t = 180.0)]
    budget_s: f64,
    /// Kill a candidate's process past this many seconds...
    #[arg(long, default_value_t = 60.0)]
    candidate_timeout_s: f64,
    /// ... or past this many MB resident (a driver's shader compiler can take gigabytes).
    #[arg(long, default_value_t = 4000)]
    candidate_memory_mb: u64,
    /// Timed runs per shape (after a warm-up run); the median counts.
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Keep a tile only where it beats the one that would run otherwise by more than this
    /// fraction (each tile is pipelines more to compile and hold; smaller gains are mostly noise).
    /// (On a 2-core VM whose speed drifts, the plan measured against itself differs by up to
    /// 10 %.)
    #[arg(long, default_value_t = 0.10)]
    margin: f64,
    /// Keep a shape's own tile only where it saves this share of the pass's time in the tuned
    /// kernels (on lavapipe each extra tile holds up to about 30 MB of compiled pipelines).
    #[arg(long, default_value_t = 0.01)]
    min_gain: f64,
    /// Leave out a tile whose compile took more than this many MB of resident memory above the
    /// plan's tile's (on SwiftShader a 32-row GEMM's compile took 200 MB more than the plan's
    /// 16 rows, which every pass then peaks at); its time does not matter then.
    #[arg(long, default_value_t = 64)]
    max_extra_mb: u64,
    /// Try the candidates that blew up or failed before on this driver again.
    #[arg(long)]
    retry_refused: bool,
    /// Write the tuning file here instead of the cache folder's file for this device.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(gpu: &Gpu, device_args: Vec<String>, args: &TuneArgs) -> Result<()> {
    let r = &gpu.report;
    println!(
        "adapter: [{}] {} ({}, driver {} {}); kernels: {}",
        r.index,
        r.name,
        r.backend,
        r.driver,
        r.driver_info,
        gpu.kernel_family()
    );
    let o = TuneOptions {
        preset: args.preset.clone(),
        height: args.size,
        width: args.width.unwrap_or(args.size),
        train: args.train,
        budget_s: args.budget_s,
        candidate_timeout_s: args.candidate_timeout_s,
        candidate_memory_mb: args.candidate_memory_mb,
        reps: args.reps.max(1),
        margin: args.margin.max(0.0),
        min_gain: args.min_gain.max(0.0),
        max_extra_mb: args.max_extra_mb,
        retry_refused: args.retry_refused,
        out: args.out.clone(),
        device_args,
    };
    let report = tune(gpu, &o)?;
    println!(
        "tuned {} candidates in {:.0} s; {} refused; wrote {}",
        report.tried,
        report.seconds,
        report.refused.len(),
        report.path.display()
    );
    for r in &report.refused {
        println!("  refused: {} {}: {}", r.kernel.name(), r.config, r.why);
    }
    super::info::print_choices(&report.choices);
    let untold = report
        .shapes
        .keys()
        .filter(|(k, key)| !report.choices.iter().any(|c| c.kernel == *k && c.shape == Some(*key)))
        .count();
    if untold > 0 {
        println!(
            "  ({untold} more shape keys run the any-shape tile: no candidate beat it there by more than {:.0} % and \
             {:.0} % of the pass)",
            args.margin * 100.0,
            args.min_gain * 100.0
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct TuneCandidateArgs {
    #[arg(long)]
    kernel: String,
    #[arg(long)]
    config: String,
    /// The recorded shapes (JSON, written by `odgpu tune`).
    #[arg(long)]
    shapes: PathBuf,
    #[arg(long, default_value_t = 3)]
    reps: usize,
}

/// The child: prints one `TIME {json}` line per shape of its kernel and one `COMPILE {json}`
/// line; an error (exit 1) when the candidate does not build, is wrong or fails.
pub fn run_child(gpu: &Gpu, args: &TuneCandidateArgs) -> Result<()> {
    let kernel = TunedKernel::parse(&args.kernel)?;
    let config = Config::parse(kernel, &args.config)?;
    let text = std::fs::read_to_string(&args.shapes).with_context(|| format!("reading {}", args.shapes.display()))?;
    let shapes: Vec<Tunable> =
        serde_json::from_str(&text).with_context(|| format!("{} is not a list of shapes", args.shapes.display()))?;
    let (times, cost) = run_candidate(gpu, kernel, config, &shapes, args.reps)?;
    for t in times {
        println!("TIME {}", serde_json::to_string(&t)?);
    }
    println!("COMPILE {}", serde_json::to_string(&cost)?);
    Ok(())
}
