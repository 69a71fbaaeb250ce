//! Colour-mapped depth previews: near is warm, far is dark (inverse depth is mapped, as DAv2's
//! own visualisations do), with the range taken from robust percentiles.

use std::path::Path;

use anyhow::{bail, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Colormap {
    Turbo,
    Inferno,
}

impl std::str::FromStr for Colormap {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Colormap, String> {
        match s {
            "turbo" => Ok(Colormap::Turbo),
            "inferno" => Ok(Colormap::Inferno),
            _ => Err(format!("unknown colormap '{s}': choose turbo or inferno")),
        }
    }
}

/// Google's polynomial fit of Turbo (Mikhailov 2019, Apache-2.0).
fn turbo(t: f64) -> [f64; 3] {
    let t = t.clamp(0.0, 1.0);
    let (t2, t3, t4, t5) = (t * t, t * t * t, t.powi(4), t.powi(5));
    let r = 0.13572138 + 4.61539260 * t - 42.66032258 * t2 + 132.13108234 * t3 - 152.94239396 * t4 + 59.28637943 * t5;
    let g = 0.09140261 + 2.19418839 * t + 4.84296658 * t2 - 14.18503333 * t3 + 4.27729857 * t4 + 2.82956604 * t5;
    let b = 0.10667330 + 12.64194608 * t - 60.58204836 * t2 + 110.36276771 * t3 - 89.90310912 * t4 + 27.34824973 * t5;
    [r, g, b]
}

/// Matt Zucker's polynomial fit of matplotlib's inferno (CC0).
fn inferno(t: f64) -> [f64; 3] {
    const C: [[f64; 3]; 7] = [
        [0.0002189403691192265, 0.001651004631001012, -0.01948089843709184],
        [0.1065134194856116, 0.5639564367884091, 3.932712388889277],
        [11.60249308247187, -3.972853965665698, -15.9423941062914],
        [-41.70399613139459, 17.43639888205313, 44.35414519872813],
        [77.162935699427, -33.40235894210092, -81.80730925738993],
        [-71.31942824499214, 32.62606426397723, 73.20951985803202],
        [25.13112622477341, -12.24266895238567, -23.07032500287172],
    ];
    let t = t.clamp(0.0, 1.0);
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let mut acc = 0.0;
        for k in (0..7).rev() {
            acc = acc * t + C[k][c];
        }
        *o = acc;
    }
    out
}

impl Colormap {
    pub fn rgb(self, t: f64) -> [u8; 3] {
        let c = match self {
            Colormap::Turbo => turbo(t),
            Colormap::Inferno => inferno(t),
        };
        c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
    }
}

/// An RGB preview of `depth` (h x w; values <= 0 or not finite are invalid and drawn black).
pub fn colorize(depth: &[f32], width: usize, height: usize, map: Colormap) -> Result<Vec<u8>> {
    if depth.len() != width * height {
        bail!("colorize: {} values for a {width}x{height} image", depth.len());
    }
    let mut inv: Vec<f64> = depth.iter().filter(|d| d.is_finite() && **d > 0.0).map(|&d| 1.0 / d as f64).collect();
    let mut out = vec![0u8; width * height * 3];
    if inv.is_empty() {
        return Ok(out);
    }
    inv.sort_by(|a, b| a.total_cmp(b));
    let lo = inv[inv.len() * 2 / 100];
    let hi = inv[(inv.len() * 98 / 100).min(inv.len() - 1)];
    let span = (hi - lo).max(1e-12);
    for (i, &d) in depth.iter().enumerate() {
        if d.is_finite() && d > 0.0 {
            let t = (1.0 / d as f64 - lo) / span;
            out[i * 3..i * 3 + 3].copy_from_slice(&map.rgb(t));
        }
    }
    Ok(out)
}

/// Writes the preview as an 8-bit RGB PNG (atomically).
pub fn write_color_png(path: &Path, depth: &[f32], width: usize, height: usize, map: Colormap) -> Result<()> {
    let rgb = colorize(depth, width, height, map)?;
    super::depth_files::write_png(path, width, height, image::ExtendedColorType::Rgb8, &rgb)
}
