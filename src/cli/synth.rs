//! `odgpu synth`: the synthetic orchard and street data (KITTI layout, stereo pairs, exact depth,
//! LiDAR scans), and with it the training layers (sparse LiDAR depth, dense stereo depth).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use odgpu::gpu::Gpu;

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
    /// Only render: skip writing the training layers (sparse depth from the LiDARs, dense
    /// depth from stereo for the street sequences).
    #[arg(long)]
    no_prepare: bool,
}

/// Renders the data; the GPU is opened only to prepare the training layers (stereo).
pub fn run(open_gpu: impl FnOnce() -> Result<Gpu>, a: &SynthArgs) -> Result<()> {
    let SynthArgs { street, orchard, frames, width, height, seed, no_prepare, .. } = *a;
    let cfg = odgpu::synth::SynthConfig {
        out: a.out.clone(),
        street_sequences: street,
        orchard_sequences: orchard,
        frames,
        width,
        height,
        seed,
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
