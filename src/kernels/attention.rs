//! Launchers for shaders/attention.wgsl and attention_subgroup.wgsl, and the portable
//! attention forward and backward built on the tiled GEMM (shaders/matmul_tiled.wgsl) and
//! softmax.wgsl.

use anyhow::{bail, Result};

use super::attention_shape::{subgroup_fits, subgroup_rows, AttentionShape, Params};
use super::attention_subgroup_backward::attention_subgroup_backward;
use super::ensure_shape;
use super::lanes::for_each_lane;
use super::matmul_tiled::{matmul_tiled_into, BatchLayout, OperandA, TiledGemm};
use super::softmax::{self, LsePlacement};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};
use crate::tiles::Tunable;

/// The subgroup forward's body, unrolled over rows and column groups, and over broadcast lanes
/// unless `lane_loop`. `texture_out` stores O as the projection's operand texture and no
/// log-sum-exp (inference: only a backward reads it).
fn subgroup_body(sg: u32, rows: u32, hd4: u32, texture_out: bool, lane_loop: bool) -> String {
    let store = if texture_out { "store_row_texel" } else { "store_row" };
    let groups = hd4 / sg; // vec4 texels of a head per lane, for Q and for O
    let mut s = String::from("    let row0 = wid.x * ROWS;\n    let h = wid.y;\n");
    for r in 0..rows {
        for c in 0..groups {
            s.push_str(&format!(
                "    let q{r}_{c} = textureLoad(tq, vec2<u32>(h * HD4 + {c}u * SG + lane, row0 + {r}u), 0) * p.scale;\n"
            ));
            s.push_str(&format!("    var o{r}_{c} = vec4<f32>(0.0);\n"));
        }
        s.push_str(&format!("    var m{r} = -3.0e38;\n    var l{r} = 0.0;\n"));
    }
    s.push_str("    for (var kb = 0u; kb < p.kblocks; kb = kb + 1u) {\n");
    s.push_str("        let key0 = kb * 4u * SG + 4u * lane;\n        let kx = kb * SG + lane;\n");
    for r in 0..rows {
        s.push_str(&format!("        var s{r} = vec4<f32>(0.0);\n"));
    }
    // S = Q K^T: the dims of chunk c, lane j are 4*(c*SG + j) .. +3. With `lane_loop`
    // (`KernelPlan::lane_loop`) the broadcast lanes are a loop (subgroupShuffle from lane j): as
    // fast on lavapipe (`bench kernels` attention_forward) with an eighth of the code, and
    // lavapipe keeps a pipeline's compiled code resident for its life (vits 518: 4 MB where the
    // unrolled form held 33).
    for c in 0..groups {
        for_each_lane(&mut s, sg, lane_loop, |s, lane| {
            let i = lane.indent();
            let k: Vec<String> = (0..4).map(|t| lane.name(&format!("k{c}_{t}"))).collect();
            for t in 0..4 {
                s.push_str(&format!(
                    "{i}let {} = textureLoad(tkt, vec2<u32>(kx, h * HD4 * 4u + {}), 0);\n",
                    k[t as usize],
                    lane.offset(4, 4 * c * sg + t)
                ));
            }
            for r in 0..rows {
                s.push_str(&format!(
                    "{i}{{ let a = {}; s{r} = s{r} + a.x * {} + a.y * {} + a.z * {} + a.w * {}; }}\n",
                    lane.take(&format!("q{r}_{c}")),
                    k[0],
                    k[1],
                    k[2],
                    k[3]
                ));
            }
        });
    }
    // Online softmax over the block.
    for r in 0..rows {
        s.push_str(&format!(
            "        s{r} = mask_keys(s{r}, key0);\n\
             \x20       let mn{r} = max(m{r}, subgroupMax(max(max(s{r}.x, s{r}.y), max(s{r}.z, s{r}.w))));\n\
             \x20       let corr{r} = exp(m{r} - mn{r});\n\
             \x20       let e{r} = exp(s{r} - vec4<f32>(mn{r}));\n\
             \x20       l{r} = l{r} * corr{r} + subgroupAdd(e{r}.x + e{r}.y + e{r}.z + e{r}.w);\n\
             \x20       m{r} = mn{r};\n"
        ));
        for c in 0..groups {
            s.push_str(&format!("        o{r}_{c} = o{r}_{c} * corr{r};\n"));
        }
    }
    // O += P V: keys 4j .. 4j+3 of the block come from lane j.
    for_each_lane(&mut s, sg, lane_loop, |s, lane| {
        let i = lane.indent();
        let v = |c: u32, t: u32| lane.name(&format!("v{c}_{t}"));
        for c in 0..groups {
            for t in 0..4 {
                s.push_str(&format!(
                    "{i}let {} = textureLoad(tv, vec2<u32>(h * HD4 + {c}u * SG + lane, kb * 4u * SG + {}), 0);\n",
                    v(c, t),
                    lane.offset(4, t)
                ));
            }
        }
        for r in 0..rows {
            s.push_str(&format!("{i}{{ let pb = {};", lane.take(&format!("e{r}"))));
            for c in 0..groups {
                s.push_str(&format!(
                    " o{r}_{c} = o{r}_{c} + pb.x * {} + pb.y * {} + pb.z * {} + pb.w * {};",
                    v(c, 0),
                    v(c, 1),
                    v(c, 2),
                    v(c, 3)
                ));
            }
            s.push_str(" }\n");
        }
    });
    s.push_str("    }\n");
    for r in 0..rows {
        s.push_str(&format!("    let inv{r} = 1.0 / l{r};\n"));
        for c in 0..groups {
            s.push_str(&format!("    {store}(row0 + {r}u, h, {c}u * SG + lane, o{r}_{c} * inv{r});\n"));
        }
        if !texture_out {
            s.push_str(&format!("    store_lse(row0 + {r}u, h, m{r}, l{r}, lane);\n"));
        }
    }
    s
}

