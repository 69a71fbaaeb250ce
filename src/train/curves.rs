//! A run's training curves (`curves.png`), drawn from its `metrics.jsonl` records by
//! `plot::line_panels`.

use std::path::Path;

use anyhow::Result;

use super::Record;
use crate::eval::Metrics;
use crate::plot::{line_panels, Lines};

/// A run's curves as `metrics.jsonl` has them, one point per validation (the epoch ends):
/// the training loss (the epoch's mean); per validation set AbsRel and RMSE; the factors of the
/// loss terms (alpha, beta, gamma) with the learning rate on a second axis. Grey verticals mark
/// the epochs. `name` titles it (the run folder's name).
pub fn training_curves(path: &Path, name: &str, records: &[Record]) -> Result<()> {
    let step = |r: &Record| r.step as f64;
    let sets: Vec<String> = records.last().map(|r| r.sets.keys().cloned().collect()).unwrap_or_default();
    let per_set = |f: fn(&Metrics) -> f64| -> Vec<(String, Vec<(f64, f64)>)> {
        let mut out: Vec<(String, Vec<(f64, f64)>)> = sets
            .iter()
            .map(|s| (s.clone(), records.iter().filter_map(|r| r.sets.get(s).map(|m| (step(r), f(m)))).collect()))
            .collect();
        if sets.len() != 1 {
            out.push(("mean".into(), records.iter().map(|r| (step(r), f(&r.metrics))).collect()));
        }
        out
    };
    let lines = |title: &str, y_desc: &str, series| Lines {
        title: title.to_string(),
        y_desc: y_desc.to_string(),
        series,
        secondary: None,
    };
    let mut factors = lines(
        "loss-term factors (left) and learning rate (right, dashed)",
        "factor",
        vec![
            ("alpha (sparse SiLog)".into(), records.iter().map(|r| (step(r), r.alpha)).collect()),
            ("beta (dense SiLog)".into(), records.iter().map(|r| (step(r), r.beta)).collect()),
            ("gamma (L_con)".into(), records.iter().map(|r| (step(r), r.gamma)).collect()),
        ],
    );
    factors.secondary = Some(("learning rate".into(), records.iter().map(|r| (step(r), r.lr)).collect()));
    let panels = [
        lines(
            "training loss (mean of each epoch)",
            "loss",
            vec![("training loss".into(), records.iter().filter_map(|r| r.loss.map(|l| (step(r), l))).collect())],
        ),
        lines("validation AbsRel (lower is better)", "AbsRel", per_set(|m| m.abs_rel)),
        lines("validation RMSE", "RMSE (m)", per_set(|m| m.rmse)),
        factors,
    ];
    let epochs: Vec<(f64, String)> =
        records.iter().filter(|r| r.epoch > 0).map(|r| (step(r), format!("epoch {}", r.epoch))).collect();
    line_panels(path, &format!("odgpu train: {name}"), &panels, &epochs)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels of the image that are neither white nor light grey (text, lines, bars).
    fn inked(path: &Path, rows: std::ops::Range<u32>) -> usize {
        let img = image::open(path).unwrap().to_rgb8();
        rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().any(|&c| c < 120))
            .count()
    }

    fn record(step: u64, epoch: usize, loss: Option<f64>, abs_rel: f64) -> Record {
        let m = Metrics { abs_rel, rmse: abs_rel * 20.0, ..Default::default() };
        Record {
            step,
            epoch,
            loss,
            alpha: 1.2,
            beta: 1.2,
            gamma: 0.5,
            lr: 1e-3 / (epoch + 1) as f64,
            metrics: m,
            sets: [("orchard".to_string(), m), ("street".to_string(), m)].into_iter().collect(),
            seconds: 0.0,
        }
    }

    #[test]
    fn training_curves_have_a_titled_panel_per_figure_with_text() {
        let dir = std::env::temp_dir().join("odgpu_plot_curves");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("curves.png");
        let recs = [record(0, 0, None, 0.5), record(16, 1, Some(0.4), 0.35), record(32, 2, Some(0.2), 0.25)];
        training_curves(&path, "run-x", &recs).unwrap();
        let img = image::open(&path).unwrap();
        assert_eq!((img.width(), img.height()), (960, 1180));
        // The title band holds text (the font rendered), and every panel holds ink.
        assert!(inked(&path, 0..30) > 200, "no title text");
        for k in 0..4 {
            let top = 40 + k * 280;
            assert!(inked(&path, top..top + 30) > 100, "panel {k} has no caption");
        }
        // A run with only its first record (no loss yet) still draws.
        training_curves(&path, "run-x", &recs[..1]).unwrap();
        std::fs::remove_dir_all(&dir).ok();
    }
}
