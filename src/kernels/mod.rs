//! Launchers of the WGSL entry points, each with its parameter struct laid out as the shader's
//! `Params`. A launcher is named for the operation and direction (`layernorm_forward`,
//! `conv2d_backward`, `matmul_into`) and picks among its family's entry points (subgroup or
//! portable, vec4, 1x1, texture), so fewer than half the entry points share a launcher's name.
//! Every one is named, as a string, in the `KernelKey` of the launcher that dispatches it, so
//! searching for an entry point's name finds its launcher. Forward launchers return new tensors;
//! backward launchers write into a given gradient tensor, or add to it when `accumulate` is true
//! (parameter gradients accumulate, activation gradients are written).

pub mod attention;
pub mod attention_shape;
pub mod attention_subgroup_backward;
pub mod catalog;
pub mod conv2d;
pub mod conv2d_shape;
pub mod conv2d_subgroup;
pub mod conv_chain;
pub mod conv_transpose2d;
pub mod elementwise;
pub mod half;
pub(crate) mod lanes;
pub mod layernorm;
pub mod loss;
pub mod matmul;
pub mod matmul_staging;
pub mod matmul_tile;
pub mod matmul_tiled;
pub mod optim;
pub mod reduce;
pub mod resample;
pub mod softmax;
pub mod tokens;
pub mod vit_fused;

use anyhow::{bail, Result};

use crate::gpu::Tensor;

/// Workgroups for `n` invocations of `wg` each on a 2-D grid: x wraps at 32768 workgroups and the
/// shader computes its index as `gid.x + gid.y * num_workgroups.x * wg`.
pub(crate) fn grid_1d(n: usize, wg: u32) -> [u32; 3] {
    let groups = (n as u64).div_ceil(wg as u64).max(1);
    let x = groups.min(32768);
    [x as u32, groups.div_ceil(x) as u32, 1]
}

pub(crate) fn flag(b: bool) -> u32 {
    b as u32
}

pub(crate) fn ensure_shape(what: &str, t: &Tensor, shape: &[usize]) -> Result<()> {
    if t.shape() != shape {
        bail!("{what}: expected shape {:?}, got {:?}", shape, t.shape());
    }
    Ok(())
}

pub(crate) fn ensure_numel(what: &str, t: &Tensor, numel: usize) -> Result<()> {
    if t.numel() != numel {
        bail!("{what}: expected {} elements, got shape {:?}", numel, t.shape());
    }
    Ok(())
}

/// Element counts are bound as u32 in every shader.
pub(crate) fn ensure_u32(what: &str, n: usize) -> Result<u32> {
    u32::try_from(n).map_err(|_| anyhow::anyhow!("{what}: {n} elements do not fit the kernels' 32-bit indices"))
}
