//! shaders/elementwise.wgsl against reference::elementwise, and the CPU backward against finite
//! differences.

use odgpu::kernels::elementwise as k;
use odgpu::reference::elementwise as cpu;

use crate::common::*;

const SIZES: &[usize] = &[1, 7, 255, 256, 257, 1000];

#[test]
fn unary_forward_matches_reference() {
    with_gpu(|gpu| {
        for &n in SIZES {
            let x: Vec<f64> = rounded(&rand_vec(n, n as u64).iter().map(|v| v * 6.0).collect::<Vec<_>>());
            let t = upload(gpu, &[n], &x);
            assert_close(
                "gelu_forward",
                &read(gpu, &k::gelu_forward(gpu, &t).unwrap()),
                &cpu::gelu_forward(&x),
                1e-6,
                1e-6,
            );
            assert_close(
                "relu_forward",
                &read(gpu, &k::relu_forward(gpu, &t).unwrap()),
                &cpu::relu_forward(&x),
                0.0,
                0.0,
            );
            assert_close(
                "sigmoid_forward",
                &read(gpu, &k::sigmoid_forward(gpu, &t).unwrap()),
                &cpu::sigmoid_forward(&x),
                1e-7,
                1e-6,
            );
            let want: Vec<f64> = x.iter().map(|v| v * -1.5).collect();
            assert_close("scale_forward", &read(gpu, &k::scale_forward(gpu, &t, -1.5).unwrap()), &want, 0.0, 1e-7);
        }
        // A NaN stays NaN (training stops at a NaN depth), whatever the driver's exp() makes of it;
        // the infinities saturate.
        let t = gpu.upload(&[4], &[f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0]).unwrap();
        let y = read(gpu, &k::sigmoid_forward(gpu, &t).unwrap());
        assert!(y[0].is_nan() && y[1] == 1.0 && y[2] == 0.0 && y[3] == 0.5, "sigmoid of NaN, inf, -inf, 0: {y:?}");
    });
}

#[test]
fn gelu_erf_is_accurate_over_its_range() {
    // The issue asks |err| < 1e-6 for the erf approximation: check GELU/x over a fine grid.
    with_gpu(|gpu| {
        let x: Vec<f64> = rounded(&(0..4001).map(|i| -10.0 + i as f64 * 0.005).collect::<Vec<_>>());
        let y = read(gpu, &k::gelu_forward(gpu, &upload(gpu, &[x.len()], &x)).unwrap());
        for (i, &xi) in x.iter().enumerate() {
            if xi.abs() > 1e-3 {
                let erf_gpu = 2.0 * y[i] as f64 / xi - 1.0;
                let erf_ref = cpu::erf(xi / std::f64::consts::SQRT_2);
                // f32 rounding of y bounds what can be recovered: allow 2 ulps of y relative to x.
                let tol = 1e-6 + 2.0 * f32::EPSILON as f64 * (y[i] as f64 / xi).abs() * 2.0;
                assert!((erf_gpu - erf_ref).abs() < tol, "x={xi}: erf {erf_gpu} vs {erf_ref}");
            }
        }
    });
}

#[test]
fn binary_forward_with_broadcast_matches_reference() {
    with_gpu(|gpu| {
        for &(n, c) in &[(1, 1), (12, 12), (35, 7), (1024, 4), (999, 333)] {
            let a = rounded(&rand_vec(n, 1));
            let b = rounded(&rand_vec(c, 2));
            let (ta, tb) = (upload(gpu, &[n / c, c], &a), upload(gpu, &[c], &b));
            assert_close(
                "add_forward",
                &read(gpu, &k::add_forward(gpu, &ta, &tb).unwrap()),
                &cpu::add_forward(&a, &b),
                1e-7,
                1e-7,
            );
            assert_close(
                "mul_forward",
                &read(gpu, &k::mul_forward(gpu, &ta, &tb).unwrap()),
                &cpu::mul_forward(&a, &b),
                1e-7,
                1e-7,
            );
        }
        let a = gpu.zeros(&[2, 3]).unwrap();
        let b = gpu.zeros(&[4]).unwrap();
        assert!(k::add_forward(gpu, &a, &b).is_err(), "a [4] does not broadcast over [2, 3]");
    });
}

