//! Kernels tuned on the user's own device: `odgpu tune` times every candidate configuration of
//! the tiled kernels on a model's real shapes, each candidate checked against the CPU reference
//! in a child process under a memory and time watchdog (`candidate`), and writes the winners per
//! shape to a tuning file for the adapter (`crate::tiles::table`). Every later `Gpu` on that
//! device reads the file and the kernels look their tile up in `gpu.tiles`.
//!
//! The measuring code stands above the model, beside `bench`: it builds a model to record the
//! shapes it launches. What it measures lives below the gpu layer, in `crate::tiles`.

pub mod candidate;
pub mod run;
