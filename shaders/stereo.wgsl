// Semi-global matching on a rectified pair (Hirschmüller 2008, with libSGM's census cost):
//   census_transform   9x7 census of a grey image: bit per (dx, dy), dx != 0 and dy != 0 (48 bits)
//   sgm_path           one aggregation direction: one invocation per scanline, the previous
//                      pixel's path costs in private arrays, L_r added into the sum S
//   sgm_select         winner takes all over S, uniqueness test, parabola sub-pixel, and the
//                      right image's disparity (min over d of S(x + d, y, d)) for the LR check
//   lr_check           |d_L(x) - d_R(x - d_L)| <= 1, else invalid (0)
//   median3x3          3x3 median over the valid neighbours
// Costs are Hamming distances (0..48). S holds two disparities per u32 (16 bits each: 8 paths of
// at most 48 + P2 fit), so W x H x D x 2 bytes must fit one storage binding.
// Prepended by src/stereo/mod.rs: const MAXD (the disparity count, even).

struct Params {
    width: u32,
    height: u32,
    ndisp: u32,
    p1: u32,
    p2: u32,
    // sgm_path: the step (dx, dy) in {-1, 0, 1}^2 as i32, the number of scanline starts
    dx: i32,
    dy: i32,
    starts: u32,
    // sgm_select: uniqueness ratio in percent (0 = off); subpixel on/off
    uniqueness: u32,
    subpixel: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> grey: array<f32>;
@group(0) @binding(2) var<storage, read_write> census: array<u32>;   // 2 words per pixel
@group(0) @binding(3) var<storage, read> census_l: array<u32>;
@group(0) @binding(4) var<storage, read> census_r: array<u32>;
@group(0) @binding(5) var<storage, read_write> sums: array<u32>;     // [H*W, D/2] packed u16 pairs
@group(0) @binding(6) var<storage, read> grey_l: array<f32>;
@group(0) @binding(7) var<storage, read> sums_in: array<u32>;
@group(0) @binding(8) var<storage, read_write> disp_l: array<f32>;
@group(0) @binding(9) var<storage, read_write> disp_r: array<f32>;
@group(0) @binding(10) var<storage, read> disp_in: array<f32>;
@group(0) @binding(11) var<storage, read> disp_r_in: array<f32>;
@group(0) @binding(12) var<storage, read_write> disp_out: array<f32>;

fn at(x: i32, y: i32) -> f32 {
    let cx = clamp(x, 0, i32(p.width) - 1);
    let cy = clamp(y, 0, i32(p.height) - 1);
    return grey[u32(cy) * p.width + u32(cx)];
}

@compute @workgroup_size(64)
fn census_transform(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= p.width * p.height) { return; }
    let x = i32(i % p.width);
    let y = i32(i / p.width);
    let c = at(x, y);
    var lo = 0u;
    var hi = 0u;
    var bit = 0u;
    for (var dy = -3; dy <= 3; dy = dy + 1) {
        for (var dx = -4; dx <= 4; dx = dx + 1) {
            if (dx == 0 || dy == 0) { continue; }
            let b = select(0u, 1u, at(x + dx, y + dy) < c);
            if (bit < 32u) { lo = lo | (b << bit); } else { hi = hi | (b << (bit - 32u)); }
            bit = bit + 1u;
        }
    }
    census[2u * i] = lo;
    census[2u * i + 1u] = hi;
}

fn match_cost(x: u32, y: u32, d: u32) -> u32 {
    let l = y * p.width + x;
    let r = y * p.width + u32(max(i32(x) - i32(d), 0));
    return countOneBits(census_l[2u * l] ^ census_r[2u * r]) + countOneBits(census_l[2u * l + 1u] ^ census_r[2u * r + 1u]);
}

// The first pixel of scanline s for step (dx, dy): scanlines start on the image edges the
// step leaves from (left or right column for dx != 0, top or bottom row for dy != 0).
fn start_of(s: u32) -> vec2<i32> {
    let w = i32(p.width);
    let h = i32(p.height);
    let si = i32(s);
    if (p.dy == 0) { return vec2<i32>(select(w - 1, 0, p.dx > 0), si); }
    if (p.dx == 0) { return vec2<i32>(si, select(h - 1, 0, p.dy > 0)); }
    // Diagonal: first the whole start row (w starts), then the start column without its corner.
    let row = select(h - 1, 0, p.dy > 0);
    let col = select(w - 1, 0, p.dx > 0);
    if (si < w) { return vec2<i32>(si, row); }
    let k = si - w + 1;
    return vec2<i32>(col, select(row - k, row + k, p.dy > 0));
}

