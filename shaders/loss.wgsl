// Masked scale-invariant log loss (SiLog) over valid pixels (min_depth <= gt <= max_depth,
// finite, pred > 0), d = log(pred) - log(gt), n valid pixels:
//   variant 0 (the paper's): L = sum(d^2) / (2n) - lambda * sum(d)^2 / (2 n^2)
//   variant 1 (DAv2's):      L = sqrt(sum(d^2) / n - lambda * (sum(d) / n)^2)   (lambda 0.5 there)
// Stage 1 writes per-workgroup partials (n, sum d, sum d^2); stage 2 reduces them and writes
// stats = [L, n, sum d, sum d^2] (the loss first, so that a one-element view of stats is the loss). The backward reads stats and the upstream gradient dL.

struct Params {
    n: u32,           // pixels (silog_partials, silog_backward) or partials (silog_final)
    variant: u32,
    accumulate: u32,
    _pad: u32,
    min_depth: f32,
    max_depth: f32,
    lambda: f32,
    _pad1: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pred: array<f32>;
@group(0) @binding(2) var<storage, read> gt: array<f32>;
@group(0) @binding(3) var<storage, read_write> partials: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> partials_in: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> stats: array<f32>;
@group(0) @binding(6) var<storage, read> stats_in: array<f32>;
@group(0) @binding(7) var<storage, read> dloss: array<f32>;
@group(0) @binding(8) var<storage, read_write> dpred: array<f32>;

var<workgroup> scratch: array<vec4<f32>, 256>;

fn valid(g: f32, pr: f32) -> bool {
    // g == g rejects NaN; the bounds reject infinities.
    return g == g && g >= p.min_depth && g <= p.max_depth && pr > 0.0 && pr < 3.0e38;
}

fn tree_sum(lid: u32) -> vec4<f32> {
    for (var s = 128u; s > 0u; s = s >> 1u) {
        workgroupBarrier();
        if (lid < s) { scratch[lid] = scratch[lid] + scratch[lid + s]; }
    }
    workgroupBarrier();
    return scratch[0];
}

@compute @workgroup_size(256)
fn silog_partials(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                  @builtin(num_workgroups) nwg: vec3<u32>) {
    var acc = vec4<f32>(0.0);
    let stride = nwg.x * 256u;
    for (var i = wid.x * 256u + lid; i < p.n; i = i + stride) {
        let g = gt[i];
        let pr = pred[i];
        if (valid(g, pr)) {
            let d = log(pr) - log(g);
            acc = acc + vec4<f32>(1.0, d, d * d, 0.0);
        }
    }
    scratch[lid] = acc;
    let total = tree_sum(lid);
    if (lid == 0u) { partials[wid.x] = total; }
}

fn loss_of(n: f32, sd: f32, sd2: f32) -> f32 {
    if (n < 0.5) { return 0.0; }
    if (p.variant == 0u) {
        return sd2 / (2.0 * n) - p.lambda * sd * sd / (2.0 * n * n);
    }
    return sqrt(max(sd2 / n - p.lambda * (sd / n) * (sd / n), 0.0));
}

@compute @workgroup_size(256)
fn silog_final(@builtin(local_invocation_index) lid: u32) {
    var acc = vec4<f32>(0.0);
    for (var i = lid; i < p.n; i = i + 256u) { acc = acc + partials_in[i]; }
    scratch[lid] = acc;
    let t = tree_sum(lid);
    if (lid == 0u) {
        stats[0] = loss_of(t.x, t.y, t.z);
        stats[1] = t.x;
        stats[2] = t.y;
        stats[3] = t.z;
    }
}

// dpred_i = dL * dL/dd_i / pred_i on valid pixels, 0 elsewhere.
@compute @workgroup_size(256)
fn silog_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if (i >= p.n) { return; }
    let l = stats_in[0];
    let n = stats_in[1];
    let sd = stats_in[2];
    var g = 0.0;
    let gv = gt[i];
    let pr = pred[i];
    if (n > 0.5 && valid(gv, pr)) {
        let d = log(pr) - log(gv);
        var dd: f32;
        if (p.variant == 0u) {
            dd = d / n - p.lambda * sd / (n * n);
        } else {
            dd = select(0.0, (d / n - p.lambda * sd / (n * n)) / l, l > 0.0);
        }
        g = dloss[0] * dd / pr;
    }
    if (p.accumulate == 1u) { dpred[i] = dpred[i] + g; } else { dpred[i] = g; }
}

// The paper's total loss over two SiLog losses (one-element tensors) with learnable weights
// w = (alpha, beta, gamma): with s = ls + ld + 1e-6 and r = (ls - ld) / s,
//   L = alpha ls + beta ld + gamma r^2      (p.n == 1: the sample has dense depth)
//   L = alpha ls                            (p.n == 0: sparse only)
// r^2 is the paper's L_con = MSE(L_gt / s, L_dense / s). The backward writes
// grads = [dL/dls, dL/dld, dL/dalpha, dL/dbeta, dL/dgamma] x dL (the launcher routes them).
@group(0) @binding(9) var<storage, read> ls_in: array<f32>;
@group(0) @binding(10) var<storage, read> ld_in: array<f32>;
@group(0) @binding(11) var<storage, read> w_in: array<f32>;
@group(0) @binding(12) var<storage, read_write> total: array<f32>;
@group(0) @binding(13) var<storage, read_write> grads: array<f32>;
@group(0) @binding(14) var<storage, read_write> weights: array<f32>;

const CON_EPS: f32 = 1e-6;

@compute @workgroup_size(1)
fn loss_combine_forward() {
    let ls = ls_in[0];
    var l = w_in[0] * ls;
    if (p.n == 1u) {
        let ld = ld_in[0];
        let r = (ls - ld) / (ls + ld + CON_EPS);
        l = l + w_in[1] * ld + w_in[2] * r * r;
    }
    total[0] = l;
}

@compute @workgroup_size(1)
fn loss_combine_backward() {
    let g = dloss[0];
    let ls = ls_in[0];
    if (p.n == 0u) {
        grads[0] = g * w_in[0];
        grads[1] = 0.0;
        grads[2] = g * ls;
        grads[3] = 0.0;
        grads[4] = 0.0;
        return;
    }
    let ld = ld_in[0];
    let s = ls + ld + CON_EPS;
    let r = (ls - ld) / s;
    grads[0] = g * (w_in[0] + w_in[2] * 2.0 * r * (2.0 * ld + CON_EPS) / (s * s));
    grads[1] = g * (w_in[1] - w_in[2] * 2.0 * r * (2.0 * ls + CON_EPS) / (s * s));
    grads[2] = g * ls;
    grads[3] = g * ld;
    grads[4] = g * r * r;
}

// After each optimiser step: alpha, beta in [0, 2], gamma in [0, 1] (the paper's ranges).
@compute @workgroup_size(1)
fn loss_weights_clamp() {
    weights[0] = clamp(weights[0], 0.0, 2.0);
    weights[1] = clamp(weights[1], 0.0, 2.0);
    weights[2] = clamp(weights[2], 0.0, 1.0);
}
