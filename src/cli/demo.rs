//! `odgpu demo`: the paper's ablation on the embedded synthetic data. The same data, model and
//! budget trained with `--loss silog` and with the consistency loss, both evaluated on the
//! sparse-only (orchard) and the dense (street) validation sets, the comparison written as the
//! paper's Table 1, and colour-mapped predictions of both.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use odgpu::eval::{table, Metrics};
use odgpu::gpu::Gpu;
use odgpu::infer::Predictor;
use odgpu::io::colormap::{write_color_png, Colormap};
use odgpu::io::write_atomic;
use odgpu::model::load::open;
use odgpu::model::preprocess::load_rgb;
use odgpu::train::LossKind;

use super::train::{default_data, run_config, synthetic_config};

#[derive(Args)]
pub struct DemoArgs {
    /// Output folder: data/, runs/silog, runs/consistency, table.md, predictions/.
    #[arg(long)]
    out: PathBuf,
    /// Epochs of each of the two runs.
    #[arg(long, default_value_t = 2)]
    epochs: usize,
    /// Frames per training sequence (2 street + 2 orchard sequences).
    #[arg(long, default_value_t = 16)]
    frames: usize,
    /// Frames per validation sequence (1 street + 1 orchard).
    #[arg(long, default_value_t = 8)]
    val_frames: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(gpu: &Gpu, a: &DemoArgs) -> Result<()> {
    let t = std::time::Instant::now();
    let (train, val) = default_data(gpu, &a.out, a.seed, a.frames, a.val_frames)?;
    let mut rows: Vec<(String, Metrics)> = Vec::new();
    let mut md = String::from("| validation set | loss | d1 | d2 | d3 | AbsRel | RMSE | RMSE_log | log10 |\n|---|---|---|---|---|---|---|---|---|\n");
    let mut finals = Vec::new();
    for (name, loss) in [("silog", LossKind::Silog), ("consistency", LossKind::Consistency)] {
        eprintln!("training with the {name} loss ...");
        let cfg = synthetic_config(train.clone(), val.clone(), loss, a.epochs, a.seed);
        let records = run_config(gpu, &cfg, &a.out.join("runs").join(name), false)?;
        finals.push((name, records.last().cloned().expect("at least one record")));
    }
    for set in finals[0].1.sets.keys() {
        let kind = if set.contains("street") { "dense" } else { "sparse" };
        for (name, r) in &finals {
            let m = r.sets[set];
            rows.push((format!("{set} ({kind}) {name}"), m));
            md.push_str(&format!(
                "| {set} ({kind} depth) | {name} | {:.4} | {:.4} | {:.4} | {:.4} | {:.3} | {:.4} | {:.4} |\n",
                m.d1, m.d2, m.d3, m.abs_rel, m.rmse, m.rmse_log, m.log10
            ));
        }
    }
    print!("{}", table(&rows));
    write_atomic(&a.out.join("table.md"), md.as_bytes())?;
    // The first validation frame of each sequence, coloured, by both models.
    let preds = a.out.join("predictions");
    std::fs::create_dir_all(&preds)?;
    for (name, _) in &finals {
        let ck = open(&a.out.join("runs").join(name).join("checkpoint.safetensors"), &Default::default())?;
        let p = Predictor::new(gpu, ck.build(gpu)?, 224)?;
        for spec in &val {
            let seq = spec.path.file_name().unwrap().to_string_lossy().to_string();
            let first = spec
                .load(&mut Vec::new())?
                .samples
                .into_iter()
                .next()
                .with_context(|| format!("{}: no validation frame", spec.path.display()))?;
            let img_path = first.image;
            let img = load_rgb(&img_path)?;
            let d = p.predict(&img, Some(first.focal))?;
            write_color_png(
                &preds.join(format!("{seq}_{name}.png")),
                &d.depth.data,
                img.width,
                img.height,
                Colormap::Turbo,
            )?;
            std::fs::copy(&img_path, preds.join(format!("{seq}_rgb.png")))?;
        }
    }
    println!(
        "demo in {:.0} s: {} (table), {} (colour-mapped predictions)",
        t.elapsed().as_secs_f64(),
        a.out.join("table.md").display(),
        preds.display()
    );
    Ok(())
}
