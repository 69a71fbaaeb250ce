//! `odgpu bench`: runs a benchmark of `odgpu::bench` and prints its figures.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

use odgpu::gpu::CompileStat;
use odgpu::gpu::Gpu;
use odgpu::tiles::TiledTile;

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Stereo and LiDAR projection scored against the exact depth of `odgpu synth` data.
    Prep {
        /// A folder written by `odgpu synth`.
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value_t = 64)]
        max_disp: usize,
        /// At most this many frames per sequence.
        #[arg(long, default_value_t = usize::MAX)]
        frames: usize,
        /// Also each LiDAR fault of the data alone (calibration error, range noise, dropout),
        /// none and all: the frames scanned again from the same poses, their labels scored.
        #[arg(long)]
        by_fault: bool,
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
        /// Subgroup GEMM tile as ROWSxCOLS for every GEMM and convolution of the model, instead
        /// of the adapter's default; for tuning on a new adapter (see `bench kernels`).
        #[arg(long, value_parser = parse_tile)]
        gemm_tile: Option<(u32, u32)>,
        /// Storage of the weights and staged operands: f32 or f16 (as `odgpu infer --precision`).
        #[arg(long, default_value = "f32", value_parser = super::parse_precision)]
        precision: odgpu::gpu::Precision,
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
        /// Subgroup GEMM tile as ROWSxCOLS, instead of the adapter's default (see `bench kernels`).
        #[arg(long, value_parser = parse_tile)]
        gemm_tile: Option<(u32, u32)>,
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
        /// Portable (tiled) GEMM tile as WGxRMxCNxBK (invocations per workgroup side, vec4 row
        /// groups and vec4 column groups per invocation, K step), instead of the adapter's default.
        #[arg(long, value_parser = parse_tiled_tile)]
        tiled_tile: Option<TiledTile>,
    },
}

fn parse_tiled_tile(s: &str) -> std::result::Result<TiledTile, String> {
    odgpu::tiles::parse_tiled_tile(s).map_err(|e| e.to_string())
}

/// The compiles `bench infer` measured (each was also reported on stderr as it ran): the total,
/// and the slowest and the most memory-hungry five.
fn print_compiles(compiles: &[CompileStat]) {
    if compiles.is_empty() {
        return;
    }
    let total: f64 = compiles.iter().map(|c| c.seconds).sum();
    println!("  compiles: {} pipelines in {total:.2} s (created and first dispatched, one at a time)", compiles.len());
    let line = |c: &CompileStat| match c.peak_bytes {
        Some(b) => format!("{} [{}] {:.2} s, +{} MB resident", c.entry, c.variant, c.seconds, b >> 20),
        None => format!("{} [{}] {:.2} s", c.entry, c.variant, c.seconds),
    };
    let mut by_time: Vec<&CompileStat> = compiles.iter().collect();
    by_time.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    for c in by_time.iter().take(5) {
        println!("    slowest: {}", line(c));
    }
    let mut by_memory: Vec<&CompileStat> = compiles.iter().filter(|c| c.peak_bytes.is_some()).collect();
    by_memory.sort_by_key(|c| std::cmp::Reverse(c.peak_bytes));
    for c in by_memory.iter().take(3) {
        println!("    most memory: {}", line(c));
    }
}

fn parse_tile(s: &str) -> std::result::Result<(u32, u32), String> {
    let bad = || format!("'{s}' is not ROWSxCOLS with both positive, e.g. 32x2");
    let (r, c) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    match (r.trim().parse::<u32>(), c.trim().parse::<u32>()) {
        (Ok(r), Ok(c)) if r > 0 && c > 0 && r <= 128 && c <= 8 => Ok((r, c)),
        _ => Err(bad()),
    }
}

impl BenchArgs {
    /// The precision the device opens with (only `bench infer` takes one).
    pub fn precision(&self) -> odgpu::gpu::Precision {
        match &self.what {
            BenchWhat::Infer { precision, .. } => *precision,
            _ => odgpu::gpu::Precision::F32,
        }
    }
}

