//! Plain CPU twins of the kernels, in f64, named as the launchers in `kernels` (silog_forward,
//! conv2d_backward, ...). A twin takes the launcher's inputs in the launcher's order, with three
//! differences: no `gpu`; the shape a tensor carries comes first as a dims value (ConvDims,
//! MatmulShape, ...); and it returns what the launcher writes, so it has no output tensors,
//! `accumulate` flags or saved intermediates (silog's stats). The loss twins score one sample
//! where the launcher takes a batch. They are the ground truth the kernel tests compare against
//! and the functions the finite-difference tests differentiate. Layouts as the kernels:
//! row-major, channels last for images, HWIO conv weights.
//!
//! Not every shader has a twin: semi-global matching (shaders/stereo.wgsl) is held to synthetic
//! pairs of exactly known disparity in kernels_tests/stereo.rs instead, and the pack / unpack and
//! staging shaders are checked through the GEMMs and ops that use them.

pub mod attention;
pub mod conv;
pub mod elementwise;
pub mod half;
pub mod layernorm;
pub mod loss;
pub mod matmul;
pub mod optim;
pub mod reduce;
pub mod resample;
pub mod softmax;
pub mod tokens;
