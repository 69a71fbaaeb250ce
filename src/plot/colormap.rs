//! Colour-mapped depth previews: near is warm, far is dark (inverse depth is mapped, as DAv2's
//! own visualisations do), with the range taken from robust percentiles.

use std::path::Path;

use anyhow::{bail, Result};

use crate::io::image::RgbImage;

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

/// What the values of a depth map are, for the preview's mapping and its colour bar.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Values {
    /// Metres: inverse depth is mapped (near is warm), the bar is labelled in metres.
    Metres,
    /// A relative model's output, already inverse-depth-like (larger is nearer): mapped as it
    /// is, the bar is labelled in its own units.
    Relative,
}

/// How a preview is drawn.
#[derive(Clone, Copy, Debug)]
pub struct Preview<'a> {
    pub map: Colormap,
    pub values: Values,
    /// The range shown, (near, far) in metres or (min, max) relative values; None: robust
    /// percentiles (2 % and 98 %) of the image.
    pub range: Option<(f64, f64)>,
    /// The input image, drawn to the left of the depth.
    pub beside: Option<&'a RgbImage>,
    /// Draw a colour bar with ticks under the image(s).
    pub colour_bar: bool,
}

impl Preview<'_> {
    pub fn plain(map: Colormap) -> Preview<'static> {
        Preview { map, values: Values::Metres, range: None, beside: None, colour_bar: false }
    }
}

/// Parses `--range MIN:MAX` (0 < MIN < MAX, finite).
pub fn parse_range(s: &str) -> Result<(f64, f64)> {
    let bad = || anyhow::anyhow!("--range {s}: expected MIN:MAX with 0 <= MIN < MAX (e.g. 1:40)");
    let (a, b) = s.split_once(':').ok_or_else(bad)?;
    let (a, b): (f64, f64) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
    if !(a.is_finite() && b.is_finite() && a >= 0.0 && a < b) {
        return Err(bad());
    }
    Ok((a, b))
}

/// The mapped value of one pixel (None: invalid, drawn black).
fn mapped(v: f32, values: Values) -> Option<f64> {
    match values {
        Values::Metres => (v.is_finite() && v > 0.0).then(|| 1.0 / v as f64),
        Values::Relative => v.is_finite().then_some(v as f64),
    }
}

/// The range a preview shows by default, in `--range`'s units ((near, far) metres, or (min,
/// max) relative values): the 2nd and 98th percentiles of the valid pixels; None when none is.
pub fn robust_range(depth: &[f32], values: Values) -> Option<(f64, f64)> {
    let mut m: Vec<f64> = depth.iter().filter_map(|&v| mapped(v, values)).collect();
    if m.is_empty() {
        return None;
    }
    m.sort_by(|a, b| a.total_cmp(b));
    let (lo, hi) = (m[m.len() * 2 / 100], m[(m.len() * 98 / 100).min(m.len() - 1)]);
    Some(match values {
        Values::Metres => (1.0 / hi, 1.0 / lo),
        Values::Relative => (lo, hi),
    })
}

/// The mapped range (lo, hi) of the preview: from `range`, or the robust range.
fn mapped_range(depth: &[f32], p: &Preview) -> Option<(f64, f64)> {
    let (a, b) = p.range.or_else(|| robust_range(depth, p.values))?;
    Some(match p.values {
        // Near (a) is the largest inverse depth (a near of 0 is refused by the CLI).
        Values::Metres => (1.0 / b, 1.0 / a.max(1e-6)),
        Values::Relative => (a, b),
    })
}

