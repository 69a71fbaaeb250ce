//! `odgpu demo`: the paper's ablation on the embedded synthetic data, over several seeds. Per seed
//! (its own generated scenes and head initialisation), the same data, model and budget trained as
//! three arms: `--loss silog` (the paper's baseline), the consistency loss, and the consistency
//! loss with L_con range-capped (the paper's suggested future work). Each arm is evaluated as the
//! paper does (street frames against dense stereo depth, orchard frames against sparse LiDAR) and
//! beyond it, against the exact depth synth renders for the orchard frames, overall and near the
//! camera, where the LiDARs see little ground. `table.md` and `table.json` hold mean +- standard
//! deviation over the seeds; `predictions/` colour-mapped depth of the first seed's models. `--arms`
//! adds the other loss weighting rules as arms (`consistency-fixed`, `consistency-uncertainty`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;

use odgpu::data::dataset::{Dataset, Supervision};
use odgpu::dist::Comm;
use odgpu::eval::{evaluate, Crop, Metrics};
use odgpu::gpu::Gpu;
use odgpu::infer::Predictor;
use odgpu::io::colormap::{robust_range, write_preview, Colormap, Preview, Values};
use odgpu::io::depth_files::{read_png16, DepthMap};
use odgpu::io::image::load_rgb;
use odgpu::io::write_atomic;
use odgpu::model::load::open;
use odgpu::train::{read_records, DataSpec, LossKind, LossWeights, TrainConfig};

use super::train::{default_data, run_config, synthetic_config, DataLayout, DEFAULT_LAYOUT, SYNTHETIC_EPOCHS};

#[derive(Args)]
pub struct DemoArgs {
    /// Output folder: data/seedN, runs/seedN/ARM, table.md, table.json, comparison.png (a chart of the table), predictions/.
    #[arg(long)]
    out: PathBuf,
    /// How many seeds (each its own scenes and head initialisation); one seed is three default
    /// training runs, about 30 minutes on two CPU cores with lavapipe.
    #[arg(long, default_value_t = 1)]
    seeds: usize,
    /// The first seed (seeds are FIRST, FIRST + 1, ...).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Epochs of each run (default: as `odgpu train` on the synthetic data).
    #[arg(long)]
    epochs: Option<usize>,
    /// Training sequences per domain (street and orchard), as `odgpu train`'s default data.
    #[arg(long, default_value_t = DEFAULT_LAYOUT.train_sequences)]
    sequences: usize,
    /// Frames per training sequence.
    #[arg(long, default_value_t = DEFAULT_LAYOUT.train_frames)]
    frames: usize,
    /// Validation sequences per domain.
    #[arg(long, default_value_t = DEFAULT_LAYOUT.val_sequences)]
    val_sequences: usize,
    /// Frames per validation sequence.
    #[arg(long, default_value_t = DEFAULT_LAYOUT.val_frames)]
    val_frames: usize,
    /// The range cap of the third arm's L_con (m): where the synthetic stereo's depth error starts
    /// to grow (`odgpu bench prep` on the default data: AbsRel 0.048 at 10-20 m, 0.085 at 20-40 m,
    /// 0.147 at 40-80 m).
    #[arg(long, default_value_t = CON_CAP)]
    con_max_depth: f32,
    /// The near range of the exact-depth evaluation (m).
    #[arg(long, default_value_t = 10.0)]
    near: f64,
    /// The arms to train, comma-separated: the paper's three (default) and, to compare the loss
    /// weighting rules, `consistency-fixed` and `consistency-uncertainty` (the consistency loss
    /// with `--loss-weights fixed` or `uncertainty`; `consistency` is the paper's learned rule).
    #[arg(long, value_delimiter = ',', default_values_t = PAPER_ARMS.map(String::from))]
    arms: Vec<String>,
}

/// The arms of the paper's ablation, the default of `--arms`.
const PAPER_ARMS: [&str; 3] = ["silog", "consistency", "consistency-capped"];

/// The default cap: past 20 m the default data's stereo depth error grows with depth (above).
const CON_CAP: f32 = 20.0;

