//! odgpu: metric monocular depth for orchards and vineyards, on any Vulkan GPU.
//!
//! The modules stand in layers, written once in `LAYERS` below and checked by a test that reads
//! every file's `crate::` and `super::` paths (`layering.rs`): a module uses only modules in
//! rows below its own. From the bottom: the file formats (`io`), tile choice (`tiles`), the one
//! owner of the device (`gpu`, the only code that calls wgpu), the WGSL launchers (`kernels`)
//! and their CPU twins (`reference`), the tape (`autograd`), Depth Anything V2 on it (`model`),
//! inference (`infer`), training (`train`), the benchmarks and the tuner that measures them.
//! The data preparation (`stereo`, `lidar`, `data`, `synth`) stands beside the network and never
//! uses it; the command line (src/cli) stands above everything.

#![allow(clippy::too_many_arguments, clippy::type_complexity)]

pub mod autograd;
pub mod bench;
pub mod data;
pub mod dist;
pub mod eval;
pub mod gpu;
pub mod infer;
pub mod io;
pub mod kernels;
#[cfg(test)]
mod layering;
pub mod lidar;
pub mod loaders;
pub mod logging;
pub mod model;
pub mod plot;
pub mod reference;
pub mod rng;
pub mod scoring;
pub mod stereo;
pub mod synth;
pub mod tiles;
pub mod train;
pub mod tune;

/// The layers, bottom up: a module may use the modules of the rows below its own, and none of
/// its own row or above (`layering.rs` checks every path in src/ against this table).
pub const LAYERS: &[&[&str]] = &[
    // Leaves: seeded random numbers, and wgpu's log and the validation layer's errors.
    &["rng", "logging"],
    // The files odgpu reads and writes, and the temporary-file-and-rename rule.
    &["io"],
    // Pictures of results; which tile each kernel runs at; the metrics; LiDAR scans.
    &["plot", "tiles", "eval", "lidar"],
    // The device: the only code that calls wgpu.
    &["gpu"],
    // The WGSL kernels' launchers; semi-global matching on the GPU.
    &["kernels", "stereo"],
    // The kernels' plain CPU twins (they take the kernels' parameter types).
    &["reference"],
    // The tape of kernel calls; datasets and their preparation (dense stereo, sparse LiDAR).
    &["autograd", "data"],
    // Depth Anything V2 on the tape; the procedural training data; scoring depth on a dataset.
    &["model", "synth", "scoring"],
    // One image to metres; processes working together (MPI).
    &["infer", "dist"],
    &["train"],
    // What the benchmarks measure.
    &["bench"],
    // The tuner: it builds a model and times the training benchmark.
    &["tune"],
    // Every reader of a user's files, for the fuzz targets and the hostile-input tests.
    &["loaders"],
];
