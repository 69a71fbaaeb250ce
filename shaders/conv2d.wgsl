// 2-D convolution, channels last: x [B, H, W, Cin], weight [KH, KW, Cin, Cout] (HWIO; the model
// loader permutes PyTorch's [Cout, Cin, KH, KW]), bias [Cout], y [B, OH, OW, Cout] with
// OH = (H + 2*pad - KH) / stride + 1. Zero padding.
// Backward: dx by gathering over the output positions each input feeds; dweight as per-chunk
// partial sums over output pixels ([chunks, KH*KW*Cin*Cout]), reduced by reduce.wgsl sum_rows.

struct Params {
    batch: u32,
    in_h: u32,
    in_w: u32,
    cin: u32,
    out_h: u32,
    out_w: u32,
    cout: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    has_bias: u32,
    accumulate: u32,
    chunk: u32,   // backward_weight: output pixels per partial
    total: u32,   // invocations that do work
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read> dy: array<f32>;
@group(0) @binding(6) var<storage, read_write> dx: array<f32>;
@group(0) @binding(7) var<storage, read_write> partials: array<f32>;
// conv2d_backward_input_vec4: the weight flipped by conv2d_flip_weight ([KH, KW, Cout, Cin], so
// four input channels are one vec4) and dx as vec4s.
@group(0) @binding(8) var<storage, read> flipped4: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> dx4: array<vec4<f32>>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

// One output element per invocation, output channel fastest.
@compute @workgroup_size(64)
fn conv2d_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let co = idx % p.cout;
    let pix = idx / p.cout;
    let ox = pix % p.out_w;
    let oy = (pix / p.out_w) % p.out_h;
    let b = pix / (p.out_w * p.out_h);
    var acc = 0.0;
    if (p.has_bias == 1u) { acc = bias[co]; }
    for (var ky = 0u; ky < p.kh; ky = ky + 1u) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad);
        if (iy < 0 || iy >= i32(p.in_h)) { continue; }
        for (var kx = 0u; kx < p.kw; kx = kx + 1u) {
            let ix = i32(ox * p.stride + kx) - i32(p.pad);
            if (ix < 0 || ix >= i32(p.in_w)) { continue; }
            let xa = ((b * p.in_h + u32(iy)) * p.in_w + u32(ix)) * p.cin;
            let wa = (ky * p.kw + kx) * p.cin * p.cout + co;
            for (var ci = 0u; ci < p.cin; ci = ci + 1u) {
                acc = acc + x[xa + ci] * weight[wa + ci * p.cout];
            }
        }
    }
    y[idx] = acc;
}

// dx[b, iy, ix, ci] = sum over (ky, kx, co) with iy = oy*stride + ky - pad of dy * w.
// Two entry points, one or four input channels per invocation, on purpose: one kernel testing
// the group's channel count per weight load ran 15 % slower on lavapipe (it runs both arms of a
// branch under a mask), even where every group is whole.

// The output coordinate that tap k of input coordinate i meets (i = o*stride + k - pad), or -1
// where it meets none; `size` is the output's extent.
fn tap_out(i: u32, k: u32, size: u32) -> i32 {
    let t = i32(i + p.pad) - i32(k);
    if (t < 0 || t % i32(p.stride) != 0 || u32(t) / p.stride >= size) { return -1; }
    return t / i32(p.stride);
}

@compute @workgroup_size(64)
fn conv2d_backward_input(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let ci = idx % p.cin;
    let pix = idx / p.cin;
    let ix = pix % p.in_w;
    let iy = (pix / p.in_w) % p.in_h;
    let b = pix / (p.in_w * p.in_h);
    var acc = 0.0;
    for (var ky = 0u; ky < p.kh; ky = ky + 1u) {
        let oy = tap_out(iy, ky, p.out_h);
        if (oy < 0) { continue; }
        for (var kx = 0u; kx < p.kw; kx = kx + 1u) {
            let ox = tap_out(ix, kx, p.out_w);
            if (ox < 0) { continue; }
            let ya = ((b * p.out_h + u32(oy)) * p.out_w + u32(ox)) * p.cout;
            let wa = ((ky * p.kw + kx) * p.cin + ci) * p.cout;
            for (var co = 0u; co < p.cout; co = co + 1u) {
                acc = acc + dy[ya + co] * weight[wa + co];
            }
        }
    }
    if (p.accumulate == 1u) { dx[idx] = dx[idx] + acc; } else { dx[idx] = acc; }
}

