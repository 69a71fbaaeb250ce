// Attention backward on the subgroup-broadcast scheme of attention_subgroup.wgsl, in two kernels
// that each recompute the probabilities from the forward's log-sum-exp (FlashAttention-2's split:
// WGSL has no float atomics, so dQ and dK, dV come from separate passes rather than one that
// scatters):
//
// - attention_subgroup_backward_query: ROWS query rows of one head per workgroup. It forms
//   D_i = dO_i . O_i, and per key block S = Q K^T, dP = dO V^T, dS = P * (dP - D) and
//   dQ += dS K. It writes D for the key kernel.
// - attention_subgroup_backward_key: ROWS key rows of one head per workgroup. Per query block
//   S^T = K Q^T, dP^T = V dO^T, P^T, dS^T, and dV += P^T dO, dK += dS^T Q.
//
// One workgroup is one subgroup of SG lanes. The streamed side comes in blocks of 4*SG: lane l
// owns tokens 4l .. 4l+3 of a block, so the two products against the lanes' own rows give each
// lane a vec4 of scores per row (the operand of the broadcast is the row held across the lanes,
// lane l holding vec4 columns d4 = c*SG + l of the head). The products into the rows' gradients
// broadcast each lane's vec4 of scores in turn, as attention_subgroup.wgsl does for P V.
//
// The held rows (q and dO, or k and v) are read once from the buffers; the streamed ones from
// textures staged by matmul_pack.wgsl, zero-padded to whole blocks: t_rows (D/4 x tokens padded,
// texel (h*HD4 + d4, token)) and t_cols (tokens/4 x D, texel (token/4, h*HD + d), the rows
// transposed). Probabilities of padded tokens are set to 0.
//
// Prepended by src/kernels/attention.rs: const SG, ROWS, HD4. The bodies marked GENERATED are
// written out there, unrolled over rows, lanes and column groups.

//@INCLUDE attention_params

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> o_in: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> dout: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> lse_in: array<f32>;
@group(0) @binding(7) var<storage, read_write> delta: array<f32>;
@group(0) @binding(8) var<storage, read_write> dqkv: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read> delta_in: array<f32>;
// The query kernel streams K^T, V^T and K; the key kernel Q^T, dO^T, Q and dO.
@group(0) @binding(10) var t_cols_a: texture_2d<f32>;
@group(0) @binding(11) var t_cols_b: texture_2d<f32>;
@group(0) @binding(12) var t_rows_a: texture_2d<f32>;
@group(0) @binding(13) var t_rows_b: texture_2d<f32>;

// A held row past the token count reads the last row: its result is never stored, and rows do
// not mix in either kernel. (Streamed statistics past it are clamped the same way, then dead.)
fn held_row(row: u32) -> u32 {
    return min(row, p.tokens - 1u);
}

// Index of token t's row statistic (lse or D) for head h.
fn stat_at(h: u32, t: u32) -> u32 {
    return (p.b * p.heads + h) * p.tokens + t;
}

// The probabilities of streamed tokens t0 .. t0+3, zero for those past the token count (their
// scores are 0 against the zero padding, and exp(0 - lse) need not be finite).
fn live(e: vec4<f32>, t0: u32) -> vec4<f32> {
    let t = vec4<u32>(t0, t0 + 1u, t0 + 2u, t0 + 3u);
    return select(vec4<f32>(0.0), e, t < vec4<u32>(p.tokens));
}

// The forward's lse and the query kernel's D of streamed tokens t0 .. t0+3 (clamped to the last
// token: those past it are dead).
fn lse4(h: u32, t0: u32) -> vec4<f32> {
    return vec4<f32>(lse_in[stat_at(h, held_row(t0))], lse_in[stat_at(h, held_row(t0 + 1u))],
                     lse_in[stat_at(h, held_row(t0 + 2u))], lse_in[stat_at(h, held_row(t0 + 3u))]);
}

fn delta4(h: u32, t0: u32) -> vec4<f32> {
    return vec4<f32>(delta_in[stat_at(h, held_row(t0))], delta_in[stat_at(h, held_row(t0 + 1u))],
                     delta_in[stat_at(h, held_row(t0 + 2u))], delta_in[stat_at(h, held_row(t0 + 3u))]);
}

fn store_grad(row: u32, at: u32, v: vec4<f32>) {
    if (row >= p.tokens) { return; }
    if (p.accumulate == 1u) {
        dqkv[at] = dqkv[at] + v;
    } else {
        dqkv[at] = v;
    }
}

fn store_delta(row: u32, h: u32, d: f32, lane: u32) {
    if (row >= p.tokens || lane != 0u) { return; }
    delta[stat_at(h, row)] = d;
}

@compute @workgroup_size(SG)
fn attention_subgroup_backward_query(@builtin(workgroup_id) wid: vec3<u32>,
                                     @builtin(subgroup_invocation_id) lane: u32) {
    //@GENERATED attention_subgroup_backward_query
}

@compute @workgroup_size(SG)
fn attention_subgroup_backward_key(@builtin(workgroup_id) wid: vec3<u32>,
                                   @builtin(subgroup_invocation_id) lane: u32) {
    //@GENERATED attention_subgroup_backward_key
}
