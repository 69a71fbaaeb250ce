//! CPU twins of shaders/tokens.wgsl.

/// image [B, C, H, W] -> patches [B, (H/P)*(W/P), C*P*P].
pub fn patchify_forward(dims: [usize; 4], image: &[f64], p: usize) -> Vec<f64> {
    let [b, c, h, w] = dims;
    let (ph, pw) = (h / p, w / p);
    let mut out = Vec::with_capacity(image.len());
    for bi in 0..b {
        for ty in 0..ph {
            for tx in 0..pw {
                for ch in 0..c {
                    for ky in 0..p {
                        for kx in 0..p {
                            out.push(image[((bi * c + ch) * h + ty * p + ky) * w + tx * p + kx]);
                        }
                    }
                }
            }
        }
    }
    out
}

/// The inverse permutation (patches do not overlap).
pub fn patchify_backward(dims: [usize; 4], dpatches: &[f64], p: usize) -> Vec<f64> {
    let [b, c, h, w] = dims;
    let mut index = vec![0usize; dpatches.len()];
    let ids: Vec<f64> = (0..dpatches.len()).map(|i| i as f64).collect();
    for (i, v) in patchify_forward([b, c, h, w], &ids, p).iter().enumerate() {
        index[*v as usize] = i;
    }
    index.iter().map(|&i| dpatches[i]).collect()
}

pub fn slice_rows_forward(b: usize, rows: usize, c: usize, x: &[f64], start: usize, len: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(b * len * c);
    for bi in 0..b {
        out.extend_from_slice(&x[(bi * rows + start) * c..(bi * rows + start + len) * c]);
    }
    out
}

pub fn slice_rows_backward(b: usize, rows: usize, c: usize, dy: &[f64], start: usize, len: usize) -> Vec<f64> {
    let mut dx = vec![0.0; b * rows * c];
    for bi in 0..b {
        dx[(bi * rows + start) * c..(bi * rows + start + len) * c]
            .copy_from_slice(&dy[bi * len * c..(bi + 1) * len * c]);
    }
    dx
}

/// a [ba, ra, c] (ba = 1 broadcasts), b [bb, rb, c] -> [bb, ra + rb, c].
pub fn concat_rows_forward(ba: usize, ra: usize, a: &[f64], bb: usize, rb: usize, b: &[f64], c: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(bb * (ra + rb) * c);
    for bi in 0..bb {
        let ai = if ba == 1 { 0 } else { bi };
        out.extend_from_slice(&a[ai * ra * c..(ai + 1) * ra * c]);
        out.extend_from_slice(&b[bi * rb * c..(bi + 1) * rb * c]);
    }
    out
}
