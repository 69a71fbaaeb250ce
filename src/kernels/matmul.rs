//! The GEMM: C (+)= alpha * op(A) @ op(B) (+ bias), batched, on the subgroup path
//! (shaders/matmul_subgroup.wgsl, whose body is generated here for the adapter's subgroup size
//! and the tile; its operands staged into textures by `matmul_staging`, its tile chosen by
//! `matmul_tile`), on the portable tiled kernel (`matmul_tiled`), or on the naive general kernel
//! (shaders/matmul.wgsl, the benchmark's baseline).

use std::rc::Rc;

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::lanes::{for_each_lane, Lane};
use super::matmul_staging::PackParams;
use super::matmul_staging::{b_operand_region, b_operand_width, pack_matrix, pack_matrix_cached};
use super::matmul_tile::{gemm_tile_for, k_chunk_of, subgroup_gemm_fits};
use super::matmul_tiled::{matmul_tiled_into, BatchLayout, OperandA, TiledGemm};
use super::{ensure_u32, flag};
use crate::gpu::{Gpu, KernelKey, Tensor, Texture};
use crate::tiles::Tunable;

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

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct TileParams {
    m: u32,
    n: u32,
    kpad: u32,
    has_bias: u32,
    accumulate: u32,
    alpha: f32,
    c_base: u32,
    c_row0: u32,
    /// 0: into C; 1: into an operand texture; 2: the same through GELU (shaders/matmul_subgroup.wgsl).
    out_mode: u32,
    _pad: [u32; 3],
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
        MatmulShape { batch: 1, m, n, k, trans_a: false, trans_b: false, broadcast_a: false, broadcast_b: false }
    }
    pub fn flops(&self) -> f64 {
        2.0 * (self.batch * self.m * self.n * self.k) as f64
    }
}

/// Where the subgroup GEMM's operands come from.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Operands {
    /// Both pre-packed textures (`ta`, `tb`).
    Packed,
    /// A texels from `load_im2col` (shaders/common/im2col_load.wgsl: rows are output pixels).
    ImplicitA,
    /// B texels from `load_im2col` (shaders/common/im2col_load.wgsl: k rows are
    /// output pixels, columns (ky, kx, ci)), A packed.
    ImplicitB,
}

