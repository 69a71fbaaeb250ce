// Token bookkeeping: patch extraction for the patch embedding (a 14x14 stride-14 conv is
// patchify + matmul), and row slicing / concatenation along the token axis (cls token).

struct Params {
    batch: u32,
    channels: u32,  // patchify: image channels; rows ops: row width
    height: u32,    // patchify: image height
    width: u32,     // patchify: image width
    patch_size: u32,
    rows_a: u32,    // slice: rows of the input; concat: rows of a
    rows_b: u32,    // slice: rows of the output; concat: rows of b
    start: u32,     // slice: first input row kept
    batch_a: u32,   // concat: 1 broadcasts a over the batch
    accumulate: u32,
    total: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

fn store(i: u32, v: f32) {
    if (p.accumulate == 1u) { out[i] = out[i] + v; } else { out[i] = v; }
}

// a: image [B, C, H, W] (NCHW, as PyTorch) -> out: [B, (H/P)*(W/P), C*P*P], patches row-major,
// columns in (c, ky, kx) order to match a conv weight [D, C, P, P] read as [D, C*P*P].
@compute @workgroup_size(256)
fn patchify_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.total) { return; }
    let pp = p.patch_size * p.patch_size;
    let cols = p.channels * pp;
    let pw = p.width / p.patch_size;
    let ph = p.height / p.patch_size;
    let col = i % cols;
    let token = (i / cols) % (ph * pw);
    let bi = i / (cols * ph * pw);
    let c = col / pp;
    let ky = (col % pp) / p.patch_size;
    let kx = col % p.patch_size;
    let yy = (token / pw) * p.patch_size + ky;
    let xx = (token % pw) * p.patch_size + kx;
    store(i, a[((bi * p.channels + c) * p.height + yy) * p.width + xx]);
}

// a: dpatches -> out: dimage [B, C, H, W] (patches do not overlap: a permutation).
@compute @workgroup_size(256)
fn patchify_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.total) { return; }
    let xx = i % p.width;
    let yy = (i / p.width) % p.height;
    let c = (i / (p.width * p.height)) % p.channels;
    let bi = i / (p.width * p.height * p.channels);
    let pp = p.patch_size * p.patch_size;
    let pw = p.width / p.patch_size;
    let ph = p.height / p.patch_size;
    let token = (yy / p.patch_size) * pw + xx / p.patch_size;
    let col = c * pp + (yy % p.patch_size) * p.patch_size + xx % p.patch_size;
    store(i, a[(bi * ph * pw + token) * p.channels * pp + col]);
}

// out[b, r, :] = a[b, r + start, :] for r < rows_b (a has rows_a rows).
@compute @workgroup_size(256)
fn slice_rows_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.total) { return; }
    let c = i % p.channels;
    let r = (i / p.channels) % p.rows_b;
    let bi = i / (p.channels * p.rows_b);
    store(i, a[(bi * p.rows_a + r + p.start) * p.channels + c]);
}

// a: dy [B, rows_b, C] -> out: dx [B, rows_a, C], zero outside the slice.
@compute @workgroup_size(256)
fn slice_rows_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.total) { return; }
    let c = i % p.channels;
    let r = (i / p.channels) % p.rows_a;
    let bi = i / (p.channels * p.rows_a);
    var v = 0.0;
    if (r >= p.start && r < p.start + p.rows_b) {
        v = a[(bi * p.rows_b + r - p.start) * p.channels + c];
    }
    store(i, v);
}

// out[b] = concat(a[b or 0], b[b]) along rows: [B, rows_a + rows_b, C].
@compute @workgroup_size(256)
fn concat_rows_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.total) { return; }
    let rows = p.rows_a + p.rows_b;
    let c = i % p.channels;
    let r = (i / p.channels) % rows;
    let bi = i / (p.channels * rows);
    if (r < p.rows_a) {
        let ba = select(bi, 0u, p.batch_a == 1u);
        store(i, a[(ba * p.rows_a + r) * p.channels + c]);
    } else {
        store(i, b[(bi * p.rows_b + r - p.rows_a) * p.channels + c]);
    }
}
