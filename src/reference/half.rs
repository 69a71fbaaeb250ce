//! CPU twin of `kernels::half`: f32 to IEEE binary16 with rounding to nearest, ties to even.

/// The binary16 bits of `x` (overflow to infinity, NaN kept NaN, subnormals rounded).
pub fn f32_to_f16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let sign = ((b >> 16) & 0x8000) as u16;
    let exp = ((b >> 23) & 0xff) as i32;
    let man = b & 0x7f_ffff;
    if exp == 0xff {
        return sign | 0x7c00 | if man != 0 { 0x200 } else { 0 };
    }
    // The value is 1.man * 2^(exp - 127); binary16 holds exponents -14..15 normally.
    let e = exp - 127 + 15;
    if e >= 31 {
        return sign | 0x7c00;
    }
    // The significand with its implicit bit, and how many low bits binary16 drops.
    let (sig, shift) =
        if e <= 0 { ((man | 0x80_0000) as u64, (14 - e) as u32) } else { ((man | 0x80_0000) as u64, 13) };
    if exp == 0 || shift > 24 {
        return sign;
    }
    let kept = sig >> shift;
    let rest = sig & ((1 << shift) - 1);
    let half = 1u64 << (shift - 1);
    let rounded = kept + u64::from(rest > half || (rest == half && kept & 1 == 1));
    // For normals the implicit bit lands on the exponent's lowest bit, so adding the biased
    // exponent (less one) carries a significand that rounded up into the next binade.
    let bits = if e <= 0 { rounded } else { ((e as u64 - 1) << 10) + rounded };
    sign | bits.min(0x7c00) as u16
}

/// `pack_half_forward`: x's elements as 16-bit floats, two to a word, the low half first.
pub fn pack_half_forward(x: &[f32]) -> Vec<u32> {
    x.chunks(2)
        .map(|c| f32_to_f16_bits(c[0]) as u32 | (c.get(1).map_or(0, |&h| f32_to_f16_bits(h)) as u32) << 16)
        .collect()
}