/// What an arm changes in the run's config.
type ArmChange = Box<dyn Fn(&mut TrainConfig)>;

/// Every arm the demo knows: a name and what it changes in the run's config.
fn known_arms(cap: f32) -> Vec<(&'static str, ArmChange)> {
    let consistency = |weights: LossWeights| -> ArmChange {
        Box::new(move |c: &mut TrainConfig| {
            c.loss = LossKind::Consistency;
            c.loss_weights = weights;
        })
    };
    vec![
        ("silog", Box::new(|c: &mut TrainConfig| c.loss = LossKind::Silog)),
        ("consistency", consistency(LossWeights::Learned)),
        (
            "consistency-capped",
            Box::new(move |c: &mut TrainConfig| {
                c.loss = LossKind::Consistency;
                c.con_max_depth = Some(cap);
            }),
        ),
        ("consistency-fixed", consistency(LossWeights::Fixed)),
        ("consistency-uncertainty", consistency(LossWeights::Uncertainty)),
    ]
}

/// The arms named by `--arms`, in the order given; an unknown or repeated name is refused.
fn chosen_arms(names: &[String], cap: f32) -> Result<Vec<(&'static str, ArmChange)>> {
    let mut known = known_arms(cap);
    let all: Vec<&str> = known.iter().map(|a| a.0).collect();
    let mut chosen = Vec::new();
    for name in names {
        let Some(i) = known.iter().position(|a| a.0 == name) else {
            if chosen.iter().any(|a: &(&str, ArmChange)| a.0 == name) {
                bail!("--arms names {name} twice");
            }
            bail!("--arms: no arm {name:?}; the arms are {}", all.join(", "));
        };
        chosen.push(known.remove(i));
    }
    if chosen.is_empty() {
        bail!("--arms names no arm; the arms are {}", all.join(", "));
    }
    Ok(chosen)
}

/// The evaluations of each arm, as (key, what it is).
const EVALS: [(&str, &str); 4] = [
    ("street_stereo", "street vs dense stereo"),
    ("orchard_lidar", "orchard vs sparse LiDAR"),
    ("orchard_exact", "orchard vs exact depth"),
    ("orchard_near", "orchard vs exact depth, near"),
];

/// One evaluation's figures for one model.
#[derive(Clone, Copy, Serialize)]
struct Figures {
    abs_rel: f64,
    d1: f64,
    rmse: f64,
}

impl From<Metrics> for Figures {
    fn from(m: Metrics) -> Figures {
        Figures { abs_rel: m.abs_rel, d1: m.d1, rmse: m.rmse }
    }
}

/// The ground truth of one evaluation for one sample, kept to `max` metres.
fn truth(ds: &Dataset, s: &odgpu::data::dataset::Sample, exact: bool, max: Option<f64>) -> Result<DepthMap> {
    let path = if exact {
        exact_depth_path(&s.image).with_context(|| format!("{}: no exact depth beside it", s.image.display()))?
    } else {
        match ds.supervision {
            Supervision::Dense => s.dense.clone().unwrap_or(s.sparse.clone()),
            Supervision::Sparse => s.sparse.clone(),
        }
    };
    let mut gt = read_png16(&path)?;
    if let Some(m) = max {
        gt.data.iter_mut().filter(|v| **v as f64 > m).for_each(|v| *v = 0.0);
    }
    Ok(gt)
}

/// synth's exact depth of a frame: SEQ/proj_depth/groundtruth/image_02/NAME beside SEQ/image_02/data/NAME.
fn exact_depth_path(image: &Path) -> Option<PathBuf> {
    let seq = image.parent()?.parent()?.parent()?;
    let p = seq.join("proj_depth/groundtruth/image_02").join(image.file_name()?);
    p.is_file().then_some(p)
}

