//! The `odgpu` command line.

mod bench;
mod demo;
mod eval;
mod infer;
mod info;
mod project;
mod stereo;
mod synth;
mod train;
mod tune;

use anyhow::Result;
use clap::{Parser, Subcommand};

use odgpu::dist::Comm;
use odgpu::gpu::{DeviceOptions, Gpu, Precision};
use odgpu::gpu::{LimitsChoice, ADAPTER_ENV};

#[derive(Parser)]
#[command(name = "odgpu", version, about = "Metric monocular depth for orchards and vineyards, on any Vulkan GPU")]
struct Cli {
    /// GPU adapter: an index from `odgpu info` or part of its name (also ODGPU_ADAPTER).
    #[arg(long, global = true)]
    adapter: Option<String>,
    /// Device limits: `adapter` (all it offers) or `webgpu` (only the WebGPU defaults, what
    /// embedded GPUs and browsers guarantee); also ODGPU_LIMITS.
    #[arg(long, global = true, value_parser = parse_limits)]
    limits: Option<LimitsChoice>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the GPU adapters, the chosen one, its limits and the optional features in use.
    Info,
    /// Metric depth for an image or a folder of images.
    Infer(infer::InferArgs),
    /// LiDAR scans to sparse depth maps (KITTI raw, or several LiDARs with a rig file).
    Project(project::ProjectArgs),
    /// Dense disparity or depth from a rectified stereo pair (semi-global matching on the GPU).
    Stereo(stereo::StereoArgs),
    /// Generate the synthetic orchard and street data (KITTI layout, stereo, depth, LiDAR).
    Synth(synth::SynthArgs),
    /// The paper's ablation on synthetic data: SiLog against the consistency loss, one budget.
    Demo(demo::DemoArgs),
    /// Train with the paper's method (synthetic data when no dataset is given).
    Train(train::TrainArgs),
    /// Depth metrics of predictions against KITTI-format ground truth.
    Eval(eval::EvalArgs),
    /// Benchmarks.
    Bench(bench::BenchArgs),
    /// Measure the tiled kernels on this device and keep the fastest per shape (its tuning file).
    Tune(tune::TuneArgs),
    /// One candidate of `odgpu tune`, checked and timed (the tuner's child process).
    #[command(hide = true)]
    TuneCandidate(tune::TuneCandidateArgs),
}

/// The global options that choose and open the device.
struct DeviceArgs {
    adapter: Option<String>,
    limits: Option<LimitsChoice>,
    /// `--precision` of infer and bench infer (every other command runs at f32).
    precision: Precision,
}

impl DeviceArgs {
    /// The arguments that open the same device as `gpu` in a child process (the tuner's).
    fn for_child(&self, gpu: &Gpu) -> Vec<String> {
        let mut v = vec!["--adapter".to_string(), gpu.report.index.to_string()];
        match self.limits {
            Some(LimitsChoice::WebGpu) => v.extend(["--limits".to_string(), "webgpu".to_string()]),
            Some(LimitsChoice::Adapter) => v.extend(["--limits".to_string(), "adapter".to_string()]),
            None => {}
        }
        v
    }
}

fn parse_limits(s: &str) -> std::result::Result<LimitsChoice, String> {
    LimitsChoice::parse(s).map_err(|e| e.to_string())
}

fn parse_precision(s: &str) -> std::result::Result<Precision, String> {
    Precision::parse(s).map_err(|e| e.to_string())
}

/// The adapter: --adapter (or ODGPU_ADAPTER) when given; one of several ranks of a job on a
/// machine takes the machine's adapters round-robin by its local rank, and says which. The
/// environment's device options (`ODGPU_KERNELS`, `ODGPU_LIMITS`, `ODGPU_GUARD`), with --limits
/// over ODGPU_LIMITS.
fn open_gpu(device: &DeviceArgs, comm: &Comm) -> Result<Gpu> {
    let adapter = &device.adapter;
    let mut options = DeviceOptions::from_env()?;
    if let Some(l) = device.limits {
        options.limits = l;
    }
    options.precision = device.precision;
    let gpu = open_device(adapter, &options, comm)?;
    note_ignored_tuning(&gpu);
    Ok(gpu)
}

