// Fast matmul by subgroup broadcast from textures (see ../shared/docs/lavapipe.md):
// C[c_row0 + r, n] (+)= alpha * sum_k A[r, k] * B[k, n] (+ bias[n]) for one tile of rows.
// A and B come pre-packed by matmul_pack.wgsl: ta texel (x, y) = A[y, 4x .. 4x+3] and
// tb texel (x, y) = B[y, 4x .. 4x+3], both zero-padded to whole tiles.
//
// One workgroup is one subgroup of SG lanes and computes ROWS rows x 4*SG columns; lane l owns
// the four columns 4*(wid.x*SG + l) ... Per K chunk of 4*SG, lane l loads a *different* texel of
// each A row (k = k0 + 4l .. +3); subgroupBroadcast from each constant lane j (or, where the
// adapter's plan loops over the lanes, subgroupShuffle from lane j) then hands every lane the A
// values of k0 + 4j .. +3, which meet the lane's own B texels. Textures, not storage
// buffers: on llvmpipe a texture load is vectorised, while a storage-buffer load whose address
// differs between lanes is a per-lane scalar loop (measured 5x slower for this kernel).
//
// Prepended by src/kernels/matmul.rs: const SG, ROWS, SCALE_COLS. The body marked GENERATED is written out
// there, unrolled over rows (llvmpipe keeps private arrays indexed in loops in memory) and over
// the broadcast lanes, or with a loop over the lanes where KernelPlan::lane_loop says (lavapipe;
// the convolutions, which share the body, always unroll them).

struct Params {
    m: u32,        // rows of this tile that exist
    n: u32,
    kpad: u32,     // K padded to a multiple of 4*SG
    has_bias: u32,
    accumulate: u32,
    alpha: f32,
    c_base: u32,   // first element of this batch entry's C
    c_row0: u32,   // first C row of this tile
    out_mode: u32, // 0: C goes to c (store4); 1: to out_tex (store_texel); 2: to out_tex through GELU
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// C as vec4s: n and c_base are multiples of 4 (subgroup_gemm_fits), so a lane's four columns
// are one vec4 and its store one per-lane access instead of four (each a per-lane scalar loop on
// llvmpipe).
@group(0) @binding(4) var<storage, read_write> c: array<vec4<f32>>;
@group(0) @binding(5) var ta: texture_2d<f32>;
@group(0) @binding(6) var tb: texture_2d<f32>;
// SCALE_COLS (a specialisation): the sum is scaled per column before accumulating, so that
// c = residual + gamma * (A @ B + bias) (LayerScale and the residual add) happens in the store.
@group(0) @binding(7) var<storage, read> col_scale: array<f32>;

// The bias and column scale of a lane's four columns, loaded once per column group (the
// GENERATED body calls col_terms after the K loop) instead of once per row in
// the store: on llvmpipe each storage load whose address differs between lanes is a per-lane
// scalar loop.
struct ColTerms {
    bias: vec4<f32>,   // 0 without a bias and past n
    scale: vec4<f32>,  // 1 without SCALE_COLS and past n
}

fn bias_at(col: u32) -> f32 {
    if (p.has_bias == 1u && col < p.n) { return bias[col]; }
    return 0.0;
}

fn scale_at(col: u32) -> f32 {
    if (SCALE_COLS && col < p.n) { return col_scale[col]; }
    return 1.0;
}

fn bias4(col0: u32) -> vec4<f32> {
    return vec4<f32>(bias_at(col0), bias_at(col0 + 1u), bias_at(col0 + 2u), bias_at(col0 + 3u));
}

fn col_terms(col0: u32) -> ColTerms {
    return ColTerms(bias4(col0), vec4<f32>(scale_at(col0), scale_at(col0 + 1u), scale_at(col0 + 2u), scale_at(col0 + 3u)));
}

fn store4(row: u32, col0: u32, v: vec4<f32>, t: ColTerms) {
    if (row >= p.m || col0 >= p.n) { return; }
    var y = (p.alpha * v + t.bias) * t.scale;
    let o = (p.c_base + (p.c_row0 + row) * p.n + col0) / 4u;
    if (p.accumulate == 1u) { y = y + c[o]; }
    c[o] = y;
}

// A dispatch with a texture output (out_mode 1 or 2) stores C as the next GEMM's packed A operand
// instead of in c: texel (col/4, c_row0 + row) holds four columns of a row, zero past n (the next
// GEMM's K padding), with GELU applied in mode 2. So fc1's output becomes fc2's operand with no
// hidden-layer buffer and no pack pass between them. The store is one texel per lane, where
// store4 is four scalar stores. One pipeline serves every mode (the dispatch binds a stand-in for
// the output it does not use): on lavapipe each pipeline of this kernel keeps 25-30 MB of
// compiled code and LLVM state resident for as long as it lives.
@group(0) @binding(8) var out_tex: texture_storage_2d<rgba32float, write>;

//@INCLUDE erf

fn out_elem(col: u32, v: f32) -> f32 {
    if (col >= p.n) { return 0.0; }
    if (p.out_mode == 2u) { return gelu(v); }
    return v;
}

fn store_texel(row: u32, col0: u32, v: vec4<f32>, t: ColTerms) {
    if (row >= p.m || col0 / 4u >= textureDimensions(out_tex).x) { return; }
    let y = p.alpha * v + t.bias;
    let o = vec4<f32>(out_elem(col0, y.x), out_elem(col0 + 1u, y.y), out_elem(col0 + 2u, y.z), out_elem(col0 + 3u, y.w));
    textureStore(out_tex, vec2<u32>(col0 / 4u, p.c_row0 + row), o);
}

fn store_out(row: u32, col0: u32, v: vec4<f32>, t: ColTerms) {
    if (p.out_mode == 0u) { store4(row, col0, v, t); } else { store_texel(row, col0, v, t); }
}

@compute @workgroup_size(SG)
fn matmul_subgroup_forward(@builtin(workgroup_id) wid: vec3<u32>,
                           @builtin(subgroup_invocation_id) lane: u32) {
    //@GENERATED
}
