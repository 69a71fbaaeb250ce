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

// The row's mean and 1/std, in every lane.
fn row_stats(base: u32, c4: u32, lane: u32) -> vec2<f32> {
    var s = vec4<f32>(0.0);
    for (var c = lane; c < c4; c = c + SG) { s = s + x[base + c]; }
    let mu = subgroupAdd(s.x + s.y + s.z + s.w) / f32(p.cols);
    // Two passes (mean, then squared deviations): no cancellation for rows with a large mean.
    var v = vec4<f32>(0.0);
    for (var c = lane; c < c4; c = c + SG) { let d = x[base + c] - mu; v = v + d * d; }
    return vec2<f32>(mu, inverseSqrt(subgroupAdd(v.x + v.y + v.z + v.w) / f32(p.cols) + p.eps));
}

// Vec4s of a row each lane keeps in private memory (rows up to 4 * SG * CACHED columns: vitl's
// 1024 at 8 lanes, vits' 384 at 4); wider rows read x again in each pass. 64 compiled for 1.2 s
// and 25 MB more at 8 lanes, for no faster a kernel.
const CACHED: u32 = 32u;

// row_stats, with the lane's vec4s of the row (c = lane + SG j) left in `xs`: the variance and
// the normalisation then read them from private memory instead of x. On llvmpipe a storage
// load whose address differs between lanes is a per-lane scalar loop, and each row was read
// three times. j counts the same in every lane, so xs is indexed uniformly; the sums are those
// of row_stats, in the same order.
fn cached_row_stats(base: u32, c4: u32, lane: u32, xs: ptr<function, array<vec4<f32>, CACHED>>) -> vec2<f32> {
    let n = (c4 + SG - 1u) / SG;
    var s = vec4<f32>(0.0);
    for (var j = 0u; j < n; j = j + 1u) {
        let c = lane + j * SG;
        var v = vec4<f32>(0.0);
        if (c < c4) { v = x[base + c]; }
        (*xs)[j] = v;
        s = s + v;
    }
    let mu = subgroupAdd(s.x + s.y + s.z + s.w) / f32(p.cols);
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < n; j = j + 1u) {
        if (lane + j * SG < c4) { let d = (*xs)[j] - mu; v = v + d * d; }
    }
    return vec2<f32>(mu, inverseSqrt(subgroupAdd(v.x + v.y + v.z + v.w) / f32(p.cols) + p.eps));
}

@compute @workgroup_size(SG)
fn layernorm_subgroup_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                              @builtin(subgroup_invocation_id) lane: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) { return; }
    let c4 = p.cols / 4u;
    let base = row * c4;
    if (c4 <= SG * CACHED) {
        var xs: array<vec4<f32>, CACHED>;
        let st = cached_row_stats(base, c4, lane, &xs);
        for (var j = 0u; j * SG + lane < c4; j = j + 1u) {
            let c = lane + j * SG;
            y[base + c] = (xs[j] - st.x) * st.y * weight[c] + bias[c];
        }
        if (lane == 0u) {
            mean[row] = st.x;
            rstd[row] = st.y;
        }
        return;
    }
    let st = row_stats(base, c4, lane);
    for (var c = lane; c < c4; c = c + SG) {
        y[base + c] = (x[base + c] - st.x) * st.y * weight[c] + bias[c];
    }
    if (lane == 0u) {
        mean[row] = st.x;
        rstd[row] = st.y;
    }
}

// The same LayerNorm stored as a GEMM's packed A operand (matmul_pack.wgsl's layout): texel
// (c, row) = y[row, 4c .. 4c+3], and zero from cols/4 to the texture's width (the GEMM's K
// padding). The qkv and fc1 GEMMs read it with no y buffer and no pack pass in between
// (inference: no mean or 1/std either).
@group(0) @binding(8) var packed: texture_storage_2d<rgba32float, write>;

@compute @workgroup_size(SG)
fn layernorm_subgroup_forward_packed(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                                     @builtin(subgroup_invocation_id) lane: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) { return; }
    let c4 = p.cols / 4u;
    let base = row * c4;
    if (c4 <= SG * CACHED) {
        var xs: array<vec4<f32>, CACHED>;
        let st = cached_row_stats(base, c4, lane, &xs);
        for (var j = 0u; j * SG + lane < c4; j = j + 1u) {
            let c = lane + j * SG;
            textureStore(packed, vec2<u32>(c, row), (xs[j] - st.x) * st.y * weight[c] + bias[c]);
        }
    } else {
        let st = row_stats(base, c4, lane);
        for (var c = lane; c < c4; c = c + SG) {
            textureStore(packed, vec2<u32>(c, row), (x[base + c] - st.x) * st.y * weight[c] + bias[c]);
        }
    }
    for (var c = c4 + lane; c < textureDimensions(packed).x; c = c + SG) {
        textureStore(packed, vec2<u32>(c, row), vec4<f32>(0.0));
    }
}
