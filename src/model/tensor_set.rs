//! A model's tensors by name, each with its shape, and its values either in memory or still where
//! they lie in the checkpoint file (or not yet drawn, for a random model), read only when the
//! builder takes the tensor to upload it. Reading every tensor before building held the whole
//! model on the host while the device's copy grew: vitl at f16 peaked at 1468 MB while loading,
//! when its 1.3 GB of f32 host tensors were still mostly there.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use safetensors::Dtype;

use super::host_tensor::{floats_of, HostTensor};
use super::init::RandomTensors;

/// Where a tensor's values are.
enum Part {
    Values(Vec<f32>),
    /// Bytes `start..end` of the set's file, little-endian `dtype` (a float type: checked when the
    /// file was indexed).
    InFile {
        dtype: Dtype,
        start: u64,
        end: u64,
    },
    /// The values the set's random stream draws when it comes to this tensor.
    Random,
}

/// One tensor: its shape, and its values as parts stacked by rows (a HuggingFace checkpoint's
/// query, key and value become one `qkv` of three parts; any other tensor is one part).
pub struct Entry {
    pub shape: Vec<usize>,
    parts: Vec<Part>,
}

impl Entry {
    /// `parts` stacked by rows, as a tensor of `shape` (the caller checked that they make it).
    pub fn stacked(parts: Vec<Entry>, shape: Vec<usize>) -> Entry {
        Entry { shape, parts: parts.into_iter().flat_map(|e| e.parts).collect() }
    }
}

/// The open checkpoint file of a set's `InFile` parts. Held open from indexing to the last take, so
/// that a checkpoint replaced under its name meanwhile (a training run writes its checkpoints
/// through a rename) does not change what is read.
struct OpenFile {
    path: PathBuf,
    file: File,
}

#[derive(Default)]
pub struct TensorSet {
    entries: BTreeMap<String, Entry>,
    file: Option<OpenFile>,
    /// The stream `Random` parts come from, as far as `take` has drawn it, and as it began (for
    /// `read`, which draws a copy from the start).
    random: Option<(RandomTensors, RandomTensors)>,
}

impl TensorSet {
    /// Tensors already in memory.
    pub fn from_host(tensors: BTreeMap<String, HostTensor>) -> TensorSet {
        let entries = tensors
            .into_iter()
            .map(|(k, t)| (k, Entry { shape: t.shape, parts: vec![Part::Values(t.data)] }))
            .collect();
        TensorSet { entries, ..Default::default() }
    }

    /// The tensors of `random`, each drawn only when it is taken (in the order they are drawn in
    /// `random_tensors`, so the values are the same): a random vitl is never whole on the host.
    pub fn random(random: RandomTensors) -> TensorSet {
        let entries = random
            .clone()
            .names_and_shapes()
            .map(|(k, shape)| (k, Entry { shape, parts: vec![Part::Random] }))
            .collect();
        TensorSet { entries, file: None, random: Some((random.clone(), random)) }
    }

    /// A set of tensors that lie in `file` (opened by the caller, at `path`), each of
    /// `(name, shape, dtype, start, end)`: bytes `start..end` of the file. The dtypes must be
    /// floats (`weights::index_safetensors` checks them).
    pub(crate) fn in_file(
        path: &Path,
        file: File,
        tensors: impl IntoIterator<Item = (String, Vec<usize>, Dtype, u64, u64)>,
    ) -> TensorSet {
        let entries = tensors
            .into_iter()
            .map(|(k, shape, dtype, start, end)| (k, Entry { shape, parts: vec![Part::InFile { dtype, start, end }] }))
            .collect();
        TensorSet { entries, file: Some(OpenFile { path: path.to_path_buf(), file }), random: None }
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn contains(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(|k| k.as_str())
    }
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.entries.get(name).map(|e| e.shape.as_slice())
    }
    /// Adds tensors in memory (a backbone-only checkpoint's fresh head), replacing any of the
    /// same name.
    pub fn extend(&mut self, tensors: impl IntoIterator<Item = (String, HostTensor)>) {
        for (k, t) in tensors {
            self.entries.insert(k, Entry { shape: t.shape, parts: vec![Part::Values(t.data)] });
        }
    }
    /// The entries themselves, for renaming and stacking (`weights::canonicalise`).
    pub(crate) fn entries_mut(&mut self) -> &mut BTreeMap<String, Entry> {
        &mut self.entries
    }

