//! shaders/conv2d.wgsl against reference::conv.

use odgpu::kernels::conv2d as k;
use odgpu::reference::conv::{self as cpu, ConvDims};

use crate::common::*;

fn cases() -> Vec<ConvDims> {
    let c = |batch, in_h, in_w, cin, cout, kh, stride, pad| ConvDims {
        batch,
        in_h,
        in_w,
        cin,
        cout,
        kh,
        kw: kh,
        stride,
        pad,
    };
    vec![
        c(1, 1, 1, 1, 1, 1, 1, 0), // one element
        c(2, 5, 7, 3, 5, 1, 1, 0), // 1x1
        c(1, 6, 5, 4, 3, 3, 1, 1), // 3x3 pad 1
        c(2, 7, 9, 5, 6, 3, 1, 1),
        c(1, 7, 8, 3, 4, 3, 2, 1), // 3x3 stride 2 (odd and even sizes)
        c(1, 6, 6, 2, 2, 3, 2, 1),
        c(1, 14, 28, 3, 4, 14, 14, 0), // the patch embedding as a conv
        // Cin a multiple of 4: the implicit-im2col kernel. Batches, Cout past one column tile,
        // more pixels than one row tile, K past one 4*SG chunk, stride 2 on odd and even sizes.
        c(2, 9, 11, 8, 70, 3, 1, 1),
        c(1, 13, 10, 12, 5, 3, 2, 1),
        c(3, 8, 8, 4, 4, 3, 2, 1),
        c(1, 5, 6, 16, 9, 1, 1, 0),
        // More output pixels than one chunk of the weight gradient's dy^T texture (4 x the
        // texture side: 65536 on lavapipe), so the chunks accumulate.
        c(1, 130, 520, 4, 4, 3, 1, 1),
        // (New cases go last: each case's random data is seeded by its index, and the one above
        // sums 67600 products into each weight gradient.)
        // Rows of x a multiple of 16 texels (W * Cin / 4): staged by a copy, not a pack.
        c(2, 6, 8, 8, 5, 3, 1, 1),
        c(1, 9, 16, 4, 8, 3, 2, 1),
        // Cout 1 (the depth head's last convolution): the direct input gradients, 1x1 and 3x3.
        c(2, 7, 5, 32, 1, 1, 1, 0),
        c(1, 6, 7, 8, 1, 3, 1, 1),
    ]
}

#[test]
fn conv2d_forward_and_backward_match_reference() {
    // Both paths: the im2col GEMM (subgroups) and the direct kernel (fallback).
    with_each_gpu(|gpu| {
        for (i, d) in cases().into_iter().enumerate() {
            let x = rounded(&rand_vec(d.batch * d.in_h * d.in_w * d.cin, i as u64));
            let w = rounded(&rand_vec(d.kh * d.kw * d.cin * d.cout, 100 + i as u64));
            let b = rounded(&rand_vec(d.cout, 200 + i as u64));
            let tx = upload(gpu, &[d.batch, d.in_h, d.in_w, d.cin], &x);
            let tw = upload(gpu, &[d.kh, d.kw, d.cin, d.cout], &w);
            let y = k::conv2d_forward(gpu, &tx, &tw, Some(&upload(gpu, &[d.cout], &b)), d.stride, d.pad).unwrap();
            assert_eq!(y.shape(), &[d.batch, d.out_h(), d.out_w(), d.cout]);
            let what = format!("conv2d_forward {d:?}");
            let taps = (d.kh * d.kw * d.cin) as f64;
            assert_close(&what, &read(gpu, &y), &cpu::conv2d_forward(&d, &x, &w, Some(&b)), 1e-6 * taps.sqrt(), 1e-5);
            let dy = rounded(&rand_vec(y.numel(), 300 + i as u64));
            let (rdx, rdw, rdb) = cpu::conv2d_backward(&d, &x, &w, &dy);
            let (dx, dw, db) =
                (gpu.empty(tx.shape()).unwrap(), gpu.empty(tw.shape()).unwrap(), gpu.zeros(&[d.cout]).unwrap());
            let tdy = upload(gpu, y.shape(), &dy);
            k::conv2d_backward(
                gpu,
                &tx,
                &tw,
                &tdy,
                d.stride,
                d.pad,
                Some((&dx, false)),
                Some((&dw, false)),
                Some((&db, true)),
            )
            .unwrap();
            assert_close(&format!("conv2d_backward dx {d:?}"), &read(gpu, &dx), &rdx, 1e-5, 1e-4);
            assert_close(&format!("conv2d_backward dweight {d:?}"), &read(gpu, &dw), &rdw, 1e-4, 1e-4);
            // Parameter gradients accumulate: a second call adds the same again (and so does dx
            // when asked, as where an activation feeds two consumers).
            k::conv2d_backward(gpu, &tx, &tw, &tdy, d.stride, d.pad, Some((&dx, true)), Some((&dw, true)), None)
                .unwrap();
            let twice_dx: Vec<f64> = rdx.iter().map(|v| 2.0 * v).collect();
            assert_close(&format!("conv2d_backward dx accumulated {d:?}"), &read(gpu, &dx), &twice_dx, 2e-5, 1e-4);
            let twice: Vec<f64> = rdw.iter().map(|v| 2.0 * v).collect();
            assert_close(&format!("conv2d_backward dweight accumulated {d:?}"), &read(gpu, &dw), &twice, 2e-4, 1e-4);
            assert_close(&format!("conv2d_backward dbias {d:?}"), &read(gpu, &db), &rdb, 1e-4, 1e-5);
        }
    });
}

