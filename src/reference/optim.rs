//! CPU twin of shaders/optim.wgsl, written from torch.optim.AdamW and clip_grad_norm_.

use crate::kernels::optim::AdamW;

/// One step in place; `step` counts from 1.
pub fn adamw_update(cfg: &AdamW, step: u32, param: &mut [f64], grad: &[f64], m: &mut [f64], v: &mut [f64]) {
    let (b1, b2) = (cfg.beta1 as f64, cfg.beta2 as f64);
    let bc1 = 1.0 - b1.powi(step as i32);
    let bc2 = 1.0 - b2.powi(step as i32);
    let lr = cfg.lr as f64;
    for i in 0..param.len() {
        param[i] *= 1.0 - lr * cfg.weight_decay as f64;
        m[i] = b1 * m[i] + (1.0 - b1) * grad[i];
        v[i] = b2 * v[i] + (1.0 - b2) * grad[i] * grad[i];
        let denom = v[i].sqrt() / bc2.sqrt() + cfg.eps as f64;
        param[i] -= lr / bc1 * m[i] / denom;
    }
}

/// The factor clip_grad_norm_ multiplies every gradient by.
pub fn clip_coefficient(total_norm: f64, max_norm: f64) -> f64 {
    (max_norm / (total_norm + 1e-6)).min(1.0)
}
