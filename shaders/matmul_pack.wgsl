// Stages one matmul operand into an rgba32float texture for matmul_subgroup.wgsl:
// texel (x, y) = src(row0 + y, col0 + 4x .. +3), zero outside [row0, rows_end) x [col0, cols_end).
// The zero padding lets the GEMM loop run over whole tiles with no bounds checks.
// One entry point per source on purpose: a single entry switching on a uniform parameter ran
// the GEMMs 10-40 % slower on lavapipe, which executes every arm of a switch under a mask.
//
// matmul_pack: src(i, j) is S[base + i*ld + j], or S[base + j*ld + i] when trans (a transposed
// operand is packed straight into the layout the GEMM reads).
// matmul_pack_im2col: the A operand of a convolution (implicit im2col): row i = output pixel
// (b, oy, ox), column j = (ky, kx, ci) of an HWIO weight read as [KH*KW*Cin, Cout]; S is
// x [B, H, W, Cin], zero where the kernel overhangs the image (padding).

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
    // im2col geometry
    in_h: u32,
    in_w: u32,
    cin: u32,
    out_h: u32,
    out_w: u32,
    kw: u32,
    stride: u32,
    pad: u32,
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

// The four elements of texel gid of the region (zero outside it).
fn region_texel(gid: vec3<u32>) -> vec4<f32> {
    let i = p.row0 + gid.y;
    let j = p.col0 + 4u * gid.x;
    return vec4<f32>(elem(i, j), elem(i, j + 1u), elem(i, j + 2u), elem(i, j + 3u));
}

@compute @workgroup_size(16, 16)
fn matmul_pack(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.tex_w || gid.y >= p.tex_h) { return; }
    textureStore(packed, vec2<u32>(gid.x, gid.y), region_texel(gid));
}

// matmul_pack with GELU applied to every element: the fc2 operand of an MLP straight from fc1's
// output, with no GELU pass between them (inference; training keeps the pre-activation).
//@INCLUDE erf

@compute @workgroup_size(16, 16)
fn matmul_pack_gelu(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.tex_w || gid.y >= p.tex_h) { return; }
    // gelu(0) = 0 keeps the zero padding.
    let v = region_texel(gid);
    textureStore(packed, vec2<u32>(gid.x, gid.y), vec4<f32>(gelu(v.x), gelu(v.y), gelu(v.z), gelu(v.w)));
}

// matmul_pack with column j of the region scaled by col_scale[j]: a Linear weight's B = w^T with
// a ViT block's LayerScale folded in, staged once for a model that only infers, so that its
// projection and fc2 GEMMs need no per-column scale (and lavapipe no pipeline for one).
@group(0) @binding(3) var<storage, read> col_scale: array<f32>;

fn scale_at(j: u32) -> f32 {
    if (j >= p.cols_end) { return 0.0; }
    return col_scale[j];
}

@compute @workgroup_size(16, 16)
fn matmul_pack_col_scaled(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.tex_w || gid.y >= p.tex_h) { return; }
    let j = p.col0 + 4u * gid.x;
    let scale = vec4<f32>(scale_at(j), scale_at(j + 1u), scale_at(j + 2u), scale_at(j + 3u));
    textureStore(packed, vec2<u32>(gid.x, gid.y), region_texel(gid) * scale);
}

// Index into x of im2col element (output pixel, (ky, kx, ci)), or -1 where the kernel
// overhangs the image (zero padding).
fn im2col_index(pixel: u32, col: u32) -> i32 {
    let ci = col % p.cin;
    let kx = (col / p.cin) % p.kw;
    let ky = col / (p.cin * p.kw);
    let ox = pixel % p.out_w;
    let oy = (pixel / p.out_w) % p.out_h;
    let b = pixel / (p.out_w * p.out_h);
    let iy = i32(oy * p.stride + ky) - i32(p.pad);
    let ix = i32(ox * p.stride + kx) - i32(p.pad);
    if (iy < 0 || ix < 0 || iy >= i32(p.in_h) || ix >= i32(p.in_w)) { return -1; }
    return i32(((b * p.in_h + u32(iy)) * p.in_w + u32(ix)) * p.cin + ci);
}

