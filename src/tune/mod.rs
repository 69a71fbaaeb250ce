//! Kernels tuned on the user's own device: `odgpu tune` times every candidate configuration of
//! the tiled kernels on a model's real shapes, each candidate checked against the CPU reference
//! in a child process under a memory and time watchdog, and writes the winners per shape to a
//! tuning file for the adapter (`table`). Every later `Gpu` on that device reads the file and
//! the kernels look their tile up here, before the kernel plan's default (`kernels::plan`).
//!
//! Lookup order for each kernel: an explicit override (`--gemm-tile`, `--tiled-tile`), the
//! tuned tile for this shape key, the tuned tile for any shape, the plan.

pub mod candidate;
pub mod run;
pub mod table;

use serde::{Deserialize, Serialize};

pub use table::{
    cache_dir, load_for, Choice, Config, DeviceIdentity, Refusal, TuneRun, Tuned, TunedKernel, TunedTiles, TuningFile,
    TuningStatus, TUNE_ENV,
};

use crate::gpu::Gpu;

/// One launch of a tunable kernel with its whole shape, as recorded from a model's forward or
/// training step (`Gpu::record_tunables`), which the tuner times candidates on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(tag = "kernel", rename_all = "snake_case")]
pub enum Tunable {
    Gemm { m: usize, n: usize, k: usize },
    Conv { batch: usize, h: usize, w: usize, cin: usize, cout: usize, size: usize, stride: usize, pad: usize },
    Attention { batch: usize, tokens: usize, heads: usize, head_dim: usize },
    AttentionBackward { batch: usize, tokens: usize, heads: usize, head_dim: usize },
    PortableGemm { m: usize, n: usize, k: usize },
}

impl Tunable {
    pub fn kernel(&self) -> TunedKernel {
        match self {
            Tunable::Gemm { .. } => TunedKernel::Gemm,
            Tunable::Conv { .. } => TunedKernel::Conv,
            Tunable::Attention { .. } => TunedKernel::Attention,
            Tunable::AttentionBackward { .. } => TunedKernel::AttentionBackward,
            Tunable::PortableGemm { .. } => TunedKernel::PortableGemm,
        }
    }

    /// The shape key the tuned table keeps its choice under.
    pub fn key(&self) -> usize {
        match *self {
            Tunable::Gemm { n, .. } | Tunable::PortableGemm { n, .. } => n,
            Tunable::Conv { cout, .. } => cout,
            Tunable::Attention { head_dim, .. } | Tunable::AttentionBackward { head_dim, .. } => head_dim,
        }
    }

    pub fn describe(&self) -> String {
        match *self {
            Tunable::Gemm { m, n, k } | Tunable::PortableGemm { m, n, k } => format!("{m}x{k} @ {k}x{n}"),
            Tunable::Conv { batch, h, w, cin, cout, size, stride, pad } => {
                format!("{batch}x{h}x{w}x{cin} -> {cout}, {size}x{size} s{stride} p{pad}")
            }
            Tunable::Attention { batch, tokens, heads, head_dim }
            | Tunable::AttentionBackward { batch, tokens, heads, head_dim } => {
                format!("{batch}x{tokens} tokens, {heads} heads x {head_dim}")
            }
        }
    }
}

impl Gpu {
    /// Replaces the tuned tiles (the tuner's child runs its candidate so; tests).
    pub fn set_tuning(&self, tiles: TunedTiles) {
        self.tuned.replace(tiles);
        self.tuning_status.replace(TuningStatus::Set);
    }

    /// What became of this device's tuning file when it opened.
    pub fn tuning_status(&self) -> TuningStatus {
        self.tuning_status.borrow().clone()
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

    pub(crate) fn note_tunable(&self, t: Tunable) {
        if let Some(v) = self.tunables.borrow_mut().as_mut() {
            v.push(t);
        }
    }

    /// Notes, while profiling, the configuration a tuned kernel ran at and where it came from.
    pub(crate) fn note_tile(&self, kernel: TunedKernel, key: usize, config: Config, from: &str) {
        if let Some(m) = self.tiles_used.borrow_mut().as_mut() {
            m.insert((kernel, key), format!("{} ({from})", config.text()));
        }
    }

    /// (kernel, shape key, configuration and its source) of each tuned kernel since profiling
    /// started (`bench infer --profile` prints them).
    pub fn tiles_used(&self) -> Vec<(TunedKernel, usize, String)> {
        self.tiles_used.borrow().iter().flatten().map(|(&(k, key), c)| (k, key, c.clone())).collect()
    }
}
