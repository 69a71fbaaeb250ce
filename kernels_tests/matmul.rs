//! The GEMM against reference::matmul: matmul_into on either family (the subgroup kernel with its
//! operands packed by matmul_pack, or the portable tiled kernel), the general kernel
//! (matmul_general_into), and the fused ViT-block ops.

use odgpu::kernels::matmul::{self, MatmulShape};
use odgpu::kernels::{matmul_staging, vit_fused};
use odgpu::reference::matmul as cpu;

use crate::common::*;

fn check(gpu: &odgpu::gpu::Gpu, s: MatmulShape, with_bias: bool, accumulate: bool, seed: u64) {
    check_kernel(gpu, s, with_bias, accumulate, seed, false)
}

/// `check` on `matmul_into` (the family the device runs), or with `general` on the naive general
/// kernel (shaders/matmul.wgsl, the benchmark's baseline).
fn check_kernel(gpu: &odgpu::gpu::Gpu, s: MatmulShape, with_bias: bool, accumulate: bool, seed: u64, general: bool) {
    let ba = if s.broadcast_a { 1 } else { s.batch };
    let bb = if s.broadcast_b { 1 } else { s.batch };
    let a = rounded(&rand_vec(ba * s.m * s.k, seed));
    let b = rounded(&rand_vec(bb * s.k * s.n, seed + 1));
    let bias = rounded(&rand_vec(s.n, seed + 2));
    let c0 = rounded(&rand_vec(s.batch * s.m * s.n, seed + 3));
    let ta = upload(gpu, &[ba, if s.trans_a { s.k } else { s.m }, if s.trans_a { s.m } else { s.k }], &a);
    let tb = upload(gpu, &[bb, if s.trans_b { s.n } else { s.k }, if s.trans_b { s.k } else { s.n }], &b);
    let tbias = upload(gpu, &[s.n], &bias);
    let tc = upload(gpu, &[s.batch, s.m, s.n], &c0);
    let alpha = 0.75;
    let launch = if general { matmul::matmul_general_into } else { matmul::matmul_into };
    launch(gpu, &s, &ta, &tb, with_bias.then_some(&tbias), &tc, alpha, accumulate).unwrap();
    let prod = cpu::matmul_forward(&s, &a, &b, None);
    let want: Vec<f64> = (0..prod.len())
        .map(|i| {
            alpha as f64 * prod[i] + if with_bias { bias[i % s.n] } else { 0.0 } + if accumulate { c0[i] } else { 0.0 }
        })
        .collect();
    let what =
        format!("matmul {:?} bias={with_bias} acc={accumulate} subgroups={:?} general={general}", s, gpu.subgroup_size);
    // f32 sums of k products of values in [-1, 1]: error grows like sqrt(k) ulps.
    assert_close(&what, &read(gpu, &tc), &want, 1e-5 * (s.k as f64).sqrt() + 1e-6, 1e-5);
}

/// Shapes that are not multiples of the 12-row tile, the 4*SG column tile, the 4*SG K chunk or
/// of 4 at all; one-element edges; batches with and without broadcast operands.
fn awkward() -> Vec<MatmulShape> {
    let mut v = Vec::new();
    for &(m, n, k) in &[(1, 1, 1), (13, 36, 40), (25, 33, 17), (7, 5, 3), (12, 32, 32), (37, 100, 68), (2, 130, 257)] {
        for &(ta, tb) in &[(false, false), (false, true), (true, false), (true, true)] {
            v.push(MatmulShape { trans_a: ta, trans_b: tb, ..MatmulShape::new(m, n, k) });
        }
    }
    v.push(MatmulShape { batch: 3, ..MatmulShape::new(14, 20, 24) });
    v.push(MatmulShape { batch: 3, broadcast_b: true, trans_b: true, ..MatmulShape::new(9, 12, 28) });
    v.push(MatmulShape { batch: 2, broadcast_a: true, trans_a: true, ..MatmulShape::new(5, 8, 6) });
    v
}

#[test]
fn matmul_forward_matches_reference_on_awkward_shapes() {
    with_each_gpu(|gpu| {
        for (i, s) in awkward().into_iter().enumerate() {
            check(gpu, s, i % 2 == 0, i % 3 == 0, 10 + i as u64);
        }
    });
}

#[test]
fn matmul_general_matches_reference_on_awkward_shapes() {
    with_gpu(|gpu| {
        for (i, s) in awkward().into_iter().enumerate() {
            check_kernel(gpu, s, i % 2 == 0, i % 3 == 0, 70 + i as u64, true);
        }
    });
}

