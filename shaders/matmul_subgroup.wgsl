// Fast batched matmul by subgroup broadcast (see ../shared/docs/lavapipe.md):
// C[b] = alpha * A[b] @ op(B[b]) (+ bias[n]) (+ C[b] when accumulating), A stored [M, K],
// op(B) = B stored [K, N], or B stored [N, K] when TRANS_B.
//
// One workgroup is one subgroup of SG lanes and computes ROWS rows x 4*SG columns of C; lane l
// owns the vec4 of columns col0 = 4*l. Per K chunk of 4*SG, lane l loads a *different* vec4 of
// each A row (k = k0 + 4l .. +3); subgroupBroadcast from each constant lane j then hands every
// lane the A values for k = k0 + 4j .. +3, which it multiplies with its own B vec4s. On llvmpipe
// only this keeps loads off the slow per-lane path; on real GPUs it is a register-blocked GEMM.
//
// Prepended by src/kernels/matmul.rs: const SG, ROWS and the declarations of `a`, `b` with
// load_a4 / load_b4 (vec4 loads where the strides allow, scalar loads otherwise). The body marked
// GENERATED is written out there fully unrolled (rows and broadcast lanes): llvmpipe keeps
// private arrays indexed in loops in memory, and subgroupBroadcast needs constant lanes.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    trans_a: u32,    // always 0 here (transposed A runs through transpose_forward first)
    trans_b: u32,
    has_bias: u32,
    accumulate: u32,
    alpha: f32,
    batch_stride_a: u32,
    batch_stride_b: u32,
    batch_stride_c: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

// Writes the 4 columns col0.. of one C row (alpha, bias, accumulate, edge guards).
fn store4(base_c: u32, row: u32, col0: u32, v: vec4<f32>) {
    if (row >= p.m) { return; }
    for (var j = 0u; j < 4u; j = j + 1u) {
        let col = col0 + j;
        if (col >= p.n) { return; }
        var x = p.alpha * v[j];
        if (p.has_bias == 1u) { x = x + bias[col]; }
        let o = base_c + row * p.n + col;
        if (p.accumulate == 1u) { x = x + c[o]; }
        c[o] = x;
    }
}

@compute @workgroup_size(SG)
fn matmul_subgroup_forward(@builtin(workgroup_id) wid: vec3<u32>,
                           @builtin(subgroup_invocation_id) lane: u32) {
    //@GENERATED
}
