//! Scoring a model's depth on a labelled dataset: one sample's image read, cut to a window with
//! its labels, predicted once and scored against each label. The one way behind training's
//! validation (a centre crop of the training size), `odgpu eval --model` and the demo's tables
//! (the whole frame). The model is a closure here, so this stands below the network and the
//! callers bring theirs.

use anyhow::{bail, Result};

use crate::data::dataset::Sample;
use crate::eval::{evaluate, Crop, Metrics};
use crate::io::depth_files::DepthMap;
use crate::io::image::{load_rgb, RgbImage};

/// How a sample is scored.
#[derive(Clone, Copy, Debug)]
pub struct Scoring {
    /// Label pixels outside min..max metres are not scored (the model's max depth for max).
    pub min_depth: f64,
    pub max_depth: f64,
    /// The evaluation crop of the benchmarks (Garg, Eigen), inside the window.
    pub crop: Crop,
    /// The window each image and its labels are cut to before the prediction: its centre, at
    /// most (height, width), the sides floored to whole `patch`es (training's validation runs the
    /// network on its crop size). None: the whole image.
    pub window: Option<(usize, usize)>,
    pub patch: usize,
}

impl Scoring {
    /// The whole image, between 1 mm and `max_depth`, no crop.
    pub fn whole(max_depth: f64) -> Scoring {
        Scoring { min_depth: 1e-3, max_depth, crop: Crop::None, window: None, patch: 1 }
    }
}

/// A label of one sample: where it came from (for errors) and its depth at the image's size.
pub struct Label<'a> {
    pub name: &'a str,
    pub depth: &'a DepthMap,
}

/// `sample`'s metrics against each of `labels`: its image read and cut to the window with the
/// labels, `predict` run once on the cut image with the sample's focal length (depth in metres
/// in the camera's space, at the cut image's size), and that scored against each label; None
/// for a label with no valid pixel in the window. An error where a label's size is not the
/// image's, or the prediction's not the cut image's.
pub fn score_sample(
    sample: &Sample,
    labels: &[Label],
    scoring: &Scoring,
    predict: impl FnOnce(&RgbImage, f64) -> Result<DepthMap>,
) -> Result<Vec<Option<Metrics>>> {
    let img = load_rgb(&sample.image)?;
    for l in labels {
        if (l.depth.width, l.depth.height) != (img.width, img.height) {
            bail!(
                "{} is {}x{} but its image {} is {}x{}",
                l.name,
                l.depth.width,
                l.depth.height,
                sample.image.display(),
                img.width,
                img.height
            );
        }
    }
    let (y0, x0, h, w) = match scoring.window {
        None => (0, 0, img.height, img.width),
        Some((wh, ww)) => {
            let p = scoring.patch.max(1);
            let (h, w) = (wh.min(img.height / p * p), ww.min(img.width / p * p));
            if h == 0 || w == 0 {
                bail!("{}: {}x{} is smaller than one patch of {p}", sample.image.display(), img.width, img.height);
            }
            ((img.height - h) / 2, (img.width - w) / 2, h, w)
        }
    };
    let cut = |data: &[f32]| -> Vec<f32> {
        (y0..y0 + h).flat_map(|y| data[y * img.width + x0..y * img.width + x0 + w].iter().copied()).collect()
    };
    let window = ((h, w) != (img.height, img.width)).then(|| {
        let mut rgb = Vec::with_capacity(3 * h * w);
        for y in y0..y0 + h {
            rgb.extend_from_slice(&img.data[(y * img.width + x0) * 3..(y * img.width + x0 + w) * 3]);
        }
        RgbImage { width: w, height: h, data: rgb }
    });
    let depth = predict(window.as_ref().unwrap_or(&img), sample.focal)?;
    if (depth.width, depth.height) != (w, h) {
        bail!("{}: the prediction is {}x{}, its input {w}x{h}", sample.image.display(), depth.width, depth.height);
    }
    Ok(labels
        .iter()
        .map(|l| {
            let label = DepthMap { width: w, height: h, data: cut(&l.depth.data) };
            evaluate(&depth, &label, scoring.min_depth, scoring.max_depth, scoring.crop)
        })
        .collect())
}