/// Mean metrics of `p` over a dataset's frames against each of `truths` (exact depth or not, a
/// range cap): every frame is predicted once and scored against all of them.
fn score(p: &Predictor, ds: &Dataset, truths: &[(bool, Option<f64>)]) -> Result<Vec<Metrics>> {
    let mut ms = vec![Vec::new(); truths.len()];
    for s in &ds.samples {
        let img = load_rgb(&s.image)?;
        let pred = p.predict(&img, Some(s.focal))?;
        for (m, &(exact, max)) in ms.iter_mut().zip(truths) {
            m.extend(evaluate(&pred.depth, &truth(ds, s, exact, max)?, 1e-3, 80.0, Crop::None));
        }
    }
    ms.iter()
        .map(|m| {
            if m.is_empty() {
                bail!("{}: no frame with valid ground truth", ds.name);
            }
            Ok(Metrics::mean(m))
        })
        .collect()
}

/// What an arm's run folder holds from an earlier demo into the same `--out`: a demo stopped
/// after an hour of a three-seed table continues where it stopped instead of starting over.
enum Earlier {
    None,
    Finished,
    Resumable,
}

fn earlier_run(run: &Path, cfg: &TrainConfig) -> Result<Earlier> {
    let config = run.join("config.json");
    if !config.is_file() {
        return Ok(Earlier::None);
    }
    let saved = TrainConfig::read(&config)?;
    let (there, here) = (serde_json::to_value(&saved)?, serde_json::to_value(cfg)?);
    let differ: Vec<String> = here
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(k, v)| there.get(k.as_str()) != Some(v))
        .map(|(k, v)| format!("{k} {} there, {v} here", there.get(k.as_str()).unwrap_or(&serde_json::Value::Null)))
        .collect();
    if !differ.is_empty() {
        bail!(
            "{} holds a run with another config than this demo's ({}): remove it or choose another --out",
            run.display(),
            differ.join("; ")
        );
    }
    let metrics = run.join("metrics.jsonl");
    let done = read_records(&metrics)?.last().is_some_and(|r| r.epoch >= cfg.epochs);
    if done && run.join("checkpoint.safetensors").is_file() {
        return Ok(Earlier::Finished);
    }
    if run.join("checkpoint.safetensors").is_file() {
        return Ok(Earlier::Resumable);
    }
    // Stopped before its first save: nothing to continue, and a new run must not append to
    // the old metrics.
    if metrics.is_file() {
        std::fs::remove_file(&metrics).with_context(|| format!("cannot remove {}", metrics.display()))?;
    }
    Ok(Earlier::None)
}

