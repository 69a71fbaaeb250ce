// One texel of an implicit im2col, shared by the convolution GEMMs (conv2d_subgroup.wgsl's A
// operand, conv2d_subgroup_weight.wgsl's B operand): channels 4*c4 .. +3 of input pixel
// (brow / in_h, by + ky, bx + kx), read from x staged as a texture (texel (x*cin4 + c4, b*H + y)),
// zero where `ok` is false or the kernel overhangs the image. The including shader declares
// `tx`, the Params fields in_h, in_w, cin4, and `relu_input()`: whether max(x, 0) is applied as
// x is read.
fn load_im2col(ok_in: bool, brow: i32, by: i32, bx: i32, ky: i32, kx: i32, c4: i32) -> vec4<f32> {
    let iy = by + ky;
    let ix = bx + kx;
    // `&`, not `&&`: WGSL's && short-circuits, which naga emits as a branch per operand, and
    // this function is inlined once per row of an unrolled GEMM body. SwiftShader's compiler
    // grows exponentially with those branches (a 4-lane, 8-row convolution passed 6 GB, 32 rows
    // took the machine down); as plain bool ANDs the 32-row one compiles in 2.6 s and 150 MB.
    let ok = ok_in & (iy >= 0) & (ix >= 0) & (iy < i32(p.in_h)) & (ix < i32(p.in_w));
    let at = vec2<i32>(clamp(ix, 0, i32(p.in_w) - 1) * i32(p.cin4) + c4, brow + clamp(iy, 0, i32(p.in_h) - 1));
    let v = select(vec4<f32>(0.0), textureLoad(tx, at, 0), ok);
    return select(v, max(v, vec4<f32>(0.0)), relu_input());
}
