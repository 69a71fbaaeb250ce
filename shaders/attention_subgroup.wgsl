// Attention forward as two subgroup-broadcast GEMMs per key block, with an online softmax in
// between (the scheme of matmul_subgroup.wgsl applied to Q K^T and to P V).
//
// One workgroup is one subgroup of SG lanes and computes ROWS query rows of one head. Keys come
// in blocks of 4*SG: lane l owns keys kb + 4l .. 4l+3, so S = Q K^T gives each lane a vec4 of
// scores per row. The row max and sum over the block are subgroup reductions. For O += P V, lane
// l owns the vec4 columns d4 = c*SG + l of the head (c < HD4/SG), and subgroupBroadcast from
// each constant lane j (subgroupShuffle from lane j where the lanes are a loop) hands every lane
// the probabilities of keys 4j .. 4j+3.
//
// Inputs are textures staged by matmul_pack.wgsl, zero-padded: tq (D/4 x rows padded to ROWS)
// and tv (D/4 x keys padded to 4*SG) hold texel (h*HD4 + d4, token); tkt (keys/4 x D) holds K
// transposed, texel (key/4, h*HD + d). Scores of padded keys are set to -inf.
//
// Prepended by src/kernels/attention.rs: const SG, ROWS, HD4. The body marked GENERATED is
// written out there, unrolled over rows and column groups (llvmpipe keeps private arrays indexed
// in loops in memory), and over the broadcast lanes or, where KernelPlan::lane_loop says
// (lavapipe), with a loop over them.

//@INCLUDE attention_params

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> lse: array<f32>;
@group(0) @binding(5) var tq: texture_2d<f32>;
@group(0) @binding(6) var tkt: texture_2d<f32>;
@group(0) @binding(7) var tv: texture_2d<f32>;

// Scores of keys at or past the token count do not exist.
fn mask_keys(s: vec4<f32>, key0: u32) -> vec4<f32> {
    let keys = vec4<u32>(key0, key0 + 1u, key0 + 2u, key0 + 3u);
    return select(vec4<f32>(-3.0e38), s, keys < vec4<u32>(p.tokens));
}

fn store_row(row: u32, h: u32, d4: u32, v: vec4<f32>) {
    if (row >= p.tokens) { return; }
    out[(p.b * p.tokens + row) * p.heads * HD4 + h * HD4 + d4] = v;
}

// The kernel with a texture output stores O as the projection GEMM's packed A operand instead
// (texel (h*HD4 + d4, b*tokens + row), the layout matmul_pack.wgsl gives; D a multiple of the
// GEMM's broadcast chunk, so there is no K padding to write): no O buffer, no pack pass.
@group(0) @binding(8) var out_tex: texture_storage_2d<rgba32float, write>;

fn store_row_texel(row: u32, h: u32, d4: u32, v: vec4<f32>) {
    if (row >= p.tokens) { return; }
    textureStore(out_tex, vec2<u32>(h * HD4 + d4, p.b * p.tokens + row), v);
}

fn store_lse(row: u32, h: u32, m: f32, l: f32, lane: u32) {
    if (row >= p.tokens || lane != 0u) { return; }
    lse[(p.b * p.heads + h) * p.tokens + row] = m + log(l);
}

@compute @workgroup_size(SG)
fn attention_subgroup_forward(@builtin(workgroup_id) wid: vec3<u32>,
                              @builtin(subgroup_invocation_id) lane: u32) {
    //@GENERATED
}
