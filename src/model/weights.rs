//! Checkpoint files and tensor names. odgpu's canonical names are the original Depth Anything V2
//! ones (`pretrained.blocks.3.attn.qkv.weight`, `depth_head.scratch.refinenet1.out_conv.bias`) with
//! PyTorch shapes; HuggingFace and DINOv2-only checkpoints are renamed to them on load.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use anyhow::{bail, Context, Result};
use safetensors::{Dtype, SafeTensors};

use super::config::ModelConfig;
use super::host_tensor::{floats_of, HostTensor};
use super::names::expected_tensors;
use super::tensor_set::{Entry, TensorSet};

/// The tensors of one checkpoint file and its string metadata.
pub struct StateDict {
    pub tensors: BTreeMap<String, HostTensor>,
    pub metadata: HashMap<String, String>,
}

/// How a checkpoint names its tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// The original DAv2 state dict: `pretrained.*`, `depth_head.*`.
    Original,
    /// HuggingFace DepthAnythingForDepthEstimation: `backbone.*`, `neck.*`, `head.*`.
    HuggingFace,
    /// A HuggingFace DINOv2 backbone alone (facebook/dinov2-*): `embeddings.*`, `encoder.layer.*`.
    HfBackbone,
    /// The original DINOv2 state dict alone: `cls_token`, `blocks.*`.
    OriginalBackbone,
}

impl Layout {
    pub fn describe(self) -> &'static str {
        match self {
            Layout::Original => "Depth Anything V2 (original names)",
            Layout::HuggingFace => "Depth Anything V2 (HuggingFace names)",
            Layout::HfBackbone => "DINOv2 backbone only (HuggingFace names)",
            Layout::OriginalBackbone => "DINOv2 backbone only (original names)",
        }
    }
    pub fn has_head(self) -> bool {
        matches!(self, Layout::Original | Layout::HuggingFace)
    }

    /// Decides from the names, or says what it found instead.
    pub fn detect(names: &BTreeSet<&str>, file: &Path) -> Result<Layout> {
        let any = |p: &str| names.iter().any(|n| n.starts_with(p));
        Ok(if any("pretrained.") || any("depth_head.") {
            Layout::Original
        } else if any("backbone.") || any("neck.") {
            Layout::HuggingFace
        } else if any("embeddings.") && any("encoder.layer.") {
            Layout::HfBackbone
        } else if any("blocks.") && names.contains("cls_token") {
            Layout::OriginalBackbone
        } else {
            let sample: Vec<&str> = names.iter().take(5).copied().collect();
            bail!(
                "{}: not a Depth Anything V2 or DINOv2 checkpoint (no pretrained.*, backbone.*, embeddings.* or \
                 blocks.* tensors; the first names are {:?})",
                file.display(),
                sample
            )
        })
    }
}

/// Reads a `.safetensors` file, converting F32, F16, BF16 and F64 tensors to f32: the header
/// (`index_safetensors`), then one tensor at a time straight into its f32 vector.
pub fn read_safetensors(path: &Path) -> Result<StateDict> {
    let (set, metadata) = index_safetensors(path)?;
    Ok(StateDict { tensors: set.to_host()?, metadata })
}

