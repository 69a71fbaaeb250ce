// Row softmax over the last dimension, one workgroup per row.

struct Params {
    rows: u32,
    cols: u32,
    accumulate: u32,
    // softmax_lse_forward: row r's log-sum-exp goes to lse[lse_base + (r / rows_per_head) *
    // lse_head_stride + r % rows_per_head] (attention's [B, H, N] statistics for a chunk of
    // query rows of every head).
    lse_base: u32,
    rows_per_head: u32,
    lse_head_stride: u32,
    _pad: vec2<u32>,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;   // forward: input; backward: y
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@group(0) @binding(4) var<storage, read_write> lse: array<f32>;

var<workgroup> scratch: array<f32, 64>;

fn row_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

fn reduce_max(lid: u32, v: f32) -> f32 {
    scratch[lid] = v;
    for (var s = 32u; s > 0u; s = s >> 1u) {
        workgroupBarrier();
        if (lid < s) { scratch[lid] = max(scratch[lid], scratch[lid + s]); }
    }
    workgroupBarrier();
    let r = scratch[0];
    workgroupBarrier();
    return r;
}

fn reduce_sum(lid: u32, v: f32) -> f32 {
    scratch[lid] = v;
    for (var s = 32u; s > 0u; s = s >> 1u) {
        workgroupBarrier();
        if (lid < s) { scratch[lid] = scratch[lid] + scratch[lid + s]; }
    }
    workgroupBarrier();
    let r = scratch[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(64)
fn softmax_forward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(wid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.cols;
    var m = -3.4e38;
    for (var c = lid; c < p.cols; c = c + 64u) { m = max(m, x[base + c]); }
    m = reduce_max(lid, m);
    var s = 0.0;
    for (var c = lid; c < p.cols; c = c + 64u) { s = s + exp(x[base + c] - m); }
    s = reduce_sum(lid, s);
    let inv = 1.0 / s;
    for (var c = lid; c < p.cols; c = c + 64u) { out[base + c] = exp(x[base + c] - m) * inv; }
}

// x = y (the forward output): dx = y * (dy - sum(dy * y))
@compute @workgroup_size(64)
fn softmax_backward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(wid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.cols;
    var d = 0.0;
    for (var c = lid; c < p.cols; c = c + 64u) { d = d + dy[base + c] * x[base + c]; }
    d = reduce_sum(lid, d);
    for (var c = lid; c < p.cols; c = c + 64u) {
        let v = x[base + c] * (dy[base + c] - d);
        if (p.accumulate == 1u) { out[base + c] = out[base + c] + v; } else { out[base + c] = v; }
    }
}

// In place over `out` (attention scores on the portable path), also writing each row's
// log-sum-exp, which the attention backward needs.
@compute @workgroup_size(64)
fn softmax_lse_forward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                       @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(wid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.cols;
    var m = -3.4e38;
    for (var c = lid; c < p.cols; c = c + 64u) { m = max(m, out[base + c]); }
    m = reduce_max(lid, m);
    var s = 0.0;
    for (var c = lid; c < p.cols; c = c + 64u) { s = s + exp(out[base + c] - m); }
    s = reduce_sum(lid, s);
    let inv = 1.0 / s;
    for (var c = lid; c < p.cols; c = c + 64u) { out[base + c] = exp(out[base + c] - m) * inv; }
    if (lid == 0u) {
        lse[p.lse_base + (row / p.rows_per_head) * p.lse_head_stride + row % p.rows_per_head] = m + log(s);
    }
}
