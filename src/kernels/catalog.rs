//! Every pipeline odgpu can build: each shader file's entry points with each specialisation the
//! launchers make (kernel family, subgroup width, the tiles of every kernel plan, fused
//! variants), as the keys the launchers make them with. The shader tests translate every one of
//! them through naga for Vulkan, Metal and DX12, and a model run checks that it made no pipeline
//! the catalog lacks.

use super::attention::subgroup_key as attention_subgroup_key;
use super::attention_subgroup_backward::{subgroup_backward_key, Side};
use super::matmul_tiled::tiled_key;
use super::{conv2d_subgroup, layernorm, matmul};
use crate::gpu::shaders::{shader_text, KernelKey, SHADER_FILES};
use crate::tiles::{candidates, Config, KernelPlan, TileLimits, TiledTile, TunedKernel};

/// The subgroup widths adapters report: 4 to 16 on CPU drivers and mobile GPUs, 32 on NVIDIA,
/// Apple and RDNA in wave32, 64 on GCN and RDNA in wave64, 128 on some Adreno.
pub const SUBGROUP_SIZES: [u32; 6] = [4, 8, 16, 32, 64, 128];

/// Head widths in vec4s the attention kernels are specialised for: 64 dims (every DINOv2 size)
/// and 32 (small test models).
pub const HEAD_DIMS4: [u32; 2] = [16, 8];

/// Disparity ranges the stereo kernels are specialised for (`odgpu stereo --max-disp`, any
/// value; these are the common ones).
pub const STEREO_DISPARITIES: [u32; 4] = [64, 128, 192, 256];

/// Files whose kernels take no specialisation: every entry point as it is.
const PLAIN_FILES: [&str; 14] = [
    "conv2d",
    "conv_transpose2d",
    "elementwise",
    "half",
    "layernorm",
    "loss",
    "matmul",
    "matmul_pack",
    "optim",
    "reduce",
    "resample",
    "softmax",
    "tokens",
    "stereo",
];

/// Whether a key needs the subgroup capability (the subgroup family's kernels).
pub fn needs_subgroups(key: &KernelKey) -> bool {
    key.consts.contains("const SG:")
}

/// Every entry point of one shader file, as named in the file (`@compute ... fn name`).
fn entry_points(file: &str) -> Vec<&'static str> {
    let text = shader_text(file);
    let mut names = Vec::new();
    let mut after_compute = false;
    for line in text.lines() {
        let l = line.trim();
        if l.starts_with("@compute") {
            after_compute = true;
        }
        if after_compute {
            if let Some(rest) = l.split("fn ").nth(1) {
                let name = rest.split('(').next().unwrap_or("").trim().to_string();
                // Entry names live as long as the process, like the launchers' literals.
                names.push(&*Box::leak(name.into_boxed_str()));
                after_compute = false;
            }
        }
    }
    names
}

/// The keys of the kernels that take no subgroups (both families run them), and of the portable
/// family's GEMM and attention.
fn portable_keys() -> Vec<KernelKey> {
    let mut keys = Vec::new();
    for file in PLAIN_FILES {
        for entry in entry_points(file) {
            if file == "stereo" {
                for d in STEREO_DISPARITIES {
                    keys.push(KernelKey::new("stereo", entry).with_consts(format!("const MAXD: u32 = {d}u;")));
                }
            } else {
                keys.push(KernelKey::new(file, entry));
            }
        }
    }
    for entry in entry_points("attention") {
        for hd4 in HEAD_DIMS4 {
            keys.push(KernelKey::new("attention", entry).with_consts(format!("const HD4: u32 = {hd4}u;")));
        }
    }
    let mut tiles: Vec<TiledTile> = KernelPlan::every(None).iter().map(|p| p.tiled_tile).collect();
    // And every tile `odgpu tune` may pick.
    for c in candidates(TunedKernel::PortableGemm, None, &TileLimits::WEBGPU) {
        if let Config::Tiled(t) = c {
            tiles.push(t);
        }
    }
    let mut seen = std::collections::HashSet::new();
    tiles.retain(|t| seen.insert((t.wg, t.rm, t.cn, t.bk)));
    for t in tiles {
        for a_mode in 0..3 {
            // B in 16 bits only for a matrix A: the Linear weights at --precision f16.
            let halves: &[bool] = if a_mode == 0 { &[false, true] } else { &[false] };
            for flags in 0..8u32 {
                for &half in halves {
                    keys.push(tiled_key(t, a_mode, flags & 1 != 0, flags & 2 != 0, flags & 4 != 0, half));
                }
            }
        }
    }
    keys
}

