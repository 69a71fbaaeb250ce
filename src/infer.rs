//! Single-image depth: preprocessing, the network, resizing back, the mean canonical camera.

use std::path::Path;

use anyhow::{bail, Result};

use crate::autograd::Graph;
use crate::gpu::Gpu;
use crate::io::depth_files::DepthMap;
use crate::io::image::RgbImage;
use crate::kernels::resample;
use crate::model::load::LoadOptions;
use crate::model::preprocess::image_to_tensor;
use crate::model::{DepthAnything, OutputKind};

/// How the camera focal length was used.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FocalScaling {
    /// depth x F_net / f_mean (the paper's D_rc = f_gt / f_mean x D_mc), where F_net is the
    /// focal length `focal` (at the image's size) scaled to the network input's size: the
    /// camera the network saw, as training maps labels with the focal length of the resized
    /// image it trains on.
    Rescaled { focal: f64, net_focal: f64, f_mean: f64 },
    /// The model carries no f_mean: the output is as the network gave it.
    ModelHasNoFMean,
    /// No --focal given: the output is in the model's canonical camera.
    NoFocalGiven,
}

impl FocalScaling {
    pub fn describe(&self) -> String {
        match self {
            FocalScaling::Rescaled { focal, net_focal, f_mean } => format!(
                "depth rescaled by the network input's focal length {net_focal:.2} (focal {focal} at the \
                 image's size) / f_mean {f_mean} = {:.4}",
                net_focal / f_mean
            ),
            FocalScaling::ModelHasNoFMean => "no focal rescaling: the model carries no mean focal length".into(),
            FocalScaling::NoFocalGiven => {
                "no focal rescaling: no --focal given, depth is in the model's canonical camera".into()
            }
        }
    }
}

pub struct Prediction {
    /// At the input image's resolution.
    pub depth: DepthMap,
    /// The network's input size (H, W).
    pub net_size: (usize, usize),
    pub scaling: FocalScaling,
}

pub struct Predictor<'g> {
    pub gpu: &'g Gpu,
    pub model: DepthAnything,
    /// The lower bound of the network input's sides (518 in DAv2).
    pub input_size: usize,
}

/// What opening a checkpoint for inference found, for the caller to tell its user.
pub struct Opened {
    /// One line: the file, the encoder, the output and where the config came from.
    pub description: String,
    /// The head was freshly initialised (a backbone-only checkpoint): the depth is meaningless
    /// until it is trained.
    pub fresh_head: bool,
    /// Why the input size is what it is (`--input-size`, the crop it was trained on, DAv2's 518).
    pub input_size_from: &'static str,
}

impl<'g> Predictor<'g> {
    /// Opens the checkpoint at `path` for inference at `input_size` (None: the short side of the
    /// crop it was trained on, else 518): every way odgpu predicts from a file (`infer`, `eval
    /// --model`, the demo, Python's `Model`) comes in here. Each tensor is read from the file
    /// only as it is uploaded, so the host never holds the model twice (vits: 99 MB, vitl 1.3 GB).
    pub fn open(
        gpu: &'g Gpu,
        path: &Path,
        opts: &LoadOptions,
        input_size: Option<usize>,
    ) -> Result<(Predictor<'g>, Opened)> {
        let ck = crate::model::load::open(path, opts)?;
        let description = ck.describe();
        let fresh_head = ck.fresh_head;
        let (size, input_size_from) = ck.input_size(input_size);
        let predictor = Predictor::new(gpu, ck.into_inference_model(gpu)?, size)?;
        Ok((predictor, Opened { description, fresh_head, input_size_from }))
    }

