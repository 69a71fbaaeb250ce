//! The tuning file: which tile won for each kernel and shape on one adapter, as `odgpu tune`
//! measured it, and the tiles the kernels look up from it (`TunedTiles`).
//!
//! One file per adapter, driver and driver version, in the user's cache folder. It is used only
//! by the odgpu version that wrote it, on the device it describes: any other file is ignored
//! with one line, and a file that does not parse (or names a tile out of range) gives a warning
//! and the kernel plan's defaults, never a panic.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::plan::MAX_UNROLLED_UPDATES;
use super::tiled::{parse_tiled_tile, TiledTile};
use super::TileLimits;

/// The file format's version.
pub const FORMAT: u32 = 1;

/// `ODGPU_TUNE=off` ignores the tuning file.
pub const TUNE_ENV: &str = "ODGPU_TUNE";

/// The kernels `odgpu tune` tunes, by the name the file and `odgpu info` give them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TunedKernel {
    /// The subgroup GEMM (Linear layers, and every other GEMM on the subgroup path), by N.
    Gemm,
    /// The implicit-im2col convolution (subgroup), by Cout.
    Conv,
    /// The subgroup attention forward's query rows, by head dim.
    Attention,
    /// The subgroup attention backward's held rows, by head dim.
    AttentionBackward,
    /// The portable workgroup-memory GEMM, by N.
    PortableGemm,
}

impl TunedKernel {
    pub const ALL: [TunedKernel; 5] = [
        TunedKernel::Gemm,
        TunedKernel::Conv,
        TunedKernel::Attention,
        TunedKernel::AttentionBackward,
        TunedKernel::PortableGemm,
    ];

    pub fn name(self) -> &'static str {
        match self {
            TunedKernel::Gemm => "gemm",
            TunedKernel::Conv => "conv",
            TunedKernel::Attention => "attention",
            TunedKernel::AttentionBackward => "attention_backward",
            TunedKernel::PortableGemm => "portable_gemm",
        }
    }

    pub fn parse(name: &str) -> Result<TunedKernel> {
        TunedKernel::ALL.into_iter().find(|k| k.name() == name).with_context(|| {
            let names: Vec<_> = TunedKernel::ALL.iter().map(|k| k.name()).collect();
            format!("'{name}' is not a tuned kernel ({})", names.join(", "))
        })
    }

    /// What the shape key of this kernel is.
    pub fn key_name(self) -> &'static str {
        match self {
            TunedKernel::Gemm | TunedKernel::PortableGemm => "n",
            TunedKernel::Conv => "cout",
            TunedKernel::Attention | TunedKernel::AttentionBackward => "head_dim",
        }
    }

    /// Whether the kernel belongs to the subgroup family (else the portable one).
    pub fn subgroup(self) -> bool {
        self != TunedKernel::PortableGemm
    }
}

/// One kernel configuration, as the file writes it: `RxC` (rows x vec4 column groups per lane),
/// `R` (rows), or `WGxRMxCNxBK` (the portable tile).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Config {
    Tile(u32, u32),
    Rows(u32),
    Tiled(TiledTile),
}

impl Config {
    pub fn parse(kernel: TunedKernel, text: &str) -> Result<Config> {
        let nums = || -> Result<Vec<u32>> {
            text.split('x')
                .map(|p| {
                    p.trim()
                        .parse::<u32>()
                        .map_err(|_| anyhow::anyhow!("'{text}' is not a {} configuration", kernel.name()))
                })
                .collect()
        };
        let c = match kernel {
            TunedKernel::Gemm | TunedKernel::Conv => match nums()?[..] {
                [r, c] if (1..=64).contains(&r) && (1..=4).contains(&c) => Config::Tile(r, c),
                _ => bail!("'{text}' is not a {} tile RxC (rows 1-64, column groups 1-4)", kernel.name()),
            },
            TunedKernel::Attention | TunedKernel::AttentionBackward => match nums()?[..] {
                [r] if (1..=64).contains(&r) => Config::Rows(r),
                _ => bail!("'{text}' is not a row count (1-64) for {}", kernel.name()),
            },
            TunedKernel::PortableGemm => Config::Tiled(parse_tiled_tile(text)?),
        };
        Ok(c)
    }