/// The tensors of a `.safetensors` file, each read only when it is taken (`TensorSet`), and the
/// header's metadata. The header is checked as the safetensors crate checks it
/// (`parse_safetensors`, which the test holds `read_safetensors` to on the fuzz corpus) before
/// anything sized by it is allocated, and every tensor must be a float type, so that a file that
/// indexes cleanly fails later only if it is changed in place meanwhile.
pub fn index_safetensors(path: &Path) -> Result<(TensorSet, HashMap<String, String>)> {
    use std::io::Read;
    let invalid = |why: String| anyhow::anyhow!("{}: not a valid safetensors file ({why})", path.display());
    let mut file = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let file_len = file.metadata().with_context(|| format!("cannot read {}", path.display()))?.len();
    let mut len_bytes = [0u8; 8];
    file.read_exact(&mut len_bytes).map_err(|_| invalid("shorter than its header's length".into()))?;
    let n = u64::from_le_bytes(len_bytes);
    if n > MAX_HEADER_BYTES || 8 + n > file_len {
        return Err(invalid(format!("a header of {n} bytes in a file of {file_len}")));
    }
    let mut header = vec![0u8; n as usize];
    file.read_exact(&mut header).with_context(|| format!("cannot read {}", path.display()))?;
    let text = std::str::from_utf8(&header).map_err(|e| invalid(format!("the header is not UTF-8: {e}")))?;
    let meta: safetensors::tensor::Metadata =
        serde_json::from_str(text).map_err(|e| invalid(format!("the header: {e}")))?;
    // The tensors in the order of their bytes, which must tile the data exactly.
    let mut infos: Vec<(String, &safetensors::tensor::TensorInfo)> = meta.tensors().into_iter().collect();
    infos.sort_by_key(|(_, i)| i.data_offsets);
    let mut end = 0usize;
    for (name, info) in &infos {
        let (s, e) = info.data_offsets;
        let bits = info
            .shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .and_then(|n| n.checked_mul(info.dtype.bitsize()));
        let bytes = bits.filter(|b| b % 8 == 0).map(|b| b / 8);
        if s != end || e < s || bytes != Some(e - s) {
            return Err(invalid(format!(
                "tensor {name}'s bytes {s}..{e} do not follow on at {end} as its shape needs"
            )));
        }
        end = e;
    }
    if 8 + n + end as u64 != file_len {
        return Err(invalid(format!(
            "its tensors take {end} bytes after the header, the file has {}",
            file_len - 8 - n
        )));
    }
    if let Some((name, info)) = infos.iter().find(|(_, i)| floats_of(&[], i.dtype).is_err()) {
        bail!("{}: tensor {name} has dtype {:?}; only float tensors can be model weights", path.display(), info.dtype);
    }
    let data_start = 8 + n;
    let tensors: Vec<_> = infos
        .iter()
        .map(|(name, i)| {
            let (s, e) = i.data_offsets;
            (name.clone(), i.shape.clone(), i.dtype, data_start + s as u64, data_start + e as u64)
        })
        .collect();
    let metadata = meta.metadata().clone().unwrap_or_default();
    Ok((TensorSet::in_file(path, file, tensors), metadata))
}

/// The safetensors crate's bound on a header (100 MB).
const MAX_HEADER_BYTES: u64 = 100_000_000;

/// The tensors (as f32) and metadata of safetensors `bytes` already in memory, through the
/// safetensors crate; `path` names them in errors.
pub fn parse_safetensors(bytes: &[u8], path: &Path) -> Result<StateDict> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file ({e})", path.display()))?;
    let (_, meta) = SafeTensors::read_metadata(bytes)
        .map_err(|e| anyhow::anyhow!("{}: bad safetensors header ({e})", path.display()))?;
    let mut tensors = BTreeMap::new();
    for (name, view) in st.iter() {
        let data = floats_of(view.data(), view.dtype()).map_err(|other| {
            anyhow::anyhow!(
                "{}: tensor {name} has dtype {other:?}; only float tensors can be model weights",
                path.display()
            )
        })?;
        tensors.insert(name.to_string(), HostTensor { shape: view.shape().to_vec(), data });
    }
    Ok(StateDict { tensors, metadata: meta.metadata().clone().unwrap_or_default() })
}

/// Writes f32 tensors and metadata to `path` through a temporary file and a rename, so an
/// interrupted write never leaves a half checkpoint under the final name.
pub fn write_safetensors(
    path: &Path,
    tensors: &BTreeMap<String, HostTensor>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    crate::io::write_atomic(path, &safetensors_bytes(tensors, metadata)?)
}

/// A safetensors file's bytes: the tensors as float32, with `metadata`.
pub fn safetensors_bytes(tensors: &BTreeMap<String, HostTensor>, metadata: HashMap<String, String>) -> Result<Vec<u8>> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> =
        tensors.iter().map(|(k, t)| (k.clone(), bytemuck::cast_slice(&t.data).to_vec(), t.shape.clone())).collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(k, b, s)| Ok((k.clone(), safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b)?)))
        .collect::<std::result::Result<_, safetensors::SafeTensorError>>()
        .map_err(|e| anyhow::anyhow!("cannot serialise tensors: {e}"))?;
    safetensors::serialize(views, Some(metadata)).map_err(|e| anyhow::anyhow!("cannot serialise: {e}"))
}