#[test]
fn conv2d_rejects_mismatched_channels() {
    with_gpu(|gpu| {
        let x = gpu.zeros(&[1, 4, 4, 3]).unwrap();
        let w = gpu.zeros(&[3, 3, 5, 2]).unwrap();
        assert!(k::conv2d_forward(gpu, &x, &w, None, 1, 1).is_err());
    });
}

#[test]
fn conv2d_cpu_backward_matches_finite_differences() {
    let d = ConvDims { batch: 1, in_h: 4, in_w: 5, cin: 2, cout: 2, kh: 3, kw: 3, stride: 2, pad: 1 };
    let x = rand_vec(40, 1);
    let w = rand_vec(36, 2);
    let b = rand_vec(2, 3);
    let r = rand_vec(d.out_h() * d.out_w() * 2, 4);
    let (dx, dw, db) = cpu::conv2d_backward(&d, &x, &w, &r);
    assert_close64(
        "dx",
        &dx,
        &finite_diff(&x, 1e-6, |x| dot(&r, &cpu::conv2d_forward(&d, x, &w, Some(&b)))),
        1e-7,
        1e-6,
    );
    assert_close64(
        "dw",
        &dw,
        &finite_diff(&w, 1e-6, |w| dot(&r, &cpu::conv2d_forward(&d, &x, w, Some(&b)))),
        1e-7,
        1e-6,
    );
    assert_close64(
        "db",
        &db,
        &finite_diff(&b, 1e-6, |b| dot(&r, &cpu::conv2d_forward(&d, &x, &w, Some(b)))),
        1e-7,
        1e-6,
    );
}

