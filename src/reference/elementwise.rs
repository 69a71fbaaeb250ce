//! CPU twins of shaders/elementwise.wgsl.

pub fn add_forward(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().enumerate().map(|(i, x)| x + b[i % b.len()]).collect()
}

pub fn mul_forward(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().enumerate().map(|(i, x)| x * b[i % b.len()]).collect()
}

/// Gradients of mul_forward: (da, db) with db summed over the repeats of b.
pub fn mul_backward(a: &[f64], b: &[f64], dy: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let da = dy.iter().enumerate().map(|(i, g)| g * b[i % b.len()]).collect();
    let mut db = vec![0.0; b.len()];
    for (i, g) in dy.iter().enumerate() {
        db[i % b.len()] += g * a[i];
    }
    (da, db)
}

/// b repeated to n elements, times s.
pub fn broadcast_forward(b: &[f64], n: usize, s: f64) -> Vec<f64> {
    (0..n).map(|i| b[i % b.len()] * s).collect()
}

pub fn erf(x: f64) -> f64 {
    // Abramowitz & Stegun 7.1.28 would do; use the series / continued fraction pair for ~1e-15.
    if x.abs() < 2.5 {
        // Maclaurin series.
        let mut sum = x;
        let mut term = x;
        let x2 = x * x;
        for n in 1..200 {
            term *= -x2 / n as f64;
            let add = term / (2 * n + 1) as f64;
            sum += add;
            if add.abs() < 1e-17 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc continued fraction (Lentz), accurate for |x| >= 2.5.
        let z = x.abs();
        let mut f = z;
        let mut c = z;
        let mut d = 0.0;
        for n in 1..300 {
            let an = n as f64 / 2.0;
            d = z + an * d;
            d = if d == 0.0 { 1e-300 } else { 1.0 / d };
            c = z + an / c;
            let delta = c * d;
            f *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        let erfc = (-z * z).exp() / (f * std::f64::consts::PI.sqrt());
        (1.0 - erfc).copysign(x)
    }
}

pub fn gelu_forward(x: &[f64]) -> Vec<f64> {
    x.iter().map(|&v| 0.5 * v * (1.0 + erf(v / std::f64::consts::SQRT_2))).collect()
}

pub fn gelu_backward(x: &[f64], dy: &[f64]) -> Vec<f64> {
    x.iter()
        .zip(dy)
        .map(|(&v, g)| {
            let cdf = 0.5 * (1.0 + erf(v / std::f64::consts::SQRT_2));
            let pdf = (-0.5 * v * v).exp() / (2.0 * std::f64::consts::PI).sqrt();
            g * (cdf + v * pdf)
        })
        .collect()
}

pub fn relu_forward(x: &[f64]) -> Vec<f64> {
    x.iter().map(|v| v.max(0.0)).collect()
}

pub fn relu_backward(x: &[f64], dy: &[f64]) -> Vec<f64> {
    x.iter().zip(dy).map(|(v, g)| if *v > 0.0 { *g } else { 0.0 }).collect()
}

pub fn sigmoid_forward(x: &[f64]) -> Vec<f64> {
    x.iter().map(|v| 1.0 / (1.0 + (-v).exp())).collect()
}

/// Takes the forward's output y.
pub fn sigmoid_backward(y: &[f64], dy: &[f64]) -> Vec<f64> {
    y.iter().zip(dy).map(|(y, g)| g * y * (1.0 - y)).collect()
}
