// Resizing, channels last: x [B, H, W, C] -> y [B, OH, OW, C], one output element per invocation.
// Bilinear follows PyTorch's interpolate (align_corners true or false); its backward gathers, for
// each input element, the output positions whose taps touch it (no atomics, deterministic).
// Bicubic (A = -0.75, align_corners false, edge-clamped taps) takes explicit inverse scales so
// that DINOv2's position-embedding resize with its 0.1 offset is reproduced exactly.

struct Params {
    batch: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    channels: u32,
    align_corners: u32,
    accumulate: u32,
    total: u32,
    inv_scale_h: f32,   // bicubic: source step per output pixel
    inv_scale_w: f32,
    // The forward kernels write output rows row0 .. row0 + out_rows of an out_h-row resize
    // (a band of a resize too large for one buffer); row0 = 0, out_rows = out_h otherwise.
    row0: u32,
    out_rows: u32,
    // The bilinear forwards' x holds input rows in_row0 .. in_row0 + in_rows of the in_h-row
    // input (the rows a band reads, from an input too large for one binding); 0 and in_h
    // otherwise.
    in_row0: u32,
    in_rows: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

fn linear_scale(in_size: u32, out_size: u32) -> f32 {
    if (p.align_corners == 1u) {
        if (out_size <= 1u) { return 0.0; }
        return f32(in_size - 1u) / f32(out_size - 1u);
    }
    return f32(in_size) / f32(out_size);
}

fn linear_src(dst: u32, scale: f32) -> f32 {
    if (p.align_corners == 1u) { return scale * f32(dst); }
    return max(scale * (f32(dst) + 0.5) - 0.5, 0.0);
}

// Taps (i0, i1) and the weight of i1 for output coordinate dst.
struct Taps { i0: u32, i1: u32, w1: f32 }

fn linear_taps(dst: u32, in_size: u32, scale: f32) -> Taps {
    let src = linear_src(dst, scale);
    let i0 = min(u32(floor(src)), in_size - 1u);
    let i1 = min(i0 + 1u, in_size - 1u);
    return Taps(i0, i1, src - f32(i0));
}

@compute @workgroup_size(64)
fn resize_bilinear_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let c = idx % p.channels;
    let pix = idx / p.channels;
    let ox = pix % p.out_w;
    let oy = p.row0 + (pix / p.out_w) % p.out_rows;
    let b = pix / (p.out_w * p.out_rows);
    let ty = linear_taps(oy, p.in_h, linear_scale(p.in_h, p.out_h));
    let tx = linear_taps(ox, p.in_w, linear_scale(p.in_w, p.out_w));
    let row0 = (b * p.in_rows + ty.i0 - p.in_row0) * p.in_w;
    let row1 = (b * p.in_rows + ty.i1 - p.in_row0) * p.in_w;
    let v00 = x[(row0 + tx.i0) * p.channels + c];
    let v01 = x[(row0 + tx.i1) * p.channels + c];
    let v10 = x[(row1 + tx.i0) * p.channels + c];
    let v11 = x[(row1 + tx.i1) * p.channels + c];
    let top = (1.0 - tx.w1) * v00 + tx.w1 * v01;
    let bot = (1.0 - tx.w1) * v10 + tx.w1 * v11;
    y[idx] = (1.0 - ty.w1) * top + ty.w1 * bot;
}

// The same four channels at a time (channels % 4 == 0): a quarter of the invocations and
// vec4 loads and stores, which lavapipe runs far faster than four scalar ones.
@group(0) @binding(3) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y4: array<vec4<f32>>;

// Output texel idx of the resize: four channels of one output pixel.
fn bilinear4(idx: u32) -> vec4<f32> {
    let c4s = p.channels / 4u;
    let c = idx % c4s;
    let pix = idx / c4s;
    let ox = pix % p.out_w;
    let oy = p.row0 + (pix / p.out_w) % p.out_rows;
    let b = pix / (p.out_w * p.out_rows);
    let ty = linear_taps(oy, p.in_h, linear_scale(p.in_h, p.out_h));
    let tx = linear_taps(ox, p.in_w, linear_scale(p.in_w, p.out_w));
    let row0 = (b * p.in_rows + ty.i0 - p.in_row0) * p.in_w;
    let row1 = (b * p.in_rows + ty.i1 - p.in_row0) * p.in_w;
    let v00 = x4[(row0 + tx.i0) * c4s + c];
    let v01 = x4[(row0 + tx.i1) * c4s + c];
    let v10 = x4[(row1 + tx.i0) * c4s + c];
    let v11 = x4[(row1 + tx.i1) * c4s + c];
    let top = (1.0 - tx.w1) * v00 + tx.w1 * v01;
    let bot = (1.0 - tx.w1) * v10 + tx.w1 * v11;
    return (1.0 - ty.w1) * top + ty.w1 * bot;
}

@compute @workgroup_size(64)
fn resize_bilinear_forward_vec4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total / 4u) { return; }
    y4[idx] = bilinear4(idx);
}

