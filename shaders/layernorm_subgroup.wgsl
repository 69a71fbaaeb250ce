// LayerNorm forward with one subgroup per row and vec4 loads: no workgroup barriers and a
// quarter of the loads of layernorm.wgsl (on lavapipe a 64-wide workgroup's barrier-tree
// reductions and scalar storage loads made LayerNorm a tenth of a ViT-S block). Same bindings
// and outputs as layernorm_forward (y, and mean and 1/std for the backward). Needs cols % 4 == 0.
// Prepended by src/kernels/layernorm.rs: const SG.

struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
    accumulate: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> weight: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> mean: array<f32>;
@group(0) @binding(6) var<storage, read_write> rstd: array<f32>;

@compute @workgroup_size(SG)
fn layernorm_subgroup_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                              @builtin(subgroup_invocation_id) lane: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) { return; }
    let c4 = p.cols / 4u;
    let base = row * c4;
    var s = vec4<f32>(0.0);
    for (var c = lane; c < c4; c = c + SG) { s = s + x[base + c]; }
    let mu = subgroupAdd(s.x + s.y + s.z + s.w) / f32(p.cols);
    // Two passes (mean, then squared deviations): no cancellation for rows with a large mean.
    var v = vec4<f32>(0.0);
    for (var c = lane; c < c4; c = c + SG) { let d = x[base + c] - mu; v = v + d * d; }
    let r = inverseSqrt(subgroupAdd(v.x + v.y + v.z + v.w) / f32(p.cols) + p.eps);
    for (var c = lane; c < c4; c = c + SG) {
        y[base + c] = (x[base + c] - mu) * r * weight[c] + bias[c];
    }
    if (lane == 0u) {
        mean[row] = mu;
        rstd[row] = r;
    }
}