// conv2d_backward_input for four input channels per invocation (Cin a multiple of 4): each dy
// value is loaded once for the four, which is what makes it worth it where Cout is small. The
// four channels' weights are one vec4 of the flipped weight, and dx is stored as one vec4.
@compute @workgroup_size(64)
fn conv2d_backward_input_vec4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total / 4u) { return; }
    let c4s = p.cin / 4u;
    let ci4 = idx % c4s;
    let pix = idx / c4s;
    let ix = pix % p.in_w;
    let iy = (pix / p.in_w) % p.in_h;
    let b = pix / (p.in_w * p.in_h);
    var acc = vec4<f32>(0.0);
    for (var ky = 0u; ky < p.kh; ky = ky + 1u) {
        let oy = tap_out(iy, ky, p.out_h);
        if (oy < 0) { continue; }
        for (var kx = 0u; kx < p.kw; kx = kx + 1u) {
            let ox = tap_out(ix, kx, p.out_w);
            if (ox < 0) { continue; }
            let ya = ((b * p.out_h + u32(oy)) * p.out_w + u32(ox)) * p.cout;
            // Tap (ky, kx) of the weight is tap (kh-1-ky, kw-1-kx) of the flipped one.
            let wa = (((p.kh - 1u - ky) * p.kw + (p.kw - 1u - kx)) * p.cout) * c4s + ci4;
            for (var co = 0u; co < p.cout; co = co + 1u) {
                acc = acc + dy[ya + co] * flipped4[wa + co * c4s];
            }
        }
    }
    if (p.accumulate == 1u) { dx4[idx] = dx4[idx] + acc; } else { dx4[idx] = acc; }
}

// conv2d_backward_input_vec4 for a 1x1 convolution at stride 1 without padding (the depth head's
// last one, 32 -> 1 at full resolution): dx[pixel] = W dy[pixel], one pixel per invocation and a
// loop over its vec4s of input channels. The general kernel spends its time on the integer
// divisions that find a pixel's coordinates and taps (a vector division is a scalar loop on
// AVX2): 203 ms for the tiny training step's 32 -> 1 convolution at 224x294, batch 4, on lavapipe.
@compute @workgroup_size(64)
fn conv2d_backward_input_1x1(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let pix = index(gid, nwg);
    if (pix >= p.total / p.cin) { return; }
    let c4s = p.cin / 4u;
    let ya = pix * p.cout;
    for (var ci4 = 0u; ci4 < c4s; ci4 = ci4 + 1u) {
        var acc = vec4<f32>(0.0);
        for (var co = 0u; co < p.cout; co = co + 1u) {
            acc = acc + dy[ya + co] * flipped4[co * c4s + ci4];
        }
        let o = pix * c4s + ci4;
        if (p.accumulate == 1u) { dx4[o] = dx4[o] + acc; } else { dx4[o] = acc; }
    }
}

// partials[chunk, w] = sum over the chunk's output pixels of x[input under w] * dy[pixel, co].
@compute @workgroup_size(64)
fn conv2d_backward_weight(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let wn = p.kh * p.kw * p.cin * p.cout;
    let w = idx % wn;
    let chunk = idx / wn;
    let co = w % p.cout;
    let ci = (w / p.cout) % p.cin;
    let kx = (w / (p.cout * p.cin)) % p.kw;
    let ky = w / (p.cout * p.cin * p.kw);
    let npix = p.batch * p.out_h * p.out_w;
    let start = chunk * p.chunk;
    let stop = min(start + p.chunk, npix);
    var acc = 0.0;
    for (var pix = start; pix < stop; pix = pix + 1u) {
        let ox = pix % p.out_w;
        let oy = (pix / p.out_w) % p.out_h;
        let b = pix / (p.out_w * p.out_h);
        let iy = i32(oy * p.stride + ky) - i32(p.pad);
        let ix = i32(ox * p.stride + kx) - i32(p.pad);
        if (iy < 0 || iy >= i32(p.in_h) || ix < 0 || ix >= i32(p.in_w)) { continue; }
        let xa = ((b * p.in_h + u32(iy)) * p.in_w + u32(ix)) * p.cin + ci;
        acc = acc + x[xa] * dy[pix * p.cout + co];
    }
    partials[idx] = acc;
}

// weight [KH, KW, Cin, Cout] -> flipped [KH, KW, Cout, Cin] (y index = output element):
// the input gradient of a stride-1 convolution is the convolution of dy with this weight.
@compute @workgroup_size(64)
fn conv2d_flip_weight(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let ci = idx % p.cin;
    let co = (idx / p.cin) % p.cout;
    let kx = (idx / (p.cin * p.cout)) % p.kw;
    let ky = idx / (p.cin * p.cout * p.kw);
    y[idx] = weight[(((p.kh - 1u - ky) * p.kw + (p.kw - 1u - kx)) * p.cin + ci) * p.cout + co];
}

// dy [B, in_h, in_w, cin] spread onto a [B, out_h, out_w, cin] grid of zeros, element (y, x) at
// (stride*y, stride*x): a strided convolution's input gradient is then a stride-1 convolution
// of this with the flipped weight, which runs on the GEMM path instead of the direct kernel.
@compute @workgroup_size(64)
fn conv2d_dilate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let c = idx % p.cin;
    let pix = idx / p.cin;
    let ox = pix % p.out_w;
    let oy = (pix / p.out_w) % p.out_h;
    let b = pix / (p.out_w * p.out_h);
    var v = 0.0;
    if (ox % p.stride == 0u && oy % p.stride == 0u) {
        let iy = oy / p.stride;
        let ix = ox / p.stride;
        if (iy < p.in_h && ix < p.in_w) { v = dy[((b * p.in_h + iy) * p.in_w + ix) * p.cin + c]; }
    }
    y[idx] = v;
}
