//! The one place that owns the wgpu device. Every version-sensitive wgpu call lives in this file:
//! instance and adapter selection, buffers, pipelines, bind groups, command recording, readback
//! and timestamp queries. Everything above it (tensors, kernels, autograd) speaks in `Tensor`s
//! and `Kernel`s.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::rc::Rc;

use anyhow::{anyhow, bail, Context, Result};

use super::guard::{self, SharedGuard, Zone, GUARD_BYTES};
use super::pool::BufferPool;
use super::pool_trace::PoolTrace;
use super::precision::Precision;
use super::shaders::{KernelKey, ShaderSource};
use super::texture::TexturePool;
use crate::tiles::{DeviceIdentity, KernelPlan, TileLimits, Tiles};

/// Environment variable naming the adapter to use (an index from `odgpu info` or a substring of
/// the adapter's name, case-insensitive). `--adapter` on the command line sets the same thing.
pub const ADAPTER_ENV: &str = "ODGPU_ADAPTER";
/// Which kernel family runs: `auto` (the default: the subgroup kernels where the adapter has a
/// fixed subgroup size, the portable ones elsewhere), `subgroup` (refuse an adapter without a
/// fixed subgroup size) or `portable` (workgroup-memory tiles, no subgroups, on any adapter).
pub const KERNELS_ENV: &str = "ODGPU_KERNELS";

/// The kernel family asked for by `ODGPU_KERNELS`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelChoice {
    Auto,
    Subgroup,
    Portable,
}

impl KernelChoice {
    /// Reads `ODGPU_KERNELS` (unset or empty: auto).
    pub fn from_env() -> Result<KernelChoice> {
        match std::env::var(KERNELS_ENV).unwrap_or_default().trim() {
            "" | "auto" => Ok(KernelChoice::Auto),
            "subgroup" => Ok(KernelChoice::Subgroup),
            "portable" => Ok(KernelChoice::Portable),
            other => bail!("{KERNELS_ENV}='{other}' is not one of auto, subgroup, portable"),
        }
    }
}

/// wgpu's limits type, for callers that do not depend on wgpu themselves.
pub type WgpuLimits = wgpu::Limits;

/// Which limits the device is opened with (`ODGPU_LIMITS`, `--limits`).
pub const LIMITS_ENV: &str = "ODGPU_LIMITS";

/// The limits asked of the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LimitsChoice {
    /// Everything the adapter offers (the default).
    Adapter,
    /// Only the WebGPU specification's defaults (`wgpu::Limits::default()`): what every WebGPU
    /// implementation guarantees, and about what embedded GPUs (Mali, Adreno, V3D, PowerVR)
    /// offer. wgpu's validation then holds odgpu to them.
    WebGpu,
}

impl LimitsChoice {
    pub fn parse(text: &str) -> Result<LimitsChoice> {
        match text.trim() {
            "" | "adapter" => Ok(LimitsChoice::Adapter),
            "webgpu" => Ok(LimitsChoice::WebGpu),
            other => bail!("limits '{other}' are not one of adapter, webgpu"),
        }
    }

    /// Reads `ODGPU_LIMITS` (unset or empty: the adapter's).
    pub fn from_env() -> Result<LimitsChoice> {
        LimitsChoice::parse(&std::env::var(LIMITS_ENV).unwrap_or_default())
            .with_context(|| format!("reading {LIMITS_ENV}"))
    }
}

/// How a device is opened: the kernel families allowed, the limits and the guard zones
/// (`gpu::guard`).
#[derive(Clone, Debug)]
pub struct DeviceOptions {
    /// false runs the portable kernels even where the adapter has subgroups.
    pub subgroups: bool,
    /// Refuse an adapter without a fixed subgroup size (`ODGPU_KERNELS=subgroup`).
    pub require_subgroups: bool,
    pub limits: LimitsChoice,
    /// Guard zones after every tensor (`ODGPU_GUARD=1`).
    pub guard: bool,
    /// The staged operands' storage (`--precision` of infer and bench infer).
    pub precision: Precision,
    /// Where the pools write every buffer and texture they hand out and take back
    /// (`ODGPU_POOL_TRACE`, `gpu::pool_trace`).
    pub pool_trace: Option<std::path::PathBuf>,
}

impl DeviceOptions {
    /// What the environment asks for: `ODGPU_KERNELS` the family, `ODGPU_LIMITS` the limits and
    /// `ODGPU_GUARD` the guard zones, `ODGPU_POOL_TRACE` the pools' trace.
    pub fn from_env() -> Result<DeviceOptions> {
        let family = KernelChoice::from_env()?;
        Ok(DeviceOptions {
            subgroups: family != KernelChoice::Portable,
            require_subgroups: family == KernelChoice::Subgroup,
            limits: LimitsChoice::from_env()?,
            guard: guard::guard_from_env()?,
            precision: Precision::F32,
            pool_trace: std::env::var_os("ODGPU_POOL_TRACE").filter(|p| !p.is_empty()).map(Into::into),
        })
    }
}

/// One limit odgpu's kernels depend on: its name, what odgpu needs (the WebGPU default, which
/// every kernel keeps within) and what the adapter offers.
pub struct LimitNeed {
    pub name: &'static str,
    pub needed: u64,
    pub offered: u64,
}

/// The limits odgpu's kernels depend on, needed against offered (`odgpu info` prints them).
pub fn limit_needs(offered: &wgpu::Limits) -> Vec<LimitNeed> {
    let need = wgpu::Limits::default();
    let row = |name, needed: u64, offered: u64| LimitNeed { name, needed, offered };
    vec![
        row(
            "max_storage_buffers_per_shader_stage",
            need.max_storage_buffers_per_shader_stage as u64,
            offered.max_storage_buffers_per_shader_stage as u64,
        ),
        row(
            "max_storage_textures_per_shader_stage",
            need.max_storage_textures_per_shader_stage as u64,
            offered.max_storage_textures_per_shader_stage as u64,
        ),
        row(
            "max_sampled_textures_per_shader_stage",
            need.max_sampled_textures_per_shader_stage as u64,
            offered.max_sampled_textures_per_shader_stage as u64,
        ),
        row(
            "max_compute_workgroup_storage_size",
            need.max_compute_workgroup_storage_size as u64,
            offered.max_compute_workgroup_storage_size as u64,
        ),
        row(
            "max_compute_invocations_per_workgroup",
            need.max_compute_invocations_per_workgroup as u64,
            offered.max_compute_invocations_per_workgroup as u64,
        ),
        row(
            "max_compute_workgroup_size_x",
            need.max_compute_workgroup_size_x as u64,
            offered.max_compute_workgroup_size_x as u64,
        ),
        row(
            "max_compute_workgroups_per_dimension",
            need.max_compute_workgroups_per_dimension as u64,
            offered.max_compute_workgroups_per_dimension as u64,
        ),
        row(
            "max_storage_buffer_binding_size",
            need.max_storage_buffer_binding_size,
            offered.max_storage_buffer_binding_size,
        ),
        row("max_buffer_size", need.max_buffer_size, offered.max_buffer_size),
        row("max_texture_dimension_2d", need.max_texture_dimension_2d as u64, offered.max_texture_dimension_2d as u64),
        row(
            "max_uniform_buffer_binding_size",
            need.max_uniform_buffer_binding_size,
            offered.max_uniform_buffer_binding_size,
        ),
    ]
}

