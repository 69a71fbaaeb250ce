//! shaders/attention.wgsl against reference::attention.

use odgpu::kernels::attention as k;
use odgpu::kernels::vit_fused;
use odgpu::reference::attention::{self as cpu, Dims};

use crate::common::*;

#[test]
fn attention_forward_and_backward_match_reference() {
    // Every forward path: the subgroup-broadcast kernel (head dims that split over the lanes),
    // the per-query kernel (the rest) and, on the portable device, the tiled-GEMM one.
    with_each_gpu(|gpu| {
        // Token counts around the 64-wide workgroup, one token, batch > 1, head dims 4..64.
        for &(batch, tokens, heads, hd) in
            &[(1, 1, 1, 4), (2, 5, 3, 8), (1, 63, 2, 16), (1, 65, 1, 64), (2, 17, 6, 64), (1, 64, 2, 32), (1, 1, 1, 64)]
        {
            let d = Dims { batch, tokens, heads, head_dim: hd };
            let width = 3 * heads * hd;
            let qkv: Vec<f64> =
                rounded(&rand_vec(batch * tokens * width, tokens as u64).iter().map(|v| v * 2.0).collect::<Vec<_>>());
            let t = upload(gpu, &[batch, tokens, width], &qkv);
            let (out, lse) = k::attention_forward(gpu, &t, heads).unwrap();
            assert_eq!(lse.shape(), &[batch, heads, tokens]);
            let what = format!("attention_forward {batch}x{tokens} {heads}x{hd}");
            assert_close(&what, &read(gpu, &out), &cpu::attention_forward(&d, &qkv), 1e-5, 1e-4);
            let dout = rounded(&rand_vec(batch * tokens * heads * hd, 99));
            let dqkv = gpu.empty(&[batch, tokens, width]).unwrap();
            k::attention_backward(gpu, &t, &out, &lse, &upload(gpu, out.shape(), &dout), heads, &dqkv, false).unwrap();
            let what = format!("attention_backward {batch}x{tokens} {heads}x{hd}");
            assert_close(&what, &read(gpu, &dqkv), &cpu::attention_backward(&d, &qkv, &dout), 1e-4, 1e-3);
        }
    });
}

#[test]
fn attention_in_chunks_of_query_rows_matches_reference_and_accumulates() {
    // The portable path computes the scores a chunk of query rows at a time: chunks that do
    // not divide the tokens (the forward 12 rows of 65, the backward 4), keys and values
    // gathered over the chunks, into a dqkv written over or added to. The other paths
    // ignore the chunk and must agree all the same: head dim 8 takes the per-query kernels on
    // a subgroup device, 64 the subgroup backward (37 tokens: a part block and a part
    // workgroup of rows at every width).
    with_each_gpu(|gpu| {
        for (batch, tokens, heads, hd) in [(2, 65, 3, 8), (2, 37, 2, 64)] {
            let d = Dims { batch, tokens, heads, head_dim: hd };
            let width = 3 * heads * hd;
            let chunk = 4 * heads * tokens * 12;
            let qkv = rounded(&rand_vec(batch * tokens * width, 7).iter().map(|v| v * 2.0).collect::<Vec<_>>());
            let t = upload(gpu, &[batch, tokens, width], &qkv);
            let (out, lse) = k::attention_forward_in_chunks(gpu, &t, heads, chunk).unwrap();
            assert_close(
                "attention_forward in chunks",
                &read(gpu, &out),
                &cpu::attention_forward(&d, &qkv),
                1e-5,
                1e-4,
            );
            let dout = rounded(&rand_vec(batch * tokens * heads * hd, 8));
            let held = rounded(&rand_vec(batch * tokens * width, 9));
            let g = upload(gpu, out.shape(), &dout);
            let grad = cpu::attention_backward(&d, &qkv, &dout);
            for accumulate in [false, true] {
                // dqkv holds something either way: written over, or added to.
                let dqkv = upload(gpu, &[batch, tokens, width], &held);
                k::attention_backward_in_chunks(gpu, &t, &out, &lse, &g, heads, &dqkv, accumulate, chunk).unwrap();
                let want: Vec<f64> = grad.iter().zip(&held).map(|(g, h)| if accumulate { g + h } else { *g }).collect();
                let what =
                    format!("attention_backward in chunks, {tokens} tokens, {heads}x{hd}, accumulate {accumulate}");
                assert_close(&what, &read(gpu, &dqkv), &want, 1e-4, 1e-3);
            }
        }
    });
}