#[test]
fn conv2d_fused_relu_input_and_residual_match_reference() {
    // The DPT residual unit's fused convolutions against relu -> conv -> + residual, on both
    // paths (implicit-im2col kernel, and separate kernels on the fallback and for Cin % 4 != 0).
    with_each_gpu(|gpu| {
        for (i, d) in cases().into_iter().enumerate().filter(|(_, d)| d.stride == 1) {
            let x = rounded(&rand_vec(d.batch * d.in_h * d.in_w * d.cin, 400 + i as u64));
            let w = rounded(&rand_vec(d.kh * d.kw * d.cin * d.cout, 500 + i as u64));
            let b = rounded(&rand_vec(d.cout, 600 + i as u64));
            let relu_x: Vec<f64> = x.iter().map(|v| v.max(0.0)).collect();
            let plain = cpu::conv2d_forward(&d, &relu_x, &w, Some(&b));
            let res = rounded(&rand_vec(plain.len(), 700 + i as u64));
            let want: Vec<f64> = plain.iter().zip(&res).map(|(a, r)| a + r).collect();
            let tx = upload(gpu, &[d.batch, d.in_h, d.in_w, d.cin], &x);
            let tw = upload(gpu, &[d.kh, d.kw, d.cin, d.cout], &w);
            let tb = upload(gpu, &[d.cout], &b);
            let tr = upload(gpu, &[d.batch, d.out_h(), d.out_w(), d.cout], &res);
            let tol = 1e-6 * ((d.kh * d.kw * d.cin) as f64).sqrt();
            let y = k::conv2d_fused_forward(gpu, &tx, &tw, Some(&tb), d.stride, d.pad, true, Some(&tr)).unwrap();
            assert_close(&format!("conv2d_fused relu+residual {d:?}"), &read(gpu, &y), &want, tol, 1e-5);
            let y = k::conv2d_fused_forward(gpu, &tx, &tw, Some(&tb), d.stride, d.pad, true, None).unwrap();
            assert_close(&format!("conv2d_fused relu {d:?}"), &read(gpu, &y), &plain, tol, 1e-5);
        }
    });
}

#[test]
fn conv2d_chain_matches_reference() {
    // resize? -> conv -> conv (-> conv) (+ residual) against the reference, each intermediate
    // map passed as the next convolution's staged input texture on the subgroup path: a residual
    // conv unit (two 3x3, ReLU before each, plus the input), a fusion block's upsample and 1x1,
    // and the output tail's resize, 3x3, ReLU and 1x1 (whole and as a band of rows, as an
    // output too large for one buffer runs), with strides, batches and channels past one tile;
    // resizes four output pixels at a time and one at a time.
    use odgpu::kernels::conv_chain::{conv2d_chain_forward, ConvStep, ResizeFirst};
    use odgpu::reference::{elementwise as ew, resample as rs};
    // (batch, h, w, cin), resize, steps as (kernel, cout, stride, pad, relu), residual
    type Case = ([usize; 4], Option<ResizeFirst>, Vec<(usize, usize, usize, usize, bool)>, bool);
    let cases: Vec<Case> = vec![
        ([1, 9, 11, 8], None, vec![(3, 8, 1, 1, true), (3, 8, 1, 1, true)], true),
        ([2, 5, 6, 12], Some(ResizeFirst::whole(10, 12, true)), vec![(1, 12, 1, 0, false)], false),
        ([1, 7, 6, 16], Some(ResizeFirst::whole(13, 11, true)), vec![(3, 8, 1, 1, false), (1, 4, 1, 0, true)], false),
        (
            [1, 7, 6, 16],
            Some(ResizeFirst { out_h: 13, out_w: 11, row0: 4, rows: 5, align_corners: true, input: None }),
            vec![(3, 8, 1, 1, false), (1, 4, 1, 0, true)],
            false,
        ),
        ([1, 12, 10, 4], None, vec![(3, 72, 2, 1, true), (3, 4, 1, 1, true), (1, 8, 1, 0, false)], false),
        ([1, 6, 5, 4], Some(ResizeFirst::whole(9, 7, false)), vec![(3, 4, 1, 1, true)], false),
        // Source steps of 0.6, the most that four output pixels a row at a time take
        // (`resize_x4_fits`), one group of four short at the row's end.
        ([1, 4, 9, 8], Some(ResizeFirst::whole(6, 15, false)), vec![(1, 4, 1, 0, false)], false),
        ([2, 3, 13, 4], Some(ResizeFirst::whole(5, 21, true)), vec![(1, 4, 1, 0, false)], false),
    ];
    with_each_gpu(|gpu| {
        for (i, (xd, resize, steps, with_residual)) in cases.iter().enumerate() {
            let seed = 2000 + 10 * i as u64;
            let x = rounded(&rand_vec(xd.iter().product(), seed));
            let (mut dims, mut want) = match resize {
                Some(r) => {
                    let full = rs::resize_bilinear_forward(*xd, &x, r.out_h, r.out_w, r.align_corners);
                    let row = r.out_w * xd[3];
                    let image = |b: usize| &full[(b * r.out_h + r.row0) * row..(b * r.out_h + r.row0 + r.rows) * row];
                    let band: Vec<f64> = (0..xd[0]).flat_map(image).copied().collect();
                    ([xd[0], r.rows, r.out_w, xd[3]], band)
                }
                None => (*xd, x.clone()),
            };
            let mut weights = Vec::new();
            for (j, &(kh, cout, stride, pad, relu)) in steps.iter().enumerate() {
                let d = ConvDims {
                    batch: dims[0],
                    in_h: dims[1],
                    in_w: dims[2],
                    cin: dims[3],
                    cout,
                    kh,
                    kw: kh,
                    stride,
                    pad,
                };
                let w = rounded(&rand_vec(kh * kh * dims[3] * cout, seed + 1 + 2 * j as u64));
                let b = rounded(&rand_vec(cout, seed + 2 + 2 * j as u64));
                let input = if relu { ew::relu_forward(&want) } else { want.clone() };
                want = cpu::conv2d_forward(&d, &input, &w, Some(&b));
                weights.push((upload(gpu, &[kh, kh, dims[3], cout], &w), upload(gpu, &[cout], &b)));
                dims = [d.batch, d.out_h(), d.out_w(), cout];
            }
            let residual = rounded(&rand_vec(want.len(), seed + 99));
            if *with_residual {
                want = ew::add_forward(&want, &residual);
            }
            let tres = upload(gpu, &dims, &residual);
            let kernel_steps: Vec<ConvStep> = steps
                .iter()
                .zip(&weights)
                .map(|(&(_, _, stride, pad, relu_input), (w, b))| ConvStep {
                    weight: w,
                    bias: Some(b),
                    stride,
                    pad,
                    relu_input,
                })
                .collect();
            let tx = upload(gpu, xd, &x);
            for run in 0..2 {
                let y = conv2d_chain_forward(gpu, &tx, *resize, &kernel_steps, with_residual.then_some(&tres)).unwrap();
                assert_eq!(y.shape(), &dims);
                let tol = 1e-5 * (9.0 * 72.0f64).sqrt();
                assert_close(&format!("conv2d chain case {i}, run {run}"), &read(gpu, &y), &want, tol, 1e-5);
            }
        }
    });
}