/// The names a canonical tensor has in `layout`: one, or three for the fused qkv (query, key, value
/// stacked by rows); None when the layout has no such tensor (a backbone file has no head).
pub fn layout_names(canonical: &str, layout: Layout) -> Option<Vec<String>> {
    let one = |s: String| Some(vec![s]);
    match layout {
        Layout::Original => one(canonical.to_string()),
        Layout::OriginalBackbone => canonical.strip_prefix("pretrained.").map(|s| vec![s.to_string()]),
        Layout::HuggingFace => hf_names(canonical, "backbone."),
        Layout::HfBackbone => {
            if canonical.starts_with("pretrained.") {
                hf_names(canonical, "")
            } else {
                None
            }
        }
    }
}

fn hf_names(canonical: &str, backbone: &str) -> Option<Vec<String>> {
    let one = |s: String| Some(vec![s]);
    if let Some(rest) = canonical.strip_prefix("pretrained.") {
        let emb = format!("{backbone}embeddings");
        return match rest {
            "cls_token" => one(format!("{emb}.cls_token")),
            "mask_token" => one(format!("{emb}.mask_token")),
            "pos_embed" => one(format!("{emb}.position_embeddings")),
            _ if rest.starts_with("patch_embed.proj.") => {
                one(format!("{emb}.patch_embeddings.projection.{}", &rest["patch_embed.proj.".len()..]))
            }
            _ if rest.starts_with("norm.") => one(format!("{backbone}layernorm.{}", &rest["norm.".len()..])),
            _ => {
                let rest = rest.strip_prefix("blocks.")?;
                let (i, sub) = rest.split_once('.')?;
                let l = format!("{backbone}encoder.layer.{i}");
                match sub {
                    "ls1.gamma" => one(format!("{l}.layer_scale1.lambda1")),
                    "ls2.gamma" => one(format!("{l}.layer_scale2.lambda1")),
                    "attn.qkv.weight" | "attn.qkv.bias" => {
                        let wb = &sub["attn.qkv.".len()..];
                        Some(
                            ["query", "key", "value"]
                                .iter()
                                .map(|q| format!("{l}.attention.attention.{q}.{wb}"))
                                .collect(),
                        )
                    }
                    _ if sub.starts_with("attn.proj.") => {
                        one(format!("{l}.attention.output.dense.{}", &sub["attn.proj.".len()..]))
                    }
                    _ => one(format!("{l}.{sub}")),
                }
            }
        };
    }
    let rest = canonical.strip_prefix("depth_head.")?;
    if let Some(r) = rest.strip_prefix("projects.") {
        let (i, wb) = r.split_once('.')?;
        return one(format!("neck.reassemble_stage.layers.{i}.projection.{wb}"));
    }
    if let Some(r) = rest.strip_prefix("resize_layers.") {
        let (i, wb) = r.split_once('.')?;
        return one(format!("neck.reassemble_stage.layers.{i}.resize.{wb}"));
    }
    let s = rest.strip_prefix("scratch.")?;
    if let Some(r) = s.strip_prefix("layer") {
        let (n, wb) = r.split_once("_rn.")?;
        let i: usize = n.parse().ok()?;
        return one(format!("neck.convs.{}.{wb}", i - 1));
    }
    if let Some(r) = s.strip_prefix("refinenet") {
        let (k, sub) = r.split_once('.')?;
        let k: usize = k.parse().ok()?;
        let l = format!("neck.fusion_stage.layers.{}", 4 - k);
        if let Some(wb) = sub.strip_prefix("out_conv.") {
            return one(format!("{l}.projection.{wb}"));
        }
        let u = sub.strip_prefix("resConfUnit")?;
        let (u, c) = u.split_once(".conv")?;
        let (c, wb) = c.split_once('.')?;
        return one(format!("{l}.residual_layer{u}.convolution{c}.{wb}"));
    }
    if let Some(wb) = s.strip_prefix("output_conv1.") {
        return one(format!("head.conv1.{wb}"));
    }
    if let Some(wb) = s.strip_prefix("output_conv2.0.") {
        return one(format!("head.conv2.{wb}"));
    }
    if let Some(wb) = s.strip_prefix("output_conv2.2.") {
        return one(format!("head.conv3.{wb}"));
    }
    None
}