/// The subgroup forward's key (public for the shader validation test); `texture_out` stores O
/// as the projection GEMM's operand texture (`store_row_texel`) instead of into a buffer.
pub fn subgroup_key(sg: u32, rows: u32, hd4: u32, texture_out: bool, lane_loop: bool) -> KernelKey {
    KernelKey::new("attention_subgroup", "attention_subgroup_forward")
        .with_consts(format!("const SG: u32 = {sg}u;\nconst ROWS: u32 = {rows}u;\nconst HD4: u32 = {hd4}u;\n"))
        .with_generated(
            |a| subgroup_body(a[0], a[1], a[2], a[3] & 1 == 1, a[3] & 2 == 2),
            [sg, rows, hd4, texture_out as u32 | (lane_loop as u32) << 1],
        )
}

/// Where the subgroup forward writes O.
#[derive(Clone, Copy)]
enum AttnOut<'a> {
    /// out [B, N, D], with each row's log-sum-exp in lse [B, heads, N] for the backward.
    Buffer { out: &'a Tensor, lse: &'a Tensor },
    /// A GEMM's packed A operand: texel (d4, b*N + token), D/4 texels wide.
    Texture(&'a Texture),
}

/// Whether [`attention_into_texture`] runs for this qkv: the subgroup forward takes it and D
/// needs no K padding (is a multiple of `k_multiple`, the GEMM's broadcast chunk).
pub(crate) fn stores_into_texture(gpu: &Gpu, qkv: &Tensor, heads: usize, k_multiple: usize) -> Result<bool> {
    let s = AttentionShape::of(qkv, heads)?;
    Ok(subgroup_fits(gpu, &s).is_some() && s.dim().is_multiple_of(k_multiple))
}

/// O = attention(qkv) stored into `tex` as the projection GEMM's packed A operand (texel
/// (d4, b*N + token); rows past B*N are left as they are), where [`stores_into_texture`] holds.
pub(crate) fn attention_into_texture(gpu: &Gpu, qkv: &Tensor, heads: usize, tex: &Texture) -> Result<()> {
    let s = AttentionShape::of(qkv, heads)?;
    let (w, h) = tex.size();
    if w as usize != s.dim() / 4 || (h as usize) < s.batch * s.tokens {
        bail!("attention: O of {:?} cannot be stored into a {w}x{h} operand texture", qkv.shape());
    }
    if !attention_subgroup_forward(gpu, &s, qkv, AttnOut::Texture(tex))? {
        bail!("attention: the subgroup forward does not take {:?} with {heads} heads", qkv.shape());
    }
    Ok(())
}

