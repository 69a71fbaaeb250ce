//! Launchers for shaders/matmul.wgsl (the naive general kernel, kept as the benchmark's baseline), shaders/matmul_pack.wgsl and
//! shaders/matmul_subgroup.wgsl (the fast path: operands staged into textures, then a subgroup
//! broadcast GEMM specialised for the adapter's subgroup size).

use std::rc::Rc;

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::lanes::{for_each_lane, Lane};
use super::matmul_tiled::{matmul_tiled_into, BatchLayout, OperandA, TiledGemm};
use super::{attention, ensure_u32, flag, layernorm};
use crate::gpu::{Bind, Gpu, KernelKey, Tensor, Texture};
use crate::tiles::{Config, Tunable, TunedKernel};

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
#[derive(Clone, Copy, Pod, Zeroable, Default)]
pub(crate) struct PackParams {
    pub base: u32,
    pub ld: u32,
    pub trans: u32,
    pub row0: u32,
    pub rows_end: u32,
    pub col0: u32,
    pub cols_end: u32,
    pub tex_w: u32,
    pub tex_h: u32,
    pub in_h: u32,
    pub in_w: u32,
    pub cin: u32,
    pub out_h: u32,
    pub out_w: u32,
    pub kw: u32,
    pub stride: u32,
    pub pad: u32,
    pub _pad: [u32; 3],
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

/// Tile of the subgroup kernel: rows per workgroup, and vec4 column groups per lane. Each row
/// amortises the lane's B texel loads and each column group the A broadcasts; the adapter's
/// kernel plan says how far that pays (`tiles::plan`, with the measurements).
/// `Gpu::set_gemm_tile` overrides it (`odgpu bench kernels --gemm-tile 24x2` for tuning on a new
/// adapter).
pub fn gemm_tile(gpu: &Gpu) -> (u32, u32) {
    gpu.tiles.gemm_tile_override().unwrap_or(gpu.tiles.plan().gemm_tile)
}

/// Tile of the implicit-im2col convolution (forward and input gradient) with `cout` output
/// channels (M is the output pixels): under the override (`Gpu::set_gemm_tile`) `gemm_tile`,
/// else the tuning file's for this Cout or for any, else the plan's.
pub fn conv_tile_for(gpu: &Gpu, cout: usize) -> (u32, u32) {
    if let Some(t) = gpu.tiles.gemm_tile_override() {
        return t;
    }
    let (tile, from) = match gpu.tiles.tuned().conv.get(cout) {
        Some((t, exact)) => (t, if exact { "tuned" } else { "tuned, any shape" }),
        None => (gpu.tiles.plan().conv_tile, "plan"),
    };
    gpu.tiles.note_tile(TunedKernel::Conv, cout, Config::Tile(tile.0, tile.1), from);
    tile
}

/// The tile for an output `n` columns wide: the override; the tuning file's for this N as
/// measured; else the tuning file's for any N or the plan's, narrowed to one column group per
/// lane where two would leave more than a quarter of the columns empty (Cout 32 or 48 in the
/// DPT head ran half idle at 32x2). Every packer of an operand asks with its consumer's N, so
/// operand and GEMM agree on the rows.
pub fn gemm_tile_for(gpu: &Gpu, n: usize) -> (u32, u32) {
    if let Some(t) = gpu.tiles.gemm_tile_override() {
        return t;
    }
    let tuned = gpu.tiles.tuned().gemm.get(n);
    let (tile, from) = match tuned {
        Some((t, true)) => (t, "tuned"),
        Some((t, false)) => (narrowed(gpu, t, n), "tuned, any shape"),
        None => (narrowed(gpu, gpu.tiles.plan().gemm_tile, n), "plan"),
    };
    gpu.tiles.note_tile(TunedKernel::Gemm, n, Config::Tile(tile.0, tile.1), from);
    tile
}

/// The plan's tile for N, narrowed: what runs without a tuning file or override.
pub fn plan_gemm_tile_for(gpu: &Gpu, n: usize) -> (u32, u32) {
    narrowed(gpu, gpu.tiles.plan().gemm_tile, n)
}

/// `(rows, cols)` narrowed to one column group for N where two would leave over a quarter of
/// the columns idle.
pub fn narrowed(gpu: &Gpu, (rows, cols): (u32, u32), n: usize) -> (u32, u32) {
    let Some(sg) = gpu.subgroup_size else { return (rows, cols) };
    if cols == 1 {
        return (rows, cols);
    }
    let width = 4 * sg as usize * cols as usize;
    let padded = n.div_ceil(width) * width;
    if (padded - n) * 4 > padded {
        (rows, 1)
    } else {
        (rows, cols)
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

/// Packs `src` into a new texture with `entry` of matmul_pack.wgsl (entries ending in `_vec4`
/// read `src` as vec4s).
pub(crate) fn pack(gpu: &Gpu, entry: &'static str, src: &Tensor, p: PackParams) -> Result<Rc<Texture>> {
    pack_with(gpu, entry, src, p, vec![])
}

/// `pack` for an entry point that reads more bindings (`extra`, from binding 3 on).
fn pack_with(gpu: &Gpu, entry: &'static str, src: &Tensor, p: PackParams, extra: Vec<Bind>) -> Result<Rc<Texture>> {
    let tex = gpu.texture(p.tex_w, p.tex_h)?;
    let src_bind = if entry.ends_with("_vec4") { src.ro(4) } else { src.ro(1) };
    let mut binds = vec![src_bind, tex.storage(2)];
    binds.extend(extra);
    gpu.dispatch(
        &KernelKey::new("matmul_pack", entry),
        bytemuck::bytes_of(&p),
        &binds,
        [p.tex_w.div_ceil(16), p.tex_h.div_ceil(16), 1],
    )?;
    Ok(Rc::new(tex))
}

/// Packs a plain matrix region.
pub(crate) fn pack_matrix(gpu: &Gpu, src: &Tensor, p: PackParams) -> Result<Rc<Texture>> {
    pack(gpu, "matmul_pack", src, p)
}

/// Packs a matrix region, reusing the texture from the last call with the same parameters if
/// the tensor has not been written since: the B operand is usually a weight, packed once.
pub(crate) fn pack_matrix_cached(gpu: &Gpu, src: &Tensor, p: PackParams) -> Result<Rc<Texture>> {
    let key = bytemuck::bytes_of(&p).to_vec();
    if let Some(t) = src.staged(&key) {
        return Ok(t);
    }
    if src.is_released() {
        // A weight held only as its texture, asked for as an operand it was not staged into (a
        // fallback for an input past the texture side, another tile): packed from its buffer
        // given back for the purpose, and not cached, so that the staged texture stays the one
        // the usual path reads.
        return pack_matrix(gpu, &restored(gpu, src)?, p);
    }
    let t = pack_matrix(gpu, src, p)?;
    src.set_staged(key, t.clone());
    Ok(t)
}

/// Stages a weight of a model that only infers into `region` and frees its buffer once the
/// pack has run: from then on it is read only through that texture (`restored` gives the buffer
/// back for a kernel that reads it some other way).
pub(crate) fn hold_as_texture(gpu: &Gpu, w: &Tensor, region: PackParams) -> Result<()> {
    pack_matrix_cached(gpu, w, region)?;
    // The pack finished before the buffer goes (and the next weight's texture takes its memory).
    gpu.sync()?;
    w.release_buffer()
}

/// The weight `w` with a buffer: `w` itself, or where its buffer was released (a model that only
/// infers holds it as its staged texture) a new tensor of the same values unpacked from that
/// texture (`matmul_unpack`; at `--precision f16` its 16-bit values), for a kernel that reads the
/// weight some other way. An error where the texture cannot give the whole weight back.
pub(crate) fn restored(gpu: &Gpu, w: &Tensor) -> Result<Tensor> {
    if !w.is_released() {
        return Ok(w.clone());
    }
    let whole = w.last_staged().and_then(|(key, tex)| {
        let p: PackParams =
            (key.len() == std::mem::size_of::<PackParams>()).then(|| bytemuck::pod_read_unaligned(&key))?;
        let (rows, cols) = (p.rows_end as usize, p.cols_end as usize);
        let ld = if p.trans == 1 { rows } else { cols };
        let covers = p.base == 0 && p.row0 == 0 && p.col0 == 0 && p.ld as usize == ld && rows * cols == w.numel();
        (covers && p.tex_h as usize >= rows && 4 * p.tex_w as usize >= cols).then_some((p, tex))
    });
    let Some((p, tex)) = whole else {
        bail!(
            "a {:?} weight held only as a texture cannot be given its buffer back (it was not staged whole)",
            w.shape()
        );
    };
    let out = gpu.empty(w.shape())?;
    gpu.dispatch(
        &KernelKey::new("matmul_pack", "matmul_unpack"),
        bytemuck::bytes_of(&p),
        &[tex.sampled(5), out.rw(6)],
        [p.tex_w.div_ceil(16), p.tex_h.div_ceil(16), 1],
    )?;
    Ok(out)
}

/// Packs region `r` of a Linear weight w [N, K] as a GEMM's B operand (B = w^T).
fn pack_linear_weight(gpu: &Gpu, w: &Tensor, k: usize, r: PackParams) -> Result<Rc<Texture>> {
    pack_matrix_cached(gpu, w, PackParams { ld: k as u32, trans: 1, ..r })
}

/// The region of B [K, N] that the subgroup GEMM stages for its K chunk k0..k_end: whole
/// columns padded to the tile, rows padded to whole broadcast chunks. It depends on N and K
/// only, not on M, so a weight's texture serves every batch and image size.
fn b_operand_region(gpu: &Gpu, sg: u32, n: usize, (k0, k_end): (usize, usize)) -> PackParams {
    let kpad = (k_end - k0).div_ceil(4 * sg as usize).max(1) * 4 * sg as usize;
    PackParams {
        row0: k0 as u32,
        rows_end: k_end as u32,
        col0: 0,
        cols_end: n as u32,
        tex_w: b_operand_width(gpu, sg, n) as u32,
        tex_h: kpad as u32,
        ..Default::default()
    }
}

/// The region a subgroup GEMM stages all of a row-major B [K, N] as, in one K chunk, where that
/// GEMM takes it (None elsewhere): a transposed convolution's weight [Cin, K*K*Cout].
pub(crate) fn whole_b_operand_region(gpu: &Gpu, k: usize, n: usize) -> Option<PackParams> {
    subgroup_gemm_fits(gpu, n)
        .filter(|&sg| k <= k_chunk_of(gpu, sg))
        .map(|sg| PackParams { ld: n as u32, ..b_operand_region(gpu, sg, n, (0, k)) })
}

/// Texels across B's texture (and C's column groups): N padded to whole column tiles.
fn b_operand_width(gpu: &Gpu, sg: u32, n: usize) -> usize {
    let (sg, cols) = (sg as usize, gemm_tile_for(gpu, n).1 as usize);
    n.div_ceil(4 * sg * cols) * sg * cols
}

/// The region a subgroup GEMM over all of a Linear weight w [N, K] stages it as B = w^T in one K
/// chunk, where that GEMM runs on this device (None elsewhere: the portable kernels, or K over
/// one chunk). `what` names the caller in the shape error.
fn whole_linear_weight_region(gpu: &Gpu, w: &Tensor, what: &str) -> Result<Option<PackParams>> {
    let &[n, k] = w.shape() else {
        bail!("{what}: a Linear weight is [out, in], got {:?}", w.shape());
    };
    Ok(subgroup_gemm_fits(gpu, n).filter(|&sg| k <= k_chunk_of(gpu, sg)).map(|sg| PackParams {
        ld: k as u32,
        trans: 1,
        ..b_operand_region(gpu, sg, n, (0, k))
    }))
}

/// Stages a Linear weight w [N, K] into the texture that every subgroup GEMM reading it as B
/// then takes from `pack_matrix_cached`, where there is one (the subgroup path, K in one
/// chunk); whether it did. A model that only infers stages its weights so and frees their
/// buffers (`Tensor::release_buffer`).
pub fn stage_linear_weight(gpu: &Gpu, w: &Tensor) -> Result<bool> {
    let Some(p) = whole_linear_weight_region(gpu, w, "stage_linear_weight")? else {
        return stage_half_weight(gpu, w);
    };
    pack_matrix_cached(gpu, w, p)?;
    Ok(true)
}

/// Stages a Linear weight w [N, K] as `stage_linear_weight` does, with the LayerScale gamma [N]
/// that follows it folded in (B = w^T diag(gamma)), under a key of its own, and folds gamma into
/// the bias b [N] in place (b becomes gamma * b): the projection and fc2 of a model that only
/// infers then compute residual + A @ B + b with no column scale in the GEMM, and lavapipe
/// compiles one unrolled GEMM fewer (17 MB of resident memory for vits). Whether it did; b is
/// changed only where it did, and only the first time, so a folded bias always goes with a
/// folded texture (`folded_scaled_residual`). w's buffer can then be released, and neither may
/// be trained.
pub fn stage_scaled_linear(gpu: &Gpu, w: &Tensor, b: &Tensor, gamma: &Tensor) -> Result<bool> {
    let Some(p) = whole_linear_weight_region(gpu, w, "stage_scaled_linear")? else {
        // The portable GEMM scales its columns itself: nothing to fold.
        return stage_half_weight(gpu, w);
    };
    let n = w.shape()[0];
    if gamma.numel() != n || b.numel() != n {
        bail!("stage_scaled_linear: gamma {:?} and bias {:?} for a {:?} weight", gamma.shape(), b.shape(), w.shape());
    }
    if w.staged(&scaled_staging_key(&p)).is_some() {
        // Staged before: b holds gamma * b already.
        return Ok(true);
    }
    let tex = pack_with(gpu, "matmul_pack_col_scaled", w, p, vec![gamma.ro(3)])?;
    w.set_staged(scaled_staging_key(&p), tex);
    // Once here, where the GEMM took gamma * b from a multiply every pass (24 dispatches of a
    // vits forward).
    let folded = super::elementwise::mul_forward(gpu, b, gamma)?;
    gpu.copy_elements(&folded, 0, b, 0, n)?;
    Ok(true)
}

/// On the portable kernels at `--precision f16`: keeps a Linear weight's 16-bit copy, which the
/// portable GEMM then reads in its place (`matmul_tiled_into`), so that its buffer can be
/// released; whether it did (anywhere else it does nothing).
fn stage_half_weight(gpu: &Gpu, w: &Tensor) -> Result<bool> {
    if gpu.subgroup_size.is_some() || gpu.precision != crate::gpu::Precision::F16 {
        return Ok(false);
    }
    if w.half_copy().is_none() {
        w.set_half_copy(super::half::pack_half_forward(gpu, w)?);
    }
    Ok(true)
}

const LAYERSCALE_KEY: &[u8] = b"layerscale";

fn scaled_staging_key(p: &PackParams) -> Vec<u8> {
    let mut key = bytemuck::bytes_of(p).to_vec();
    key.extend_from_slice(LAYERSCALE_KEY);
    key
}

/// Whether w is held as a texture with a LayerScale folded in (`stage_scaled_linear`).
pub fn holds_folded_layerscale(w: &Tensor) -> bool {
    w.staged_key_ends_with(LAYERSCALE_KEY)
}

/// The texture `stage_scaled_linear` left for a GEMM of w over all of K = `k` in one chunk,
/// if it ran.
fn scaled_linear_weight(gpu: &Gpu, w: &Tensor) -> Result<Option<Rc<Texture>>> {
    let p = whole_linear_weight_region(gpu, w, "scaled_linear_weight")?;
    Ok(p.and_then(|p| w.staged(&scaled_staging_key(&p))))
}

/// `residual + A @ w^T diag(gamma) + gamma * b` (the residual already in `out`): the end of a ViT
/// block's attention or MLP, on w's LayerScale-folded texture and b's folded values where
/// `stage_scaled_linear` made them (false where it did not: then the caller scales the columns
/// in the GEMM).
#[allow(clippy::too_many_arguments)]
fn folded_scaled_residual(
    gpu: &Gpu,
    sg: u32,
    (m, n, k): (usize, usize, usize),
    w: &Tensor,
    b: &Tensor,
    out: &Tensor,
    pack_a: &dyn Fn(PackParams) -> Result<Rc<Texture>>,
) -> Result<bool> {
    let Some(tb) = scaled_linear_weight(gpu, w)? else {
        return Ok(false);
    };
    let pack_b = |_: PackParams| Ok(tb.clone());
    gemm_tiles(gpu, sg, (m, n, k), 0, Some(b), GemmOut::Buffer(out), 1.0, true, pack_a, &pack_b, None)?;
    Ok(true)
}

/// Whether an [M, K] @ [K, N] GEMM can take the subgroup path on this device: N a multiple of
/// 4, as its store writes a lane's four columns as one vec4 of C, and its B operand no wider
/// than a texture.
pub(crate) fn subgroup_gemm_fits(gpu: &Gpu, n: usize) -> Option<u32> {
    subgroup_width_fits(gpu, n).filter(|_| n.is_multiple_of(4))
}

/// Whether a subgroup kernel's B operand N columns wide fits a texture (the implicit-im2col
/// convolution, which stores scalars and so takes any N).
pub(crate) fn subgroup_width_fits(gpu: &Gpu, n: usize) -> Option<u32> {
    let sg = gpu.subgroup_size?;
    (n.div_ceil(4 * sg as usize) * sg as usize <= gpu.max_texture_side() as usize).then_some(sg)
}

/// What binds as the bias: the bias, or where there is none a pooled stand-in (the binding still
/// needs a buffer, and not C: read-only and read-write bindings of one buffer conflict).
pub(crate) fn bias_binding(gpu: &Gpu, bias: Option<&Tensor>) -> Result<Tensor> {
    match bias {
        Some(b) => Ok(b.clone()),
        None => gpu.empty(&[4]),
    }
}

/// Largest K one subgroup GEMM dispatch takes (the B texture's height).
fn k_chunk_of(gpu: &Gpu, sg: u32) -> usize {
    let side = gpu.max_texture_side() as usize;
    (side / (4 * sg as usize)) * 4 * sg as usize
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

/// `residual + gamma * (act(x) @ w^T + b)` over the last dimension of x (w [N, K] as a PyTorch
/// Linear, gamma [N]): a ViT block's projection, LayerScale and residual add in one GEMM (the
/// residual is copied into the output and the GEMM accumulates onto it, scaled per column), with
/// GELU applied as x is staged when `gelu_input` (fc2 reading fc1's pre-activation). Inference
/// only: nothing in between is kept for a backward. Without the subgroup path, separate kernels.
pub fn linear_scaled_residual_forward(
    gpu: &Gpu,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    gamma: &Tensor,
    residual: &Tensor,
    gelu_input: bool,
) -> Result<Tensor> {
    let k = x.dim(-1);
    let m = x.numel() / k.max(1);
    let n = w.shape()[0];
    let s = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, k) };
    if w.numel() != n * k || residual.numel() != m * n || gamma.numel() != n || b.numel() != n {
        bail!(
            "linear_scaled_residual: x {:?}, w {:?}, b {:?}, gamma {:?}, residual {:?} do not fit",
            x.shape(),
            w.shape(),
            b.shape(),
            gamma.shape(),
            residual.shape()
        );
    }
    match subgroup_gemm_fits(gpu, n).filter(|&sg| k <= k_chunk_of(gpu, sg)) {
        Some(sg) => {
            let out = gpu.duplicate(residual)?;
            let entry = if gelu_input { "matmul_pack_gelu" } else { "matmul_pack" };
            let pack_a = |r: PackParams| pack(gpu, entry, x, PackParams { ld: k as u32, ..r });
            if !folded_scaled_residual(gpu, sg, (m, n, k), w, b, &out, &pack_a)? {
                let pack_b = |r: PackParams| pack_linear_weight(gpu, w, k, r);
                let c = GemmOut::Buffer(&out);
                gemm_tiles(gpu, sg, (m, n, k), 0, Some(b), c, 1.0, true, &pack_a, &pack_b, Some(gamma))?;
            }
            Ok(out)
        }
        None if gpu.subgroup_size.is_none() => {
            let out = gpu.duplicate(residual)?;
            let g = TiledGemm {
                trans_b: true,
                ldb: k,
                bias: Some(b),
                col_scale: Some(gamma),
                accumulate: true,
                gelu_a: gelu_input,
                ..TiledGemm::new(m, n, k, x, w, &out)
            };
            matmul_tiled_into(gpu, &g)?;
            Ok(out)
        }
        None => {
            use super::elementwise;
            let h = if gelu_input { elementwise::gelu_forward(gpu, x)? } else { x.clone() };
            let y = matmul_forward(gpu, &s, &h, w, Some(b))?;
            let y = elementwise::mul_forward(gpu, &y.reshape(residual.shape())?, gamma)?;
            elementwise::add_forward(gpu, residual, &y)
        }
    }
}

/// The A operand [m, k] of a Linear: a matrix, or LayerNorm(x), which on the subgroup path is
/// stored straight into the GEMM's operand texture (no normalised copy, no pack pass).
#[derive(Clone, Copy)]
pub enum LinearInput<'a> {
    Plain(&'a Tensor),
    LayerNorm { x: &'a Tensor, weight: &'a Tensor, bias: &'a Tensor, eps: f32 },
}

impl LinearInput<'_> {
    fn x(&self) -> &Tensor {
        match self {
            LinearInput::Plain(x) | LinearInput::LayerNorm { x, .. } => x,
        }
    }
    /// (m, k) of the operand.
    fn dims(&self) -> (usize, usize) {
        let k = self.x().dim(-1);
        (self.x().numel() / k.max(1), k)
    }
    /// The operand as a matrix (the paths without operand textures).
    fn matrix(&self, gpu: &Gpu) -> Result<Tensor> {
        match *self {
            LinearInput::Plain(x) => Ok(x.clone()),
            LinearInput::LayerNorm { x, weight, bias, eps } => {
                Ok(layernorm::layernorm_forward(gpu, x, weight, bias, eps)?.0)
            }
        }
    }
    /// The operand packed for a subgroup GEMM whose tile is `rows` high, in one K chunk.
    fn packed(&self, gpu: &Gpu, sg: u32, rows: usize) -> Result<Rc<Texture>> {
        let (m, k) = self.dims();
        let kpad = k.div_ceil(4 * sg as usize).max(1) * 4 * sg as usize;
        let (w, h) = ((kpad / 4) as u32, (m.div_ceil(rows) * rows) as u32);
        match *self {
            LinearInput::Plain(x) => {
                let p = PackParams {
                    ld: k as u32,
                    rows_end: m as u32,
                    cols_end: k as u32,
                    tex_w: w,
                    tex_h: h,
                    ..Default::default()
                };
                pack_matrix(gpu, x, p)
            }
            LinearInput::LayerNorm { x, weight, bias, eps } => {
                let tex = gpu.texture(w, h)?;
                layernorm::layernorm_packed_into(gpu, x, weight, bias, eps, &tex)?;
                Ok(Rc::new(tex))
            }
        }
    }
    /// Whether `packed` can stage it for a GEMM with `rows`-high tiles on this adapter.
    fn packs(&self, gpu: &Gpu, sg: u32, rows: usize) -> bool {
        let (m, k) = self.dims();
        let normed_ok = match self {
            LinearInput::Plain(_) => true,
            LinearInput::LayerNorm { .. } => k.is_multiple_of(4),
        };
        normed_ok && k <= k_chunk_of(gpu, sg) && m.div_ceil(rows) * rows <= gpu.max_texture_side() as usize
    }
}

/// A GEMM operand already staged: hands out `tex` where its region is exactly the texture.
fn staged_operand<'t>(tex: &'t Rc<Texture>, what: &'static str) -> impl Fn(PackParams) -> Result<Rc<Texture>> + 't {
    move |r: PackParams| {
        if (r.tex_w, r.tex_h) != tex.size() {
            bail!("{what}: the GEMM wants a {}x{} operand, the staged one is {:?}", r.tex_w, r.tex_h, tex.size());
        }
        Ok(tex.clone())
    }
}

/// `input @ w^T + b` (w [N, K], a PyTorch Linear), over the last dimension of the input.
pub fn linear_forward(gpu: &Gpu, input: LinearInput, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (m, k) = input.dims();
    let n = w.shape()[0];
    if w.numel() != n * k || b.numel() != n {
        bail!("linear: input {:?}, w {:?}, b {:?} do not fit", input.x().shape(), w.shape(), b.shape());
    }
    let mut shape = input.x().shape().to_vec();
    *shape.last_mut().unwrap() = n;
    let s = MatmulShape { trans_b: true, ..MatmulShape::new(m, n, k) };
    match subgroup_gemm_fits(gpu, n) {
        Some(sg) if input.packs(gpu, sg, gemm_tile_for(gpu, n).0 as usize) => {
            let ta = input.packed(gpu, sg, gemm_tile_for(gpu, n).0 as usize)?;
            let y = gpu.empty(&shape)?;
            let pack_w = |r: PackParams| pack_linear_weight(gpu, w, k, r);
            let out = GemmOut::Buffer(&y);
            gemm_tiles(gpu, sg, (m, n, k), 0, Some(b), out, 1.0, false, &staged_operand(&ta, "linear"), &pack_w, None)?;
            Ok(y)
        }
        _ => Ok(matmul_forward(gpu, &s, &input.matrix(gpu)?, w, Some(b))?.reshape(&shape)?),
    }
}

/// `residual + gamma * (gelu(input @ w1^T + b1) @ w2^T + b2)` over the last dimension of the
/// input (w1 [H, K], w2 [N, H] as PyTorch Linears, gamma [N]): a ViT block's MLP with its
/// LayerScale and residual add, its LayerNorm too when the input is one. On the subgroup path
/// fc1 stores gelu(fc1) straight into the texture that fc2 reads as its operand, so the hidden
/// layer never exists as a buffer and is never packed. Inference only: nothing in between is
/// kept for a backward.
#[allow(clippy::too_many_arguments)]
pub fn mlp_scaled_residual_forward(
    gpu: &Gpu,
    input: LinearInput,
    w1: &Tensor,
    b1: &Tensor,
    w2: &Tensor,
    b2: &Tensor,
    gamma: &Tensor,
    residual: &Tensor,
) -> Result<Tensor> {
    let (m, k) = input.dims();
    let (hidden, n) = (w1.shape()[0], w2.shape()[0]);
    if w1.numel() != hidden * k || b1.numel() != hidden || w2.numel() != n * hidden {
        bail!(
            "mlp: input {:?}, fc1 {:?} + {:?}, fc2 {:?} do not fit",
            input.x().shape(),
            w1.shape(),
            b1.shape(),
            w2.shape()
        );
    }
    let (rows1, rows2) = (gemm_tile_for(gpu, hidden).0 as usize, gemm_tile_for(gpu, n).0 as usize);
    let fused = subgroup_gemm_fits(gpu, hidden).filter(|&sg| {
        subgroup_gemm_fits(gpu, n).is_some()
            && input.packs(gpu, sg, rows1)
            && hidden <= k_chunk_of(gpu, sg)
            && m.div_ceil(rows2) * rows2 <= gpu.max_texture_side() as usize
    });
    let Some(sg) = fused else {
        let pre = linear_forward(gpu, LinearInput::Plain(&input.matrix(gpu)?), w1, b1)?;
        return linear_scaled_residual_forward(gpu, &pre, w2, b2, gamma, residual, true);
    };
    if residual.numel() != m * n || gamma.numel() != n || b2.numel() != n {
        bail!("mlp: fc2 {:?}, gamma {:?}, residual {:?} do not fit", b2.shape(), gamma.shape(), residual.shape());
    }
    let ta = input.packed(gpu, sg, rows1)?;
    // The hidden layer as fc2's A operand: K = hidden padded to whole broadcast chunks, rows
    // padded to fc2's tile (rows past m are computed by fc2 but never stored).
    let kpad = hidden.div_ceil(4 * sg as usize) * 4 * sg as usize;
    let h = Rc::new(gpu.texture((kpad / 4) as u32, (m.div_ceil(rows2) * rows2) as u32)?);
    let pack_w1 = |r: PackParams| pack_linear_weight(gpu, w1, k, r);
    let into_h = GemmOut::Texture { tex: &h, gelu: true };
    gemm_tiles(
        gpu,
        sg,
        (m, hidden, k),
        0,
        Some(b1),
        into_h,
        1.0,
        false,
        &staged_operand(&ta, "mlp fc1"),
        &pack_w1,
        None,
    )?;
    drop(ta);
    let out = gpu.duplicate(residual)?;
    let pack_h = staged_operand(&h, "mlp fc2");
    if folded_scaled_residual(gpu, sg, (m, n, hidden), w2, b2, &out, &pack_h)? {
        return Ok(out);
    }
    let pack_w2 = |r: PackParams| pack_linear_weight(gpu, w2, hidden, r);
    let c = GemmOut::Buffer(&out);
    gemm_tiles(gpu, sg, (m, n, hidden), 0, Some(b2), c, 1.0, true, &pack_h, &pack_w2, Some(gamma))?;
    Ok(out)
}

/// `residual + gamma * (attention(qkv) @ w^T + b)` (qkv [B, N, 3D], w [N', D]): a ViT block's
/// attention, projection, LayerScale and residual add. On the subgroup path the attention
/// stores O straight into the texture the projection reads as its operand (no O buffer, no
/// pack pass). Inference only.
pub fn attention_proj_residual_forward(
    gpu: &Gpu,
    qkv: &Tensor,
    heads: usize,
    w: &Tensor,
    b: &Tensor,
    gamma: &Tensor,
    residual: &Tensor,
) -> Result<Tensor> {
    let qs = qkv.shape();
    let (m, k, n) = (qs[..qs.len().saturating_sub(1)].iter().product::<usize>(), qkv.dim(-1) / 3, w.shape()[0]);
    let rows = gemm_tile_for(gpu, n).0 as usize;
    let fits = subgroup_gemm_fits(gpu, n).filter(|&sg| {
        k <= k_chunk_of(gpu, sg) && m.div_ceil(rows) * rows <= gpu.max_texture_side() as usize && k.is_multiple_of(4)
    });
    if let Some(sg) = fits {
        if w.numel() != n * k || b.numel() != n || gamma.numel() != n || residual.numel() != m * n {
            bail!("attention projection: qkv {:?}, w {:?}, residual {:?} do not fit", qs, w.shape(), residual.shape());
        }
        // Asked before the texture is taken: the pool keeps every size it ever creates.
        if attention::stores_into_texture(gpu, qkv, heads, 4 * sg as usize)? {
            let o = Rc::new(gpu.texture((k / 4) as u32, (m.div_ceil(rows) * rows) as u32)?);
            attention::attention_into_texture(gpu, qkv, heads, &o)?;
            let out = gpu.duplicate(residual)?;
            let pack_o = staged_operand(&o, "attention projection");
            if folded_scaled_residual(gpu, sg, (m, n, k), w, b, &out, &pack_o)? {
                return Ok(out);
            }
            let pack_w = |r: PackParams| pack_linear_weight(gpu, w, k, r);
            let c = GemmOut::Buffer(&out);
            gemm_tiles(gpu, sg, (m, n, k), 0, Some(b), c, 1.0, true, &pack_o, &pack_w, Some(gamma))?;
            return Ok(out);
        }
    }
    let (o, _lse) = attention::attention_forward(gpu, qkv, heads)?;
    linear_scaled_residual_forward(gpu, &o, w, b, gamma, residual, false)
}
