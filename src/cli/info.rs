//! `odgpu info`: the adapters Vulkan offers, the chosen one, its limits and the optional features
//! odgpu uses on it.

use anyhow::Result;

use odgpu::gpu::{context::ADAPTER_ENV, list_adapters, Gpu};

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
    let l = &gpu.limits;
    println!("limits:");
    println!("  max_buffer_size                      {} MiB", l.max_buffer_size >> 20);
    println!("  max_storage_buffer_binding_size      {} MiB", l.max_storage_buffer_binding_size >> 20);
    println!("  max_storage_buffers_per_shader_stage {}", l.max_storage_buffers_per_shader_stage);
    println!("  max_compute_workgroup_storage_size   {} KiB", l.max_compute_workgroup_storage_size >> 10);
    println!("  max_compute_invocations_per_workgroup {}", l.max_compute_invocations_per_workgroup);
    println!("  max_compute_workgroups_per_dimension {}", l.max_compute_workgroups_per_dimension);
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
    println!("tiles: {}", gpu.plan().describe());
    Ok(())
}
