// Portable GEMM: the standard WebGPU scheme of workgroup-memory tiles with register blocking, for
// adapters whose subgroup size is not fixed (AMD RDNA 32..64, Intel 8..32, most mobile GPUs) and
// wherever `ODGPU_KERNELS=portable` asks for it. It needs no subgroups and no textures.
//
// C[z] = alpha * op(A[z]) @ B[z] (+ bias[n]) (* col_scale[n]) (+ C[z] when accumulating), with
// batch entry z = outer * heads + inner placed by two strides per operand (attention's
// [batch, head] pairs; plain batches have heads = 1) and a leading dimension per operand, so
// strided views (one head's columns of qkv) need no copy.
//
// op(A) is, by A_MODE:
//   0: a matrix, [M, K] with leading dimension lda, or stored [K, M] when trans_a;
//   1: the implicit im2col of a channels-last image x [B, H, W, Cin]: row = output pixel
//      (b, oy, ox), column = (ky, kx, ci) (a convolution with HWIO weights as B);
//   2: the transpose of mode 1 (row = (ky, kx, ci), column = output pixel; a weight gradient).
// B is [K, N] with leading dimension ldb, or stored [N, K] when trans_b (a PyTorch Linear).
//
// A workgroup of WG x WG invocations computes a (4*RM*WG) x (4*CN*WG) tile of C; invocation
// (tx, ty) owns rows 4*(ty + WG*i) + r and columns 4*(tx + WG*j) + c, so neighbouring
// invocations read neighbouring vec4s of the tiles and write neighbouring vec4s of C. Each K step
// of BK stages both operand tiles in workgroup memory as vec4s (four rows of A, four columns of
// B), then every staged value is reused 4*CN (A) or 4*RM (B) times from registers.
//
// B's words are f32 bits, or with B_HALF two 16-bit floats each (a weight held at --precision
// f16: element i in word i / 2, the low half first; shaders/half.wgsl packs them).
//
// Prepended by src/kernels/matmul_tiled.rs: const WG, RM, CN, BK, A_MODE, GELU_A, RELU_A,
// SCALE_COLS, B_HALF.

