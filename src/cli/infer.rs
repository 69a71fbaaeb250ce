//! `odgpu infer`: depth for one image or a folder of images.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;

use odgpu::dist::Comm;
use odgpu::gpu::Gpu;
use odgpu::infer::{prepare_input, Prediction, Predictor, Prepared};
use odgpu::io::depth_files::{ply_bytes, write_npy, write_pfm, write_png16, DepthFormat, Intrinsics};
use odgpu::io::image::{load_rgb_oriented, Orientation, RgbImage};
use odgpu::io::write_atomic;
use odgpu::model::load::LoadOptions;
use odgpu::plot::colormap::{parse_range, write_preview, Colormap, Preview, Values};

#[derive(Args)]
pub struct InferArgs {
    /// Model: a folder with config.json + model.safetensors (HuggingFace), or a .safetensors file
    /// (original DAv2 names, an odgpu checkpoint, or a DINOv2 backbone alone).
    #[arg(long)]
    model: PathBuf,
    /// An image (PNG or JPEG; grey, RGB, RGBA, 8 or 16 bit) or a folder of them.
    #[arg(long)]
    input: PathBuf,
    /// Output file (.npy, .png, .pfm or .ply by extension) or, for a folder input, a folder.
    #[arg(long)]
    output: PathBuf,
    /// The camera's focal length in pixels at the input image's resolution: depth is rescaled
    /// from the model's mean canonical camera by focal / f_mean. Needed for .ply.
    #[arg(long)]
    focal: Option<f64>,
    /// Principal point for .ply, pixels (default: the image centre).
    #[arg(long)]
    cx: Option<f64>,
    #[arg(long)]
    cy: Option<f64>,
    /// Also write a colour-mapped preview PNG here (a folder for a folder input).
    #[arg(long)]
    color: Option<PathBuf>,
    #[arg(long, default_value = "turbo")]
    colormap: Colormap,
    /// The depth range of the --color preview, NEAR:FAR in metres (MIN:MAX values for a
    /// relative model); default: the 2nd and 98th percentiles of each image, so two previews'
    /// colours compare only with a --range.
    #[arg(long)]
    range: Option<String>,
    /// Draw the --color preview beside the input image.
    #[arg(long, requires = "color")]
    side_by_side: bool,
    /// Leave the colour bar (with its ticks in metres) off the --color preview.
    #[arg(long, requires = "color")]
    no_colour_bar: bool,
    /// Output format for a folder input: npy, png, pfm or ply.
    #[arg(long, default_value = "png")]
    format: String,
    /// Lower bound of the network input's sides (multiple of 14; default: for a checkpoint odgpu
    /// trained, the short side of its training crop, else 518 as Depth Anything V2).
    #[arg(long)]
    input_size: Option<usize>,
    /// Model size when the file cannot say (vits, vitb, vitl).
    #[arg(long)]
    preset: Option<String>,
    /// Metric output with this maximum depth in metres (overrides the model's).
    #[arg(long)]
    max_depth: Option<f32>,
    /// The model is a relative (ReLU) one: the output is not in metres.
    #[arg(long)]
    relative: bool,
    /// Mean focal length of the model's canonical camera (overrides the model's).
    #[arg(long)]
    f_mean: Option<f64>,
    /// For a folder: images per forward pass. Consecutive images of one size share a pass, which
    /// keeps a GPU busier; on a CPU device 1 is as fast.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    batch: u32,
    /// Storage of the weights and the operands the GEMMs, convolutions and attention read: f32,
    /// or f16 (16-bit textures, arithmetic still in f32; half their memory, on any adapter).
    #[arg(long, default_value = "f32", value_parser = super::parse_precision)]
    pub precision: odgpu::gpu::Precision,
    /// Read the images' pixels as stored, not turned by their EXIF orientation (by default a
    /// portrait phone photo is turned upright first, as OpenCV's imread does, so the depth map
    /// lies as the photo is shown).
    #[arg(long)]
    ignore_orientation: bool,
}