// The same resize stored as a convolution's staged input (conv2d_subgroup.wgsl's tx: texel
// (ox*C/4 + c4, b*out_rows + oy - row0) = channels 4c4.. of output pixel (b, oy, ox)): the DPT
// head's upsampling feeds the next convolution with no buffer and no pack in between.
@group(0) @binding(5) var resized: texture_storage_2d<rgba32float, write>;

@compute @workgroup_size(64)
fn resize_bilinear_forward_texture(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total / 4u) { return; }
    let row_texels = p.out_w * (p.channels / 4u);
    textureStore(resized, vec2<u32>(idx % row_texels, idx / row_texels), bilinear4(idx));
}

// Weight with which output coordinate dst reads input coordinate i.
fn tap_weight(t: Taps, i: u32) -> f32 {
    return select(0.0, 1.0 - t.w1, t.i0 == i) + select(0.0, t.w1, t.i1 == i);
}

// Range of output coordinates that may read input coordinate i (a superset; tap_weight decides).
fn candidates(i: u32, in_size: u32, out_size: u32, scale: f32) -> vec2<u32> {
    if (in_size == 1u || scale <= 0.0) { return vec2<u32>(0u, out_size - 1u); }
    var lo_f: f32;
    var hi_f: f32;
    if (p.align_corners == 1u) {
        lo_f = (f32(i) - 1.0) / scale;
        hi_f = (f32(i) + 1.0) / scale;
    } else {
        lo_f = (f32(i) - 0.5) / scale - 0.5;
        hi_f = (f32(i) + 1.5) / scale - 0.5;
    }
    let lo = u32(max(floor(lo_f) - 1.0, 0.0));
    let hi = u32(clamp(ceil(hi_f) + 1.0, 0.0, f32(out_size - 1u)));
    return vec2<u32>(min(lo, out_size - 1u), hi);
}

// x here is dy [B, OH, OW, C]; y is dx [B, H, W, C]; one dx element per invocation.
@compute @workgroup_size(64)
fn resize_bilinear_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let c = idx % p.channels;
    let pix = idx / p.channels;
    let ix = pix % p.in_w;
    let iy = (pix / p.in_w) % p.in_h;
    let b = pix / (p.in_w * p.in_h);
    let sh = linear_scale(p.in_h, p.out_h);
    let sw = linear_scale(p.in_w, p.out_w);
    let ry = candidates(iy, p.in_h, p.out_h, sh);
    let rx = candidates(ix, p.in_w, p.out_w, sw);
    var acc = 0.0;
    for (var oy = ry.x; oy <= ry.y; oy = oy + 1u) {
        let wy = tap_weight(linear_taps(oy, p.in_h, sh), iy);
        if (wy == 0.0) { continue; }
        for (var ox = rx.x; ox <= rx.y; ox = ox + 1u) {
            let wx = tap_weight(linear_taps(ox, p.in_w, sw), ix);
            if (wx == 0.0) { continue; }
            acc = acc + wy * wx * x[((b * p.out_h + oy) * p.out_w + ox) * p.channels + c];
        }
    }
    if (p.accumulate == 1u) { y[idx] = y[idx] + acc; } else { y[idx] = acc; }
}

// resize_bilinear_backward four channels per invocation (x4 is dy, y4 is dx): the candidate
// range and tap weights are found once for four channels, and the loads and stores are vec4s.
@compute @workgroup_size(64)
fn resize_bilinear_backward_vec4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    let c4s = p.channels / 4u;
    if (idx >= p.total / 4u) { return; }
    let c = idx % c4s;
    let pix = idx / c4s;
    let ix = pix % p.in_w;
    let iy = (pix / p.in_w) % p.in_h;
    let b = pix / (p.in_w * p.in_h);
    let sh = linear_scale(p.in_h, p.out_h);
    let sw = linear_scale(p.in_w, p.out_w);
    let ry = candidates(iy, p.in_h, p.out_h, sh);
    let rx = candidates(ix, p.in_w, p.out_w, sw);
    var acc = vec4<f32>(0.0);
    for (var oy = ry.x; oy <= ry.y; oy = oy + 1u) {
        let wy = tap_weight(linear_taps(oy, p.in_h, sh), iy);
        if (wy == 0.0) { continue; }
        for (var ox = rx.x; ox <= rx.y; ox = ox + 1u) {
            let wx = tap_weight(linear_taps(ox, p.in_w, sw), ix);
            if (wx == 0.0) { continue; }
            acc = acc + (wy * wx) * x4[((b * p.out_h + oy) * p.out_w + ox) * c4s + c];
        }
    }
    if (p.accumulate == 1u) { y4[idx] = y4[idx] + acc; } else { y4[idx] = acc; }
}

const CUBIC_A: f32 = -0.75;

fn cubic_near(t: f32) -> f32 { // |t| <= 1
    return ((CUBIC_A + 2.0) * t - (CUBIC_A + 3.0)) * t * t + 1.0;
}

