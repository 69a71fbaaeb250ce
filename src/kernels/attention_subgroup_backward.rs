//! Launcher for shaders/attention_subgroup_backward.wgsl: the attention backward on the
//! subgroup-broadcast scheme, a query kernel (dQ and D = rowsum(dO * O)) then a key kernel
//! (dK, dV) per batch entry, both recomputing P from the forward's log-sum-exp.

use anyhow::Result;

use super::attention_shape::{subgroup_fits, AttentionShape, Params};
use crate::gpu::{Gpu, KernelKey, Tensor};
use crate::tiles::{Config, Tunable, TunedKernel};

/// Held rows per workgroup. More rows amortise each lane's texel loads over more products, at
/// the price of registers and code: each row holds four (query) or six (key) vec4 per column
/// group, so the adapter's kernel plan bounds rows x column groups (`tiles::plan`).
fn backward_rows(gpu: &Gpu, head_dim: usize, groups: u32) -> u32 {
    let (rows, from) = match gpu.tiles.tuned().attention_backward.get(head_dim) {
        Some((r, exact)) => (r, if exact { "tuned" } else { "tuned, any shape" }),
        None => (gpu.tiles.plan().attention_backward_rows(groups), "plan"),
    };
    gpu.tiles.note_tile(TunedKernel::AttentionBackward, head_dim, Config::Rows(rows), from);
    rows
}

/// Which of the two kernels.
#[derive(Clone, Copy, PartialEq)]
pub enum Side {
    /// Holds query rows: dQ, and D.
    Query,
    /// Holds key rows: dK and dV.
    Key,
}

