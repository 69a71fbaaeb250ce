//! Launcher for shaders/matmul_tiled.wgsl, the portable GEMM (workgroup-memory tiles with
//! register blocking): every GEMM, convolution and attention product on adapters without a fixed
//! subgroup size, or everywhere under `ODGPU_KERNELS=portable`.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

use super::{ensure_u32, flag};
use crate::gpu::{Gpu, KernelKey, Tensor};
use crate::tiles::{Config, TiledTile, Tunable, TunedKernel};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    k_begin: u32,
    trans_a: u32,
    trans_b: u32,
    lda: u32,
    ldb: u32,
    ldc: u32,
    has_bias: u32,
    accumulate: u32,
    alpha: f32,
    heads: u32,
    a_outer: u32,
    a_inner: u32,
    b_outer: u32,
    b_inner: u32,
    c_outer: u32,
    c_inner: u32,
    a_base: u32,
    c_base: u32,
    geometry: Geometry,
    b_base: u32,
    _pad: u32,
}

/// A convolution's geometry, for the implicit-im2col A operands.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug, PartialEq, Eq)]
pub struct Geometry {
    pub in_h: u32,
    pub in_w: u32,
    pub cin: u32,
    pub out_h: u32,
    pub out_w: u32,
    pub kw: u32,
    pub stride: u32,
    pub pad: u32,
}

/// What op(A) is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OperandA {
    /// A matrix: element (row, k) at `row * ld + k`, or `k * ld + row` when transposed.
    Matrix { trans: bool, ld: usize },
    /// The im2col of a channels-last image: row = output pixel, column = (ky, kx, ci).
    Im2col(Geometry),
    /// The transposed im2col: row = (ky, kx, ci), column = output pixel.
    Im2colTransposed(Geometry),
}

/// How batch entries are laid out: `outer * heads + inner` entries, each operand offset by
/// `outer * stride.0 + inner * stride.1` elements.
#[derive(Clone, Copy, Debug, Default)]
pub struct BatchLayout {
    pub outer: usize,
    pub heads: usize,
    pub a: (usize, usize),
    pub b: (usize, usize),
    pub c: (usize, usize),
}

impl BatchLayout {
    /// One matrix product.
    pub fn single() -> BatchLayout {
        BatchLayout { outer: 1, heads: 1, ..Default::default() }
    }
}

/// One portable GEMM: C (+)= alpha * op(A) @ op(B) (+ bias) (* col_scale), over a batch layout.
pub struct TiledGemm<'a> {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub a: &'a Tensor,
    pub op_a: OperandA,
    /// First element of A for batch entry 0 (matrix A only).
    pub a_base: usize,
    pub b: &'a Tensor,
    /// First element of B for batch entry 0.
    pub b_base: usize,
    pub trans_b: bool,
    pub ldb: usize,
    pub c: &'a Tensor,
    pub ldc: usize,
    pub c_base: usize,
    pub batch: BatchLayout,
    pub bias: Option<&'a Tensor>,
    /// Per-column factor applied after the bias, before accumulating (LayerScale).
    pub col_scale: Option<&'a Tensor>,
    pub alpha: f32,
    pub accumulate: bool,
    /// GELU (exact) or ReLU applied to A as it is staged.
    pub gelu_a: bool,
    pub relu_a: bool,
}

