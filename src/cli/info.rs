//! `odgpu info`: the adapters Vulkan offers, the chosen one, its limits and the optional features
//! odgpu uses on it.

use anyhow::Result;

use odgpu::gpu::{limit_needs, ADAPTER_ENV};
use odgpu::gpu::{list_adapters, Gpu};

fn wgpu_defaults() -> odgpu::gpu::WgpuLimits {
    odgpu::gpu::WgpuLimits::default()
}

/// A limit's value, in MiB where it is a byte count of a MiB or more.
fn show(v: u64) -> String {
    if v >= 1 << 20 && v.is_multiple_of(1 << 20) {
        format!("{} MiB", v >> 20)
    } else {
        v.to_string()
    }
}

/// Lists the adapters before opening the chosen one, so the list shows even when that fails.
pub fn run(open_gpu: impl FnOnce() -> Result<Gpu>) -> Result<()> {
    let all = list_adapters();
    println!("adapters found ({} to choose with --adapter or {ADAPTER_ENV}):", all.len());
    for a in &all {
        println!(
            "  [{}] {} ({}, {}; driver {} {})",
            a.index, a.name, a.backend, a.device_type, a.driver, a.driver_info
        );
    }
    let gpu = open_gpu()?;
    let r = &gpu.report;
    println!("chosen: [{}] {}", r.index, r.name);
    let webgpu = gpu.limits == wgpu_defaults();
    println!(
        "limits ({}):",
        if webgpu { "the WebGPU defaults, ODGPU_LIMITS=webgpu or --limits webgpu" } else { "all the adapter offers" }
    );
    println!("  {:<40} {:>12} {:>12} {:>12}", "", "odgpu needs", "offered", "in use");
    let in_use = limit_needs(&gpu.limits);
    for (need, used) in limit_needs(&gpu.adapter_limits).iter().zip(&in_use) {
        println!("  {:<40} {:>12} {:>12} {:>12}", need.name, show(need.needed), show(need.offered), show(used.offered));
    }
    println!("  subgroup size                        {}..{}", r.subgroup_min_size, r.subgroup_max_size);
    println!("features in use:");
    println!(
        "  subgroups        {}",
        match gpu.subgroup_size {
            Some(s) => format!("yes, fixed at {s} lanes"),
            None if gpu.features.subgroups => "available, size not fixed".into(),
            None if r.subgroup_min_size == r.subgroup_max_size && r.subgroup_min_size >= 4 => {
                "off (ODGPU_KERNELS=portable)".into()
            }
            None => "no".into(),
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
    let tile = odgpu::kernels::matmul_tiled::tiled_tile(&gpu);
    println!(
        "kernels: {}{} (ODGPU_KERNELS=auto|subgroup|portable)",
        gpu.kernel_family(),
        if gpu.subgroup_size.is_none() {
            format!(", GEMM tile {}x{} from {}x{} invocations", tile.rows(), tile.cols(), tile.wg, tile.wg)
        } else {
            String::new()
        }
    );
    println!("tiles: {}", gpu.tiles.plan().describe());
    print_tuning(&gpu);
    Ok(())
}

/// The tuning file: where it is, whether it is used, and its table.
fn print_tuning(gpu: &Gpu) {
    use odgpu::tiles::{TuningFile, TuningStatus};
    match gpu.tiles.tuning_status() {
        TuningStatus::Off => println!("tuning: off (ODGPU_TUNE=off); the tiles above run"),
        TuningStatus::NoCacheDir => {
            println!("tuning: no cache folder (set XDG_CACHE_HOME or HOME); the tiles above run")
        }
        TuningStatus::Missing(p) => {
            println!("tuning: none for this device ({}); `odgpu tune` measures its kernels", p.display())
        }
        TuningStatus::Ignored(p, why) => println!("tuning: {} ignored: {why}", p.display()),
        TuningStatus::Set => println!("tuning: set by the program"),
        TuningStatus::Loaded(p) => {
            println!("tuning: {} (over the tiles above)", p.display());
            if let Ok(Some(file)) = TuningFile::read(&p) {
                for run in &file.runs {
                    println!("  tuned for {} in {:.0} s ({} candidates)", run.what, run.seconds, run.candidates_tried);
                }
                print_choices(&file.choices);
            }
        }
    }
}

/// kernel, shape key, winner and its time against the plan's.
pub fn print_choices(choices: &[odgpu::tiles::Choice]) {
    println!(
        "  {:<20} {:<14} {:>10} {:>11} {:>10} {:>11} {:>8}",
        "kernel", "shape", "tuned", "ms/pass", "default", "ms/pass", "speedup"
    );
    for c in choices {
        let shape = c.shape.map_or("any".to_string(), |k| format!("{}={k}", c.kernel.key_name()));
        let (dms, speed) = match c.default_ms {
            Some(d) => (format!("{d:.2}"), format!("{:.2}x", d / c.ms.max(1e-9))),
            None => ("-".into(), "-".into()),
        };
        println!(
            "  {:<20} {:<14} {:>10} {:>11.2} {:>10} {:>11} {:>8}",
            c.kernel.name(),
            shape,
            c.config,
            c.ms,
            c.default_config,
            dms,
            speed
        );
    }
}
