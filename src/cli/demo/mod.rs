//! `odgpu demo`: the paper's ablation on the embedded synthetic data, over several seeds. Per seed
//! (its own generated scenes and head initialisation), the same data, model and budget trained as
//! three arms: `sparse` (the paper's baseline: SiLog on the LiDAR points alone), `sparse+dense`
//! (SiLog on the points and the stereo maps: the control the paper did not run) and `consistency`
//! (the paper's method); `--arms` adds the consistency loss with L_con range-capped (the paper's
//! suggested future work) and the other weighting rules. Each arm is evaluated as the
//! paper does (street frames against dense stereo depth, orchard frames against sparse LiDAR) and
//! beyond it, against the exact depth synth renders for the orchard frames, overall and near the
//! camera, where the LiDARs see little ground. `table.md` and `table.json` hold mean +- standard
//! deviation over the seeds; `predictions/` colour-mapped depth of the first seed's models.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use odgpu::data::dataset::Dataset;
use odgpu::dist::Comm;
use odgpu::eval::regions::{EDGE_RADIUS, EDGE_STEP};
use odgpu::eval::Metrics;
use odgpu::gpu::Gpu;
use odgpu::infer::Predictor;
use odgpu::io::depth_files::read_png16;
use odgpu::io::image::load_rgb;
use odgpu::io::write_atomic;
use odgpu::plot::colormap::{robust_range, write_preview, Colormap, Preview, Values};
use odgpu::train::{read_records, DataSpec, LossKind, LossWeights, TrainConfig};

mod evals;
mod frames;
mod stats;
mod table;

use evals::{exact_depth_path, score, Eval, Figures, EVALS};
use frames::{write_frames, Frame};
use stats::spread;
use table::{paired, pairs, render_table};

use super::train::{default_data, run_config, synthetic_config, DataLayout, DEFAULT_LAYOUT, SYNTHETIC_EPOCHS};

#[derive(Args)]
pub struct DemoArgs {
    /// Output folder: data/seedN, runs/seedN/ARM, table.md, table.json, comparison.png (a chart of the table), predictions/.
    #[arg(long)]
    out: PathBuf,
    /// How many seeds (each its own scenes and head initialisation); one seed is three default
    /// training runs, about 8 minutes on two CPU cores with lavapipe. The paired 95 % intervals
    /// need at least 2; 5 is a finding.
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
    /// The gaps of the exact-depth evaluation: pixels farther than this (px, in every direction)
    /// from every LiDAR label of the frame. At 384x288 the LiDAR rows lie 5-8 px apart, and
    /// none reaches above their top beam's +15 degrees.
    #[arg(long, default_value_t = 4)]
    gap: usize,
    /// The arms to train, comma-separated: `sparse` (the paper's baseline, the LiDAR points alone),
    /// `sparse+dense` (the points and the stereo maps, no L_con: the control the paper did not
    /// run) and `consistency` (the paper's method), the default; `consistency-capped` (L_con
    /// below --con-max-depth, the paper's future work); and, to compare the loss weighting rules,
    /// `consistency-fixed` and `consistency-uncertainty` (`--loss-weights fixed` or
    /// `uncertainty`; `consistency` is the paper's learned rule).
    #[arg(long, value_delimiter = ',', default_values_t = PAPER_ARMS.map(String::from))]
    arms: Vec<String>,
}

