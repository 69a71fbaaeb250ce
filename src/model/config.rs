//! Model sizes: the DINOv2 encoder, the DPT head and the output type, from a preset, a
//! HuggingFace `config.json`, odgpu's own checkpoint metadata, or the shapes of a checkpoint.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// The DINOv2 ViT encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderConfig {
    /// Token width D.
    pub embed_dim: usize,
    pub depth: usize,
    pub heads: usize,
    /// MLP hidden width (4 D in every released checkpoint).
    pub mlp_hidden: usize,
    pub patch: usize,
    /// Side of the square grid the position embedding was trained on (37 for 518 / 14).
    pub pos_grid: usize,
    pub layer_norm_eps: f32,
    /// The four tapped blocks, 0-based.
    pub taps: [usize; 4],
}

/// The DPT decoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadConfig {
    /// Fusion width F.
    pub features: usize,
    /// Channels of the four reassembled feature maps.
    pub out_channels: [usize; 4],
    /// Width of the last hidden convolution (32 in DAv2).
    pub head_hidden: usize,
}

/// What the last activation means.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum OutputKind {
    /// sigmoid x max_depth, in metres.
    Metric { max_depth: f32 },
    /// ReLU: relative inverse depth (the non-metric DAv2 models).
    Relative,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub encoder: EncoderConfig,
    pub head: HeadConfig,
    pub output: OutputKind,
    /// Focal length (pixels) of the mean canonical camera the model predicts in, when known.
    #[serde(default)]
    pub f_mean: Option<f64>,
}

/// The preset names, for help texts and errors (`tiny` is not a released size: a small random
/// model for tests and for training on a CPU without weights).
pub const PRESETS: [&str; 4] = ["vits", "vitb", "vitl", "tiny"];

impl ModelConfig {
    /// A released size (`vits`, `vitb`, `vitl`) with a metric output of `max_depth`.
    pub fn preset(name: &str, output: OutputKind) -> Result<ModelConfig> {
        let (d, depth, heads, taps, f, oc) = match name {
            "vits" => (384, 12, 6, [2, 5, 8, 11], 64, [48, 96, 192, 384]),
            "vitb" => (768, 12, 12, [2, 5, 8, 11], 128, [96, 192, 384, 768]),
            "vitl" => (1024, 24, 16, [4, 11, 17, 23], 256, [256, 512, 1024, 1024]),
            "tiny" => (64, 4, 1, [0, 1, 2, 3], 32, [16, 32, 64, 64]),
            other => bail!("unknown preset '{other}': choose one of {}", PRESETS.join(", ")),
        };
        Ok(ModelConfig {
            encoder: EncoderConfig {
                embed_dim: d,
                depth,
                heads,
                mlp_hidden: 4 * d,
                patch: 14,
                pos_grid: 37,
                layer_norm_eps: 1e-6,
                taps,
            },
            head: HeadConfig { features: f, out_channels: oc, head_hidden: 32 },
            output,
            f_mean: None,
        })
    }