/// The body of either kernel, unrolled over held rows, broadcast lanes and column groups.
/// Names: a/b the held rows (q and dO, or scale*k and v), ga/gb their gradients (dq; dk and dv),
/// ca/cb the streamed tokens' columns (K^T and V^T, or Q^T and dO^T), ra/rb their rows (K; Q and dO).
fn backward_body(sg: u32, rows: u32, hd4: u32, side: Side) -> String {
    let key_side = side == Side::Key;
    let groups = hd4 / sg; // vec4 texels of a head per lane
    let mut s = String::from("    let row0 = wid.x * ROWS;\n    let h = wid.y;\n");
    for r in 0..rows {
        s.push_str(&format!("    let hr{r} = held_row(row0 + {r}u);\n"));
        let src_b = if key_side {
            s.push_str(&format!(
                "    let at_a{r} = qkv_at(p.b, hr{r}, 1u, h);\n    let at_b{r} = qkv_at(p.b, hr{r}, 2u, h);\n"
            ));
            "qkv"
        } else {
            s.push_str(&format!(
                "    let at_a{r} = qkv_at(p.b, hr{r}, 0u, h);\n    let at_b{r} = out_at(p.b, hr{r}, h);\n"
            ));
            "dout"
        };
        for c in 0..groups {
            s.push_str(&format!("    let a{r}_{c} = qkv[at_a{r} + {c}u * SG + lane] * p.scale;\n"));
            s.push_str(&format!("    let b{r}_{c} = {src_b}[at_b{r} + {c}u * SG + lane];\n"));
            s.push_str(&format!("    var ga{r}_{c} = vec4<f32>(0.0);\n"));
            if key_side {
                s.push_str(&format!("    var gb{r}_{c} = vec4<f32>(0.0);\n"));
            }
        }
        if !key_side {
            let terms: Vec<String> =
                (0..groups).map(|c| format!("dot(b{r}_{c}, o_in[at_b{r} + {c}u * SG + lane])")).collect();
            s.push_str(&format!("    let d{r} = subgroupAdd({});\n", terms.join(" + ")));
            s.push_str(&format!("    let lse{r} = vec4<f32>(lse_in[stat_at(h, hr{r})]);\n"));
        }
    }
    s.push_str("    for (var blk = 0u; blk < p.kblocks; blk = blk + 1u) {\n");
    s.push_str("        let t0 = blk * 4u * SG + 4u * lane;\n        let tx = blk * SG + lane;\n");
    if key_side {
        s.push_str("        let lse_t = lse4(h, t0);\n        let d_t = delta4(h, t0);\n");
    }
    for r in 0..rows {
        s.push_str(&format!("        var s{r} = vec4<f32>(0.0);\n        var dp{r} = vec4<f32>(0.0);\n"));
    }
    // S and dP: the dims of chunk c, lane j are 4*(c*SG + j) .. +3.
    let dot4 = |acc: &str, x: &str, m: &str| {
        format!("{acc} = {acc} + {x}.x * {m}_0 + {x}.y * {m}_1 + {x}.z * {m}_2 + {x}.w * {m}_3;")
    };
    for c in 0..groups {
        for j in 0..sg {
            for t in 0..4 {
                let dim = 4 * (c * sg + j) + t;
                for (name, tex) in [("ca", "t_cols_a"), ("cb", "t_cols_b")] {
                    s.push_str(&format!(
                        "        let {name}{c}_{j}_{t} = textureLoad({tex}, vec2<u32>(tx, h * HD4 * 4u + {dim}u), 0);\n"
                    ));
                }
            }
            for r in 0..rows {
                s.push_str(&format!(
                    "        {{ let x = subgroupBroadcast(a{r}_{c}, {j}u); {} let y = subgroupBroadcast(b{r}_{c}, {j}u); {} }}\n",
                    dot4(&format!("s{r}"), "x", &format!("ca{c}_{j}")),
                    dot4(&format!("dp{r}"), "y", &format!("cb{c}_{j}")),
                ));
            }
        }
    }
    for r in 0..rows {
        if key_side {
            s.push_str(&format!(
                "        let pr{r} = live(exp(s{r} - lse_t), t0);\n        let ds{r} = pr{r} * (dp{r} - d_t);\n"
            ));
        } else {
            s.push_str(&format!("        let ds{r} = live(exp(s{r} - lse{r}), t0) * (dp{r} - vec4<f32>(d{r}));\n"));
        }
    }
    // The gradients: streamed tokens 4j .. 4j+3 of the block come from lane j.
    for j in 0..sg {
        for c in 0..groups {
            for t in 0..4 {
                let tok = 4 * j + t;
                let mut texs = vec![("ra", "t_rows_a")];
                if key_side {
                    texs.push(("rb", "t_rows_b"));
                }
                for (name, tex) in texs {
                    s.push_str(&format!(
                        "        let {name}{j}_{c}_{t} = textureLoad({tex}, vec2<u32>(h * HD4 + {c}u * SG + lane, blk * 4u * SG + {tok}u), 0);\n"
                    ));
                }
            }
        }
        for r in 0..rows {
            s.push_str(&format!("        {{ let x = subgroupBroadcast(ds{r}, {j}u);"));
            for c in 0..groups {
                s.push_str(&format!(" {}", dot4(&format!("ga{r}_{c}"), "x", &format!("ra{j}_{c}"))));
            }
            if key_side {
                s.push_str(&format!(" let y = subgroupBroadcast(pr{r}, {j}u);"));
                for c in 0..groups {
                    s.push_str(&format!(" {}", dot4(&format!("gb{r}_{c}"), "y", &format!("rb{j}_{c}"))));
                }
            }
            s.push_str(" }\n");
        }
    }
    s.push_str("    }\n");
    for r in 0..rows {
        for c in 0..groups {
            s.push_str(&format!("    store_grad(row0 + {r}u, at_a{r} + {c}u * SG + lane, ga{r}_{c} * p.scale);\n"));
            if key_side {
                s.push_str(&format!("    store_grad(row0 + {r}u, at_b{r} + {c}u * SG + lane, gb{r}_{c});\n"));
            }
        }
        if !key_side {
            s.push_str(&format!("    store_delta(row0 + {r}u, h, d{r}, lane);\n"));
        }
    }
    s
}

