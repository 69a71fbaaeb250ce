//! Depth maps on disk, by extension: `.npy` (float32 (H, W), metres), `.png` (uint16, metres x 256,
//! 0 = invalid: the KITTI convention), `.pfm` (float32, bottom row first) and `.ply` (a coloured
//! point cloud). Every writer goes through `write_atomic`.

use std::path::Path;

use anyhow::{bail, Context, Result};
use image::ImageEncoder;

use super::write_atomic;

/// A float image (h x w, row-major), depth in metres unless said otherwise.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthFormat {
    Npy,
    Png16,
    Pfm,
    Ply,
}

impl DepthFormat {
    pub const EXTENSIONS: &'static str = ".npy, .png, .pfm or .ply";

    pub fn from_path(path: &Path) -> Result<DepthFormat> {
        match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() {
            Some("npy") => Ok(DepthFormat::Npy),
            Some("png") => Ok(DepthFormat::Png16),
            Some("pfm") => Ok(DepthFormat::Pfm),
            Some("ply") => Ok(DepthFormat::Ply),
            _ => bail!("{}: unknown output format; the extension must be {}", path.display(), Self::EXTENSIONS),
        }
    }
    pub fn from_name(name: &str) -> Result<DepthFormat> {
        DepthFormat::from_path(Path::new(&format!("x.{name}")))
    }
    pub fn extension(self) -> &'static str {
        match self {
            DepthFormat::Npy => "npy",
            DepthFormat::Png16 => "png",
            DepthFormat::Pfm => "pfm",
            DepthFormat::Ply => "ply",
        }
    }
}

/// NumPy `.npy` version 1.0, '<f4', C order, shape (H, W).
pub fn npy_bytes(d: &DepthMap) -> Vec<u8> {
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}", d.height, d.width);
    // Magic (6) + version (2) + length (2) + header + '\n' is a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + d.data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in &d.data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

pub fn read_npy(path: &Path) -> Result<DepthMap> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let bad = |why: &str| anyhow::anyhow!("{}: not a float32 2-D .npy file ({why})", path.display());
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("no NumPy magic"));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        2 | 3 => return Err(bad("truncated header")),
        _ => return Err(bad("unknown version")),
    };
    let header = std::str::from_utf8(bytes.get(start..start + hlen).ok_or_else(|| bad("truncated header"))?)
        .map_err(|_| bad("header is not text"))?;
    if !header.contains("'<f4'") || header.contains("'fortran_order': True") {
        return Err(bad("only little-endian float32 in C order is read"));
    }
    let shape = header.split("'shape':").nth(1).and_then(|s| s.split('(').nth(1)).and_then(|s| s.split(')').next());
    let dims: Vec<usize> = shape
        .ok_or_else(|| bad("no shape"))?
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse::<usize>().map_err(|_| bad("bad shape")))
        .collect::<Result<_>>()?;
    let (height, width) = match dims[..] {
        [h, w] => (h, w),
        [h, w, 1] => (h, w),
        _ => return Err(bad("the shape is not (H, W)")),
    };
    let body = &bytes[start + hlen..];
    // A shape whose byte count overflows cannot match any file.
    if Some(body.len()) != height.checked_mul(width).and_then(|n| n.checked_mul(4)) {
        return Err(bad(&format!("{} data bytes for shape ({height}, {width})", body.len())));
    }
    let data = body.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok(DepthMap { width, height, data })
}

/// Encodes a PNG in memory and writes it atomically. 16-bit samples are native-endian u16 bytes.
pub fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    color: image::ExtendedColorType,
    bytes: &[u8],
) -> Result<()> {
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(bytes, width as u32, height as u32, color)
        .with_context(|| format!("cannot encode {}", path.display()))?;
    write_atomic(path, &buf)
}

/// KITTI depth PNG: uint16, value = round(metres x 256), 0 = invalid; depths past 255.996 m are
/// clamped to the largest code. Returns how many pixels were clamped.
pub fn write_png16(path: &Path, d: &DepthMap) -> Result<usize> {
    let mut clamped = 0;
    let codes: Vec<u16> = d
        .data
        .iter()
        .map(|&v| {
            if !(v.is_finite() && v > 0.0) {
                return 0;
            }
            let c = (v as f64 * 256.0).round();
            if c > 65535.0 {
                clamped += 1;
            }
            c.clamp(1.0, 65535.0) as u16
        })
        .collect();
    write_png(path, d.width, d.height, image::ExtendedColorType::L16, bytemuck::cast_slice(&codes))?;
    Ok(clamped)
}

