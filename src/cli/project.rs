//! `odgpu project`: LiDAR scans to sparse depth maps, KITTI raw or a multi-LiDAR rig.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::DMat4;

use odgpu::dist::Comm;
use odgpu::io::calib::{KittiCalib, Rig};
use odgpu::io::depth_files::{write_depth_map, DepthFormat};
use odgpu::lidar::occlusion::OcclusionFilter;
use odgpu::lidar::project::{project, Cloud, ProjectOptions, ProjectStats};
use odgpu::lidar::velodyne::read_bin;

#[derive(Args)]
pub struct ProjectArgs {
    /// KITTI raw calibration folder (calib_cam_to_cam.txt, calib_velo_to_cam.txt).
    #[arg(long, conflicts_with = "rig")]
    calib_dir: Option<PathBuf>,
    /// Camera of the KITTI rig (2 = left colour, 3 = right colour).
    #[arg(long, default_value_t = 2)]
    cam: usize,
    /// A rig file (one camera, several LiDARs with their extrinsics); --velo is then a folder
    /// with one subfolder of scans per LiDAR, named as in the rig.
    #[arg(long)]
    rig: Option<PathBuf>,
    /// A Velodyne .bin scan or a folder of them (KITTI), or the rig's scan folder.
    #[arg(long)]
    velo: PathBuf,
    /// Output file (.png uint16 KITTI depth, .npy or .pfm) or folder.
    #[arg(long)]
    output: PathBuf,
    /// Output format in folder mode: png, npy or pfm.
    #[arg(long, default_value = "png")]
    format: String,
    /// Keep points at least this far from their LiDAR (metres).
    #[arg(long, default_value_t = 0.0)]
    min_range: f64,
    /// Keep points at most this far from their LiDAR (metres).
    #[arg(long)]
    max_range: Option<f64>,
    /// Remove points the camera cannot see (hidden behind nearer surfaces; see docs/data.md).
    #[arg(long)]
    occlusion_filter: bool,
    /// Neighbourhood half-width of the occlusion filter, pixels.
    #[arg(long, default_value_t = 4)]
    occlusion_radius: usize,
    /// Relative depth step the occlusion filter counts as nearer.
    #[arg(long, default_value_t = 0.1)]
    occlusion_margin: f64,
}

fn bins_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "bin"))
        .collect();
    v.sort();
    Ok(v)
}

/// One frame: its scans (one per sensor) with their projections.
struct Frame {
    name: String,
    scans: Vec<(PathBuf, DMat4, bool)>,
}

