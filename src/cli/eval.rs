//! `odgpu eval`: depth metrics of predictions against KITTI-format ground truth.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use odgpu::eval::gt_disparity::{gt_disparity, summarise, Caps, GtDisparity};
use odgpu::eval::{evaluate, table, Crop, Metrics};
use odgpu::io::depth_files::{read_depth_map, read_png16, DepthMap};
use odgpu::io::write_atomic;

#[derive(Args)]
pub struct EvalArgs {
    /// Predicted depth: uint16 PNGs (m x 256) or float .npy, named as the ground truth.
    #[arg(long, required_unless_present = "model", conflicts_with = "model")]
    pred: Option<PathBuf>,
    /// Ground-truth depth PNGs (uint16, m x 256, 0 = invalid), searched recursively.
    #[arg(long, required_unless_present = "model")]
    gt: Option<PathBuf>,
    /// Run this model first (as `odgpu infer`, with each sample's focal length) on --data.
    #[arg(long, requires = "data")]
    model: Option<PathBuf>,
    /// With --model: datasets as PATH:dense or PATH:sparse (scored against dense or sparse depth),
    /// repeatable.
    #[arg(long)]
    data: Vec<String>,
    /// With --model: the network input's lower bound, as `odgpu infer` (default: the short side
    /// of the crop an odgpu checkpoint was trained on, else 518).
    #[arg(long)]
    input_size: Option<usize>,
    #[arg(long, default_value_t = 0.001)]
    min_depth: f64,
    /// The metrics' range (default 80 m); with --table gt-disparity, a cap on the --gt depth
    /// (none by default).
    #[arg(long)]
    max_depth: Option<f64>,
    /// With --table gt-disparity: a cap on the --pred depth (none by default; the paper's second
    /// experiment caps the stereo depth at 120 m and the LiDAR at 80 m).
    #[arg(long, requires = "table")]
    pred_max_depth: Option<f64>,
    /// Instead of the depth metrics, the paper's second table: --pred is dense (stereo) depth and
    /// --gt sparse (LiDAR) depth, and the table gives, per image over the pixels where both are
    /// valid, L1, MSE and variance of dense - sparse, and their minimum, maximum and average.
    #[arg(long, value_parser = ["gt-disparity"], conflicts_with = "model")]
    table: Option<String>,
    #[arg(long, default_value = "none")]
    crop: Crop,
    /// Also write the averages and per-image metrics as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn pngs(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let p = e?.path();
        if p.is_dir() {
            pngs(&p, out)?;
        } else if p.extension().is_some_and(|e| e == "png") {
            out.push(p);
        }
    }
    Ok(())
}

/// The prediction for ground truth `rel` (its path under --gt): the same relative path, else
/// the same file name at the top of --pred; .png or .npy.
fn find_pred(pred: &Path, rel: &Path) -> Option<PathBuf> {
    let name = rel.file_name()?;
    let candidates = [pred.join(rel), pred.join(name)];
    candidates.iter().flat_map(|c| [c.clone(), c.with_extension("npy")]).find(|p| p.is_file())
}