    pub fn text(&self) -> String {
        match self {
            Config::Tile(r, c) => format!("{r}x{c}"),
            Config::Rows(r) => format!("{r}"),
            Config::Tiled(t) => format!("{}x{}x{}x{}", t.wg, t.rm, t.cn, t.bk),
        }
    }

    /// Whether the device can run it: the subgroup bodies stay within the unroll bound, the
    /// portable tile within the workgroup limits.
    pub fn fits(&self, subgroup: Option<u32>, limits: &TileLimits) -> bool {
        match *self {
            Config::Tile(r, c) => subgroup.is_some_and(|sg| r * c * sg <= MAX_UNROLLED_UPDATES),
            Config::Rows(r) => subgroup.is_some_and(|sg| r * (16 / sg).max(1) * sg <= MAX_UNROLLED_UPDATES),
            Config::Tiled(t) => {
                t.shared_bytes() <= limits.workgroup_storage_bytes
                    && t.wg * t.wg <= limits.invocations_per_workgroup
                    && t.wg <= limits.workgroup_side
            }
        }
    }
}

/// What a tuning file is for: the device and the odgpu that wrote it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeviceIdentity {
    pub name: String,
    pub driver: String,
    pub driver_info: String,
    pub backend: String,
    pub vendor: u32,
    pub device: u32,
    /// The subgroup kernels' width (lavapipe's changes with LP_NATIVE_VECTOR_WIDTH); None on the
    /// portable family.
    pub subgroup_size: Option<u32>,
}

impl DeviceIdentity {
    /// The file's name in the cache folder: the adapter's name made safe, and a hash of the rest.
    pub fn file_name(&self) -> String {
        let slug: String = self
            .name
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' })
            .collect::<String>()
            .split('-')
            .filter(|s| !s.is_empty())
            .take(6)
            .collect::<Vec<_>>()
            .join("-");
        // FNV-1a over every field: stable across runs and platforms (unlike std's hasher).
        let text = format!(
            "{}\u{1}{}\u{1}{}\u{1}{}\u{1}{}\u{1}{}\u{1}{:?}",
            self.name, self.driver, self.driver_info, self.backend, self.vendor, self.device, self.subgroup_size
        );
        let mut h: u64 = 0xcbf29ce484222325;
        for b in text.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x100000001b3);
        }
        format!("tune-{slug}-{:08x}.json", h as u32)
    }

    /// How a mismatch reads: what differs, in a few words.
    fn differs_from(&self, other: &DeviceIdentity) -> Option<String> {
        let pairs = [
            ("adapter", &self.name, &other.name),
            ("driver", &self.driver, &other.driver),
            ("driver version", &self.driver_info, &other.driver_info),
            ("backend", &self.backend, &other.backend),
        ];
        for (what, a, b) in pairs {
            if a != b {
                return Some(format!("its {what} is '{a}', this one's '{b}'"));
            }
        }
        if (self.vendor, self.device) != (other.vendor, other.device) {
            return Some(format!(
                "its device id is {:04x}:{:04x}, this one's {:04x}:{:04x}",
                self.vendor, self.device, other.vendor, other.device
            ));
        }
        if self.subgroup_size != other.subgroup_size {
            return Some(format!(
                "it was tuned for subgroups of {:?} lanes, this device runs {:?}",
                self.subgroup_size, other.subgroup_size
            ));
        }
        None
    }
}

/// One run of `odgpu tune` that wrote into the file.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TuneRun {
    /// The model shapes it tuned for, e.g. "vits 518x518, inference".
    pub what: String,
    pub seconds: f64,
    pub candidates_tried: usize,
}

/// The winning configuration of a kernel for one shape key (`shape: None` is the kernel's best
/// over every shape tuned, used for shapes the tuner did not see).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Choice {
    pub kernel: TunedKernel,
    pub shape: Option<usize>,
    pub config: String,
    /// Its time over the shapes of this key (milliseconds, median of the runs).
    pub ms: f64,
    /// The kernel plan's configuration and its time, where it was measured.
    pub default_config: String,
    pub default_ms: Option<f64>,
}

/// A candidate that failed: it blew up (memory, time), did not compile or was wrong. Blow-ups
/// are not tried again on this driver unless `odgpu tune --retry-refused` asks.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Refusal {
    pub kernel: TunedKernel,
    pub config: String,
    pub why: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TuningFile {
    pub format: u32,
    pub odgpu: String,
    pub device: DeviceIdentity,
    pub runs: Vec<TuneRun>,
    pub choices: Vec<Choice>,
    pub refused: Vec<Refusal>,
}

