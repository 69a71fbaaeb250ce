//! CPU twin of shaders/matmul.wgsl and matmul_subgroup.wgsl.

use crate::kernels::matmul::MatmulShape;

/// C = op(A) @ op(B) (+ bias), batched as the kernel.
pub fn matmul_forward(s: &MatmulShape, a: &[f64], b: &[f64], bias: Option<&[f64]>) -> Vec<f64> {
    let mut c = vec![0.0; s.batch * s.m * s.n];
    for bi in 0..s.batch {
        let ab = if s.broadcast_a { 0 } else { bi * s.m * s.k };
        let bb = if s.broadcast_b { 0 } else { bi * s.k * s.n };
        for i in 0..s.m {
            for j in 0..s.n {
                let mut acc = bias.map_or(0.0, |b| b[j]);
                for kk in 0..s.k {
                    let av = if s.trans_a { a[ab + kk * s.m + i] } else { a[ab + i * s.k + kk] };
                    let bv = if s.trans_b { b[bb + j * s.k + kk] } else { b[bb + kk * s.n + j] };
                    acc += av * bv;
                }
                c[(bi * s.m + i) * s.n + j] = acc;
            }
        }
    }
    c
}
