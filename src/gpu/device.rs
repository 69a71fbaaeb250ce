//! The GPU: opening the device on the chosen adapter with its features and limits, and what the
//! open device is (its limits, kernel family and memory budgets). Recording, transfers, the
//! pipeline cache, profiling and guard zones are each in a file of their own beside this one.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::rc::Rc;

use anyhow::{bail, Context, Result};

use super::adapter::{best_of, choose_adapter, describe, instance, AdapterReport};
use super::guard::{self, Guard, SharedGuard, GUARD_BYTES};
use super::limits::{below_baseline, tile_limits};
use super::options::{DeviceOptions, LimitsChoice, ADAPTER_ENV, KERNELS_ENV};
use super::pipelines::Pipeline;
use super::pool::BufferPool;
use super::pool_trace::PoolTrace;
use super::precision::Precision;
use super::profile::CompileStat;
use super::recorder::{Access, HostCounts, Recorder, UNIFORM_RING_BYTES};
use super::shaders::KernelKey;
use super::texture::TexturePool;
use crate::tiles::{DeviceIdentity, KernelPlan, TileLimits, Tiles};

/// Optional features that odgpu uses when the adapter has them.
#[derive(Clone, Copy, Debug, Default)]
pub struct FeaturesInUse {
    pub subgroups: bool,
    pub timestamps: bool,
    /// Reported only: no kernel uses f16 yet.
    pub f16_available: bool,
}

/// The default of `band_bytes`. vits at 518x518 on lavapipe: the head's last stage (two 34 MB
/// maps) and its 296x296 stage (path_1, 22 MB) run in 9 and 6 bands; against 8 MiB bands (5 and
/// 3) the process peaks 13 MB lower (543 against 556 MB) for 3 % more head time (1.15 against
/// 1.11 s); 2 MiB bands: 537 MB, 8 % more.
pub(super) const DEFAULT_BAND_BYTES: u64 = 4 << 20;

/// The GPU: device, queue, pipeline cache, buffer pool and the command recorder.
///
/// Kernel launches are recorded into one open compute pass and submitted in batches, so that the
/// per-dispatch cost stays at the few microseconds a dispatch costs on lavapipe. Uploads and
/// readbacks flush the batch first, so the host always sees the stream in program order.
pub struct Gpu {
    pub(super) device: wgpu::Device,
    pub(super) queue: wgpu::Queue,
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
    pub(super) pipelines: RefCell<HashMap<KernelKey, Rc<Pipeline>>>,
    pub(super) layouts: RefCell<HashMap<Vec<(u32, Access)>, Rc<wgpu::BindGroupLayout>>>,
    pub(crate) pool: Rc<RefCell<BufferPool>>,
    pub(crate) textures: Rc<RefCell<TexturePool>>,
    pub(super) uniform_ring: wgpu::Buffer,
    pub(super) uniform_align: u64,
    pub(super) recorder: RefCell<Recorder>,
    pub(super) binding_limit: Cell<Option<u64>>,
    pub(super) band_budget: Cell<u64>,
    /// What the host has asked of the device so far.
    pub(super) counts: Cell<HostCounts>,
    /// Per-entry-point (count, seconds) while profiling: every dispatch waited for on its own.
    pub(super) profile: RefCell<Option<HashMap<&'static str, (u32, f64)>>>,
    /// The first error the device reported (out of memory, validation), returned by the next
    /// `sync`: wgpu's default handler would panic instead.
    pub(super) device_error: std::sync::Arc<std::sync::Mutex<Option<String>>>,
    /// Guard zones after every tensor, where the device was opened with them.
    pub(super) guard: Option<Guard>,
    /// The most bytes the pools may hold on the device (`gpu::memory`).
    pub(super) memory_budget: Option<u64>,
    /// Why the device was lost, once it is (`gpu::lost`).
    pub(super) lost: super::lost::LostSlot,
    /// The test hook's dispatch count (`ODGPU_LOSE_DEVICE_AFTER`).
    pub(super) lose_after: Option<u64>,
    /// Whether each new pipeline's compile is measured (and reported on stderr as it happens).
    pub(super) compile_watch: Cell<bool>,
    pub(super) compiles: RefCell<Vec<CompileStat>>,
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
        let (index, adapter) = choose_adapter(wanted)?;
        let adapter = &adapter;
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
        let lost = super::lost::watch(&device);
        let device_error = std::sync::Arc::new(std::sync::Mutex::new(None));
        let slot = device_error.clone();
        device.on_uncaptured_error(std::sync::Arc::new(move |e: wgpu::Error| {
            let message = match &e {
                wgpu::Error::OutOfMemory { .. } => "the GPU ran out of memory (a smaller --micro-batch, --crop or \
                     --input-size needs less)"
                    .to_string(),
                // Validation's Display is only "Validation Error": the description says what.
                wgpu::Error::Validation { description, .. } => format!("the GPU reported an error: {description}"),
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
            memory_budget: options.memory_budget,
            lost,
            lose_after: options.lose_after,
            compile_watch: Cell::new(false),
            compiles: RefCell::new(Vec::new()),
            binding_limit: Cell::new(None),
            band_budget: Cell::new(DEFAULT_BAND_BYTES),
            device,
            queue,
        })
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

    /// Largest width or height of a 2-D texture on this device.
    pub fn max_texture_side(&self) -> u32 {
        self.limits.max_texture_dimension_2d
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
}
