//! Which tile each kernel runs at on an adapter: the kernel plan. It comes from a table of the
//! drivers odgpu was measured on, matched by the adapter's name and driver, and for any other
//! driver from a default chosen to be safe rather than fast: small tiles whose unrolled bodies
//! every compiler takes in its stride. Whether the device is a CPU says nothing about its
//! compiler: lavapipe (LLVM) compiles a 32-row convolution in a second, SwiftShader's (Subzero)
//! grew past 6 GB on an 8-row one before its bool chains were made branch-free.
//!
//! Whatever the table says, no tile is unrolled past `MAX_UNROLLED_UPDATES` per K chunk, so a
//! wide subgroup (64 or 128 lanes) cannot turn a tile into a shader of megabytes.

use super::tiled::TiledTile;

/// Where a plan's tiles come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlanSource {
    /// Measured on this driver (the table's name for it).
    Measured(&'static str),
    /// No measurement of this driver: the safe default.
    Default,
}

/// The tiles of every tiled kernel (`Tiles::plan`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelPlan {
    /// The subgroup GEMM of the Linear layers: rows per workgroup, vec4 column groups per lane.
    pub gemm_tile: (u32, u32),
    /// The implicit-im2col convolution (forward and input gradient).
    pub conv_tile: (u32, u32),
    /// Query rows per workgroup of the subgroup attention forward.
    pub attention_rows: u32,
    /// The subgroup attention backward holds `attention_backward_row_groups / column groups`
    /// rows, clamped to 8 ..= `attention_backward_max_rows`.
    pub attention_backward_row_groups: u32,
    pub attention_backward_max_rows: u32,
    /// The packed subgroup GEMM and the attention forward loop over the lanes they broadcast
    /// from (`subgroupShuffle` from lane j) instead of unrolling them (`subgroupBroadcast` from
    /// each constant lane): an eighth of the code at 8 lanes. lavapipe runs both forms at the
    /// same speed and keeps every pipeline's code resident (vits 518 at f16: 284 MB peak against
    /// 331-341), while SwiftShader ran the loop form slower (vits 518 f16 37.4 s against 29.9,
    /// 430 MB against 396, 23 December); a GPU's compiler is not measured, so it keeps the
    /// unrolled form.
    pub lane_loop: bool,
    /// The portable (workgroup-memory) GEMM.
    pub tiled_tile: TiledTile,
    pub source: PlanSource,
}

/// The most broadcast-and-multiply updates one K chunk of a subgroup body unrolls (rows x
/// column groups x lanes): lavapipe's 32x2 tile at 16 lanes is 1024.
pub const MAX_UNROLLED_UPDATES: u32 = 1024;

/// For a driver nobody measured: the common WebGPU tile shapes (8-row subgroup tiles, a 64x64
/// portable tile from 16x16 invocations), which any compiler unrolls cheaply.
const SAFE_DEFAULT: KernelPlan = KernelPlan {
    gemm_tile: (8, 1),
    conv_tile: (8, 1),
    attention_rows: 8,
    attention_backward_row_groups: 8,
    attention_backward_max_rows: 8,
    lane_loop: false,
    tiled_tile: TiledTile { wg: 16, rm: 1, cn: 1, bk: 16 },
    source: PlanSource::Default,
};

/// Mesa's lavapipe (llvmpipe), 2-core EPYC, December 2026. Linear GEMM, fc1 GFLOP/s by tile
/// (rows x column groups): 8x1 11.6, 16x1 15.3, 32x1 18.1, 24x2 20.6, 32x2 22.0, 48x2 22.1
/// (larger tiles waste work on small M and compile longer). The convolution at 32x1: the vits
/// head 1.16-1.31 s against 1.33-1.40 s at the GEMM's 32x2 narrowed, one pipeline fewer and a
/// cold compile of 28 s against 43 s. Attention forward (1369 tokens, 6 heads x 64): 8 rows 13.4,
/// 16 rows 19.9, 32 rows 24.5 GFLOP/s. Attention backward: 32 rows 259-274 ms against 397 ms at 8
/// and 307 ms at 64 (with two minutes of compiling); at 4 lanes 32 rows took minutes to compile,
/// hence the budget of 64 row-groups. Portable GEMM: each staged value is read back per lane, so
/// 8x8 invocations of 8x8 outputs.
const LAVAPIPE: KernelPlan = KernelPlan {
    gemm_tile: (32, 2),
    conv_tile: (32, 1),
    attention_rows: 32,
    attention_backward_row_groups: 64,
    attention_backward_max_rows: 32,
    lane_loop: true,
    tiled_tile: TiledTile { wg: 8, rm: 2, cn: 2, bk: 16 },
    source: PlanSource::Measured("lavapipe"),
};

