//! CPU twin of shaders/layernorm.wgsl.

pub fn layernorm_forward(x: &[f64], weight: &[f64], bias: &[f64], eps: f64) -> Vec<f64> {
    let c = weight.len();
    let mut y = Vec::with_capacity(x.len());
    for row in x.chunks(c) {
        let mu = row.iter().sum::<f64>() / c as f64;
        let var = row.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / c as f64;
        let r = 1.0 / (var + eps).sqrt();
        y.extend(row.iter().enumerate().map(|(i, v)| (v - mu) * r * weight[i] + bias[i]));
    }
    y
}

/// Returns (dx, dweight, dbias).
pub fn layernorm_backward(x: &[f64], weight: &[f64], eps: f64, dy: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let c = weight.len();
    let mut dx = Vec::with_capacity(x.len());
    let mut dw = vec![0.0; c];
    let mut db = vec![0.0; c];
    for (row, g) in x.chunks(c).zip(dy.chunks(c)) {
        let mu = row.iter().sum::<f64>() / c as f64;
        let var = row.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / c as f64;
        let r = 1.0 / (var + eps).sqrt();
        let xh: Vec<f64> = row.iter().map(|v| (v - mu) * r).collect();
        let gw: Vec<f64> = (0..c).map(|i| g[i] * weight[i]).collect();
        let mg = gw.iter().sum::<f64>() / c as f64;
        let mgx = gw.iter().zip(&xh).map(|(a, b)| a * b).sum::<f64>() / c as f64;
        for i in 0..c {
            dx.push(r * (gw[i] - mg - xh[i] * mgx));
            dw[i] += g[i] * xh[i];
            db[i] += g[i];
        }
    }
    (dx, dw, db)
}