#[test]
fn matmul_is_correct_with_every_tile_shape() {
    // On the subgroup family the tile real GPUs get (8x1) and others; on the portable family its
    // tiles (WG x RM x CN x BK), the plans' and odd ones.
    with_gpu(|gpu| {
        let cases: Vec<Box<dyn Fn()>> = match gpu.subgroup_size {
            Some(_) => [(8, 1), (12, 3), (5, 2), (32, 2)]
                .into_iter()
                .map(|t| Box::new(move || gpu.tiles.set_gemm_tile(Some(t))) as Box<dyn Fn()>)
                .collect(),
            None => ["16x1x1x16", "8x2x2x16", "8x4x4x8", "4x1x2x16"]
                .into_iter()
                .map(|t| {
                    let tile = odgpu::tiles::parse_tiled_tile(t).unwrap();
                    Box::new(move || gpu.tiles.set_tiled_tile(Some(tile))) as Box<dyn Fn()>
                })
                .collect(),
        };
        for set in cases {
            set();
            for (i, s) in awkward().into_iter().enumerate().step_by(3) {
                check(gpu, s, i % 2 == 0, i % 4 == 0, 40 + i as u64);
            }
        }
        gpu.tiles.set_gemm_tile(None);
        gpu.tiles.set_tiled_tile(None);
    });
}

#[test]
fn matmul_forward_matches_reference_at_vit_width() {
    // A ViT-S-like slice: K a multiple of the chunk, N of the column tile, M not of the row tile.
    with_gpu(|gpu| {
        check(gpu, MatmulShape { trans_b: true, ..MatmulShape::new(50, 384, 96) }, true, false, 3);
        check(gpu, MatmulShape::new(29, 64, 384), false, true, 4);
    });
}

#[test]
fn matmul_rejects_mismatched_operands() {
    with_gpu(|gpu| {
        let a = gpu.zeros(&[3, 4]).unwrap();
        let b = gpu.zeros(&[5, 6]).unwrap();
        let err = matmul::matmul_forward(gpu, &MatmulShape::new(3, 6, 4), &a, &b, None).unwrap_err();
        assert!(err.to_string().contains("B has shape"), "{err}");
    });
}

#[test]
fn matmul_splits_operands_larger_than_a_texture() {
    // Past the device's texture side (16384 on lavapipe) the subgroup path tiles M and
    // accumulates over K chunks; both must give the same result as one pass.
    with_gpu(|gpu| {
        let side = gpu.max_texture_side() as usize;
        check(gpu, MatmulShape::new(side + 37, 12, 20), true, false, 21);
        check(gpu, MatmulShape { trans_a: true, ..MatmulShape::new(5, 8, side + 100) }, true, true, 22);
    });
}

#[test]
fn a_staged_weight_is_restaged_after_it_changes() {
    // The B operand's texture is reused while B is unchanged; a kernel writing B (as AdamW
    // does) or a host overwrite must make the next matmul see the new values.
    with_gpu(|gpu| {
        let s = MatmulShape { trans_b: true, ..MatmulShape::new(9, 16, 12) };
        let x = rounded(&rand_vec(9 * 12, 1));
        let w1 = rounded(&rand_vec(16 * 12, 2));
        let (tx, tw) = (upload(gpu, &[9, 12], &x), upload(gpu, &[16, 12], &w1));
        let run = |w: &[f64]| {
            let y = matmul::matmul_forward(gpu, &s, &tx, &tw, None).unwrap();
            assert_close(
                "matmul with the current weight",
                &read(gpu, &y),
                &cpu::matmul_forward(&s, &x, w, None),
                1e-5,
                1e-5,
            );
        };
        run(&w1);
        run(&w1);
        let doubled = odgpu::kernels::elementwise::scale_forward(gpu, &tw, 2.0).unwrap();
        odgpu::kernels::elementwise::scale_into(gpu, &doubled, 1.0, &tw, false).unwrap();
        run(&w1.iter().map(|v| 2.0 * v).collect::<Vec<_>>());
        let w3 = rounded(&rand_vec(16 * 12, 3));
        gpu.overwrite(&tw, &to_f32(&w3)).unwrap();
        run(&w3);
    });
}

