//! Launchers for shaders/matmul.wgsl (general fallback, transpose) and
//! shaders/matmul_subgroup.wgsl (the fast path, specialised per subgroup size).

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::{ensure_u32, flag};
use crate::gpu::{Gpu, KernelKey, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    trans_a: u32,
    trans_b: u32,
    has_bias: u32,
    accumulate: u32,
    alpha: f32,
    batch_stride_a: u32,
    batch_stride_b: u32,
    batch_stride_c: u32,
    _pad: u32,
}

/// Shape of one matmul: C[batch] = alpha * op(A) @ op(B) (+ bias) (+ C).
#[derive(Clone, Copy, Debug)]
pub struct MatmulShape {
    pub batch: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    /// A is stored [K, M] instead of [M, K].
    pub trans_a: bool,
    /// B is stored [N, K] instead of [K, N] (a PyTorch Linear weight).
    pub trans_b: bool,
    /// A (or B) is one matrix shared by every batch entry.
    pub broadcast_a: bool,
    pub broadcast_b: bool,
}

impl MatmulShape {
    pub fn new(m: usize, n: usize, k: usize) -> MatmulShape {
        MatmulShape {
            batch: 1,
            m,
            n,
            k,
            trans_a: false,
            trans_b: false,
            broadcast_a: false,
            broadcast_b: false,
        }
    }
    pub fn flops(&self) -> f64 {
        2.0 * (self.batch * self.m * self.n * self.k) as f64
    }
}

/// Rows per workgroup of the subgroup kernel: 12 rows x one vec4 of accumulators per lane is
/// the most lavapipe keeps in registers (lavapipe.md).
const SUBGROUP_ROWS: u32 = 12;

/// Which kernel `matmul_into` uses on this device (the fallback is forced by ODGPU_NO_SUBGROUPS=1).
pub fn uses_subgroup_kernel(gpu: &Gpu) -> bool {
    gpu.subgroup_size.is_some()
}

/// WGSL declarations and loaders for A and B: vec4 loads where the strides allow them, and
/// branch-free edges (clamped index, then select) so that lanes never diverge.
fn subgroup_prelude(sg: u32, trans_b: bool, b_vec: bool) -> String {
    let rows = SUBGROUP_ROWS;
    let mut s = format!("const SG: u32 = {sg}u;\nconst ROWS: u32 = {rows}u;\n");
    let decl = |binding: u32, name: &str, vec: bool| {
        let ty = if vec { "vec4<f32>" } else { "f32" };
        format!("@group(0) @binding({binding}) var<storage, read> {name}: array<{ty}>;\n")
    };
    s.push_str(&decl(1, "a", false));
    s.push_str(&decl(2, "b", b_vec));
    s.push_str(
        "fn load_a1(base: u32, row: u32, k: u32) -> f32 {\n\
         \x20   let i = min(base + row * p.k + k, arrayLength(&a) - 1u);\n\
         \x20   return select(0.0, a[i], row < p.m && k < p.k);\n}\n",
    );
    if !b_vec {
        s.push_str("fn elem_b(i: u32, ok: bool) -> f32 { return select(0.0, b[min(i, arrayLength(&b) - 1u)], ok); }\n");
    }
    // load_b4(base, kk, col0): B[kk, col0..col0+3] for [K, N]; B[col0, kk..kk+3] for [N, K].
    match (trans_b, b_vec) {
        (false, true) => s.push_str(
            "fn load_b4(base: u32, kk: u32, col0: u32) -> vec4<f32> {\n\
             \x20   let i = min((base + kk * p.n + col0) / 4u, arrayLength(&b) - 1u);\n\
             \x20   return select(vec4<f32>(0.0), b[i], kk < p.k && col0 < p.n);\n}\n",
        ),
        (false, false) => s.push_str(
            "fn load_b4(base: u32, kk: u32, col0: u32) -> vec4<f32> {\n\
             \x20   let i = base + kk * p.n + col0;\n\
             \x20   let r = kk < p.k;\n\
             \x20   return vec4<f32>(elem_b(i, r && col0 < p.n), elem_b(i + 1u, r && col0 + 1u < p.n),\n\
             \x20                    elem_b(i + 2u, r && col0 + 2u < p.n), elem_b(i + 3u, r && col0 + 3u < p.n));\n}\n",
        ),
        (true, true) => s.push_str(
            "fn load_b4(base: u32, kk: u32, col: u32) -> vec4<f32> {\n\
             \x20   let i = min((base + col * p.k + kk) / 4u, arrayLength(&b) - 1u);\n\
             \x20   return select(vec4<f32>(0.0), b[i], kk < p.k && col < p.n);\n}\n",
        ),
        (true, false) => s.push_str(
            "fn load_b4(base: u32, kk: u32, col: u32) -> vec4<f32> {\n\
             \x20   let i = base + col * p.k + kk;\n\
             \x20   let c = col < p.n;\n\
             \x20   return vec4<f32>(elem_b(i, c && kk < p.k), elem_b(i + 1u, c && kk + 1u < p.k),\n\
             \x20                    elem_b(i + 2u, c && kk + 2u < p.k), elem_b(i + 3u, c && kk + 3u < p.k));\n}\n",
        ),
    }
    s
}

