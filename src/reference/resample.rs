//! CPU twins of shaders/resample.wgsl (channels last), written from PyTorch's upsample kernels.
//! As in PyTorch for f32 tensors, source coordinates and tap weights are computed in f32 (the
//! scale first, then scale * dst); only the blend is in f64.

fn linear_taps(dst: usize, in_size: usize, out_size: usize, align_corners: bool) -> (usize, usize, f64) {
    let src: f32 = if align_corners {
        if out_size <= 1 {
            0.0
        } else {
            ((in_size - 1) as f32 / (out_size - 1) as f32) * dst as f32
        }
    } else {
        ((in_size as f32 / out_size as f32) * (dst as f32 + 0.5) - 0.5).max(0.0)
    };
    let i0 = (src.floor() as usize).min(in_size - 1);
    let i1 = (i0 + 1).min(in_size - 1);
    (i0, i1, (src - i0 as f32) as f64)
}

/// x [B, H, W, C] -> [B, OH, OW, C].
pub fn resize_bilinear_forward(dims: [usize; 4], x: &[f64], oh: usize, ow: usize, align_corners: bool) -> Vec<f64> {
    let [b, h, w, c] = dims;
    let mut y = vec![0.0; b * oh * ow * c];
    for bi in 0..b {
        for oy in 0..oh {
            let (y0, y1, ly) = linear_taps(oy, h, oh, align_corners);
            for ox in 0..ow {
                let (x0, x1, lx) = linear_taps(ox, w, ow, align_corners);
                for ch in 0..c {
                    let at = |yy: usize, xx: usize| x[((bi * h + yy) * w + xx) * c + ch];
                    let top = (1.0 - lx) * at(y0, x0) + lx * at(y0, x1);
                    let bot = (1.0 - lx) * at(y1, x0) + lx * at(y1, x1);
                    y[((bi * oh + oy) * ow + ox) * c + ch] = (1.0 - ly) * top + ly * bot;
                }
            }
        }
    }
    y
}

/// dx [B, H, W, C] from dy [B, OH, OW, C] (the scatter form of the forward).
pub fn resize_bilinear_backward(dims: [usize; 4], dy: &[f64], oh: usize, ow: usize, align_corners: bool) -> Vec<f64> {
    let [b, h, w, c] = dims;
    let mut dx = vec![0.0; b * h * w * c];
    for bi in 0..b {
        for oy in 0..oh {
            let (y0, y1, ly) = linear_taps(oy, h, oh, align_corners);
            for ox in 0..ow {
                let (x0, x1, lx) = linear_taps(ox, w, ow, align_corners);
                for ch in 0..c {
                    let g = dy[((bi * oh + oy) * ow + ox) * c + ch];
                    let mut add = |yy: usize, xx: usize, wt: f64| dx[((bi * h + yy) * w + xx) * c + ch] += wt * g;
                    add(y0, x0, (1.0 - ly) * (1.0 - lx));
                    add(y0, x1, (1.0 - ly) * lx);
                    add(y1, x0, ly * (1.0 - lx));
                    add(y1, x1, ly * lx);
                }
            }
        }
    }
    dx
}

fn cubic_weights(t: f32) -> [f64; 4] {
    let a = -0.75f32;
    let near = |x: f32| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
    [far(t + 1.0) as f64, near(t) as f64, near(1.0 - t) as f64, far(2.0 - t) as f64]
}

/// Bicubic, align_corners false, source = inv_scale * (dst + 0.5) - 0.5, taps clamped.
pub fn resize_bicubic_forward(dims: [usize; 4], x: &[f64], oh: usize, ow: usize, inv_h: f32, inv_w: f32) -> Vec<f64> {
    let [b, h, w, c] = dims;
    let mut y = vec![0.0; b * oh * ow * c];
    for bi in 0..b {
        for oy in 0..oh {
            let sy = inv_h * (oy as f32 + 0.5) - 0.5;
            let fy = sy.floor();
            let wy = cubic_weights(sy - fy);
            for ox in 0..ow {
                let sx = inv_w * (ox as f32 + 0.5) - 0.5;
                let fx = sx.floor();
                let wx = cubic_weights(sx - fx);
                for ch in 0..c {
                    let mut acc = 0.0;
                    for (j, wyj) in wy.iter().enumerate() {
                        let yy = (fy as isize - 1 + j as isize).clamp(0, h as isize - 1) as usize;
                        for (i, wxi) in wx.iter().enumerate() {
                            let xx = (fx as isize - 1 + i as isize).clamp(0, w as isize - 1) as usize;
                            acc += wyj * wxi * x[((bi * h + yy) * w + xx) * c + ch];
                        }
                    }
                    y[((bi * oh + oy) * ow + ox) * c + ch] = acc;
                }
            }
        }
    }
    y
}