/// SwiftShader (Subzero), 4 lanes, the same VM, 21 December 2026 (`bench kernels`, tiles in
/// turn within one hour): fc1 32x2 5.9-6.1, 16x2 6.0, 8x1 3.2-5.3 GFLOP/s; the 3x3
/// convolutions 16x2 5.3-5.6, 32x1 4.2-4.9, 8x1 3.9-4.2 GFLOP/s. Attention (1369 tokens, 6 heads
/// x 64) at 8 rows: forward 6.0-6.7 GFLOP/s against 5.7-5.8 at 16 and 3.8-4.3 at 32, backward
/// 1.85 s against 2.4 s at 16 rows and 2.9-3.1 s at 32 (which also held twice the memory, 790
/// against 400 MB). The portable GEMM: 0.33 GFLOP/s at 8x2x2x16, 0.16-0.23 at 16x1x1x16 and
/// 8x1x1x16, a twentieth of the subgroup GEMM's, so `auto`'s subgroup family is the one to run.
const SWIFTSHADER: KernelPlan = KernelPlan {
    gemm_tile: (16, 2),
    conv_tile: (16, 2),
    attention_rows: 8,
    attention_backward_row_groups: 8,
    attention_backward_max_rows: 8,
    lane_loop: false,
    tiled_tile: TiledTile { wg: 8, rm: 2, cn: 2, bk: 16 },
    source: PlanSource::Measured("SwiftShader"),
};

impl KernelPlan {
    /// The plan for an adapter named `name` whose driver calls itself `driver`, with subgroups
    /// of `subgroup` lanes where the subgroup family runs.
    pub fn for_adapter(name: &str, driver: &str, subgroup: Option<u32>) -> KernelPlan {
        let plan = if name.starts_with("llvmpipe") || driver.starts_with("llvmpipe") {
            LAVAPIPE
        } else if name.contains("SwiftShader") || driver.contains("SwiftShader") {
            SWIFTSHADER
        } else {
            SAFE_DEFAULT
        };
        match subgroup {
            Some(sg) => plan.bounded(sg),
            None => plan,
        }
    }

    /// Every plan of the table and the default, bounded for `subgroup` lanes: what some adapter
    /// may run (`kernels::catalog` builds their pipelines' keys).
    pub fn every(subgroup: Option<u32>) -> Vec<KernelPlan> {
        [LAVAPIPE, SWIFTSHADER, SAFE_DEFAULT]
            .into_iter()
            .map(|p| match subgroup {
                Some(sg) => p.bounded(sg),
                None => p,
            })
            .collect()
    }

    /// The plan with every subgroup tile's rows halved until one K chunk's unrolled updates
    /// (rows x column groups x lanes; attention: rows x head column groups x lanes, at its widest
    /// head of 64 dims) fit `MAX_UNROLLED_UPDATES`.
    fn bounded(mut self, sg: u32) -> KernelPlan {
        let fit = |rows: u32, groups: u32| {
            let mut r = rows;
            while r > 1 && r * groups * sg > MAX_UNROLLED_UPDATES {
                r /= 2;
            }
            r
        };
        self.gemm_tile.0 = fit(self.gemm_tile.0, self.gemm_tile.1);
        self.conv_tile.0 = fit(self.conv_tile.0, self.conv_tile.1);
        let head_groups = (16 / sg).max(1);
        self.attention_rows = fit(self.attention_rows, head_groups);
        self.attention_backward_max_rows = fit(self.attention_backward_max_rows, head_groups).max(1);
        self
    }

