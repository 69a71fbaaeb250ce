//! shaders/layernorm.wgsl against reference::layernorm.

use odgpu::kernels::layernorm as k;
use odgpu::reference::layernorm as cpu;

use crate::common::*;

#[test]
fn layernorm_forward_and_backward_match_reference() {
    // Both forwards: the subgroup kernel (cols % 4 == 0) and the workgroup one (the rest, and
    // adapters without subgroups). The subgroup kernel keeps a row in registers up to 4 x lanes x
    // 32 columns; 1028 columns are wider at 4 and 8 lanes, where it reads x again in each pass.
    with_each_gpu(|gpu| {
        for &(rows, cols) in &[(1, 1), (1, 3), (5, 64), (9, 65), (300, 384), (2, 1025), (3, 4), (7, 36), (2, 1028)] {
            // A large row mean checks that the variance is computed without cancellation.
            let x: Vec<f64> = rounded(&rand_vec(rows * cols, 1).iter().map(|v| v * 3.0 + 50.0).collect::<Vec<_>>());
            let w = rounded(&rand_vec(cols, 2));
            let b = rounded(&rand_vec(cols, 3));
            let (tx, tw, tb) = (upload(gpu, &[rows, cols], &x), upload(gpu, &[cols], &w), upload(gpu, &[cols], &b));
            let (y, saved) = k::layernorm_forward(gpu, &tx, &tw, &tb, 1e-6).unwrap();
            assert_close("layernorm_forward", &read(gpu, &y), &cpu::layernorm_forward(&x, &w, &b, 1e-6), 2e-5, 1e-4);
            let dy = rounded(&rand_vec(rows * cols, 4));
            let (dx, dw, db) =
                (gpu.empty(&[rows, cols]).unwrap(), gpu.zeros(&[cols]).unwrap(), gpu.zeros(&[cols]).unwrap());
            k::layernorm_backward(
                gpu,
                &tx,
                &tw,
                &saved,
                &upload(gpu, &[rows, cols], &dy),
                &dx,
                false,
                Some((&dw, &db, true)),
            )
            .unwrap();
            let (rdx, rdw, rdb) = cpu::layernorm_backward(&x, &w, 1e-6, &dy);
            if cols > 1 {
                assert_close("layernorm_backward dx", &read(gpu, &dx), &rdx, 1e-4, 1e-3);
            }
            let tol = 1e-5 * (rows as f64).sqrt();
            assert_close("layernorm_backward dweight", &read(gpu, &dw), &rdw, tol * 10.0, 1e-3);
            assert_close("layernorm_backward dbias", &read(gpu, &db), &rdb, tol, 1e-5);
        }
    });
}

#[test]
fn layernorm_cpu_backward_matches_finite_differences() {
    let (rows, cols) = (3, 7);
    let x = rand_vec(rows * cols, 5);
    let w = rand_vec(cols, 6);
    let b = rand_vec(cols, 7);
    let r = rand_vec(rows * cols, 8);
    let (dx, dw, db) = cpu::layernorm_backward(&x, &w, 1e-6, &r);
    assert_close64(
        "dx",
        &dx,
        &finite_diff(&x, 1e-6, |x| dot(&r, &cpu::layernorm_forward(x, &w, &b, 1e-6))),
        1e-6,
        1e-5,
    );
    assert_close64(
        "dw",
        &dw,
        &finite_diff(&w, 1e-6, |w| dot(&r, &cpu::layernorm_forward(&x, w, &b, 1e-6))),
        1e-6,
        1e-5,
    );
    assert_close64(
        "db",
        &db,
        &finite_diff(&b, 1e-6, |b| dot(&r, &cpu::layernorm_forward(&x, &w, b, 1e-6))),
        1e-6,
        1e-5,
    );
}
