// Elementwise ops, forward and backward. One invocation per element on a 2-D grid of 256-wide
// workgroups (x wraps at the device's workgroup limit; see grid_1d in src/kernels/mod.rs).
// Backward entry points write dx, or add to it when p.accumulate == 1.

struct Params {
    n: u32,          // elements of the output
    nb: u32,         // elements of the broadcast operand (b or g); index i uses i % nb
    accumulate: u32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

fn store(i: u32, v: f32) {
    if (p.accumulate == 1u) {
        out[i] = out[i] + v;
    } else {
        out[i] = v;
    }
}

//@INCLUDE erf

const INV_SQRT2: f32 = 0.70710678118654752;
const INV_SQRT_2PI: f32 = 0.39894228040143268;

// out = a + b[i % nb] (nb == n is a plain add; nb = C adds a per-channel vector).
@compute @workgroup_size(256)
fn add_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    store(i, a[i] + b[i % p.nb]);
}

// out = a * b[i % nb]: LayerScale (nb = C) or an elementwise product (nb = n).
@compute @workgroup_size(256)
fn mul_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    store(i, a[i] * b[i % p.nb]);
}

// out = a * scale
@compute @workgroup_size(256)
fn scale_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    store(i, a[i] * p.scale);
}

@compute @workgroup_size(256)
fn gelu_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    let x = a[i];
    store(i, 0.5 * x * (1.0 + erf_approx(x * INV_SQRT2)));
}

// a = x, b = dy: dx = dy * (Phi(x) + x * phi(x))
@compute @workgroup_size(256)
fn gelu_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    let x = a[i];
    let cdf = 0.5 * (1.0 + erf_approx(x * INV_SQRT2));
    let pdf = INV_SQRT_2PI * exp(-0.5 * x * x);
    store(i, b[i] * (cdf + x * pdf));
}

@compute @workgroup_size(256)
fn relu_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    store(i, max(a[i], 0.0));
}

// a = x, b = dy
@compute @workgroup_size(256)
fn relu_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    store(i, select(0.0, b[i], a[i] > 0.0));
}

@compute @workgroup_size(256)
fn sigmoid_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    // NaN in, NaN out, tested by its bits: a driver may assume NaN never occurs, and
    // SwiftShader's exp() gave a finite value for it, so a model with a NaN weight trained on.
    let x = a[i];
    store(i, select(1.0 / (1.0 + exp(-x)), x, (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u));
}

// a = y (the forward output), b = dy: dx = dy * y * (1 - y)
@compute @workgroup_size(256)
fn sigmoid_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    let y = a[i];
    store(i, b[i] * y * (1.0 - y));
}

// out = scale (a constant fill; no inputs read).
@compute @workgroup_size(256)
fn fill_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    store(i, p.scale);
}

// out = b[i % nb] * scale: a small tensor repeated over the output (the gradient of a sum).
@compute @workgroup_size(256)
fn broadcast_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) { return; }
    store(i, b[i % p.nb] * p.scale);
}
