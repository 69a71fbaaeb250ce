// Fused multi-head scaled dot-product attention straight from the fused qkv projection.
// qkv: [B, N, 3*D] with D = H * HD, q in columns [0, D), k in [D, 2D), v in [2D, 3D), head h
// in columns h*HD .. h*HD+HD-1 of each. out: [B, N, D] with the same head layout.
//
// The forward streams over the keys with an online softmax (running max and sum), so no N x N
// score matrix ever exists in memory: it keeps one row's log-sum-exp, [B, H, N], for the
// backward. The backward recomputes the probabilities from it: one kernel per query row (dq and
// D_i = dO_i . O_i), one per key row (dk, dv).
//
// The rows every invocation streams over (k and v in the forward and the query kernel, q and dO
// in the key kernel) are read from rgba32float textures that matmul_pack.wgsl fills per batch
// entry (texel (h*HD4 + d, token)): on llvmpipe a texture load is vectorised, a storage-buffer
// load in a loop is a per-lane scalar loop. One launch per batch entry (p.b).
//
// Prepended by src/kernels/attention.rs: const HD4 (head dim / 4).

//@INCLUDE attention_params

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> lse: array<f32>;
// backward
@group(0) @binding(4) var<storage, read> o_in: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> dout: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> lse_in: array<f32>;
@group(0) @binding(7) var<storage, read_write> delta: array<f32>;
@group(0) @binding(8) var<storage, read_write> dqkv: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read> delta_in: array<f32>;
@group(0) @binding(10) var rows_a: texture_2d<f32>;  // k (forward, query kernel) or q (key kernel)
@group(0) @binding(11) var rows_b: texture_2d<f32>;  // v (forward, query kernel) or dO (key kernel)

fn row_a(h: u32, t: u32, d: u32) -> vec4<f32> {
    return textureLoad(rows_a, vec2<u32>(h * HD4 + d, t), 0);
}

fn row_b(h: u32, t: u32, d: u32) -> vec4<f32> {
    return textureLoad(rows_b, vec2<u32>(h * HD4 + d, t), 0);
}

@compute @workgroup_size(64)
fn attention_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let i = gid.x;
    let h = wid.y;
    let b = p.b;
    let bh = b * p.heads + h;
    if (i >= p.tokens) { return; }
    var q: array<vec4<f32>, HD4>;
    var o: array<vec4<f32>, HD4>;
    let qa = qkv_at(b, i, 0u, h);
    for (var d = 0u; d < HD4; d = d + 1u) {
        q[d] = qkv[qa + d] * p.scale;
        o[d] = vec4<f32>(0.0);
    }
    var m = -3.0e38;
    var l = 0.0;
    for (var j = 0u; j < p.tokens; j = j + 1u) {
        var s = 0.0;
        for (var d = 0u; d < HD4; d = d + 1u) {
            s = s + dot(q[d], row_a(h, j, d));
        }
        let m_new = max(m, s);
        let corr = exp(m - m_new);
        let pj = exp(s - m_new);
        l = l * corr + pj;
        for (var d = 0u; d < HD4; d = d + 1u) {
            o[d] = o[d] * corr + pj * row_b(h, j, d);
        }
        m = m_new;
    }
    let inv = 1.0 / l;
    let oa = out_at(b, i, h);
    for (var d = 0u; d < HD4; d = d + 1u) {
        out[oa + d] = o[d] * inv;
    }
    lse[bh * p.tokens + i] = m + log(l);
}

fn store_grad(at: u32, v: vec4<f32>) {
    if (p.accumulate == 1u) {
        dqkv[at] = dqkv[at] + v;
    } else {
        dqkv[at] = v;
    }
}

// Per query row i: D_i = dO_i . O_i, dq_i = scale * sum_j P_ij (dO_i . v_j - D_i) k_j.
@compute @workgroup_size(64)
fn attention_backward_query(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let i = gid.x;
    let h = wid.y;
    let b = p.b;
    let bh = b * p.heads + h;
    if (i >= p.tokens) { return; }
    var q: array<vec4<f32>, HD4>;
    var g: array<vec4<f32>, HD4>;
    var dq: array<vec4<f32>, HD4>;
    let qa = qkv_at(b, i, 0u, h);
    let oa = out_at(b, i, h);
    var di = 0.0;
    for (var d = 0u; d < HD4; d = d + 1u) {
        q[d] = qkv[qa + d] * p.scale;
        g[d] = dout[oa + d];
        di = di + dot(g[d], o_in[oa + d]);
        dq[d] = vec4<f32>(0.0);
    }
    let lse_i = lse_in[bh * p.tokens + i];
    for (var j = 0u; j < p.tokens; j = j + 1u) {
        var s = 0.0;
        var dp = 0.0;
        for (var d = 0u; d < HD4; d = d + 1u) {
            s = s + dot(q[d], row_a(h, j, d));
            dp = dp + dot(g[d], row_b(h, j, d));
        }
        let ds = exp(s - lse_i) * (dp - di);
        for (var d = 0u; d < HD4; d = d + 1u) {
            dq[d] = dq[d] + ds * row_a(h, j, d);
        }
    }
    for (var d = 0u; d < HD4; d = d + 1u) {
        store_grad(qa + d, dq[d] * p.scale);
    }
    delta[bh * p.tokens + i] = di;
}

// Per key row j: dv_j = sum_i P_ij dO_i, dk_j = scale * sum_i P_ij (dO_i . v_j - D_i) q_i.
@compute @workgroup_size(64)
fn attention_backward_key(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let j = gid.x;
    let h = wid.y;
    let b = p.b;
    let bh = b * p.heads + h;
    if (j >= p.tokens) { return; }
    var k: array<vec4<f32>, HD4>;
    var v: array<vec4<f32>, HD4>;
    var dk: array<vec4<f32>, HD4>;
    var dv: array<vec4<f32>, HD4>;
    let ka = qkv_at(b, j, 1u, h);
    let va = ka + p.heads * HD4;
    for (var d = 0u; d < HD4; d = d + 1u) {
        k[d] = qkv[ka + d] * p.scale;
        v[d] = qkv[va + d];
        dk[d] = vec4<f32>(0.0);
        dv[d] = vec4<f32>(0.0);
    }
    for (var i = 0u; i < p.tokens; i = i + 1u) {
        var s = 0.0;
        var dp = 0.0;
        for (var d = 0u; d < HD4; d = d + 1u) {
            s = s + dot(k[d], row_a(h, i, d));
            dp = dp + dot(v[d], row_b(h, i, d));
        }
        let pij = exp(s - lse_in[bh * p.tokens + i]);
        let ds = pij * (dp - delta_in[bh * p.tokens + i]);
        for (var d = 0u; d < HD4; d = d + 1u) {
            dv[d] = dv[d] + pij * row_b(h, i, d);
            dk[d] = dk[d] + ds * row_a(h, i, d);
        }
    }
    for (var d = 0u; d < HD4; d = d + 1u) {
        store_grad(ka + d, dk[d] * p.scale);
        store_grad(va + d, dv[d]);
    }
}