impl TuningFile {
    pub fn new(device: DeviceIdentity) -> TuningFile {
        TuningFile {
            format: FORMAT,
            odgpu: env!("CARGO_PKG_VERSION").to_string(),
            device,
            runs: Vec::new(),
            choices: Vec::new(),
            refused: Vec::new(),
        }
    }

    /// Reads a file; a missing file is `Ok(None)`, one that does not parse is an error naming it.
    pub fn read(path: &Path) -> Result<Option<TuningFile>> {
        let bytes = match std::fs::read(path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read the tuning file {}", path.display())),
        };
        let file: TuningFile = serde_json::from_slice(&bytes)
            .with_context(|| format!("the tuning file {} is not a valid tuning file", path.display()))?;
        if file.format != FORMAT {
            bail!("the tuning file {} has format {}, this odgpu reads {FORMAT}", path.display(), file.format);
        }
        Ok(Some(file))
    }

    /// Writes the file atomically (a temporary file beside it, then a rename).
    pub fn write(&self, path: &Path) -> Result<()> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        }
        let text = serde_json::to_string_pretty(self)?;
        crate::io::write_atomic(path, text.as_bytes())
    }

    /// Why this file does not apply to `device`, or None when it does.
    pub fn mismatch(&self, device: &DeviceIdentity) -> Option<String> {
        if self.odgpu != env!("CARGO_PKG_VERSION") {
            return Some(format!("it was made by odgpu {}, this is {}", self.odgpu, env!("CARGO_PKG_VERSION")));
        }
        self.device.differs_from(device)
    }

    /// The tiles the kernels look up, checked against the device: a choice that does not parse
    /// or does not fit is an error (the file is then not used at all).
    pub fn tiles(&self, subgroup: Option<u32>, limits: &TileLimits) -> Result<TunedTiles> {
        let mut t = TunedTiles::default();
        for c in &self.choices {
            let config = Config::parse(c.kernel, &c.config)?;
            if !config.fits(subgroup, limits) {
                bail!("its {} tile {} does not fit this device", c.kernel.name(), c.config);
            }
            t.insert(c.kernel, c.shape, config)?;
        }
        Ok(t)
    }

    /// Replaces the choices of the kernels in `choices` for their shapes, keeping the others
    /// (a file tuned for vits and then for vitl keeps both models' shapes).
    pub fn merge(&mut self, choices: Vec<Choice>) {
        for c in choices {
            self.choices.retain(|o| !(o.kernel == c.kernel && o.shape == c.shape));
            self.choices.push(c);
        }
        self.choices.sort_by_key(|c| (c.kernel, c.shape.map_or(0, |s| s + 1)));
    }

    pub fn refused(&self, kernel: TunedKernel, config: &str) -> Option<&Refusal> {
        self.refused.iter().find(|r| r.kernel == kernel && r.config == config)
    }
}

/// One kernel's tuned configurations: by shape key, and the best over all shapes tuned.
#[derive(Clone, Debug)]
pub struct Tuned<T> {
    pub by_shape: BTreeMap<usize, T>,
    pub any: Option<T>,
}

impl<T> Default for Tuned<T> {
    fn default() -> Self {
        Tuned { by_shape: BTreeMap::new(), any: None }
    }
}

impl<T: Copy> Tuned<T> {
    /// The configuration for `key`, and whether it was tuned for that very key.
    pub fn get(&self, key: usize) -> Option<(T, bool)> {
        self.by_shape.get(&key).map(|&t| (t, true)).or(self.any.map(|t| (t, false)))
    }
}

/// What the kernels look up (`Tiles::tuned`).
#[derive(Clone, Debug, Default)]
pub struct TunedTiles {
    pub gemm: Tuned<(u32, u32)>,
    pub conv: Tuned<(u32, u32)>,
    pub attention: Tuned<u32>,
    pub attention_backward: Tuned<u32>,
    pub portable_gemm: Tuned<TiledTile>,
}

