//! A small PNG line plot of the training curves (no plotting crate: lines on a white canvas).

use std::path::Path;

use anyhow::Result;

/// Draws each series (name, colour, points (x, y)) in its own panel, stacked vertically, each
/// scaled to its own range, and writes an RGB PNG.
pub fn write_plot(path: &Path, series: &[(&str, [u8; 3], Vec<(f64, f64)>)]) -> Result<()> {
    let (w, ph) = (640usize, 200usize);
    let h = ph * series.len().max(1);
    let mut img = vec![255u8; w * h * 3];
    let put = |img: &mut Vec<u8>, x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
            let i = (y as usize * w + x as usize) * 3;
            img[i..i + 3].copy_from_slice(&c);
        }
    };
    for (k, (_, colour, pts)) in series.iter().enumerate() {
        let top = (k * ph) as i64;
        // Frame.
        for x in 40..w as i64 - 10 {
            put(&mut img, x, top + ph as i64 - 20, [160, 160, 160]);
        }
        for y in top + 10..top + ph as i64 - 20 {
            put(&mut img, 40, y, [160, 160, 160]);
        }
        let finite: Vec<(f64, f64)> = pts.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        if finite.is_empty() {
            continue;
        }
        let (x0, x1) = finite.iter().fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
        let (y0, y1) = finite.iter().fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
        let sx = |x: f64| 40.0 + (x - x0) / (x1 - x0).max(1e-12) * (w as f64 - 60.0);
        let sy = |y: f64| (top + ph as i64 - 20) as f64 - (y - y0) / (y1 - y0).max(1e-12) * (ph as f64 - 40.0);
        for pair in finite.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let steps = ((sx(b.0) - sx(a.0)).abs().max((sy(b.1) - sy(a.1)).abs()) as usize).max(1);
            for s in 0..=steps {
                let t = s as f64 / steps as f64;
                let (x, y) = (sx(a.0) + t * (sx(b.0) - sx(a.0)), sy(a.1) + t * (sy(b.1) - sy(a.1)));
                for d in 0..2 {
                    put(&mut img, x as i64, y as i64 + d, *colour);
                }
            }
        }
        for p in &finite {
            for dx in -2..=2 {
                for dy in -2..=2 {
                    put(&mut img, sx(p.0) as i64 + dx, sy(p.1) as i64 + dy, *colour);
                }
            }
        }
    }
    crate::io::depth_files::write_png(path, w, h, image::ExtendedColorType::Rgb8, &img)
}
