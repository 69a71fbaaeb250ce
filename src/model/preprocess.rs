//! Images in and out of the network, as the original Depth Anything V2 `image2tensor` does it:
//! RGB in [0, 1], the "lower bound" resize to multiples of 14 with OpenCV's bicubic, ImageNet
//! normalisation, channels first.

use crate::io::image::RgbImage;

pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// The network input size for an h x w image: the original "lower bound" rule. scale =
/// max(size/h, size/w); each side is v*scale rounded (half to even) to a multiple of `multiple`,
/// or rounded up when that falls below `size`.
pub fn network_size(h: usize, w: usize, size: usize, multiple: usize) -> (usize, usize) {
    let scale = (size as f64 / h as f64).max(size as f64 / w as f64);
    let side = |v: usize| {
        let x = v as f64 * scale;
        let m = multiple as f64;
        let mut y = (x / m).round_ties_even() * m;
        if y < size as f64 {
            y = (x / m).ceil() * m;
        }
        y as usize
    };
    (side(h), side(w))
}

/// Cubic convolution weights (A = -0.75) for a fractional offset t in [0, 1), taps -1..=2.
fn cubic_weights(t: f64) -> [f64; 4] {
    const A: f64 = -0.75;
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Source taps and weights of one axis: OpenCV's INTER_CUBIC (half-pixel centres, edge clamp).
fn axis_taps(n_in: usize, n_out: usize) -> Vec<([usize; 4], [f64; 4])> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let src = (o as f64 + 0.5) * scale - 0.5;
            let f = src.floor();
            let w = cubic_weights(src - f);
            let mut ix = [0; 4];
            for (k, v) in ix.iter_mut().enumerate() {
                *v = (f as i64 - 1 + k as i64).clamp(0, n_in as i64 - 1) as usize;
            }
            (ix, w)
        })
        .collect()
}

/// Bicubic resize of an interleaved image with `c` channels, separable (rows then columns).
pub fn resize_bicubic(data: &[f32], h: usize, w: usize, c: usize, out_h: usize, out_w: usize) -> Vec<f32> {
    let xs = axis_taps(w, out_w);
    let ys = axis_taps(h, out_h);
    let mut tmp = vec![0f64; h * out_w * c];
    for y in 0..h {
        for (ox, (ix, wx)) in xs.iter().enumerate() {
            for ch in 0..c {
                let mut acc = 0.0;
                for k in 0..4 {
                    acc += wx[k] * data[(y * w + ix[k]) * c + ch] as f64;
                }
                tmp[(y * out_w + ox) * c + ch] = acc;
            }
        }
    }
    let mut out = vec![0f32; out_h * out_w * c];
    for (oy, (iy, wy)) in ys.iter().enumerate() {
        for ox in 0..out_w {
            for ch in 0..c {
                let mut acc = 0.0;
                for k in 0..4 {
                    acc += wy[k] * tmp[(iy[k] * out_w + ox) * c + ch];
                }
                out[(oy * out_w + ox) * c + ch] = acc as f32;
            }
        }
    }
    out
}

/// The network input [1, 3, H, W] for `img` and its (H, W).
pub fn image_to_tensor(img: &RgbImage, input_size: usize, patch: usize) -> (Vec<f32>, usize, usize) {
    let (h, w) = network_size(img.height, img.width, input_size, patch);
    let resized = resize_bicubic(&img.data, img.height, img.width, 3, h, w);
    (normalise_chw(&resized, h * w), h, w)
}

/// Interleaved RGB in [0, 1] (`pixels` of them) -> ImageNet-normalised, channels first [3, pixels].
pub fn normalise_chw(rgb: &[f32], pixels: usize) -> Vec<f32> {
    let mut out = vec![0f32; 3 * pixels];
    for i in 0..pixels {
        for c in 0..3 {
            out[c * pixels + i] = ((rgb[i * 3 + c] as f64 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]) as f32;
        }
    }
    out
}
