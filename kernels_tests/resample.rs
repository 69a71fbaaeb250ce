//! shaders/resample.wgsl against reference::resample.

use odgpu::kernels::resample as k;
use odgpu::reference::resample as cpu;

use crate::common::*;

#[test]
fn bilinear_forward_and_backward_match_reference() {
    with_gpu(|gpu| {
        // Up by 2 (fusion blocks), to an arbitrary size (the output head), down, to and from 1.
        let cases = [
            ([1, 4, 5, 3], 8, 10),
            ([2, 37, 37, 2], 74, 74),
            ([1, 6, 9, 1], 13, 7),
            ([1, 1, 1, 2], 3, 4),
            ([1, 5, 3, 2], 1, 1),
            ([1, 8, 8, 1], 3, 5),
            // Channels a multiple of 4: the vec4 forward.
            ([2, 5, 7, 4], 10, 14),
            ([1, 9, 6, 8], 7, 13),
            ([1, 1, 1, 4], 3, 2),
        ];
        for (i, &(dims, oh, ow)) in cases.iter().enumerate() {
            for align in [true, false] {
                let n: usize = dims.iter().product();
                let x = rounded(&rand_vec(n, i as u64));
                let t = upload(gpu, &dims, &x);
                let y = k::resize_bilinear_forward(gpu, &t, oh, ow, align).unwrap();
                let what = format!("resize_bilinear_forward {dims:?} -> {oh}x{ow} align_corners={align}");
                assert_close(&what, &read(gpu, &y), &cpu::resize_bilinear_forward(dims, &x, oh, ow, align), 1e-6, 1e-5);
                let dy = rounded(&rand_vec(y.numel(), 50 + i as u64));
                let dx = gpu.empty(&dims).unwrap();
                k::resize_bilinear_backward(gpu, &upload(gpu, y.shape(), &dy), &dx, align, false).unwrap();
                let what = format!("resize_bilinear_backward {dims:?} -> {oh}x{ow} align_corners={align}");
                assert_close(
                    &what,
                    &read(gpu, &dx),
                    &cpu::resize_bilinear_backward(dims, &dy, oh, ow, align),
                    1e-5,
                    1e-5,
                );
            }
        }
    });
}

/// One band of rows of a resize (the DPT head's banded tail): fewer output elements than input
/// ones, in a size whose last workgroup is partly past the output's end. The forward computed
/// the input's element count, so that workgroup's spare invocations wrote past the band: lavapipe
/// dropped the writes, SwiftShader clamped them onto the band's last element (two columns of a
/// 518x518 depth map off by metres). The guard zones see such a write on every driver.
#[test]
fn bilinear_rows_forward_writes_only_its_band() {
    with_guarded_gpu(|gpu| {
        // [B, H, W, C], output size, band rows.
        let cases =
            [([1, 37, 37, 8], (74, 74), (57, 13)), ([1, 11, 9, 3], (30, 17), (29, 1)), ([1, 8, 8, 4], (3, 5), (0, 3))];
        for (i, &(dims, (oh, ow), (row0, rows))) in cases.iter().enumerate() {
            for align in [true, false] {
                let n: usize = dims.iter().product();
                let x = rounded(&rand_vec(n, 90 + i as u64));
                let t = upload(gpu, &dims, &x);
                let y = k::resize_bilinear_rows_forward(gpu, &t, None, oh, ow, row0, rows, align).unwrap();
                let whole = cpu::resize_bilinear_forward(dims, &x, oh, ow, align);
                let c = dims[3];
                let want = &whole[row0 * ow * c..(row0 + rows) * ow * c];
                let what = format!(
                    "resize_bilinear_rows_forward {dims:?} -> rows {row0}+{rows} of {oh}x{ow} align_corners={align}"
                );
                assert_close(&what, &read(gpu, &y), want, 1e-6, 1e-5);
                // From only the input rows the band reads (an input too large for one binding).
                let (first, end) = k::bilinear_input_rows(dims[1], oh, row0, rows, align);
                let row = dims[2] * c;
                let band = upload(gpu, &[1, end - first, dims[2], c], &x[first * row..end * row]);
                let input = Some(k::InputRows { height: dims[1], first });
                let y = k::resize_bilinear_rows_forward(gpu, &band, input, oh, ow, row0, rows, align).unwrap();
                assert_close(&format!("{what}, from input rows {first}..{end}"), &read(gpu, &y), want, 1e-6, 1e-5);
                if end - first > 1 && end < dims[1] {
                    // One row short of what the band reads: refused, not read past.
                    let short = upload(gpu, &[1, end - first - 1, dims[2], c], &x[first * row..(end - 1) * row]);
                    let err =
                        k::resize_bilinear_rows_forward(gpu, &short, input, oh, ow, row0, rows, align).unwrap_err();
                    assert!(err.to_string().contains("x holds rows"), "{err}");
                }
            }
        }
        gpu.sync().unwrap();
    });
}

#[test]
fn bicubic_forward_matches_reference_with_position_embedding_scales() {
    with_gpu(|gpu| {
        // DINOv2's resize of the 37x37 grid to 37x49 (518x686) with the 0.1 offset, and a downsize.
        let cases =
            [([1, 37, 37, 3], 37, 49), ([1, 37, 37, 2], 74, 74), ([1, 37, 37, 2], 16, 20), ([2, 3, 4, 1], 5, 2)];
        for (i, &(dims, oh, ow)) in cases.iter().enumerate() {
            let n: usize = dims.iter().product();
            let x = rounded(&rand_vec(n, i as u64));
            let inv_h = (dims[1] as f64 / (oh as f64 + 0.1)) as f32;
            let inv_w = (dims[2] as f64 / (ow as f64 + 0.1)) as f32;
            let y = k::resize_bicubic_forward(gpu, &upload(gpu, &dims, &x), oh, ow, inv_h, inv_w).unwrap();
            let want = cpu::resize_bicubic_forward(dims, &x, oh, ow, inv_h, inv_w);
            assert_close(&format!("resize_bicubic_forward {dims:?} -> {oh}x{ow}"), &read(gpu, &y), &want, 2e-6, 1e-5);
        }
    });
}

#[test]
fn bicubic_weights_reproduce_constants_and_samples() {
    // The taps sum to one (a constant stays constant, edges included), and an integer scale
    // of 1 reproduces the input exactly.
    let dims = [1, 5, 6, 1];
    let c = vec![2.5; 30];
    for v in cpu::resize_bicubic_forward(dims, &c, 11, 3, 5.0 / 11.1, 6.0 / 3.1) {
        assert!((v - 2.5).abs() < 1e-5, "{v}"); // weights are f32, as in PyTorch
    }
    let x = rand_vec(30, 9);
    let y = cpu::resize_bicubic_forward(dims, &x, 5, 6, 1.0, 1.0);
    for (a, b) in x.iter().zip(&y) {
        assert!((a - b).abs() < 1e-12);
    }
}

#[test]
fn bilinear_cpu_backward_matches_finite_differences() {
    for align in [true, false] {
        let dims = [1, 3, 4, 2];
        let x = rand_vec(24, 1);
        let r = rand_vec(5 * 7 * 2, 2);
        let fd = finite_diff(&x, 1e-6, |x| dot(&r, &cpu::resize_bilinear_forward(dims, x, 5, 7, align)));
        assert_close64("bilinear dx", &cpu::resize_bilinear_backward(dims, &r, 5, 7, align), &fd, 1e-8, 1e-6);
    }
}