impl TunedTiles {
    /// Sets one kernel's configuration for a shape key (None: every shape without its own).
    pub fn insert(&mut self, kernel: TunedKernel, shape: Option<usize>, config: Config) -> Result<()> {
        fn put<T>(t: &mut Tuned<T>, shape: Option<usize>, v: T) {
            match shape {
                Some(s) => {
                    t.by_shape.insert(s, v);
                }
                None => t.any = Some(v),
            }
        }
        match (kernel, config) {
            (TunedKernel::Gemm, Config::Tile(r, c)) => put(&mut self.gemm, shape, (r, c)),
            (TunedKernel::Conv, Config::Tile(r, c)) => put(&mut self.conv, shape, (r, c)),
            (TunedKernel::Attention, Config::Rows(r)) => put(&mut self.attention, shape, r),
            (TunedKernel::AttentionBackward, Config::Rows(r)) => put(&mut self.attention_backward, shape, r),
            (TunedKernel::PortableGemm, Config::Tiled(t)) => put(&mut self.portable_gemm, shape, t),
            (k, c) => bail!("{} cannot take the configuration {}", k.name(), c.text()),
        }
        Ok(())
    }
}

/// Where odgpu keeps per-user caches: `$XDG_CACHE_HOME/odgpu`, else `~/.cache/odgpu` (on
/// Windows `%LOCALAPPDATA%\odgpu`); None where none of them is set.
pub fn cache_dir() -> Option<PathBuf> {
    let from = |var: &str| std::env::var_os(var).map(PathBuf::from).filter(|p| p.is_absolute());
    from("XDG_CACHE_HOME")
        .or_else(|| from("HOME").map(|h| h.join(".cache")))
        .or_else(|| from("LOCALAPPDATA"))
        .map(|d| d.join("odgpu"))
}

/// What became of the tuning file when the device opened (`odgpu info` prints it).
#[derive(Clone, Debug)]
pub enum TuningStatus {
    /// `ODGPU_TUNE=off`.
    Off,
    /// No cache folder (no HOME): nowhere to look.
    NoCacheDir,
    Missing(PathBuf),
    Loaded(PathBuf),
    /// Found but not used, and why (another device or odgpu, corrupt, out of range).
    Ignored(PathBuf, String),
    /// Set by the program itself (the tuner's candidates).
    Set,
}

impl TuningStatus {
    /// The line to tell a user whose tuning file was found but not used, and why (None where it
    /// was used or there was none). The device opens silently; its callers say this.
    pub fn ignored_note(&self) -> Option<String> {
        match self {
            TuningStatus::Ignored(path, why) if path.as_os_str().is_empty() => {
                Some(format!("odgpu: {why}; the default tiles run"))
            }
            TuningStatus::Ignored(path, why) => {
                Some(format!("odgpu: ignoring the tuning file {}: {why}; the default tiles run", path.display()))
            }
            _ => None,
        }
    }
}

/// Reads `ODGPU_TUNE`: unset, empty or `on` uses the file; `off` ignores it.
pub fn tuning_enabled() -> Result<bool> {
    match std::env::var(TUNE_ENV).unwrap_or_default().trim() {
        "" | "on" | "1" => Ok(true),
        "off" | "0" => Ok(false),
        other => bail!("{TUNE_ENV}='{other}' is not on or off"),
    }
}

/// The tuning file for `device`, checked: the tiles and what happened, for `Gpu` to hold.
pub fn load_for(device: &DeviceIdentity, subgroup: Option<u32>, limits: &TileLimits) -> (TunedTiles, TuningStatus) {
    match tuning_enabled() {
        Ok(true) => {}
        Ok(false) => return (TunedTiles::default(), TuningStatus::Off),
        Err(e) => return (TunedTiles::default(), TuningStatus::Ignored(PathBuf::new(), e.to_string())),
    }
    let Some(dir) = cache_dir() else { return (TunedTiles::default(), TuningStatus::NoCacheDir) };
    let path = dir.join(device.file_name());
    let ignored = |why: String| (TunedTiles::default(), TuningStatus::Ignored(path.clone(), why));
    match TuningFile::read(&path) {
        Ok(None) => (TunedTiles::default(), TuningStatus::Missing(path)),
        Err(e) => ignored(format!("{e:#}")),
        Ok(Some(file)) => match file.mismatch(device) {
            Some(why) => ignored(why),
            None => match file.tiles(subgroup, limits) {
                Ok(t) => (t, TuningStatus::Loaded(path)),
                Err(e) => ignored(format!("{e:#}")),
            },
        },
    }
}