/// An error naming every limit of `offered` below what odgpu needs, None where all suffice.
fn below_baseline(adapter: &str, offered: &wgpu::Limits) -> Option<String> {
    let short: Vec<String> = limit_needs(offered)
        .into_iter()
        .filter(|l| l.offered < l.needed)
        .map(|l| format!("{} is {} (odgpu needs {})", l.name, l.offered, l.needed))
        .collect();
    (!short.is_empty()).then(|| {
        format!(
            "adapter '{adapter}' is below the WebGPU baseline odgpu's kernels are written for: {}",
            short.join("; ")
        )
    })
}

/// What compiling one pipeline cost: the driver's time to create it and run its first dispatch
/// (lavapipe compiles at the first dispatch, SwiftShader at creation), and the most resident
/// memory above the start the process took meanwhile (None where /proc does not say).
#[derive(Clone, Debug)]
pub struct CompileStat {
    pub entry: &'static str,
    pub variant: String,
    pub seconds: f64,
    pub peak_bytes: Option<u64>,
}

/// The guard zones' state and the canary their fills copy from.
struct Guard {
    state: SharedGuard,
    canary: wgpu::Buffer,
}

/// What the host has asked of the device: kernel dispatches, queue submits, host-to-device
/// writes, device-to-host readbacks, and blocking waits for the device (each readback is one).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HostCounts {
    pub dispatches: u64,
    pub submits: u64,
    pub writes: u64,
    pub readbacks: u64,
    pub waits: u64,
}

impl HostCounts {
    /// The counts accrued since `earlier`.
    pub fn since(&self, earlier: &HostCounts) -> HostCounts {
        HostCounts {
            dispatches: self.dispatches - earlier.dispatches,
            submits: self.submits - earlier.submits,
            writes: self.writes - earlier.writes,
            readbacks: self.readbacks - earlier.readbacks,
            waits: self.waits - earlier.waits,
        }
    }
}

/// How a resource is bound: a storage buffer read-only or read-write, or an rgba32float
/// texture read with textureLoad or written as a storage texture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    ReadWrite,
    TextureRead,
    TextureWrite,
}

pub enum Resource<'a> {
    Buffer { buffer: &'a wgpu::Buffer, size: u64 },
    Texture(&'a wgpu::TextureView),
}

/// One bound resource in a dispatch.
pub struct Bind<'a> {
    /// Binding number in group 0 (0 is the uniform parameters).
    pub binding: u32,
    pub resource: Resource<'a>,
    pub access: Access,
}

/// What the chosen adapter is and what it can do; printed by `odgpu info`.
#[derive(Clone, Debug)]
pub struct AdapterReport {
    pub index: usize,
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    pub subgroup_min_size: u32,
    pub subgroup_max_size: u32,
}

/// Optional features that odgpu uses when the adapter has them.
#[derive(Clone, Copy, Debug, Default)]
pub struct FeaturesInUse {
    pub subgroups: bool,
    pub timestamps: bool,
    /// Reported only: no kernel uses f16 yet.
    pub f16_available: bool,
}

/// queue.write_buffer stages every write in a buffer of its own, freed when the device has
/// finished the submission that carries it; past this many bytes written `write` waits for that,
/// so that loading a model does not interleave its weights' buffers with ~100 MiB of staging
/// holes in the allocator's memory blocks (which lavapipe keeps resident).
const WRITE_STAGING_BYTES: u64 = 16 << 20;

/// The default of `band_bytes`. vits at 518x518 on lavapipe: the head's last stage (two 34 MB
/// maps) and its 296x296 stage (path_1, 22 MB) run in 9 and 6 bands; against 8 MiB bands (5 and
/// 3) the process peaks 13 MB lower (543 against 556 MB) for 3 % more head time (1.15 against
/// 1.11 s); 2 MiB bands: 537 MB, 8 % more.
const DEFAULT_BAND_BYTES: u64 = 4 << 20;

struct Recorder {
    encoder: Option<wgpu::CommandEncoder>,
    pass: Option<wgpu::ComputePass<'static>>,
    /// Next free byte in the uniform ring for this submission.
    uniform_cursor: u64,
    dispatches: u32,
    /// Bytes written through queue.write_buffer since the device last finished its work.
    staged_write_bytes: u64,
}