/// A GEMM whose A operand is m x kpad (kpad: k padded to the subgroup GEMM's broadcast chunk)
/// packs a texture of that size full of NaNs and returns it to the pool, where the next operand
/// texture of that size is taken from: whatever stores an operand must write its padding.
fn leave_nan_texture(gpu: &odgpu::gpu::Gpu, m: usize, k: usize) {
    let kpad = k.next_multiple_of(4 * gpu.subgroup_size.unwrap_or(1) as usize);
    let s = MatmulShape::new(m, 4, kpad);
    // B too: its texture may have the size asked for, and the pool hands out the last returned.
    let a = upload(gpu, &[m, kpad], &vec![f64::NAN; m * kpad]);
    let (b, c) = (upload(gpu, &[kpad, 4], &vec![f64::NAN; kpad * 4]), upload(gpu, &[m, 4], &vec![0.0; m * 4]));
    matmul::matmul_into(gpu, &s, &a, &b, None, &c, 1.0, false).unwrap();
}

#[test]
fn mlp_scaled_residual_matches_reference() {
    // residual + gamma * fc2(gelu(fc1(x))), and with a LayerNorm first, against the composite of
    // reference ops. Hidden widths that are and are not whole broadcast chunks, rows that are not
    // whole tiles, and pooled textures of the operands' sizes left full of NaNs (fc2's B operand
    // is zero past K, which would hide any finite value left in the padding).
    use odgpu::reference::{elementwise as ew, layernorm as ln};
    with_each_gpu(|gpu| {
        for (i, &(m, k, hidden, n)) in [(1, 4, 4, 4), (37, 20, 44, 12), (70, 64, 256, 40)].iter().enumerate() {
            for normed in [false, true] {
                let seed = 950 + 10 * i as u64;
                let x = rounded(&rand_vec(m * k, seed));
                let w1 = rounded(&rand_vec(hidden * k, seed + 1));
                let b1 = rounded(&rand_vec(hidden, seed + 2));
                let w2 = rounded(&rand_vec(n * hidden, seed + 3));
                let b2 = rounded(&rand_vec(n, seed + 4));
                let gamma = rounded(&rand_vec(n, seed + 5));
                let res = rounded(&rand_vec(m * n, seed + 6));
                let (nw, nb) = (rounded(&rand_vec(k, seed + 7)), rounded(&rand_vec(k, seed + 8)));
                let xin = if normed { ln::layernorm_forward(&x, &nw, &nb, 1e-6) } else { x.clone() };
                let s1 = MatmulShape { trans_b: true, ..MatmulShape::new(m, hidden, k) };
                let h = ew::gelu_forward(&cpu::matmul_forward(&s1, &xin, &w1, Some(&b1)));
                let s2 = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, hidden) };
                let y = cpu::matmul_forward(&s2, &h, &w2, Some(&b2));
                let want: Vec<f64> = y.iter().enumerate().map(|(j, v)| res[j] + gamma[j % n] * v).collect();
                let (tx, tnw, tnb) = (upload(gpu, &[m, k], &x), upload(gpu, &[k], &nw), upload(gpu, &[k], &nb));
                let input = if normed {
                    vit_fused::LinearInput::LayerNorm { x: &tx, weight: &tnw, bias: &tnb, eps: 1e-6 }
                } else {
                    vit_fused::LinearInput::Plain(&tx)
                };
                for run in 0..2 {
                    leave_nan_texture(gpu, m, k);
                    leave_nan_texture(gpu, m, hidden);
                    let got = vit_fused::mlp_scaled_residual_forward(
                        gpu,
                        input,
                        &upload(gpu, &[hidden, k], &w1),
                        &upload(gpu, &[hidden], &b1),
                        &upload(gpu, &[n, hidden], &w2),
                        &upload(gpu, &[n], &b2),
                        &upload(gpu, &[n], &gamma),
                        &upload(gpu, &[m, n], &res),
                    )
                    .unwrap();
                    assert_eq!(got.shape(), &[m, n]);
                    let what = format!("mlp_scaled_residual {m}x{k} -> {hidden} -> {n}, norm {normed}, run {run}");
                    assert_close(&what, &read(gpu, &got), &want, 1e-5 * (hidden as f64).sqrt(), 1e-5);
                }
            }
        }
    });
}