/// The arms of the paper's ablation, the default of `--arms`.
const PAPER_ARMS: [&str; 3] = ["sparse", "sparse+dense", "consistency"];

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
        ("sparse", Box::new(|c: &mut TrainConfig| c.loss = LossKind::Sparse)),
        ("sparse+dense", Box::new(|c: &mut TrainConfig| c.loss = LossKind::SparseDense)),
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
        if name == "silog" {
            bail!("--arms: the arm silog is now two: `sparse` (the LiDAR points alone, the paper's baseline) and `sparse+dense` (what the silog arm trained on)");
        }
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
    // The listing of the data's files is the run's record, not a setting.
    let saved = TrainConfig { train_files: Vec::new(), ..TrainConfig::read(&config)?.stored_in(run) };
    let (there, here) = (serde_json::to_value(&saved)?, serde_json::to_value(cfg.stored_in(run))?);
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
            groups: EVALS.iter().map(|e| e.title.to_string()).collect(),
            series: figures
                .iter()
                .map(|(arm, by_eval)| {
                    let values = EVALS
                        .iter()
                        .map(|e| match by_eval.get(e.key) {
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
    // The first validation frame of each set, with each arm's depth of it (the first seed's).
    let mut frames: Vec<Frame> = Vec::new();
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
            // At the input the arm was trained at (the short side of its crop; taken from its
            // config, as runs reused from an earlier odgpu may lack the checkpoint's train_crop):
            // the 288x384 frames go in at 210x280, the token grid the head was trained on. A head
            // trained on 224x294 crops scored AbsRel 0.34 (orchard) and 0.31 (street) at an input
            // of 280 (20x27 tokens), against 0.24 and 0.25 at 224, its own grid: the tiny encoder
            // has seen one resolution only.
            let checkpoint = run.join("checkpoint.safetensors");
            let (p, _) = Predictor::open(gpu, &checkpoint, &Default::default(), Some(cfg.crop.0.min(cfg.crop.1)))?;
            // Each evaluation's metrics over the validation sets of its domain, one entry per seed.
            let mut this_seed: BTreeMap<&str, Vec<Metrics>> = BTreeMap::new();
            for (k, (spec, ds)) in sets.iter().enumerate() {
                let street = spec.supervision == "dense";
                let evals: Vec<&Eval> = EVALS.iter().filter(|e| e.street == street).collect();
                for (e, m) in evals.iter().zip(score(&p, ds, &evals, a)?) {
                    this_seed.entry(e.key).or_default().push(m);
                }
                if seed == a.seed {
                    let depth = write_prediction(&p, ds, &a.out.join("predictions"), name)?;
                    if frames.len() <= k {
                        frames.push(frame_of(ds, street)?);
                    }
                    frames[k].arms.push((name.to_string(), depth));
                }
            }
            let by_eval = figures.entry(name).or_default();
            for (key, ms) in this_seed {
                by_eval.entry(key).or_default().push(Metrics::mean(&ms).into());
            }
        }
    }
    let seeds: Vec<u64> = (a.seed..a.seed + a.seeds as u64).collect();
    let pairs = pairs(&figures);
    let md = render_table(&figures, &pairs, &seeds, epochs, a);
    print!("{md}");
    write_atomic(&a.out.join("table.md"), md.as_bytes())?;
    let mut json = serde_json::Map::new();
    json.insert("seeds".into(), serde_json::to_value(&seeds)?);
    json.insert("epochs".into(), epochs.into());
    json.insert("con_max_depth".into(), serde_json::to_value(a.con_max_depth)?);
    json.insert("near".into(), a.near.into());
    json.insert("gap_px".into(), a.gap.into());
    json.insert("edges".into(), serde_json::json!({"step": EDGE_STEP, "radius_px": EDGE_RADIUS}));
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
    let mut paired_json = Vec::new();
    for (x, y, what) in &pairs {
        let mut e = serde_json::Map::new();
        for ev in &EVALS {
            let d = |f: fn(&Figures) -> f64| paired(&figures, x, y, ev.key, f);
            e.insert(
                ev.key.into(),
                serde_json::json!({
                    "abs_rel": d(|f| f.abs_rel).map(|p| serde_json::json!({"verdict": p.verdict(true), "difference": p})),
                    "d1": d(|f| f.d1).map(|p| serde_json::json!({"verdict": p.verdict(false), "difference": p})),
                    "rmse": d(|f| f.rmse).map(|p| serde_json::json!({"verdict": p.verdict(true), "difference": p})),
                }),
            );
        }
        paired_json.push(serde_json::json!({"a": x, "b": y, "measures": what, "a_minus_b": e}));
    }
    json.insert("paired".into(), paired_json.into());
    write_atomic(&a.out.join("table.json"), serde_json::to_string_pretty(&json)?.as_bytes())?;
    comparison_chart(&a.out.join("comparison.png"), &figures, &seeds, epochs)?;
    write_frames(&a.out.join("frames.png"), &frames)?;
    println!(
        "demo in {:.0} s: {} and {} (tables), {} (chart), {} (one frame per domain by each arm), {} \
         (colour-mapped predictions of seed {})",
        t.elapsed().as_secs_f64(),
        a.out.join("table.md").display(),
        a.out.join("table.json").display(),
        a.out.join("comparison.png").display(),
        a.out.join("frames.png").display(),
        a.out.join("predictions").display(),
        a.seed
    );
    Ok(())
}

/// The first validation frame of a set, with its exact depth and LiDAR labels, for frames.png.
fn frame_of(ds: &Dataset, street: bool) -> Result<Frame> {
    let first = ds.samples.first().with_context(|| format!("{}: no validation frame", ds.name))?;
    let exact = exact_depth_path(&first.image)
        .with_context(|| format!("{}: no exact depth beside it", first.image.display()))?;
    let name = first.image.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(Frame {
        title: format!("{} validation frame {name} ({})", ds.name, if street { "street" } else { "orchard" }),
        image: load_rgb(&first.image)?,
        exact: read_png16(&exact)?.data,
        lidar: read_png16(&first.sparse)?.data,
        arms: Vec::new(),
    })
}

/// The first frame of `ds` by the model of `arm`, colour-mapped beside its image, with a colour
/// bar over the range of the frame's labels; returns the depth.
fn write_prediction(p: &Predictor, ds: &Dataset, dir: &Path, arm: &str) -> Result<Vec<f32>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let first = ds.samples.first().with_context(|| format!("{}: no validation frame", ds.name))?;
    let img = load_rgb(&first.image)?;
    let d = p.predict(&img, Some(first.focal))?;
    // One range for every arm's preview of a frame (from its labels), so colours compare.
    let range = robust_range(&read_png16(ds.label_of(first))?.data, Values::Metres);
    let preview = Preview { map: Colormap::Turbo, values: Values::Metres, range, beside: Some(&img), colour_bar: true };
    write_preview(&dir.join(format!("{}_{arm}.png", ds.name)), &d.depth.data, img.width, img.height, &preview)?;
    std::fs::copy(&first.image, dir.join(format!("{}_rgb.png", ds.name)))
        .with_context(|| format!("cannot copy {}", first.image.display()))?;
    Ok(d.depth.data)
}