/// The GPU: device, queue, pipeline cache, buffer pool and the command recorder.
///
/// Kernel launches are recorded into one open compute pass and submitted in batches, so that the
/// per-dispatch cost stays at the few microseconds a dispatch costs on lavapipe. Uploads and
/// readbacks flush the batch first, so the host always sees the stream in program order.
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pub report: AdapterReport,
    /// The limits the device was opened with, which wgpu holds odgpu to.
    pub limits: wgpu::Limits,
    /// Everything the adapter offers (`limits` is these or the WebGPU defaults).
    pub adapter_limits: wgpu::Limits,
    pub features: FeaturesInUse,
    /// Subgroup size the subgroup kernels are specialised for; `None` where subgroups are off or
    /// the adapter's size is not fixed (then the portable kernels run).
    pub subgroup_size: Option<u32>,
    /// The format of the staging textures (`gpu::precision`).
    pub precision: Precision,
    /// The tiles the kernels run at: the plan for this adapter and its tuning file (`crate::tiles`).
    pub tiles: Tiles,
    /// The device as a tuning file names it.
    pub identity: DeviceIdentity,
    pipelines: RefCell<HashMap<KernelKey, Rc<Pipeline>>>,
    layouts: RefCell<HashMap<Vec<(u32, Access)>, Rc<wgpu::BindGroupLayout>>>,
    pub(crate) pool: Rc<RefCell<BufferPool>>,
    pub(crate) textures: Rc<RefCell<TexturePool>>,
    uniform_ring: wgpu::Buffer,
    uniform_align: u64,
    recorder: RefCell<Recorder>,
    binding_limit: Cell<Option<u64>>,
    band_budget: Cell<u64>,
    /// What the host has asked of the device so far.
    counts: Cell<HostCounts>,
    /// Per-entry-point (count, seconds) while profiling: every dispatch waited for on its own.
    profile: RefCell<Option<HashMap<&'static str, (u32, f64)>>>,
    /// The first error the device reported (out of memory, validation), returned by the next
    /// `sync`: wgpu's default handler would panic instead.
    device_error: std::sync::Arc<std::sync::Mutex<Option<String>>>,
    /// Guard zones after every tensor, where the device was opened with them.
    guard: Option<Guard>,
    /// Whether each new pipeline's compile is measured (and reported on stderr as it happens).
    compile_watch: Cell<bool>,
    compiles: RefCell<Vec<CompileStat>>,
}

struct Pipeline {
    pipeline: wgpu::ComputePipeline,
    layout: Rc<wgpu::BindGroupLayout>,
}

const UNIFORM_RING_BYTES: u64 = 1 << 20;
/// Submit after this many recorded dispatches so the device starts while the host records.
const DISPATCHES_PER_SUBMIT: u32 = 256;

