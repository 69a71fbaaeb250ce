//! `odgpu synth`: the synthetic orchard and street data (KITTI layout, stereo pairs, exact depth,
//! LiDAR scans), and with it the training layers (sparse LiDAR depth, dense stereo depth).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use odgpu::gpu::Gpu;
use odgpu::synth::lidar::LidarFaults;

#[derive(Args)]
pub struct SynthArgs {
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Street-like sequences (dense depth kept: the KITTI role).
    #[arg(long, default_value_t = 2)]
    street: usize,
    /// Orchard sequences (sparse LiDAR depth only in training).
    #[arg(long, default_value_t = 2)]
    orchard: usize,
    /// Frames per sequence.
    #[arg(long, default_value_t = 16)]
    frames: usize,
    #[arg(long, default_value_t = 384)]
    width: usize,
    #[arg(long, default_value_t = 288)]
    height: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The LiDARs' faults: `real` (a rig calibrated in the field with 32-line units: 0.2 degrees
    /// and 2 cm of calibration error per axis and unit, range noise 1.5 cm + 0.05 % of the range,
    /// 5 % of returns lost near and up to 35 % at 80 m) or `none` (exact ranges at the nominal
    /// calibration, every return kept). The --lidar-* settings below change one of them.
    #[arg(long, default_value = "real", value_parser = ["real", "none"])]
    lidar_faults: String,
    /// Each unit's calibration rotation error per axis, standard deviation in degrees (0: off).
    #[arg(long)]
    lidar_calib_deg: Option<f64>,
    /// Each unit's calibration translation error per axis, standard deviation in metres (0: off).
    #[arg(long)]
    lidar_calib_m: Option<f64>,
    /// Range noise (standard deviation, m) at zero range (0 with --lidar-noise-per-m 0: off).
    #[arg(long)]
    lidar_noise_m: Option<f64>,
    /// Range noise growth per metre of range.
    #[arg(long)]
    lidar_noise_per_m: Option<f64>,
    /// The share of returns lost near the unit (0: off); it grows with range and on dark surfaces.
    #[arg(long)]
    lidar_dropout: Option<f64>,
    /// Only render: skip writing the training layers (sparse depth from the LiDARs, dense
    /// depth from stereo for the street sequences).
    #[arg(long)]
    no_prepare: bool,
}

/// Renders the data; the GPU is opened only to prepare the training layers (stereo).
pub fn run(open_gpu: impl FnOnce() -> Result<Gpu>, a: &SynthArgs) -> Result<()> {
    let SynthArgs { street, orchard, frames, width, height, seed, no_prepare, .. } = *a;
    let mut f = if a.lidar_faults == "none" { LidarFaults::NONE } else { LidarFaults::REAL };
    f.calib_deg = a.lidar_calib_deg.unwrap_or(f.calib_deg);
    f.calib_m = a.lidar_calib_m.unwrap_or(f.calib_m);
    f.noise_m = a.lidar_noise_m.unwrap_or(f.noise_m);
    f.noise_per_m = a.lidar_noise_per_m.unwrap_or(f.noise_per_m);
    f.dropout = a.lidar_dropout.unwrap_or(f.dropout);
    f.check()?;
    let cfg = odgpu::synth::SynthConfig {
        out: a.out.clone(),
        street_sequences: street,
        orchard_sequences: orchard,
        frames,
        width,
        height,
        seed,
        lidar_faults: f,
    };
    let bar = indicatif::ProgressBar::new(((street + orchard) * frames) as u64);
    let t = std::time::Instant::now();
    let info = odgpu::synth::generate(&cfg, &|done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    println!(
        "{} sequences x {} frames at {}x{} -> {} in {:.1} s",
        info.sequences.len(),
        frames,
        width,
        height,
        cfg.out.display(),
        t.elapsed().as_secs_f64()
    );
    for s in &info.sequences {
        println!("  {:<12} {:?}, focal {} px, baseline {:.3} m, {}", s.name, s.domain, s.focal, s.baseline, s.lighting);
    }
    println!("LiDAR faults: {} (each unit's calibration error is in synth.json)", f.describe());
    if !no_prepare {
        let gpu = open_gpu()?;
        let t = std::time::Instant::now();
        let bar = indicatif::ProgressBar::new(info.sequences.len() as u64);
        for s in &info.sequences {
            let dense = (s.domain == odgpu::synth::Domain::Street).then_some((&gpu, s.focal, s.baseline, 80.0));
            odgpu::data::prepare::prepare_sequence(&cfg.out.join(&s.name), s.frames, dense)?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        println!(
            "training layers: sparse LiDAR depth (3 units, occlusion-filtered) for every sequence, dense \
             stereo depth for the street ones, in {:.1} s",
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
