// Transposed 2-D convolution with kernel == stride (the DPT reassemble upsamplers, k4 s4 and
// k2 s2): every output pixel comes from exactly one input pixel. Channels last: x [B, H, W, Cin],
// weight [Cin, K, K, Cout] (the loader permutes PyTorch's [Cin, Cout, K, K]), bias [Cout],
// y [B, H*K, W*K, Cout]: y[b, K*y+ky, K*x+kx, o] = bias[o] + sum_i x[b, y, x, i] * w[i, ky, kx, o].
// The weight read as a matrix [Cin, K*K*Cout] makes the whole layer one GEMM, x [pixels, Cin] @ w,
// whose rows are the K*K output pixels of each input pixel (the GEMM paths of the launcher).

struct Params {
    batch: u32,
    in_h: u32,
    in_w: u32,
    cin: u32,
    cout: u32,
    k: u32,
    has_bias: u32,
    accumulate: u32,
    chunk: u32,   // backward_weight: input pixels per partial
    total: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read> dy: array<f32>;
@group(0) @binding(6) var<storage, read_write> dx: array<f32>;
@group(0) @binding(7) var<storage, read_write> partials: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

@compute @workgroup_size(64)
fn conv_transpose2d_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let out_w = p.in_w * p.k;
    let out_h = p.in_h * p.k;
    let co = idx % p.cout;
    let pix = idx / p.cout;
    let ox = pix % out_w;
    let oy = (pix / out_w) % out_h;
    let b = pix / (out_w * out_h);
    let iy = oy / p.k;
    let ix = ox / p.k;
    let ky = oy % p.k;
    let kx = ox % p.k;
    var acc = 0.0;
    if (p.has_bias == 1u) { acc = bias[co]; }
    let xa = ((b * p.in_h + iy) * p.in_w + ix) * p.cin;
    let wa = (ky * p.k + kx) * p.cout + co;
    let w_ld = p.k * p.k * p.cout;
    for (var ci = 0u; ci < p.cin; ci = ci + 1u) {
        acc = acc + x[xa + ci] * weight[wa + ci * w_ld];
    }
    y[idx] = acc;
}

@compute @workgroup_size(64)
fn conv_transpose2d_backward_input(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let out_w = p.in_w * p.k;
    let out_h = p.in_h * p.k;
    let ci = idx % p.cin;
    let pix = idx / p.cin;
    let ix = pix % p.in_w;
    let iy = (pix / p.in_w) % p.in_h;
    let b = pix / (p.in_w * p.in_h);
    var acc = 0.0;
    for (var ky = 0u; ky < p.k; ky = ky + 1u) {
        for (var kx = 0u; kx < p.k; kx = kx + 1u) {
            let ya = ((b * out_h + iy * p.k + ky) * out_w + ix * p.k + kx) * p.cout;
            let wa = ((ci * p.k + ky) * p.k + kx) * p.cout;
            for (var co = 0u; co < p.cout; co = co + 1u) {
                acc = acc + dy[ya + co] * weight[wa + co];
            }
        }
    }
    if (p.accumulate == 1u) { dx[idx] = dx[idx] + acc; } else { dx[idx] = acc; }
}

@compute @workgroup_size(64)
fn conv_transpose2d_backward_weight(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let out_w = p.in_w * p.k;
    let out_h = p.in_h * p.k;
    let wn = p.k * p.k * p.cin * p.cout;
    let w = idx % wn;
    let chunk = idx / wn;
    let co = w % p.cout;
    let kx = (w / p.cout) % p.k;
    let ky = (w / (p.cout * p.k)) % p.k;
    let ci = w / (p.cout * p.k * p.k);
    let npix = p.batch * p.in_h * p.in_w;
    let start = chunk * p.chunk;
    let stop = min(start + p.chunk, npix);
    var acc = 0.0;
    for (var pix = start; pix < stop; pix = pix + 1u) {
        let ix = pix % p.in_w;
        let iy = (pix / p.in_w) % p.in_h;
        let b = pix / (p.in_w * p.in_h);
        let ya = ((b * out_h + iy * p.k + ky) * out_w + ix * p.k + kx) * p.cout + co;
        acc = acc + x[pix * p.cin + ci] * dy[ya];
    }
    partials[idx] = acc;
}

// The GEMM paths (src/kernels/conv_transpose2d.rs) compute the [pixels, K*K*Cout] product
// x @ w; these two move a tensor between that layout (row = input pixel, column = (ky, kx, o))
// and the interleaved [B, H*K, W*K, Cout] one.

// Element idx = (pixel, (ky, kx, o)) of the GEMM's [pixels, K*K*Cout] layout -> its index in the
// interleaved [B, H*K, W*K, Cout] tensor.
fn tap_index(idx: u32) -> u32 {
    let co = idx % p.cout;
    let tap = (idx / p.cout) % (p.k * p.k);
    let pix = idx / (p.cout * p.k * p.k);
    let ix = pix % p.in_w;
    let iy = (pix / p.in_w) % p.in_h;
    let b = pix / (p.in_w * p.in_h);
    let ky = tap / p.k;
    let kx = tap % p.k;
    return ((b * p.in_h * p.k + iy * p.k + ky) * p.in_w * p.k + ix * p.k + kx) * p.cout + co;
}

// y[b, K*iy+ky, K*ix+kx, o] = partials[pixel, (ky, kx, o)] + bias[o]  (partials: the GEMM's output)
@compute @workgroup_size(64)
fn conv_transpose2d_scatter(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    var v = partials[idx];
    if (p.has_bias == 1u) { v = v + bias[idx % p.cout]; }
    y[tap_index(idx)] = v;
}

// partials[pixel, (ky, kx, o)] = dy[b, K*iy+ky, K*ix+kx, o]  (the output gradient in the GEMM's layout)
@compute @workgroup_size(64)
fn conv_transpose2d_gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    partials[idx] = dy[tap_index(idx)];
}

// The same, four channels at a time, for Cout a multiple of 4 (the DPT upsamplers): one vec4
// load and store per invocation where the scalar entries make four of each, which on lavapipe
// are per-lane scalar loops (the k4 s4 layer 54 -> 30 ms). p.total counts vec4s here. (A variant
// with no division per element, each workgroup walking an output row, measured the same there
// and would leave a GPU's lanes idle.)
@group(0) @binding(8) var<storage, read> bias4: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> y4: array<vec4<f32>>;
@group(0) @binding(10) var<storage, read_write> partials4: array<vec4<f32>>;
@group(0) @binding(11) var<storage, read> dy4: array<vec4<f32>>;

@compute @workgroup_size(64)
fn conv_transpose2d_scatter_vec4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    var v = partials4[idx];
    if (p.has_bias == 1u) { v = v + bias4[idx % (p.cout / 4u)]; }
    y4[tap_index(4u * idx) / 4u] = v;
}

@compute @workgroup_size(64)
fn conv_transpose2d_gather_vec4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    partials4[idx] = dy4[tap_index(4u * idx) / 4u];
}