#[test]
fn unary_backward_matches_reference_and_accumulates() {
    with_gpu(|gpu| {
        for &n in SIZES {
            let x = rounded(&rand_vec(n, 3).iter().map(|v| v * 4.0).collect::<Vec<_>>());
            let dy = rounded(&rand_vec(n, 4));
            let prior = rounded(&rand_vec(n, 5));
            let (tx, tdy) = (upload(gpu, &[n], &x), upload(gpu, &[n], &dy));
            let y = cpu::sigmoid_forward(&x);
            let ty = upload(gpu, &[n], &y);
            let cases: [(&str, Vec<f64>, &dyn Fn(&odgpu::gpu::Tensor, bool)); 3] = [
                ("gelu_backward", cpu::gelu_backward(&x, &dy), &|dst, acc| {
                    k::gelu_backward(gpu, &tx, &tdy, dst, acc).unwrap()
                }),
                ("relu_backward", cpu::relu_backward(&x, &dy), &|dst, acc| {
                    k::relu_backward(gpu, &tx, &tdy, dst, acc).unwrap()
                }),
                ("sigmoid_backward", cpu::sigmoid_backward(&rounded(&y), &dy), &|dst, acc| {
                    k::sigmoid_backward(gpu, &ty, &tdy, dst, acc).unwrap()
                }),
            ];
            for (name, want, run) in cases {
                let dst = upload(gpu, &[n], &prior);
                run(&dst, false);
                assert_close(name, &read(gpu, &dst), &want, 1e-6, 1e-5);
                run(&dst, true);
                let twice: Vec<f64> = want.iter().map(|v| 2.0 * v).collect();
                assert_close(&format!("{name} accumulate"), &read(gpu, &dst), &twice, 2e-6, 1e-5);
            }
        }
    });
}

#[test]
fn cpu_backward_matches_finite_differences() {
    let x: Vec<f64> = rand_vec(40, 9).iter().map(|v| v * 3.0 + 0.01).collect();
    let r = rand_vec(40, 10);
    let fd = finite_diff(&x, 1e-6, |x| dot(&r, &cpu::gelu_forward(x)));
    assert_close64("gelu", &cpu::gelu_backward(&x, &r), &fd, 1e-7, 1e-6);
    let fd = finite_diff(&x, 1e-6, |x| dot(&r, &cpu::sigmoid_forward(x)));
    assert_close64("sigmoid", &cpu::sigmoid_backward(&cpu::sigmoid_forward(&x), &r), &fd, 1e-7, 1e-6);
    let fd = finite_diff(&x, 1e-6, |x| dot(&r, &cpu::relu_forward(x)));
    assert_close64("relu", &cpu::relu_backward(&x, &r), &fd, 1e-7, 1e-6);
    let b = rand_vec(8, 11);
    let (da, db) = cpu::mul_backward(&x, &b, &r);
    assert_close64("mul da", &da, &finite_diff(&x, 1e-6, |x| dot(&r, &cpu::mul_forward(x, &b))), 1e-7, 1e-6);
    assert_close64("mul db", &db, &finite_diff(&b, 1e-6, |b| dot(&r, &cpu::mul_forward(&x, b))), 1e-7, 1e-6);
}

#[test]
fn fill_and_broadcast_match_reference() {
    with_gpu(|gpu| {
        for &(n, nb) in &[(1usize, 1usize), (257, 1), (300, 3), (1024, 1024)] {
            let t = k::fill_forward(gpu, &[n], -2.5).unwrap();
            assert_close("fill_forward", &read(gpu, &t), &vec![-2.5; n], 0.0, 0.0);
            let b = rounded(&rand_vec(nb, 7));
            k::broadcast_into(gpu, &upload(gpu, &[nb], &b), 0.5, &t, true).unwrap();
            let want: Vec<f64> = cpu::broadcast_forward(&b, n, 0.5).iter().map(|v| v - 2.5).collect();
            assert_close("broadcast_forward accumulate", &read(gpu, &t), &want, 1e-7, 1e-7);
        }
        assert!(k::broadcast_into(gpu, &gpu.zeros(&[3]).unwrap(), 1.0, &gpu.zeros(&[4]).unwrap(), false).is_err());
    });
}