/// The forward on the subgroup path, where the head dim splits evenly over the lanes.
fn attention_subgroup_forward(gpu: &Gpu, s: &AttentionShape, qkv: &Tensor, out: AttnOut) -> Result<bool> {
    let Some(sg) = subgroup_fits(gpu, s) else { return Ok(false) };
    gpu.tiles.note_tunable(Tunable::Attention {
        batch: s.batch,
        tokens: s.tokens,
        heads: s.heads,
        head_dim: s.head_dim,
    });
    let hd4 = (s.head_dim / 4) as u32;
    let (sg_us, rows) = (sg as usize, subgroup_rows(gpu, s.head_dim) as usize);
    let keys_pad = s.tokens.div_ceil(4 * sg_us) * 4 * sg_us;
    let (d, ld) = (s.dim(), 3 * s.dim());
    let key = subgroup_key(sg, rows as u32, hd4, matches!(out, AttnOut::Texture(_)), gpu.tiles.plan().lane_loop);
    for b in 0..s.batch {
        let tq = s.rows_texture_padded(gpu, qkv, b, ld, 0, s.tokens.div_ceil(rows) * rows)?;
        let tv = s.rows_texture_padded(gpu, qkv, b, ld, 2 * d, keys_pad)?;
        // K transposed: texel (key/4, dim) = K[key .. key+3, dim].
        let tkt = s.cols_texture(gpu, qkv, b, ld, d, keys_pad)?;
        let p = Params { b: b as u32, kblocks: (keys_pad / (4 * sg_us)) as u32, ..s.params(false)? };
        let groups = [s.tokens.div_ceil(rows) as u32, s.heads as u32, 1];
        let inputs = [tq.sampled(5), tkt.sampled(6), tv.sampled(7)];
        match out {
            AttnOut::Buffer { out, lse } => {
                let binds = [out.rw(2), lse.rw(3)].into_iter().chain(inputs).collect::<Vec<_>>();
                gpu.dispatch(&key, bytemuck::bytes_of(&p), &binds, groups)?
            }
            AttnOut::Texture(t) => {
                let binds = [t.storage(8)].into_iter().chain(inputs).collect::<Vec<_>>();
                gpu.dispatch(&key, bytemuck::bytes_of(&p), &binds, groups)?
            }
        }
    }
    Ok(true)
}

/// Bytes of scores the portable forward holds at once: its memory beyond out and lse is this
/// bound, not N^2 (at 518x518, 1369 tokens and 6 heads, three chunks of 510 query rows; more rows
/// per chunk add memory, not speed, once the GEMMs fill the device).
pub const SCORE_CHUNK_BYTES: usize = 16 << 20;

/// P = softmax(scale * Q K^T) for query rows [q0, q0 + rows) of batch entry `b`, all heads, into
/// `p` ([heads, rows, tokens]), each row's log-sum-exp placed in `lse` by `at`. The forward and
/// the backward (which recomputes P rather than saving it) both call this, so they agree exactly.
#[allow(clippy::too_many_arguments)]
fn chunk_probabilities(
    gpu: &Gpu,
    s: &AttentionShape,
    qkv: &Tensor,
    b: usize,
    q0: usize,
    rows: usize,
    p: &Tensor,
    lse: &Tensor,
    at: LsePlacement,
) -> Result<()> {
    let (d, ld, t, hd, h) = (s.dim(), 3 * s.dim(), s.tokens, s.head_dim, s.heads);
    // S[h, q, key] = scale * Q[b, q0 + q, h] . K[b, key, h]: K read transposed in place.
    let qk = TiledGemm {
        op_a: OperandA::Matrix { trans: false, ld },
        a_base: (b * t + q0) * ld,
        b_base: b * t * ld + d,
        trans_b: true,
        ldb: ld,
        ldc: t,
        batch: BatchLayout { outer: 1, heads: h, a: (0, hd), b: (0, hd), c: (0, rows * t) },
        alpha: 1.0 / (hd as f32).sqrt(),
        ..TiledGemm::new(rows, t, hd, qkv, qkv, p)
    };
    matmul_tiled_into(gpu, &qk)?;
    softmax::softmax_lse_forward(gpu, p, h * rows, t, lse, at)
}

