//! `odgpu stereo`: dense disparity or depth from a rectified pair, or a whole KITTI raw drive.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;

use odgpu::dist::Comm;
use odgpu::gpu::Gpu;
use odgpu::io::calib::KeyValues;
use odgpu::io::depth_files::{read_depth_map, write_depth_map, write_png16, DepthFormat};
use odgpu::io::image::load_rgb;
use odgpu::stereo::{disparity_to_depth, grey, score, sgm, SgmParams};

#[derive(Args)]
pub struct StereoArgs {
    /// Left (reference) image of a rectified pair.
    #[arg(long, required_unless_present = "drive")]
    left: Option<PathBuf>,
    #[arg(long, required_unless_present = "drive")]
    right: Option<PathBuf>,
    /// A KITTI raw drive folder (image_02/data, image_03/data): every frame to dense depth PNGs
    /// in --output, with --calib-dir.
    #[arg(long, conflicts_with_all = ["left", "right"], requires = "calib_dir")]
    drive: Option<PathBuf>,
    /// KITTI calibration folder for --drive (calib_cam_to_cam.txt).
    #[arg(long)]
    calib_dir: Option<PathBuf>,
    /// Output: .npy (float32), .png (uint16 x 256, KITTI) or .pfm; disparity in pixels, or depth in
    /// metres when a calibration is given. A folder with --drive.
    #[arg(long)]
    output: PathBuf,
    /// Disparities searched: 0 .. max-disp - 1.
    #[arg(long, default_value_t = 64)]
    max_disp: usize,
    /// A KITTI calib_cam_to_cam.txt: focal length and baseline of cameras 2 and 3 (depth output).
    #[arg(long, conflicts_with_all = ["focal", "baseline"])]
    calib: Option<PathBuf>,
    /// Focal length in pixels (depth output, with --baseline).
    #[arg(long, requires = "baseline")]
    focal: Option<f64>,
    /// Baseline in metres.
    #[arg(long, requires = "focal")]
    baseline: Option<f64>,
    /// Principal-point offset between the cameras (Middlebury's doffs): depth = f B / (d + doffs).
    #[arg(long, default_value_t = 0.0)]
    doffs: f64,
    #[arg(long, default_value_t = 8)]
    paths: usize,
    #[arg(long, default_value_t = 10)]
    p1: u32,
    #[arg(long, default_value_t = 120)]
    p2: u32,
    /// Uniqueness ratio in percent (0 = off).
    #[arg(long, default_value_t = 5)]
    uniqueness: u32,
    #[arg(long)]
    no_lr_check: bool,
    #[arg(long)]
    no_median: bool,
    /// Ground-truth disparity (.pfm as Middlebury ships it, .npy, or a KITTI .png); prints
    /// bad-1, bad-2, EPE and density (non-finite or 0 truth = unknown).
    #[arg(long)]
    truth: Option<PathBuf>,
}

fn params(a: &StereoArgs) -> SgmParams {
    SgmParams {
        max_disp: a.max_disp,
        p1: a.p1,
        p2: a.p2,
        paths: a.paths,
        uniqueness: a.uniqueness,
        subpixel: true,
        lr_check: !a.no_lr_check,
        median: !a.no_median,
    }
}

fn load_grey(path: &Path) -> Result<(Vec<f32>, usize, usize)> {
    let img = load_rgb(path)?;
    Ok((grey(&img), img.width, img.height))
}

