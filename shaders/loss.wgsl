// Masked scale-invariant log loss (SiLog), one loss per sample of a batch. Over a sample's
// valid pixels (gt finite and in [min_depth, max_depth], pred > 0), d = log(pred) - log(gt), n
// valid pixels:
//   variant 0 (the paper's): L = sum(d^2) / (2n) - lambda * sum(d)^2 / (2 n^2)
//   variant 1 (DAv2's):      L = sqrt(sum(d^2) / n - lambda * (sum(d) / n)^2)   (lambda 0.5 there)
// A sample's loss is NaN when any of its predictions is NaN or infinite: that means the network
// has diverged, and masking those pixels would hide it from the trainer's check.
// Stage 1 writes per-workgroup partials (n, sum d, sum d^2, non-finite predictions) for each
// sample; stage 2 reduces them and writes stats as four rows of `samples` values,
// [L_b..., n_b..., sum d_b..., sum d^2_b...]: the losses first, so that a view of the first
// `samples` elements is the per-sample loss. The backward reads stats and dL/dL_b.

struct Params {
    n: u32,           // pixels of the batch (silog_partials, silog_backward) or partials per sample (silog_final)
    variant: u32,
    accumulate: u32,
    samples: u32,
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

// NaN and infinity by their bits: a driver may compile float comparisons assuming neither exists.
fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

// A NaN made at run time (WGSL rejects a constant expression that evaluates to NaN).
fn nan() -> f32 {
    return bitcast<f32>(0x7fc00000u | (p.samples & 0u));
}

fn valid(g: f32, pr: f32) -> bool {
    return is_finite(g) && g >= p.min_depth && g <= p.max_depth && is_finite(pr) && pr > 0.0;
}

fn tree_sum(lid: u32) -> vec4<f32> {
    for (var s = 128u; s > 0u; s = s >> 1u) {
        workgroupBarrier();
        if (lid < s) { scratch[lid] = scratch[lid] + scratch[lid + s]; }
    }
    workgroupBarrier();
    return scratch[0];
}

// Grid (partials per sample, samples).
@compute @workgroup_size(256)
fn silog_partials(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                  @builtin(num_workgroups) nwg: vec3<u32>) {
    var acc = vec4<f32>(0.0);
    let per = p.n / p.samples;
    let base = wid.y * per;
    for (var i = wid.x * 256u + lid; i < per; i = i + nwg.x * 256u) {
        let g = gt[base + i];
        let pr = pred[base + i];
        if (!is_finite(pr)) {
            acc.w = acc.w + 1.0;
        } else if (valid(g, pr)) {
            let d = log(pr) - log(g);
            acc = acc + vec4<f32>(1.0, d, d * d, 0.0);
        }
    }
    scratch[lid] = acc;
    let total = tree_sum(lid);
    if (lid == 0u) { partials[wid.y * nwg.x + wid.x] = total; }
}

fn loss_of(n: f32, sd: f32, sd2: f32) -> f32 {
    if (n < 0.5) { return 0.0; }
    if (p.variant == 0u) {
        return sd2 / (2.0 * n) - p.lambda * sd * sd / (2.0 * n * n);
    }
    return sqrt(max(sd2 / n - p.lambda * (sd / n) * (sd / n), 0.0));
}

// Grid (samples): one workgroup reduces one sample's partials.
@compute @workgroup_size(256)
fn silog_final(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    var acc = vec4<f32>(0.0);
    let b = wid.x;
    for (var i = lid; i < p.n; i = i + 256u) { acc = acc + partials_in[b * p.n + i]; }
    scratch[lid] = acc;
    let t = tree_sum(lid);
    if (lid == 0u) {
        let s = p.samples;
        stats[b] = select(loss_of(t.x, t.y, t.z), nan(), t.w > 0.5);
        stats[s + b] = t.x;
        stats[2u * s + b] = t.y;
        stats[3u * s + b] = t.z;
    }
}

// dpred_i = dL/dL_b * dL_b/dd_i / pred_i on valid pixels of sample b, 0 elsewhere.
@compute @workgroup_size(256)
fn silog_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if (i >= p.n) { return; }
    let s = p.samples;
    let b = i / (p.n / s);
    let l = stats_in[b];
    let n = stats_in[s + b];
    let sd = stats_in[2u * s + b];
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
        g = dloss[b] * dd / pr;
    }
    if (p.accumulate == 1u) { dpred[i] = dpred[i] + g; } else { dpred[i] = g; }
}

