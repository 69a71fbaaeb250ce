//! CPU twins of shaders/reduce.wgsl.

pub fn sum_forward(x: &[f64]) -> f64 {
    x.iter().sum()
}

pub fn mean_forward(x: &[f64]) -> f64 {
    sum_forward(x) / x.len().max(1) as f64
}

pub fn l2_norm(tensors: &[&[f64]]) -> f64 {
    tensors.iter().flat_map(|t| t.iter()).map(|v| v * v).sum::<f64>().sqrt()
}

/// out[c] = sum_r x[r, c].
pub fn sum_rows_forward(x: &[f64], cols: usize) -> Vec<f64> {
    let mut out = vec![0.0; cols];
    for (i, v) in x.iter().enumerate() {
        out[i % cols] += v;
    }
    out
}