/// The GEMM body, unrolled over the rows, the lane's column groups and the SG broadcast lanes
/// (the lanes a loop instead with `lane_loop`, for packed operands only); `store` is the WGSL
/// function that stores a lane's vec4 of a row (`store4`, `store_texel` for a texture output,
/// or `store_out`, which picks one of the two by the dispatch's parameters). With `col_terms`, that WGSL function of a column group's first column
/// gives the per-column terms of the store (bias, column scale) once per column group, and the
/// store takes them as a fourth argument: loaded in the store they were loaded again for every
/// row, and on llvmpipe each storage load whose address differs between lanes is a per-lane
/// scalar loop.
pub(crate) fn subgroup_body(
    sg: u32,
    rows: u32,
    cols: u32,
    operands: Operands,
    store: &str,
    col_terms: Option<&str>,
    lane_loop: bool,
) -> String {
    let mut s = String::from("    let row0 = wid.y * ROWS;\n");
    for c in 0..cols {
        s.push_str(&format!("    let col4_{c} = (wid.x * {cols}u + {c}u) * SG + lane;\n"));
        if operands == Operands::ImplicitB {
            // The lane's B column group is one tap and four channels, fixed over the K loop.
            s.push_str(&format!(
                "    let bok{c} = col4_{c} < p.n4; let bc4_{c} = i32(col4_{c} % p.cin4); let btap{c} = col4_{c} / p.cin4; \
                 let bkx{c} = i32(btap{c} % p.kw); let bky{c} = i32(btap{c} / p.kw);\n"
            ));
        }
    }
    if operands == Operands::ImplicitA {
        // Each row's output pixel, clamped into the tile (rows past it are computed, not stored).
        for r in 0..rows {
            s.push_str(&format!(
                "    let pix{r} = p.c_row0 + min(row0 + {r}u, p.m - 1u); let ox{r} = pix{r} % p.out_w; \
                 let t{r} = pix{r} / p.out_w; let by{r} = i32((t{r} % p.out_h) * p.stride) - i32(p.pad); \
                 let bx{r} = i32(ox{r} * p.stride) - i32(p.pad); let brow{r} = i32((t{r} / p.out_h) * p.in_h);\n"
            ));
        }
    }
    for r in 0..rows {
        for c in 0..cols {
            s.push_str(&format!("    var acc{r}_{c} = vec4<f32>(0.0);\n"));
        }
    }
    s.push_str("    for (var k0 = 0u; k0 < p.kpad; k0 = k0 + 4u * SG) {\n");
    match operands {
        Operands::ImplicitA => {
            s.push_str(
                // k4 < kpad / 4, a quarter of the texture side at most (`implicit_fits`): within
                // div_small's range.
                "        let k4 = k0 / 4u + lane; let k_ok = k4 < p.k4; let tk = div_small(k4, p.cin4); \
                 let c4 = i32(k4 - tk * p.cin4); let tky = div_small(tk, p.kw); let kx = i32(tk - tky * p.kw); \
                 let ky = i32(tky);\n",
            );
            for r in 0..rows {
                s.push_str(&format!("        let a{r} = load_im2col(k_ok, brow{r}, by{r}, bx{r}, ky, kx, c4);\n"));
            }
        }
        Operands::Packed | Operands::ImplicitB => {
            for r in 0..rows {
                s.push_str(&format!(
                    "        let a{r} = textureLoad(ta, vec2<u32>(k0 / 4u + lane, row0 + {r}u), 0);\n"
                ));
            }
        }
    }
    // Per broadcast lane j and column group c: the four B texels of (j, c), then every row's
    // update from them. Loading the B texels of every column group before the rows (the order
    // up to 21 December) keeps twice as many vectors live across the row updates: with 32x2
    // tiles on lavapipe the Linear GEMMs ran about 7 % slower (their time over the unchanged
    // attention's, three profiled vits 518 runs each, 1.86-1.88 against 1.73-1.76).
    // With `lane_loop` (the adapter's plan, `KernelPlan::lane_loop`) the packed GEMM loops over
    // the broadcast lanes and takes lane j's A texels with subgroupShuffle: the same speed on
    // lavapipe as eight unrolled subgroupBroadcasts (fc1, fc2 and qkv by `bench kernels`, three
    // runs each in turn, 17.1 against 17.1 GFLOP/s) with an eighth of the code, and lavapipe
    // keeps a pipeline's compiled code and LLVM state resident for the pipeline's life: 27 MB
    // where the unrolled form held 43 (vits 518, bench infer's growth per pipeline, 23 December).
    // The implicit-im2col operands stay unrolled over the lanes: the convolution's loop form ran
    // about 15 % slower on lavapipe (`bench kernels` conv2d_3x3, three runs each in turn), and it
    // saved 6 MB.
    let lane_loop = lane_loop && operands == Operands::Packed;
    for_each_lane(&mut s, sg, lane_loop, |s, lane| {
        let i = lane.indent();
        for c in 0..cols {
            let b: Vec<String> = (0..4).map(|t| lane.name(&format!("b{t}_{c}"))).collect();
            for t in 0..4 {
                let load = match (operands, lane) {
                    (Operands::ImplicitB, Lane::Fixed(j)) => {
                        let q = 4 * j + t;
                        if c == 0 {
                            // The output pixel of k row q: the same for every lane and column group.
                            s.push_str(&format!(
                                "{i}let q{q} = p.k_base + k0 + {q}u; let qok{q} = q{q} < p.k_end; let qx{q} = q{q} % p.out_w; \
                                 let qt{q} = q{q} / p.out_w; let qy{q} = i32((qt{q} % p.out_h) * p.stride) - i32(p.pad); \
                                 let qxs{q} = i32(qx{q} * p.stride) - i32(p.pad); let qrow{q} = i32((qt{q} / p.out_h) * p.in_h);\n"
                            ));
                        }
                        format!("load_im2col(qok{q} & bok{c}, qrow{q}, qy{q}, qxs{q}, bky{c}, bkx{c}, bc4_{c})")
                    }
                    (Operands::ImplicitB, Lane::Loop) => {
                        unreachable!("the implicit B operand is unrolled over the lanes")
                    }
                    _ => format!("textureLoad(tb, vec2<u32>(col4_{c}, k0 + {}), 0)", lane.offset(4, t)),
                };
                s.push_str(&format!("{i}let {} = {load};\n", b[t as usize]));
            }
            for r in 0..rows {
                s.push_str(&format!(
                    "{i}{{ let s = {}; acc{r}_{c} = acc{r}_{c} + s.x * {} + s.y * {} + s.z * {} + s.w * {}; }}\n",
                    lane.take(&format!("a{r}")),
                    b[0],
                    b[1],
                    b[2],
                    b[3]
                ));
            }
        }
    });
    s.push_str("    }\n");
    let terms_arg = |c: u32| if col_terms.is_some() { format!(", terms{c}") } else { String::new() };
    if let Some(f) = col_terms {
        for c in 0..cols {
            s.push_str(&format!("    let terms{c} = {f}(4u * col4_{c});\n"));
        }
    }
    for r in 0..rows {
        for c in 0..cols {
            s.push_str(&format!("    {store}(row0 + {r}u, 4u * col4_{c}, acc{r}_{c}{});\n", terms_arg(c)));
        }
    }
    s
}

