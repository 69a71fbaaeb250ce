// Stages one matmul operand into an rgba32float texture for matmul_subgroup.wgsl:
// texel (x, y) = src[row0 + y, col0 + 4x .. +3], zero outside [row0, rows_end) x [col0, cols_end).
// src(i, j) is S[base + i*ld + j], or S[base + j*ld + i] when trans (a transposed operand is
// packed straight into the layout the GEMM reads). The zero padding lets the GEMM loop run
// over whole tiles with no bounds checks.

struct Params {
    base: u32,
    ld: u32,
    trans: u32,
    row0: u32,
    rows_end: u32,
    col0: u32,
    cols_end: u32,
    tex_w: u32,
    tex_h: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var packed: texture_storage_2d<rgba32float, write>;

fn elem(i: u32, j: u32) -> f32 {
    if (i >= p.rows_end || j >= p.cols_end) { return 0.0; }
    if (p.trans == 1u) { return src[p.base + j * p.ld + i]; }
    return src[p.base + i * p.ld + j];
}

@compute @workgroup_size(16, 16)
fn matmul_pack(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.tex_w || gid.y >= p.tex_h) { return; }
    let i = p.row0 + gid.y;
    let j = p.col0 + 4u * gid.x;
    textureStore(packed, vec2<u32>(gid.x, gid.y), vec4<f32>(elem(i, j), elem(i, j + 1u), elem(i, j + 2u), elem(i, j + 3u)));
}
