//! The device limits odgpu's kernels are written for (the WebGPU defaults), against what an
//! adapter offers, and the limits a tile keeps within.

use crate::tiles::TileLimits;

/// One limit odgpu's kernels depend on: its name, what odgpu needs (the WebGPU default, which
/// every kernel keeps within) and what the adapter offers.
pub struct LimitNeed {
    pub name: &'static str,
    pub needed: u64,
    pub offered: u64,
}

/// The limits odgpu's kernels depend on, needed against offered (`odgpu info` prints them).
pub fn limit_needs(offered: &wgpu::Limits) -> Vec<LimitNeed> {
    let need = wgpu::Limits::default();
    let row = |name, needed: u64, offered: u64| LimitNeed { name, needed, offered };
    vec![
        row(
            "max_storage_buffers_per_shader_stage",
            need.max_storage_buffers_per_shader_stage as u64,
            offered.max_storage_buffers_per_shader_stage as u64,
        ),
        row(
            "max_storage_textures_per_shader_stage",
            need.max_storage_textures_per_shader_stage as u64,
            offered.max_storage_textures_per_shader_stage as u64,
        ),
        row(
            "max_sampled_textures_per_shader_stage",
            need.max_sampled_textures_per_shader_stage as u64,
            offered.max_sampled_textures_per_shader_stage as u64,
        ),
        row(
            "max_compute_workgroup_storage_size",
            need.max_compute_workgroup_storage_size as u64,
            offered.max_compute_workgroup_storage_size as u64,
        ),
        row(
            "max_compute_invocations_per_workgroup",
            need.max_compute_invocations_per_workgroup as u64,
            offered.max_compute_invocations_per_workgroup as u64,
        ),
        row(
            "max_compute_workgroup_size_x",
            need.max_compute_workgroup_size_x as u64,
            offered.max_compute_workgroup_size_x as u64,
        ),
        row(
            "max_compute_workgroups_per_dimension",
            need.max_compute_workgroups_per_dimension as u64,
            offered.max_compute_workgroups_per_dimension as u64,
        ),
        row(
            "max_storage_buffer_binding_size",
            need.max_storage_buffer_binding_size,
            offered.max_storage_buffer_binding_size,
        ),
        row("max_buffer_size", need.max_buffer_size, offered.max_buffer_size),
        row("max_texture_dimension_2d", need.max_texture_dimension_2d as u64, offered.max_texture_dimension_2d as u64),
        row(
            "max_uniform_buffer_binding_size",
            need.max_uniform_buffer_binding_size,
            offered.max_uniform_buffer_binding_size,
        ),
    ]
}

/// An error naming every limit of `offered` below what odgpu needs, None where all suffice.
pub(super) fn below_baseline(adapter: &str, offered: &wgpu::Limits) -> Option<String> {
    let short: Vec<String> = limit_needs(offered)
        .into_iter()
        .filter(|l| l.offered < l.needed)
        .map(|l| format!("{} is {} (odgpu needs {})", l.name, l.offered, l.needed))
        .collect();
    (!short.is_empty()).then(|| {
        format!(
            "adapter '{adapter}' is below the WebGPU baseline odgpu's kernels are written for: {}",
            short.join("; ")
        )
    })
}

/// The tile limits of a device opened with `limits`.
pub(super) fn tile_limits(limits: &wgpu::Limits) -> TileLimits {
    TileLimits {
        workgroup_storage_bytes: limits.max_compute_workgroup_storage_size,
        invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
        workgroup_side: limits.max_compute_workgroup_size_x.min(limits.max_compute_workgroup_size_y),
    }
}

#[cfg(test)]
mod tests {
    use super::{tile_limits, TileLimits};

    #[test]
    fn the_tiles_webgpu_limits_are_wgpus_defaults() {
        assert_eq!(tile_limits(&wgpu::Limits::default()), TileLimits::WEBGPU);
    }
}
