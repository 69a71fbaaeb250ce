//! The Depth Anything V2 network (DINOv2 encoder + DPT head), its configs and checkpoints.

pub mod config;
pub mod dpt;
pub mod host_tensor;
pub mod init;
pub mod load;
pub mod names;
pub mod params;
pub mod preprocess;
pub mod pretrained;
pub mod tensor_set;
pub mod vit;
pub mod weights;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{bail, Result};

use crate::autograd::{Graph, Var};
use crate::gpu::Gpu;
pub use config::{ModelConfig, OutputKind};
use dpt::DptHead;
use host_tensor::HostTensor;
use params::{ParamStore, Vb};
use tensor_set::TensorSet;
use vit::DinoVisionTransformer;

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

/// The encoder and the head, built from `vb`'s tensors.
/// With `infer_only` the encoder's GEMM weights are held as textures block by block.
fn modules(vb: &Vb, cfg: &ModelConfig, has_mask: bool, infer_only: bool) -> Result<(DinoVisionTransformer, DptHead)> {
    let pretrained = DinoVisionTransformer::new(&vb.pp("pretrained"), &cfg.encoder, has_mask, infer_only)?;
    let depth_head = DptHead::new(&vb.pp("depth_head").inferring(infer_only), &cfg.head, cfg.output)?;
    Ok((pretrained, depth_head))
}

impl DepthAnything {
    /// Builds the model from canonical tensors (see `names::expected_tensors`).
    pub fn from_tensors(gpu: &Gpu, cfg: &ModelConfig, tensors: &BTreeMap<String, HostTensor>) -> Result<DepthAnything> {
        cfg.validate()?;
        let store = ParamStore::default();
        let has_mask = tensors.contains_key("pretrained.mask_token");
        let (pretrained, depth_head) = modules(&Vb::new(gpu, tensors, &store), cfg, has_mask, false)?;
        Ok(DepthAnything { cfg: cfg.clone(), pretrained, depth_head, store })
    }

    /// Builds the model from canonical tensors as `from_tensors` does, taking each out of
    /// `tensors` as it is uploaded (reading it from its file, or drawing it, only then): the host
    /// never holds the weights whole beside the device's copy (vitl: 1.3 GB less at its peak). With `infer_only` each
    /// block's GEMM weights are then held as textures as soon as the block is built
    /// (`Block::hold_weights_as_textures`), and each of the head's convolution weights as soon as
    /// it is uploaded (`Vb::inferring`): a model that will only infer.
    pub fn from_tensors_taken(
        gpu: &Gpu,
        cfg: &ModelConfig,
        tensors: TensorSet,
        infer_only: bool,
    ) -> Result<DepthAnything> {
        cfg.validate()?;
        let store = ParamStore::default();
        let has_mask = tensors.contains("pretrained.mask_token");
        let tensors = std::cell::RefCell::new(tensors);
        let (pretrained, depth_head) = modules(&Vb::taking(gpu, &tensors, &store), cfg, has_mask, infer_only)?;
        Ok(DepthAnything { cfg: cfg.clone(), pretrained, depth_head, store })
    }

    /// A randomly initialised model (benchmarks, tests), deterministic in `seed`; with
    /// `infer_only` built as `from_tensors_taken` says, as `odgpu infer` builds a checkpoint.
    pub fn random_with(gpu: &Gpu, cfg: &ModelConfig, seed: u64, infer_only: bool) -> Result<DepthAnything> {
        let tensors = TensorSet::random(init::RandomTensors::new(cfg, seed, init::InitScope::All));
        DepthAnything::from_tensors_taken(gpu, cfg, tensors, infer_only)
    }

    /// A randomly initialised model that may be trained.
    pub fn random(gpu: &Gpu, cfg: &ModelConfig, seed: u64) -> Result<DepthAnything> {
        DepthAnything::random_with(gpu, cfg, seed, false)
    }

    /// image: normalised [B, 3, H, W], H and W multiples of the patch size.
    pub fn forward(&self, g: &Graph, image: &Var) -> Result<ModelOutput> {
        let taps = self.pretrained.forward_taps(g, image)?;
        let p = self.cfg.encoder.patch;
        let (ph, pw) = (image.shape()[2] / p, image.shape()[3] / p);
        let head = self.depth_head.forward(g, &taps, ph, pw, p)?;
        Ok(ModelOutput { depth: head.depth, taps, paths: head.paths })
    }

    /// The depth alone ([B, patch ph, patch pw, 1]), each map freed as soon as it has been read
    /// (`DptHead::forward_depth`): what inference runs, with a lower peak than `forward`'s,
    /// which keeps the taps and fusion outputs for parity checks. (The pools keep the freed
    /// buffers: destroying the encoder's free ones before the head, so that wgpu's allocator
    /// would place the head's maps in their memory, placed them in untouched memory instead,
    /// vits 518 at f32 on lavapipe 438 -> 488 MB.)
    pub fn predict(&self, g: &Graph, image: &Var) -> Result<Var> {
        let taps = self.pretrained.forward_taps(g, image)?;
        let p = self.cfg.encoder.patch;
        let (ph, pw) = (image.shape()[2] / p, image.shape()[3] / p);
        self.depth_head.forward_depth(g, taps, ph, pw, p)
    }

    /// Writes the weights in the original DAv2 names and PyTorch layout, with the config (and its
    /// f_mean) in the metadata, through a temporary file.
    pub fn save(&self, gpu: &Gpu, path: &Path, extra: &[(&str, String)]) -> Result<()> {
        crate::io::write_atomic(path, &self.checkpoint_bytes(gpu, extra)?)
    }

    /// The checkpoint `save` writes, as bytes.
    pub fn checkpoint_bytes(&self, gpu: &Gpu, extra: &[(&str, String)]) -> Result<Vec<u8>> {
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
        weights::safetensors_bytes(&tensors, meta)
    }

    pub fn parameter_count(&self) -> usize {
        self.store.params().iter().map(|p| p.value.numel()).sum()
    }
}
