//! KITTI Velodyne scans: N x 4 little-endian f32 (x, y, z, reflectance), N from the file size.

use std::path::Path;

use anyhow::{bail, Context, Result};

/// Points (x, y, z, reflectance) in the sensor frame (x forward, y left, z up).
pub fn read_bin(path: &Path) -> Result<Vec<[f32; 4]>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    if !bytes.len().is_multiple_of(16) {
        bail!(
            "{}: {} bytes is not a whole number of points (16 bytes each: x, y, z, reflectance as f32); \
             the file is truncated or not a Velodyne scan",
            path.display(),
            bytes.len()
        );
    }
    let points: Vec<[f32; 4]> = bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8), f(12)]
        })
        .collect();
    if let Some(i) = points.iter().position(|p| p[..3].iter().any(|v| !v.is_finite())) {
        bail!("{}: point {i} has a non-finite coordinate", path.display());
    }
    Ok(points)
}

pub fn bin_bytes(points: &[[f32; 4]]) -> Vec<u8> {
    points.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect()
}

/// Writes a scan atomically.
pub fn write_bin(path: &Path, points: &[[f32; 4]]) -> Result<()> {
    crate::io::write_atomic(path, &bin_bytes(points))
}
