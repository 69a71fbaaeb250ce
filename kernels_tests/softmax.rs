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
fn softmax_lse_forward_matches_reference_and_places_each_row() {
    // 2 heads x 3 query rows of 70 scores, in place; the log-sum-exps land in a [heads, 5]
    // table from column 1 (a chunk of query rows 1..3 of 5 tokens).
    with_each_gpu(|gpu| {
        let (heads, rows, cols, tokens) = (2, 3, 70, 5);
        let x: Vec<f64> = rounded(&rand_vec(heads * rows * cols, 5).iter().map(|v| v * 20.0).collect::<Vec<_>>());
        let t = upload(gpu, &[heads * rows, cols], &x);
        let lse = gpu.upload(&[heads, tokens], &[-1.0; 10]).unwrap();
        let at = k::LsePlacement { base: 1, rows_per_head: rows, head_stride: tokens };
        k::softmax_lse_forward(gpu, &t, heads * rows, cols, &lse, at).unwrap();
        assert_close("softmax_lse_forward", &read(gpu, &t), &cpu::softmax_forward(&x, cols), 1e-7, 1e-5);
        let mut want = vec![-1.0; heads * tokens];
        for r in 0..heads * rows {
            let row = &x[r * cols..(r + 1) * cols];
            let m = row.iter().cloned().fold(f64::MIN, f64::max);
            want[1 + (r / rows) * tokens + r % rows] = m + row.iter().map(|v| (v - m).exp()).sum::<f64>().ln();
        }
        assert_close("softmax_lse_forward lse", &read(gpu, &lse), &want, 1e-5, 1e-6);
        let short = gpu.zeros(&[2]).unwrap();
        assert!(k::softmax_lse_forward(gpu, &t, heads * rows, cols, &short, at).is_err(), "lse past its tensor");
    });
}

#[test]
fn softmax_cpu_backward_matches_finite_differences() {
    let x = rand_vec(15, 3);
    let r = rand_vec(15, 4);
    let fd = finite_diff(&x, 1e-6, |x| dot(&r, &cpu::softmax_forward(x, 5)));
    assert_close64("softmax", &cpu::softmax_backward(&cpu::softmax_forward(&x, 5), &r, 5), &fd, 1e-8, 1e-6);
}
