//! `odgpu bench`: the benchmarks that speed and memory targets are checked by. Each measures on
//! the current adapter and returns its figures; `cli::bench` prints them.

pub mod infer;
pub mod kernels;
pub mod prep;
pub mod train;

pub use crate::gpu::rss::peak_rss_bytes;