/// The kernel body, unrolled over the ROWS rows and the SG broadcast lanes. Per K chunk of SG:
/// lane l loads the scalar A[row, k0 + l] of every row, and for each lane j the B values of
/// k0 + j for its four columns (vec4 loads of B rows, or of four B columns covering 4 k at once
/// when B is [N, K]); subgroupBroadcast(a_row, j) then gives every lane A[row, k0 + j].
fn subgroup_body(sg: u32, trans_b: bool) -> String {
    let rows = SUBGROUP_ROWS;
    let mut s = String::from(
        "    let col0 = wid.x * (4u * SG) + 4u * lane;\n    let row0 = wid.y * ROWS;\n\
         \x20   let base_a = wid.z * p.batch_stride_a;\n    let base_b = wid.z * p.batch_stride_b;\n",
    );
    for r in 0..rows {
        s.push_str(&format!("    var acc{r} = vec4<f32>(0.0);\n"));
    }
    s.push_str("    for (var k0 = 0u; k0 < p.k; k0 = k0 + SG) {\n        let ka = k0 + lane;\n");
    for r in 0..rows {
        s.push_str(&format!(
            "        let a{r} = load_a1(base_a, row0 + {r}u, ka);\n"
        ));
    }
    for j in 0..sg {
        if trans_b {
            if j % 4 == 0 {
                for q in 0..4 {
                    s.push_str(&format!(
                        "        let q{q}_{j} = load_b4(base_b, k0 + {j}u, col0 + {q}u);\n"
                    ));
                }
            }
            let (g, t) = (j - j % 4, ["x", "y", "z", "w"][(j % 4) as usize]);
            s.push_str(&format!(
                "        let b{j} = vec4<f32>(q0_{g}.{t}, q1_{g}.{t}, q2_{g}.{t}, q3_{g}.{t});\n"
            ));
        } else {
            s.push_str(&format!(
                "        let b{j} = load_b4(base_b, k0 + {j}u, col0);\n"
            ));
        }
        for r in 0..rows {
            s.push_str(&format!(
                "        acc{r} = acc{r} + subgroupBroadcast(a{r}, {j}u) * b{j};\n"
            ));
        }
    }
    s.push_str("    }\n    let base_c = wid.z * p.batch_stride_c;\n");
    for r in 0..rows {
        s.push_str(&format!("    store4(base_c, row0 + {r}u, col0, acc{r});\n"));
    }
    s
}

/// The subgroup kernel's key for one operand layout (public for the shader validation test).
pub fn subgroup_key(sg: u32, trans_b: bool, b_vec: bool) -> KernelKey {
    KernelKey::new("matmul_subgroup", "matmul_subgroup_forward")
        .with_consts(subgroup_prelude(sg, trans_b, b_vec))
        .with_generated(subgroup_body(sg, trans_b))
}

fn check_operands(
    s: &MatmulShape,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    c: &Tensor,
) -> Result<()> {
    let ba = if s.broadcast_a { 1 } else { s.batch };
    let bb = if s.broadcast_b { 1 } else { s.batch };
    if a.numel() != ba * s.m * s.k {
        bail!(
            "matmul: A has shape {:?}, expected {} x {} x {}",
            a.shape(),
            ba,
            s.m,
            s.k
        );
    }
    if b.numel() != bb * s.k * s.n {
        bail!(
            "matmul: B has shape {:?}, expected {} x {} x {}",
            b.shape(),
            bb,
            s.k,
            s.n
        );
    }
    if c.numel() != s.batch * s.m * s.n {
        bail!(
            "matmul: C has shape {:?}, expected {} x {} x {}",
            c.shape(),
            s.batch,
            s.m,
            s.n
        );
    }
    if let Some(bias) = bias {
        if bias.numel() != s.n {
            bail!(
                "matmul: bias has shape {:?}, expected [{}]",
                bias.shape(),
                s.n
            );
        }
    }
    ensure_u32("matmul", a.numel().max(b.numel()).max(c.numel()))?;
    Ok(())
}

