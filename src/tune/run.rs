//! `odgpu tune`: record the tunable kernels' shapes from one forward pass (and with `train` one
//! training step) of a random model, try every candidate of each kernel in a child process
//! under a memory and time watchdog, and write the fastest per shape key to the tuning file.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use super::candidate::{plan_default, plan_default_any, runs_at, CompileCost, ShapeTime};
use crate::autograd::Graph;
use crate::gpu::Gpu;
use crate::model::{DepthAnything, ModelConfig, OutputKind};
use crate::tiles::{
    cache_dir, candidates, Choice, Config, Refusal, Tunable, TuneRun, TunedKernel, TuningFile, TUNE_ENV,
};

pub struct TuneOptions {
    pub preset: String,
    pub height: usize,
    pub width: usize,
    /// Also the shapes of a training step (the backward's GEMMs, the attention backward).
    pub train: bool,
    /// Stop trying candidates past this many seconds (the default plan's are tried first).
    pub budget_s: f64,
    /// A candidate's child is killed past this many seconds...
    pub candidate_timeout_s: f64,
    /// ... or past this much resident memory.
    pub candidate_memory_mb: u64,
    pub reps: usize,
    /// A tile must beat the one that would run otherwise by more than this fraction to be kept...
    pub margin: f64,
    /// ... and a shape's own tile must save this share of the pass's time in tuned kernels.
    pub min_gain: f64,
    /// A tile other than the plan's is left out where compiling it took more than this many MB
    /// of resident memory above what the plan's tile took (on CPU drivers a larger tile's
    /// compile can take hundreds of MB more, which raises every pass's peak).
    pub max_extra_mb: u64,
    /// Try again the candidates the file records as refused.
    pub retry_refused: bool,
    /// Where to write; None: the cache folder's file for this device.
    pub out: Option<PathBuf>,
    /// The arguments that open the same device in the child (`--adapter N`, `--limits ...`).
    pub device_args: Vec<String>,
}

/// How a candidate went.
enum Outcome {
    Timed(Vec<ShapeTime>, CompileCost),
    /// Blew up, failed or was wrong: why.
    Refused(String),
    /// Not tried (the budget ran out, or refused before).
    Skipped(String),
}

/// The shapes of the tunable kernels one forward pass (and a training step) launches.
pub fn record_shapes(gpu: &Gpu, o: &TuneOptions) -> Result<Vec<(Tunable, usize)>> {
    gpu.tiles.record_tunables(true);
    let shapes = (|| -> Result<Vec<(Tunable, usize)>> {
        let cfg = ModelConfig::preset(&o.preset, OutputKind::Metric { max_depth: 80.0 })?;
        let p = cfg.encoder.patch;
        if o.height == 0 || o.width == 0 || !o.height.is_multiple_of(p) || !o.width.is_multiple_of(p) {
            bail!("--size/--width must be positive multiples of {p}, got {}x{}", o.height, o.width);
        }
        {
            let model = DepthAnything::random_with(gpu, &cfg, 1, true)?;
            let image: Vec<f32> =
                (0..3 * o.height * o.width).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
            let g = Graph::no_grad(gpu);
            let x = g.constant(gpu.upload(&[1, 3, o.height, o.width], &image)?);
            let depth = model.predict(&g, &x)?;
            gpu.to_vec(&depth.value)?;
        }
        if o.train {
            crate::bench::train::bench_train(gpu, &o.preset, (o.height, o.width), 1, 1, 1, false)?;
        }
        Ok(gpu.tiles.recorded_tunables())
    })();
    gpu.tiles.record_tunables(false);
    shapes
}

/// Resident memory of a process in MB (Linux; None elsewhere).
fn rss_mb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024)
}

