//! The `odgpu` command line.

mod demo;
mod eval;
mod infer;
mod project;
mod stereo;
mod train;

use anyhow::Result;
use clap::{Parser, Subcommand};

use odgpu::gpu::{context::ADAPTER_ENV, list_adapters, Gpu};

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
    Synth {
        /// Output folder.
        #[arg(long)]
        out: std::path::PathBuf,
        /// Street-like sequences (dense depth kept: the KITTI role).
        #[arg(long, default_value_t = 2)]
        street: usize,
        /// Orchard sequences (sparse LiDAR depth only in training).
        #[arg(long, default_value_t = 2)]
        orchard: usize,
        /// Frames per sequence.
        #[arg(long, default_value_t = 16)]
        frames: usize,
        #[arg(long, default_value_t = 384)]
        width: usize,
        #[arg(long, default_value_t = 288)]
        height: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Only render: skip writing the training layers (sparse depth from the LiDARs, dense
        /// depth from stereo for the street sequences).
        #[arg(long)]
        no_prepare: bool,
    },
    /// The paper's ablation on synthetic data: SiLog against the consistency loss, one budget.
    Demo(demo::DemoArgs),
    /// Train with the paper's method (synthetic data when no dataset is given).
    Train(train::TrainArgs),
    /// Depth metrics of predictions against KITTI-format ground truth.
    Eval(eval::EvalArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Stereo and LiDAR projection scored against the exact depth of `odgpu synth` data.
    Prep {
        /// A folder written by `odgpu synth`.
        #[arg(long)]
        data: std::path::PathBuf,
        #[arg(long, default_value_t = 64)]
        max_disp: usize,
        /// At most this many frames per sequence.
        #[arg(long, default_value_t = usize::MAX)]
        frames: usize,
    },
    /// Time per image and peak GPU memory of a random model, encoder and head separately.
    Infer {
        #[arg(long, default_value = "vits")]
        preset: String,
        /// Network input height (a multiple of 14).
        #[arg(long, default_value_t = 518)]
        size: usize,
        /// Network input width (default: the height).
        #[arg(long)]
        width: Option<usize>,
        /// Timed runs after one warm-up (the median is printed).
        #[arg(long, default_value_t = 3)]
        reps: usize,
        /// Also time every kernel of one more run (each dispatch waited for alone).
        #[arg(long)]
        profile: bool,
    },
    /// Time of one training step of a random model on a synthetic batch: forward, backward and
    /// optimiser update, and the peak GPU memory.
    Train {
        #[arg(long, default_value = "vits")]
        preset: String,
        /// Crop HxW (multiples of 14).
        #[arg(long, default_value = "518x518")]
        crop: String,
        /// Samples per forward pass.
        #[arg(long, default_value_t = 1)]
        micro_batch: usize,
        #[arg(long, default_value_t = 0)]
        unfreeze_last: usize,
        /// Timed steps after one warm-up (the median is printed).
        #[arg(long, default_value_t = 3)]
        reps: usize,
        /// Also time every kernel of one more step (each dispatch waited for alone).
        #[arg(long)]
        profile: bool,
    },
    /// Time per kernel at ViT-S and DPT sizes.
    Kernels {
        /// Timed repetitions per kernel (the median is printed).
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Only kernels whose name contains this.
        #[arg(long)]
        filter: Option<String>,
        /// Subgroup GEMM tile as ROWSxCOLS (rows per workgroup x vec4 column groups per lane),
        /// instead of the adapter's default; for tuning on a new adapter.
        #[arg(long, value_parser = parse_tile)]
        gemm_tile: Option<(u32, u32)>,
    },
}

fn parse_tile(s: &str) -> std::result::Result<(u32, u32), String> {
    let bad = || format!("'{s}' is not ROWSxCOLS with both positive, e.g. 32x2");
    let (r, c) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    match (r.trim().parse::<u32>(), c.trim().parse::<u32>()) {
        (Ok(r), Ok(c)) if r > 0 && c > 0 && r <= 128 && c <= 8 => Ok((r, c)),
        _ => Err(bad()),
    }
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
        Command::Info => info(&cli.adapter),
        Command::Infer(args) => infer::run(&open_gpu(&cli.adapter)?, &args),
        Command::Project(args) => project::run(&args),
        Command::Eval(args) => eval::run(|| open_gpu(&cli.adapter), &args),
        Command::Train(args) => train::run(&open_gpu(&cli.adapter)?, &args),
        Command::Demo(args) => demo::run(&open_gpu(&cli.adapter)?, &args),
        Command::Stereo(args) => stereo::run(&open_gpu(&cli.adapter)?, &args),
        Command::Synth { out, street, orchard, frames, width, height, seed, no_prepare } => {
            let cfg = odgpu::synth::SynthConfig {
                out,
                street_sequences: street,
                orchard_sequences: orchard,
                frames,
                width,
                height,
                seed,
            };
            let bar = indicatif::ProgressBar::new(((street + orchard) * frames) as u64);
            let t = std::time::Instant::now();
            let info = odgpu::synth::generate(&cfg, &|done, _| bar.set_position(done as u64))?;
            bar.finish_and_clear();
            println!(
                "{} sequences x {} frames at {}x{} -> {} in {:.1} s",
                info.sequences.len(),
                frames,
                width,
                height,
                cfg.out.display(),
                t.elapsed().as_secs_f64()
            );
            for s in &info.sequences {
                println!(
                    "  {:<12} {:?}, focal {} px, baseline {:.3} m, {}",
                    s.name, s.domain, s.focal, s.baseline, s.lighting
                );
            }
            if !no_prepare {
                let gpu = open_gpu(&cli.adapter)?;
                let t = std::time::Instant::now();
                let bar = indicatif::ProgressBar::new(info.sequences.len() as u64);
                for s in &info.sequences {
                    let dense = (s.domain == odgpu::synth::Domain::Street).then_some((&gpu, s.focal, s.baseline, 80.0));
                    odgpu::data::prepare::prepare_sequence(&cfg.out.join(&s.name), s.frames, dense)?;
                    bar.inc(1);
                }
                bar.finish_and_clear();
                println!(
                    "training layers: sparse LiDAR depth (3 units, occlusion-filtered) for every sequence, dense \
                     stereo depth for the street ones, in {:.1} s",
                    t.elapsed().as_secs_f64()
                );
            }
            Ok(())
        }
        Command::Bench { what: BenchWhat::Prep { data, max_disp, frames } } => {
            let gpu = open_gpu(&cli.adapter)?;
            print_adapter_line(&gpu);
            let t = std::time::Instant::now();
            let s = odgpu::bench_prep::bench_prep(&gpu, &data, max_disp, frames)?;
            println!("{} frames of {} in {:.1} s", s.frames, data.display(), t.elapsed().as_secs_f64());
            println!(
                "stereo (SGM, {max_disp} disparities): bad-2 {:.2} % (missing counted), density {:.1} %, depth AbsRel {:.4}",
                s.stereo_bad2, s.stereo_density, s.stereo_abs_rel
            );
            let bins: Vec<String> = odgpu::bench_prep::RANGES
                .iter()
                .zip(s.stereo_abs_rel_by_range)
                .map(|((lo, hi), a)| format!("{lo}-{hi} m {a:.4}"))
                .collect();
            println!("stereo depth AbsRel by true depth: {}", bins.join(", "));
            println!(
                "LiDAR (3 units via the rig): {:.0} pixels per frame, AbsRel {:.4}, {:.2} % off the truth by > 5 %",
                s.lidar_pixels, s.lidar_abs_rel, s.lidar_wrong
            );
            println!(
                "occlusion filter: {:.2} % wrong after it; removed {:.0} pixels per frame, {:.0} of them right",
                s.lidar_wrong_filtered, s.filter_removed, s.filter_removed_right
            );
            Ok(())
        }
        Command::Bench { what: BenchWhat::Infer { preset, size, width, reps, profile } } => {
            let gpu = open_gpu(&cli.adapter)?;
            print_adapter_line(&gpu);
            let b = odgpu::bench_infer::bench_infer(&gpu, &preset, size, width.unwrap_or(size), reps.max(1), profile)?;
            let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
            println!(
                "{} ({} parameters) at {}x{} (HxW), median of {}:",
                b.preset,
                b.params,
                b.height,
                b.width,
                reps.max(1)
            );
            println!("  encoder  {:>8.3} s   peak {:>8.1} MiB of activations", b.encoder_s, mib(b.encoder_peak));
            println!("  head     {:>8.3} s   peak {:>8.1} MiB of activations", b.head_s, mib(b.head_peak));
            println!("  total    {:>8.3} s per image", b.encoder_s + b.head_s);
            println!(
                "  weights {:.1} MiB, staging textures held {:.1} MiB; first run (compiling pipelines) {:.2} s",
                mib(b.weights_bytes),
                mib(b.texture_bytes),
                b.first_s
            );
            print_kernel_profile(&b.kernels);
            Ok(())
        }
        Command::Bench { what: BenchWhat::Train { preset, crop, micro_batch, unfreeze_last, reps, profile } } => {
            let gpu = open_gpu(&cli.adapter)?;
            print_adapter_line(&gpu);
            let crop = train::parse_crop(&crop)?;
            let b = odgpu::train::bench::bench_train(
                &gpu,
                &preset,
                crop,
                micro_batch,
                unfreeze_last,
                reps.max(1),
                profile,
            )?;
            let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
            println!(
                "{} at {}x{}, micro-batch {}, last {} encoder blocks unfrozen ({} trainable parameters), median of {}:",
                b.preset,
                b.crop.0,
                b.crop.1,
                b.micro_batch,
                b.unfreeze_last,
                b.trainable,
                reps.max(1)
            );
            let step = b.forward_s + b.backward_s + b.optimizer_s;
            println!("  forward    {:>8.3} s  (encoder, head and losses)", b.forward_s);
            println!("  backward   {:>8.3} s", b.backward_s);
            println!("  optimizer  {:>8.3} s  (clip and AdamW)", b.optimizer_s);
            println!("  step       {:>8.3} s  = {:.3} samples/s", step, b.micro_batch as f64 / step);
            println!(
                "  peak {:.1} MiB of activations and gradients above {:.1} MiB of weights and moments",
                mib(b.peak),
                mib(b.weights_bytes)
            );
            print_kernel_profile(&b.kernels);
            Ok(())
        }
        Command::Bench { what: BenchWhat::Kernels { reps, filter, gemm_tile } } => {
            let gpu = open_gpu(&cli.adapter)?;
            gpu.set_gemm_tile(gemm_tile);
            print_adapter_line(&gpu);
            let rows = odgpu::bench::bench_kernels(&gpu, reps.max(1), filter.as_deref())?;
            println!("{:<20} {:<44} {:>10} {:>10} {:>15}", "kernel", "shape", "wall ms", "gpu ms", "rate (wall)");
            for r in rows {
                let rate = r.rate.map(|(v, u)| format!("{v:.2} {u}")).unwrap_or_default();
                let gpu = r.gpu_seconds.map(|g| format!("{:.3}", g * 1e3)).unwrap_or_else(|| "-".into());
                println!("{:<20} {:<44} {:>10.3} {:>10} {:>15}", r.name, r.shape, r.seconds * 1e3, gpu, rate);
            }
            Ok(())
        }
    }
}