/// The subgroup kernel's key for one subgroup size and tile height, its lanes unrolled or a
/// loop (`KernelPlan::lane_loop`; public for the shader validation test). One pipeline stores
/// into C or into the next GEMM's operand texture, as the dispatch's `out_mode` says.
pub fn subgroup_key(sg: u32, rows: u32, cols: u32, lane_loop: bool) -> KernelKey {
    scaled_subgroup_key(sg, rows, cols, false, lane_loop)
}

/// The same with the per-column scale in the store (`SCALE_COLS`; C outputs only).
pub fn scaled_subgroup_key(sg: u32, rows: u32, cols: u32, scale_cols: bool, lane_loop: bool) -> KernelKey {
    KernelKey::new("matmul_subgroup", "matmul_subgroup_forward")
        .with_consts(format!(
            "const SG: u32 = {sg}u;\nconst ROWS: u32 = {rows}u;\nconst SCALE_COLS: bool = {scale_cols};\n"
        ))
        .with_generated(
            |a| subgroup_body(a[0], a[1], a[2], Operands::Packed, "store_out", Some("col_terms"), a[3] == 1),
            [sg, rows, cols, lane_loop as u32],
        )
}

/// Where a subgroup GEMM's output goes.
#[derive(Clone, Copy)]
pub(crate) enum GemmOut<'a> {
    /// C, a row-major [m, n] matrix at `c_base`.
    Buffer(&'a Tensor),
    /// A texture laid out as the next GEMM's packed A operand (K = this n, zero-padded to the
    /// texture's width), GELU applied when `gelu`. One K chunk, no accumulation, no column scale.
    Texture { tex: &'a Texture, gelu: bool },
}

fn check_operands(s: &MatmulShape, a: &Tensor, b: &Tensor, bias: Option<&Tensor>, c: &Tensor) -> Result<()> {
    let ba = if s.broadcast_a { 1 } else { s.batch };
    let bb = if s.broadcast_b { 1 } else { s.batch };
    if a.numel() != ba * s.m * s.k {
        bail!("matmul: A has shape {:?}, expected {} x {} x {}", a.shape(), ba, s.m, s.k);
    }
    if b.numel() != bb * s.k * s.n {
        bail!("matmul: B has shape {:?}, expected {} x {} x {}", b.shape(), bb, s.k, s.n);
    }
    if c.numel() != s.batch * s.m * s.n {
        bail!("matmul: C has shape {:?}, expected {} x {} x {}", c.shape(), s.batch, s.m, s.n);
    }
    if let Some(bias) = bias {
        if bias.numel() != s.n {
            bail!("matmul: bias has shape {:?}, expected [{}]", bias.shape(), s.n);
        }
    }
    ensure_u32("matmul", a.numel().max(b.numel()).max(c.numel()))?;
    Ok(())
}

/// `C (+)= alpha * op(A) @ op(B) (+ bias)`, batched. Uses the subgroup kernel where the adapter
/// has a fixed subgroup size and the operands fit its textures, the portable tiled kernel
/// otherwise.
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
    match subgroup_gemm_fits(gpu, s.n) {
        Some(sg) => matmul_subgroup_into(gpu, sg, s, a, b, bias, c, alpha, accumulate),
        None => matmul_portable_into(gpu, s, a, b, bias, c, alpha, accumulate),
    }
}