@compute @workgroup_size(64)
fn sgm_path(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= p.starts) { return; }
    var prev: array<u32, MAXD>;
    var cur: array<u32, MAXD>;
    var pos = start_of(gid.x);
    var first = true;
    var prev_min = 0u;
    var prev_grey = 0.0;
    let nd = p.ndisp;
    loop {
        if (pos.x < 0 || pos.y < 0 || pos.x >= i32(p.width) || pos.y >= i32(p.height)) { break; }
        let x = u32(pos.x);
        let y = u32(pos.y);
        let g = grey_l[y * p.width + x];
        // P2 adapted to the intensity step along the path (smaller across edges).
        let p2 = max(p.p1, u32(f32(p.p2) / (abs(g - prev_grey) + 1.0)));
        var new_min = 0xffffffffu;
        let base = (y * p.width + x) * (nd / 2u);
        for (var d = 0u; d < nd; d = d + 2u) {
            var pair = 0u;
            for (var k = 0u; k < 2u; k = k + 1u) {
                let dd = d + k;
                let c = match_cost(x, y, dd);
                var l = c;
                if (!first) {
                    var m = min(prev[dd], prev_min + p2);
                    if (dd > 0u) { m = min(m, prev[dd - 1u] + p.p1); }
                    if (dd + 1u < nd) { m = min(m, prev[dd + 1u] + p.p1); }
                    l = c + m - prev_min;
                }
                cur[dd] = l;
                new_min = min(new_min, l);
                pair = pair | (l << (16u * k));
            }
            sums[base + d / 2u] = sums[base + d / 2u] + pair;
        }
        for (var d = 0u; d < nd; d = d + 1u) { prev[d] = cur[d]; }
        prev_min = new_min;
        prev_grey = g;
        first = false;
        pos = pos + vec2<i32>(p.dx, p.dy);
    }
}

fn sum_at(pix: u32, d: u32) -> u32 {
    let w = sums_in[pix * (p.ndisp / 2u) + d / 2u];
    return (w >> (16u * (d % 2u))) & 0xffffu;
}

@compute @workgroup_size(64)
fn sgm_select(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= p.width * p.height) { return; }
    let x = i % p.width;
    let y = i / p.width;
    let nd = p.ndisp;
    // Left image: disparities that keep x - d inside the right image.
    let dmax = min(nd, x + 1u);
    var best = 0xffffffffu;
    var bd = 0u;
    for (var d = 0u; d < dmax; d = d + 1u) {
        let s = sum_at(i, d);
        if (s < best) { best = s; bd = d; }
    }
    var ok = true;
    if (p.uniqueness > 0u) {
        for (var d = 0u; d < dmax; d = d + 1u) {
            if (d + 1u < bd || d > bd + 1u) {
                if (sum_at(i, d) * (100u - p.uniqueness) < best * 100u) { ok = false; }
            }
        }
    }
    var disp = f32(bd);
    if (p.subpixel == 1u && bd > 0u && bd + 1u < dmax) {
        let a = f32(sum_at(i, bd - 1u));
        let c = f32(sum_at(i, bd + 1u));
        let b = f32(best);
        disp = disp + (a - c) / (2.0 * max(a + c - 2.0 * b, 1.0));
    }
    // A disparity of 0 means invalid in every output, so a true 0 becomes a tiny one.
    disp_l[i] = select(0.0, max(disp, 1e-3), ok);
    // Right image pixel (x, y) matches left pixel (x + d, y).
    var rbest = 0xffffffffu;
    var rd = 0u;
    for (var d = 0u; d < nd && x + d < p.width; d = d + 1u) {
        let s = sum_at(y * p.width + x + d, d);
        if (s < rbest) { rbest = s; rd = d; }
    }
    disp_r[i] = f32(rd);
}

@compute @workgroup_size(64)
fn lr_check(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= p.width * p.height) { return; }
    let x = i % p.width;
    let d = disp_in[i];
    var out = 0.0;
    if (d > 0.0) {
        let xr = i32(round(f32(x) - d));
        if (xr >= 0) {
            let dr = disp_r_in[i - x + u32(xr)];
            if (abs(d - dr) <= 1.0) { out = d; }
        }
    }
    disp_out[i] = out;
}

@compute @workgroup_size(64)
fn median3x3(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= p.width * p.height) { return; }
    let x = i32(i % p.width);
    let y = i32(i / p.width);
    var v: array<f32, 9>;
    var n = 0u;
    for (var dy = -1; dy <= 1; dy = dy + 1) {
        for (var dx = -1; dx <= 1; dx = dx + 1) {
            let xx = x + dx;
            let yy = y + dy;
            if (xx < 0 || yy < 0 || xx >= i32(p.width) || yy >= i32(p.height)) { continue; }
            let d = disp_in[u32(yy) * p.width + u32(xx)];
            if (d > 0.0) { v[n] = d; n = n + 1u; }
        }
    }
    // An invalid centre stays invalid; a valid one takes the median of its valid neighbours.
    if (disp_in[i] <= 0.0 || n == 0u) { disp_out[i] = disp_in[i]; return; }
    for (var a = 1u; a < n; a = a + 1u) {
        let key = v[a];
        var b = a;
        loop {
            if (b == 0u || v[b - 1u] <= key) { break; }
            v[b] = v[b - 1u];
            b = b - 1u;
        }
        v[b] = key;
    }
    disp_out[i] = v[n / 2u];
}
