//! The configurations the tuner tries for each kernel (and `kernels::catalog` lists for the
//! shader test): the tiles around the plans' and the common WebGPU shapes.

use super::{Config, TileLimits, TiledTile, TunedKernel};

/// Subgroup tiles tried for the GEMM and the convolution: rows per workgroup x vec4 column
/// groups per lane.
const TILES: [(u32, u32); 8] = [(8, 1), (8, 2), (16, 1), (16, 2), (32, 1), (32, 2), (48, 1), (48, 2)];
/// Attention rows (queries held per workgroup; keys or queries for the backward).
const ROWS: [u32; 3] = [8, 16, 32];
/// Portable GEMM tiles, WG x RM x CN x BK: the plans' and the common WebGPU shapes around them.
const TILED: [TiledTile; 5] = [
    TiledTile { wg: 8, rm: 1, cn: 1, bk: 16 },
    TiledTile { wg: 8, rm: 2, cn: 2, bk: 16 },
    TiledTile { wg: 8, rm: 4, cn: 4, bk: 8 },
    TiledTile { wg: 16, rm: 1, cn: 1, bk: 16 },
    TiledTile { wg: 16, rm: 2, cn: 2, bk: 8 },
];

/// Every candidate of `kernel` that fits a device with `subgroup` lanes and `limits` (what the
/// tuner tries, and what `kernels::catalog` lists for the shader test).
pub fn candidates(kernel: TunedKernel, subgroup: Option<u32>, limits: &TileLimits) -> Vec<Config> {
    let all: Vec<Config> = match kernel {
        TunedKernel::Gemm | TunedKernel::Conv => TILES.iter().map(|&(r, c)| Config::Tile(r, c)).collect(),
        TunedKernel::Attention | TunedKernel::AttentionBackward => ROWS.iter().map(|&r| Config::Rows(r)).collect(),
        TunedKernel::PortableGemm => TILED.iter().map(|&t| Config::Tiled(t)).collect(),
    };
    all.into_iter().filter(|c| c.fits(subgroup, limits)).collect()
}