/// Ticks of the bar as (position 0..1 along it, label), at most one per `min_gap` of its length:
/// round depths (1, 2, 5 x 10^k first, then 1.5, 3, 4, 7 x 10^k) placed by inverse depth, or
/// round relative values.
fn ticks(lo: f64, hi: f64, values: Values, bar_px: f64, min_gap: f64) -> Vec<(f64, String)> {
    let span = (hi - lo).max(1e-12);
    let pos = |m: f64| (m - lo) / span;
    let mut candidates: Vec<(f64, f64)> = Vec::new(); // (value, mapped)
    match values {
        Values::Metres => {
            for series in [[1.0, 2.0, 5.0].as_slice(), &[1.5, 3.0, 4.0, 7.0]] {
                for k in -2..=3 {
                    for &m in series {
                        let d = m * 10f64.powi(k);
                        candidates.push((d, 1.0 / d));
                    }
                }
            }
        }
        Values::Relative => {
            let raw = span / 5.0;
            let mag = 10f64.powf(raw.log10().floor());
            let step = [1.0, 2.0, 5.0, 10.0].iter().map(|f| f * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
            let mut v = (lo / step).ceil() * step;
            while v <= hi + 1e-9 * span {
                candidates.push((v, v));
                v += step;
            }
        }
    }
    let mut chosen: Vec<(f64, String)> = Vec::new();
    for (v, m) in candidates {
        let t = pos(m);
        if !(0.0..=1.0).contains(&t) || chosen.iter().any(|c| ((c.0 - t) * bar_px).abs() < min_gap) {
            continue;
        }
        let label = if (v - v.round()).abs() < 1e-9 { format!("{}", v.round()) } else { format!("{v:.1}") };
        let label = if values == Values::Relative && (v - v.round()).abs() >= 1e-9 { format!("{v:.2}") } else { label };
        chosen.push((t, label));
    }
    chosen.sort_by(|a, b| a.0.total_cmp(&b.0));
    chosen
}

/// The colour-mapped depth alone (h x w RGB; invalid pixels black).
pub fn colorize(depth: &[f32], width: usize, height: usize, map: Colormap) -> Result<Vec<u8>> {
    Ok(render(depth, width, height, &Preview::plain(map))?.0)
}

/// The preview as (RGB bytes, width, height): the input beside the depth when asked, and the
/// colour bar below.
pub fn render(depth: &[f32], width: usize, height: usize, p: &Preview) -> Result<(Vec<u8>, usize, usize)> {
    if depth.len() != width * height {
        bail!("colorize: {} values for a {width}x{height} image", depth.len());
    }
    if let Some(img) = p.beside {
        if (img.width, img.height) != (width, height) {
            bail!("the image beside the depth is {}x{}, the depth {width}x{height}", img.width, img.height);
        }
    }
    const GAP: usize = 4;
    const BAR: usize = 56;
    let left = if p.beside.is_some() { width + GAP } else { 0 };
    let (w, h) = (left + width, height + if p.colour_bar { BAR } else { 0 });
    let mut out = vec![if p.beside.is_some() || p.colour_bar { 255u8 } else { 0 }; w * h * 3];
    let range = mapped_range(depth, p);
    let put =
        |out: &mut [u8], x: usize, y: usize, c: [u8; 3]| out[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
    for y in 0..height {
        if let Some(img) = p.beside {
            for x in 0..width {
                put(&mut out, x, y, img.pixel(x, y).map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8));
            }
        }
        for x in 0..width {
            let c = match (mapped(depth[y * width + x], p.values), range) {
                (Some(m), Some((lo, hi))) => p.map.rgb((m - lo) / (hi - lo).max(1e-12)),
                _ => [0, 0, 0],
            };
            put(&mut out, left + x, y, c);
        }
    }
    if p.colour_bar {
        let (x0, x1) = (left + 8, w.saturating_sub(8).max(left + 9));
        let bar_px = (x1 - x0) as f64;
        let top = height + 6;
        for x in x0..x1 {
            let c = p.map.rgb((x - x0) as f64 / bar_px);
            for y in top..top + 14 {
                put(&mut out, x, y, c);
            }
        }
        let mut labels = Vec::new();
        match range {
            Some((lo, hi)) => {
                for (t, label) in ticks(lo, hi, p.values, bar_px, 42.0) {
                    let x = x0 + (t * (bar_px - 1.0)).round() as usize;
                    for y in top + 14..top + 19 {
                        put(&mut out, x, y, [0, 0, 0]);
                    }
                    labels.push((label, (x as i32, (top + 20) as i32), super::Anchor::Centre));
                }
                let unit = match p.values {
                    Values::Metres => "depth, m (near: warm, far: dark)",
                    Values::Relative => "relative inverse depth (not metres)",
                };
                labels.push((unit.to_string(), (x0 as i32, (top + 35) as i32), super::Anchor::Left));
            }
            None => labels.push(("no valid depth".to_string(), (x0 as i32, (top + 20) as i32), super::Anchor::Left)),
        }
        super::draw_labels(&mut out, w, h, &labels, 12)?;
    }
    Ok((out, w, h))
}

/// Writes the preview as an 8-bit RGB PNG (atomically).
pub fn write_preview(path: &Path, depth: &[f32], width: usize, height: usize, p: &Preview) -> Result<()> {
    let (rgb, w, h) = render(depth, width, height, p)?;
    crate::io::depth_files::write_png(path, w, h, image::ExtendedColorType::Rgb8, &rgb)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_parse_and_bad_ones_are_refused() {
        assert_eq!(parse_range("1:40").unwrap(), (1.0, 40.0));
        assert_eq!(parse_range(" 0.5 : 2 ").unwrap(), (0.5, 2.0));
        for bad in ["40:1", "3:3", "1-40", "a:b", "-1:4", "1:inf"] {
            let e = parse_range(bad).unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("MIN:MAX"), "{e}");
        }
    }

    #[test]
    fn depth_ticks_are_round_metres_placed_by_inverse_depth() {
        // 2 m .. 40 m: inverse depth 0.025 .. 0.5; 10 m sits at (0.1 - 0.025) / 0.475.
        let t = ticks(1.0 / 40.0, 0.5, Values::Metres, 400.0, 42.0);
        let ten = t.iter().find(|(_, l)| l == "10").expect("a 10 m tick");
        assert!((ten.0 - 0.075 / 0.475).abs() < 1e-9, "{t:?}");
        for w in t.windows(2) {
            assert!((w[1].0 - w[0].0) * 400.0 >= 42.0, "ticks closer than the gap: {t:?}");
        }
        // Along the bar (inverse depth rising), the depths fall: far is on the left.
        let depths: Vec<f64> = t.iter().map(|(_, l)| l.parse().unwrap()).collect();
        assert!(depths.windows(2).all(|w| w[0] > w[1]) && depths.len() >= 4, "{t:?}");
        // A relative range gets round values in its own units.
        let r = ticks(0.0, 1.0, Values::Relative, 400.0, 42.0);
        assert_eq!(r.iter().map(|x| x.1.as_str()).collect::<Vec<_>>(), ["0", "0.20", "0.40", "0.60", "0.80", "1"]);
    }

    #[test]
    fn a_preview_puts_the_input_beside_and_the_bar_below_with_the_given_range() {
        let (w, h) = (64, 20);
        let depth: Vec<f32> = (0..w * h).map(|i| 2.0 + (i % w) as f32).collect();
        let img = RgbImage { width: w, height: h, data: vec![0.5; w * h * 3] };
        let p = Preview {
            map: Colormap::Turbo,
            values: Values::Metres,
            range: Some((2.0, 65.0)),
            beside: Some(&img),
            colour_bar: true,
        };
        let (rgb, pw, ph) = render(&depth, w, h, &p).unwrap();
        assert_eq!((pw, ph), (2 * w + 4, h + 56));
        let at = |x: usize, y: usize| [rgb[(y * pw + x) * 3], rgb[(y * pw + x) * 3 + 1], rgb[(y * pw + x) * 3 + 2]];
        assert_eq!(at(3, 3), [128, 128, 128], "the input on the left");
        // The nearest pixel (2 m, the range's near end) is the map's warm end, the bar's right end too.
        assert_eq!(at(w + 4, 0), Colormap::Turbo.rgb(1.0));
        assert_eq!(at(w + 4 + w - 1, 0), Colormap::Turbo.rgb(0.0), "the farthest (65 m, the far end) is the cold end");
        // The bar's labels are drawn: dark pixels under it.
        let dark = (h + 20..ph).flat_map(|y| (0..pw).map(move |x| (x, y))).filter(|&(x, y)| at(x, y)[0] < 100).count();
        assert!(dark > 50, "no tick labels");
        // Without extras the preview is the depth alone, invalid pixels black.
        let mut holes = depth.clone();
        holes[0] = 0.0;
        let plain = colorize(&holes, w, h, Colormap::Inferno).unwrap();
        assert_eq!(plain.len(), w * h * 3);
        assert_eq!(&plain[..3], &[0, 0, 0]);
        let wrong = RgbImage { width: 3, height: 3, data: vec![0.0; 27] };
        assert!(render(&depth, w, h, &Preview { beside: Some(&wrong), ..p }).is_err());
    }
}