#[test]
fn attention_backward_is_finite_where_every_score_is_far_below_zero() {
    // q . k * scale near -128 for every pair: the log-sum-exp is about -124 and exp(-lse) is
    // infinite in f32, so a backward that let the zero-padded tokens past the last block (score
    // 0) into P would multiply infinity by their zero rows. 37 tokens: padding at every width.
    with_each_gpu(|gpu| {
        let (batch, tokens, heads, hd) = (1, 37, 2, 64);
        let d = Dims { batch, tokens, heads, head_dim: hd };
        let dim = heads * hd;
        let noise = rand_vec(tokens * 3 * dim, 21);
        let qkv: Vec<f64> = (0..tokens * 3 * dim)
            .map(|i| match (i % (3 * dim)) / dim {
                0 => 4.0,
                1 => -4.0 + 0.05 * noise[i],
                _ => noise[i],
            })
            .collect();
        let qkv = rounded(&qkv);
        let t = upload(gpu, &[batch, tokens, 3 * dim], &qkv);
        let (out, lse) = k::attention_forward(gpu, &t, heads).unwrap();
        assert!(read(gpu, &lse).iter().all(|&l| l < -100.0), "the scores are not as low as this test needs");
        let dout = rounded(&rand_vec(tokens * dim, 22));
        let dqkv = gpu.empty(&[batch, tokens, 3 * dim]).unwrap();
        k::attention_backward(gpu, &t, &out, &lse, &upload(gpu, out.shape(), &dout), heads, &dqkv, false).unwrap();
        assert_close(
            "attention_backward, scores near -128",
            &read(gpu, &dqkv),
            &cpu::attention_backward(&d, &qkv, &dout),
            1e-4,
            1e-3,
        );
    });
}

#[test]
fn attention_memory_is_linear_in_tokens() {
    // The forward allocates out and lse, and on the portable path a bounded chunk of scores:
    // no buffer of tokens^2 entries.
    with_each_gpu(|gpu| {
        let (tokens, heads, hd) = (1369, 6, 64);
        let qkv = gpu.zeros(&[1, tokens, 3 * heads * hd]).unwrap();
        gpu.sync().unwrap();
        gpu.reset_peak_memory();
        let before = gpu.memory().1;
        let tex_before = gpu.texture_bytes();
        let (out, lse) = k::attention_forward(gpu, &qkv, heads).unwrap();
        let grown = gpu.memory().1 - before + gpu.texture_bytes() - tex_before;
        // out, lse, and q, k and v staged as textures (padded to whole tiles): all linear in the
        // token count.
        let linear = out.bytes() + lse.bytes() + 3 * out.bytes();
        let chunk = if gpu.subgroup_size.is_none() { k::SCORE_CHUNK_BYTES as u64 } else { 0 };
        assert!(
            grown <= linear * 9 / 8 + chunk + 4096,
            "attention allocated {grown} bytes; linear needs {linear}, plus {chunk} of scores"
        );
        assert!(
            (grown as usize) < tokens * tokens * 4 * heads,
            "an N x N buffer per head would be {} bytes",
            tokens * tokens * 4 * heads
        );
        // The backward: dqkv (the caller's), the row statistics and, staged or not, q, k, v
        // and dout (linear), plus on the portable path its three score buffers of one chunk.
        let (dout, dqkv) = (gpu.zeros(out.shape()).unwrap(), gpu.zeros(qkv.shape()).unwrap());
        gpu.sync().unwrap();
        gpu.reset_peak_memory();
        let (before, tex_before) = (gpu.memory().1, gpu.texture_bytes());
        k::attention_backward(gpu, &qkv, &out, &lse, &dout, heads, &dqkv, false).unwrap();
        gpu.sync().unwrap();
        let grown = gpu.memory().1 - before + gpu.texture_bytes() - tex_before;
        let linear = 2 * lse.bytes() + 4 * out.bytes();
        // The pool may hand out a free buffer of up to twice the size asked.
        let allowed = 2 * (linear * 9 / 8 + chunk) + 4096;
        assert!(grown <= allowed, "attention_backward allocated {grown} bytes, more than {allowed}");
        assert!((grown as usize) < tokens * tokens * 4 * heads, "the backward allocated {grown} bytes: N x N per head");
    });
}

