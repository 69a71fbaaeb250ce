// The Params of every attention shader, laid out as `Params` in src/kernels/attention.rs, and
// the indices into qkv and out that they all compute (HD4 is each shader's prelude constant).
struct Params {
    batch: u32,
    tokens: u32,
    heads: u32,
    accumulate: u32,
    scale: f32,
    b: u32,        // the batch entry of this launch
    kblocks: u32,  // key (or streamed token) blocks of 4*SG: the subgroup kernels only
    _pad: u32,
}

// vec4 index of row `t` of batch `b`, section `sec` (0 q, 1 k, 2 v), head `h`.
fn qkv_at(b: u32, t: u32, sec: u32, h: u32) -> u32 {
    let d4 = p.heads * HD4;
    return (b * p.tokens + t) * 3u * d4 + sec * d4 + h * HD4;
}

fn out_at(b: u32, t: u32, h: u32) -> u32 {
    return (b * p.tokens + t) * p.heads * HD4 + h * HD4;
}
