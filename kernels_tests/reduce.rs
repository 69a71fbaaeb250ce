//! shaders/reduce.wgsl against reference::reduce.

use odgpu::kernels::reduce as k;
use odgpu::reference::reduce as cpu;

use crate::common::*;

#[test]
fn sum_and_mean_match_reference() {
    with_gpu(|gpu| {
        for &n in &[1usize, 2, 255, 256, 257, 65537, 300_001] {
            let x = rounded(&rand_vec(n, n as u64));
            let t = upload(gpu, &[n], &x);
            let tol = 1e-6 * (n as f64).sqrt();
            assert_close(
                "sum_forward",
                &read(gpu, &k::sum_forward(gpu, &t).unwrap()),
                &[cpu::sum_forward(&x)],
                tol,
                1e-6,
            );
            assert_close(
                "mean_forward",
                &read(gpu, &k::mean_forward(gpu, &t).unwrap()),
                &[cpu::mean_forward(&x)],
                1e-6,
                1e-5,
            );
        }
    });
}

#[test]
fn sum_squares_accumulates_a_global_norm() {
    with_gpu(|gpu| {
        let parts: Vec<Vec<f64>> = [3usize, 1000, 70_000].iter().map(|&n| rounded(&rand_vec(n, n as u64))).collect();
        let acc = gpu.empty(&[1]).unwrap();
        for (i, p) in parts.iter().enumerate() {
            k::sum_squares_into(gpu, &upload(gpu, &[p.len()], p), &acc, i > 0).unwrap();
        }
        let refs: Vec<&[f64]> = parts.iter().map(|p| p.as_slice()).collect();
        let norm = cpu::l2_norm(&refs);
        assert_close("global norm^2", &read(gpu, &acc), &[norm * norm], 1e-3, 1e-5);
    });
}

#[test]
fn sum_rows_matches_reference_and_accumulates() {
    with_gpu(|gpu| {
        for &(rows, cols) in &[(1, 1), (1, 70), (255, 3), (256, 64), (257, 65), (3000, 5)] {
            let x = rounded(&rand_vec(rows * cols, 5));
            let t = upload(gpu, &[rows, cols], &x);
            let want = cpu::sum_rows_forward(&x, cols);
            let out = k::sum_rows_forward(gpu, &t, cols).unwrap();
            let tol = 1e-6 * (rows as f64).sqrt();
            assert_close("sum_rows", &read(gpu, &out), &want, tol, 1e-6);
            k::sum_rows_into(gpu, &t, cols, &out, true).unwrap();
            let twice: Vec<f64> = want.iter().map(|v| 2.0 * v).collect();
            assert_close("sum_rows accumulate", &read(gpu, &out), &twice, 2.0 * tol, 1e-6);
        }
    });
}