/// Switches off Mesa's implicit Vulkan layer `VK_LAYER_MESA_device_select` for this process.
/// To choose a default GPU the layer connects to a Wayland display, and where there is none (a
/// headless robot, CI, ssh) libwayland prints "error: XDG_RUNTIME_DIR is invalid or not set in
/// the environment." twice per Vulkan instance, which looks like odgpu failing. odgpu picks its
/// adapter itself (`--adapter`), so it sets the switch the layer's manifest declares,
/// `NODEVICE_SELECT=1`; a user who set that switch, or asks the layer for a device with
/// `MESA_VK_DEVICE_SELECT`, keeps the layer. Driver warnings are untouched.
///
/// It sets an environment variable, so call it first thing in `main`, before any thread starts.
pub fn disable_device_select_layer() {
    if std::env::var_os("NODEVICE_SELECT").is_none() && std::env::var_os("MESA_VK_DEVICE_SELECT").is_none() {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

/// The process's one instance, made on first use and never dropped. A new one per device made
/// lavapipe build a new screen (its own threads, shader cache and JIT) for every device the
/// kernel tests open, one per test, and destroying one (a device refused before it was made)
/// while another thread compiled on its own device crashed the process.
fn instance() -> wgpu::Instance {
    static INSTANCE: std::sync::OnceLock<wgpu::Instance> = std::sync::OnceLock::new();
    INSTANCE.get_or_init(new_instance).clone()
}

fn new_instance() -> wgpu::Instance {
    // Vulkan first (every Linux GPU and lavapipe), Metal and DX12 where they are the native API.
    // GL is left out: on llvmpipe it shadows the Vulkan device and has no compute subgroups.
    let backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::from_env().unwrap_or(backends);
    // No shader debug info unless WGPU_DEBUG=1 asks for it: naga then names WGSL as the SPIR-V
    // source language, which Debian 12's validation layer (1.3.239) rejects as invalid SPIR-V in
    // every shader; the validation itself (debug builds, WGPU_VALIDATION=1) is unaffected.
    if std::env::var_os("WGPU_DEBUG").is_none() {
        desc.flags.remove(wgpu::InstanceFlags::DEBUG);
    }
    wgpu::Instance::new(desc)
}

fn describe(index: usize, info: &wgpu::AdapterInfo) -> AdapterReport {
    AdapterReport {
        index,
        name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: info.driver.clone(),
        driver_info: info.driver_info.clone(),
        subgroup_min_size: info.subgroup_min_size,
        subgroup_max_size: info.subgroup_max_size,
    }
}

/// Every adapter the instance finds, in the order `--adapter N` indexes them.
pub fn list_adapters() -> Vec<AdapterReport> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .enumerate()
        .map(|(i, a)| describe(i, &a.get_info()))
        .collect()
}

fn no_adapter_message(found: &[AdapterReport], wanted: Option<&str>) -> String {
    let mut msg = match wanted {
        Some(w) => format!("no GPU adapter matches '{w}' (from --adapter or {ADAPTER_ENV})."),
        None => "no usable GPU adapter was found.".to_string(),
    };
    if found.is_empty() {
        msg.push_str(
            " No adapter at all: install a Vulkan driver (on Debian/Ubuntu without a GPU, \
             `apt-get install mesa-vulkan-drivers` gives the lavapipe CPU device).",
        );
    } else {
        msg.push_str(" Adapters found:");
        for a in found {
            msg.push_str(&format!("\n  [{}] {} ({}, {})", a.index, a.name, a.backend, a.device_type));
        }
    }
    msg
}

/// The adapters of the best kind found (discrete GPUs, else integrated ones, else virtual, else
/// CPU devices; never OpenGL), in index order.
fn best_of(infos: &[wgpu::AdapterInfo]) -> Vec<usize> {
    let kind = |t: wgpu::DeviceType| match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    let usable: Vec<usize> = (0..infos.len()).filter(|&i| infos[i].backend != wgpu::Backend::Gl).collect();
    let Some(best) = usable.iter().map(|&i| kind(infos[i].device_type)).min() else {
        return Vec::new();
    };
    usable.into_iter().filter(|&i| kind(infos[i].device_type) == best).collect()
}

impl Gpu {
    /// The adapter of the process with node-local rank `local_rank` among several on one machine
    /// (MPI): `wanted` (--adapter or `ODGPU_ADAPTER`, which a launcher may set per rank) when
    /// given, else the `local_rank`-th of the best adapters, round-robin, so ranks spread over a
    /// machine's GPUs (several ranks share a GPU, or lavapipe, when there are fewer).
    pub fn for_rank(wanted: Option<&str>, local_rank: usize, options: &DeviceOptions) -> Result<Gpu> {
        let wanted =
            wanted.map(str::to_string).or_else(|| std::env::var(ADAPTER_ENV).ok()).filter(|s| !s.trim().is_empty());
        if wanted.is_some() {
            return Gpu::with_options(wanted.as_deref(), options);
        }
        let infos: Vec<wgpu::AdapterInfo> = pollster::block_on(instance().enumerate_adapters(wgpu::Backends::all()))
            .iter()
            .map(|a| a.get_info())
            .collect();
        let best = best_of(&infos);
        match best.get(local_rank % best.len().max(1)) {
            Some(i) => Gpu::with_options(Some(&i.to_string()), options),
            None => Gpu::with_options(None, options),
        }
    }

    /// Opens the adapter named by `ODGPU_ADAPTER`, or the best one found (a discrete GPU before an
    /// integrated one before a CPU device).
    pub fn new() -> Result<Gpu> {
        let wanted = std::env::var(ADAPTER_ENV).ok().filter(|s| !s.trim().is_empty());
        Gpu::with_adapter(wanted.as_deref())
    }

    /// Opens the adapter `wanted` as the environment asks (`DeviceOptions::from_env`).
    pub fn with_adapter(wanted: Option<&str>) -> Result<Gpu> {
        Gpu::with_options(wanted, &DeviceOptions::from_env()?)
    }

    /// Opens the adapter `wanted` as `options` say.
    pub fn with_options(wanted: Option<&str>, options: &DeviceOptions) -> Result<Gpu> {
        // One device is opened at a time in a process: the Khronos validation layer (Debian's
        // 1.3.239) crashed on a null dispatch pointer in a new device's first command while
        // another thread was opening its own device (the tests open one per thread).
        static OPENING: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _one_at_a_time = OPENING.lock().unwrap_or_else(|e| e.into_inner());
        let allow_subgroups = options.subgroups;
        let inst = instance();
        let adapters = pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
        let reports: Vec<AdapterReport> =
            adapters.iter().enumerate().map(|(i, a)| describe(i, &a.get_info())).collect();
        let chosen = match wanted {
            Some(w) => {
                let w = w.trim();
                let by_index = w.parse::<usize>().ok().filter(|&i| i < adapters.len());
                by_index.or_else(|| {
                    let lw = w.to_lowercase();
                    reports.iter().position(|r| r.name.to_lowercase().contains(&lw))
                })
            }
            None => best_of(&adapters.iter().map(|a| a.get_info()).collect::<Vec<_>>()).first().copied(),
        };
        let Some(index) = chosen else {
            bail!(no_adapter_message(&reports, wanted));
        };
        let adapter = &adapters[index];
        let info = adapter.get_info();
        let offered = adapter.limits();
        if let Some(e) = below_baseline(&info.name, &offered) {
            bail!(e);
        }
        let available = adapter.features();
        let mut features = wgpu::Features::empty();
        let subgroups = available.contains(wgpu::Features::SUBGROUP) && allow_subgroups;
        if subgroups {
            features |= wgpu::Features::SUBGROUP;
        }
        // Refused before a device is opened. (Dropping a lavapipe device while another thread
        // compiled on its own crashed the test process, SIGSEGV, when each device had its own
        // instance: the instance took lavapipe's screen with it. There is one instance now.)
        let fixed_subgroup = info.subgroup_min_size == info.subgroup_max_size;
        let subgroup_size =
            (subgroups && fixed_subgroup && info.subgroup_min_size >= 4).then_some(info.subgroup_min_size);
        if options.require_subgroups && subgroup_size.is_none() {
            bail!(
                "{KERNELS_ENV}=subgroup, but adapter '{}' has no fixed subgroup size (it reports {}..{}); \
                 use {KERNELS_ENV}=auto or portable",
                info.name,
                info.subgroup_min_size,
                info.subgroup_max_size
            );
        }
        let timestamps = available.contains(wgpu::Features::TIMESTAMP_QUERY);
        if timestamps {
            features |= wgpu::Features::TIMESTAMP_QUERY;
        }
        // Everything the adapter has by default: the WebGPU defaults (256 MiB buffers, 8 storage
        // buffers per stage, 16 KiB of workgroup memory) are far below a desktop device's.
        let limits = match options.limits {
            LimitsChoice::Adapter => offered.clone(),
            LimitsChoice::WebGpu => wgpu::Limits::default(),
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("odgpu"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .with_context(|| format!("opening device on adapter '{}'", info.name))?;
        let device_error = std::sync::Arc::new(std::sync::Mutex::new(None));
        let slot = device_error.clone();
        device.on_uncaptured_error(std::sync::Arc::new(move |e: wgpu::Error| {
            let message = match &e {
                wgpu::Error::OutOfMemory { .. } => "the GPU ran out of memory (a smaller --micro-batch, --crop or \
                     --input-size needs less)"
                    .to_string(),
                other => format!("the GPU reported an error: {other}"),
            };
            if let Ok(mut first) = slot.lock() {
                first.get_or_insert(message);
            }
        }));
        // What the device holds odgpu to: the limits asked for.
        let limits = device.limits();
        let guard = options.guard.then(|| Guard {
            state: SharedGuard::default(),
            canary: {
                let b = device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("guard canary"),
                    size: GUARD_BYTES,
                    usage: wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                queue.write_buffer(&b, 0, &guard::canary_bytes());
                b
            },
        });
        let identity = DeviceIdentity {
            name: info.name.clone(),
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
            backend: format!("{:?}", info.backend),
            vendor: info.vendor,
            device: info.device,
            subgroup_size,
        };
        // Read here, reported by the caller (`Tiles::tuning_status`): opening a device prints nothing.
        let (tuned, tuning_status) = crate::tiles::load_for(&identity, subgroup_size, &tile_limits(&limits));
        let trace = options.pool_trace.as_deref().map(PoolTrace::create).transpose()?;
        if let Some(t) = &trace {
            t.line(format_args!("texel_bytes {}", options.precision.texel_bytes()));
        }
        let uniform_align = limits.min_uniform_buffer_offset_alignment as u64;
        let uniform_ring = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("uniform ring"),
            size: UNIFORM_RING_BYTES,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(Gpu {
            report: describe(index, &info),
            features: FeaturesInUse {
                subgroups,
                timestamps,
                f16_available: available.contains(wgpu::Features::SHADER_F16),
            },
            subgroup_size,
            adapter_limits: offered,
            tiles: Tiles::new(KernelPlan::for_adapter(&info.name, &info.driver, subgroup_size), tuned, tuning_status),
            precision: options.precision,
            identity,
            limits,
            pipelines: RefCell::new(HashMap::new()),
            layouts: RefCell::new(HashMap::new()),
            pool: Rc::new(RefCell::new(BufferPool::traced(trace.clone()))),
            textures: Rc::new(RefCell::new(TexturePool::new(options.precision.texel_bytes(), trace))),
            uniform_ring,
            uniform_align,
            recorder: RefCell::new(Recorder {
                encoder: None,
                pass: None,
                uniform_cursor: 0,
                dispatches: 0,
                staged_write_bytes: 0,
            }),
            counts: Cell::new(HostCounts::default()),
            profile: RefCell::new(None),
            device_error,
            guard,
            compile_watch: Cell::new(false),
            compiles: RefCell::new(Vec::new()),
            binding_limit: Cell::new(None),
            band_budget: Cell::new(DEFAULT_BAND_BYTES),
            device,
            queue,
        })
    }

    /// Host-to-device writes plus device-to-host readbacks so far.
    pub fn host_transfers(&self) -> u64 {
        let c = self.counts.get();
        c.writes + c.readbacks
    }

    /// Dispatches, submits, writes, readbacks and waits so far (`bench infer` prints what one
    /// forward pass costs the host).
    pub fn host_counts(&self) -> HostCounts {
        self.counts.get()
    }

    /// Pipelines created so far (each compiled by the driver; on lavapipe each of the unrolled
    /// GEMMs keeps several MB resident, so `bench infer` prints how many a forward pass made).
    pub fn pipeline_count(&self) -> usize {
        self.pipelines.borrow().len()
    }

    /// The keys of the pipelines created so far (the catalog test checks them against
    /// `kernels::catalog`).
    pub fn pipeline_keys(&self) -> Vec<KernelKey> {
        self.pipelines.borrow().keys().cloned().collect()
    }

    /// Pipelines created so far from one shader file (`shaders/<file>.wgsl`).
    pub fn pipeline_count_of(&self, file: &str) -> usize {
        self.pipelines.borrow().keys().filter(|k| k.file == file).count()
    }

    fn count(&self, f: impl FnOnce(&mut HostCounts)) {
        let mut c = self.counts.get();
        f(&mut c);
        self.counts.set(c);
    }

    /// The limits a tile must keep within on this device.
    pub fn tile_limits(&self) -> TileLimits {
        tile_limits(&self.limits)
    }

    /// The kernel family in use, as `odgpu info` and the benchmarks name it.
    pub fn kernel_family(&self) -> String {
        match self.subgroup_size {
            Some(sg) => format!("subgroup ({sg} lanes)"),
            None => "portable (workgroup-memory tiles)".to_string(),
        }
    }

    /// Largest number of bytes one storage binding may cover on this device.
    pub fn max_binding_bytes(&self) -> u64 {
        let device = self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size);
        self.binding_limit.get().map_or(device, |l| l.min(device))
    }

    /// Lowers the binding limit odgpu plans with (None: the device's). Tests use it to run the
    /// code paths of a small device, such as banded inference, at small sizes.
    pub fn set_binding_limit(&self, bytes: Option<u64>) {
        self.binding_limit.set(bytes);
    }

    /// Bytes one map of the depth head's last two stages (path_1 and the full-resolution tail)
    /// may take where nothing records; larger ones run in bands of rows (never more than one
    /// binding).
    pub fn band_bytes(&self) -> u64 {
        self.band_budget.get().min(self.max_binding_bytes())
    }

    /// Bytes in wgpu's allocations and in the memory blocks its allocator reserved for them
    /// (on lavapipe, host memory the process keeps resident once touched), where the backend
    /// reports them.
    pub fn allocator_bytes(&self) -> Option<(u64, u64)> {
        let r = self.device.generate_allocator_report()?;
        Some((r.total_allocated_bytes, r.total_reserved_bytes))
    }

    /// Sets `band_bytes` (tests compare a banded head with a whole one).
    pub fn set_band_bytes(&self, bytes: u64) {
        self.band_budget.set(bytes);
    }

    /// A new rgba32float (at f16: rgba16float) texture that kernels read with textureLoad and write as a storage
    /// texture, or that a buffer is copied into (used by the texture pool). Its sides are
    /// `allocated_side`s: at least width x height, never a power of two where that fits.
    pub(crate) fn create_texture(&self, width: u32, height: u32) -> (wgpu::Texture, wgpu::TextureView) {
        let max = self.max_texture_side();
        let texture = self.device.create_texture(&wgpu::TextureDescriptor {
            label: None,
            size: wgpu::Extent3d {
                width: allocated_side(width, max),
                height: allocated_side(height, max),
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: self.precision.texture_format(),
            usage: wgpu::TextureUsages::TEXTURE_BINDING
                | wgpu::TextureUsages::STORAGE_BINDING
                | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        let view = texture.create_view(&Default::default());
        (texture, view)
    }

    /// Largest width or height of a 2-D texture on this device.
    pub fn max_texture_side(&self) -> u32 {
        self.limits.max_texture_dimension_2d
    }

    /// A new storage buffer (used by the pool; everything else asks the pool), with room for a
    /// guard zone after any tensor it may hold where guard zones are on.
    pub(crate) fn create_storage_buffer(&self, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: if self.guard.is_some() { (bytes + GUARD_BYTES).min(self.limits.max_buffer_size) } else { bytes },
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    fn layout_for(&self, access: &[(u32, Access)]) -> Rc<wgpu::BindGroupLayout> {
        if let Some(l) = self.layouts.borrow().get(access) {
            return l.clone();
        }
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for &(binding, a) in access {
            let ty = match a {
                Access::Read | Access::ReadWrite => wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: a == Access::Read },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                Access::TextureRead => wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                Access::TextureWrite => wgpu::BindingType::StorageTexture {
                    access: wgpu::StorageTextureAccess::WriteOnly,
                    format: self.precision.texture_format(),
                    view_dimension: wgpu::TextureViewDimension::D2,
                },
            };
            entries.push(wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty,
                count: None,
            });
        }
        let layout = Rc::new(
            self.device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: None, entries: &entries }),
        );
        self.layouts.borrow_mut().insert(access.to_vec(), layout.clone());
        layout
    }

    fn pipeline(&self, key: &KernelKey, access: &[(u32, Access)]) -> Rc<Pipeline> {
        if let Some(p) = self.pipelines.borrow().get(key) {
            return p.clone();
        }
        let source: ShaderSource = key.source();
        let desc = wgpu::ShaderModuleDescriptor {
            label: Some(key.entry),
            source: wgpu::ShaderSource::Wgsl(self.precision.shader_text(source.text).into()),
        };
        let module = self.device.create_shader_module(desc);
        let layout = self.layout_for(access);
        let pl = self.device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(key.entry),
            layout: Some(&pl),
            module: &module,
            entry_point: Some(key.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &[],
                // The zero-initialisation polyfill is slow (wgpu issue 5508) and no kernel reads
                // workgroup memory before writing it.
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        let p = Rc::new(Pipeline { pipeline, layout });
        self.pipelines.borrow_mut().insert(key.clone(), p.clone());
        p
    }

    /// Records one dispatch of `key` with uniform `params` (binding 0) and `binds` (bindings 1..).
    pub fn dispatch(&self, key: &KernelKey, params: &[u8], binds: &[Bind], groups: [u32; 3]) -> Result<()> {
        let max = self.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            bail!("kernel {}: dispatch {:?} exceeds the device's {} workgroups per dimension", key.entry, groups, max);
        }
        if groups.contains(&0) {
            return Ok(());
        }
        for b in binds {
            if let Resource::Buffer { size, .. } = b.resource {
                if size > self.max_binding_bytes() {
                    bail!(
                        "kernel {}: a {} MiB buffer exceeds this device's {} MiB storage binding limit; \
                         use a smaller input size",
                        key.entry,
                        size >> 20,
                        self.max_binding_bytes() >> 20
                    );
                }
            }
        }
        if let Some(g) = &self.guard {
            for b in binds.iter().filter(|b| b.access == Access::ReadWrite) {
                if let Resource::Buffer { buffer, .. } = b.resource {
                    g.state.borrow_mut().note_writer(buffer, key.entry);
                }
            }
        }
        let access: Vec<(u32, Access)> = binds.iter().map(|b| (b.binding, b.access)).collect();
        let watch = self.compile_watch.get() && !self.pipelines.borrow().contains_key(key);
        let compile = if watch { Some(self.start_compile_watch(key)?) } else { None };
        let pipeline = self.pipeline(key, &access);
        let profiling = self.profile.borrow().is_some();
        if profiling {
            self.sync()?;
        }
        let started = std::time::Instant::now();
        let param_bytes = (params.len() as u64).max(16).next_multiple_of(16);
        let slot = param_bytes.next_multiple_of(self.uniform_align);
        if self.recorder.borrow().uniform_cursor + slot > UNIFORM_RING_BYTES {
            self.flush();
        }
        let mut rec = self.recorder.borrow_mut();
        let offset = rec.uniform_cursor;
        rec.uniform_cursor += slot;
        let mut padded = params.to_vec();
        padded.resize(param_bytes as usize, 0);
        // Ordered before this submission's commands; every dispatch of the submission has its own slot.
        self.queue.write_buffer(&self.uniform_ring, offset, &padded);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.uniform_ring,
                offset,
                size: wgpu::BufferSize::new(param_bytes),
            }),
        }];
        for b in binds {
            let resource = match b.resource {
                Resource::Buffer { buffer, size } => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer,
                    offset: 0,
                    size: wgpu::BufferSize::new(size.max(4)),
                }),
                Resource::Texture(view) => wgpu::BindingResource::TextureView(view),
            };
            entries.push(wgpu::BindGroupEntry { binding: b.binding, resource });
        }
        let bind_group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipeline.layout,
            entries: &entries,
        });
        if rec.encoder.is_none() {
            rec.encoder = Some(self.device.create_command_encoder(&Default::default()));
        }
        if rec.pass.is_none() {
            let enc = rec.encoder.as_mut().unwrap();
            let pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
            rec.pass = Some(pass.forget_lifetime());
        }
        let pass = rec.pass.as_mut().unwrap();
        pass.set_pipeline(&pipeline.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        rec.dispatches += 1;
        self.count(|c| c.dispatches += 1);
        let full = rec.dispatches >= DISPATCHES_PER_SUBMIT;
        drop(rec);
        if full {
            self.flush();
        }
        if let Some(started) = compile {
            self.finish_compile_watch(key, started)?;
        }
        if profiling {
            self.sync()?;
            let secs = started.elapsed().as_secs_f64();
            if let Some(p) = self.profile.borrow_mut().as_mut() {
                let e = p.entry(key.entry).or_insert((0, 0.0));
                e.0 += 1;
                e.1 += secs;
            }
        }
        Ok(())
    }

    /// Measures (or stops measuring) each new pipeline's compile: the time to create it and run
    /// its first dispatch, waited for alone, and the peak resident memory meanwhile. Each is
    /// reported on stderr as it happens, the kernel's name before the compile starts, so that a
    /// driver that runs out of memory on one shows which.
    pub fn set_compile_watch(&self, on: bool) {
        self.compile_watch.set(on);
    }

    /// The compiles measured so far, in order.
    pub fn compiles(&self) -> Vec<CompileStat> {
        self.compiles.borrow().clone()
    }

    fn start_compile_watch(&self, key: &KernelKey) -> Result<(std::time::Instant, Option<super::rss::RssWatch>)> {
        self.sync()?;
        eprint!("  compiling {} [{}] ... ", key.entry, key.variant());
        Ok((std::time::Instant::now(), super::rss::RssWatch::start()))
    }

    fn finish_compile_watch(
        &self,
        key: &KernelKey,
        (started, rss): (std::time::Instant, Option<super::rss::RssWatch>),
    ) -> Result<()> {
        self.sync()?;
        let stat = CompileStat {
            entry: key.entry,
            variant: key.variant(),
            seconds: started.elapsed().as_secs_f64(),
            peak_bytes: rss.map(|w| w.stop()),
        };
        match stat.peak_bytes {
            Some(b) => eprintln!("{:.2} s, +{} MB resident", stat.seconds, b >> 20),
            None => eprintln!("{:.2} s", stat.seconds),
        }
        self.compiles.borrow_mut().push(stat);
        Ok(())
    }

    /// Starts (or stops and clears) per-kernel profiling: each dispatch is then submitted and
    /// waited for alone, so the totals are exact per kernel but the whole runs slower.
    pub fn set_profiling(&self, on: bool) {
        self.profile.replace(on.then(HashMap::new));
        self.tiles.watch_tiles(on);
    }

    /// (entry point, dispatches, seconds) since profiling started, slowest first.
    pub fn profile(&self) -> Vec<(&'static str, u32, f64)> {
        let mut v: Vec<_> =
            self.profile.borrow().iter().flat_map(|p| p.iter().map(|(k, (n, s))| (*k, *n, *s))).collect();
        v.sort_by(|a, b| b.2.total_cmp(&a.2));
        v
    }

    /// Submits everything recorded so far.
    pub fn flush(&self) {
        let mut rec = self.recorder.borrow_mut();
        rec.pass = None;
        if let Some(enc) = rec.encoder.take() {
            self.queue.submit([enc.finish()]);
            self.count(|c| c.submits += 1);
        }
        rec.uniform_cursor = 0;
        rec.dispatches = 0;
    }

    /// Blocks until the device has finished all submitted work.
    pub fn sync(&self) -> Result<()> {
        self.record_retired_guard_zones();
        self.flush();
        self.count(|c| c.waits += 1);
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| anyhow!("waiting for the GPU: {e}"))?;
        self.recorder.borrow_mut().staged_write_bytes = 0;
        if let Some(e) = self.device_error.lock().ok().and_then(|mut first| first.take()) {
            bail!("{e}");
        }
        if let Some(e) = crate::logging::take_validation_error() {
            bail!("the Vulkan validation layer reported an error: {e}");
        }
        self.check_copied_guard_zones()
    }

    /// The guard zones' shared state, where the device has them.
    pub(crate) fn guard_state(&self) -> Option<SharedGuard> {
        self.guard.as_ref().map(|g| g.state.clone())
    }

    /// Records a fill of the guard zone at `start` in `buffer` with the canary (a tensor was
    /// made there), after the copies of the zones retired so far: the buffer may be one of them.
    pub(crate) fn fill_guard_zone(&self, buffer: &wgpu::Buffer, start: u64) {
        let Some(g) = &self.guard else { return };
        self.record_retired_guard_zones();
        let mut rec = self.recorder.borrow_mut();
        rec.pass = None;
        let enc = rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()));
        enc.copy_buffer_to_buffer(&g.canary, 0, buffer, start, Some(GUARD_BYTES));
    }

    /// An error where `zone_bytes`, read back from `buffer`'s guard zone, is not all canary.
    pub(crate) fn check_guard_zone(&self, buffer: &wgpu::Buffer, zone: &Zone, zone_bytes: &[u8]) -> Result<()> {
        let Some(g) = &self.guard else { return Ok(()) };
        let state = g.state.borrow();
        let writers = state.writers.get(buffer).map_or(&[][..], |w| w.as_slice());
        match guard::breach(zone, writers, zone_bytes) {
            Some(e) => bail!("{e}"),
            None => Ok(()),
        }
    }

    /// Records copies of the retired tensors' zones into readback buffers, for the next sync.
    fn record_retired_guard_zones(&self) {
        let Some(g) = &self.guard else { return };
        let mut state = g.state.borrow_mut();
        if state.retired.is_empty() {
            return;
        }
        let mut rec = self.recorder.borrow_mut();
        rec.pass = None;
        let enc = rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()));
        for r in std::mem::take(&mut state.retired) {
            let open = state.copied.last().is_some_and(|c| c.zones.len() < guard::ZONES_PER_READBACK);
            if !open {
                let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("guard zones"),
                    size: GUARD_BYTES * guard::ZONES_PER_READBACK as u64,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                state.copied.push(guard::Copied { staging, zones: Vec::new() });
            }
            let c = state.copied.last_mut().expect("a readback buffer");
            let at = c.zones.len() as u64 * GUARD_BYTES;
            enc.copy_buffer_to_buffer(&r.buffer, r.zone.start, &c.staging, at, Some(GUARD_BYTES));
            c.zones.push(r);
        }
    }

    /// Reads back the zones copied so far and checks them (the device is idle: the end of
    /// `sync`). The first breach is the error.
    fn check_copied_guard_zones(&self) -> Result<()> {
        let Some(g) = &self.guard else { return Ok(()) };
        let copied = std::mem::take(&mut g.state.borrow_mut().copied);
        for c in &copied {
            c.staging.map_async(wgpu::MapMode::Read, .., |_| ());
        }
        if copied.is_empty() {
            return Ok(());
        }
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| anyhow!("waiting for the GPU: {e}"))?;
        for c in &copied {
            let view = c.staging.get_mapped_range(..).map_err(|e| anyhow!("reading the guard zones: {e:?}"))?;
            for (i, r) in c.zones.iter().enumerate() {
                let at = i * GUARD_BYTES as usize;
                if let Some(e) = guard::breach(&r.zone, &r.writers, &view[at..at + GUARD_BYTES as usize]) {
                    bail!("{e}");
                }
            }
        }
        Ok(())
    }

    /// Makes the device report a validation error (a buffer with a usage the device does not
    /// allow), for the test that such errors come back from `sync` as errors, not panics.
    #[doc(hidden)]
    pub fn provoke_device_error(&self) {
        let _invalid = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("invalid on purpose"),
            size: 16,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
    }

    /// Writes `data` at the start of `buffer`, after all work recorded so far.
    pub(crate) fn write(&self, buffer: &wgpu::Buffer, data: &[u8]) {
        // queue.write_buffer lands before the commands of the next submission: flush what is
        // recorded so that earlier readers of a recycled buffer see its old contents.
        self.flush();
        self.count(|c| c.writes += 1);
        self.queue.write_buffer(buffer, 0, data);
        let staged = {
            let mut rec = self.recorder.borrow_mut();
            rec.staged_write_bytes += data.len() as u64;
            rec.staged_write_bytes
        };
        if staged > WRITE_STAGING_BYTES {
            // Submits the pending writes and waits, which frees their staging; a device error
            // here comes back from the next `sync`, as every device error does.
            self.queue.submit([]);
            self.count(|c| c.waits += 1);
            let _ = self.device.poll(wgpu::PollType::Wait { submission_index: None, timeout: None });
            self.recorder.borrow_mut().staged_write_bytes = 0;
        }
    }

    /// Records a fill of `bytes` bytes with zeros.
    pub(crate) fn clear(&self, buffer: &wgpu::Buffer, bytes: u64) {
        let mut rec = self.recorder.borrow_mut();
        rec.pass = None;
        let enc = rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()));
        enc.clear_buffer(buffer, 0, Some(bytes.next_multiple_of(4)));
    }

    /// Records a copy of `bytes` bytes between two storage buffers.
    pub(crate) fn copy(&self, src: &wgpu::Buffer, dst: &wgpu::Buffer, bytes: u64) {
        self.copy_region(src, 0, dst, 0, bytes);
    }

    /// Records a copy of `bytes` bytes from `src` at `src_offset` to `dst` at `dst_offset`
    /// (offsets and size multiples of 4).
    pub(crate) fn copy_region(
        &self,
        src: &wgpu::Buffer,
        src_offset: u64,
        dst: &wgpu::Buffer,
        dst_offset: u64,
        bytes: u64,
    ) {
        let mut rec = self.recorder.borrow_mut();
        rec.pass = None;
        let enc = rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()));
        enc.copy_buffer_to_buffer(src, src_offset, dst, dst_offset, Some(bytes));
    }

    /// Records a copy of `buffer`'s first width x height texels (rows of `width` vec4s, `width`
    /// a multiple of 16: wgpu copies rows of multiples of 256 bytes) into `texture`.
    pub(crate) fn copy_buffer_rows_to_texture(
        &self,
        buffer: &wgpu::Buffer,
        texture: &wgpu::Texture,
        width: u32,
        height: u32,
    ) {
        debug_assert!(width.is_multiple_of(16));
        let mut rec = self.recorder.borrow_mut();
        rec.pass = None;
        let enc = rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()));
        enc.copy_buffer_to_texture(
            wgpu::TexelCopyBufferInfo {
                buffer,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(width * 16),
                    rows_per_image: Some(height),
                },
            },
            wgpu::TexelCopyTextureInfo {
                texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
        );
    }

    /// Reads `bytes` bytes from the start of `buffer` (waits for all recorded work).
    pub(crate) fn read(&self, buffer: &wgpu::Buffer, bytes: u64) -> Result<Vec<u8>> {
        self.count(|c| c.readbacks += 1);
        let size = bytes.next_multiple_of(4).max(4);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        {
            let mut rec = self.recorder.borrow_mut();
            rec.pass = None;
            let enc = rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()));
            enc.copy_buffer_to_buffer(buffer, 0, &staging, 0, Some(size));
        }
        self.flush();
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.sync()?;
        rx.recv()
            .map_err(|_| anyhow!("readback callback was dropped"))?
            .map_err(|e| anyhow!("mapping a readback buffer: {e}"))?;
        let view = staging.get_mapped_range(..).map_err(|e| anyhow!("reading a mapped buffer: {e:?}"))?;
        let mut out = view.to_vec();
        drop(view);
        staging.unmap();
        out.truncate(bytes as usize);
        Ok(out)
    }

    /// Runs `work` between two GPU timestamps and returns the device time in seconds, or the host
    /// wall time around a full sync where the adapter has no timestamp queries.
    pub fn time<F: FnOnce() -> Result<()>>(&self, work: F) -> Result<f64> {
        self.sync()?;
        if !self.features.timestamps {
            let t = std::time::Instant::now();
            work()?;
            self.sync()?;
            return Ok(t.elapsed().as_secs_f64());
        }
        let set = self.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: None,
            ty: wgpu::QueryType::Timestamp,
            count: 2,
        });
        let resolve = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: 16,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        self.timestamp_pass(&set, 0);
        work()?;
        self.timestamp_pass(&set, 1);
        {
            let mut rec = self.recorder.borrow_mut();
            rec.pass = None;
            let enc = rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()));
            enc.resolve_query_set(&set, 0..2, &resolve, 0);
        }
        let bytes = self.read(&resolve, 16)?;
        let t: &[u64] = bytemuck::cast_slice(&bytes);
        let period = self.queue.get_timestamp_period() as f64;
        Ok(t[1].saturating_sub(t[0]) as f64 * period * 1e-9)
    }

    /// An empty compute pass whose only job is to write timestamp `index` (timestamp writes on
    /// pass boundaries need only TIMESTAMP_QUERY, not the inside-pass feature).
    fn timestamp_pass(&self, set: &wgpu::QuerySet, index: u32) {
        let mut rec = self.recorder.borrow_mut();
        rec.pass = None;
        let enc = rec.encoder.get_or_insert_with(|| self.device.create_command_encoder(&Default::default()));
        let pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: None,
            timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                query_set: set,
                beginning_of_pass_write_index: Some(index),
                end_of_pass_write_index: None,
            }),
        });
        drop(pass);
    }
}