/// The `--profile` table: kernel, dispatches, seconds and share of one profiled run.
fn print_kernel_profile(kernels: &[(&'static str, u32, f64)]) {
    if kernels.is_empty() {
        return;
    }
    let total: f64 = kernels.iter().map(|k| k.2).sum();
    println!("per kernel (one profiled run, {total:.3} s in all):");
    for (name, n, secs) in kernels {
        println!("  {name:<36} {n:>5} x  {:>8.3} s  {:>5.1} %", secs, 100.0 * secs / total);
    }
}

fn print_adapter_line(gpu: &Gpu) {
    let r = &gpu.report;
    let subgroups = match gpu.subgroup_size {
        Some(s) => format!("on (size {s})"),
        None => "off".into(),
    };
    let stamps = if gpu.features.timestamps { "yes" } else { "no" };
    println!(
        "adapter [{}] {} ({}, {}), subgroup kernels {subgroups}, GPU timestamps {stamps}",
        r.index, r.name, r.backend, r.device_type
    );
}

fn info(adapter: &Option<String>) -> Result<()> {
    let all = list_adapters();
    println!("adapters found ({} to choose with --adapter or {ADAPTER_ENV}):", all.len());
    for a in &all {
        println!(
            "  [{}] {} ({}, {}; driver {} {})",
            a.index, a.name, a.backend, a.device_type, a.driver, a.driver_info
        );
    }
    let gpu = open_gpu(adapter)?;
    let r = &gpu.report;
    println!("chosen: [{}] {}", r.index, r.name);
    let l = &gpu.limits;
    println!("limits:");
    println!("  max_buffer_size                      {} MiB", l.max_buffer_size >> 20);
    println!("  max_storage_buffer_binding_size      {} MiB", (l.max_storage_buffer_binding_size as u64) >> 20);
    println!("  max_storage_buffers_per_shader_stage {}", l.max_storage_buffers_per_shader_stage);
    println!("  max_compute_workgroup_storage_size   {} KiB", l.max_compute_workgroup_storage_size >> 10);
    println!("  max_compute_invocations_per_workgroup {}", l.max_compute_invocations_per_workgroup);
    println!("  max_compute_workgroups_per_dimension {}", l.max_compute_workgroups_per_dimension);
    println!("  subgroup size                        {}..{}", r.subgroup_min_size, r.subgroup_max_size);
    println!("features in use:");
    println!(
        "  subgroups        {}",
        match gpu.subgroup_size {
            Some(s) => format!("yes (fast matmul specialised for {s} lanes)"),
            None if gpu.features.subgroups => "available, size not fixed: fallback kernels".into(),
            None => "no: fallback kernels".into(),
        }
    );
    println!(
        "  timestamp queries {}",
        if gpu.features.timestamps { "yes" } else { "no (benchmarks use the host clock)" }
    );
    println!(
        "  shader f16       {}",
        if gpu.features.f16_available { "available, not used (all kernels are f32)" } else { "not available" }
    );
    Ok(())
}
