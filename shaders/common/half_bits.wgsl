// binary16 <-> f32 by bit arithmetic. WGSL's pack2x16float/unpack2x16float would do, but wgpu
// refuses them on llvmpipe without shader-f16 (they need SHADER_FLOAT16_IN_FLOAT32 there), and
// the rounding they use is the implementation's; these are exact and run everywhere.

// The f32 value of half bits h (the low 16 bits): exact, subnormals, infinities and NaN kept.
fn half_to_f32(h: u32) -> f32 {
    let sign = (h & 0x8000u) << 16u;
    let e = (h >> 10u) & 0x1fu;
    let m = h & 0x3ffu;
    let normal = bitcast<f32>(sign | ((e + 112u) << 23u) | (m << 13u));
    let subnormal = bitcast<f32>(bitcast<u32>(f32(m) * 5.9604644775390625e-8) | sign);
    let special = bitcast<f32>(sign | 0x7f800000u | (m << 13u));
    return select(select(normal, special, e == 31u), subnormal, e == 0u);
}
