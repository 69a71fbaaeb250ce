//! shaders/conv_transpose2d.wgsl against reference::conv.

use odgpu::kernels::conv_transpose2d as k;
use odgpu::reference::conv as cpu;

use crate::common::*;

#[test]
fn conv_transpose2d_forward_and_backward_match_reference() {
    // Every path: the one GEMM of N = K*K*Cout (subgroup and portable families; the subgroup
    // backward where Cin is a multiple of 4) and the direct kernels (other widths).
    with_each_gpu(|gpu| {
        // (batch, h, w, cin, cout, k): the DPT k4 s4 and k2 s2 upsamplers, and a 1x1 edge.
        for (i, &(b, h, w, cin, cout, kk)) in
            [(1, 1, 1, 1, 1, 1), (2, 3, 5, 4, 3, 4), (1, 5, 4, 6, 5, 2), (1, 7, 7, 3, 8, 4), (1, 6, 9, 8, 12, 2)]
                .iter()
                .enumerate()
        {
            let x = rounded(&rand_vec(b * h * w * cin, i as u64));
            let wt = rounded(&rand_vec(kk * kk * cin * cout, 10 + i as u64));
            let bias = rounded(&rand_vec(cout, 20 + i as u64));
            let (tx, tw) = (upload(gpu, &[b, h, w, cin], &x), upload(gpu, &[cin, kk, kk, cout], &wt));
            let y = k::conv_transpose2d_forward(gpu, &tx, &tw, Some(&upload(gpu, &[cout], &bias))).unwrap();
            assert_eq!(y.shape(), &[b, h * kk, w * kk, cout]);
            let want = cpu::conv_transpose2d_forward(b, h, w, cin, cout, kk, &x, &wt, Some(&bias));
            assert_close("conv_transpose2d_forward", &read(gpu, &y), &want, 1e-6, 1e-5);
            let dy = rounded(&rand_vec(y.numel(), 30 + i as u64));
            let (rdx, rdw, rdb) = cpu::conv_transpose2d_backward(b, h, w, cin, cout, kk, &x, &wt, &dy);
            let (dx, dw, db) =
                (gpu.empty(tx.shape()).unwrap(), gpu.empty(tw.shape()).unwrap(), gpu.empty(&[cout]).unwrap());
            let tdy = upload(gpu, y.shape(), &dy);
            k::conv_transpose2d_backward(
                gpu,
                &tx,
                &tw,
                &tdy,
                Some((&dx, false)),
                Some((&dw, false)),
                Some((&db, false)),
            )
            .unwrap();
            assert_close("conv_transpose2d_backward dx", &read(gpu, &dx), &rdx, 1e-5, 1e-4);
            assert_close("conv_transpose2d_backward dweight", &read(gpu, &dw), &rdw, 1e-5, 1e-4);
            assert_close("conv_transpose2d_backward dbias", &read(gpu, &db), &rdb, 1e-5, 1e-5);
            // Gradients accumulate: a second pass adds the same again.
            k::conv_transpose2d_backward(gpu, &tx, &tw, &tdy, Some((&dx, true)), Some((&dw, true)), None).unwrap();
            let twice = |v: &[f64]| v.iter().map(|g| 2.0 * g).collect::<Vec<f64>>();
            assert_close("conv_transpose2d_backward dx accumulated", &read(gpu, &dx), &twice(&rdx), 2e-5, 2e-4);
            assert_close("conv_transpose2d_backward dweight accumulated", &read(gpu, &dw), &twice(&rdw), 2e-5, 2e-4);
        }
    });
}

#[test]
fn conv_transpose2d_cpu_backward_matches_finite_differences() {
    let (b, h, w, cin, cout, kk) = (1, 2, 3, 2, 3, 2);
    let x = rand_vec(b * h * w * cin, 1);
    let wt = rand_vec(kk * kk * cin * cout, 2);
    let bias = rand_vec(cout, 3);
    let r = rand_vec(b * h * kk * w * kk * cout, 4);
    let f = |x: &[f64], wt: &[f64], bias: &[f64]| {
        dot(&r, &cpu::conv_transpose2d_forward(b, h, w, cin, cout, kk, x, wt, Some(bias)))
    };
    let (dx, dw, db) = cpu::conv_transpose2d_backward(b, h, w, cin, cout, kk, &x, &wt, &r);
    assert_close64("dx", &dx, &finite_diff(&x, 1e-6, |x| f(x, &wt, &bias)), 1e-7, 1e-6);
    assert_close64("dw", &dw, &finite_diff(&wt, 1e-6, |wt| f(&x, wt, &bias)), 1e-7, 1e-6);
    assert_close64("db", &db, &finite_diff(&bias, 1e-6, |bias| f(&x, &wt, bias)), 1e-7, 1e-6);
}
