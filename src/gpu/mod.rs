//! The GPU layer: device ownership, tensors, buffer pool, shader table and pipeline cache.

pub mod context;
pub mod guard;
pub mod pool;
pub mod pool_trace;
pub mod precision;
pub mod rss;
pub mod shaders;
pub mod tensor;
pub mod texture;

pub use context::{
    disable_device_select_layer, list_adapters, Access, AdapterReport, Bind, DeviceOptions, Gpu, HostCounts,
};
pub use precision::Precision;
pub use shaders::KernelKey;
pub use tensor::Tensor;
pub use texture::Texture;