/// (focal, baseline) from a KITTI calib_cam_to_cam.txt.
pub fn run(gpu: &Gpu, comm: &Comm, a: &StereoArgs) -> Result<()> {
    let p = params(a);
    if let Some(drive) = &a.drive {
        return run_drive(gpu, comm, a, drive, &p);
    }
    if comm.is_distributed() {
        return Err(odgpu::dist::every_rank(format!(
            "one stereo pair does not split over {} ranks; run it as one process (or give --drive)",
            comm.size()
        )));
    }
    let (left, right) = (a.left.as_ref().unwrap(), a.right.as_ref().unwrap());
    let format = DepthFormat::from_path(&a.output)?;
    let (gl, w, h) = load_grey(left)?;
    let (gr, wr, hr) = load_grey(right)?;
    if (w, h) != (wr, hr) {
        bail!("{} is {w}x{h} but {} is {wr}x{hr}: a rectified pair has one size", left.display(), right.display());
    }
    let cal = match (&a.calib, a.focal, a.baseline) {
        (Some(c), _, _) => Some(KeyValues::read(c)?.focal_baseline()?),
        (None, Some(f), Some(b)) => Some((f, b)),
        _ => None,
    };
    if let Some((f, b)) = cal {
        if !(f > 0.0 && b > 0.0) {
            bail!("focal {f} and baseline {b} must be positive");
        }
    }
    let t = Instant::now();
    let disp = sgm(gpu, &gl, &gr, w, h, &p)?;
    let secs = t.elapsed().as_secs_f64();
    let valid = disp.data.iter().filter(|v| **v > 0.0).count();
    let out = match cal {
        Some((f, b)) => disparity_to_depth(&disp, f, b, a.doffs),
        None => disp.clone(),
    };
    write_depth_map(&a.output, &out, format)?;
    let what = if cal.is_some() { "depth (m)" } else { "disparity (px)" };
    println!(
        "{} ({w}x{h}, {} disparities, {} paths): {what}, {:.1} % of pixels valid, {secs:.2} s",
        a.output.display(),
        p.max_disp,
        p.paths,
        100.0 * valid as f64 / (w * h) as f64
    );
    if let Some(tp) = &a.truth {
        let truth = read_depth_map(tp).with_context(|| format!("--truth {}", tp.display()))?;
        if (truth.width, truth.height) != (w, h) {
            bail!("{}: {}x{} truth for a {w}x{h} pair", tp.display(), truth.width, truth.height);
        }
        let s = score(&disp, &truth.data);
        println!(
            "against {}: bad-1 {:.2} %, bad-2 {:.2} % (missing counted as errors), EPE {:.3} px, density {:.1} %",
            tp.display(),
            s.bad1,
            s.bad2,
            s.epe,
            s.density
        );
    }
    Ok(())
}

/// Every frame of a drive; under a job of several ranks each takes every size-th frame and rank 0
/// prints the totals.
fn run_drive(gpu: &Gpu, comm: &Comm, a: &StereoArgs, drive: &Path, p: &SgmParams) -> Result<()> {
    let calib_dir = a.calib_dir.as_ref().context("--drive needs --calib-dir")?;
    // Only calib_cam_to_cam.txt is needed (focal length and baseline).
    let (focal, baseline) = KeyValues::read(&calib_dir.join("calib_cam_to_cam.txt"))?.focal_baseline()?;
    let (d2, d3) = (drive.join("image_02/data"), drive.join("image_03/data"));
    for d in [&d2, &d3] {
        if !d.is_dir() {
            bail!("{}: missing; a KITTI raw drive has image_02/data and image_03/data", d.display());
        }
    }
    let mut frames: Vec<PathBuf> = std::fs::read_dir(&d2)
        .with_context(|| format!("cannot list {}", d2.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    frames.sort();
    if frames.is_empty() {
        bail!("{}: no .png frames", d2.display());
    }
    std::fs::create_dir_all(&a.output).with_context(|| format!("cannot create {}", a.output.display()))?;
    let in_drive = frames.len();
    let frames = comm.shard(frames);
    let bar = indicatif::ProgressBar::new(frames.len() as u64);
    let t = Instant::now();
    for f in &frames {
        let name = f.file_name().unwrap();
        let right = d3.join(name);
        if !right.is_file() {
            bail!("{}: missing; every left frame needs its right frame", right.display());
        }
        let (gl, w, h) = load_grey(f)?;
        let (gr, wr, hr) = load_grey(&right)?;
        if (w, h) != (wr, hr) {
            bail!("{} is {w}x{h} but {} is {wr}x{hr}", f.display(), right.display());
        }
        let disp = sgm(gpu, &gl, &gr, w, h, p)?;
        let depth = disparity_to_depth(&disp, focal, baseline, 0.0);
        write_png16(&a.output.join(name), &depth)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut secs = [t.elapsed().as_secs_f64()];
    comm.max_f64(&mut secs);
    if comm.is_root() {
        println!("{in_drive} frames -> {} (depth PNGs, m x 256) in {:.1} s", a.output.display(), secs[0]);
    }
    Ok(())
}