/// The batched GEMM on the portable tiled kernel (one dispatch for the whole batch).
#[allow(clippy::too_many_arguments)]
pub fn matmul_portable_into(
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
    let g = TiledGemm {
        op_a: OperandA::Matrix { trans: s.trans_a, ld: if s.trans_a { s.m } else { s.k } },
        trans_b: s.trans_b,
        ldb: if s.trans_b { s.k } else { s.n },
        batch: BatchLayout {
            outer: s.batch,
            heads: 1,
            a: (if s.broadcast_a { 0 } else { s.m * s.k }, 0),
            b: (if s.broadcast_b { 0 } else { s.k * s.n }, 0),
            c: (s.m * s.n, 0),
        },
        bias,
        alpha,
        accumulate,
        ..TiledGemm::new(s.m, s.n, s.k, a, b, c)
    };
    matmul_tiled_into(gpu, &g)
}

/// What binds as the bias: the bias, or where there is none a pooled stand-in (the binding still
/// needs a buffer, and not C: read-only and read-write bindings of one buffer conflict).
pub(crate) fn bias_binding(gpu: &Gpu, bias: Option<&Tensor>) -> Result<Tensor> {
    match bias {
        Some(b) => Ok(b.clone()),
        None => gpu.empty(&[4]),
    }
}

/// One GEMM C[c_base + row * n + col] (+)= alpha * A @ B (+ bias) on the subgroup path.
/// `pack_a` and `pack_b` stage a region of their operand (the region fields of PackParams are
/// set: A rows are C rows and its columns are k; B rows are k and its columns are C columns).
/// Operands larger than the texture side run as tiles: K chunks accumulate, M chunks are apart.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_tiles(
    gpu: &Gpu,
    sg: u32,
    (m, n, k): (usize, usize, usize),
    c_base: usize,
    bias: Option<&Tensor>,
    out: GemmOut,
    alpha: f32,
    accumulate: bool,
    pack_a: &dyn Fn(PackParams) -> Result<Rc<Texture>>,
    pack_b: &dyn Fn(PackParams) -> Result<Rc<Texture>>,
    col_scale: Option<&Tensor>,
) -> Result<()> {
    if !n.is_multiple_of(4) || !c_base.is_multiple_of(4) {
        // The store writes vec4s of C (subgroup_gemm_fits routes other widths elsewhere).
        bail!("matmul: the subgroup GEMM needs N and the C offset a multiple of 4 (N {n}, offset {c_base})");
    }
    gpu.tiles.note_tunable(Tunable::Gemm { m, n, k });
    let (rows, cols) = gemm_tile_for(gpu, n);
    let (sg_us, rows, cols) = (sg as usize, rows as usize, cols as usize);
    let side = gpu.max_texture_side() as usize;
    let k_chunk = k_chunk_of(gpu, sg);
    let m_chunk = (side / rows) * rows;
    let n_tex = b_operand_width(gpu, sg, n);
    let key = scaled_subgroup_key(sg, rows as u32, cols as u32, col_scale.is_some(), gpu.tiles.plan().lane_loop);
    if let GemmOut::Texture { tex, .. } = out {
        let (w, h) = tex.size();
        if k > k_chunk || m > h as usize || (w as usize) < n.div_ceil(4) || accumulate || col_scale.is_some() {
            bail!("matmul: a {m}x{n} (K {k}) GEMM cannot store into a {w}x{h} operand texture");
        }
    }
    if col_scale.is_some() && k > k_chunk {
        bail!("matmul: a column-scaled GEMM must fit one K chunk ({k} > {k_chunk})");
    }
    let bias_t = &bias_binding(gpu, bias)?;
    // One pipeline for both outputs binds both, the unused one a stand-in.
    let (stand_in_c, stand_in_tex);
    let (c, out_tex, out_mode) = match out {
        GemmOut::Buffer(c) => {
            stand_in_tex = gpu.texture(1, 1)?;
            (c, &stand_in_tex, 0)
        }
        GemmOut::Texture { tex, gelu } => {
            stand_in_c = gpu.empty(&[4])?;
            (&stand_in_c, tex, if gelu { 2 } else { 1 })
        }
    };
    for k0 in (0..k.max(1)).step_by(k_chunk) {
        let k_end = (k0 + k_chunk).min(k);
        let b_region = b_operand_region(gpu, sg, n, (k0, k_end));
        let kpad = b_region.tex_h as usize;
        let tb = pack_b(b_region)?;
        for m0 in (0..m).step_by(m_chunk) {
            let m_count = m_chunk.min(m - m0);
            let region = PackParams {
                row0: m0 as u32,
                rows_end: m as u32,
                col0: k0 as u32,
                cols_end: k_end as u32,
                tex_w: (kpad / 4) as u32,
                tex_h: (m_count.div_ceil(rows) * rows) as u32,
                ..Default::default()
            };
            let ta = pack_a(region)?;
            let first = k0 == 0;
            let p = TileParams {
                m: m_count as u32,
                n: n as u32,
                kpad: kpad as u32,
                has_bias: flag(first && bias.is_some()),
                accumulate: flag(accumulate || !first),
                alpha,
                c_base: c_base as u32,
                c_row0: m0 as u32,
                out_mode,
                _pad: [0; 3],
            };
            let groups = [n_tex.div_ceil(sg_us * cols) as u32, m_count.div_ceil(rows) as u32, 1];
            gpu.dispatch(
                &key,
                bytemuck::bytes_of(&p),
                &[
                    bias_t.ro(3),
                    c.rw(4),
                    ta.sampled(5),
                    tb.sampled(6),
                    col_scale.unwrap_or(bias_t).ro(7),
                    out_tex.storage(8),
                ],
                groups,
            )?;
        }
    }
    Ok(())
}