#[test]
fn attention_rejects_bad_shapes() {
    with_gpu(|gpu| {
        let qkv = gpu.zeros(&[1, 4, 30]).unwrap();
        assert!(k::attention_forward(gpu, &qkv, 4).is_err(), "30 columns are not 3 * 4 heads");
        let qkv = gpu.zeros(&[1, 4, 18]).unwrap();
        assert!(k::attention_forward(gpu, &qkv, 2).is_err(), "head dim 3 is not a multiple of 4");
    });
}

#[test]
fn attention_cpu_backward_matches_finite_differences() {
    let d = Dims { batch: 1, tokens: 3, heads: 2, head_dim: 2 };
    let qkv = rand_vec(3 * 12, 1);
    let r = rand_vec(3 * 4, 2);
    let fd = finite_diff(&qkv, 1e-6, |q| dot(&r, &cpu::attention_forward(&d, q)));
    assert_close64("attention dqkv", &cpu::attention_backward(&d, &qkv, &r), &fd, 1e-7, 1e-5);
}

#[test]
fn attention_projection_and_residual_match_reference() {
    // residual + gamma * (attention(qkv) @ w^T + b), the attention storing O straight into the
    // projection's operand texture where the subgroup forward runs (batch 2: rows of the second
    // image follow the first's; D = 128 and 64, whole broadcast chunks at 4 to 16 lanes), and a
    // head dim of 8, which the subgroup forward does not take (the buffer path); tokens off the
    // GEMM's row tile.
    use odgpu::kernels::matmul::MatmulShape;
    use odgpu::reference::matmul as mm;
    with_each_gpu(|gpu| {
        for &(batch, tokens, heads, hd, n) in &[(2, 37, 2, 64, 96), (1, 70, 1, 64, 64), (1, 9, 3, 8, 12)] {
            let d = Dims { batch, tokens, heads, head_dim: hd };
            let (width, dim) = (3 * heads * hd, heads * hd);
            let qkv = rounded(&rand_vec(batch * tokens * width, 7 + tokens as u64));
            let w = rounded(&rand_vec(n * dim, 8));
            let b = rounded(&rand_vec(n, 9));
            let gamma = rounded(&rand_vec(n, 10));
            let res = rounded(&rand_vec(batch * tokens * n, 11));
            let o = cpu::attention_forward(&d, &qkv);
            let s = MatmulShape { trans_b: true, ..MatmulShape::new(batch * tokens, n, dim) };
            let y = mm::matmul_forward(&s, &o, &w, Some(&b));
            let want: Vec<f64> = y.iter().enumerate().map(|(j, v)| res[j] + gamma[j % n] * v).collect();
            let got = vit_fused::attention_proj_residual_forward(
                gpu,
                &upload(gpu, &[batch, tokens, width], &qkv),
                heads,
                &upload(gpu, &[n, dim], &w),
                &upload(gpu, &[n], &b),
                &upload(gpu, &[n], &gamma),
                &upload(gpu, &[batch, tokens, n], &res),
            )
            .unwrap();
            assert_eq!(got.shape(), &[batch, tokens, n]);
            let what = format!("attention projection {batch}x{tokens} {heads}x{hd} -> {n}");
            assert_close(&what, &read(gpu, &got), &want, 1e-5 * (dim as f64).sqrt(), 1e-4);
        }
    });
}
