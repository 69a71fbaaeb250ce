// General batched matmul, the fallback for adapters without subgroups (or shapes past the
// texture limits): C[b] = alpha * op(A[b]) @ op(B[b]) (+ bias[n]) (+ C[b] when accumulating).
// op(A) is [M, K] (A stored [M, K], or [K, M] when trans_a); op(B) is [K, N] (B stored [K, N],
// or [N, K] when trans_b). Each invocation computes a 4x4 block of C; a workgroup 32x32.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    trans_a: u32,
    trans_b: u32,
    has_bias: u32,
    accumulate: u32,
    alpha: f32,
    batch_stride_a: u32,  // 0 broadcasts A over the batch
    batch_stride_b: u32,
    batch_stride_c: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

fn load_a(base: u32, row: u32, kk: u32) -> f32 {
    if (row >= p.m || kk >= p.k) { return 0.0; }
    if (p.trans_a == 1u) { return a[base + kk * p.m + row]; }
    return a[base + row * p.k + kk];
}

fn load_b(base: u32, kk: u32, col: u32) -> f32 {
    if (col >= p.n || kk >= p.k) { return 0.0; }
    if (p.trans_b == 1u) { return b[base + col * p.k + kk]; }
    return b[base + kk * p.n + col];
}

@compute @workgroup_size(8, 8)
fn matmul_forward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    if (row0 >= p.m || col0 >= p.n) { return; }
    let batch = gid.z;
    let base_a = batch * p.batch_stride_a;
    let base_b = batch * p.batch_stride_b;
    var acc: array<vec4<f32>, 4>;
    for (var kk = 0u; kk < p.k; kk = kk + 1u) {
        let bv = vec4<f32>(load_b(base_b, kk, col0), load_b(base_b, kk, col0 + 1u),
                           load_b(base_b, kk, col0 + 2u), load_b(base_b, kk, col0 + 3u));
        for (var r = 0u; r < 4u; r = r + 1u) {
            acc[r] = acc[r] + load_a(base_a, row0 + r, kk) * bv;
        }
    }
    let base_c = batch * p.batch_stride_c;
    for (var r = 0u; r < 4u; r = r + 1u) {
        let row = row0 + r;
        if (row >= p.m) { break; }
        for (var j = 0u; j < 4u; j = j + 1u) {
            let col = col0 + j;
            if (col >= p.n) { break; }
            var v = p.alpha * acc[r][j];
            if (p.has_bias == 1u) { v = v + bias[col]; }
            let o = base_c + row * p.n + col;
            if (p.accumulate == 1u) { v = v + c[o]; }
            c[o] = v;
        }
    }
}
