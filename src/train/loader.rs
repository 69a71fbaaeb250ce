//! Batches for training, prepared in background threads so the GPU is not kept waiting: samples
//! of several datasets mixed in a seeded shuffle, augmented, labels mapped into the mean canonical
//! camera (D_mc = f_mean / f x D), images normalised as the network takes them. A sample that
//! cannot be read is reported with its path and skipped.

use std::collections::BTreeMap;
use std::sync::mpsc;

use anyhow::{Context, Result};

use crate::data::augment::Augment;
use crate::data::dataset::{Dataset, Sample, Supervision};
use crate::io::depth_files::{read_png16, DepthMap};
use crate::io::image::load_rgb;
use crate::model::preprocess::normalise_chw;
use crate::rng::Rng;

/// One batch, host side, in the layouts the graph takes.
pub struct Batch {
    pub size: usize,
    pub height: usize,
    pub width: usize,
    /// [B, 3, H, W], ImageNet-normalised.
    pub images: Vec<f32>,
    /// [B, H, W, 1] in the mean canonical camera, 0 = no label.
    pub sparse: Vec<f32>,
    /// [B, H, W, 1], zeros for samples of sparse-only datasets.
    pub dense: Vec<f32>,
    pub has_dense: Vec<bool>,
    /// Each sample's (augmented) focal length.
    pub focal: Vec<f64>,
    /// Samples that could not be read, with the reason.
    pub skipped: Vec<String>,
}

/// The epoch's order: every (dataset, sample) once, shuffled with the seed and epoch.
pub fn epoch_order(datasets: &[Dataset], seed: u64, epoch: u64) -> Vec<(usize, usize)> {
    let mut order: Vec<(usize, usize)> =
        datasets.iter().enumerate().flat_map(|(d, ds)| (0..ds.samples.len()).map(move |s| (d, s))).collect();
    let mut rng = Rng::new(seed ^ epoch.wrapping_mul(0x9e37_79b9));
    for i in (1..order.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
}

fn load_sample(s: &Sample, sup: Supervision) -> Result<(crate::io::image::RgbImage, DepthMap, Option<DepthMap>)> {
    let img = load_rgb(&s.image)?;
    let sparse = read_png16(&s.sparse)?;
    let dense = match (&s.dense, sup) {
        (Some(p), Supervision::Dense) => Some(read_png16(p)?),
        _ => None,
    };
    for d in std::iter::once(&sparse).chain(dense.as_ref()) {
        if (d.width, d.height) != (img.width, img.height) {
            anyhow::bail!(
                "{}: depth is {}x{} but the image is {}x{}",
                s.image.display(),
                d.width,
                d.height,
                img.width,
                img.height
            );
        }
    }
    Ok((img, sparse, dense))
}

/// Builds the batch of `items` (dataset, sample) with per-sample seeds derived from `seed`.
pub fn make_batch(datasets: &[Dataset], items: &[(usize, usize)], aug: &Augment, f_mean: f64, seed: u64) -> Batch {
    let (h, w) = aug.crop;
    let mut b = Batch {
        size: 0,
        height: h,
        width: w,
        images: Vec::new(),
        sparse: Vec::new(),
        dense: Vec::new(),
        has_dense: Vec::new(),
        focal: Vec::new(),
        skipped: Vec::new(),
    };
    for &(d, s) in items {
        let ds = &datasets[d];
        let sample = &ds.samples[s];
        let (img, sparse, dense) =
            match load_sample(sample, ds.supervision).with_context(|| format!("sample {}", sample.image.display())) {
                Ok(x) => x,
                Err(e) => {
                    b.skipped.push(format!("{e:#}"));
                    continue;
                }
            };
        let mut rng = Rng::new(seed ^ ((d as u64) << 40) ^ s as u64);
        let a = match aug.apply(&mut rng, &img, &sparse, dense.as_ref(), sample.focal) {
            Ok(a) => a,
            Err(e) => {
                b.skipped.push(format!("sample {}: {e:#}", sample.image.display()));
                continue;
            }
        };
        let to_canonical = (f_mean / a.focal) as f32;
        let plane = h * w;
        b.images.extend(normalise_chw(&a.image.data, plane));
        b.sparse.extend(a.sparse.data.iter().map(|v| v * to_canonical));
        match &a.dense {
            Some(dd) => b.dense.extend(dd.data.iter().map(|v| v * to_canonical)),
            None => b.dense.extend(std::iter::repeat_n(0.0, plane)),
        }
        b.has_dense.push(a.dense.is_some());
        b.focal.push(a.focal);
        b.size += 1;
    }
    b
}

/// How batches are made, the same for every epoch of a run.
#[derive(Clone, Copy, Debug)]
pub struct LoaderConfig {
    pub aug: Augment,
    pub f_mean: f64,
    pub batch: usize,
    pub seed: u64,
    /// Worker threads reading and augmenting samples.
    pub threads: usize,
}

/// The number of micro-batches of `batch` samples in one epoch of `datasets` (the last may be
/// smaller).
pub fn micro_batches_per_epoch(datasets: &[Dataset], batch: usize) -> usize {
    datasets.iter().map(|d| d.samples.len()).sum::<usize>().div_ceil(batch.max(1))
}

/// The micro-batches `which` (indices into the epoch's, in increasing order) of one epoch, with
/// their indices. A resumed run skips what it trained and a rank of several builds only its own
/// share: each micro-batch's samples and augmentation follow from its index alone, so they are
/// the batches one process would make. Built by `threads` workers ahead of the consumer (at most
/// two per worker in flight) and handed out in order.
pub fn epoch_batches(
    datasets: std::sync::Arc<Vec<Dataset>>,
    lc: &LoaderConfig,
    epoch: u64,
    which: Vec<usize>,
) -> impl Iterator<Item = (usize, Batch)> {
    let LoaderConfig { aug, f_mean, batch, seed, threads } = *lc;
    let order = epoch_order(&datasets, seed, epoch);
    let chunks: Vec<Vec<(usize, usize)>> = order.chunks(batch.max(1)).map(|c| c.to_vec()).collect();
    let which: Vec<usize> = which.into_iter().filter(|&k| k < chunks.len()).collect();
    let n = which.len();
    let threads = threads.clamp(1, n.max(1));
    let (tx, rx) = mpsc::sync_channel::<(usize, Batch)>(2 * threads);
    let (chunks, which) = (std::sync::Arc::new(chunks), std::sync::Arc::new(which));
    for t in 0..threads {
        let (tx, datasets, chunks, which) = (tx.clone(), datasets.clone(), chunks.clone(), which.clone());
        std::thread::spawn(move || {
            for j in (t..which.len()).step_by(threads) {
                let k = which[j];
                let b = make_batch(&datasets, &chunks[k], &aug, f_mean, seed ^ (epoch << 20) ^ k as u64);
                if tx.send((j, b)).is_err() {
                    return;
                }
            }
        });
    }
    drop(tx);
    let mut pending: BTreeMap<usize, Batch> = BTreeMap::new();
    let mut next = 0;
    std::iter::from_fn(move || {
        while next < n {
            if let Some(b) = pending.remove(&next) {
                next += 1;
                return Some((which[next - 1], b));
            }
            match rx.recv() {
                Ok((j, b)) => {
                    pending.insert(j, b);
                }
                Err(_) => return None,
            }
        }
        None
    })
}