fn cubic_far(t: f32) -> f32 { // 1 < |t| < 2
    return ((CUBIC_A * t - 5.0 * CUBIC_A) * t + 8.0 * CUBIC_A) * t - 4.0 * CUBIC_A;
}

fn cubic_weights(t: f32) -> vec4<f32> {
    return vec4<f32>(cubic_far(t + 1.0), cubic_near(t), cubic_near(1.0 - t), cubic_far(2.0 - t));
}

fn clamp_tap(i: i32, size: u32) -> u32 {
    return u32(clamp(i, 0, i32(size) - 1));
}

@compute @workgroup_size(64)
fn resize_bicubic_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if (idx >= p.total) { return; }
    let c = idx % p.channels;
    let pix = idx / p.channels;
    let ox = pix % p.out_w;
    let oy = p.row0 + (pix / p.out_w) % p.out_rows;
    let b = pix / (p.out_w * p.out_rows);
    let sy = p.inv_scale_h * (f32(oy) + 0.5) - 0.5;
    let sx = p.inv_scale_w * (f32(ox) + 0.5) - 0.5;
    let fy = floor(sy);
    let fx = floor(sx);
    let wy = cubic_weights(sy - fy);
    let wx = cubic_weights(sx - fx);
    var acc = 0.0;
    for (var j = 0; j < 4; j = j + 1) {
        let yy = clamp_tap(i32(fy) - 1 + j, p.in_h);
        var row = 0.0;
        for (var i = 0; i < 4; i = i + 1) {
            let xx = clamp_tap(i32(fx) - 1 + i, p.in_w);
            row = row + wx[i] * x[((b * p.in_h + yy) * p.in_w + xx) * p.channels + c];
        }
        acc = acc + wy[j] * row;
    }
    y[idx] = acc;
}

// resize_bilinear_forward_texture four output pixels of a row at a time (ox0 .. ox0 + 3, one
// texel of channels each): their horizontal taps lie in the four input columns from ox0's first
// (where the source step is at most 2/3, `resize_x4_fits`), so each invocation loads those four
// texels of both input rows, 8 loads for 4 outputs where one pixel at a time takes 16. On llvmpipe
// every storage load whose address differs between lanes is a per-lane scalar loop, and the
// loads were the resize's cost (7 % of a vits forward).
fn pick4(v0: vec4<f32>, v1: vec4<f32>, v2: vec4<f32>, v3: vec4<f32>, k: u32) -> vec4<f32> {
    return select(select(select(v0, v1, k == 1u), v2, k == 2u), v3, k == 3u);
}

@compute @workgroup_size(64)
fn resize_bilinear_forward_texture_x4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    let c4s = p.channels / 4u;
    let groups = (p.out_w + 3u) / 4u;
    // p.total counts the texels of whole groups: rows * groups * 4 * c4s.
    if (idx >= p.total / 16u) { return; }
    let c = idx % c4s;
    let g = (idx / c4s) % groups;
    let r = idx / (c4s * groups);
    let oy = p.row0 + r % p.out_rows;
    let b = r / p.out_rows;
    let ty = linear_taps(oy, p.in_h, linear_scale(p.in_h, p.out_h));
    let sw = linear_scale(p.in_w, p.out_w);
    let ox0 = 4u * g;
    let base = linear_taps(ox0, p.in_w, sw).i0;
    let last = p.in_w - 1u;
    let row0 = (b * p.in_rows + ty.i0 - p.in_row0) * p.in_w;
    let row1 = (b * p.in_rows + ty.i1 - p.in_row0) * p.in_w;
    let col0 = base;
    let col1 = min(base + 1u, last);
    let col2 = min(base + 2u, last);
    let col3 = min(base + 3u, last);
    // Both rows blended first: each output then picks two of the four blended columns.
    let wy = ty.w1;
    let v0 = (1.0 - wy) * x4[(row0 + col0) * c4s + c] + wy * x4[(row1 + col0) * c4s + c];
    let v1 = (1.0 - wy) * x4[(row0 + col1) * c4s + c] + wy * x4[(row1 + col1) * c4s + c];
    let v2 = (1.0 - wy) * x4[(row0 + col2) * c4s + c] + wy * x4[(row1 + col2) * c4s + c];
    let v3 = (1.0 - wy) * x4[(row0 + col3) * c4s + c] + wy * x4[(row1 + col3) * c4s + c];
    let y = b * p.out_rows + r % p.out_rows;
    for (var j = 0u; j < 4u; j = j + 1u) {
        let ox = ox0 + j;
        if (ox < p.out_w) {
            let tx = linear_taps(ox, p.in_w, sw);
            let a = pick4(v0, v1, v2, v3, tx.i0 - base);
            let e = pick4(v0, v1, v2, v3, tx.i1 - base);
            textureStore(resized, vec2<u32>(ox * c4s + c, y), (1.0 - tx.w1) * a + tx.w1 * e);
        }
    }
}
