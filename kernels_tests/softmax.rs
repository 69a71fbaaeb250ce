//! shaders/softmax.wgsl against reference::softmax.

use odgpu::kernels::softmax as k;
use odgpu::reference::softmax as cpu;

use crate::common::*;

#[test]
fn softmax_forward_and_backward_match_reference() {
    with_gpu(|gpu| {
        for &(rows, cols) in &[(1, 1), (3, 5), (2, 64), (7, 65), (4, 1369)] {
            let x: Vec<f64> = rounded(&rand_vec(rows * cols, 1).iter().map(|v| v * 20.0).collect::<Vec<_>>());
            let y = k::softmax_forward(gpu, &upload(gpu, &[rows, cols], &x)).unwrap();
            let want = cpu::softmax_forward(&x, cols);
            assert_close("softmax_forward", &read(gpu, &y), &want, 1e-7, 1e-5);
            let dy = rounded(&rand_vec(rows * cols, 2));
            let dx = gpu.empty(&[rows, cols]).unwrap();
            k::softmax_backward(gpu, &y, &upload(gpu, &[rows, cols], &dy), &dx, false).unwrap();
            let yr: Vec<f64> = read(gpu, &y).iter().map(|&v| v as f64).collect();
            assert_close("softmax_backward", &read(gpu, &dx), &cpu::softmax_backward(&yr, &dy, cols), 1e-6, 1e-5);
        }
    });
}

#[test]
fn softmax_cpu_backward_matches_finite_differences() {
    let x = rand_vec(15, 3);
    let r = rand_vec(15, 4);
    let fd = finite_diff(&x, 1e-6, |x| dot(&r, &cpu::softmax_forward(x, 5)));
    assert_close64("softmax", &cpu::softmax_backward(&cpu::softmax_forward(&x, 5), &r, 5), &fd, 1e-8, 1e-6);
}
