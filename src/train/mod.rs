//! `odgpu train`: the paper's method. A frozen DINOv2 encoder (optionally its last blocks
//! unfrozen) and a trained DPT head, labels in the mean canonical camera, the SiLog loss on sparse
//! (and dense) depth with the dense-sparse consistency term and learnable clamped weights, AdamW
//! with cosine annealing and gradient clipping, validation before the first step and after every
//! epoch, checkpoints written through temporary files, and an exact resume from any saved step.

pub mod config;
pub mod curves;
mod exchange;
pub mod head_init;
pub mod loader;
pub mod lock;
mod run;
mod run_files;
mod trainer;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::eval::Metrics;

pub use config::*;
pub use exchange::{ExchangeCost, StepTally};
pub use lock::RunLock;
pub use run::{check_new_run, read_records, remove_run, train};
pub use run_files::RUN_FILES;
pub use trainer::Trainer;

/// One line of metrics.jsonl.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Record {
    pub step: u64,
    pub epoch: usize,
    /// The epoch's mean training loss (null before the first step).
    pub loss: Option<f64>,
    /// The factors of the three loss terms (alpha, beta, gamma; exp(-s_i) under the
    /// uncertainty rule).
    pub alpha: f64,
    pub beta: f64,
    pub gamma: f64,
    pub lr: f64,
    #[serde(flatten)]
    pub metrics: Metrics,
    /// Per validation set.
    pub sets: BTreeMap<String, Metrics>,
    pub seconds: f64,
}