/// The tile limits of a device opened with `limits`.
fn tile_limits(limits: &wgpu::Limits) -> TileLimits {
    TileLimits {
        workgroup_storage_bytes: limits.max_compute_workgroup_storage_size,
        invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
        workgroup_side: limits.max_compute_workgroup_size_x.min(limits.max_compute_workgroup_size_y),
    }
}

/// The side a texture asked for with `side` texels is allocated with: the next side that is not
/// a power of two where one fits (1 -> 3, 2 -> 3, 16 -> 17). llvmpipe compiles a pipeline once
/// for each mix of power-of-two and other sides among the textures bound to it (its sampler and
/// image state records both), and for the unrolled GEMMs each such variant costs 0.2-8 s of LLVM
/// and 5-150 MB that stay resident. Kernels address the texels asked for and never read the
/// extra column or row; the two that bound a loop or a store by `textureDimensions` write zeros
/// there.
fn allocated_side(side: u32, max: u32) -> u32 {
    let mut s = side;
    while s.is_power_of_two() && s < max {
        s += 1;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::{allocated_side, tile_limits, TileLimits};

    #[test]
    fn the_tiles_webgpu_limits_are_wgpus_defaults() {
        assert_eq!(tile_limits(&wgpu::Limits::default()), TileLimits::WEBGPU);
    }

    #[test]
    fn no_allocated_texture_side_is_a_power_of_two_where_a_larger_one_fits() {
        let max = 16384;
        for (asked, allocated) in [(1, 3), (2, 3), (3, 3), (4, 5), (16, 17), (96, 96), (1369, 1369), (4096, 4097)] {
            assert_eq!(allocated_side(asked, max), allocated, "a side of {asked}");
        }
        assert_eq!(allocated_side(max, max), max, "the largest side has no larger one");
        for side in 1..3000 {
            let a = allocated_side(side, max);
            assert!(a >= side && a <= side + 2 && !a.is_power_of_two(), "{side} -> {a}");
        }
    }
}