/// What was wrong with a checkpoint, all at once.
#[derive(Default)]
struct Mismatches {
    missing: Vec<String>,
    unexpected: Vec<String>,
    misshaped: Vec<String>,
}

fn list(title: &str, items: &[String], out: &mut String) {
    if items.is_empty() {
        return;
    }
    out.push_str(&format!("\n  {} {title}:", items.len()));
    for it in items.iter().take(12) {
        out.push_str(&format!("\n    {it}"));
    }
    if items.len() > 12 {
        out.push_str(&format!("\n    ... and {} more", items.len() - 12));
    }
}

/// Renames `set` (in `layout`) to canonical names, checking every tensor `cfg` expects is there with
/// its shape and nothing else is (from the shapes alone: no values are read). Head tensors a backbone-only layout lacks are left out (the caller
/// initialises them). Tensors the model never reads (`mask_token`) may be absent.
pub fn canonicalise(mut set: TensorSet, layout: Layout, cfg: &ModelConfig, file: &Path) -> Result<TensorSet> {
    let mut src = std::mem::take(set.entries_mut());
    let mut out = BTreeMap::new();
    let mut bad = Mismatches::default();
    for (name, shape) in expected_tensors(cfg) {
        let Some(names) = layout_names(&name, layout) else { continue };
        let parts: Vec<Option<Entry>> = names.iter().map(|n| src.remove(n)).collect();
        if parts.iter().any(|p| p.is_none()) {
            if !name.ends_with("mask_token") {
                let absent: Vec<&str> =
                    names.iter().zip(&parts).filter(|(_, p)| p.is_none()).map(|(n, _)| n.as_str()).collect();
                bad.missing.push(format!("{} {:?}", absent.join(", "), shape));
            }
            continue;
        }
        let parts: Vec<Entry> = parts.into_iter().map(|p| p.unwrap()).collect();
        // Stack q, k, v by rows (dim 0); a single tensor is itself.
        let rows: usize = parts.iter().map(|p| p.shape.first().copied().unwrap_or(1)).sum();
        let mut shape_got = parts[0].shape.clone();
        if parts.len() > 1 && !shape_got.is_empty() {
            shape_got[0] = rows;
        }
        let consistent = parts.iter().all(|p| p.shape[1..] == parts[0].shape[1..]);
        // Conv-as-linear checkpoints sometimes store a 1x1 conv as [O, I]: accept equal numel only
        // for trailing singleton dims.
        let squeeze = |s: &[usize]| s.iter().copied().filter(|&x| x != 1).collect::<Vec<_>>();
        if !consistent || (shape_got != shape && squeeze(&shape_got) != squeeze(&shape)) {
            let got: Vec<Vec<usize>> = parts.iter().map(|p| p.shape.clone()).collect();
            bad.misshaped.push(format!("{}: expected {:?}, found {:?}", names.join(" + "), shape, got));
            continue;
        }
        out.insert(name, Entry::stacked(parts, shape));
    }
    bad.unexpected = src.into_iter().map(|(k, t)| format!("{k} {:?}", t.shape)).collect();
    if bad.missing.is_empty() && bad.unexpected.is_empty() && bad.misshaped.is_empty() {
        *set.entries_mut() = out;
        return Ok(set);
    }
    let mut msg = format!(
        "{}: does not match the model ({}, {} blocks of width {}, taps {:?})",
        file.display(),
        layout.describe(),
        cfg.encoder.depth,
        cfg.encoder.embed_dim,
        cfg.encoder.taps
    );
    list("missing", &bad.missing, &mut msg);
    list("unexpected", &bad.unexpected, &mut msg);
    list("with the wrong shape", &bad.misshaped, &mut msg);
    bail!(msg)
}