struct Params {
    m: u32,
    n: u32,
    k: u32,        // end of this dispatch's K range
    k_begin: u32,  // start of this dispatch's K range (the host splits long K loops)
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
    // A_MODE 1 and 2: the convolution's geometry.
    in_h: u32,
    in_w: u32,
    cin: u32,
    out_h: u32,
    out_w: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    b_base: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<u32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
@group(0) @binding(5) var<storage, read> col_scale: array<f32>;

const BM4: u32 = RM * WG;       // vec4 row groups per tile
const BN4: u32 = CN * WG;       // vec4 column groups per tile
const THREADS: u32 = WG * WG;

var<workgroup> tile_a: array<vec4<f32>, BK * BM4>;  // [kk][row group]
var<workgroup> tile_b: array<vec4<f32>, BK * BN4>;  // [kk][column group]

//@INCLUDE erf
//@INCLUDE half_bits

// x[pixel(b, iy, ix), ci] for im2col element (output pixel q, column kk = (ky, kx, ci)); zero in
// the padding.
fn im2col(base: u32, q: u32, kk: u32) -> f32 {
    let ci = kk % p.cin;
    let tap = kk / p.cin;
    let kx = tap % p.kw;
    let ky = tap / p.kw;
    let ox = q % p.out_w;
    let rest = q / p.out_w;
    let oy = rest % p.out_h;
    let bi = rest / p.out_h;
    let iy = i32(oy * p.stride + ky) - i32(p.pad);
    let ix = i32(ox * p.stride + kx) - i32(p.pad);
    if (iy < 0 || ix < 0 || iy >= i32(p.in_h) || ix >= i32(p.in_w)) { return 0.0; }
    return a[base + ((bi * p.in_h + u32(iy)) * p.in_w + u32(ix)) * p.cin + ci];
}

fn load_a(base: u32, row: u32, kk: u32) -> f32 {
    if (row >= p.m || kk >= p.k) { return 0.0; }
    var v: f32;
    if (A_MODE == 1u) {
        v = im2col(base, row, kk);
    } else if (A_MODE == 2u) {
        v = im2col(base, kk, row);
    } else if (p.trans_a == 1u) {
        v = a[base + kk * p.lda + row];
    } else {
        v = a[base + row * p.lda + kk];
    }
    if (GELU_A) { v = gelu(v); }
    if (RELU_A) { v = max(v, 0.0); }
    return v;
}

fn b_at(i: u32) -> f32 {
    if (B_HALF) { return half_to_f32(b[i >> 1u] >> (16u * (i & 1u))); }
    return bitcast<f32>(b[i]);
}

fn load_b(base: u32, kk: u32, col: u32) -> f32 {
    if (col >= p.n || kk >= p.k) { return 0.0; }
    if (p.trans_b == 1u) { return b_at(base + col * p.ldb + kk); }
    return b_at(base + kk * p.ldb + col);
}

fn store(base: u32, row: u32, col: u32, v: f32) {
    if (row >= p.m || col >= p.n) { return; }
    var x = p.alpha * v;
    if (p.has_bias == 1u) { x = x + bias[col]; }
    if (SCALE_COLS) { x = x * col_scale[col]; }
    let o = base + row * p.ldc + col;
    if (p.accumulate == 1u) { x = x + c[o]; }
    c[o] = x;
}

@compute @workgroup_size(WG, WG)
fn matmul_tiled_forward(@builtin(local_invocation_id) lid: vec3<u32>,
                        @builtin(workgroup_id) wid: vec3<u32>) {
    let tx = lid.x;
    let ty = lid.y;
    let t = ty * WG + tx;
    let outer = wid.z / p.heads;
    let inner = wid.z % p.heads;
    let base_a = p.a_base + outer * p.a_outer + inner * p.a_inner;
    let base_b = p.b_base + outer * p.b_outer + inner * p.b_inner;
    let base_c = p.c_base + outer * p.c_outer + inner * p.c_inner;
    let row0 = wid.y * BM4 * 4u;
    let col0 = wid.x * BN4 * 4u;

    var acc: array<vec4<f32>, RM * 4u * CN>;  // [row group i][row r][column group j]
    for (var k0 = p.k_begin; k0 < p.k; k0 = k0 + BK) {
        // Stage A: vec4 e holds rows 4*(e / BK) .. +3 of column k0 + e % BK (consecutive
        // invocations take consecutive k, which are adjacent in a row-major A).
        for (var e = t; e < BK * BM4; e = e + THREADS) {
            let kk = e % BK;
            let rg = e / BK;
            let r = row0 + 4u * rg;
            let k = k0 + kk;
            tile_a[kk * BM4 + rg] = vec4<f32>(load_a(base_a, r, k), load_a(base_a, r + 1u, k),
                                              load_a(base_a, r + 2u, k), load_a(base_a, r + 3u, k));
        }
        // Stage B: vec4 e holds columns 4*(e % BN4) .. +3 of row k0 + e / BN4.
        for (var e = t; e < BK * BN4; e = e + THREADS) {
            let cg = e % BN4;
            let kk = e / BN4;
            let col = col0 + 4u * cg;
            let k = k0 + kk;
            tile_b[kk * BN4 + cg] = vec4<f32>(load_b(base_b, k, col), load_b(base_b, k, col + 1u),
                                              load_b(base_b, k, col + 2u), load_b(base_b, k, col + 3u));
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk = kk + 1u) {
            var bv: array<vec4<f32>, CN>;
            for (var j = 0u; j < CN; j = j + 1u) {
                bv[j] = tile_b[kk * BN4 + tx + WG * j];
            }
            for (var i = 0u; i < RM; i = i + 1u) {
                let av = tile_a[kk * BM4 + ty + WG * i];
                for (var r = 0u; r < 4u; r = r + 1u) {
                    for (var j = 0u; j < CN; j = j + 1u) {
                        let o = (i * 4u + r) * CN + j;
                        acc[o] = acc[o] + av[r] * bv[j];
                    }
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < RM; i = i + 1u) {
        for (var r = 0u; r < 4u; r = r + 1u) {
            let row = row0 + 4u * (ty + WG * i) + r;
            for (var j = 0u; j < CN; j = j + 1u) {
                let col = col0 + 4u * (tx + WG * j);
                let v = acc[(i * 4u + r) * CN + j];
                store(base_c, row, col, v.x);
                store(base_c, row, col + 1u, v.y);
                store(base_c, row, col + 2u, v.z);
                store(base_c, row, col + 3u, v.w);
            }
        }
    }
}