/// The forward on the portable path, as three passes per chunk of query rows (all heads at
/// once): S = scale * Q K^T with the tiled GEMM reading Q and K in place in qkv, a row softmax
/// of S in place that also writes the log-sum-exp, and O = P V with the tiled GEMM writing each
/// head's columns of out. The scores are materialised per chunk, so memory stays bounded at any
/// token count.
fn attention_portable_forward(
    gpu: &Gpu,
    s: &AttentionShape,
    qkv: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    chunk_bytes: usize,
) -> Result<()> {
    let (d, ld, t, hd, h) = (s.dim(), 3 * s.dim(), s.tokens, s.head_dim, s.heads);
    let tq = s.chunk_rows(gpu, chunk_bytes, 1);
    let scores = gpu.empty(&[h * tq * t])?;
    for b in 0..s.batch {
        for q0 in (0..t).step_by(tq) {
            let rows = tq.min(t - q0);
            let at = LsePlacement { base: b * h * t + q0, rows_per_head: rows, head_stride: t };
            chunk_probabilities(gpu, s, qkv, b, q0, rows, &scores, lse, at)?;
            // O[b, q0 + q, h*hd + c] = sum over keys of P[h, q, key] V[b, key, h*hd + c].
            let pv = TiledGemm {
                op_a: OperandA::Matrix { trans: false, ld: t },
                b_base: b * t * ld + 2 * d,
                ldb: ld,
                ldc: d,
                c_base: (b * t + q0) * d,
                batch: BatchLayout { outer: 1, heads: h, a: (0, rows * t), b: (0, hd), c: (0, hd) },
                ..TiledGemm::new(rows, hd, t, &scores, qkv, out)
            };
            matmul_tiled_into(gpu, &pv)?;
        }
    }
    Ok(())
}

/// Returns out [B, N, H*hd] and the log-sum-exp of each score row [B, H, N] (the backward's only
/// saved statistic: memory stays linear in N).
pub fn attention_forward(gpu: &Gpu, qkv: &Tensor, heads: usize) -> Result<(Tensor, Tensor)> {
    attention_forward_in_chunks(gpu, qkv, heads, SCORE_CHUNK_BYTES)
}

/// [`attention_forward`] with the portable path's scores held in chunks of at most
/// `score_chunk_bytes` (the other paths hold no scores and ignore it): tests make it small, so
/// that a few tokens cross chunk boundaries.
pub fn attention_forward_in_chunks(
    gpu: &Gpu,
    qkv: &Tensor,
    heads: usize,
    score_chunk_bytes: usize,
) -> Result<(Tensor, Tensor)> {
    let s = AttentionShape::of(qkv, heads)?;
    let out = gpu.empty(&[s.batch, s.tokens, s.dim()])?;
    let lse = gpu.empty(&[s.batch, s.heads, s.tokens])?;
    if attention_subgroup_forward(gpu, &s, qkv, AttnOut::Buffer { out: &out, lse: &lse })? {
        return Ok((out, lse));
    }
    if gpu.subgroup_size.is_none() {
        attention_portable_forward(gpu, &s, qkv, &out, &lse, score_chunk_bytes)?;
        return Ok((out, lse));
    }
    let (d, ld) = (s.dim(), 3 * s.dim());
    for b in 0..s.batch {
        let k = s.rows_texture(gpu, qkv, b, ld, d)?;
        let v = s.rows_texture(gpu, qkv, b, ld, 2 * d)?;
        let p = Params { b: b as u32, ..s.params(false)? };
        gpu.dispatch(
            &s.key("attention_forward"),
            bytemuck::bytes_of(&p),
            &[qkv.ro(1), out.rw(2), lse.rw(3), k.sampled(10), v.sampled(11)],
            s.groups(),
        )?;
    }
    Ok((out, lse))
}

