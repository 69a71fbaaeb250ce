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

use anyhow::Result;
use clap::{Parser, Subcommand};

use odgpu::gpu::Gpu;

#[derive(Parser)]
#[command(name = "odgpu", version, about = "Metric monocular depth for orchards and vineyards, on any Vulkan GPU")]
struct Cli {
    /// GPU adapter: an index from `odgpu info` or part of its name (also ODGPU_ADAPTER).
    #[arg(long, global = true)]
    adapter: Option<String>,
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
}

fn open_gpu(adapter: &Option<String>) -> Result<Gpu> {
    match adapter {
        Some(a) => Gpu::with_adapter(Some(a)),
        None => Gpu::new(),
    }
}

pub fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Info => info::run(|| open_gpu(&cli.adapter)),
        Command::Infer(args) => infer::run(&open_gpu(&cli.adapter)?, &args),
        Command::Project(args) => project::run(&args),
        Command::Eval(args) => eval::run(|| open_gpu(&cli.adapter), &args),
        Command::Train(args) => train::run(&open_gpu(&cli.adapter)?, &args),
        Command::Demo(args) => demo::run(&open_gpu(&cli.adapter)?, &args),
        Command::Stereo(args) => stereo::run(&open_gpu(&cli.adapter)?, &args),
        Command::Synth(args) => synth::run(|| open_gpu(&cli.adapter), &args),
        Command::Bench(args) => bench::run(&open_gpu(&cli.adapter)?, args),
    }
}
