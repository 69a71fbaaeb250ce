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

/// Whether a file's EXIF orientation is applied when it is read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Orientation {
    /// The pixels the way a viewer shows them (the EXIF orientation applied), as OpenCV's
    /// `imread`, which Depth Anything V2's `run.py` uses: a portrait phone photo comes out upright.
    #[default]
    AsShown,
    /// The pixels as stored in the file (`--ignore-orientation`).
    AsStored,
}

/// Reads a PNG or JPEG the way a viewer shows it (`Orientation::AsShown`).
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    load_rgb_oriented(path, Orientation::AsShown)
}

/// Reads a PNG or JPEG: 8- or 16-bit, grey, grey+alpha, RGB or RGBA (alpha is dropped, grey is
/// replicated, 16-bit keeps its precision), with its EXIF orientation applied or not.
pub fn load_rgb_oriented(path: &Path, orientation: Orientation) -> Result<RgbImage> {
    use image::ImageDecoder;
    let reader = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?;
    if reader.format().is_none() {
        bail!("{}: not a PNG or JPEG image", path.display());
    }
    let decode_error = |e: image::ImageError| anyhow::anyhow!("{}: cannot decode the image ({e})", path.display());
    let mut decoder = reader.into_decoder().map_err(decode_error)?;
    // A malformed EXIF block reads as no orientation (as OpenCV), a failed read is an error.
    let transform = match orientation {
        Orientation::AsShown => decoder.orientation().map_err(|e| {
            anyhow::anyhow!(
                "{}: cannot read the image's EXIF orientation ({e}); --ignore-orientation reads the pixels as stored",
                path.display()
            )
        })?,
        Orientation::AsStored => image::metadata::Orientation::NoTransforms,
    };
    let mut img = image::DynamicImage::from_decoder(decoder).map_err(decode_error)?;
    img.apply_orientation(transform);
    let (width, height) = (img.width() as usize, img.height() as usize);
    if width == 0 || height == 0 {
        bail!("{}: the image is empty", path.display());
    }
    let rgb = img.to_rgb32f();
    Ok(RgbImage { width, height, data: rgb.into_raw() })
}
