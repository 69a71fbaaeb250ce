//! Launcher for shaders/half.wgsl: a tensor's elements as 16-bit floats, two to a u32 word,
//! for the portable GEMM's weights at `--precision f16` (`matmul_staging::stage_linear_weight`).

use anyhow::Result;
use bytemuck::{Pod, Zeroable};

use super::{ensure_u32, grid_1d};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    n: u32,
    _pad: [u32; 3],
}

/// The words [ceil(n / 2)] holding x's n elements as 16-bit floats (element 2j in the low half
/// of word j; an odd tail's high half is zero). The result is a tensor of words, not of f32
/// values: only a kernel that unpacks them (the portable GEMM's B_HALF) may read it.
pub fn pack_half_forward(gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
    let n = ensure_u32("pack_half_forward", x.numel())?;
    let words = gpu.empty(&[x.numel().div_ceil(2)])?;
    let p = Params { n, _pad: [0; 3] };
    gpu.dispatch(
        &KernelKey::new("half", "pack_half_forward"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), words.rw(2)],
        grid_1d(words.numel(), 256),
    )?;
    Ok(words)
}
