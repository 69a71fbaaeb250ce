//! A run folder's files (metrics.jsonl, the checkpoint, the optimiser state, the best
//! checkpoint) and the position in the run that each save records in their metadata.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// Where a run stands: the epoch in progress, the micro-batches of it already trained and their
/// loss so far. Saved with the optimiser state, it is what lets `--resume` continue exactly.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(super) struct Position {
    pub(super) epoch: usize,
    pub(super) batch: usize,
    pub(super) loss_sum: f64,
    pub(super) loss_n: usize,
    /// The mean loss of the epoch just finished (saved at an epoch's end, for its record).
    pub(super) finished_loss: Option<f64>,
}

impl Position {
    pub(super) fn metadata(&self, step: u64) -> Vec<(String, String)> {
        // f64's Display is the shortest string that parses back to the same value.
        [
            ("step", step.to_string()),
            ("epoch", self.epoch.to_string()),
            ("batch", self.batch.to_string()),
            ("loss_sum", self.loss_sum.to_string()),
            ("loss_n", self.loss_n.to_string()),
        ]
        .into_iter()
        .chain(self.finished_loss.map(|l| ("finished_loss", l.to_string())))
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
    pub(super) fn from_metadata(
        meta: &std::collections::HashMap<String, String>,
        file: &Path,
    ) -> Result<(u64, Position)> {
        fn get<T: std::str::FromStr>(
            meta: &std::collections::HashMap<String, String>,
            k: &str,
            file: &Path,
        ) -> Result<T> {
            meta.get(k)
                .and_then(|v| v.parse().ok())
                .with_context(|| format!("{}: no run position ('{k}') in the metadata", file.display()))
        }
        Ok((
            get(meta, "step", file)?,
            Position {
                epoch: get(meta, "epoch", file)?,
                batch: get(meta, "batch", file)?,
                loss_sum: get(meta, "loss_sum", file)?,
                loss_n: get(meta, "loss_n", file)?,
                finished_loss: meta.get("finished_loss").map(|_| get(meta, "finished_loss", file)).transpose()?,
            },
        ))
    }
}

/// The files of a run folder.
pub(super) struct RunFiles {
    pub(super) metrics: PathBuf,
    pub(super) checkpoint: PathBuf,
    pub(super) optimizer: PathBuf,
    pub(super) best: PathBuf,
}

/// The files a run writes into its folder (its `data/`, where the default run generates its
/// data, is not among them).
pub const RUN_FILES: [&str; 6] = [
    "config.json",
    "metrics.jsonl",
    "checkpoint.safetensors",
    "optimizer.safetensors",
    "best.safetensors",
    "curves.png",
];

impl RunFiles {
    pub(super) fn new(out: &Path) -> RunFiles {
        RunFiles {
            metrics: out.join("metrics.jsonl"),
            checkpoint: out.join("checkpoint.safetensors"),
            optimizer: out.join("optimizer.safetensors"),
            best: out.join("best.safetensors"),
        }
    }
}
