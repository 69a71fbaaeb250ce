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

/// The largest image odgpu decodes, in pixels: 100 megapixels, above any camera a robot or a
/// phone carries (a 100 MP medium-format sensor is 11648 x 8736). The decoded file then takes at
/// most 800 MB (RGBA, 16 bits a channel) and its f32 RGB copy 1.2 GB.
pub const MAX_IMAGE_PIXELS: u64 = 100_000_000;
/// The longest side odgpu decodes, in pixels (a panorama may be long and thin).
pub const MAX_IMAGE_SIDE: u32 = 65_535;
/// What one decoder may allocate beyond the image itself is bounded by `image`'s own limit; this
/// is that limit, the decoded image included: 100 MP of RGBA at 16 bits, and some room.
pub const MAX_DECODER_BYTES: u64 = 1 << 30;

/// Opens `path` for decoding with odgpu's limits set, after checking the size the file's header
/// claims against them. Every image odgpu reads goes through here: `image`'s decoders allocate
/// the whole output from the header's claim before reading a pixel (a 74-byte PNG can claim
/// 100000 x 100000, 30 GB of RGB), and `DynamicImage::from_decoder` checks no allocation limit.
pub fn open_decoder(path: &Path) -> Result<impl image::ImageDecoder + use<>> {
    use image::ImageDecoder;
    let mut reader = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?;
    if reader.format().is_none() {
        bail!("{}: not a PNG or JPEG image", path.display());
    }
    // The header is read without limits (no decoder allocates by the image's size before
    // read_image), so that a refusal can name the size claimed; the limits are set after it.
    reader.no_limits();
    let format = reader.format();
    let mut decoder = reader.into_decoder().map_err(|e| decode_error(path, e))?;
    let (w, h) = decoder.dimensions();
    check_size(path, w, h, decoder.total_bytes())?;
    let file_bytes = std::fs::metadata(path).with_context(|| format!("cannot read image {}", path.display()))?.len();
    let stored_bits = decoder.original_color_type().bits_per_pixel() as u64;
    check_can_hold(path, format, file_bytes, w, h, stored_bits)?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_DECODER_BYTES);
    decoder.set_limits(limits).map_err(|e| decode_error(path, e))?;
    Ok(decoder)
}

/// Refuses a claimed size over the limits, naming the file and the size.
pub fn check_size(path: &Path, width: u32, height: u32, decoded_bytes: u64) -> Result<()> {
    let pixels = width as u64 * height as u64;
    if width > MAX_IMAGE_SIDE
        || height > MAX_IMAGE_SIDE
        || pixels > MAX_IMAGE_PIXELS
        || decoded_bytes > MAX_DECODER_BYTES
    {
        return Err(too_large(path, (width, height)));
    }
    Ok(())
}

/// Deflate expands at most 1032 times (a run of one byte, 258 bytes per 2-bit code); a PNG's
/// stored stream is its pixels at their stored bit depth. This is that bound with some room.
pub const PNG_MAX_EXPANSION: u64 = 1100;
/// A baseline JPEG codes each 8x8 block in at least 2 bits (a DC difference and an end of
/// block), a progressive one its DC scan in at least 1 bit a block: 512 pixels a byte at best.
/// This is that bound with room to spare.
pub const JPEG_MAX_PIXELS_PER_BYTE: u64 = 1024;

/// Refuses a file too small to hold the pixels its header claims: truncated, or a decompression
/// bomb within the size limits (a 700-byte JPEG claiming 8197 x 7430, which the decoder fills
/// out to 61 megapixels: 5 s and 1.3 GB here before anything could fail). Such a file could
/// only decode to filler, never to the photo it claims.
pub fn check_can_hold(
    path: &Path,
    format: Option<image::ImageFormat>,
    file_bytes: u64,
    width: u32,
    height: u32,
    stored_bits_per_pixel: u64,
) -> Result<()> {
    let pixels = width as u64 * height as u64;
    let at_least = match format {
        Some(image::ImageFormat::Png) => (pixels * stored_bits_per_pixel / 8) / PNG_MAX_EXPANSION,
        Some(image::ImageFormat::Jpeg) => pixels / JPEG_MAX_PIXELS_PER_BYTE,
        _ => 0,
    };
    if file_bytes < at_least {
        bail!(
            "{}: truncated or a decompression bomb: {file_bytes} bytes cannot hold the {width} x {height} pixels \
             its header claims (such an image takes at least {at_least} bytes)",
            path.display()
        );
    }
    Ok(())
}

fn too_large(path: &Path, (w, h): (u32, u32)) -> anyhow::Error {
    let claim = format!("its header claims {w} x {h} pixels ({:.1} megapixels)", w as f64 * h as f64 / 1e6);
    anyhow::anyhow!(
        "{}: image too large: {claim}; odgpu reads images of at most {} megapixels and {MAX_IMAGE_SIDE} pixels a side",
        path.display(),
        MAX_IMAGE_PIXELS / 1_000_000
    )
}

fn decode_error(path: &Path, e: image::ImageError) -> anyhow::Error {
    anyhow::anyhow!("{}: cannot decode the image ({e})", path.display())
}

/// Reads a PNG or JPEG: 8- or 16-bit, grey, grey+alpha, RGB or RGBA (alpha is dropped, grey is
/// replicated, 16-bit keeps its precision), with its EXIF orientation applied or not. An image
/// over `MAX_IMAGE_PIXELS` or `MAX_IMAGE_SIDE` is refused before it is decoded.
pub fn load_rgb_oriented(path: &Path, orientation: Orientation) -> Result<RgbImage> {
    use image::ImageDecoder;
    let mut decoder = open_decoder(path)?;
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
    let mut img = image::DynamicImage::from_decoder(decoder).map_err(|e| decode_error(path, e))?;
    img.apply_orientation(transform);
    let (width, height) = (img.width() as usize, img.height() as usize);
    if width == 0 || height == 0 {
        bail!("{}: the image is empty", path.display());
    }
    let rgb = img.to_rgb32f();
    Ok(RgbImage { width, height, data: rgb.into_raw() })
}