/// `C (+)= alpha * op(A) @ op(B) (+ bias)`, batched. Uses the subgroup kernel where the adapter
/// has a fixed subgroup size (transposed A is transposed into a scratch buffer first), and the
/// general kernel otherwise.
#[allow(clippy::too_many_arguments)]
pub fn matmul_into(
    gpu: &Gpu,
    s: &MatmulShape,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    c: &Tensor,
    alpha: f32,
    accumulate: bool,
) -> Result<()> {
    check_operands(s, a, b, bias, c)?;
    let sa = if s.broadcast_a { 0 } else { s.m * s.k } as u32;
    let sb = if s.broadcast_b { 0 } else { s.k * s.n } as u32;
    let p = Params {
        m: s.m as u32,
        n: s.n as u32,
        k: s.k as u32,
        trans_a: flag(s.trans_a),
        trans_b: flag(s.trans_b),
        has_bias: flag(bias.is_some()),
        accumulate: flag(accumulate),
        alpha,
        batch_stride_a: sa,
        batch_stride_b: sb,
        batch_stride_c: (s.m * s.n) as u32,
        _pad: 0,
    };
    // Unused bias binding: bind C read-only would alias a writable binding, so bind A.
    let bias_t = bias.unwrap_or(a);
    match gpu.subgroup_size {
        Some(sg) => {
            let a_plain;
            let a_use = if s.trans_a {
                let ba = if s.broadcast_a { 1 } else { s.batch };
                a_plain = transpose_forward(gpu, a, ba, s.k, s.m)?;
                &a_plain
            } else {
                a
            };
            let b_vec = if s.trans_b {
                s.k.is_multiple_of(4)
            } else {
                s.n.is_multiple_of(4)
            };
            let key = subgroup_key(sg, s.trans_b, b_vec);
            let p = Params { trans_a: 0, ..p };
            let bias_t = bias.unwrap_or(a_use);
            gpu.dispatch(
                &key,
                bytemuck::bytes_of(&p),
                &[a_use.ro(1), b.ro(2), bias_t.ro(3), c.rw(4)],
                [
                    s.n.div_ceil(4 * sg as usize) as u32,
                    s.m.div_ceil(SUBGROUP_ROWS as usize) as u32,
                    s.batch as u32,
                ],
            )
        }
        None => gpu.dispatch(
            &KernelKey::new("matmul", "matmul_forward"),
            bytemuck::bytes_of(&p),
            &[a.ro(1), b.ro(2), bias_t.ro(3), c.rw(4)],
            [
                s.n.div_ceil(32) as u32,
                s.m.div_ceil(32) as u32,
                s.batch as u32,
            ],
        ),
    }
}

/// Always the general kernel (the benchmark compares the two).
#[allow(clippy::too_many_arguments)]
pub fn matmul_general_into(
    gpu: &Gpu,
    s: &MatmulShape,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    c: &Tensor,
    alpha: f32,
    accumulate: bool,
) -> Result<()> {
    check_operands(s, a, b, bias, c)?;
    let p = Params {
        m: s.m as u32,
        n: s.n as u32,
        k: s.k as u32,
        trans_a: flag(s.trans_a),
        trans_b: flag(s.trans_b),
        has_bias: flag(bias.is_some()),
        accumulate: flag(accumulate),
        alpha,
        batch_stride_a: if s.broadcast_a { 0 } else { s.m * s.k } as u32,
        batch_stride_b: if s.broadcast_b { 0 } else { s.k * s.n } as u32,
        batch_stride_c: (s.m * s.n) as u32,
        _pad: 0,
    };
    gpu.dispatch(
        &KernelKey::new("matmul", "matmul_forward"),
        bytemuck::bytes_of(&p),
        &[a.ro(1), b.ro(2), bias.unwrap_or(a).ro(3), c.rw(4)],
        [
            s.n.div_ceil(32) as u32,
            s.m.div_ceil(32) as u32,
            s.batch as u32,
        ],
    )
}

/// New C = op(A) @ op(B) (+ bias), shape [batch, m, n] (or [m, n] when batch is 1).
pub fn matmul_forward(
    gpu: &Gpu,
    s: &MatmulShape,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let shape: Vec<usize> = if s.batch == 1 {
        vec![s.m, s.n]
    } else {
        vec![s.batch, s.m, s.n]
    };
    let c = gpu.empty(&shape)?;
    matmul_into(gpu, s, a, b, bias, &c, 1.0, false)?;
    Ok(c)
}

/// out[b] = x[b]^T for x of shape [batch, rows, cols].
pub fn transpose_forward(
    gpu: &Gpu,
    x: &Tensor,
    batch: usize,
    rows: usize,
    cols: usize,
) -> Result<Tensor> {
    if x.numel() != batch * rows * cols {
        bail!(
            "transpose: {:?} is not {} x {} x {}",
            x.shape(),
            batch,
            rows,
            cols
        );
    }
    let out = gpu.empty(&[batch, cols, rows])?;
    let p = Params {
        m: rows as u32,
        n: 0,
        k: cols as u32,
        trans_a: 0,
        trans_b: 0,
        has_bias: 0,
        accumulate: 0,
        alpha: 1.0,
        batch_stride_a: 0,
        batch_stride_b: 0,
        batch_stride_c: 0,
        _pad: 0,
    };
    gpu.dispatch(
        &KernelKey::new("matmul", "transpose_forward"),
        bytemuck::bytes_of(&p),
        &[x.ro(1), out.rw(4)],
        [
            cols.div_ceil(16) as u32,
            rows.div_ceil(16) as u32,
            batch as u32,
        ],
    )?;
    Ok(out)
}