#[test]
fn conv2d_dilate_matches_reference() {
    // The spread dy of a strided convolution's input gradient: grids that fit the strided
    // elements exactly, with room to spare and too small for them (the last dropped).
    with_each_gpu(|gpu| {
        for (i, (dims, stride, out_h, out_w)) in [
            ((2, 3, 5, 3), 2, 5, 9),
            ((1, 4, 4, 8), 2, 8, 8),
            ((1, 4, 4, 8), 2, 6, 7),
            ((3, 2, 3, 5), 3, 7, 9),
            ((1, 3, 3, 4), 1, 3, 3),
        ]
        .into_iter()
        .enumerate()
        {
            let (b, h, w, c) = dims;
            let dy = rounded(&rand_vec(b * h * w * c, 500 + i as u64));
            let t = upload(gpu, &[b, h, w, c], &dy);
            let got = k::conv2d_dilate(gpu, &t, stride, out_h, out_w).unwrap();
            assert_eq!(got.shape(), &[b, out_h, out_w, c]);
            let want = cpu::conv2d_dilate(&dy, dims, stride, out_h, out_w);
            assert_close(
                &format!("conv2d_dilate {dims:?} stride {stride} to {out_h}x{out_w}"),
                &read(gpu, &got),
                &want,
                0.0,
                0.0,
            );
        }
    });
}