    pub fn new(gpu: &'g Gpu, model: DepthAnything, input_size: usize) -> Result<Predictor<'g>> {
        let p = model.cfg.encoder.patch;
        if input_size < p || !input_size.is_multiple_of(p) {
            bail!("--input-size {input_size} must be a positive multiple of the patch size {p}");
        }
        // A predictor only infers: the encoder's GEMM weights and the head's convolution
        // weights need not be held twice.
        model.pretrained.hold_weights_as_textures(gpu)?;
        model.depth_head.hold_weights_as_textures(gpu)?;
        Ok(Predictor { gpu, model, input_size })
    }

    pub fn is_metric(&self) -> bool {
        matches!(self.model.cfg.output, OutputKind::Metric { .. })
    }

    /// The depth a metric model's output stops at (None for a relative one).
    pub fn max_depth(&self) -> Option<f64> {
        match self.model.cfg.output {
            OutputKind::Metric { max_depth } => Some(max_depth as f64),
            OutputKind::Relative => None,
        }
    }

    /// Depth for one image. `focal` is the camera's focal length in pixels at the image's resolution.
    pub fn predict(&self, img: &RgbImage, focal: Option<f64>) -> Result<Prediction> {
        let prepared = prepare_input(img, self.input_size, self.model.cfg.encoder.patch);
        let mut preds = self.predict_batch(&[(img, &prepared)], focal)?;
        Ok(preds.remove(0))
    }

    /// Depth for several images in one forward pass (a batch on the GPU). Every image must have
    /// the same size (so the same network input size); `prepare_input` made their inputs, on
    /// any thread.
    pub fn predict_batch(&self, items: &[(&RgbImage, &Prepared)], focal: Option<f64>) -> Result<Vec<Prediction>> {
        if let Some(f) = focal {
            if !(f > 0.0 && f.is_finite()) {
                bail!("--focal {f} must be a positive focal length in pixels");
            }
        }
        let Some(&(first, first_in)) = items.first() else { return Ok(Vec::new()) };
        let (height, width, h, w) = (first.height, first.width, first_in.h, first_in.w);
        if let Some((img, _)) = items.iter().find(|(i, p)| (i.height, i.width, p.h, p.w) != (height, width, h, w)) {
            bail!("a batch holds images of one size: {}x{} and {}x{}", width, height, img.width, img.height);
        }
        let n = items.len();
        let mut input = Vec::with_capacity(n * 3 * h * w);
        for (_, p) in items {
            input.extend_from_slice(&p.input);
        }
        let x = self.gpu.upload(&[n, 3, h, w], &input)?;
        let g = Graph::no_grad(self.gpu);
        let net = self.model.predict(&g, &g.constant(x))?.value;
        let back = resample::resize_bilinear_forward(self.gpu, &net, height, width, true)?;
        let all = self.gpu.to_vec(&back)?;
        let scaling = match (focal, self.model.cfg.f_mean) {
            (Some(focal), Some(f_mean)) => {
                // The horizontal scale of the resize to the network, as augmentation scales the
                // focal length in training.
                let net_focal = focal * w as f64 / width as f64;
                FocalScaling::Rescaled { focal, net_focal, f_mean }
            }
            (Some(_), None) => FocalScaling::ModelHasNoFMean,
            (None, _) => FocalScaling::NoFocalGiven,
        };
        let factor = match scaling {
            FocalScaling::Rescaled { net_focal, f_mean, .. } => Some((net_focal / f_mean) as f32),
            _ => None,
        };
        let per = height * width;
        Ok((0..n)
            .map(|i| {
                let mut data = all[i * per..(i + 1) * per].to_vec();
                if let Some(s) = factor {
                    data.iter_mut().for_each(|v| *v *= s);
                }
                Prediction { depth: DepthMap { width, height, data }, net_size: (h, w), scaling }
            })
            .collect())
    }
}

/// One image's network input: resized (bicubic, sides multiples of the patch, the short side at
/// least `input_size`) and normalised, CHW.
pub struct Prepared {
    pub input: Vec<f32>,
    pub h: usize,
    pub w: usize,
}

/// The CPU half of a prediction, for any thread: folder inference prepares the next images
/// while the GPU runs.
pub fn prepare_input(img: &RgbImage, input_size: usize, patch: usize) -> Prepared {
    let (input, h, w) = image_to_tensor(img, input_size, patch);
    Prepared { input, h, w }
}