pub fn run(gpu: &Gpu, a: BenchArgs) -> Result<()> {
    match a.what {
        BenchWhat::Prep { data, max_disp, frames, by_fault } => {
            print_adapter_line(gpu);
            let t = std::time::Instant::now();
            let s = odgpu::bench::prep::bench_prep(gpu, &data, max_disp, frames)?;
            println!("{} frames of {} in {:.1} s", s.frames, data.display(), t.elapsed().as_secs_f64());
            println!(
                "stereo (SGM, {max_disp} disparities): bad-2 {:.2} % (missing counted), density {:.1} %, depth AbsRel {:.4}",
                s.stereo_bad2, s.stereo_density, s.stereo_abs_rel
            );
            let bins: Vec<String> = odgpu::bench::prep::RANGES
                .iter()
                .zip(s.stereo_abs_rel_by_range)
                .map(|((lo, hi), a)| format!("{lo}-{hi} m {a:.4}"))
                .collect();
            println!("stereo depth AbsRel by true depth: {}", bins.join(", "));
            println!(
                "occlusion filter: removed {:.0} LiDAR labels per frame, {:.0} of them right (within 5 % of the exact depth)",
                s.filter_removed, s.filter_removed_right
            );
            if let Some(f) = odgpu::synth::read_info(&data)?.lidar_faults {
                println!("LiDAR faults in the data: {}", f.describe());
            }
            println!("LiDAR labels against the exact depth (AbsRel, % off by > 5 %; at depth edges: a step over 10 %, +-2 px):");
            let line = |what: &str, e: &odgpu::bench::prep::LabelError| {
                println!(
                    "  {what:<34} {:>6.0} px/frame  AbsRel {:.4}  {:>5.2} %  | edges {:>5.0} px  AbsRel {:.4}  {:>5.2} %",
                    e.pixels, e.abs_rel, e.wrong, e.edge_pixels, e.edge_abs_rel, e.edge_wrong
                )
            };
            line("occlusion filter off", &s.lidar);
            line("occlusion filter on", &s.lidar_filtered);
            if by_fault {
                let t = std::time::Instant::now();
                let faults = odgpu::bench::prep::bench_faults(&data, frames)?;
                println!(
                    "each fault alone (the same frames scanned again), occlusion filter off / on, in {:.1} s:",
                    t.elapsed().as_secs_f64()
                );
                for f in &faults {
                    line(&format!("{}, filter off", f.name), &f.raw);
                    line(&format!("{}, filter on", f.name), &f.filtered);
                }
            }
            Ok(())
        }
        BenchWhat::Infer { preset, size, width, reps, profile, gemm_tile, precision: _ } => {
            gpu.tiles.set_gemm_tile(gemm_tile);
            print_adapter_line(gpu);
            let b = odgpu::bench::infer::bench_infer(gpu, &preset, size, width.unwrap_or(size), reps.max(1), profile)?;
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
                "  weights {:.1} MiB ({:.1} of them held only as the GEMMs' textures or 16-bit words), staging textures held {:.1} MiB \
                 ({:.1} of them the weights', at most {:.1} in use at once), buffers held {:.1} MiB; \
                 first run (compiling) {:.2} s, {} pipelines made in all",
                mib(b.weights_bytes),
                mib(b.released_bytes),
                mib(b.texture_bytes),
                mib(b.texture_weight_bytes),
                mib(b.texture_peak_bytes),
                mib(b.buffer_bytes),
                b.first_s,
                b.pipelines
            );
            if let Some((allocated, reserved)) = b.allocator {
                println!(
                    "  wgpu allocator: {:.1} MiB allocated in {:.1} MiB of memory blocks",
                    mib(allocated),
                    mib(reserved)
                );
            }
            if let (Some(before), Some(loaded), Some(peak)) = (b.rss_before, b.rss_loaded, b.rss_peak) {
                println!(
                    "  peak resident memory {:.0} MB ({:.0} MB before the model was built, {:.0} MB by the end of its loading)",
                    peak as f64 / 1e6,
                    before as f64 / 1e6,
                    loaded as f64 / 1e6
                );
            }
            let h = b.host;
            println!(
                "  host per forward: {} dispatches in {} submits, {} writes, {} readbacks, {} waits for the device",
                h.dispatches, h.submits, h.writes, h.readbacks, h.waits
            );
            print_compiles(&b.compiles);
            print_kernel_profile(&b.kernels);
            print_tiles(&b.tiles);
            Ok(())
        }
        BenchWhat::Train { preset, crop, micro_batch, unfreeze_last, reps, profile, gemm_tile } => {
            gpu.tiles.set_gemm_tile(gemm_tile);
            print_adapter_line(gpu);
            let crop = super::train::parse_crop(&crop)?;
            let b =
                odgpu::bench::train::bench_train(gpu, &preset, crop, micro_batch, unfreeze_last, reps.max(1), profile)?;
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
            print_tiles(&b.tiles);
            Ok(())
        }
        BenchWhat::Kernels { reps, filter, gemm_tile, tiled_tile } => {
            gpu.tiles.set_gemm_tile(gemm_tile);
            gpu.tiles.set_tiled_tile(tiled_tile);
            print_adapter_line(gpu);
            let rows = odgpu::bench::kernels::bench_kernels(gpu, reps.max(1), filter.as_deref())?;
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

/// With `--profile`: the tile each tuned kernel ran at, by shape key, and where it came from.
fn print_tiles(tiles: &[(odgpu::tiles::TunedKernel, usize, String)]) {
    if tiles.is_empty() {
        return;
    }
    println!("tiles (one profiled run):");
    for (kernel, key, config) in tiles {
        println!("  {:<20} {:<14} {config}", kernel.name(), format!("{}={key}", kernel.key_name()));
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
    let stamps = if gpu.features.timestamps { "yes" } else { "no" };
    println!(
        "adapter [{}] {} ({}, {}), kernels {}, staged operands {}, GPU timestamps {stamps}",
        r.index,
        r.name,
        r.backend,
        r.device_type,
        gpu.kernel_family(),
        gpu.precision.name()
    );
}
