//! CPU twin of shaders/attention.wgsl: plain softmax(q k^T * scale) v per head, with the full
//! score matrix (fine on the CPU at test sizes).

pub struct Dims {
    pub batch: usize,
    pub tokens: usize,
    pub heads: usize,
    pub head_dim: usize,
}

impl Dims {
    fn d(&self) -> usize {
        self.heads * self.head_dim
    }
    fn qkv(&self, b: usize, t: usize, sec: usize, h: usize, e: usize) -> usize {
        (b * self.tokens + t) * 3 * self.d() + sec * self.d() + h * self.head_dim + e
    }
    fn out(&self, b: usize, t: usize, h: usize, e: usize) -> usize {
        (b * self.tokens + t) * self.d() + h * self.head_dim + e
    }
    /// Softmax probabilities P[i][j] for one (batch, head).
    fn probs(&self, qkv: &[f64], b: usize, h: usize) -> Vec<Vec<f64>> {
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        (0..self.tokens)
            .map(|i| {
                let s: Vec<f64> = (0..self.tokens)
                    .map(|j| {
                        (0..self.head_dim)
                            .map(|e| qkv[self.qkv(b, i, 0, h, e)] * qkv[self.qkv(b, j, 1, h, e)])
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s.iter().map(|v| (v - m).exp()).sum();
                s.iter().map(|v| (v - m).exp() / z).collect()
            })
            .collect()
    }
}

/// out [B, N, H*hd] from qkv [B, N, 3*H*hd].
pub fn attention_forward(d: &Dims, qkv: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; d.batch * d.tokens * d.d()];
    for b in 0..d.batch {
        for h in 0..d.heads {
            let p = d.probs(qkv, b, h);
            for i in 0..d.tokens {
                for e in 0..d.head_dim {
                    out[d.out(b, i, h, e)] = (0..d.tokens).map(|j| p[i][j] * qkv[d.qkv(b, j, 2, h, e)]).sum();
                }
            }
        }
    }
    out
}

/// dqkv from dout.
pub fn attention_backward(d: &Dims, qkv: &[f64], dout: &[f64]) -> Vec<f64> {
    let scale = 1.0 / (d.head_dim as f64).sqrt();
    let mut dqkv = vec![0.0; qkv.len()];
    for b in 0..d.batch {
        for h in 0..d.heads {
            let p = d.probs(qkv, b, h);
            for i in 0..d.tokens {
                // dP_ij = dO_i . v_j; dS_ij = P_ij (dP_ij - sum_k P_ik dP_ik)
                let dp: Vec<f64> = (0..d.tokens)
                    .map(|j| (0..d.head_dim).map(|e| dout[d.out(b, i, h, e)] * qkv[d.qkv(b, j, 2, h, e)]).sum())
                    .collect();
                let row: f64 = (0..d.tokens).map(|j| p[i][j] * dp[j]).sum();
                for j in 0..d.tokens {
                    let ds = p[i][j] * (dp[j] - row) * scale;
                    for e in 0..d.head_dim {
                        dqkv[d.qkv(b, i, 0, h, e)] += ds * qkv[d.qkv(b, j, 1, h, e)];
                        dqkv[d.qkv(b, j, 1, h, e)] += ds * qkv[d.qkv(b, i, 0, h, e)];
                        dqkv[d.qkv(b, j, 2, h, e)] += p[i][j] * dout[d.out(b, i, h, e)];
                    }
                }
            }
        }
    }
    dqkv
}