/// Runs one candidate in a child process, watched: killed past the memory or time limit.
fn try_candidate(o: &TuneOptions, kernel: TunedKernel, config: &Config, shapes_file: &std::path::Path) -> Outcome {
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => return Outcome::Refused(format!("cannot find the odgpu binary to run a candidate in: {e}")),
    };
    let mut cmd = Command::new(exe);
    cmd.args(&o.device_args)
        .arg("tune-candidate")
        .args(["--kernel", kernel.name(), "--config", &config.text(), "--reps", &o.reps.to_string()])
        .arg("--shapes")
        .arg(shapes_file)
        .env(TUNE_ENV, "off")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = match cmd.spawn() {
        Ok(c) => c,
        Err(e) => return Outcome::Refused(format!("cannot start a candidate's process: {e}")),
    };
    // Drained on threads so that a chatty child cannot block on a full pipe.
    let drain = |r: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            if let Some(mut r) = r {
                let _ = r.read_to_string(&mut s);
            }
            s
        })
    };
    let out = drain(child.stdout.take().map(|r| Box::new(r) as Box<dyn Read + Send>));
    let err = drain(child.stderr.take().map(|r| Box::new(r) as Box<dyn Read + Send>));
    let start = Instant::now();
    let mut peak = 0;
    let killed = loop {
        match child.try_wait() {
            Ok(Some(_)) => break None,
            Ok(None) => {}
            Err(e) => break Some(format!("lost its process: {e}")),
        }
        peak = peak.max(rss_mb(child.id()).unwrap_or(0));
        if peak > o.candidate_memory_mb {
            break Some(format!("took more than {} MB resident (killed)", o.candidate_memory_mb));
        }
        if start.elapsed().as_secs_f64() > o.candidate_timeout_s {
            break Some(format!("ran past {:.0} s (killed)", o.candidate_timeout_s));
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    if let Some(why) = killed {
        let _ = child.kill();
        let _ = child.wait();
        return Outcome::Refused(why);
    }
    let status = child.wait();
    let (stdout, stderr) = (out.join().unwrap_or_default(), err.join().unwrap_or_default());
    match status {
        Ok(s) if s.success() => {}
        Ok(s) => {
            let last = stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no message");
            let last = last.trim_start_matches("Error: ").trim_start_matches("error: ").trim();
            return Outcome::Refused(match s.code() {
                Some(_) => last.to_string(),
                None => format!("its process died ({s}): {last}"),
            });
        }
        Err(e) => return Outcome::Refused(format!("lost its process: {e}")),
    }
    let times: Result<Vec<ShapeTime>, _> =
        stdout.lines().filter_map(|l| l.strip_prefix("TIME ")).map(serde_json::from_str).collect();
    let cost: Result<Option<CompileCost>, _> =
        stdout.lines().filter_map(|l| l.strip_prefix("COMPILE ")).map(serde_json::from_str).next().transpose();
    match (times, cost) {
        (Ok(t), Ok(c)) => Outcome::Timed(t, c.unwrap_or_default()),
        (Err(e), _) | (_, Err(e)) => Outcome::Refused(format!("its process printed what the tuner cannot read: {e}")),
    }
}

/// Writes `line` above the progress bar, or on stderr where the bar is hidden (not a terminal).
fn say(pb: &indicatif::ProgressBar, line: &str) {
    if pb.is_hidden() {
        eprintln!("{line}");
    } else {
        pb.println(line);
    }
}

/// What `odgpu tune` found, for its table.
pub struct TuneReport {
    pub path: PathBuf,
    pub choices: Vec<Choice>,
    /// (kernel, shape key, shapes of that key).
    pub shapes: BTreeMap<(TunedKernel, usize), Vec<Tunable>>,
    pub refused: Vec<Refusal>,
    pub seconds: f64,
    pub tried: usize,
}

pub fn tune(gpu: &Gpu, o: &TuneOptions) -> Result<TuneReport> {
    let start = Instant::now();
    let path = match &o.out {
        Some(p) => p.clone(),
        None => cache_dir()
            .context("no cache folder for the tuning file: set XDG_CACHE_HOME or HOME, or give --out")?
            .join(gpu.identity.file_name()),
    };
    let mut file = match TuningFile::read(&path) {
        Ok(Some(f)) if f.mismatch(&gpu.identity).is_none() => f,
        Ok(Some(f)) => {
            eprintln!("odgpu tune: replacing {}: {}", path.display(), f.mismatch(&gpu.identity).unwrap_or_default());
            TuningFile::new(gpu.identity.clone())
        }
        Ok(None) => TuningFile::new(gpu.identity.clone()),
        Err(e) => {
            eprintln!("odgpu tune: replacing {}: {e:#}", path.display());
            TuningFile::new(gpu.identity.clone())
        }
    };
    eprintln!(
        "odgpu tune: recording the shapes of {} at {}x{}{} ...",
        o.preset,
        o.height,
        o.width,
        if o.train { ", inference and a training step" } else { ", inference" }
    );
    let counted = record_shapes(gpu, o)?;
    // The budget is for the candidates: recording (a cold compile of the model's pipelines)
    // does not count against it.
    let candidates_start = Instant::now();
    let shapes: Vec<Tunable> = counted.iter().map(|(s, _)| *s).collect();
    // Times weigh by how often a pass launches each shape (the 12 blocks' GEMMs twelve times).
    let launches = |s: &Tunable| counted.iter().find(|(t, _)| t == s).map_or(1, |(_, n)| *n) as f64;
    let mut by_kernel: BTreeMap<TunedKernel, Vec<Tunable>> = BTreeMap::new();
    for s in &shapes {
        by_kernel.entry(s.kernel()).or_default().push(*s);
    }
    if by_kernel.is_empty() {
        bail!("{} at {}x{} launches no tunable kernel on this device", o.preset, o.height, o.width);
    }
    let shapes_file = tempfile_path(&path)?;
    crate::io::write_atomic(&shapes_file, serde_json::to_string(&shapes)?.as_bytes())?;

    // The candidates: every kernel's plan tiles first (so a budget cut keeps them), then the
    // others taking turns between the kernels (so a cut leaves no kernel untried).
    let mut firsts: Vec<(TunedKernel, Config)> = Vec::new();
    let mut rests: Vec<Vec<(TunedKernel, Config)>> = Vec::new();
    for (&kernel, ks) in &by_kernel {
        let mut list = candidates(kernel, gpu.subgroup_size, &gpu.tile_limits());
        let mut first: Vec<Config> = vec![plan_default_any(gpu, kernel, ks[0].key())];
        for s in ks {
            let d = plan_default(gpu, kernel, s.key());
            if !first.contains(&d) {
                first.push(d);
            }
        }
        list.retain(|c| !first.contains(c));
        firsts.extend(first.into_iter().map(|c| (kernel, c)));
        rests.push(list.into_iter().map(|c| (kernel, c)).collect());
    }
    let mut plan = firsts;
    for i in 0..rests.iter().map(Vec::len).max().unwrap_or(0) {
        plan.extend(rests.iter().filter_map(|r| r.get(i).copied()));
    }
    let pb = indicatif::ProgressBar::new(plan.len() as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template("tuning {bar:30} {pos}/{len} {msg} [{elapsed}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // Each timed candidate: its kernel, tile, times per shape and compile memory.
    let mut results: Vec<(TunedKernel, Config, Vec<ShapeTime>, CompileCost)> = Vec::new();
    let mut refused_now: Vec<Refusal> = Vec::new();
    let mut tried = 0;
    for (kernel, config) in &plan {
        let text = config.text();
        pb.set_message(format!("{} {text}", kernel.name()));
        let outcome = if let Some(r) = file.refused(*kernel, &text).filter(|_| !o.retry_refused) {
            Outcome::Skipped(format!("refused before on this driver: {} (--retry-refused tries it)", r.why))
        } else if candidates_start.elapsed().as_secs_f64() > o.budget_s {
            Outcome::Skipped(format!("over the budget of {:.0} s", o.budget_s))
        } else {
            tried += 1;
            let t = Instant::now();
            let out = try_candidate(o, *kernel, config, &shapes_file);
            if let Outcome::Timed(times, cost) = &out {
                let ms: f64 = times.iter().map(|t| t.ms * launches(&t.shape)).sum();
                let plan_ms: f64 = times.iter().map(|t| t.plan_ms * launches(&t.shape)).sum();
                let compile = cost.peak_mb.map_or(String::new(), |mb| format!(", compile +{mb} MB"));
                say(
                    &pb,
                    &format!(
                        "  {} {text}: {ms:.2} ms per pass, {:.3} of the plan's time beside it, {} shapes ({:.1} s{compile})",
                        kernel.name(),
                        ms / plan_ms.max(1e-9),
                        times.len(),
                        t.elapsed().as_secs_f64()
                    ),
                );
            }
            out
        };
        match outcome {
            Outcome::Timed(t, cost) => results.push((*kernel, *config, t, cost)),
            Outcome::Refused(why) => {
                say(&pb, &format!("  {} {text}: refused: {why}", kernel.name()));
                refused_now.push(Refusal { kernel: *kernel, config: text, why });
            }
            Outcome::Skipped(why) => say(&pb, &format!("  {} {text}: skipped, {why}", kernel.name())),
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let _ = std::fs::remove_file(&shapes_file);

    // Each candidate's time as a ratio to the plan's taken beside it, times the plan's median
    // over every child: a candidate measured while the machine was slow is not penalised.
    let mut plan_times: BTreeMap<Tunable, Vec<f64>> = BTreeMap::new();
    for (_, _, times, _) in &results {
        for t in times {
            plan_times.entry(t.shape).or_default().push(t.plan_ms);
        }
    }
    let plan_median = |s: &Tunable| -> f64 {
        let mut v = plan_times.get(s).cloned().unwrap_or_default();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    // The plan's own tile against itself is 1 by definition: what its child measured of the two
    // is noise (0.91-1.10 on lavapipe in the runs of 24 December; 1.23 in one run with Mesa's
    // shader cache off, which made an attention tile 8 % slower than the plan's look 14 %
    // faster).
    for (kernel, config, times, _) in results.iter_mut() {
        for t in times.iter_mut() {
            let ratio = match *config == plan_default(gpu, *kernel, t.shape.key()) {
                true => 1.0,
                false => t.ms / t.plan_ms.max(1e-9),
            };
            t.ms = ratio * plan_median(&t.shape);
        }
    }

    // Winners. For any shape (what shapes not tuned run): the fastest over all of the kernel's
    // shapes, unless the plan's is within the margin. Per shape key: the fastest over that key's
    // shapes, kept only where it beats what the any-shape choice would run there by more than
    // the margin. Each distinct tile is pipelines more to compile and hold (on lavapipe several
    // MB each), so a tile must earn its place; and a gain within the margin is mostly noise.
    // Only candidates that ran every shape of the kernel count.
    let mut key_shapes: BTreeMap<(TunedKernel, usize), Vec<Tunable>> = BTreeMap::new();
    for s in &shapes {
        key_shapes.entry((s.kernel(), s.key())).or_default().push(*s);
    }
    let total = |times: &[ShapeTime], key: Option<usize>| -> f64 {
        times.iter().filter(|t| key.is_none_or(|k| t.shape.key() == k)).map(|t| t.ms * launches(&t.shape)).sum()
    };
    // The pass's time in tuned kernels at the plan's tiles: a per-shape tile must save a stated
    // share of it.
    let pass_ms: f64 = by_kernel
        .keys()
        .filter_map(|&k| {
            let d = plan_default_any(gpu, k, by_kernel[&k][0].key());
            results.iter().find(|r| r.0 == k && r.1 == d).map(|r| total(&r.2, None))
        })
        .sum();
    let within = |a: f64, best: f64| a <= best * (1.0 + o.margin);
    // A tile whose compile took more than --max-extra-mb above the plan's tile's is left out:
    // on a CPU driver that memory is every pass's peak (SwiftShader, 24 December: vits 518 at
    // 650 MB with a 32-row GEMM and attention against 440 at the plan's, for 0-15 %).
    let compile_mb =
        |k: TunedKernel, c: &Config| results.iter().find(|r| r.0 == k && r.1 == *c).and_then(|r| r.3.peak_mb);
    let heavy = |kernel: TunedKernel, c: &Config, plan: &Config| -> Option<(u64, u64)> {
        let is_plan = by_kernel[&kernel].iter().any(|s| plan_default(gpu, kernel, s.key()) == *c);
        let (mb, plan_mb) = (compile_mb(kernel, c)?, compile_mb(kernel, plan)?);
        (!is_plan && c != plan && mb > plan_mb + o.max_extra_mb).then_some((mb, plan_mb))
    };
    let mut choices = Vec::new();
    for (&kernel, ks) in &by_kernel {
        let plan_any = plan_default_any(gpu, kernel, ks[0].key());
        for (_, c, _, _) in results.iter().filter(|r| r.0 == kernel) {
            if let Some((mb, plan_mb)) = heavy(kernel, c, &plan_any) {
                eprintln!(
                    "  {} {}: left out: its compile took +{mb} MB resident against the plan's {} at +{plan_mb} \
                     (more than --max-extra-mb {} above)",
                    kernel.name(),
                    c.text(),
                    plan_any.text(),
                    o.max_extra_mb
                );
            }
        }
        let runs: Vec<_> = results
            .iter()
            .filter(|r| r.0 == kernel && r.2.len() == ks.len() && heavy(kernel, &r.1, &plan_any).is_none())
            .collect();
        let ms_of = |c: &Config, key: Option<usize>| runs.iter().find(|r| r.1 == *c).map(|r| total(&r.2, key));
        let best_for = |key: Option<usize>| runs.iter().min_by(|a, b| total(&a.2, key).total_cmp(&total(&b.2, key)));
        let Some(best) = best_for(None) else { continue };
        let any = match ms_of(&plan_any, None) {
            Some(d) if within(d, total(&best.2, None)) => plan_any,
            _ => best.1,
        };
        choices.push(Choice {
            kernel,
            shape: None,
            config: any.text(),
            ms: ms_of(&any, None).unwrap_or(f64::NAN),
            default_config: plan_any.text(),
            default_ms: ms_of(&plan_any, None),
        });
        for key in key_shapes.keys().filter(|k| k.0 == kernel).map(|k| k.1) {
            let Some(best) = best_for(Some(key)) else { continue };
            let best_ms = total(&best.2, Some(key));
            let base = runs_at(gpu, kernel, any, key);
            if ms_of(&base, Some(key)).is_some_and(|b| within(b, best_ms) || b - best_ms < o.min_gain * pass_ms) {
                continue;
            }
            let default = plan_default(gpu, kernel, key);
            choices.push(Choice {
                kernel,
                shape: Some(key),
                config: best.1.text(),
                ms: best_ms,
                default_config: default.text(),
                default_ms: ms_of(&default, Some(key)),
            });
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    file.merge(choices.clone());
    for r in &refused_now {
        file.refused.retain(|o| !(o.kernel == r.kernel && o.config == r.config));
        file.refused.push(r.clone());
    }
    // A candidate that ran now is no longer refused.
    file.refused.retain(|r| !results.iter().any(|(k, c, _, _)| *k == r.kernel && c.text() == r.config));
    file.runs.push(TuneRun {
        what: format!(
            "{} {}x{}, {}",
            o.preset,
            o.height,
            o.width,
            if o.train { "inference and training" } else { "inference" }
        ),
        seconds,
        candidates_tried: tried,
    });
    file.write(&path)?;
    Ok(TuneReport { path, choices, shapes: key_shapes, refused: refused_now, seconds, tried })
}

/// A scratch file beside the tuning file, for the shapes the children read.
fn tempfile_path(path: &std::path::Path) -> Result<PathBuf> {
    let dir = path.parent().context("the tuning file has no folder")?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir.join(format!(".shapes-{}.json", std::process::id())))
}
