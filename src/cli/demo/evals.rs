//! The demo's evaluations: which frames each scores, against which truth (the frame's own labels
//! or the exact depth synth renders) and where (overall, near, in the LiDAR's gaps, at depth
//! edges), and scoring a model on them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use odgpu::data::dataset::{Dataset, Sample};
use odgpu::eval::regions::{depth_edges, gaps, EDGE_RADIUS, EDGE_STEP};
use odgpu::eval::Metrics;
use odgpu::infer::Predictor;
use odgpu::io::depth_files::{read_png16, DepthMap};
use odgpu::scoring::{score_sample, Label, Scoring};

use super::DemoArgs;

/// Which pixels of a frame an evaluation scores.
#[derive(Clone, Copy, PartialEq)]
pub(super) enum Region {
    All,
    /// Exact depth up to `--near` metres.
    Near,
    /// Farther than `--gap` pixels from every LiDAR label.
    Gaps,
    /// At the exact depth's edges (`eval::regions::depth_edges`).
    Edges,
}

/// One evaluation: its key, what it is, the domain, against the exact depth or the frame's own
/// labels (stereo for the street, LiDAR for the orchard), and where.
pub(super) struct Eval {
    pub(super) key: &'static str,
    pub(super) title: &'static str,
    pub(super) street: bool,
    pub(super) exact: bool,
    pub(super) region: Region,
}

/// The evaluations of each arm: the paper's (street frames against their stereo maps, orchard
/// frames against their LiDAR points), then against the exact depth synth renders, overall and
/// where the paper says the gain is: in the gaps between LiDAR points, at depth edges, near.
pub(super) const EVALS: [Eval; 7] = [
    Eval { key: "street_stereo", title: "street vs stereo", street: true, exact: false, region: Region::All },
    Eval { key: "street_exact", title: "street vs exact", street: true, exact: true, region: Region::All },
    Eval { key: "orchard_lidar", title: "orchard vs LiDAR", street: false, exact: false, region: Region::All },
    Eval { key: "orchard_exact", title: "orchard vs exact", street: false, exact: true, region: Region::All },
    Eval { key: "orchard_gaps", title: "orchard gaps", street: false, exact: true, region: Region::Gaps },
    Eval { key: "orchard_edges", title: "orchard edges", street: false, exact: true, region: Region::Edges },
    Eval { key: "orchard_near", title: "orchard near", street: false, exact: true, region: Region::Near },
];

/// One evaluation's figures for one model.
#[derive(Clone, Copy, Serialize)]
pub(super) struct Figures {
    pub(super) abs_rel: f64,
    pub(super) d1: f64,
    pub(super) rmse: f64,
}

impl From<Metrics> for Figures {
    fn from(m: Metrics) -> Figures {
        Figures { abs_rel: m.abs_rel, d1: m.d1, rmse: m.rmse }
    }
}

/// The ground truth of one evaluation for one sample: zero outside its region.
/// `read` gives a depth file's map (the caller keeps each frame's files read once).
pub(super) fn truth(
    ds: &Dataset,
    s: &Sample,
    e: &Eval,
    a: &DemoArgs,
    read: &mut dyn FnMut(&Path) -> Result<DepthMap>,
) -> Result<DepthMap> {
    let path = if e.exact {
        exact_depth_path(&s.image).with_context(|| format!("{}: no exact depth beside it", s.image.display()))?
    } else {
        ds.label_of(s).to_path_buf()
    };
    let mut gt = read(&path)?;
    let (w, h) = (gt.width, gt.height);
    let keep: Option<Vec<bool>> = match e.region {
        Region::All => None,
        Region::Near => Some(gt.data.iter().map(|&v| v as f64 <= a.near).collect()),
        Region::Edges => Some(depth_edges(&gt.data, w, h, EDGE_STEP, EDGE_RADIUS)),
        Region::Gaps => {
            let points = read(&s.sparse)?;
            if (points.width, points.height) != (w, h) {
                bail!("{}: {}x{}, its exact depth {w}x{h}", s.sparse.display(), points.width, points.height);
            }
            Some(gaps(&points.data, w, h, a.gap))
        }
    };
    if let Some(keep) = keep {
        gt.data.iter_mut().zip(keep).filter(|(_, k)| !k).for_each(|(v, _)| *v = 0.0);
    }
    Ok(gt)
}

/// synth's exact depth of a frame: SEQ/proj_depth/groundtruth/image_02/NAME beside SEQ/image_02/data/NAME.
pub(super) fn exact_depth_path(image: &Path) -> Option<PathBuf> {
    let seq = image.parent()?.parent()?.parent()?;
    let p = seq.join("proj_depth/groundtruth/image_02").join(image.file_name()?);
    p.is_file().then_some(p)
}

/// Mean metrics of `p` over a dataset's frames for each of `evals`: every frame is predicted
/// once and scored against all of them, up to the model's max depth.
pub(super) fn score(p: &Predictor, ds: &Dataset, evals: &[&Eval], a: &DemoArgs) -> Result<Vec<Metrics>> {
    let scoring = Scoring::whole(p.max_depth().context("the demo's arms are metric models")?);
    let mut ms = vec![Vec::new(); evals.len()];
    for s in &ds.samples {
        // The frame's depth files, each read once for all the evaluations that use it.
        let mut files: BTreeMap<PathBuf, DepthMap> = BTreeMap::new();
        let mut read = |path: &Path| -> Result<DepthMap> {
            if !files.contains_key(path) {
                files.insert(path.to_path_buf(), read_png16(path)?);
            }
            Ok(files[path].clone())
        };
        let truths: Vec<DepthMap> = evals.iter().map(|e| truth(ds, s, e, a, &mut read)).collect::<Result<_>>()?;
        let names: Vec<String> = evals.iter().map(|e| format!("{} of {}", e.title, s.image.display())).collect();
        let labels: Vec<Label> = truths.iter().zip(&names).map(|(depth, name)| Label { name, depth }).collect();
        let scored = score_sample(s, &labels, &scoring, |img, focal| Ok(p.predict(img, Some(focal))?.depth))?;
        for (m, one) in ms.iter_mut().zip(scored) {
            m.extend(one);
        }
    }
    ms.iter()
        .zip(evals)
        .map(|(m, e)| {
            if m.is_empty() {
                bail!("{}: no frame with valid ground truth for {}", ds.name, e.title);
            }
            Ok(Metrics::mean(m))
        })
        .collect()
}
