//! The demo's table: mean +- standard deviation of each arm's figures over the seeds, and the
//! paired differences between arms that answer the paper's question.

use std::collections::BTreeMap;

use odgpu::eval::regions::{EDGE_RADIUS, EDGE_STEP};

use super::evals::{Figures, EVALS};
use super::stats::{spread, Paired};
use super::DemoArgs;

/// The paired comparisons to report, (a, b, what a - b measures), of the arms that ran: the
/// paper's question in three differences, and each other arm against the paper's method.
pub(super) fn pairs(figures: &BTreeMap<&str, BTreeMap<&str, Vec<Figures>>>) -> Vec<(String, String, String)> {
    let mut out: Vec<(String, String, String)> = [
        ("sparse+dense", "sparse", "what the stereo maps add"),
        ("consistency", "sparse+dense", "what L_con adds beyond them"),
        ("consistency", "sparse", "the paper's method against its baseline"),
    ]
    .iter()
    .filter(|(x, y, _)| figures.contains_key(x) && figures.contains_key(y))
    .map(|(x, y, w)| (x.to_string(), y.to_string(), w.to_string()))
    .collect();
    if figures.contains_key("consistency") {
        for arm in figures.keys().filter(|k| k.starts_with("consistency-")) {
            out.push((arm.to_string(), "consistency".into(), format!("{arm} against the paper's method")));
        }
    }
    out
}

/// a - b of one figure over the seeds (None when either has no value for the evaluation).
pub(super) fn paired(
    figures: &BTreeMap<&str, BTreeMap<&str, Vec<Figures>>>,
    a: &str,
    b: &str,
    key: &str,
    pick: fn(&Figures) -> f64,
) -> Option<Paired> {
    let (x, y) = (figures.get(a)?.get(key)?, figures.get(b)?.get(key)?);
    (!x.is_empty() && x.len() == y.len())
        .then(|| Paired::of(&x.iter().map(pick).collect::<Vec<_>>(), &y.iter().map(pick).collect::<Vec<_>>()))
}

pub(super) fn render_table(
    figures: &BTreeMap<&str, BTreeMap<&str, Vec<Figures>>>,
    pairs: &[(String, String, String)],
    seeds: &[u64],
    epochs: usize,
    a: &DemoArgs,
) -> String {
    let mut md = format!(
        "{} seed(s) ({}), {epochs} epochs per arm. Street frames against their stereo maps and the \
         exact depth; orchard frames against their LiDAR points and the exact depth: overall, in the \
         gaps (farther than {} px from every LiDAR label), at depth edges (a step over {} %, +-{} px) \
         and near (up to {} m). L_con capped at {} m in the capped arm.\n",
        seeds.len(),
        seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", "),
        a.gap,
        EDGE_STEP * 100.0,
        EDGE_RADIUS,
        a.near,
        a.con_max_depth,
    );
    let header = |first: &str| {
        let mut h = format!("\n| {first} |");
        for e in &EVALS {
            h.push_str(&format!(" {} |", e.title));
        }
        h.push_str("\n|---|");
        h.push_str(&"---|".repeat(EVALS.len()));
        h.push('\n');
        h
    };
    type Metric = (&'static str, fn(&Figures) -> f64, usize, bool);
    let metrics: [Metric; 3] = [
        ("AbsRel (lower is better)", |f| f.abs_rel, 3, true),
        ("d1 (higher is better)", |f| f.d1, 3, false),
        ("RMSE, m (lower is better)", |f| f.rmse, 2, true),
    ];
    for (title, pick, d, _) in metrics {
        md.push_str(&format!("\n{title}, {}:\n", if seeds.len() > 1 { "mean +- std over seeds" } else { "one seed" }));
        md.push_str(&header("arm"));
        for (arm, by_eval) in figures {
            md.push_str(&format!("| {arm} |"));
            for e in &EVALS {
                let s = spread(by_eval.get(e.key).map(|fs| fs.iter().map(pick).collect()).unwrap_or_default());
                if seeds.len() > 1 {
                    md.push_str(&format!(" {:.d$} +- {:.d$} |", s.mean, s.std));
                } else {
                    md.push_str(&format!(" {:.d$} |", s.mean));
                }
            }
            md.push('\n');
        }
    }
    if pairs.is_empty() {
        return md;
    }
    for (title, pick, d, lower_is_better) in metrics.into_iter().take(2) {
        md.push_str(&format!(
            "\nPaired differences of {title}: a - b on the same scenes and initialisation, mean [95 % t \
             interval over seeds]; the verdict where the interval excludes 0:\n"
        ));
        md.push_str(&header("a - b"));
        for (x, y, what) in pairs {
            md.push_str(&format!("| {x} - {y} ({what}) |"));
            for e in &EVALS {
                match paired(figures, x, y, e.key, pick) {
                    Some(p) => {
                        let v = p.verdict(lower_is_better);
                        let v = if v == "better" || v == "worse" { format!(" {v}") } else { String::new() };
                        md.push_str(&format!(" {}{v} |", p.cell(d + 1)));
                    }
                    None => md.push_str(" - |"),
                }
            }
            md.push('\n');
        }
    }
    md
}