fn open_device(adapter: &Option<String>, options: &DeviceOptions, comm: &Comm) -> Result<Gpu> {
    if comm.is_distributed() {
        let gpu = Gpu::for_rank(adapter.as_deref(), comm.local_rank(), options)?;
        let r = &gpu.report;
        eprintln!(
            "{}adapter [{}] {} (local rank {} of {})",
            comm.prefix(),
            r.index,
            r.name,
            comm.local_rank(),
            comm.local_size()
        );
        return Ok(gpu);
    }
    let wanted = adapter.clone().or_else(|| std::env::var(ADAPTER_ENV).ok()).filter(|s| !s.trim().is_empty());
    Gpu::with_options(wanted.as_deref(), options)
}

/// One line where the device's tuning file was found but not used, and why (every command: the
/// tiles it runs are not the tuned ones).
fn note_ignored_tuning(gpu: &Gpu) {
    if let Some(note) = gpu.tiles.tuning_status().ignored_note() {
        eprintln!("{note}");
    }
}

/// One line from `infer` and `train` on a device without a tuning file: the defaults run, and
/// how to tune (rank 0 only).
fn note_untuned(gpu: &Gpu, comm: &Comm) {
    if let odgpu::tiles::TuningStatus::Missing(path) = gpu.tiles.tuning_status() {
        if comm.rank() == 0 {
            eprintln!(
                "odgpu: no tuning file for {} ({}): the default tiles run; `odgpu tune` measures this device's \
                 kernels (a few minutes)",
                gpu.report.name,
                path.display()
            );
        }
    }
}

/// The commands that do not split their work over ranks refuse to run as several.
fn alone(comm: &Comm, what: &str) -> Result<()> {
    if comm.is_distributed() {
        // Every rank refuses alike, so rank 0 alone says it (no abort).
        return Err(odgpu::dist::every_rank(format!(
            "odgpu {what} runs as one process; under mpirun only train, infer (a folder), stereo --drive and \
             project (a folder) split their work over the ranks"
        )));
    }
    Ok(())
}

pub fn run(comm: &Comm) -> Result<()> {
    let Cli { adapter, limits, command } = Cli::parse();
    let precision = match &command {
        Command::Infer(args) => args.precision,
        Command::Bench(args) => args.precision(),
        _ => Precision::F32,
    };
    let device = DeviceArgs { adapter, limits, precision };
    match command {
        Command::Info => info::run(|| open_gpu(&device, comm)),
        Command::Infer(args) => {
            let gpu = open_gpu(&device, comm)?;
            note_untuned(&gpu, comm);
            infer::run(&gpu, comm, &args)
        }
        Command::Project(args) => project::run(comm, &args),
        Command::Eval(args) => alone(comm, "eval").and_then(|_| eval::run(|| open_gpu(&device, comm), &args)),
        Command::Train(args) => {
            let gpu = open_gpu(&device, comm)?;
            note_untuned(&gpu, comm);
            train::run(&gpu, comm, &args)
        }
        Command::Demo(args) => alone(comm, "demo").and_then(|_| demo::run(&open_gpu(&device, comm)?, &args)),
        Command::Stereo(args) => stereo::run(&open_gpu(&device, comm)?, comm, &args),
        Command::Synth(args) => alone(comm, "synth").and_then(|_| synth::run(|| open_gpu(&device, comm), &args)),
        Command::Bench(args) => alone(comm, "bench").and_then(|_| bench::run(&open_gpu(&device, comm)?, args)),
        Command::Tune(args) => alone(comm, "tune").and_then(|_| {
            let gpu = open_gpu(&device, comm)?;
            tune::run(&gpu, device.for_child(&gpu), &args)
        }),
        Command::TuneCandidate(args) => tune::run_child(&open_gpu(&device, comm)?, &args),
    }
}