fn im2col(pixel: u32, col: u32) -> f32 {
    let at = im2col_index(pixel, col);
    if (at < 0) { return 0.0; }
    return src[u32(at)];
}

fn conv_elem(i: u32, j: u32) -> f32 {
    if (i >= p.rows_end || j >= p.cols_end) { return 0.0; }
    return im2col(i, j);
}

@compute @workgroup_size(16, 16)
fn matmul_pack_im2col(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.tex_w || gid.y >= p.tex_h) { return; }
    let i = p.row0 + gid.y;
    let j = p.col0 + 4u * gid.x;
    textureStore(packed, vec2<u32>(gid.x, gid.y), vec4<f32>(conv_elem(i, j), conv_elem(i, j + 1u), conv_elem(i, j + 2u), conv_elem(i, j + 3u)));
}

// matmul_pack_im2col with one vec4 load per texel instead of four scalar loads and four index
// computations; needs cin a multiple of 4 (a texel's four columns are then four channels of one
// input pixel). Same params; src4 is src. (For plain matrices the vec4 load measured slower than
// four scalar ones on lavapipe, so matmul_pack has no such variant.)
@group(0) @binding(4) var<storage, read> src4: array<vec4<f32>>;

@compute @workgroup_size(16, 16)
fn matmul_pack_im2col_vec4(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.tex_w || gid.y >= p.tex_h) { return; }
    let i = p.row0 + gid.y;
    let j = p.col0 + 4u * gid.x;
    var v = vec4<f32>(0.0);
    if (i < p.rows_end && j < p.cols_end) {
        let at = im2col_index(i, j);
        if (at >= 0) { v = src4[u32(at) / 4u]; }
    }
    textureStore(packed, vec2<u32>(gid.x, gid.y), v);
}

// The transposed im2col: row i = (ky, kx, ci), column j = output pixel, i.e. the A operand of
// a convolution's weight gradient dW[(ky, kx, ci), co] = sum over pixels of x * dy.
fn conv_elem_t(i: u32, j: u32) -> f32 {
    if (i >= p.rows_end || j >= p.cols_end) { return 0.0; }
    return im2col(j, i);
}

@compute @workgroup_size(16, 16)
fn matmul_pack_im2col_t(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.tex_w || gid.y >= p.tex_h) { return; }
    let i = p.row0 + gid.y;
    let j = p.col0 + 4u * gid.x;
    textureStore(packed, vec2<u32>(gid.x, gid.y), vec4<f32>(conv_elem_t(i, j), conv_elem_t(i, j + 1u), conv_elem_t(i, j + 2u), conv_elem_t(i, j + 3u)));
}

// matmul_unpack, the inverse of matmul_pack over a whole matrix (base, row0 and col0 zero, the
// region all of it): each texel's four elements written back to dst where matmul_pack read
// them. It gives back the buffer of a weight a model that only infers held only as its staged
// texture (`release_buffer`), for a kernel that reads the weight some other way (a fallback
// for an input past the texture side); rgba16float textures give the 16-bit values.
@group(0) @binding(5) var staged: texture_2d<f32>;
@group(0) @binding(6) var<storage, read_write> dst: array<f32>;

fn unpack_elem(i: u32, j: u32, v: f32) {
    if (i >= p.rows_end || j >= p.cols_end) { return; }
    if (p.trans == 1u) { dst[j * p.ld + i] = v; } else { dst[i * p.ld + j] = v; }
}

@compute @workgroup_size(16, 16)
fn matmul_unpack(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.tex_w || gid.y >= p.tex_h) { return; }
    let v = textureLoad(staged, vec2<u32>(gid.x, gid.y), 0);
    let j = 4u * gid.x;
    unpack_elem(gid.y, j, v.x);
    unpack_elem(gid.y, j + 1u, v.y);
    unpack_elem(gid.y, j + 2u, v.z);
    unpack_elem(gid.y, j + 3u, v.w);
}
