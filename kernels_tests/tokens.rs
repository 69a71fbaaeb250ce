//! shaders/tokens.wgsl against reference::tokens.

use odgpu::kernels::tokens as k;
use odgpu::reference::tokens as cpu;

use crate::common::*;

#[test]
fn patchify_forward_and_backward_match_reference() {
    with_gpu(|gpu| {
        for &(dims, p) in &[([1, 3, 14, 14], 14), ([2, 3, 28, 42], 14), ([1, 2, 6, 4], 2), ([1, 1, 1, 1], 1)] {
            let n: usize = dims.iter().product();
            let x = rand_vec(n, 1);
            let y = k::patchify_forward(gpu, &upload(gpu, &dims, &x), p).unwrap();
            assert_close("patchify_forward", &read(gpu, &y), &rounded(&cpu::patchify_forward(dims, &x, p)), 0.0, 0.0);
            let dy = rand_vec(n, 2);
            let dx = gpu.empty(&dims).unwrap();
            k::patchify_backward(gpu, &upload(gpu, y.shape(), &dy), &dx, p, false).unwrap();
            assert_close(
                "patchify_backward",
                &read(gpu, &dx),
                &rounded(&cpu::patchify_backward(dims, &dy, p)),
                0.0,
                0.0,
            );
        }
        let bad = gpu.zeros(&[1, 3, 15, 14]).unwrap();
        let err = k::patchify_forward(gpu, &bad, 14).unwrap_err();
        assert!(err.to_string().contains("multiple"), "{err}");
    });
}

#[test]
fn slice_and_concat_rows_match_reference() {
    with_gpu(|gpu| {
        let (b, r, c) = (2, 5, 3);
        let x = rand_vec(b * r * c, 3);
        let tx = upload(gpu, &[b, r, c], &x);
        let y = k::slice_rows_forward(gpu, &tx, 1, 4).unwrap();
        assert_close(
            "slice_rows_forward",
            &read(gpu, &y),
            &rounded(&cpu::slice_rows_forward(b, r, c, &x, 1, 4)),
            0.0,
            0.0,
        );
        let dy = rand_vec(b * 4 * c, 4);
        let dx = gpu.empty(&[b, r, c]).unwrap();
        k::slice_rows_backward(gpu, &upload(gpu, &[b, 4, c], &dy), &dx, 1, false).unwrap();
        assert_close(
            "slice_rows_backward",
            &read(gpu, &dx),
            &rounded(&cpu::slice_rows_backward(b, r, c, &dy, 1, 4)),
            0.0,
            0.0,
        );
        let cls = rand_vec(c, 5);
        let z = k::concat_rows_forward(gpu, &upload(gpu, &[1, 1, c], &cls), &tx).unwrap();
        assert_eq!(z.shape(), &[b, r + 1, c]);
        assert_close(
            "concat_rows_forward",
            &read(gpu, &z),
            &rounded(&cpu::concat_rows_forward(1, 1, &cls, b, r, &x, c)),
            0.0,
            0.0,
        );
        assert!(k::slice_rows_forward(gpu, &tx, 3, 3).is_err(), "rows 3..6 of 5");
    });
}
