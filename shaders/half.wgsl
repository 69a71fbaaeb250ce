// 16-bit storage of a weight for the portable GEMM at --precision f16: two f32 elements rounded
// to binary16 (nearest, ties to even) in one u32 word, element 2j in the low half of word j.
// Bit arithmetic only (see common/half_bits.wgsl for why not pack2x16float): no shader-f16 or
// other capability needed. One invocation per word on a 2-D grid of 256-wide workgroups
// (grid_1d in src/kernels/mod.rs). CPU twin: src/reference/half.rs.

struct Params {
    n: u32,  // elements of x
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> words: array<u32>;

// The binary16 bits of x, rounded to nearest, ties to even (overflow to infinity, NaN kept).
fn f32_to_half(x: f32) -> u32 {
    let b = bitcast<u32>(x);
    let sign = (b >> 16u) & 0x8000u;
    let exp = i32((b >> 23u) & 0xffu);
    let man = b & 0x7fffffu;
    if (exp == 255) { return sign | 0x7c00u | select(0u, 0x200u, man != 0u); }
    // The value is 1.man * 2^(exp - 127); binary16 holds biased exponents 1..30 as normals.
    let e = exp - 112;
    if (e >= 31) { return sign | 0x7c00u; }
    var shift = 13u;
    if (e <= 0) { shift = u32(14 - e); }
    if ((exp == 0) | (shift > 24u)) { return sign; }
    let sig = man | 0x800000u;
    let kept = sig >> shift;
    let rest = sig & ((1u << shift) - 1u);
    let half = 1u << (shift - 1u);
    let up = (rest > half) | ((rest == half) & ((kept & 1u) == 1u));
    var bits = kept + select(0u, 1u, up);
    // For normals the implicit bit lands on the exponent's lowest bit: adding the biased
    // exponent less one carries a significand that rounded up into the next binade.
    if (e > 0) { bits = bits + (u32(e - 1) << 10u); }
    return sign | min(bits, 0x7c00u);
}

@compute @workgroup_size(256)
fn pack_half_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = gid.x + gid.y * nwg.x * 256u;
    let i = 2u * j;
    if (i >= p.n) { return; }
    var hi = 0.0;
    if (i + 1u < p.n) { hi = x[i + 1u]; }
    words[j] = f32_to_half(x[i]) | (f32_to_half(hi) << 16u);
}
