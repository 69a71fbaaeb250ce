// Reductions. Sums over a whole tensor run in two stages (partials per workgroup, then one
// workgroup over the partials); sums over rows of a [rows, cols] matrix (bias and LayerScale
// gradients, batch reductions) run per column over chunks of rows.

struct Params {
    n: u32,          // sum_partials: elements; sum_final: partials; sum_rows: rows
    cols: u32,       // sum_rows: columns
    chunk: u32,      // sum_rows: rows per output row
    accumulate: u32, // add to the output instead of overwriting it
    square: u32,     // sum_partials: sum x^2 instead of x
    scale: f32,      // sum_final: multiply the total (1/n gives a mean)
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

var<workgroup> scratch: array<f32, 256>;

fn tree_sum(lid: u32) -> f32 {
    for (var s = 128u; s > 0u; s = s >> 1u) {
        workgroupBarrier();
        if (lid < s) {
            scratch[lid] = scratch[lid] + scratch[lid + s];
        }
    }
    workgroupBarrier();
    return scratch[0];
}

// out[w] = sum over a grid-strided slice of x (or of x^2); one partial per workgroup.
@compute @workgroup_size(256)
fn sum_partials(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    var acc = 0.0;
    let stride = nwg.x * 256u;
    for (var i = wid.x * 256u + lid; i < p.n; i = i + stride) {
        let v = x[i];
        acc = acc + select(v, v * v, p.square == 1u);
    }
    scratch[lid] = acc;
    let total = tree_sum(lid);
    if (lid == 0u) {
        out[wid.x] = total;
    }
}

// out[0] (+)= scale * sum(x[0..n]); one workgroup.
@compute @workgroup_size(256)
fn sum_final(@builtin(local_invocation_index) lid: u32) {
    var acc = 0.0;
    for (var i = lid; i < p.n; i = i + 256u) {
        acc = acc + x[i];
    }
    scratch[lid] = acc;
    let total = tree_sum(lid) * p.scale;
    if (lid == 0u) {
        if (p.accumulate == 1u) {
            out[0] = out[0] + total;
        } else {
            out[0] = total;
        }
    }
}

// out[r, c] (+)= sum_{i in chunk r} x[i, c] for x of shape [n, cols].
@compute @workgroup_size(64, 4)
fn sum_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    let r = gid.y;
    if (c >= p.cols) { return; }
    let start = r * p.chunk;
    if (start >= p.n) { return; }
    let stop = min(start + p.chunk, p.n);
    var acc = 0.0;
    for (var i = start; i < stop; i = i + 1u) {
        acc = acc + x[i * p.cols + c];
    }
    let o = r * p.cols + c;
    if (p.accumulate == 1u) {
        out[o] = out[o] + acc;
    } else {
        out[o] = acc;
    }
}
