//! The `odgpu` command line.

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
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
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