    /// Rows the subgroup attention backward holds for `groups` vec4 column groups per lane.
    pub fn attention_backward_rows(&self, groups: u32) -> u32 {
        let max = self.attention_backward_max_rows;
        (self.attention_backward_row_groups / groups.max(1)).clamp(max.min(8), max)
    }

    /// One line for `odgpu info`.
    pub fn describe(&self) -> String {
        let from = match self.source {
            PlanSource::Measured(driver) => format!("measured on {driver}"),
            PlanSource::Default => "the default for a driver odgpu was not measured on".to_string(),
        };
        let t = &self.tiled_tile;
        format!(
            "GEMM {}x{}, convolution {}x{}, attention {} rows (backward up to {}), portable GEMM {}x{}x{}x{} ({from})",
            self.gemm_tile.0,
            self.gemm_tile.1,
            self.conv_tile.0,
            self.conv_tile.1,
            self.attention_rows,
            self.attention_backward_max_rows,
            t.wg,
            t.rm,
            t.cn,
            t.bk
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drivers_are_matched_by_name_and_others_get_the_safe_default() {
        let lp = KernelPlan::for_adapter("llvmpipe (LLVM 15.0.6, 256 bits)", "llvmpipe", Some(8));
        assert_eq!(lp.source, PlanSource::Measured("lavapipe"));
        assert_eq!((lp.gemm_tile, lp.conv_tile, lp.attention_rows), ((32, 2), (32, 1), 32));
        let ss = KernelPlan::for_adapter("SwiftShader Device (Subzero)", "SwiftShader driver", Some(4));
        assert_eq!(ss.source, PlanSource::Measured("SwiftShader"));
        for gpu in ["NVIDIA GeForce RTX 4090", "AMD Radeon 780M (RADV PHOENIX)", "Mali-G610", "Apple M2"] {
            let p = KernelPlan::for_adapter(gpu, "", Some(32));
            assert_eq!(p.source, PlanSource::Default, "{gpu}");
            assert_eq!(p.gemm_tile, (8, 1), "{gpu}");
        }
    }

    #[test]
    fn no_subgroup_tile_unrolls_past_the_bound() {
        for sg in [4, 8, 16, 32, 64, 128] {
            for (name, driver) in [("llvmpipe", "llvmpipe"), ("SwiftShader Device", "SwiftShader driver"), ("GPU", "")]
            {
                let p = KernelPlan::for_adapter(name, driver, Some(sg));
                for (rows, cols) in [p.gemm_tile, p.conv_tile] {
                    assert!(rows * cols * sg <= MAX_UNROLLED_UPDATES || rows == 1, "{name} sg {sg}: {rows}x{cols}");
                }
                let groups = (16 / sg).max(1);
                assert!(p.attention_rows * groups * sg <= MAX_UNROLLED_UPDATES || p.attention_rows == 1);
                assert!(p.attention_backward_rows(groups) <= p.attention_backward_max_rows);
            }
        }
        // lavapipe's measured tiles stand at the widths it runs (4, 8 and 16 lanes).
        assert_eq!(KernelPlan::for_adapter("llvmpipe", "llvmpipe", Some(16)).gemm_tile, (32, 2));
        assert_eq!(KernelPlan::for_adapter("llvmpipe", "llvmpipe", Some(64)).gemm_tile, (8, 2));
    }

    #[test]
    fn the_attention_backward_keeps_its_measured_rows_on_lavapipe() {
        let lp = KernelPlan::for_adapter("llvmpipe", "llvmpipe", Some(8));
        // 64 dims at 8 lanes: two column groups, 32 rows; at 4 lanes four groups, 16 rows.
        assert_eq!(lp.attention_backward_rows(2), 32);
        assert_eq!(lp.attention_backward_rows(4), 16);
        let gpu = KernelPlan::for_adapter("GPU", "", Some(32));
        assert_eq!(gpu.attention_backward_rows(1), 8);
    }
}
