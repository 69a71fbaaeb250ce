//! Which tile the subgroup GEMM and the implicit-im2col convolution run at for a shape (the
//! override, the tuning file, the plan, narrowed where columns would idle), and whether a GEMM
//! fits the subgroup path on this device at all.

use crate::gpu::Gpu;
use crate::tiles::{Config, TunedKernel};

/// Tile of the subgroup kernel: rows per workgroup, and vec4 column groups per lane. Each row
/// amortises the lane's B texel loads and each column group the A broadcasts; the adapter's
/// kernel plan says how far that pays (`tiles::plan`, with the measurements).
/// `Gpu::set_gemm_tile` overrides it (`odgpu bench kernels --gemm-tile 24x2` for tuning on a new
/// adapter).
pub fn gemm_tile(gpu: &Gpu) -> (u32, u32) {
    gpu.tiles.gemm_tile_override().unwrap_or(gpu.tiles.plan().gemm_tile)
}

/// Tile of the implicit-im2col convolution (forward and input gradient) with `cout` output
/// channels (M is the output pixels): under the override (`Gpu::set_gemm_tile`) `gemm_tile`,
/// else the tuning file's for this Cout or for any, else the plan's.
pub fn conv_tile_for(gpu: &Gpu, cout: usize) -> (u32, u32) {
    if let Some(t) = gpu.tiles.gemm_tile_override() {
        return t;
    }
    let (tile, from) = match gpu.tiles.tuned().conv.get(cout) {
        Some((t, exact)) => (t, if exact { "tuned" } else { "tuned, any shape" }),
        None => (gpu.tiles.plan().conv_tile, "plan"),
    };
    gpu.tiles.note_tile(TunedKernel::Conv, cout, Config::Tile(tile.0, tile.1), from);
    tile
}

/// The tile for an output `n` columns wide: the override; the tuning file's for this N as
/// measured; else the tuning file's for any N or the plan's, narrowed to one column group per
/// lane where two would leave more than a quarter of the columns empty (Cout 32 or 48 in the
/// DPT head ran half idle at 32x2). Every packer of an operand asks with its consumer's N, so
/// operand and GEMM agree on the rows.
pub fn gemm_tile_for(gpu: &Gpu, n: usize) -> (u32, u32) {
    if let Some(t) = gpu.tiles.gemm_tile_override() {
        return t;
    }
    let tuned = gpu.tiles.tuned().gemm.get(n);
    let (tile, from) = match tuned {
        Some((t, true)) => (t, "tuned"),
        Some((t, false)) => (narrowed(gpu, t, n), "tuned, any shape"),
        None => (narrowed(gpu, gpu.tiles.plan().gemm_tile, n), "plan"),
    };
    gpu.tiles.note_tile(TunedKernel::Gemm, n, Config::Tile(tile.0, tile.1), from);
    tile
}

/// The plan's tile for N, narrowed: what runs without a tuning file or override.
pub fn plan_gemm_tile_for(gpu: &Gpu, n: usize) -> (u32, u32) {
    narrowed(gpu, gpu.tiles.plan().gemm_tile, n)
}

/// `(rows, cols)` narrowed to one column group for N where two would leave over a quarter of
/// the columns idle.
pub fn narrowed(gpu: &Gpu, (rows, cols): (u32, u32), n: usize) -> (u32, u32) {
    let Some(sg) = gpu.subgroup_size else { return (rows, cols) };
    if cols == 1 {
        return (rows, cols);
    }
    let width = 4 * sg as usize * cols as usize;
    let padded = n.div_ceil(width) * width;
    if (padded - n) * 4 > padded {
        (rows, 1)
    } else {
        (rows, cols)
    }
}

/// Whether an [M, K] @ [K, N] GEMM can take the subgroup path on this device: N a multiple of
/// 4, as its store writes a lane's four columns as one vec4 of C, and its B operand no wider
/// than a texture.
pub(crate) fn subgroup_gemm_fits(gpu: &Gpu, n: usize) -> Option<u32> {
    subgroup_width_fits(gpu, n).filter(|_| n.is_multiple_of(4))
}

/// Whether a subgroup kernel's B operand N columns wide fits a texture (the implicit-im2col
/// convolution, which stores scalars and so takes any N).
pub(crate) fn subgroup_width_fits(gpu: &Gpu, n: usize) -> Option<u32> {
    let sg = gpu.subgroup_size?;
    (n.div_ceil(4 * sg as usize) * sg as usize <= gpu.max_texture_side() as usize).then_some(sg)
}

/// Largest K one subgroup GEMM dispatch takes (the B texture's height).
pub(crate) fn k_chunk_of(gpu: &Gpu, sg: u32) -> usize {
    let side = gpu.max_texture_side() as usize;
    (side / (4 * sg as usize)) * 4 * sg as usize
}
