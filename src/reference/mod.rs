//! Plain CPU twins of every kernel, in f64, with the same names and argument order as the
//! launchers in `kernels`. They are the ground truth the kernel tests compare against and the
//! functions the finite-difference tests differentiate. Layouts as the kernels: row-major,
//! channels last for images, HWIO conv weights.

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
