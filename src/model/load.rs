//! Opening a model from disk: a HuggingFace folder, a `.safetensors` file in original or HF names,
//! an odgpu checkpoint (config in its metadata) or a DINOv2 backbone alone (fresh head).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::config::{ModelConfig, OutputKind};
use super::init::{random_tensors, InitScope};
use super::tensor_set::TensorSet;
use super::weights::{canonicalise, index_safetensors, layout_names, Layout, StateDict};
use super::{DepthAnything, CONFIG_METADATA_KEY};
use crate::gpu::Gpu;

/// What the user may say about a checkpoint that does not say it itself.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// A preset name (vits, vitb, vitl) instead of inferring the sizes from the shapes.
    pub preset: Option<String>,
    /// Metric output with this maximum depth (overrides the file's).
    pub max_depth: Option<f32>,
    /// Relative output (ReLU) instead of metric.
    pub relative: bool,
    /// The mean canonical camera's focal length (overrides the file's).
    pub f_mean: Option<f64>,
    /// Seed of the fresh head of a backbone-only checkpoint.
    pub head_seed: u64,
}

/// The metadata key of the training crop (HxW) in checkpoints odgpu trains.
pub const TRAIN_CROP_KEY: &str = "train_crop";

/// A checkpoint read, renamed and checked, ready to build.
pub struct Checkpoint {
    pub cfg: ModelConfig,
    /// In canonical names; a file's values are read only as the model takes each tensor.
    pub tensors: TensorSet,
    pub layout: Layout,
    pub file: PathBuf,
    /// Where the config came from (for the log).
    pub config_source: String,
    /// The head was freshly initialised (a backbone-only file).
    pub fresh_head: bool,
    /// The safetensors header's metadata (odgpu writes its run position there).
    pub metadata: HashMap<String, String>,
}

impl Checkpoint {
    /// The model to train (it keeps the checkpoint's tensors on the host).
    pub fn build(&self, gpu: &Gpu) -> Result<DepthAnything> {
        DepthAnything::from_tensors(gpu, &self.cfg, &self.tensors.to_host()?)
    }
    /// The model for inference only (`infer`, `eval`, Python's `Model`): each of the checkpoint's
    /// tensors read from the file only as it is uploaded and the encoder's GEMM weights held as
    /// textures block by block (`DepthAnything::from_tensors_taken`), so no weight is held twice
    /// and the host never holds more than a tensor of the file. It cannot be trained.
    pub fn into_inference_model(self, gpu: &Gpu) -> Result<DepthAnything> {
        DepthAnything::from_tensors_taken(gpu, &self.cfg, self.tensors, true)
    }
    /// The short side of the crop odgpu trained this checkpoint on (its `train_crop` metadata),
    /// the network input it does best at: a ViT's features change with its token grid, and a
    /// model whose encoder saw one resolution (tiny-synth) scores clearly worse at another.
    /// `infer` and `eval --model` take it as their default input size.
    pub fn trained_input_size(&self) -> Option<usize> {
        let (h, w) = self.metadata.get(TRAIN_CROP_KEY)?.split_once('x')?;
        Some(h.parse::<usize>().ok()?.min(w.parse().ok()?))
    }

    /// The network input to run this checkpoint at: `given`, else the trained one, else
    /// Depth Anything V2's 518; with where it came from, for the terminal.
    pub fn input_size(&self, given: Option<usize>) -> (usize, &'static str) {
        match (given, self.trained_input_size()) {
            (Some(s), _) => (s, "--input-size"),
            (None, Some(s)) => (s, "the short side of the crop it was trained on"),
            (None, None) => (518, "Depth Anything V2's default"),
        }
    }

    /// One line for the terminal.
    pub fn describe(&self) -> String {
        let out = match self.cfg.output {
            OutputKind::Metric { max_depth } => format!("metric, max depth {max_depth} m"),
            OutputKind::Relative => "relative (not metres)".into(),
        };
        let e = &self.cfg.encoder;
        let head = if self.fresh_head { ", freshly initialised head" } else { "" };
        format!(
            "{}: {} ({} blocks x {}, taps {:?}), {out}{head}; config from {}",
            self.file.display(),
            self.layout.describe(),
            e.depth,
            e.embed_dim,
            e.taps,
            self.config_source
        )
    }
}

/// Opens `path` (a folder with config.json + model.safetensors, or a .safetensors file).
pub fn open(path: &Path, opts: &LoadOptions) -> Result<Checkpoint> {
    let (file, hf_config) = if path.is_dir() {
        let st = path.join("model.safetensors");
        let cj = path.join("config.json");
        if !st.is_file() {
            bail!(
                "{}: a model folder needs model.safetensors (and config.json); it has no model.safetensors",
                path.display()
            );
        }
        (st, cj.is_file().then_some(cj))
    } else if path.is_file() {
        match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() {
            Some("safetensors") => {
                let cj = path.with_file_name("config.json");
                let beside = path.file_name().is_some_and(|n| n == "model.safetensors") && cj.is_file();
                (path.to_path_buf(), beside.then_some(cj))
            }
            Some("pth" | "pt" | "bin" | "ckpt") => bail!(
                "{}: PyTorch pickle files are not read (they can run code); convert it once with \
                 `python tools/convert_pth.py {} OUT_DIR` (writes model.safetensors + config.json)",
                path.display(),
                path.display()
            ),
            _ => bail!(
                "{}: not a model: expected a .safetensors file or a folder with config.json + model.safetensors",
                path.display()
            ),
        }
    } else {
        bail!("{}: no such model file or folder", path.display());
    };
    let (tensors, metadata) = index_safetensors(&file)?;
    from_tensor_set(tensors, metadata, &file, hf_config.as_deref(), opts)
}

