//! Launchers: one function per WGSL entry point, named as the entry point, with its parameter
//! struct laid out as the shader's `Params`. Forward launchers return new tensors; backward
//! launchers write into a given gradient tensor, or add to it when `accumulate` is true
//! (parameter gradients accumulate, activation gradients are written).

pub mod attention;
pub mod attention_subgroup_backward;
pub mod catalog;
pub mod conv2d;
pub mod conv_chain;
pub mod conv_transpose2d;
pub mod elementwise;
pub mod half;
pub(crate) mod lanes;
pub mod layernorm;
pub mod loss;
pub mod matmul;
pub mod matmul_tiled;
pub mod optim;
pub mod reduce;
pub mod resample;
pub mod softmax;
pub mod tokens;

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
