// LayerNorm over the last dimension, one 64-wide workgroup per row. The forward saves each
// row's mean and 1/std for the backward; the backward writes dx and dy * xhat (whose column sums
// are dweight; dy's column sums are dbias).

struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
    accumulate: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read_write> mean: array<f32>;
@group(0) @binding(6) var<storage, read_write> rstd: array<f32>;
// backward only
@group(0) @binding(7) var<storage, read> dy: array<f32>;
@group(0) @binding(8) var<storage, read> mean_in: array<f32>;
@group(0) @binding(9) var<storage, read> rstd_in: array<f32>;
@group(0) @binding(10) var<storage, read_write> dx: array<f32>;
@group(0) @binding(11) var<storage, read_write> dy_xhat: array<f32>;

var<workgroup> scratch: array<f32, 64>;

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
fn layernorm_forward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                     @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) { return; }
    let base = row * p.cols;
    var s = 0.0;
    for (var c = lid; c < p.cols; c = c + 64u) { s = s + x[base + c]; }
    let mu = reduce_sum(lid, s) / f32(p.cols);
    // Two passes (mean, then squared deviations): no cancellation for rows with a large mean.
    var v = 0.0;
    for (var c = lid; c < p.cols; c = c + 64u) { let d = x[base + c] - mu; v = v + d * d; }
    let r = inverseSqrt(reduce_sum(lid, v) / f32(p.cols) + p.eps);
    for (var c = lid; c < p.cols; c = c + 64u) {
        y[base + c] = (x[base + c] - mu) * r * weight[c] + bias[c];
    }
    if (lid == 0u) {
        mean[row] = mu;
        rstd[row] = r;
    }
}

// dx = rstd * (g - mean(g) - xhat * mean(g * xhat)) with g = dy * weight.
@compute @workgroup_size(64)
fn layernorm_backward(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                      @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) { return; }
    let base = row * p.cols;
    let mu = mean_in[row];
    let r = rstd_in[row];
    var sg = 0.0;
    var sgx = 0.0;
    for (var c = lid; c < p.cols; c = c + 64u) {
        let xh = (x[base + c] - mu) * r;
        let g = dy[base + c] * weight[c];
        sg = sg + g;
        sgx = sgx + g * xh;
    }
    let mg = reduce_sum(lid, sg) / f32(p.cols);
    let mgx = reduce_sum(lid, sgx) / f32(p.cols);
    for (var c = lid; c < p.cols; c = c + 64u) {
        let xh = (x[base + c] - mu) * r;
        let g = dy[base + c] * weight[c];
        let v = r * (g - mg - xh * mgx);
        if (p.accumulate == 1u) { dx[base + c] = dx[base + c] + v; } else { dx[base + c] = v; }
        dy_xhat[base + c] = dy[base + c] * xh;
    }
}