impl<'a> TiledGemm<'a> {
    /// A plain `C [M, N] = A [M, K] @ B [K, N]` with dense row-major operands.
    pub fn new(m: usize, n: usize, k: usize, a: &'a Tensor, b: &'a Tensor, c: &'a Tensor) -> TiledGemm<'a> {
        TiledGemm {
            m,
            n,
            k,
            a,
            op_a: OperandA::Matrix { trans: false, ld: k },
            a_base: 0,
            b,
            b_base: 0,
            trans_b: false,
            ldb: n,
            c,
            ldc: n,
            c_base: 0,
            batch: BatchLayout::single(),
            bias: None,
            col_scale: None,
            alpha: 1.0,
            accumulate: false,
            gelu_a: false,
            relu_a: false,
        }
    }
}

/// The tile: the adapter's kernel plan's (`tiles::plan`: an unmeasured GPU gets the common
/// WebGPU shape, 16x16 invocations of 4x4 outputs, a 64x64 tile, K steps of 16, 8 KiB of
/// workgroup memory). `Tiles::set_tiled_tile` overrides it (`odgpu bench kernels --tiled-tile
/// WGxRMxCNxBK` for tuning on a new adapter).
pub fn tiled_tile(gpu: &Gpu) -> TiledTile {
    gpu.tiles.tiled_tile_override().unwrap_or(gpu.tiles.plan().tiled_tile)
}

/// The tile for a GEMM `n` columns wide: the override, the tuning file's for this N or for any,
/// the plan's.
pub fn tiled_tile_for(gpu: &Gpu, n: usize) -> TiledTile {
    if let Some(t) = gpu.tiles.tiled_tile_override() {
        return t;
    }
    let (tile, from) = match gpu.tiles.tuned().portable_gemm.get(n) {
        Some((t, exact)) => (t, if exact { "tuned" } else { "tuned, any shape" }),
        None => (gpu.tiles.plan().tiled_tile, "plan"),
    };
    gpu.tiles.note_tile(TunedKernel::PortableGemm, n, Config::Tiled(tile), from);
    tile
}

/// The kernel's key for one tile and one set of specialisations (public for the shader
/// validation test).
pub fn tiled_key(t: TiledTile, a_mode: u32, gelu_a: bool, relu_a: bool, scale_cols: bool, b_half: bool) -> KernelKey {
    KernelKey::new("matmul_tiled", "matmul_tiled_forward").with_consts(format!(
        "const WG: u32 = {}u;\nconst RM: u32 = {}u;\nconst CN: u32 = {}u;\nconst BK: u32 = {}u;\n\
         const A_MODE: u32 = {a_mode}u;\nconst GELU_A: bool = {gelu_a};\nconst RELU_A: bool = {relu_a};\n\
         const SCALE_COLS: bool = {scale_cols};\nconst B_HALF: bool = {b_half};\n",
        t.wg, t.rm, t.cn, t.bk
    ))
}

/// Runs one portable GEMM.
pub fn matmul_tiled_into(gpu: &Gpu, g: &TiledGemm) -> Result<()> {
    gpu.tiles.note_tunable(Tunable::PortableGemm { m: g.m, n: g.n, k: g.k });
    let t = tiled_tile_for(gpu, g.n);
    if t.shared_bytes() > gpu.limits.max_compute_workgroup_storage_size
        || t.wg * t.wg > gpu.limits.max_compute_invocations_per_workgroup
    {
        bail!(
            "matmul_tiled: the tile {}x{}x{}x{} needs {} B of workgroup memory and {} invocations; this device \
             has {} B and {}",
            t.wg,
            t.rm,
            t.cn,
            t.bk,
            t.shared_bytes(),
            t.wg * t.wg,
            gpu.limits.max_compute_workgroup_storage_size,
            gpu.limits.max_compute_invocations_per_workgroup
        );
    }
    let (a_mode, trans_a, lda, geometry) = match g.op_a {
        OperandA::Matrix { trans, ld } => (0, trans, ld, Geometry::default()),
        OperandA::Im2col(geo) => (1, false, 0, geo),
        OperandA::Im2colTransposed(geo) => (2, false, 0, geo),
    };
    let entries = g.batch.outer * g.batch.heads;
    if g.batch.heads == 0 {
        bail!("matmul_tiled: a batch layout needs at least one head");
    }
    for numel in [g.a.numel(), g.b.numel(), g.c.numel()] {
        ensure_u32("matmul_tiled", numel)?;
    }
    let p = Params {
        m: g.m as u32,
        n: g.n as u32,
        k: 0,
        k_begin: 0,
        trans_a: flag(trans_a),
        trans_b: flag(g.trans_b),
        lda: lda as u32,
        ldb: g.ldb as u32,
        ldc: g.ldc as u32,
        has_bias: flag(g.bias.is_some()),
        accumulate: flag(g.accumulate),
        alpha: g.alpha,
        heads: g.batch.heads as u32,
        a_outer: g.batch.a.0 as u32,
        a_inner: g.batch.a.1 as u32,
        b_outer: g.batch.b.0 as u32,
        b_inner: g.batch.b.1 as u32,
        c_outer: g.batch.c.0 as u32,
        c_inner: g.batch.c.1 as u32,
        a_base: g.a_base as u32,
        c_base: g.c_base as u32,
        geometry,
        b_base: g.b_base as u32,
        _pad: 0,
    };
    // A weight held in 16 bits (`matmul_staging::stage_linear_weight` at f16) is read from its words.
    let half = g.b.half_copy();
    let b = half.as_ref().unwrap_or(g.b);
    let key = tiled_key(t, a_mode, g.gelu_a, g.relu_a, g.col_scale.is_some(), half.is_some());
    let groups =
        [g.n.div_ceil(t.cols()) as u32, g.m.div_ceil(t.rows()) as u32, ensure_u32("matmul_tiled batch", entries)?];
    // K runs in chunks, each accumulating onto the last (bias only in the first; alpha and the
    // column scale are linear, so they apply per chunk). On lavapipe one dispatch with a K loop
    // past about 2000 steps of BK returned sums that had stopped early (measured: K = 40000 at
    // 8x8 invocations lost the last 3400 terms), and on a GPU a shorter dispatch keeps clear of
    // the driver's watchdog.
    let chunk = (K_CHUNK_STEPS * t.bk) as usize;
    for k0 in (0..g.k.max(1)).step_by(chunk) {
        let first = k0 == 0;
        let p = Params {
            k: (k0 + chunk).min(g.k) as u32,
            k_begin: k0 as u32,
            has_bias: flag(first && g.bias.is_some()),
            accumulate: flag(g.accumulate || !first),
            ..p
        };
        // Unused bindings take A: a read-only binding of C would conflict with its writable one.
        gpu.dispatch(
            &key,
            bytemuck::bytes_of(&p),
            &[g.a.ro(1), b.ro(2), g.bias.unwrap_or(g.a).ro(3), g.c.rw(4), g.col_scale.unwrap_or(g.a).ro(5)],
            groups,
        )?;
    }
    Ok(())
}

/// Steps of BK one dispatch runs at most.
const K_CHUNK_STEPS: u32 = 256;