/// The key of one kernel (public for the shader validation test).
pub fn subgroup_backward_key(side: Side, sg: u32, rows: u32, hd4: u32) -> KernelKey {
    let (entry, build): (&'static str, fn([u32; 4]) -> String) = match side {
        Side::Query => ("attention_subgroup_backward_query", |a| backward_body(a[0], a[1], a[2], Side::Query)),
        Side::Key => ("attention_subgroup_backward_key", |a| backward_body(a[0], a[1], a[2], Side::Key)),
    };
    KernelKey::new("attention_subgroup_backward", entry)
        .with_consts(format!("const SG: u32 = {sg}u;\nconst ROWS: u32 = {rows}u;\nconst HD4: u32 = {hd4}u;\n"))
        .with_generated(build, [sg, rows, hd4, 0])
}

/// Writes (or adds) dqkv on the subgroup path, where the head dim splits evenly over the lanes;
/// false (nothing run) elsewhere.
#[allow(clippy::too_many_arguments)]
pub(crate) fn attention_subgroup_backward(
    gpu: &Gpu,
    s: &AttentionShape,
    qkv: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    dout: &Tensor,
    dqkv: &Tensor,
    accumulate: bool,
) -> Result<bool> {
    let Some(sg) = subgroup_fits(gpu, s) else { return Ok(false) };
    gpu.tiles.note_tunable(Tunable::AttentionBackward {
        batch: s.batch,
        tokens: s.tokens,
        heads: s.heads,
        head_dim: s.head_dim,
    });
    let hd4 = (s.head_dim / 4) as u32;
    let rows = backward_rows(gpu, s.head_dim, hd4 / sg);
    let pad = s.tokens.div_ceil(4 * sg as usize) * 4 * sg as usize;
    let (d, ld) = (s.dim(), 3 * s.dim());
    let delta = gpu.empty(&[s.batch, s.heads, s.tokens])?;
    let (query, key) =
        (subgroup_backward_key(Side::Query, sg, rows, hd4), subgroup_backward_key(Side::Key, sg, rows, hd4));
    let groups = [s.tokens.div_ceil(rows as usize) as u32, s.heads as u32, 1];
    for b in 0..s.batch {
        let p = Params { b: b as u32, kblocks: (pad / (4 * sg as usize)) as u32, ..s.params(accumulate)? };
        let (kt, vt) = (s.cols_texture(gpu, qkv, b, ld, d, pad)?, s.cols_texture(gpu, qkv, b, ld, 2 * d, pad)?);
        let k = s.rows_texture_padded(gpu, qkv, b, ld, d, pad)?;
        let binds = [qkv.ro(1), out.ro(4), dout.ro(5), lse.ro(6), delta.rw(7), dqkv.rw(8)];
        let textures = [kt.sampled(10), vt.sampled(11), k.sampled(12)];
        gpu.dispatch(&query, bytemuck::bytes_of(&p), &binds.into_iter().chain(textures).collect::<Vec<_>>(), groups)?;
        drop((kt, vt, k));
        let (qt, gt) = (s.cols_texture(gpu, qkv, b, ld, 0, pad)?, s.cols_texture(gpu, dout, b, d, 0, pad)?);
        let (q, g) = (s.rows_texture_padded(gpu, qkv, b, ld, 0, pad)?, s.rows_texture_padded(gpu, dout, b, d, 0, pad)?);
        let binds = [qkv.ro(1), lse.ro(6), dqkv.rw(8), delta.ro(9)];
        let textures = [qt.sampled(10), gt.sampled(11), q.sampled(12), g.sampled(13)];
        gpu.dispatch(&key, bytemuck::bytes_of(&p), &binds.into_iter().chain(textures).collect::<Vec<_>>(), groups)?;
    }
    Ok(true)
}