pub fn run(comm: &Comm, args: &ProjectArgs) -> Result<()> {
    let opts = ProjectOptions { min_range: args.min_range, max_range: args.max_range.unwrap_or(f64::INFINITY) };
    if opts.min_range < 0.0 || opts.max_range <= opts.min_range {
        bail!("--min-range {} / --max-range {:?}: need 0 <= min < max", args.min_range, args.max_range);
    }
    let filter = args
        .occlusion_filter
        .then_some(OcclusionFilter { radius: args.occlusion_radius, margin: args.occlusion_margin });
    let (width, height, frames) = match (&args.calib_dir, &args.rig) {
        (Some(dir), None) => {
            let c = KittiCalib::read(dir, args.cam)?;
            let proj = c.velo_to_image();
            let files = if args.velo.is_dir() {
                let f = bins_in(&args.velo)?;
                if f.is_empty() {
                    bail!("{}: no .bin scans in the folder", args.velo.display());
                }
                f
            } else if args.velo.is_file() {
                vec![args.velo.clone()]
            } else {
                bail!("--velo {}: no such file or folder", args.velo.display());
            };
            let frames =
                files.into_iter().map(|f| Frame { name: stem(&f), scans: vec![(f, proj, true)] }).collect::<Vec<_>>();
            (c.cam.width, c.cam.height, frames)
        }
        (None, Some(rig_path)) => {
            let rig = Rig::read(rig_path)?;
            if !args.velo.is_dir() {
                bail!(
                    "--velo {}: with --rig, a folder with one subfolder per LiDAR ({})",
                    args.velo.display(),
                    names(&rig)
                );
            }
            let mut per_lidar = Vec::new();
            for (name, t) in &rig.lidars {
                let dir = args.velo.join(name);
                if !dir.is_dir() {
                    bail!("{}: no scans for LiDAR {name} of the rig {}", dir.display(), rig_path.display());
                }
                per_lidar.push((dir, rig.cam.p_rect * *t));
            }
            let first = bins_in(&per_lidar[0].0)?;
            if first.is_empty() {
                bail!("{}: no .bin scans", per_lidar[0].0.display());
            }
            let mut frames = Vec::new();
            for f in first {
                let name = stem(&f);
                let mut scans = Vec::new();
                for (dir, proj) in &per_lidar {
                    let p = dir.join(format!("{name}.bin"));
                    if !p.is_file() {
                        bail!("{}: missing; every LiDAR needs a scan of frame {name}", p.display());
                    }
                    scans.push((p, *proj, false));
                }
                frames.push(Frame { name, scans });
            }
            (rig.cam.width, rig.cam.height, frames)
        }
        _ => bail!("give the calibration: --calib-dir (KITTI raw) or --rig (several LiDARs)"),
    };
    let single = frames.len() == 1 && args.output.extension().is_some();
    if single && comm.is_distributed() {
        return Err(odgpu::dist::every_rank(format!(
            "one scan does not split over {} ranks; run it as one process",
            comm.size()
        )));
    }
    let format = if single {
        DepthFormat::from_path(&args.output)?
    } else {
        if args.output.exists() && !args.output.is_dir() {
            bail!("{} exists and is not a folder ({} frames go into a folder)", args.output.display(), frames.len());
        }
        std::fs::create_dir_all(&args.output).with_context(|| format!("cannot create {}", args.output.display()))?;
        DepthFormat::from_name(&args.format).with_context(|| format!("--format {}", args.format))?
    };
    // Under a job of several ranks each projects every size-th frame; rank 0 prints the totals.
    let in_folder = frames.len();
    let frames = comm.shard(frames);
    let bar = indicatif::ProgressBar::new(frames.len() as u64);
    let mut total = ProjectStats::default();
    let mut removed = 0;
    for fr in &frames {
        let clouds_data: Vec<(Vec<[f32; 4]>, DMat4, bool)> =
            fr.scans.iter().map(|(p, m, front)| Ok((read_bin(p)?, *m, *front))).collect::<Result<_>>()?;
        let clouds: Vec<Cloud> = clouds_data
            .iter()
            .map(|(pts, proj, front)| Cloud { points: pts, proj: *proj, front_only: *front })
            .collect();
        let (mut depth, stats) = project(&clouds, width, height, &opts);
        if let Some(f) = &filter {
            removed += f.apply(&mut depth);
        }
        let out =
            if single { args.output.clone() } else { args.output.join(format!("{}.{}", fr.name, format.extension())) };
        write_depth_map(&out, &depth, format)?;
        total += stats;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut sums =
        [total.points, total.behind, total.out_of_range, total.outside_image, total.hidden_in_pixel, removed]
            .map(|v| v as f64);
    comm.sum_f64(&mut sums);
    let [points, behind, out_of_range, outside_image, hidden_in_pixel, removed] = sums.map(|v| v as usize);
    let total = ProjectStats { points, behind, out_of_range, outside_image, hidden_in_pixel, ..total };
    if !comm.is_root() {
        return Ok(());
    }
    println!(
        "{} frames -> {}: {} points, {} behind, {} out of range, {} outside the image, {} lost the per-pixel \
         z-buffer{}",
        in_folder,
        args.output.display(),
        total.points,
        total.behind,
        total.out_of_range,
        total.outside_image,
        total.hidden_in_pixel,
        if filter.is_some() { format!(", {removed} removed as occluded") } else { String::new() }
    );
    Ok(())
}

fn stem(p: &Path) -> String {
    p.file_stem().unwrap_or_default().to_string_lossy().to_string()
}

fn names(rig: &Rig) -> String {
    rig.lidars.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(", ")
}