#[test]
fn convolutions_with_and_without_relu_and_into_either_output_share_one_pipeline() {
    // Whether x is read through a ReLU and whether y goes to a buffer or to the next
    // convolution's staged texture are parameters of one implicit-im2col pipeline per tile: on
    // lavapipe every compiled variant of the unrolled kernel stays resident (5-20 MB each).
    use odgpu::kernels::conv_chain::{conv2d_chain_forward, ConvStep};
    with_each_gpu(|gpu| {
        let x = upload(gpu, &[1, 9, 11, 8], &rounded(&rand_vec(9 * 11 * 8, 31)));
        let w = upload(gpu, &[3, 3, 8, 8], &rounded(&rand_vec(9 * 8 * 8, 32)));
        let b = upload(gpu, &[8], &rounded(&rand_vec(8, 33)));
        k::conv2d_fused_forward(gpu, &x, &w, Some(&b), 1, 1, false, None).unwrap();
        let pipelines = gpu.pipeline_count_of("conv2d_subgroup");
        assert_eq!(pipelines > 0, gpu.subgroup_size.is_some(), "the subgroup family runs the implicit kernel");
        k::conv2d_fused_forward(gpu, &x, &w, Some(&b), 1, 1, true, None).unwrap();
        assert_eq!(gpu.pipeline_count_of("conv2d_subgroup"), pipelines, "conv(relu(x)) made a pipeline of its own");
        let step = |relu_input| ConvStep { weight: &w, bias: Some(&b), stride: 1, pad: 1, relu_input };
        let y = conv2d_chain_forward(gpu, &x, None, &[step(true), step(false)], None).unwrap();
        assert_eq!(y.shape(), &[1, 9, 11, 8]);
        assert_eq!(gpu.pipeline_count_of("conv2d_subgroup"), pipelines, "a texture output made a pipeline of its own");
    });
}

#[test]
fn a_weight_held_only_as_its_texture_runs_on_every_path() {
    // A model that only infers frees its head's convolution weights once they are staged for the
    // implicit-im2col kernel. An input past the texture side then runs the im2col GEMM (Cout a
    // multiple of 4), reading the same texture where its tile is the convolution's (Cout 12) and
    // packing from the buffer given back from it where not (Cout 96 at 8 lanes: the GEMM's two
    // column groups a lane pad it to 128 columns, the convolution's one to 96), or the direct
    // kernel (Cout 1, the head's last convolution, and 6), which reads that buffer
    // (matmul_unpack): the output must be that of the same weight kept, bit for bit, and the
    // reference's.
    with_each_gpu(|gpu| {
        let side = gpu.max_texture_side() as usize;
        for (i, (cin, cout, kh, pad)) in
            [(8usize, 12usize, 3usize, 1usize), (8, 96, 3, 1), (8, 1, 1, 0), (12, 6, 3, 1)].into_iter().enumerate()
        {
            let fits = ConvDims { batch: 1, in_h: 5, in_w: 6, cin, cout, kh, kw: kh, stride: 1, pad };
            // x staged as a texture would be side * 4 / cin + 1 pixels wide: past the side.
            let wide = ConvDims { in_h: kh, in_w: side * 4 / cin + 1, ..fits };
            let w = rounded(&rand_vec(kh * kh * cin * cout, 40 + i as u64));
            let b = rounded(&rand_vec(cout, 50 + i as u64));
            let shape = [kh, kh, cin, cout];
            let kept = upload(gpu, &shape, &w);
            let held = upload(gpu, &shape, &w);
            let bias = upload(gpu, &[cout], &b);
            let released = odgpu::kernels::conv2d_subgroup::hold_weight_as_texture(gpu, &held).unwrap();
            assert_eq!(released, gpu.subgroup_size.is_some(), "held as a texture where the subgroup kernels run");
            assert_eq!(held.is_released(), released);
            for (what, d) in [("an input that fits", fits), ("an input past the texture side", wide)] {
                let xs = rounded(&rand_vec(d.batch * d.in_h * d.in_w * cin, 60 + i as u64));
                let x = upload(gpu, &[d.batch, d.in_h, d.in_w, cin], &xs);
                let want = read(gpu, &k::conv2d_forward(gpu, &x, &kept, Some(&bias), 1, pad).unwrap());
                let got = read(gpu, &k::conv2d_forward(gpu, &x, &held, Some(&bias), 1, pad).unwrap());
                assert!(got == want, "{cin}->{cout} {kh}x{kh}, {what}: differs from the kept weight's");
                let reference = cpu::conv2d_forward(&d, &xs, &w, Some(&b));
                assert_close(&format!("{cin}->{cout} {kh}x{kh}, {what}"), &got, &reference, 1e-5, 1e-5);
            }
        }
    });
}