/// The subgroup family's keys at `sg` lanes, for the tiles of every plan and every candidate
/// `odgpu tune` may pick.
fn subgroup_keys(sg: u32) -> Vec<KernelKey> {
    let mut keys = vec![layernorm::subgroup_key(sg), layernorm::packed_subgroup_key(sg)];
    let limits = TileLimits::WEBGPU;
    for c in candidates(TunedKernel::Gemm, Some(sg), &limits) {
        if let Config::Tile(rows, c) = c {
            for lane_loop in [false, true] {
                keys.push(matmul::scaled_subgroup_key(sg, rows, c, false, lane_loop));
                keys.push(matmul::scaled_subgroup_key(sg, rows, c, true, lane_loop));
            }
            keys.push(conv2d_subgroup::weight_grad_key(sg, rows, c));
        }
    }
    for c in candidates(TunedKernel::Conv, Some(sg), &limits) {
        if let Config::Tile(rows, c) = c {
            keys.push(conv2d_subgroup::implicit_key(sg, rows, c));
        }
    }
    for hd4 in HEAD_DIMS4.into_iter().filter(|h| h.is_multiple_of(sg)) {
        for c in candidates(TunedKernel::Attention, Some(sg), &limits) {
            if let Config::Rows(rows) = c {
                for texture_out in [false, true] {
                    for lane_loop in [false, true] {
                        keys.push(attention_subgroup_key(sg, rows, hd4, texture_out, lane_loop));
                    }
                }
            }
        }
        for c in candidates(TunedKernel::AttentionBackward, Some(sg), &limits) {
            if let Config::Rows(rows) = c {
                keys.push(subgroup_backward_key(Side::Query, sg, rows, hd4));
                keys.push(subgroup_backward_key(Side::Key, sg, rows, hd4));
            }
        }
    }
    for plan in KernelPlan::every(Some(sg)) {
        let (rows, cols) = plan.gemm_tile;
        // `gemm_tile_for` narrows to one column group where two would leave columns idle.
        for c in [cols, 1] {
            keys.push(matmul::scaled_subgroup_key(sg, rows, c, false, plan.lane_loop));
            keys.push(matmul::scaled_subgroup_key(sg, rows, c, true, plan.lane_loop));
            keys.push(conv2d_subgroup::weight_grad_key(sg, rows, c));
        }
        let (rows, cols) = plan.conv_tile;
        keys.push(conv2d_subgroup::implicit_key(sg, rows, cols));
        for hd4 in HEAD_DIMS4.into_iter().filter(|h| h.is_multiple_of(sg)) {
            for texture_out in [false, true] {
                keys.push(attention_subgroup_key(sg, plan.attention_rows, hd4, texture_out, plan.lane_loop));
            }
            let rows = plan.attention_backward_rows(hd4 / sg);
            keys.push(subgroup_backward_key(Side::Query, sg, rows, hd4));
            keys.push(subgroup_backward_key(Side::Key, sg, rows, hd4));
        }
    }
    keys
}

/// Every pipeline key odgpu can build, each once: the portable kernels, and the subgroup kernels
/// at each of `subgroup_sizes`.
pub fn every_kernel(subgroup_sizes: &[u32]) -> Vec<KernelKey> {
    let mut keys = portable_keys();
    for &sg in subgroup_sizes {
        keys.extend(subgroup_keys(sg));
    }
    let mut seen = std::collections::HashSet::new();
    keys.retain(|k| seen.insert(k.clone()));
    keys
}

/// The entry points of the shader files (`file::entry`) that no key of `keys` builds: every one
/// must be reachable, or it is dead code no test runs.
pub fn entries_not_covered(keys: &[KernelKey]) -> Vec<String> {
    let mut missing = Vec::new();
    for (file, text) in SHADER_FILES {
        for (at, _) in text.match_indices("@compute") {
            let after = &text[at..];
            let Some(name) = after.find("fn ").map(|f| &after[f + 3..]) else { continue };
            let entry: String = name.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
            if !keys.iter().any(|k| k.file == *file && k.entry == entry) {
                missing.push(format!("{file}::{entry}"));
            }
        }
    }
    missing
}