fn matmul_subgroup_into(
    gpu: &Gpu,
    sg: u32,
    s: &MatmulShape,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    c: &Tensor,
    alpha: f32,
    accumulate: bool,
) -> Result<()> {
    for bi in 0..s.batch {
        let base_a = if s.broadcast_a { 0 } else { bi * s.m * s.k } as u32;
        let base_b = if s.broadcast_b { 0 } else { bi * s.k * s.n } as u32;
        // op(A)[m, k] is A[m*K + k], or A[k*M + m] when trans_a.
        let pack_a = |r: PackParams| {
            let ld = if s.trans_a { s.m } else { s.k } as u32;
            pack_matrix(gpu, a, PackParams { base: base_a, ld, trans: flag(s.trans_a), ..r })
        };
        // op(B)[k, n] is B[k*N + n], or B[n*K + k] when trans_b.
        let pack_b = |r: PackParams| {
            let ld = if s.trans_b { s.k } else { s.n } as u32;
            pack_matrix_cached(gpu, b, PackParams { base: base_b, ld, trans: flag(s.trans_b), ..r })
        };
        let out = GemmOut::Buffer(c);
        gemm_tiles(gpu, sg, (s.m, s.n, s.k), bi * s.m * s.n, bias, out, alpha, accumulate, &pack_a, &pack_b, None)?;
    }
    Ok(())
}

/// Always the general kernel (no subgroups, no textures; the benchmark compares the two).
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
    // An unused bias binding takes A (binding C read-only would alias its writable binding).
    gpu.dispatch(
        &KernelKey::new("matmul", "matmul_forward"),
        bytemuck::bytes_of(&p),
        &[a.ro(1), b.ro(2), bias.unwrap_or(a).ro(3), c.rw(4)],
        [s.n.div_ceil(32) as u32, s.m.div_ceil(32) as u32, s.batch as u32],
    )
}

/// New C = op(A) @ op(B) (+ bias), shape [batch, m, n] (or [m, n] when batch is 1).
pub fn matmul_forward(gpu: &Gpu, s: &MatmulShape, a: &Tensor, b: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let shape: Vec<usize> = if s.batch == 1 { vec![s.m, s.n] } else { vec![s.batch, s.m, s.n] };
    let c = gpu.empty(&shape)?;
    matmul_into(gpu, s, a, b, bias, &c, 1.0, false)?;
    Ok(c)
}
