// The Params of every attention shader, laid out as `Params` in src/kernels/attention.rs.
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