#[test]
fn linear_of_a_layernorm_matches_reference() {
    // LayerNorm(x) @ w^T + b with the LayerNorm stored straight into the GEMM's operand
    // texture, for widths that are and are not whole broadcast chunks, batched input shapes,
    // and a NaN-filled pooled texture of the operand's size; and a plain input alike.
    use odgpu::reference::layernorm as ln;
    with_each_gpu(|gpu| {
        // 1032 columns: wider than the LayerNorm keeps in registers at 4 and 8 lanes (it reads
        // x again in each pass there), within it at 16.
        for (i, &(m, k, n)) in [(1, 4, 4), (37, 20, 70), (130, 384, 96), (3, 1032, 8)].iter().enumerate() {
            let seed = 1300 + 10 * i as u64;
            let x = rounded(&rand_vec(m * k, seed));
            let w = rounded(&rand_vec(n * k, seed + 1));
            let b = rounded(&rand_vec(n, seed + 2));
            let (nw, nb) = (rounded(&rand_vec(k, seed + 3)), rounded(&rand_vec(k, seed + 4)));
            let (tx, tnw, tnb) = (upload(gpu, &[1, m, k], &x), upload(gpu, &[k], &nw), upload(gpu, &[k], &nb));
            let (tw, tb) = (upload(gpu, &[n, k], &w), upload(gpu, &[n], &b));
            let s = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, k) };
            for normed in [false, true] {
                let xin = if normed { ln::layernorm_forward(&x, &nw, &nb, 1e-5) } else { x.clone() };
                let want = cpu::matmul_forward(&s, &xin, &w, Some(&b));
                let input = if normed {
                    vit_fused::LinearInput::LayerNorm { x: &tx, weight: &tnw, bias: &tnb, eps: 1e-5 }
                } else {
                    vit_fused::LinearInput::Plain(&tx)
                };
                leave_nan_texture(gpu, m, k);
                let got = vit_fused::linear_forward(gpu, input, &tw, &tb).unwrap();
                assert_eq!(got.shape(), &[1, m, n]);
                let what = format!("linear of {m}x{k} -> {n}, norm {normed}");
                assert_close(&what, &read(gpu, &got), &want, 1e-5 * (k as f64).sqrt(), 1e-5);
            }
        }
    });
}

#[test]
fn linear_scaled_residual_matches_reference() {
    // residual + gamma * (act(x) @ w^T + b) against the composite of reference ops, on the
    // fused GEMM and on the fallback's separate kernels.
    use odgpu::reference::elementwise as ew;
    with_each_gpu(|gpu| {
        for (i, &(m, k, n)) in [(1, 4, 4), (37, 20, 70), (130, 96, 64)].iter().enumerate() {
            for gelu in [false, true] {
                let seed = 900 + 10 * i as u64;
                let x = rounded(&rand_vec(m * k, seed));
                let w = rounded(&rand_vec(n * k, seed + 1));
                let b = rounded(&rand_vec(n, seed + 2));
                let gamma = rounded(&rand_vec(n, seed + 3));
                let res = rounded(&rand_vec(m * n, seed + 4));
                let h = if gelu { ew::gelu_forward(&x) } else { x.clone() };
                let s = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, k) };
                let y = cpu::matmul_forward(&s, &h, &w, Some(&b));
                let want: Vec<f64> = y.iter().enumerate().map(|(j, v)| res[j] + gamma[j % n] * v).collect();
                let got = vit_fused::linear_scaled_residual_forward(
                    gpu,
                    &upload(gpu, &[m, k], &x),
                    &upload(gpu, &[n, k], &w),
                    &upload(gpu, &[n], &b),
                    &upload(gpu, &[n], &gamma),
                    &upload(gpu, &[m, n], &res),
                    gelu,
                )
                .unwrap();
                assert_eq!(got.shape(), &[m, n]);
                let what = format!("linear_scaled_residual {m}x{k} @ {n} gelu={gelu}");
                assert_close(&what, &read(gpu, &got), &want, 1e-5 * (k as f64).sqrt(), 1e-5);
                // The same with gamma folded into w's texture and into b (a model that only
                // infers), staged twice: the second staging must not fold b again.
                let (tw, tb, tg) = (upload(gpu, &[n, k], &w), upload(gpu, &[n], &b), upload(gpu, &[n], &gamma));
                let staged = matmul_staging::stage_scaled_linear(gpu, &tw, &tb, &tg).unwrap();
                assert_eq!(staged, gpu.subgroup_size.is_some() && n % 4 == 0, "{what}: staged with the fold");
                assert_eq!(matmul_staging::stage_scaled_linear(gpu, &tw, &tb, &tg).unwrap(), staged);
                let got = vit_fused::linear_scaled_residual_forward(
                    gpu,
                    &upload(gpu, &[m, k], &x),
                    &tw,
                    &tb,
                    &tg,
                    &upload(gpu, &[m, n], &res),
                    gelu,
                )
                .unwrap();
                assert_close(&format!("{what}, folded"), &read(gpu, &got), &want, 1e-5 * (k as f64).sqrt(), 1e-5);
            }
        }
    });
}