    /// Takes tensor `name` out of the set, reading its values where they are not in memory;
    /// None when the set has no such tensor.
    pub fn take(&mut self, name: &str) -> Result<Option<HostTensor>> {
        let Some(entry) = self.entries.remove(name) else { return Ok(None) };
        // A tensor of one part (all but HF's stacked query, key and value) moves in whole.
        let mut data: Vec<f32> = Vec::new();
        for part in entry.parts {
            let values = match part {
                Part::Values(v) => v,
                Part::InFile { dtype, start, end } => self.read_file(name, dtype, start, end)?,
                Part::Random => self.draw(name)?,
            };
            match data.is_empty() {
                true => data = values,
                false => data.extend_from_slice(&values),
            }
        }
        Ok(Some(HostTensor { shape: entry.shape, data }))
    }

    /// Tensor `name`'s values, leaving it in the set; None when the set has no such tensor. A
    /// random tensor is drawn again from the start of the stream.
    pub fn read(&self, name: &str) -> Result<Option<HostTensor>> {
        let Some(entry) = self.entries.get(name) else { return Ok(None) };
        let mut data = Vec::with_capacity(entry.shape.iter().product());
        for part in &entry.parts {
            match part {
                Part::Values(v) => data.extend_from_slice(v),
                &Part::InFile { dtype, start, end } => data.extend(self.read_file(name, dtype, start, end)?),
                Part::Random => {
                    let (_, start) = self.random.as_ref().context("a random tensor without its stream")?;
                    let t = start.clone().find(|(k, _)| k == name).map(|(_, t)| t);
                    data.extend(t.with_context(|| format!("the random stream has no tensor {name}"))?.data);
                }
            }
        }
        Ok(Some(HostTensor { shape: entry.shape.clone(), data }))
    }

    /// Every tensor, in memory (training builds from these and keeps them).
    pub fn to_host(&self) -> Result<BTreeMap<String, HostTensor>> {
        let drawn: Option<BTreeMap<String, HostTensor>> =
            self.random.as_ref().map(|(_, start)| start.clone().collect());
        let mut out = BTreeMap::new();
        for (name, entry) in &self.entries {
            let t = match (&drawn, entry.parts.as_slice()) {
                (Some(d), [Part::Random]) => {
                    d.get(name).cloned().with_context(|| format!("no random tensor {name}"))?
                }
                _ => self.read(name)?.expect("the entry is there"),
            };
            out.insert(name.clone(), t);
        }
        Ok(out)
    }

    fn read_file(&self, name: &str, dtype: Dtype, start: u64, end: u64) -> Result<Vec<f32>> {
        let f = self.file.as_ref().context("a tensor in a file without the file")?;
        let mut raw = vec![0u8; (end - start) as usize];
        let mut file = &f.file;
        file.seek(SeekFrom::Start(start))
            .and_then(|_| file.read_exact(&mut raw))
            .with_context(|| format!("cannot read tensor {name} from {} (bytes {start}..{end})", f.path.display()))?;
        floats_of(&raw, dtype).map_err(|d| anyhow!("{}: tensor {name} has dtype {d:?}", f.path.display()))
    }

    /// Draws the random stream on to tensor `name`, keeping the tensors it passes (still in the
    /// set, as `Random`) in memory for their own take.
    fn draw(&mut self, name: &str) -> Result<Vec<f32>> {
        let (stream, _) = self.random.as_mut().context("a random tensor without its stream")?;
        for (k, t) in stream.by_ref() {
            if k == name {
                return Ok(t.data);
            }
            if let Some(e) = self.entries.get_mut(&k) {
                if let [p @ Part::Random] = e.parts.as_mut_slice() {
                    *p = Part::Values(t.data);
                }
            }
        }
        Err(anyhow!("the random stream has passed tensor {name}"))
    }
}
