//! Training augmentation: random resize by a scale in [0.85, 1.15] (image bilinear, depth nearest
//! neighbour so no depth is invented between surfaces; the focal length scales with the image),
//! a random crop, and a random horizontal flip; or none of it (`Augment::none`): the centre crop
//! of the image as it is, for a parity check against another implementation or pre-cropped data.

use crate::io::depth_files::DepthMap;
use crate::io::image::RgbImage;
use crate::rng::Rng;

#[derive(Clone, Copy, Debug)]
pub struct Augment {
    pub scale_min: f64,
    pub scale_max: f64,
    /// Crop height and width (each at most the scaled image's, rounded down to the patch).
    pub crop: (usize, usize),
    pub flip: bool,
    pub patch: usize,
    /// Where the crop lies: drawn at random, or in the centre (no draw).
    pub random_crop: bool,
}

impl Default for Augment {
    fn default() -> Augment {
        Augment { scale_min: 0.85, scale_max: 1.15, crop: (518, 518), flip: true, patch: 14, random_crop: true }
    }
}

/// One augmented training sample.
pub struct Augmented {
    pub image: RgbImage,
    pub sparse: DepthMap,
    pub dense: Option<DepthMap>,
    pub focal: f64,
}

fn bilinear(img: &RgbImage, w: usize, h: usize) -> RgbImage {
    let mut data = vec![0f32; w * h * 3];
    let (sx, sy) = (img.width as f64 / w as f64, img.height as f64 / h as f64);
    for y in 0..h {
        let fy = ((y as f64 + 0.5) * sy - 0.5).clamp(0.0, (img.height - 1) as f64);
        let (y0, ty) = (fy.floor() as usize, fy - fy.floor());
        let y1 = (y0 + 1).min(img.height - 1);
        for x in 0..w {
            let fx = ((x as f64 + 0.5) * sx - 0.5).clamp(0.0, (img.width - 1) as f64);
            let (x0, tx) = (fx.floor() as usize, fx - fx.floor());
            let x1 = (x0 + 1).min(img.width - 1);
            for c in 0..3 {
                let p = |xx: usize, yy: usize| img.data[(yy * img.width + xx) * 3 + c] as f64;
                let top = p(x0, y0) * (1.0 - tx) + p(x1, y0) * tx;
                let bot = p(x0, y1) * (1.0 - tx) + p(x1, y1) * tx;
                data[(y * w + x) * 3 + c] = (top * (1.0 - ty) + bot * ty) as f32;
            }
        }
    }
    RgbImage { width: w, height: h, data }
}

fn nearest(d: &DepthMap, w: usize, h: usize) -> DepthMap {
    let mut data = vec![0f32; w * h];
    for y in 0..h {
        let sy = ((y as f64 + 0.5) * d.height as f64 / h as f64) as usize;
        for x in 0..w {
            let sx = ((x as f64 + 0.5) * d.width as f64 / w as f64) as usize;
            data[y * w + x] = d.data[sy.min(d.height - 1) * d.width + sx.min(d.width - 1)];
        }
    }
    DepthMap { width: w, height: h, data }
}

fn crop_flip_image(img: &RgbImage, x0: usize, y0: usize, w: usize, h: usize, flip: bool) -> RgbImage {
    let mut data = Vec::with_capacity(w * h * 3);
    for y in y0..y0 + h {
        for i in 0..w {
            let x = if flip { x0 + w - 1 - i } else { x0 + i };
            data.extend_from_slice(&img.data[(y * img.width + x) * 3..(y * img.width + x) * 3 + 3]);
        }
    }
    RgbImage { width: w, height: h, data }
}

fn crop_flip_depth(d: &DepthMap, x0: usize, y0: usize, w: usize, h: usize, flip: bool) -> DepthMap {
    let mut data = Vec::with_capacity(w * h);
    for y in y0..y0 + h {
        for i in 0..w {
            let x = if flip { x0 + w - 1 - i } else { x0 + i };
            data.push(d.data[y * d.width + x]);
        }
    }
    DepthMap { width: w, height: h, data }
}

impl Augment {
    /// The paper's augmentation with a crop of `crop` (height, width).
    pub fn paper(crop: (usize, usize)) -> Augment {
        Augment { crop, ..Default::default() }
    }

    /// No augmentation: no resize, no flip, the centre crop of `crop` (the whole image when the
    /// crop is its size). An image smaller than the crop is refused, not resized.
    pub fn none(crop: (usize, usize)) -> Augment {
        Augment { scale_min: 1.0, scale_max: 1.0, crop, flip: false, patch: 14, random_crop: false }
    }

    /// Augments one sample (image, sparse, dense of one size) with draws from `rng`.
    pub fn apply(
        &self,
        rng: &mut Rng,
        image: &RgbImage,
        sparse: &DepthMap,
        dense: Option<&DepthMap>,
        focal: f64,
    ) -> anyhow::Result<Augmented> {
        let fixed = self.scale_min == 1.0 && self.scale_max == 1.0 && !self.random_crop;
        if fixed && (image.height < self.crop.0 || image.width < self.crop.1) {
            anyhow::bail!(
                "the image is {}x{}, smaller than the {}x{} crop (without augmentation it is not resized)",
                image.height,
                image.width,
                self.crop.0,
                self.crop.1
            );
        }
        let s = self.scale_min + (self.scale_max - self.scale_min) * rng.uniform();
        // Never smaller than the crop: every sample of a batch comes out at the crop's size.
        let s = s.max(self.crop.0 as f64 / image.height as f64).max(self.crop.1 as f64 / image.width as f64);
        let (w, h) = (
            ((image.width as f64 * s).round() as usize).max(self.patch),
            ((image.height as f64 * s).round() as usize).max(self.patch),
        );
        // The focal length follows the image's actual horizontal scale.
        let focal = focal * w as f64 / image.width as f64;
        let img = bilinear(image, w, h);
        let sp = nearest(sparse, w, h);
        let de = dense.map(|d| nearest(d, w, h));
        let ch = (self.crop.0.min(h) / self.patch).max(1) * self.patch;
        let cw = (self.crop.1.min(w) / self.patch).max(1) * self.patch;
        let (ch, cw) = (ch.min(h), cw.min(w));
        let (y0, x0) = if self.random_crop {
            (((h - ch) as f64 * rng.uniform()) as usize, ((w - cw) as f64 * rng.uniform()) as usize)
        } else {
            ((h - ch) / 2, (w - cw) / 2)
        };
        let flip = self.flip && rng.uniform() < 0.5;
        Ok(Augmented {
            image: crop_flip_image(&img, x0, y0, cw, ch, flip),
            sparse: crop_flip_depth(&sp, x0, y0, cw, ch, flip),
            dense: de.map(|d| crop_flip_depth(&d, x0, y0, cw, ch, flip)),
            focal,
        })
    }
}
