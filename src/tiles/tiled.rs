//! The portable GEMM's tile (shaders/matmul_tiled.wgsl) and its `WGxRMxCNxBK` spelling.

use anyhow::{bail, Result};

/// The tile: invocations per side of the workgroup, vec4 row groups and vec4 column groups per
/// invocation, and the K step staged at once.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TiledTile {
    pub wg: u32,
    pub rm: u32,
    pub cn: u32,
    pub bk: u32,
}

impl TiledTile {
    pub fn rows(&self) -> usize {
        (4 * self.rm * self.wg) as usize
    }
    pub fn cols(&self) -> usize {
        (4 * self.cn * self.wg) as usize
    }
    /// Workgroup memory the tile stages, in bytes.
    pub fn shared_bytes(&self) -> u32 {
        16 * self.bk * self.wg * (self.rm + self.cn)
    }
}

/// Parses `WGxRMxCNxBK` (e.g. `16x1x1x16`).
pub fn parse_tiled_tile(text: &str) -> Result<TiledTile> {
    let parts: Vec<u32> = text.split('x').map(|p| p.trim().parse::<u32>()).collect::<Result<_, _>>().map_err(|_| {
        anyhow::anyhow!("the tiled GEMM tile '{text}' is not WGxRMxCNxBK (four whole numbers, e.g. 16x1x1x16)")
    })?;
    let [wg, rm, cn, bk] = parts[..] else {
        bail!("the tiled GEMM tile '{text}' is not WGxRMxCNxBK (four whole numbers, e.g. 16x1x1x16)");
    };
    if !(1..=32).contains(&wg) || !(1..=4).contains(&rm) || !(1..=4).contains(&cn) || !(1..=64).contains(&bk) {
        bail!("the tiled GEMM tile '{text}' is out of range (WG 1-32, RM and CN 1-4, BK 1-64)");
    }
    Ok(TiledTile { wg, rm, cn, bk })
}