/// The backward on the portable path, per chunk of query rows (all heads at once), on the tiled
/// GEMM and the softmax kernels, with the scores recomputed rather than saved:
/// S = scale * Q K^T, P = softmax(S) (the forward's very GEMM and softmax, so the forward's P);
/// dP = dO V^T; dS = P * (dP - rowsum(dP * P)) (softmax_backward: that row sum is dO . O);
/// dV += P^T dO, dQ = scale * dS K, dK += scale * dS^T Q. Three score buffers of one chunk are
/// held at once, at most `chunk_bytes` together.
#[allow(clippy::too_many_arguments)]
fn attention_portable_backward(
    gpu: &Gpu,
    s: &AttentionShape,
    qkv: &Tensor,
    dout: &Tensor,
    dqkv: &Tensor,
    accumulate: bool,
    chunk_bytes: usize,
) -> Result<()> {
    let (d, ld, t, hd, h) = (s.dim(), 3 * s.dim(), s.tokens, s.head_dim, s.heads);
    let tq = s.chunk_rows(gpu, chunk_bytes, 3);
    let (p_buf, dp_buf, ds_buf) = (gpu.empty(&[h * tq * t])?, gpu.empty(&[h * tq * t])?, gpu.empty(&[h * tq * t])?);
    // The softmax's log-sum-exp, recomputed with P (the forward's lse is the same numbers).
    let lse_chunk = gpu.empty(&[h * tq])?;
    let scale = 1.0 / (hd as f32).sqrt();
    for b in 0..s.batch {
        for q0 in (0..t).step_by(tq) {
            let rows = tq.min(t - q0);
            let n = h * rows * t;
            let (p, dp, ds) = (p_buf.prefix(n)?, dp_buf.prefix(n)?, ds_buf.prefix(n)?);
            // Entry (h, q, key) of a score chunk is at h * rows * t + q * t + key.
            let scores = (0, rows * t);
            let at = LsePlacement { base: 0, rows_per_head: rows, head_stride: rows };
            chunk_probabilities(gpu, s, qkv, b, q0, rows, &p, &lse_chunk, at)?;
            // dP[h, q, key] = dO[b, q0 + q, h] . V[b, key, h]: V read transposed in place.
            let dov = TiledGemm {
                op_a: OperandA::Matrix { trans: false, ld: d },
                a_base: (b * t + q0) * d,
                b_base: b * t * ld + 2 * d,
                trans_b: true,
                ldb: ld,
                ldc: t,
                batch: BatchLayout { outer: 1, heads: h, a: (0, hd), b: (0, hd), c: scores },
                ..TiledGemm::new(rows, t, hd, dout, qkv, &dp)
            };
            matmul_tiled_into(gpu, &dov)?;
            let rows_of = |x: &Tensor| x.reshape(&[h * rows, t]);
            softmax::softmax_backward(gpu, &rows_of(&p)?, &rows_of(&dp)?, &rows_of(&ds)?, false)?;
            // Keys and values gather over every chunk of queries: the first chunk writes them
            // (unless the caller accumulates), the later ones add.
            let add_kv = accumulate || q0 > 0;
            // dV[b, key, h] (+)= sum over q of P[h, q, key] dO[b, q0 + q, h].
            let dv = TiledGemm {
                op_a: OperandA::Matrix { trans: true, ld: t },
                b_base: (b * t + q0) * d,
                ldb: d,
                ldc: ld,
                c_base: b * t * ld + 2 * d,
                batch: BatchLayout { outer: 1, heads: h, a: scores, b: (0, hd), c: (0, hd) },
                accumulate: add_kv,
                ..TiledGemm::new(t, hd, rows, &p, dout, dqkv)
            };
            matmul_tiled_into(gpu, &dv)?;
            // dQ[b, q0 + q, h] = scale * sum over keys of dS[h, q, key] K[b, key, h].
            let dq = TiledGemm {
                op_a: OperandA::Matrix { trans: false, ld: t },
                b_base: b * t * ld + d,
                ldb: ld,
                ldc: ld,
                c_base: (b * t + q0) * ld,
                batch: BatchLayout { outer: 1, heads: h, a: scores, b: (0, hd), c: (0, hd) },
                alpha: scale,
                accumulate,
                ..TiledGemm::new(rows, hd, t, &ds, qkv, dqkv)
            };
            matmul_tiled_into(gpu, &dq)?;
            // dK[b, key, h] (+)= scale * sum over q of dS[h, q, key] Q[b, q0 + q, h].
            let dk = TiledGemm {
                op_a: OperandA::Matrix { trans: true, ld: t },
                b_base: (b * t + q0) * ld,
                ldb: ld,
                ldc: ld,
                c_base: b * t * ld + d,
                batch: BatchLayout { outer: 1, heads: h, a: scores, b: (0, hd), c: (0, hd) },
                alpha: scale,
                accumulate: add_kv,
                ..TiledGemm::new(t, hd, rows, &ds, qkv, dqkv)
            };
            matmul_tiled_into(gpu, &dk)?;
        }
    }
    Ok(())
}

