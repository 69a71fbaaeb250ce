//! The Depth Anything V2 network (DINOv2 encoder + DPT head), its configs and checkpoints.

pub mod config;
pub mod dpt;
pub mod init;
pub mod load;
pub mod params;
pub mod preprocess;
pub mod pretrained;
pub mod vit;
pub mod weights;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{bail, Result};

use crate::autograd::{Graph, Var};
use crate::gpu::Gpu;
pub use config::{ModelConfig, OutputKind};
use dpt::DptHead;
use params::{ParamStore, Vb};
use vit::DinoVisionTransformer;
use weights::HostTensor;

/// Metadata key of the config JSON in checkpoints odgpu writes.
pub const CONFIG_METADATA_KEY: &str = "odgpu_config";

/// Everything one forward pass produced.
pub struct ModelOutput {
    /// [B, patch ph, patch pw, 1] at the network's resolution.
    pub depth: Var,
    /// The four encoder taps [B, ph*pw, D].
    pub taps: Vec<Var>,
    /// The fusion outputs path_4 .. path_1, channels-last.
    pub paths: Vec<Var>,
}

/// DepthAnythingV2: `pretrained` (the encoder) and `depth_head`.
pub struct DepthAnything {
    pub cfg: ModelConfig,
    pub pretrained: DinoVisionTransformer,
    pub depth_head: DptHead,
    pub store: ParamStore,
}

impl DepthAnything {
    /// Builds the model from canonical tensors (see `weights::expected_tensors`).
    pub fn from_tensors(gpu: &Gpu, cfg: &ModelConfig, tensors: &BTreeMap<String, HostTensor>) -> Result<DepthAnything> {
        cfg.validate()?;
        let store = ParamStore::default();
        let vb = Vb::new(gpu, tensors, &store);
        let has_mask = tensors.contains_key("pretrained.mask_token");
        let pretrained = DinoVisionTransformer::new(&vb.pp("pretrained"), &cfg.encoder, has_mask)?;
        let depth_head = DptHead::new(&vb.pp("depth_head"), &cfg.head, cfg.output)?;
        Ok(DepthAnything { cfg: cfg.clone(), pretrained, depth_head, store })
    }

    /// A randomly initialised model (benchmarks, tests), deterministic in `seed`.
    pub fn random(gpu: &Gpu, cfg: &ModelConfig, seed: u64) -> Result<DepthAnything> {
        let tensors = init::random_tensors(cfg, seed, init::InitScope::All);
        DepthAnything::from_tensors(gpu, cfg, &tensors)
    }

    /// image: normalised [B, 3, H, W], H and W multiples of the patch size.
    pub fn forward(&self, g: &Graph, image: &Var) -> Result<ModelOutput> {
        let taps = self.pretrained.forward_taps(g, image)?;
        let p = self.cfg.encoder.patch;
        let (ph, pw) = (image.shape()[2] / p, image.shape()[3] / p);
        let head = self.depth_head.forward(g, &taps, ph, pw, p)?;
        Ok(ModelOutput { depth: head.depth, taps, paths: head.paths })
    }

    /// Writes the weights in the original DAv2 names and PyTorch layout, with the config (and its
    /// f_mean) in the metadata, through a temporary file.
    pub fn save(&self, gpu: &Gpu, path: &Path, extra: &[(&str, String)]) -> Result<()> {
        if self.store.is_empty() {
            bail!("the model has no parameters to save");
        }
        let tensors = self.store.state_dict(gpu)?;
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "pt".to_string());
        meta.insert(CONFIG_METADATA_KEY.to_string(), self.cfg.to_json());
        for (k, v) in extra {
            meta.insert(k.to_string(), v.clone());
        }
        weights::write_safetensors(path, &tensors, meta)
    }

    pub fn parameter_count(&self) -> usize {
        self.store.params().iter().map(|p| p.value.numel()).sum()
    }
}
