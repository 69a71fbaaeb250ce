// Optimiser kernels. Gradient clipping reads the squared global L2 norm from a one-element
// buffer that reduce.wgsl filled (sum_partials with square = 1, then sum_final accumulating over
// every parameter), so clipping never needs a host round trip.

struct Params {
    n: u32,
    step: u32,
    _pad0: u32,
    _pad1: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    bias_correction1: f32,   // 1 - beta1^step
    bias_correction2: f32,   // 1 - beta2^step
    max_norm: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> m: array<f32>;
@group(0) @binding(4) var<storage, read_write> v: array<f32>;
@group(0) @binding(5) var<storage, read> norm_sq: array<f32>;
@group(0) @binding(6) var<storage, read_write> grad_rw: array<f32>;

// AdamW as PyTorch's (decoupled weight decay): p -= lr*wd*p; m, v updated; p -= lr * mhat / (sqrt(vhat) + eps).
@compute @workgroup_size(256)
fn adamw_update(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if (i >= p.n) { return; }
    let g = grad[i];
    var w = param[i] * (1.0 - p.lr * p.weight_decay);
    let mi = p.beta1 * m[i] + (1.0 - p.beta1) * g;
    let vi = p.beta2 * v[i] + (1.0 - p.beta2) * g * g;
    m[i] = mi;
    v[i] = vi;
    let mhat = mi / p.bias_correction1;
    let denom = sqrt(vi) / sqrt(p.bias_correction2) + p.eps;
    param[i] = w - p.lr * mhat / denom;
}

// grad *= min(1, max_norm / (||g|| + 1e-6)), as torch.nn.utils.clip_grad_norm_.
@compute @workgroup_size(256)
fn clip_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if (i >= p.n) { return; }
    let coef = min(1.0, p.max_norm / (sqrt(norm_sq[0]) + 1e-6));
    grad_rw[i] = grad_rw[i] * coef;
}
