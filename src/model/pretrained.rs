//! The encoder odgpu ships: its `tiny` preset trained end to end by odgpu itself on synthetic
//! street and orchard scenes (seeds disjoint from every default and demo scene), since no real
//! weights can be downloaded where odgpu is built. `odgpu train` without `--model` freezes it and
//! trains a fresh DPT head on it, as the paper does with DINOv2. It is not a real-world model.
//! How it was made (the command, its time, its validation) is in the file's metadata
//! (`odgpu_provenance`) and in docs/training.md; `tools/pack_pretrained.py` packs a run into it.

use std::path::Path;

use anyhow::{Context, Result};

use super::load::{from_state_dict, Checkpoint, LoadOptions};
use super::weights::parse_safetensors;

/// The name `--model` takes for the embedded encoder.
pub const TINY_SYNTH: &str = "tiny-synth";

static TINY_SYNTH_BYTES: &[u8] = include_bytes!("pretrained/tiny-synth.safetensors");

/// The embedded model called `name`, with a fresh head (seeded by `opts.head_seed`); None when
/// no embedded model has that name.
pub fn open_embedded(name: &str, opts: &LoadOptions) -> Result<Option<Checkpoint>> {
    if name != TINY_SYNTH {
        return Ok(None);
    }
    let label = Path::new("tiny-synth (embedded)");
    let sd = parse_safetensors(TINY_SYNTH_BYTES, label)?;
    from_state_dict(sd, label, None, opts).map(Some)
}

/// The embedded encoder's provenance (a JSON object: command, seconds, validation, ...).
pub fn provenance() -> Result<serde_json::Value> {
    let sd = parse_safetensors(TINY_SYNTH_BYTES, Path::new("tiny-synth (embedded)"))?;
    let text = sd.metadata.get("odgpu_provenance").context("the embedded encoder has no provenance")?;
    Ok(serde_json::from_str(text)?)
}