impl InferArgs {
    fn orientation(&self) -> Orientation {
        if self.ignore_orientation {
            Orientation::AsStored
        } else {
            Orientation::AsShown
        }
    }
}

fn is_image(p: &Path) -> bool {
    matches!(
        p.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

struct Writer<'a> {
    args: &'a InferArgs,
    values: Values,
    range: Option<(f64, f64)>,
}

impl Writer<'_> {
    /// The --color preview of one prediction.
    fn preview(&self, pred: &Prediction, img: &RgbImage, path: &Path) -> Result<()> {
        let p = Preview {
            map: self.args.colormap,
            values: self.values,
            range: self.range,
            beside: self.args.side_by_side.then_some(img),
            colour_bar: !self.args.no_colour_bar,
        };
        write_preview(path, &pred.depth.data, img.width, img.height, &p)
    }

    fn write(&self, pred: &Prediction, img: &RgbImage, out: &Path, format: DepthFormat) -> Result<Option<String>> {
        let d = &pred.depth;
        let note = match format {
            DepthFormat::Npy => {
                write_npy(out, d)?;
                None
            }
            DepthFormat::Pfm => {
                write_pfm(out, d)?;
                None
            }
            DepthFormat::Png16 => {
                let clamped = write_png16(out, d)?;
                (clamped > 0).then(|| format!("{clamped} pixels beyond 255.99 m were clamped in the 16-bit PNG"))
            }
            DepthFormat::Ply => {
                let f = self.args.focal.context("a .ply point cloud needs --focal")?;
                let k = Intrinsics {
                    fx: f,
                    fy: f,
                    cx: self.args.cx.unwrap_or(d.width as f64 / 2.0),
                    cy: self.args.cy.unwrap_or(d.height as f64 / 2.0),
                };
                write_atomic(out, &ply_bytes(d, &k, &img.data))?;
                None
            }
        };
        Ok(note)
    }
}

pub fn run(gpu: &Gpu, comm: &Comm, args: &InferArgs) -> Result<()> {
    let folder = args.input.is_dir();
    if !folder && !args.input.is_file() {
        bail!("--input {}: no such image or folder", args.input.display());
    }
    if !folder && comm.is_distributed() {
        return Err(odgpu::dist::every_rank(format!(
            "--input {}: one image does not split over {} ranks; run it as one process",
            args.input.display(),
            comm.size()
        )));
    }
    let format = if folder {
        DepthFormat::from_name(&args.format).with_context(|| format!("--format {}", args.format))?
    } else {
        if args.output.is_dir() {
            bail!(
                "--output {} is a folder; for one image give a file (.npy, .png, .pfm or .ply)",
                args.output.display()
            );
        }
        DepthFormat::from_path(&args.output)?
    };
    if format == DepthFormat::Ply && args.focal.is_none() {
        bail!("a .ply point cloud needs the camera's --focal (pixels)");
    }
    if let Some(c) = &args.color {
        if !folder && !c.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
            bail!("--color {}: the preview is a PNG; give a .png file", c.display());
        }
    }
    let opts = LoadOptions {
        preset: args.preset.clone(),
        max_depth: args.max_depth,
        relative: args.relative,
        f_mean: args.f_mean,
        head_seed: 0,
    };
    let t0 = Instant::now();
    let (predictor, opened) = Predictor::open(gpu, &args.model, &opts, args.input_size)?;
    let root = comm.is_root();
    if root {
        eprintln!("model {}", opened.description);
    }
    if opened.fresh_head && root {
        eprintln!("warning: the head is freshly initialised (a backbone-only checkpoint): the depth is meaningless until trained");
    }
    if root {
        eprintln!("network input lower bound {} ({})", predictor.input_size, opened.input_size_from);
    }
    if root {
        eprintln!("loaded in {:.2} s", t0.elapsed().as_secs_f64());
        // The driver compiles each kernel at its first dispatch, so the first pass is slower;
        // on llvmpipe (vits, no shader cache yet) it is silent for 17-28 s without this line.
        let how_long = if gpu.report.device_type == "Cpu" {
            " (on this CPU device up to a minute the first time; Mesa caches them for later runs)"
        } else {
            ""
        };
        eprintln!("the first forward pass also compiles the kernels{how_long}");
    }
    let unit = if predictor.is_metric() { "m" } else { "(relative, not metres)" };
    let values = if predictor.is_metric() { Values::Metres } else { Values::Relative };
    let shown = args.range.as_deref().map(parse_range).transpose()?;
    if let (Some((near, _)), Values::Metres) = (shown, values) {
        if near <= 0.0 {
            bail!("--range: the near depth must be above 0 m (the preview maps inverse depth)");
        }
    }
    let writer = Writer { args, values, range: shown };
    if !folder {
        let img = load_rgb_oriented(&args.input, args.orientation())?;
        let t = Instant::now();
        let pred = predictor.predict(&img, args.focal)?;
        let secs = t.elapsed().as_secs_f64();
        let note = writer.write(&pred, &img, &args.output, format)?;
        if let Some(c) = &args.color {
            writer.preview(&pred, &img, c)?;
        }
        let (lo, hi) = range(&pred.depth.data);
        println!(
            "{} ({}x{}, network {}x{}): depth {lo:.3} .. {hi:.3} {unit}, {secs:.2} s",
            args.output.display(),
            img.width,
            img.height,
            pred.net_size.1,
            pred.net_size.0
        );
        println!("{}", pred.scaling.describe());
        if let Some(n) = note {
            println!("note: {n}");
        }
        return Ok(());
    }
    run_folder(&predictor, comm, args, &writer, format)
}

