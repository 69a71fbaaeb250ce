//! CPU twins of shaders/conv2d.wgsl and shaders/conv_transpose2d.wgsl (channels last, weights
//! [KH, KW, Cin, Cout]).

#[derive(Clone, Copy, Debug)]
pub struct ConvDims {
    pub batch: usize,
    pub in_h: usize,
    pub in_w: usize,
    pub cin: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ConvDims {
    pub fn out_h(&self) -> usize {
        (self.in_h + 2 * self.pad - self.kh) / self.stride + 1
    }
    pub fn out_w(&self) -> usize {
        (self.in_w + 2 * self.pad - self.kw) / self.stride + 1
    }
    /// Calls f(x index, weight index, y index) for every multiply-add of the convolution.
    fn each(&self, mut f: impl FnMut(usize, usize, usize)) {
        let (oh, ow) = (self.out_h(), self.out_w());
        for b in 0..self.batch {
            for oy in 0..oh {
                for ox in 0..ow {
                    for ky in 0..self.kh {
                        let iy = (oy * self.stride + ky) as isize - self.pad as isize;
                        if iy < 0 || iy >= self.in_h as isize {
                            continue;
                        }
                        for kx in 0..self.kw {
                            let ix = (ox * self.stride + kx) as isize - self.pad as isize;
                            if ix < 0 || ix >= self.in_w as isize {
                                continue;
                            }
                            for ci in 0..self.cin {
                                let xi = ((b * self.in_h + iy as usize) * self.in_w + ix as usize) * self.cin + ci;
                                for co in 0..self.cout {
                                    let wi = ((ky * self.kw + kx) * self.cin + ci) * self.cout + co;
                                    let yi = ((b * oh + oy) * ow + ox) * self.cout + co;
                                    f(xi, wi, yi);
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

pub fn conv2d_forward(d: &ConvDims, x: &[f64], w: &[f64], bias: Option<&[f64]>) -> Vec<f64> {
    let n = d.batch * d.out_h() * d.out_w() * d.cout;
    let mut y: Vec<f64> = (0..n).map(|i| bias.map_or(0.0, |b| b[i % d.cout])).collect();
    d.each(|xi, wi, yi| y[yi] += x[xi] * w[wi]);
    y
}

/// Returns (dx, dweight, dbias).
pub fn conv2d_backward(d: &ConvDims, x: &[f64], w: &[f64], dy: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut dx = vec![0.0; x.len()];
    let mut dw = vec![0.0; w.len()];
    d.each(|xi, wi, yi| {
        dx[xi] += dy[yi] * w[wi];
        dw[wi] += dy[yi] * x[xi];
    });
    let mut db = vec![0.0; d.cout];
    for (i, g) in dy.iter().enumerate() {
        db[i % d.cout] += g;
    }
    (dx, dw, db)
}

/// Transposed conv with kernel == stride == k: x [B, H, W, Cin], w [Cin, k, k, Cout].
pub fn conv_transpose2d_forward(
    b: usize,
    h: usize,
    wd: usize,
    cin: usize,
    cout: usize,
    k: usize,
    x: &[f64],
    w: &[f64],
    bias: Option<&[f64]>,
) -> Vec<f64> {
    let (oh, ow) = (h * k, wd * k);
    let mut y = vec![0.0; b * oh * ow * cout];
    for bi in 0..b {
        for oy in 0..oh {
            for ox in 0..ow {
                let (iy, ix, ky, kx) = (oy / k, ox / k, oy % k, ox % k);
                for co in 0..cout {
                    let mut acc = bias.map_or(0.0, |bb| bb[co]);
                    for ci in 0..cin {
                        acc += x[((bi * h + iy) * wd + ix) * cin + ci] * w[((ci * k + ky) * k + kx) * cout + co];
                    }
                    y[((bi * oh + oy) * ow + ox) * cout + co] = acc;
                }
            }
        }
    }
    y
}

/// Returns (dx, dweight, dbias).
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d_backward(
    b: usize,
    h: usize,
    wd: usize,
    cin: usize,
    cout: usize,
    k: usize,
    x: &[f64],
    w: &[f64],
    dy: &[f64],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (oh, ow) = (h * k, wd * k);
    let mut dx = vec![0.0; x.len()];
    let mut dw = vec![0.0; w.len()];
    let mut db = vec![0.0; cout];
    for bi in 0..b {
        for oy in 0..oh {
            for ox in 0..ow {
                let (iy, ix, ky, kx) = (oy / k, ox / k, oy % k, ox % k);
                for co in 0..cout {
                    let g = dy[((bi * oh + oy) * ow + ox) * cout + co];
                    db[co] += g;
                    for ci in 0..cin {
                        let xi = ((bi * h + iy) * wd + ix) * cin + ci;
                        let wi = ((ci * k + ky) * k + kx) * cout + co;
                        dx[xi] += g * w[wi];
                        dw[wi] += g * x[xi];
                    }
                }
            }
        }
    }
    (dx, dw, db)
}

/// shaders/conv2d.wgsl `conv2d_dilate`: dy [B, H, W, C] at (stride*y, stride*x) of a
/// [B, out_h, out_w, C] grid of zeros.
pub fn conv2d_dilate(
    dy: &[f64],
    (b, h, w, c): (usize, usize, usize, usize),
    stride: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f64> {
    let mut out = vec![0.0; b * out_h * out_w * c];
    for bi in 0..b {
        for y in 0..h {
            for x in 0..w {
                let (oy, ox) = (y * stride, x * stride);
                if oy >= out_h || ox >= out_w {
                    continue;
                }
                for ci in 0..c {
                    out[((bi * out_h + oy) * out_w + ox) * c + ci] = dy[((bi * h + y) * w + x) * c + ci];
                }
            }
        }
    }
    out
}
