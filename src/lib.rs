//! odgpu: metric monocular depth for orchards and vineyards, on any Vulkan GPU.
//!
//! Layers, bottom up: `gpu` owns the device (the only code with version-sensitive wgpu calls),
//! `kernels` launches the WGSL in `shaders/`, `reference` holds the plain CPU twin of every
//! kernel, `autograd` records a tape of kernel calls and walks it backwards. `model` is Depth
//! Anything V2 built on the graph, `infer` runs it on images, `io` reads and writes depth files.

#![allow(clippy::too_many_arguments, clippy::type_complexity)]

pub mod autograd;
pub mod bench;
pub mod bench_infer;
pub mod bench_prep;
pub mod data;
pub mod eval;
pub mod gpu;
pub mod infer;
pub mod io;
pub mod kernels;
pub mod lidar;
pub mod model;
pub mod plot;
pub mod reference;
pub mod stereo;
pub mod synth;
pub mod train;