/// `comparison.png`: per figure (AbsRel, d1, RMSE) one panel with a group of bars per evaluation,
/// a bar per arm at its mean over seeds with a whisker of +- one standard deviation.
fn comparison_chart(
    path: &Path,
    figures: &BTreeMap<&str, BTreeMap<&str, Vec<Figures>>>,
    seeds: &[u64],
    epochs: usize,
) -> Result<()> {
    type Metric = (&'static str, fn(&Figures) -> f64);
    let metrics: [Metric; 3] = [
        ("AbsRel (lower is better)", |f| f.abs_rel),
        ("d1 (higher is better)", |f| f.d1),
        ("RMSE, m (lower is better)", |f| f.rmse),
    ];
    let panels: Vec<odgpu::plot::Bars> = metrics
        .iter()
        .map(|&(metric, pick)| odgpu::plot::Bars {
            metric: metric.into(),
            groups: EVALS.iter().map(|e| e.1.to_string()).collect(),
            series: figures
                .iter()
                .map(|(arm, by_eval)| {
                    let values = EVALS
                        .iter()
                        .map(|(key, _)| match by_eval.get(key) {
                            Some(fs) if !fs.is_empty() => {
                                let s = spread(fs.iter().map(pick).collect());
                                (s.mean, s.std)
                            }
                            _ => (f64::NAN, 0.0),
                        })
                        .collect();
                    (arm.to_string(), values)
                })
                .collect(),
        })
        .collect();
    let title = format!(
        "odgpu demo: {} seed(s), {epochs} epochs per arm; bars: mean, whiskers: +- std over seeds",
        seeds.len()
    );
    odgpu::plot::grouped_bars(path, &title, &panels)
}

/// mean +- sample standard deviation (0 with one value).
#[derive(Serialize)]
struct Spread {
    mean: f64,
    std: f64,
    values: Vec<f64>,
}

fn spread(values: Vec<f64>) -> Spread {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 { values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    Spread { mean, std: var.sqrt(), values }
}

pub fn run(gpu: &Gpu, a: &DemoArgs) -> Result<()> {
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    for (flag, n) in [
        ("--sequences", a.sequences),
        ("--frames", a.frames),
        ("--val-sequences", a.val_sequences),
        ("--val-frames", a.val_frames),
    ] {
        if n == 0 {
            bail!("{flag} must be at least 1");
        }
    }
    let t = std::time::Instant::now();
    let arms = chosen_arms(&a.arms, a.con_max_depth)?;
    // figures[arm][eval] = one entry per seed.
    let mut figures: BTreeMap<&str, BTreeMap<&str, Vec<Figures>>> = BTreeMap::new();
    let mut epochs = 0;
    let layout = DataLayout {
        train_sequences: a.sequences,
        train_frames: a.frames,
        val_sequences: a.val_sequences,
        val_frames: a.val_frames,
    };
    for seed in a.seed..a.seed + a.seeds as u64 {
        let (train, val) = default_data(gpu, &a.out.join("data").join(format!("seed{seed}")), seed, layout)?;
        let sets: Vec<(DataSpec, Dataset)> =
            val.iter().map(|v| Ok((v.clone(), v.load(&mut Vec::new())?))).collect::<Result<_>>()?;
        for (name, change) in &arms {
            let mut cfg = synthetic_config(
                train.clone(),
                val.clone(),
                LossKind::Consistency,
                a.epochs.unwrap_or(SYNTHETIC_EPOCHS),
                seed,
            );
            epochs = cfg.epochs;
            change(&mut cfg);
            let run = a.out.join("runs").join(format!("seed{seed}")).join(name);
            match earlier_run(&run, &cfg)? {
                Earlier::Finished => {
                    eprintln!("seed {seed}: {} holds the {name} arm's finished run; reusing it", run.display())
                }
                Earlier::Resumable => {
                    eprintln!("seed {seed}: continuing the {name} arm's interrupted run in {}", run.display());
                    run_config(gpu, &Comm::solo(), &cfg, &run, true)?;
                }
                Earlier::None => {
                    eprintln!("seed {seed}: training the {name} arm ...");
                    run_config(gpu, &Comm::solo(), &cfg, &run, false)?;
                }
            }
            let ck = open(&run.join("checkpoint.safetensors"), &Default::default())?;
            // At the input the arm was trained at (the short side of its crop; taken from its
            // config, as runs reused from an earlier odgpu may lack the checkpoint's train_crop):
            // the 288x384 frames go in at 210x280, the token grid the head was trained on. A head
            // trained on 224x294 crops scored AbsRel 0.34 (orchard) and 0.31 (street) at an input
            // of 280 (20x27 tokens), against 0.24 and 0.25 at 224, its own grid: the tiny encoder
            // has seen one resolution only.
            let p = Predictor::new(gpu, ck.build(gpu)?, cfg.crop.0.min(cfg.crop.1))?;
            let by_eval = figures.entry(name).or_default();
            for (spec, ds) in &sets {
                let street = spec.supervision == "dense";
                let runs: Vec<(&str, bool, Option<f64>)> = if street {
                    vec![("street_stereo", false, None)]
                } else {
                    vec![
                        ("orchard_lidar", false, None),
                        ("orchard_exact", true, None),
                        ("orchard_near", true, Some(a.near)),
                    ]
                };
                let truths: Vec<(bool, Option<f64>)> = runs.iter().map(|&(_, e, m)| (e, m)).collect();
                for ((key, _, _), m) in runs.iter().zip(score(&p, ds, &truths)?) {
                    by_eval.entry(key).or_default().push(m.into());
                }
                if seed == a.seed {
                    write_prediction(&p, ds, &a.out.join("predictions"), name)?;
                }
            }
        }
    }
    let seeds: Vec<u64> = (a.seed..a.seed + a.seeds as u64).collect();
    let md = render_table(&figures, &seeds, epochs, a);
    print!("{md}");
    write_atomic(&a.out.join("table.md"), md.as_bytes())?;
    let mut json = serde_json::Map::new();
    json.insert("seeds".into(), serde_json::to_value(&seeds)?);
    json.insert("epochs".into(), epochs.into());
    json.insert("con_max_depth".into(), serde_json::to_value(a.con_max_depth)?);
    json.insert("near".into(), a.near.into());
    let mut arms_json = serde_json::Map::new();
    for (arm, by_eval) in &figures {
        let mut e = serde_json::Map::new();
        for (key, fs) in by_eval {
            let pick = |f: fn(&Figures) -> f64| spread(fs.iter().map(f).collect());
            e.insert(
                key.to_string(),
                serde_json::json!({
                    "abs_rel": pick(|f| f.abs_rel),
                    "d1": pick(|f| f.d1),
                    "rmse": pick(|f| f.rmse),
                }),
            );
        }
        arms_json.insert(arm.to_string(), serde_json::Value::Object(e));
    }
    json.insert("arms".into(), serde_json::Value::Object(arms_json));
    write_atomic(&a.out.join("table.json"), serde_json::to_string_pretty(&json)?.as_bytes())?;
    comparison_chart(&a.out.join("comparison.png"), &figures, &seeds, epochs)?;
    println!(
        "demo in {:.0} s: {} and {} (tables), {} (chart), {} (colour-mapped predictions of seed {})",
        t.elapsed().as_secs_f64(),
        a.out.join("table.md").display(),
        a.out.join("table.json").display(),
        a.out.join("comparison.png").display(),
        a.out.join("predictions").display(),
        a.seed
    );
    Ok(())
}

fn render_table(
    figures: &BTreeMap<&str, BTreeMap<&str, Vec<Figures>>>,
    seeds: &[u64],
    epochs: usize,
    a: &DemoArgs,
) -> String {
    let mut md = format!(
        "{} seed(s) ({}), {epochs} epochs per arm; mean +- std over seeds; L_con capped at {} m in the \
         capped arm; near = exact depth up to {} m\n\n| arm |",
        seeds.len(),
        seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", "),
        a.con_max_depth,
        a.near
    );
    for (_, title) in EVALS {
        md.push_str(&format!(" {title}: AbsRel | d1 | RMSE |"));
    }
    md.push_str("\n|---|");
    md.push_str(&"---|---|---|".repeat(EVALS.len()));
    md.push('\n');
    let cell = |v: Vec<f64>, digits: usize| {
        let s = spread(v);
        if seeds.len() > 1 {
            format!(" {:.d$} +- {:.d$} |", s.mean, s.std, d = digits)
        } else {
            format!(" {:.d$} |", s.mean, d = digits)
        }
    };
    for (arm, by_eval) in figures {
        md.push_str(&format!("| {arm} |"));
        for (key, _) in EVALS {
            let fs = &by_eval[key];
            md.push_str(&cell(fs.iter().map(|f| f.abs_rel).collect(), 3));
            md.push_str(&cell(fs.iter().map(|f| f.d1).collect(), 3));
            md.push_str(&cell(fs.iter().map(|f| f.rmse).collect(), 2));
        }
        md.push('\n');
    }
    md
}

/// The first frame of `ds` by the model of `arm`, colour-mapped beside its image, with a colour
/// bar over the range of the frame's labels.
fn write_prediction(p: &Predictor, ds: &Dataset, dir: &Path, arm: &str) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let first = ds.samples.first().with_context(|| format!("{}: no validation frame", ds.name))?;
    let img = load_rgb(&first.image)?;
    let d = p.predict(&img, Some(first.focal))?;
    // One range for every arm's preview of a frame (from its labels), so colours compare.
    let range = robust_range(&truth(ds, first, false, None)?.data, Values::Metres);
    let preview = Preview { map: Colormap::Turbo, values: Values::Metres, range, beside: Some(&img), colour_bar: true };
    write_preview(&dir.join(format!("{}_{arm}.png", ds.name)), &d.depth.data, img.width, img.height, &preview)?;
    std::fs::copy(&first.image, dir.join(format!("{}_rgb.png", ds.name)))
        .with_context(|| format!("cannot copy {}", first.image.display()))?;
    Ok(())
}