/// Writes (or adds) dqkv from dout, given the forward's qkv, out and lse.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    gpu: &Gpu,
    qkv: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    dout: &Tensor,
    heads: usize,
    dqkv: &Tensor,
    accumulate: bool,
) -> Result<()> {
    attention_backward_in_chunks(gpu, qkv, out, lse, dout, heads, dqkv, accumulate, SCORE_CHUNK_BYTES)
}

/// [`attention_backward`] with the portable path's scores held in chunks of at most
/// `score_chunk_bytes` (see [`attention_forward_in_chunks`]).
#[allow(clippy::too_many_arguments)]
pub fn attention_backward_in_chunks(
    gpu: &Gpu,
    qkv: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    dout: &Tensor,
    heads: usize,
    dqkv: &Tensor,
    accumulate: bool,
    score_chunk_bytes: usize,
) -> Result<()> {
    let s = AttentionShape::of(qkv, heads)?;
    ensure_shape("attention_backward out", out, &[s.batch, s.tokens, s.dim()])?;
    ensure_shape("attention_backward dout", dout, &[s.batch, s.tokens, s.dim()])?;
    ensure_shape("attention_backward lse", lse, &[s.batch, s.heads, s.tokens])?;
    ensure_shape("attention_backward dqkv", dqkv, qkv.shape())?;
    if attention_subgroup_backward(gpu, &s, qkv, out, lse, dout, dqkv, accumulate)? {
        return Ok(());
    }
    if gpu.subgroup_size.is_none() {
        return attention_portable_backward(gpu, &s, qkv, dout, dqkv, accumulate, score_chunk_bytes);
    }
    let delta = gpu.empty(&[s.batch, s.heads, s.tokens])?;
    let (d, ld) = (s.dim(), 3 * s.dim());
    for b in 0..s.batch {
        let p = Params { b: b as u32, ..s.params(accumulate)? };
        let k = s.rows_texture(gpu, qkv, b, ld, d)?;
        let v = s.rows_texture(gpu, qkv, b, ld, 2 * d)?;
        gpu.dispatch(
            &s.key("attention_backward_query"),
            bytemuck::bytes_of(&p),
            &[qkv.ro(1), out.ro(4), dout.ro(5), lse.ro(6), delta.rw(7), dqkv.rw(8), k.sampled(10), v.sampled(11)],
            s.groups(),
        )?;
        drop((k, v));
        let q = s.rows_texture(gpu, qkv, b, ld, 0)?;
        let g = s.rows_texture(gpu, dout, b, d, 0)?;
        gpu.dispatch(
            &s.key("attention_backward_key"),
            bytemuck::bytes_of(&p),
            &[qkv.ro(1), lse.ro(6), dqkv.rw(8), delta.ro(9), q.sampled(10), g.sampled(11)],
            s.groups(),
        )?;
    }
    Ok(())
}