/// A checkpoint from tensors already read (`file` names them; `hf_config` is a config.json
/// beside them).
pub fn from_state_dict(sd: StateDict, file: &Path, hf_config: Option<&Path>, opts: &LoadOptions) -> Result<Checkpoint> {
    from_tensor_set(TensorSet::from_host(sd.tensors), sd.metadata, file, hf_config, opts)
}

/// A checkpoint from a file's tensors, read or not, and its metadata: named, sized and checked
/// from the names and shapes alone.
fn from_tensor_set(
    set: TensorSet,
    metadata: HashMap<String, String>,
    file: &Path,
    hf_config: Option<&Path>,
    opts: &LoadOptions,
) -> Result<Checkpoint> {
    let file = file.to_path_buf();
    let names = set.names().collect();
    let layout = Layout::detect(&names, &file)?;
    let (mut cfg, config_source) = resolve_config(&set, &metadata, layout, hf_config, &file, opts)?;
    if let Some(f) = opts.f_mean {
        cfg.f_mean = Some(f);
    }
    if opts.relative {
        cfg.output = OutputKind::Relative;
    } else if let Some(m) = opts.max_depth {
        cfg.output = OutputKind::Metric { max_depth: m };
    }
    cfg.validate().with_context(|| format!("{}", file.display()))?;
    let mut tensors = canonicalise(set, layout, &cfg, &file)?;
    let fresh_head = !layout.has_head();
    if fresh_head {
        tensors.extend(random_tensors(&cfg, opts.head_seed, InitScope::Head));
    }
    Ok(Checkpoint { cfg, tensors, layout, file, config_source, fresh_head, metadata })
}

fn resolve_config(
    set: &TensorSet,
    metadata: &HashMap<String, String>,
    layout: Layout,
    hf_config: Option<&Path>,
    file: &Path,
    opts: &LoadOptions,
) -> Result<(ModelConfig, String)> {
    let default_output = || OutputKind::Metric { max_depth: opts.max_depth.unwrap_or(80.0) };
    if let Some(p) = &opts.preset {
        return Ok((ModelConfig::preset(p, default_output())?, format!("--preset {p}")));
    }
    if let Some(json) = metadata.get(CONFIG_METADATA_KEY) {
        let c = ModelConfig::from_json(json)
            .with_context(|| format!("{}: metadata {CONFIG_METADATA_KEY}", file.display()))?;
        return Ok((c, "the file's metadata".into()));
    }
    if let Some(cj) = hf_config {
        let text = std::fs::read_to_string(cj).with_context(|| format!("cannot read {}", cj.display()))?;
        let c = ModelConfig::from_hf_json(&text).with_context(|| format!("{}", cj.display()))?;
        return Ok((c, cj.display().to_string()));
    }
    let c = infer_from_shapes(set, layout, file, default_output())?;
    Ok((c, "the tensor shapes (head width 64 assumed)".into()))
}

/// Sizes from the tensors themselves: width from the position embedding, blocks by counting,
/// heads from the DINOv2 head width of 64, taps from the preset of that width.
fn infer_from_shapes(set: &TensorSet, layout: Layout, file: &Path, output: OutputKind) -> Result<ModelConfig> {
    let shape = |canonical: &str| -> Option<Vec<usize>> {
        let names = layout_names(canonical, layout)?;
        Some(set.shape(names.first()?)?.to_vec())
    };
    let need = |canonical: &str| -> Result<Vec<usize>> {
        let n = layout_names(canonical, layout).and_then(|v| v.first().cloned()).unwrap_or_default();
        shape(canonical)
            .with_context(|| format!("{}: no tensor {n}, so the model size cannot be inferred", file.display()))
    };
    let pos = need("pretrained.pos_embed")?;
    let patch = need("pretrained.patch_embed.proj.weight")?;
    let fc1 = need("pretrained.blocks.0.mlp.fc1.weight")?;
    if pos.len() != 3 || patch.len() != 4 || fc1.len() != 2 {
        bail!("{}: unexpected embedding shapes {:?} {:?}", file.display(), pos, patch);
    }
    let d = pos[2];
    let grid = ((pos[1] - 1) as f64).sqrt().round() as usize;
    if grid * grid + 1 != pos[1] {
        bail!("{}: the position embedding has {} rows, not a square grid plus cls", file.display(), pos[1]);
    }
    let depth = (0..).take_while(|i| shape(&format!("pretrained.blocks.{i}.norm1.weight")).is_some()).count();
    let preset = ModelConfig::preset_for_width(d).map(|p| ModelConfig::preset(p, output)).transpose()?;
    let mut cfg = match preset {
        Some(p) if p.encoder.depth == depth => p,
        _ => {
            // An unreleased size: taps evenly spread, the head of the nearest convention.
            let mut c = ModelConfig::preset("vits", output)?;
            for (k, t) in c.encoder.taps.iter_mut().enumerate() {
                *t = ((k + 1) * depth / 4).max(1) - 1;
            }
            c
        }
    };
    cfg.encoder.embed_dim = d;
    cfg.encoder.depth = depth;
    cfg.encoder.heads = (d / 64).max(1);
    cfg.encoder.mlp_hidden = fc1[0];
    cfg.encoder.patch = patch[2];
    cfg.encoder.pos_grid = grid;
    if layout.has_head() {
        let mut oc = [0; 4];
        for (i, c) in oc.iter_mut().enumerate() {
            *c = need(&format!("depth_head.projects.{i}.weight"))?[0];
        }
        cfg.head.out_channels = oc;
        cfg.head.features = need("depth_head.scratch.layer1_rn.weight")?[0];
        cfg.head.head_hidden = need("depth_head.scratch.output_conv2.0.weight")?[0];
    }
    Ok(cfg)
}
