#![allow(clippy::too_many_arguments, clippy::type_complexity)]

//! Kernel tests: every GPU kernel against its CPU reference (src/reference) on awkward shapes,
//! every CPU backward against finite differences, the autograd graph on composites, and naga
//! validation of every shader. One module per op family, named as the shader.
//!
//! These tests need a GPU adapter (lavapipe is enough) and fail, never skip, without one.

mod common;

mod attention;
mod autograd;
mod cli_infer;
mod context;
mod conv2d;
mod conv_transpose2d;
mod data;
mod docs;
mod drivers;
mod elementwise;
mod eval;
mod full_disk;
mod fuzz_corpora;
mod gpu_failures;
mod hostile_images;
mod layernorm;
mod loss;
mod matmul;
mod model_load;
mod model_parity;
mod optim;
mod orientation;
mod precision;
mod project;
mod reduce;
mod resample;
mod shaders;
mod softmax;
mod stereo;
mod synth;
mod tokens;
mod train;
mod train_parity;
mod tune;