/// `odgpu eval --model`: predictions made here, per dataset and over all.
fn run_model(gpu: &odgpu::gpu::Gpu, a: &EvalArgs, model: &Path, max_depth: f64) -> Result<()> {
    use odgpu::scoring::{score_sample, Label, Scoring};
    let (p, opened) = odgpu::infer::Predictor::open(gpu, model, &Default::default(), a.input_size)?;
    eprintln!("model {}", opened.description);
    eprintln!("network input lower bound {} ({})", p.input_size, opened.input_size_from);
    let mut rows = Vec::new();
    let mut all = Vec::new();
    let mut json = serde_json::Map::new();
    for spec in &a.data {
        let spec = odgpu::train::DataSpec::parse(spec)?;
        let mut skipped = Vec::new();
        let ds = spec.load(&mut skipped)?;
        let path = spec.path.as_path();
        let scoring = Scoring { min_depth: a.min_depth, crop: a.crop, ..Scoring::whole(max_depth) };
        for s in &skipped {
            eprintln!("skipped {s}");
        }
        let mut ms = Vec::new();
        for s in &ds.samples {
            let result = (|| -> Result<Option<Metrics>> {
                let label_path = ds.label_of(s);
                let label = read_png16(label_path)?;
                let name = label_path.display().to_string();
                let labels = [Label { name: &name, depth: &label }];
                let scored = score_sample(s, &labels, &scoring, |img, focal| Ok(p.predict(img, Some(focal))?.depth))?;
                Ok(scored.into_iter().next().flatten())
            })();
            match result {
                Ok(Some(m)) => ms.push(m),
                Ok(None) => eprintln!("skipped {}: no valid ground-truth pixel", s.image.display()),
                Err(e) => eprintln!("skipped {}: {e:#}", s.image.display()),
            }
        }
        if ms.is_empty() {
            bail!("{}: no sample could be evaluated", path.display());
        }
        let mean = Metrics::mean(&ms);
        json.insert(ds.name.clone(), serde_json::to_value(mean)?);
        rows.push((format!("{} ({} images)", ds.name, ms.len()), mean));
        all.push(mean);
    }
    let overall = Metrics::mean(&all);
    rows.push(("mean over datasets".into(), overall));
    print!("{}", table(&rows));
    if let Some(j) = &a.json {
        let mut v = serde_json::to_value(overall)?;
        v.as_object_mut().unwrap().insert("datasets".into(), serde_json::Value::Object(json));
        write_atomic(j, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    Ok(())
}

/// Scores by relative path, and how many ground-truth files there were and were skipped.
type ScoredPairs<T> = (Vec<(String, T)>, usize, usize);

/// Calls `score` with every ground-truth PNG under `gt_dir` (its path relative to it) and its
/// prediction from `pred_dir`, read and checked for size; a pair that cannot be read, or that
/// `score` finds nothing to score in (it returns None), is reported and skipped. Returns the
/// scores and how many ground-truth files there were and were skipped.
fn score_pairs<T>(
    pred_dir: &Path,
    gt_dir: &Path,
    mut score: impl FnMut(&DepthMap, &DepthMap) -> Option<T>,
) -> Result<ScoredPairs<T>> {
    for (flag, d) in [("--pred", pred_dir), ("--gt", gt_dir)] {
        if !d.is_dir() {
            bail!("{flag} {}: not a folder", d.display());
        }
    }
    let mut gts = Vec::new();
    pngs(gt_dir, &mut gts)?;
    gts.sort();
    if gts.is_empty() {
        bail!("{}: no ground-truth .png files", gt_dir.display());
    }
    let mut scored = Vec::new();
    let mut skipped = 0;
    for g in &gts {
        let rel = g.strip_prefix(gt_dir).unwrap_or(g).to_path_buf();
        let result = (|| -> Result<Option<T>> {
            let p = find_pred(pred_dir, &rel)
                .with_context(|| format!("no prediction for {} in {}", rel.display(), pred_dir.display()))?;
            let gt = read_png16(g)?;
            let pred = read_depth_map(&p)?;
            if (pred.width, pred.height) != (gt.width, gt.height) {
                bail!(
                    "{} is {}x{} but its ground truth {} is {}x{}",
                    p.display(),
                    pred.width,
                    pred.height,
                    g.display(),
                    gt.width,
                    gt.height
                );
            }
            Ok(score(&pred, &gt))
        })();
        match result {
            Ok(Some(m)) => scored.push((rel.display().to_string(), m)),
            Ok(None) => {
                eprintln!("skipped {}: no valid pixel to score", g.display());
                skipped += 1;
            }
            Err(e) => {
                eprintln!("skipped {}: {e:#}", g.display());
                skipped += 1;
            }
        }
    }
    if scored.is_empty() {
        bail!("none of the {} ground-truth images could be evaluated", gts.len());
    }
    Ok((scored, gts.len(), skipped))
}

/// `odgpu eval --table gt-disparity`: the paper's second table, per image and summarised.
fn run_gt_disparity(a: &EvalArgs, pred_dir: &Path, gt_dir: &Path) -> Result<()> {
    for (flag, cap) in [("--max-depth", a.max_depth), ("--pred-max-depth", a.pred_max_depth)] {
        if cap.is_some_and(|c| c.is_nan() || c <= 0.0) {
            bail!("{flag} {}: must be positive", cap.unwrap());
        }
    }
    let caps = Caps { max_sparse: a.max_depth, max_dense: a.pred_max_depth };
    let (per_image, total, skipped) = score_pairs(pred_dir, gt_dir, |dense, sparse| gt_disparity(dense, sparse, caps))?;
    let w = per_image.iter().map(|(n, _)| n.len()).max().unwrap_or(5).max(5);
    println!("{:<w$} {:>10} {:>12} {:>12} {:>8}", "image", "L1", "MSE", "Variance", "pixels");
    for (name, g) in &per_image {
        println!("{name:<w$} {:>10.4} {:>12.4} {:>12.4} {:>8}", g.l1, g.mse, g.variance, g.pixels);
    }
    let figures: Vec<GtDisparity> = per_image.iter().map(|(_, g)| *g).collect();
    let t = summarise(&figures);
    let cap = |c: Option<f64>| c.map_or("no cap".to_string(), |c| format!("<= {c} m"));
    println!(
        "\ndense ({}) - sparse ({}) over {} images, in metres:\n{}",
        cap(caps.max_dense),
        cap(caps.max_sparse),
        t.images,
        t.render()
    );
    if skipped > 0 {
        println!("{skipped} of {total} ground-truth images skipped (listed above)");
    }
    if let Some(j) = &a.json {
        let mut v = serde_json::to_value(t)?;
        let obj = v.as_object_mut().unwrap();
        obj.insert("skipped".into(), skipped.into());
        obj.insert("max_sparse".into(), serde_json::to_value(caps.max_sparse)?);
        obj.insert("max_dense".into(), serde_json::to_value(caps.max_dense)?);
        let rows = per_image.iter().map(|(n, g)| {
            let mut e = serde_json::to_value(g).unwrap();
            e.as_object_mut().unwrap().insert("name".into(), n.clone().into());
            e
        });
        obj.insert("per_image".into(), serde_json::Value::Array(rows.collect()));
        write_atomic(j, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    Ok(())
}

pub fn run(gpu: impl FnOnce() -> Result<odgpu::gpu::Gpu>, a: &EvalArgs) -> Result<()> {
    let (pred_dir, gt_dir) = (a.pred.clone(), a.gt.clone());
    if a.table.is_some() {
        return run_gt_disparity(a, &pred_dir.unwrap(), &gt_dir.unwrap());
    }
    let max_depth = a.max_depth.unwrap_or(80.0);
    if !(a.min_depth > 0.0 && max_depth > a.min_depth) {
        bail!("--min-depth {} / --max-depth {max_depth}: need 0 < min < max", a.min_depth);
    }
    if let Some(m) = &a.model {
        return run_model(&gpu()?, a, m, max_depth);
    }
    let (pred_dir, gt_dir) = (pred_dir.unwrap(), gt_dir.unwrap());
    let (per_image, total, skipped) =
        score_pairs(&pred_dir, &gt_dir, |pred, gt| evaluate(pred, gt, a.min_depth, max_depth, a.crop))?;
    let metrics: Vec<Metrics> = per_image.iter().map(|(_, m)| *m).collect();
    let mean = Metrics::mean(&metrics);
    print!("{}", table(&[(format!("{} images", per_image.len()), mean)]));
    if skipped > 0 {
        println!("{skipped} of {total} ground-truth images skipped (listed above)");
    }
    if let Some(j) = &a.json {
        let mut v = serde_json::to_value(mean)?;
        let obj = v.as_object_mut().unwrap();
        obj.insert("images".into(), per_image.len().into());
        obj.insert("skipped".into(), skipped.into());
        obj.insert(
            "per_image".into(),
            serde_json::Value::Array(
                per_image
                    .iter()
                    .map(|(n, m)| {
                        let mut e = serde_json::to_value(m).unwrap();
                        e.as_object_mut().unwrap().insert("name".into(), n.clone().into());
                        e
                    })
                    .collect(),
            ),
        );
        write_atomic(j, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    Ok(())
}
