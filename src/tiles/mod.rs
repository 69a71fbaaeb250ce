//! Which tile each tiled kernel runs at: the kernel plan for the adapter (`plan`), the tuning file
//! `odgpu tune` writes for it (`table`), the tile types and their spellings (`tiled`), the
//! candidates the tuner tries (`candidates`) and the shapes it records (`tunable`). A leaf: it
//! uses nothing above `io`, so the gpu layer can hold one `Tiles` and the kernels read it.
//!
//! Lookup order for each kernel: an explicit override (`--gemm-tile`, `--tiled-tile`), the
//! tuned tile for this shape key, the tuned tile for any shape, the plan.

pub mod candidates;
pub mod plan;
pub mod table;
pub mod tiled;
pub mod tunable;

use std::cell::{Cell, Ref, RefCell};
use std::collections::BTreeMap;

pub use candidates::candidates;
pub use plan::{KernelPlan, PlanSource, MAX_UNROLLED_UPDATES};
pub use table::{
    cache_dir, load_for, Choice, Config, DeviceIdentity, Refusal, TuneRun, Tuned, TunedKernel, TunedTiles, TuningFile,
    TuningStatus, TUNE_ENV,
};
pub use tiled::{parse_tiled_tile, TiledTile};
pub use tunable::Tunable;

/// The device limits a tile must keep within (the gpu layer fills them from the device's).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileLimits {
    pub workgroup_storage_bytes: u32,
    pub invocations_per_workgroup: u32,
    /// The smaller of the workgroup's largest x and y sides.
    pub workgroup_side: u32,
}

impl TileLimits {
    /// The WebGPU specification's defaults, which every WebGPU implementation offers (the gpu
    /// layer's test checks them against wgpu's).
    pub const WEBGPU: TileLimits =
        TileLimits { workgroup_storage_bytes: 16384, invocations_per_workgroup: 256, workgroup_side: 256 };
}

/// The tiles one device runs at: its plan, what its tuning file says, the overrides a benchmark
/// sets, and the recorders the tuner and the profiler read. `Gpu` holds one (`gpu.tiles`).
pub struct Tiles {
    plan: KernelPlan,
    tuned: RefCell<TunedTiles>,
    status: RefCell<TuningStatus>,
    gemm_tile: Cell<Option<(u32, u32)>>,
    tiled_tile: Cell<Option<TiledTile>>,
    /// While recording (`odgpu tune`): the shapes of every tunable kernel launched.
    tunables: RefCell<Option<Vec<Tunable>>>,
    /// While profiling: the configuration each tuned kernel ran at, by kernel and shape key.
    used: RefCell<Option<BTreeMap<(TunedKernel, usize), String>>>,
}

impl Tiles {
    pub fn new(plan: KernelPlan, tuned: TunedTiles, status: TuningStatus) -> Tiles {
        Tiles {
            plan,
            tuned: RefCell::new(tuned),
            status: RefCell::new(status),
            gemm_tile: Cell::new(None),
            tiled_tile: Cell::new(None),
            tunables: RefCell::new(None),
            used: RefCell::new(None),
        }
    }

    /// The tiles the kernels run at on this adapter without a tuning file.
    pub fn plan(&self) -> &KernelPlan {
        &self.plan
    }

    /// What the tuning file for this device says, over the plan.
    pub fn tuned(&self) -> Ref<'_, TunedTiles> {
        self.tuned.borrow()
    }

    /// Replaces the tuned tiles (the tuner's child runs its candidate so; tests).
    pub fn set_tuning(&self, tiles: TunedTiles) {
        self.tuned.replace(tiles);
        self.status.replace(TuningStatus::Set);
    }

    /// What became of this device's tuning file when it opened.
    pub fn tuning_status(&self) -> TuningStatus {
        self.status.borrow().clone()
    }

    /// Overrides the subgroup GEMM's tile (rows per workgroup, vec4 column groups per lane);
    /// `None` restores the default for the adapter (`kernels::matmul_tile::gemm_tile`).
    pub fn set_gemm_tile(&self, tile: Option<(u32, u32)>) {
        self.gemm_tile.set(tile.filter(|&(r, c)| r > 0 && c > 0));
    }

    pub fn gemm_tile_override(&self) -> Option<(u32, u32)> {
        self.gemm_tile.get()
    }

    /// Overrides the portable GEMM's tile; `None` restores the adapter's default
    /// (`kernels::matmul_tiled::tiled_tile`).
    pub fn set_tiled_tile(&self, tile: Option<TiledTile>) {
        self.tiled_tile.set(tile);
    }

    pub fn tiled_tile_override(&self) -> Option<TiledTile> {
        self.tiled_tile.get()
    }

    /// Starts (true) or stops recording the shape of every tunable kernel launched.
    pub fn record_tunables(&self, on: bool) {
        self.tunables.replace(on.then(Vec::new));
    }

    /// The shapes recorded since `record_tunables(true)`, each once in launch order, with how
    /// many times it was launched.
    pub fn recorded_tunables(&self) -> Vec<(Tunable, usize)> {
        let mut out: Vec<(Tunable, usize)> = Vec::new();
        for t in self.tunables.borrow().iter().flatten() {
            match out.iter_mut().find(|(s, _)| s == t) {
                Some((_, n)) => *n += 1,
                None => out.push((*t, 1)),
            }
        }
        out
    }

    /// Notes a launch of a tunable kernel, while recording.
    pub fn note_tunable(&self, t: Tunable) {
        if let Some(v) = self.tunables.borrow_mut().as_mut() {
            v.push(t);
        }
    }

    /// Starts (or stops and clears) noting the configuration each tuned kernel runs at.
    pub fn watch_tiles(&self, on: bool) {
        self.used.replace(on.then(Default::default));
    }

    /// Notes, while watching, the configuration a tuned kernel ran at and where it came from.
    pub fn note_tile(&self, kernel: TunedKernel, key: usize, config: Config, from: &str) {
        if let Some(m) = self.used.borrow_mut().as_mut() {
            m.insert((kernel, key), format!("{} ({from})", config.text()));
        }
    }

    /// (kernel, shape key, configuration and its source) of each tuned kernel since watching
    /// started (`bench infer --profile` prints them).
    pub fn tiles_used(&self) -> Vec<(TunedKernel, usize, String)> {
        self.used.borrow().iter().flatten().map(|(&(k, key), c)| (k, key, c.clone())).collect()
    }
}
