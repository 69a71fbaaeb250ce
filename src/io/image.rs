//! Images read from disk: RGB, interleaved, in [0, 1], whatever bit depth and channel count the
//! file had. The network's own preprocessing (resize, normalisation) is in `model::preprocess`.

use std::path::Path;

use anyhow::{bail, Context, Result};

/// An RGB image, interleaved, values in [0, 1].
#[derive(Clone, Debug)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl RgbImage {
    pub fn pixel(&self, x: usize, y: usize) -> [f32; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// Reads a PNG or JPEG: 8- or 16-bit, grey, grey+alpha, RGB or RGBA (alpha is dropped, grey is
/// replicated, 16-bit keeps its precision).
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    let reader = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?;
    if reader.format().is_none() {
        bail!("{}: not a PNG or JPEG image", path.display());
    }
    let img = reader.decode().map_err(|e| anyhow::anyhow!("{}: cannot decode the image ({e})", path.display()))?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    if width == 0 || height == 0 {
        bail!("{}: the image is empty", path.display());
    }
    let rgb = img.to_rgb32f();
    Ok(RgbImage { width, height, data: rgb.into_raw() })
}