// The paper's total loss, the mean over the batch of each sample's
//   L_b = alpha ls_b + beta ld_b + gamma r_b^2    (the sample's dense map has valid pixels)
//   L_b = alpha ls_b                              (it has none: sparse only, an empty placeholder)
// with r_b = (ls_b - ld_b) / (ls_b + ld_b + 1e-6) and w = (alpha, beta, gamma). r_b^2 is the
// paper's L_con = MSE(L_gt / s, L_dense / s). With p.variant == 1 (homoscedastic uncertainty,
// Kendall, Gal and Cipolla 2018) w holds s = log sigma^2 per term and each term present is
// exp(-s_i) L_i + s_i instead. ld_stats is the dense SiLog's stats [4, samples]
// (row 0 the losses, row 1 the valid pixels). p.samples is the batch size; p.n == 0 means the
// batch has no dense depth at all (ld_stats is a stand-in). With p.accumulate == 1, r_b is
// computed from SiLog terms of its own, con_s_stats and con_d_stats (stats as ld_stats: the
// range-capped losses), and the term is there only where both have valid pixels.
// The backward writes grads = [dL/dls_b..., dL/dld_b..., dL/dcon_s_b..., dL/dcon_d_b...,
// dL/dw0, dL/dw1, dL/dw2] x dL (the launcher routes them; uncapped, the r term's parts go to
// the con slots, which the graph adds to ls and ld).
@group(0) @binding(9) var<storage, read> ls_in: array<f32>;
@group(0) @binding(10) var<storage, read> ld_stats: array<f32>;
@group(0) @binding(11) var<storage, read> w_in: array<f32>;
@group(0) @binding(12) var<storage, read_write> total: array<f32>;
@group(0) @binding(13) var<storage, read_write> grads: array<f32>;
@group(0) @binding(14) var<storage, read_write> weights: array<f32>;
@group(0) @binding(15) var<storage, read> con_s_stats: array<f32>;
@group(0) @binding(16) var<storage, read> con_d_stats: array<f32>;

const CON_EPS: f32 = 1e-6;

fn has_dense(b: u32) -> bool {
    return p.n == 1u && ld_stats[p.samples + b] > 0.5;
}

// The sparse and dense losses L_con compares for sample b, and whether it has the term.
fn con_pair(b: u32) -> vec3<f32> {
    if (p.accumulate == 1u) {
        let s = p.samples;
        let present = has_dense(b) && con_s_stats[s + b] > 0.5 && con_d_stats[s + b] > 0.5;
        return vec3<f32>(con_s_stats[b], con_d_stats[b], select(0.0, 1.0, present));
    }
    let present = has_dense(b);
    return vec3<f32>(ls_in[b], select(0.0, ld_stats[b], present), select(0.0, 1.0, present));
}

// The factor of term i: w_i, or exp(-s_i) under the uncertainty rule.
fn term_weight(i: u32) -> f32 {
    if (p.variant == 1u) { return exp(-w_in[i]); }
    return w_in[i];
}

// What term i adds besides its weighted loss: s_i under the uncertainty rule, else nothing.
fn term_offset(i: u32) -> f32 {
    return select(0.0, w_in[i], p.variant == 1u);
}

// d(term i)/dw_i for a term whose loss is l: l, or 1 - exp(-s_i) l under the uncertainty rule.
fn term_weight_grad(i: u32, l: f32) -> f32 {
    if (p.variant == 1u) { return 1.0 - exp(-w_in[i]) * l; }
    return l;
}

@compute @workgroup_size(1)
fn loss_combine_forward() {
    var l = 0.0;
    let w = vec3<f32>(term_weight(0u), term_weight(1u), term_weight(2u));
    let o = vec3<f32>(term_offset(0u), term_offset(1u), term_offset(2u));
    for (var b = 0u; b < p.samples; b = b + 1u) {
        l = l + w.x * ls_in[b] + o.x;
        if (has_dense(b)) {
            l = l + w.y * ld_stats[b] + o.y;
        }
        let c = con_pair(b);
        if (c.z > 0.5) {
            let r = (c.x - c.y) / (c.x + c.y + CON_EPS);
            l = l + w.z * r * r + o.z;
        }
    }
    total[0] = l / f32(p.samples);
}

@compute @workgroup_size(1)
fn loss_combine_backward() {
    let s = p.samples;
    let g = dloss[0] / f32(s);
    let w = vec3<f32>(term_weight(0u), term_weight(1u), term_weight(2u));
    var dw = vec3<f32>(0.0);
    for (var b = 0u; b < s; b = b + 1u) {
        grads[b] = g * w.x;
        dw.x = dw.x + g * term_weight_grad(0u, ls_in[b]);
        grads[s + b] = 0.0;
        if (has_dense(b)) {
            grads[s + b] = g * w.y;
            dw.y = dw.y + g * term_weight_grad(1u, ld_stats[b]);
        }
        grads[2u * s + b] = 0.0;
        grads[3u * s + b] = 0.0;
        let c = con_pair(b);
        if (c.z > 0.5) {
            let sum = c.x + c.y + CON_EPS;
            let r = (c.x - c.y) / sum;
            grads[2u * s + b] = g * w.z * 2.0 * r * (2.0 * c.y + CON_EPS) / (sum * sum);
            grads[3u * s + b] = -g * w.z * 2.0 * r * (2.0 * c.x + CON_EPS) / (sum * sum);
            dw.z = dw.z + g * term_weight_grad(2u, r * r);
        }
    }
    grads[4u * s] = dw.x;
    grads[4u * s + 1u] = dw.y;
    grads[4u * s + 2u] = dw.z;
}

// After each optimiser step: alpha, beta in [0, 2], gamma in [0, 1] (the paper's ranges).
@compute @workgroup_size(1)
fn loss_weights_clamp() {
    weights[0] = clamp(weights[0], 0.0, 2.0);
    weights[1] = clamp(weights[1], 0.0, 2.0);
    weights[2] = clamp(weights[2], 0.0, 1.0);
}