/// A folder, as a pipeline: a thread decodes and prepares the next images while the GPU runs
/// the current batch on this thread, and another writes the finished depth maps and previews,
/// so per image the folder costs about what the network does. Under a job of several ranks each
/// takes every size-th image of the sorted folder, and rank 0 prints the job's totals.
fn run_folder(
    predictor: &Predictor,
    comm: &Comm,
    args: &InferArgs,
    writer: &Writer,
    format: DepthFormat,
) -> Result<()> {
    let mut images: Vec<PathBuf> = std::fs::read_dir(&args.input)
        .with_context(|| format!("cannot list {}", args.input.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_image(p))
        .collect();
    images.sort();
    if images.is_empty() {
        bail!("{}: no .png, .jpg or .jpeg images in the folder", args.input.display());
    }
    let in_folder = images.len();
    let images = comm.shard(images);
    for dir in std::iter::once(&args.output).chain(args.color.as_ref()) {
        if dir.exists() && !dir.is_dir() {
            bail!("{} exists and is not a folder (a folder input writes into a folder)", dir.display());
        }
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let bar = indicatif::ProgressBar::new(images.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}")
            .expect("template"),
    );
    let batch = args.batch as usize;
    let (input_size, patch) = (predictor.input_size, predictor.model.cfg.encoder.patch);
    let t0 = Instant::now();
    let failed = std::sync::Mutex::new(Vec::<PathBuf>::new());
    // (Comm stays on this thread: the writer thread reports failures too.)
    let prefix = comm.prefix();
    let fail = |path: &Path, e: &anyhow::Error| {
        bar.suspend(|| eprintln!("{prefix}skipped {}: {e:#}", path.display()));
        failed.lock().expect("failed list").push(path.to_path_buf());
        bar.inc(1);
    };
    let mut last_scaling = None;
    let mut passes = 0usize;
    std::thread::scope(|scope| {
        // Decoded images wait here for the GPU, finished ones for the writer: two batches each.
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<(usize, Result<(RgbImage, Prepared)>)>(2 * batch);
        let (done_tx, done_rx) = std::sync::mpsc::sync_channel::<(usize, RgbImage, Prediction)>(2 * batch);
        let images = &images;
        let orientation = args.orientation();
        scope.spawn(move || {
            for (i, path) in images.iter().enumerate() {
                let item = load_rgb_oriented(path, orientation).map(|img| {
                    let prepared = prepare_input(&img, input_size, patch);
                    (img, prepared)
                });
                if ready_tx.send((i, item)).is_err() {
                    break;
                }
            }
        });
        scope.spawn(|| {
            for (i, img, pred) in done_rx {
                let path = &images[i];
                let stem = path.file_stem().unwrap_or_default().to_string_lossy().to_string();
                let out = args.output.join(format!("{stem}.{}", format.extension()));
                let written = writer.write(&pred, &img, &out, format).and_then(|_| match &args.color {
                    Some(c) => writer.preview(&pred, &img, &c.join(format!("{stem}.png"))),
                    None => Ok(()),
                });
                match written {
                    Ok(()) => {
                        bar.inc(1);
                        bar.set_message(format!("{:.2} s/image", t0.elapsed().as_secs_f64() / bar.position() as f64));
                    }
                    Err(e) => fail(path, &e),
                }
            }
        });
        // The GPU, on this thread (the device is not shared between threads).
        let mut pending: Vec<(usize, RgbImage, Prepared)> = Vec::with_capacity(batch);
        let mut run = |pending: &mut Vec<(usize, RgbImage, Prepared)>| {
            if pending.is_empty() {
                return;
            }
            passes += 1;
            let items: Vec<(&RgbImage, &Prepared)> = pending.iter().map(|(_, img, p)| (img, p)).collect();
            match predictor.predict_batch(&items, args.focal) {
                Ok(preds) => {
                    for ((i, img, _), pred) in pending.drain(..).zip(preds) {
                        last_scaling = Some(pred.scaling);
                        // The writer only stops early if it panicked; the scope reports that.
                        let _ = done_tx.send((i, img, pred));
                    }
                }
                Err(e) => {
                    for (i, _, _) in pending.drain(..) {
                        fail(&images[i], &e);
                    }
                }
            }
        };
        for (i, item) in ready_rx {
            match item {
                Err(e) => fail(&images[i], &e),
                Ok((img, prepared)) => {
                    let same = |(_, a, p): &(usize, RgbImage, Prepared)| {
                        (a.height, a.width, p.h, p.w) == (img.height, img.width, prepared.h, prepared.w)
                    };
                    if pending.first().is_some_and(|first| !same(first)) {
                        run(&mut pending);
                    }
                    pending.push((i, img, prepared));
                    if pending.len() == batch {
                        run(&mut pending);
                    }
                }
            }
        }
        run(&mut pending);
        drop(done_tx);
    });
    bar.finish_and_clear();
    let failed = failed.into_inner().expect("failed list");
    // The job's totals: images done and failed and forward passes summed, the slowest rank's time.
    let mut counts = [(images.len() - failed.len()) as f64, failed.len() as f64, passes as f64];
    comm.sum_f64(&mut counts);
    let mut secs = [t0.elapsed().as_secs_f64()];
    comm.max_f64(&mut secs);
    let ([ok, failed, passes], secs) = (counts.map(|c| c as usize), secs[0]);
    let failures = || odgpu::dist::every_rank(format!("{failed} of {in_folder} images failed (listed above)"));
    if !comm.is_root() {
        return if failed > 0 { Err(failures()) } else { Ok(()) };
    }
    let ranks = if comm.is_distributed() { format!(" over {} ranks", comm.size()) } else { String::new() };
    println!(
        "{ok} of {in_folder} images -> {} in {secs:.1} s ({:.2} s/image, {:.2} images/s{ranks}; {passes} forward passes)",
        args.output.display(),
        secs / in_folder as f64,
        in_folder as f64 / secs
    );
    if let Some(s) = last_scaling {
        println!("{}", s.describe());
    }
    if failed > 0 {
        return Err(failures());
    }
    Ok(())
}

fn range(d: &[f32]) -> (f32, f32) {
    d.iter().filter(|v| v.is_finite()).fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)))
}