/// Reads a KITTI uint16 depth PNG into metres (0 stays 0: invalid).
pub fn read_png16(path: &Path) -> Result<DepthMap> {
    // Bounded as every image odgpu reads is (a header may claim any size).
    let decoder = super::image::open_decoder(path)?;
    let img = image::DynamicImage::from_decoder(decoder)
        .map_err(|e| anyhow::anyhow!("{}: cannot decode the PNG ({e})", path.display()))?;
    let image::DynamicImage::ImageLuma16(g) = img else {
        bail!("{}: a depth PNG must be single-channel 16-bit (KITTI format), got {:?}", path.display(), img.color());
    };
    let (w, h) = (g.width() as usize, g.height() as usize);
    Ok(DepthMap { width: w, height: h, data: g.into_raw().iter().map(|&c| c as f32 / 256.0).collect() })
}

/// Portable float map, greyscale, little-endian (scale -1), rows bottom to top.
pub fn pfm_bytes(d: &DepthMap) -> Vec<u8> {
    let mut out = format!("Pf\n{} {}\n-1.0\n", d.width, d.height).into_bytes();
    for y in (0..d.height).rev() {
        for v in &d.data[y * d.width..(y + 1) * d.width] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

pub fn read_pfm(path: &Path) -> Result<DepthMap> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let bad = |why: &str| anyhow::anyhow!("{}: not a greyscale PFM file ({why})", path.display());
    let mut fields = Vec::new();
    let mut pos = 0;
    while fields.len() < 4 {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos {
            return Err(bad("truncated header"));
        }
        fields.push(String::from_utf8_lossy(&bytes[start..pos]).to_string());
    }
    pos += 1;
    if fields[0] != "Pf" {
        return Err(bad("the magic is not Pf"));
    }
    let w: usize = fields[1].parse().map_err(|_| bad("bad width"))?;
    let h: usize = fields[2].parse().map_err(|_| bad("bad height"))?;
    let scale: f64 = fields[3].parse().map_err(|_| bad("bad scale"))?;
    let body = bytes.get(pos..).unwrap_or(&[]);
    if Some(body.len()) != w.checked_mul(h).and_then(|n| n.checked_mul(4)) {
        return Err(bad(&format!("{} data bytes for {w}x{h}", body.len())));
    }
    let read = |c: &[u8]| {
        let a = [c[0], c[1], c[2], c[3]];
        if scale < 0.0 {
            f32::from_le_bytes(a)
        } else {
            f32::from_be_bytes(a)
        }
    };
    let mut data = vec![0f32; w * h];
    for (i, c) in body.chunks_exact(4).enumerate() {
        let (row, x) = (i / w, i % w);
        data[(h - 1 - row) * w + x] = read(c);
    }
    Ok(DepthMap { width: w, height: h, data })
}

/// Pinhole intrinsics at the depth map's resolution.
#[derive(Clone, Copy, Debug)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// A binary little-endian PLY: one vertex per valid pixel, x right, y down, z forward (the camera
/// frame), coloured by `rgb` (interleaved [0, 1], same size as the depth).
pub fn ply_bytes(d: &DepthMap, k: &Intrinsics, rgb: &[f32]) -> Vec<u8> {
    let valid = d.data.iter().filter(|v| v.is_finite() && **v > 0.0).count();
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment odgpu depth, camera frame (x right, y down, z forward), metres\n\
         element vertex {valid}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    .into_bytes();
    for y in 0..d.height {
        for x in 0..d.width {
            let i = y * d.width + x;
            let z = d.data[i];
            if !(z.is_finite() && z > 0.0) {
                continue;
            }
            let px = ((x as f64 - k.cx) * z as f64 / k.fx) as f32;
            let py = ((y as f64 - k.cy) * z as f64 / k.fy) as f32;
            for v in [px, py, z] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            for c in 0..3 {
                out.push((rgb[i * 3 + c].clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
    }
    out
}

/// Reads a depth (or disparity) map in any of the map formats, by its extension: .png (uint16 x
/// 256), .npy (float32) or .pfm.
pub fn read_depth_map(path: &Path) -> Result<DepthMap> {
    match DepthFormat::from_path(path)? {
        DepthFormat::Png16 => read_png16(path),
        DepthFormat::Npy => read_npy(path),
        DepthFormat::Pfm => read_pfm(path),
        DepthFormat::Ply => bail!("{}: a point cloud, not a depth map (.png, .npy, .pfm)", path.display()),
    }
}

/// Writes a depth (or disparity) map as `format` (atomically); a point cloud is refused, since
/// it needs the camera (`infer` writes those).
pub fn write_depth_map(path: &Path, d: &DepthMap, format: DepthFormat) -> Result<()> {
    match format {
        DepthFormat::Png16 => write_png16(path, d).map(|_| ()),
        DepthFormat::Npy => write_npy(path, d),
        DepthFormat::Pfm => write_pfm(path, d),
        DepthFormat::Ply => bail!("{}: this writes depth maps (.png, .npy, .pfm), not point clouds", path.display()),
    }
}

pub fn write_npy(path: &Path, d: &DepthMap) -> Result<()> {
    write_atomic(path, &npy_bytes(d))
}

pub fn write_pfm(path: &Path, d: &DepthMap) -> Result<()> {
    write_atomic(path, &pfm_bytes(d))
}
