//! `frames.png`: one validation frame per domain, as the paper's figure shows them: the image,
//! the exact depth, the LiDAR points the frame was labelled with, and each arm's depth, on one
//! colour range per frame so that the arms compare by eye.

use std::path::Path;

use anyhow::{bail, Result};

use odgpu::io::image::RgbImage;
use odgpu::plot::colormap::{render, robust_range, Colormap, Preview, Values};
use odgpu::plot::{draw_labels, Anchor};

/// One frame of one domain and what is drawn of it.
pub struct Frame {
    /// The row's title (domain and file).
    pub title: String,
    pub image: RgbImage,
    pub exact: Vec<f32>,
    pub lidar: Vec<f32>,
    /// Each arm's predicted depth, with its name.
    pub arms: Vec<(String, Vec<f32>)>,
}

const GAP: usize = 6;
const TITLE: usize = 26;
const HEADER: usize = 22;
/// The colour bar's rows under a rendered map (as `plot::colormap::render` draws it).
const BAR: usize = 56;

/// Writes the figure: a row per frame, columns image, exact depth, LiDAR points, the arms.
pub fn write_frames(path: &Path, frames: &[Frame]) -> Result<()> {
    let Some(first) = frames.first() else { bail!("frames.png: no frame to draw") };
    let (w, h) = (first.image.width, first.image.height);
    let columns = 3 + first.arms.len();
    for f in frames {
        if (f.image.width, f.image.height) != (w, h) || f.exact.len() != w * h || f.lidar.len() != w * h {
            bail!("frames.png: {} is not {w}x{h} in every layer", f.title);
        }
        if f.arms.len() + 3 != columns || f.arms.iter().any(|(_, d)| d.len() != w * h) {
            bail!("frames.png: {} has other arms than the first frame", f.title);
        }
    }
    let width = columns * w + (columns + 1) * GAP;
    let row_h = TITLE + HEADER + h + BAR;
    let height = frames.len() * row_h + GAP;
    let mut out = vec![255u8; width * height * 3];
    let mut labels = Vec::new();
    for (r, f) in frames.iter().enumerate() {
        let top = r * row_h + GAP;
        labels.push((f.title.clone(), ((GAP) as i32, top as i32), Anchor::Left));
        // One range per frame, from its exact depth: near warm, far dark.
        let range = robust_range(&f.exact, Values::Metres);
        let preview =
            |bar: bool| Preview { map: Colormap::Turbo, values: Values::Metres, range, beside: None, colour_bar: bar };
        let mut tiles: Vec<(String, Vec<u8>)> = vec![("image".into(), rgb8(&f.image))];
        // The exact depth's tile carries the colour bar of the row.
        let (exact, _, _) = render(&f.exact, w, h, &preview(true))?;
        tiles.push(("exact depth".into(), exact));
        let (lidar, _, _) = render(&dilated(&f.lidar, w, h), w, h, &preview(false))?;
        tiles.push(("LiDAR points (training labels)".into(), lidar));
        for (name, d) in &f.arms {
            tiles.push((name.clone(), render(d, w, h, &preview(false))?.0));
        }
        for (c, (name, tile)) in tiles.iter().enumerate() {
            let x0 = GAP + c * (w + GAP);
            let y0 = top + TITLE + HEADER;
            labels.push((name.clone(), ((x0 + w / 2) as i32, (top + TITLE) as i32), Anchor::Centre));
            let rows = tile.len() / (w * 3);
            for y in 0..rows.min(h + BAR) {
                let dst = ((y0 + y) * width + x0) * 3;
                out[dst..dst + w * 3].copy_from_slice(&tile[y * w * 3..(y + 1) * w * 3]);
            }
        }
    }
    draw_labels(&mut out, width, height, &labels, 15)?;
    odgpu::io::depth_files::write_png(path, width, height, image::ExtendedColorType::Rgb8, &out)
}

fn rgb8(img: &RgbImage) -> Vec<u8> {
    img.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect()
}

/// Each LiDAR point drawn 2x2, so that points show at the figure's scale (nearest wins).
fn dilated(points: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut out = points.to_vec();
    for y in 0..h {
        for x in 0..w {
            let p = points[y * w + x];
            if p <= 0.0 {
                continue;
            }
            for (dx, dy) in [(1, 0), (0, 1), (1, 1)] {
                let (u, v) = (x + dx, y + dy);
                if u < w && v < h {
                    let q = &mut out[v * w + u];
                    if *q <= 0.0 || (points[v * w + u] <= 0.0 && p < *q) {
                        *q = p;
                    }
                }
            }
        }
    }
    out
}
