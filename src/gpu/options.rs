//! How a device is opened: the environment's and the command line's choices of adapter, kernel
//! family, limits, guard zones, precision and pool trace.

use anyhow::{bail, Context, Result};

use super::guard;
use super::precision::Precision;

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
    /// The most device memory odgpu's buffers and textures may hold (`ODGPU_GPU_MEMORY`,
    /// `gpu::memory`).
    pub memory_budget: Option<u64>,
    /// Destroy the device after this many dispatches (`ODGPU_LOSE_DEVICE_AFTER`, a test hook:
    /// `gpu::lost`).
    pub lose_after: Option<u64>,
}

impl DeviceOptions {
    /// What the environment asks for: `ODGPU_KERNELS` the family, `ODGPU_LIMITS` the limits and
    /// `ODGPU_GUARD` the guard zones, `ODGPU_POOL_TRACE` the pools' trace, `ODGPU_GPU_MEMORY` the
    /// memory budget.
    pub fn from_env() -> Result<DeviceOptions> {
        let family = KernelChoice::from_env()?;
        Ok(DeviceOptions {
            subgroups: family != KernelChoice::Portable,
            require_subgroups: family == KernelChoice::Subgroup,
            limits: LimitsChoice::from_env()?,
            guard: guard::guard_from_env()?,
            precision: Precision::F32,
            pool_trace: std::env::var_os("ODGPU_POOL_TRACE").filter(|p| !p.is_empty()).map(Into::into),
            memory_budget: super::memory::budget_from_env()?,
            lose_after: super::lost::lose_after_from_env()?,
        })
    }
}
