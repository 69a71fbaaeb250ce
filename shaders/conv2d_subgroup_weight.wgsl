// The weight gradient of a convolution as the subgroup-broadcast GEMM of matmul_subgroup.wgsl,
// with an implicit im2col B operand:
//   dW[(ky, kx, ci), co] (+)= sum over output pixels q of dy[q, co] * x[q shifted by (ky, kx), ci]
// computed as dW^T = dy^T [Cout, pixels] @ im2col(x) [pixels, KH*KW*Cin] and stored transposed
// into the HWIO weight's layout. A (dy^T) is packed by matmul_pack.wgsl for one chunk of pixels
// (k_base .. k_end); B is never materialised: the texel B[q, 4 c4 ..] of tap (ky, kx) is read
// straight from x staged as a texture (texel (x*cin4 + c4, b*H + y) = channels 4c4..4c4+3 of
// input pixel (b, y, x)), zero where the kernel overhangs the image. That replaces the pack of a
// 9x transposed im2col (the 3x3 case) by packs of x and dy themselves. Needs Cin a multiple of 4.
//
// Prepended by src/kernels/conv2d.rs: const SG, ROWS; the GENERATED body (matmul.rs's generator
// with its implicit-B loads) is unrolled over rows and lanes as in matmul_subgroup.wgsl.

struct Params {
    m: u32,        // rows (output channels) of this tile that exist
    n: u32,        // KH*KW*Cin: columns of dW^T
    kpad: u32,     // pixels of this chunk, padded to a multiple of 4*SG
    accumulate: u32,
    c_row0: u32,   // first output channel of this tile
    ld: u32,       // Cout: the stride of dW's rows
    k_base: u32,   // first output pixel of this chunk
    k_end: u32,    // one past the last output pixel of this chunk
    n4: u32,       // n / 4: texel columns of B that exist
    cin4: u32,
    kw: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    stride: u32,
    pad: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
@group(0) @binding(5) var ta: texture_2d<f32>;
@group(0) @binding(6) var tx: texture_2d<f32>;

// dW^T[co, col] goes to dW[col, co].
fn store4(row: u32, col0: u32, v: vec4<f32>) {
    if (row >= p.m) { return; }
    for (var j = 0u; j < 4u; j = j + 1u) {
        let col = col0 + j;
        if (col >= p.n) { return; }
        let o = col * p.ld + p.c_row0 + row;
        var x = v[j];
        if (p.accumulate == 1u) { x = x + c[o]; }
        c[o] = x;
    }
}

// The B texel of output pixel q for tap (ky, kx): x is read as it is (no ReLU).
fn relu_input() -> bool { return false; }

//@INCLUDE im2col_load

@compute @workgroup_size(SG)
fn conv2d_subgroup_backward_weight(@builtin(workgroup_id) wid: vec3<u32>,
                                   @builtin(subgroup_invocation_id) lane: u32) {
    //@GENERATED
}