    /// The preset whose encoder width is `embed_dim`, for a checkpoint that only has shapes.
    pub fn preset_for_width(embed_dim: usize) -> Option<&'static str> {
        match embed_dim {
            384 => Some("vits"),
            768 => Some("vitb"),
            1024 => Some("vitl"),
            _ => None,
        }
    }

    /// Checks the sizes fit together, so that a bad config file is named before any tensor is made.
    pub fn validate(&self) -> Result<()> {
        let e = &self.encoder;
        let h = &self.head;
        let nonzero = [
            ("embed_dim", e.embed_dim),
            ("depth", e.depth),
            ("heads", e.heads),
            ("mlp_hidden", e.mlp_hidden),
            ("patch", e.patch),
            ("pos_grid", e.pos_grid),
            ("features", h.features),
            ("head_hidden", h.head_hidden),
        ];
        for (name, v) in nonzero {
            if v == 0 {
                bail!("model config: {name} must be positive");
            }
        }
        if !e.embed_dim.is_multiple_of(e.heads) {
            bail!("model config: embed_dim {} is not a multiple of heads {}", e.embed_dim, e.heads);
        }
        if !(e.embed_dim / e.heads).is_multiple_of(4) {
            bail!("model config: the head width {} must be a multiple of 4", e.embed_dim / e.heads);
        }
        if !h.features.is_multiple_of(2) {
            bail!("model config: features {} must be even (the output convolution halves it)", h.features);
        }
        if let Some(t) = e.taps.iter().find(|&&t| t >= e.depth) {
            bail!("model config: tap {t} is not a block of a {}-block encoder", e.depth);
        }
        if h.out_channels.contains(&0) {
            bail!("model config: out_channels {:?} must be positive", h.out_channels);
        }
        if let OutputKind::Metric { max_depth } = self.output {
            if !(max_depth > 0.0 && max_depth.is_finite()) {
                bail!("model config: max_depth {max_depth} must be a positive number");
            }
        }
        if let Some(f) = self.f_mean {
            if !(f > 0.0 && f.is_finite()) {
                bail!("model config: f_mean {f} must be a positive focal length in pixels");
            }
        }
        Ok(())
    }

    pub fn head_dim(&self) -> usize {
        self.encoder.embed_dim / self.encoder.heads
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serialises")
    }

    pub fn from_json(text: &str) -> Result<ModelConfig> {
        let c: ModelConfig = serde_json::from_str(text).context("not an odgpu model config")?;
        c.validate()?;
        Ok(c)
    }

    /// A HuggingFace `config.json`: a DepthAnything model (`backbone_config` + neck/head sizes) or a
    /// DINOv2 backbone alone (then the head is the preset's of the same width, metric 80 m).
    pub fn from_hf_json(text: &str) -> Result<ModelConfig> {
        let v: serde_json::Value = serde_json::from_str(text).context("config.json is not valid JSON")?;
        let backbone = v.get("backbone_config").unwrap_or(&v);
        let int = |obj: &serde_json::Value, key: &str| -> Result<Option<usize>> {
            match obj.get(key) {
                None | Some(serde_json::Value::Null) => Ok(None),
                Some(x) => x
                    .as_u64()
                    .map(|u| Some(u as usize))
                    .with_context(|| format!("config.json: {key} is not an integer")),
            }
        };
        let need = |obj: &serde_json::Value, key: &str| -> Result<usize> {
            int(obj, key)?.with_context(|| format!("config.json: missing {key}"))
        };
        let d = need(backbone, "hidden_size")?;
        let depth = need(backbone, "num_hidden_layers")?;
        let heads = need(backbone, "num_attention_heads")?;
        let mlp_ratio = backbone.get("mlp_ratio").and_then(|x| x.as_f64()).unwrap_or(4.0);
        let mlp_hidden = int(backbone, "intermediate_size")?.unwrap_or((d as f64 * mlp_ratio).round() as usize);
        let patch = int(backbone, "patch_size")?.unwrap_or(14);
        let image_size = int(backbone, "image_size")?.unwrap_or(518);
        let eps = backbone.get("layer_norm_eps").and_then(|x| x.as_f64()).unwrap_or(1e-6) as f32;
        if backbone.get("use_swiglu_ffn").and_then(|x| x.as_bool()) == Some(true) {
            bail!("config.json: SwiGLU MLPs (DINOv2 giant) are not supported");
        }
        if int(backbone, "num_register_tokens")?.unwrap_or(0) != 0 {
            bail!("config.json: register tokens are not supported (DAv2 has none)");
        }
        let preset =
            ModelConfig::preset_for_width(d).map(|p| ModelConfig::preset(p, OutputKind::Relative)).transpose()?;
        let taps = match backbone.get("out_indices") {
            Some(serde_json::Value::Array(a)) => {
                let ix: Vec<usize> = a.iter().filter_map(|x| x.as_u64()).map(|x| x as usize).collect();
                if ix.len() != 4 || ix.len() != a.len() || ix.contains(&0) {
                    bail!("config.json: out_indices must be four 1-based block numbers, got {:?}", a);
                }
                [ix[0] - 1, ix[1] - 1, ix[2] - 1, ix[3] - 1]
            }
            _ => match &preset {
                Some(p) if p.encoder.depth == depth => p.encoder.taps,
                _ => bail!("config.json: no out_indices, and no preset has {depth} blocks of width {d}"),
            },
        };
        let is_depth_model = v.get("backbone_config").is_some();
        let (features, out_channels, head_hidden) = if is_depth_model {
            let f = need(&v, "fusion_hidden_size")?;
            let oc: Vec<usize> = v
                .get("neck_hidden_sizes")
                .and_then(|x| x.as_array())
                .map(|a| a.iter().filter_map(|x| x.as_u64()).map(|x| x as usize).collect())
                .unwrap_or_default();
            if oc.len() != 4 {
                bail!("config.json: neck_hidden_sizes must list four channel counts");
            }
            if let Some(r) = int(&v, "reassemble_hidden_size")? {
                if r != d {
                    bail!("config.json: reassemble_hidden_size {r} differs from the backbone's hidden_size {d}");
                }
            }
            (f, [oc[0], oc[1], oc[2], oc[3]], int(&v, "head_hidden_size")?.unwrap_or(32))
        } else {
            // A backbone alone: the head of its preset, or the smallest preset's for other widths.
            let p = match &preset {
                Some(p) => p.clone(),
                None => ModelConfig::preset("vits", OutputKind::Relative)?,
            };
            (p.head.features, p.head.out_channels, p.head.head_hidden)
        };
        let output = match v.get("depth_estimation_type").and_then(|x| x.as_str()) {
            Some("metric") => {
                OutputKind::Metric { max_depth: v.get("max_depth").and_then(|x| x.as_f64()).unwrap_or(80.0) as f32 }
            }
            Some("relative") => OutputKind::Relative,
            None if is_depth_model => OutputKind::Relative,
            None => OutputKind::Metric { max_depth: 80.0 },
            Some(other) => bail!("config.json: depth_estimation_type '{other}' is neither relative nor metric"),
        };
        let c = ModelConfig {
            encoder: EncoderConfig {
                embed_dim: d,
                depth,
                heads,
                mlp_hidden,
                patch,
                pos_grid: image_size / patch,
                layer_norm_eps: eps,
                taps,
            },
            head: HeadConfig { features, out_channels, head_hidden },
            output,
            f_mean: None,
        };
        c.validate()?;
        Ok(c)
    }

    /// The HuggingFace `config.json` for this model (what `tools/convert_pth.py` also writes).
    pub fn to_hf_json(&self) -> String {
        let e = &self.encoder;
        let (kind, max_depth) = match self.output {
            OutputKind::Metric { max_depth } => ("metric", max_depth as f64),
            OutputKind::Relative => ("relative", 1.0),
        };
        let v = serde_json::json!({
            "architectures": ["DepthAnythingForDepthEstimation"],
            "model_type": "depth_anything",
            "backbone_config": {
                "model_type": "dinov2",
                "hidden_size": e.embed_dim,
                "num_hidden_layers": e.depth,
                "num_attention_heads": e.heads,
                "intermediate_size": e.mlp_hidden,
                "mlp_ratio": e.mlp_hidden as f64 / e.embed_dim as f64,
                "patch_size": e.patch,
                "image_size": e.pos_grid * e.patch,
                "layer_norm_eps": e.layer_norm_eps,
                "out_indices": e.taps.iter().map(|t| t + 1).collect::<Vec<_>>(),
                "out_features": e.taps.iter().map(|t| format!("stage{}", t + 1)).collect::<Vec<_>>(),
                "apply_layernorm": true,
                "reshape_hidden_states": false,
                "hidden_act": "gelu",
                "layerscale_value": 1.0,
            },
            "reassemble_hidden_size": e.embed_dim,
            "fusion_hidden_size": self.head.features,
            "neck_hidden_sizes": self.head.out_channels,
            "head_hidden_size": self.head.head_hidden,
            "reassemble_factors": [4, 2, 1, 0.5],
            "patch_size": e.patch,
            "depth_estimation_type": kind,
            "max_depth": max_depth,
        });
        serde_json::to_string_pretty(&v).expect("json")
    }
}
