// Convolution as the subgroup-broadcast GEMM of matmul_subgroup.wgsl with an implicit im2col:
// y[pixel, co] (+)= alpha * sum_k A[pixel, k] * W[k, co] (+ bias[co]), k = (ky, kx, ci) of an
// HWIO weight packed as B [KH*KW*Cin, Cout]. A is never materialised: lane l of a K chunk reads
// its texel A[pixel, 4(k0/4 + l) ..] straight from x staged as a texture (texel (x*cin4 + c4,
// b*H + y) = channels 4c4..4c4+3 of input pixel (b, y, x)), zero where the kernel overhangs
// the image. That replaces a pack of 9x the input (the 3x3 im2col) by a pack of the input
// itself. Needs Cin a multiple of 4 (a texel is four channels of one pixel).
//
// Prepended by src/kernels/conv2d.rs: const SG, ROWS; the GENERATED body (matmul.rs's generator
// with its conv loads) is unrolled over rows and lanes as in matmul_subgroup.wgsl. relu_input
// applies max(x, 0) to x as it is read (conv(relu(x)) in one pass) and texture_out picks where y
// goes. Both are parameters, not specialisations: on lavapipe each compiled variant of this
// unrolled kernel keeps 5-20 MB resident, while the flags cost a select per load and, as
// llvmpipe runs both arms of a branch under a mask, the other store's masked-off writes, once
// per output texel against a K loop of 2 to 108 chunks.

struct Params {
    m: u32,        // rows (output pixels) of this tile that exist
    n: u32,        // Cout
    kpad: u32,     // K padded to a multiple of 4*SG
    has_bias: u32,
    accumulate: u32,
    alpha: f32,
    c_base: u32,
    c_row0: u32,   // first output pixel of this tile
    k4: u32,       // K / 4: texels of A that exist
    cin4: u32,
    kw: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    stride: u32,
    pad: u32,
    relu_input: u32,
    texture_out: u32,  // 1: y goes to out_tex (store_texel), 0: to c (store4)
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
@group(0) @binding(5) var tx: texture_2d<f32>;
@group(0) @binding(6) var tb: texture_2d<f32>;

// The bias of a lane's four columns, loaded once per column group (the GENERATED body calls
// col_terms after the K loop) instead of once per row in the store: on llvmpipe each storage
// load whose address differs between lanes is a per-lane scalar loop.
struct ColTerms {
    bias: vec4<f32>,  // 0 without a bias and past n
}

fn bias_at(col: u32) -> f32 {
    if (p.has_bias == 1u && col < p.n) { return bias[col]; }
    return 0.0;
}

fn col_terms(col0: u32) -> ColTerms {
    return ColTerms(vec4<f32>(bias_at(col0), bias_at(col0 + 1u), bias_at(col0 + 2u), bias_at(col0 + 3u)));
}

fn store4(row: u32, col0: u32, v: vec4<f32>, t: ColTerms) {
    if (row >= p.m) { return; }
    let y = p.alpha * v + t.bias;
    for (var j = 0u; j < 4u; j = j + 1u) {
        let col = col0 + j;
        if (col >= p.n) { return; }
        var x = y[j];
        let o = p.c_base + (p.c_row0 + row) * p.n + col;
        if (p.accumulate == 1u) { x = x + c[o]; }
        c[o] = x;
    }
}

// The kernels with a texture output store y as the next convolution's staged input instead
// (the layout tx has: texel (ox*n/4 + c4, b*out_h + oy) = channels 4c4.. of output pixel
// (b, oy, ox); Cout a multiple of 4), one texel per lane: a residual conv unit's first
// convolution hands its output to the second with no buffer and no pack in between.
@group(0) @binding(8) var out_tex: texture_storage_2d<rgba32float, write>;

fn store_texel(row: u32, col0: u32, v: vec4<f32>, t: ColTerms) {
    if (row >= p.m || col0 >= p.n) { return; }
    let o = p.alpha * v + t.bias;
    let pix = p.c_row0 + row;
    textureStore(out_tex, vec2<u32>((pix % p.out_w) * (p.n / 4u) + col0 / 4u, pix / p.out_w), o);
}

fn relu_input() -> bool { return p.relu_input == 1u; }

fn store_out(row: u32, col0: u32, v: vec4<f32>, t: ColTerms) {
    if (p.texture_out == 1u) { store_texel(row, col0, v, t); } else { store4(row, col0, v, t); }
}

//@INCLUDE im2col_load
//@INCLUDE udiv

@compute @workgroup_size(SG)
fn conv2d_subgroup_forward(@builtin(workgroup_id) wid: vec3<u32>,
                           @builtin(subgroup_invocation_id) lane: u32) {
    //@GENERATED
}
