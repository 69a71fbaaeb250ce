// u32 division by f32 arithmetic. On llvmpipe a u32 division whose operands differ between lanes
// becomes one scalar division per lane, where an f32 division is one vector instruction.

// n / d for d > 0 and n below 2^20, by one f32 division: (n + 0.5) / d lies at least 0.5 / d
// from the integers on either side, farther than its error there (Vulkan allows f32 division
// 2.5 ULP, so it need not be exact). The implicit-im2col K loop (a K offset into tap and
// channel, four divisions a step) uses it.
fn div_small(n: u32, d: u32) -> u32 {
    return u32((f32(n) + 0.5) / f32(d));
}
