//! The GPU layer, the only code that calls wgpu (and so the only code its version changes
//! touch): the adapters and the device (`adapter`, `device`, `options`, `limits`), the pipeline
//! cache (`pipelines`), the command recorder (`recorder`), transfers and readback (`transfer`),
//! profiling (`profile`), guard zones (`guard`), and above them tensors, the buffer pool, the
//! staging textures and the shader table.

pub mod adapter;
pub mod device;
pub mod guard;
pub mod limits;
pub mod lost;
pub mod memory;
pub mod options;
pub mod pipelines;
pub mod pool;
pub mod pool_trace;
pub mod precision;
pub mod profile;
pub mod recorder;
pub mod rss;
pub mod shaders;
pub mod tensor;
pub mod texture;
pub mod transfer;

pub use adapter::{disable_device_select_layer, list_adapters, AdapterReport};
pub use device::{FeaturesInUse, Gpu};
pub use limits::{limit_needs, LimitNeed};
pub use lost::LOSE_DEVICE_ENV;
pub use memory::GPU_MEMORY_ENV;
pub use options::{DeviceOptions, KernelChoice, LimitsChoice, WgpuLimits, ADAPTER_ENV, KERNELS_ENV, LIMITS_ENV};
pub use precision::Precision;
pub use profile::CompileStat;
pub use recorder::{Access, Bind, HostCounts, Resource};
pub use shaders::KernelKey;
pub use tensor::Tensor;
pub use texture::Texture;
