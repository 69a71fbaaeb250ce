//! The PNG charts a person reads (a run's training curves, `train::curves`; the demo's comparison
//! of arms) and the colour previews of depth maps (`colormap`),
//! drawn with plotters in a font the binary carries (DejaVu Sans cut to Latin-1 by
//! `tools/subset_font.sh`), so they have text on a machine without fonts.

use std::path::Path;
use std::sync::Once;

use anyhow::{anyhow, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

pub mod colormap;

static FONT_BYTES: &[u8] = include_bytes!("DejaVuSans-subset.ttf");
const FONT: &str = "sans-serif";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are ours and checked by a test; a failure would show as text-less charts.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES);
    });
}

/// Colours of the series, in order (Tableau 10: tell apart on white and for most colour-blind
/// readers).
const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// Draws into an RGB buffer of `w` x `h` and writes it as a PNG (atomically).
fn render(
    path: &Path,
    w: usize,
    h: usize,
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<()>,
) -> Result<()> {
    register_font();
    let mut buf = vec![255u8; w * h * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w as u32, h as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{}: {e}", path.display()))?;
        draw(&root)?;
        root.present().map_err(|e| anyhow!("{}: {e}", path.display()))?;
    }
    crate::io::depth_files::write_png(path, w, h, image::ExtendedColorType::Rgb8, &buf)
}

fn err<E: std::fmt::Display>(what: &str) -> impl Fn(E) -> anyhow::Error + '_ {
    move |e| anyhow!("drawing {what}: {e}")
}

/// The range of the finite values, widened a little (and made non-empty).
fn span(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values.filter(|v| v.is_finite()).fold((f64::MAX, f64::MIN), |a, v| (a.0.min(v), a.1.max(v)));
    if lo > hi {
        return None;
    }
    let pad = if hi > lo { (hi - lo) * 0.08 } else { lo.abs().max(1e-3) * 0.1 };
    Some((lo - pad, hi + pad))
}

/// One panel of lines against the optimiser step: each series a name and its points, and
/// optionally one series on a second axis at the right (drawn dashed).
pub struct Lines {
    pub title: String,
    pub y_desc: String,
    pub series: Vec<(String, Vec<(f64, f64)>)>,
    /// The right axis's name and its series.
    pub secondary: Option<(String, Vec<(f64, f64)>)>,
}

/// Panels of lines stacked vertically under `title`, against the optimiser step, with a grey
/// vertical and its label at each of `marks` (the ends of the epochs).
pub fn line_panels(path: &Path, title: &str, panels: &[Lines], marks: &[(f64, String)]) -> Result<()> {
    let last_step = panels
        .iter()
        .flat_map(|p| p.series.iter().chain(&p.secondary).flat_map(|s| s.1.iter().map(|q| q.0)))
        .fold(1.0f64, f64::max);
    render(path, 960, 40 + 285 * panels.len().max(1), |root| {
        let root = root.titled(title, (FONT, 24)).map_err(err("the title"))?;
        let areas = root.split_evenly((panels.len(), 1));
        for (panel, area) in panels.iter().zip(&areas) {
            let Some((y0, y1)) = span(panel.series.iter().flat_map(|s| s.1.iter().map(|p| p.1))) else {
                area.draw(&Text::new(format!("{}: nothing yet", panel.title), (60, 40), (FONT, 16)))
                    .map_err(err(&panel.title))?;
                continue;
            };
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, (FONT, 17))
                .margin(10)
                .x_label_area_size(38)
                .y_label_area_size(70)
                .right_y_label_area_size(if panel.secondary.is_some() { 80 } else { 0 })
                .build_cartesian_2d(0.0..last_step * 1.06, y0..y1)
                .map_err(err(&panel.title))?
                .set_secondary_coord(
                    0.0..last_step * 1.06,
                    0.0..panel.secondary.as_ref().and_then(|s| span(s.1.iter().map(|p| p.1))).map_or(1.0, |s| s.1),
                );
            chart
                .configure_mesh()
                .x_desc("optimiser step (grey: end of each epoch)")
                .y_desc(&panel.y_desc)
                // Steps are whole: a short run's fractional ticks get no label, not a rounded repeat.
                .x_label_formatter(&|v| if (v - v.round()).abs() < 1e-9 { format!("{v:.0}") } else { String::new() })
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(err(&panel.title))?;
            for (x, mark) in marks {
                let x = *x;
                let grey = RGBColor(170, 170, 170);
                chart.draw_series(LineSeries::new([(x, y0), (x, y1)], grey)).map_err(err(&panel.title))?;
                chart
                    .draw_series([Text::new(
                        format!("{mark} "),
                        (x, y1 - (y1 - y0) * 0.01),
                        // Left of its line, so the last epoch's label stays inside the chart.
                        TextStyle::from((FONT, 12).into_font()).color(&grey).pos(
                            plotters::style::text_anchor::Pos::new(
                                plotters::style::text_anchor::HPos::Right,
                                plotters::style::text_anchor::VPos::Top,
                            ),
                        ),
                    )])
                    .map_err(err(&panel.title))?;
            }
            for (i, (label, pts)) in panel.series.iter().enumerate() {
                let c = colour(i);
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                    .map_err(err(&panel.title))?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], c.stroke_width(2)));
                chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled()))).map_err(err(&panel.title))?;
            }
            if let Some((name, points)) = &panel.secondary {
                chart
                    .configure_secondary_axes()
                    .y_desc(name)
                    .label_style((FONT, 13))
                    .axis_desc_style((FONT, 14))
                    .y_label_formatter(&|v| format!("{v:.1e}"))
                    .draw()
                    .map_err(err(&panel.title))?;
                let black = RGBColor(60, 60, 60);
                chart
                    .draw_secondary_series(DashedLineSeries::new(points.iter().copied(), 6, 4, black.stroke_width(2)))
                    .map_err(err(&panel.title))?
                    .label(name)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], black.stroke_width(2)));
            }
            // A panel with a second axis has its legend between the axes (the training curves'
            // factors start at 1.2, 1.2 and 0.5, the legend goes between them). Elsewhere it
            // sits top right but 22 px down, below the row of marks' labels, so that the last
            // mark's label (left of its line, near the right edge) is not under it; its width is
            // estimated from the longest label at the 13 px font.
            let corner = if panel.secondary.is_some() {
                SeriesLabelPosition::MiddleRight
            } else {
                let width = chart.plotting_area().dim_in_pixel().0 as i32;
                let longest = panel.series.iter().map(|s| s.0.chars().count()).max().unwrap_or(0) as i32;
                SeriesLabelPosition::Coordinate((width - 48 - 8 * longest - 5).max(0), 22)
            };
            chart
                .configure_series_labels()
                .position(corner)
                .label_font((FONT, 13))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .draw()
                .map_err(err(&panel.title))?;
        }
        Ok(())
    })
}

/// One panel of grouped bars: for each group (an evaluation), one bar per series (an arm) of
/// height mean with a whisker of +- std.
pub struct Bars {
    pub metric: String,
    pub groups: Vec<String>,
    /// Series name and, per group, (mean, std); NaN where a series has no figure.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// Panels of grouped bars stacked vertically, under `title`.
pub fn grouped_bars(path: &Path, title: &str, panels: &[Bars]) -> Result<()> {
    render(path, 1100, 360 * panels.len().max(1) + 50, |root| {
        let root = root.titled(title, (FONT, 22)).map_err(err("the title"))?;
        let areas = root.split_evenly((panels.len().max(1), 1));
        for (panel, area) in panels.iter().zip(&areas) {
            let groups = panel.groups.len().max(1) as f64;
            let top = panel
                .series
                .iter()
                .flat_map(|s| s.1.iter().map(|&(m, sd)| m + sd.max(0.0)))
                .filter(|v| v.is_finite())
                .fold(0.0f64, f64::max)
                // Room above the bars for their values and the legend.
                * 1.45;
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.metric, (FONT, 17))
                .margin(10)
                .x_label_area_size(34)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0..groups, 0.0..top.max(1e-6))
                .map_err(err(&panel.metric))?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(0)
                .y_desc(&panel.metric)
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(err(&panel.metric))?;
            // The group names under their bars, in the x label area.
            for (g, name) in panel.groups.iter().enumerate() {
                let (px, py) = chart.backend_coord(&(g as f64 + 0.5, 0.0));
                let style = TextStyle::from((FONT, 14).into_font()).pos(plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Top,
                ));
                root.draw(&Text::new(name.clone(), (px, py + 8), style)).map_err(err(&panel.metric))?;
            }
            let n = panel.series.len().max(1) as f64;
            let width = 0.8 / n;
            for (i, (label, values)) in panel.series.iter().enumerate() {
                let c = colour(i);
                let x = |g: usize| g as f64 + 0.1 + i as f64 * width;
                let bars = values.iter().enumerate().filter(|(_, v)| v.0.is_finite());
                chart
                    .draw_series(bars.clone().map(|(g, &(m, _))| {
                        Rectangle::new([(x(g) + width * 0.05, 0.0), (x(g) + width * 0.95, m)], c.filled())
                    }))
                    .map_err(err(&panel.metric))?
                    .label(label)
                    .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.filled()));
                chart
                    .draw_series(bars.clone().filter(|(_, v)| v.1 > 0.0).map(|(g, &(m, sd))| {
                        ErrorBar::new_vertical(x(g) + width / 2.0, m - sd, m, m + sd, BLACK.stroke_width(1), 8)
                    }))
                    .map_err(err(&panel.metric))?;
                // Each bar's value above its whisker.
                let above = TextStyle::from((FONT, 11).into_font()).color(&RGBColor(40, 40, 40)).pos(
                    plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Center,
                        plotters::style::text_anchor::VPos::Bottom,
                    ),
                );
                chart
                    .draw_series(bars.map(|(g, &(m, sd))| {
                        Text::new(format!("{m:.3}"), (x(g) + width / 2.0, m + sd.max(0.0) + top * 0.01), above.clone())
                    }))
                    .map_err(err(&panel.metric))?;
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .label_font((FONT, 13))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .draw()
                .map_err(err(&panel.metric))?;
        }
        Ok(())
    })
}

/// Where a label sits against its point.
#[derive(Clone, Copy, Debug)]
pub enum Anchor {
    /// The point is the label's top centre.
    Centre,
    /// The point is the label's top left.
    Left,
}

/// Writes text labels (dark grey, `size` px) into an RGB buffer of `w` x `h`.
pub fn draw_labels(
    buf: &mut [u8],
    w: usize,
    h: usize,
    labels: &[(String, (i32, i32), Anchor)],
    size: u32,
) -> Result<()> {
    use plotters::style::text_anchor::{HPos, Pos, VPos};
    register_font();
    let root = BitMapBackend::with_buffer(buf, (w as u32, h as u32)).into_drawing_area();
    for (text, at, anchor) in labels {
        let h = match anchor {
            Anchor::Centre => HPos::Center,
            Anchor::Left => HPos::Left,
        };
        let style = TextStyle::from((FONT, size).into_font()).color(&RGBColor(30, 30, 30)).pos(Pos::new(h, VPos::Top));
        root.draw(&Text::new(text.clone(), *at, style)).map_err(err("a label"))?;
    }
    root.present().map_err(err("labels"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels of the image that are neither white nor light grey (text, lines, bars).
    fn inked(path: &Path, rows: std::ops::Range<u32>) -> usize {
        let img = image::open(path).unwrap().to_rgb8();
        rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().any(|&c| c < 120))
            .count()
    }

    #[test]
    fn the_carried_font_parses() {
        assert!(plotters::style::register_font("odgpu-test", FontStyle::Normal, FONT_BYTES).is_ok());
    }

    #[test]
    fn grouped_bars_draw_each_series_in_its_colour() {
        let dir = std::env::temp_dir().join("odgpu_plot_bars");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bars.png");
        let bars = Bars {
            metric: "AbsRel".into(),
            groups: vec!["street".into(), "orchard".into()],
            series: vec![
                ("a".into(), vec![(0.25, 0.02), (0.3, 0.05)]),
                ("b".into(), vec![(0.2, 0.0), (f64::NAN, 0.0)]),
            ],
        };
        grouped_bars(&path, "demo", &[bars]).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        for c in [colour(0), colour(1)] {
            assert!(img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count() > 500, "no bar of {c:?}");
        }
        assert!(inked(&path, 0..30) > 100, "no title text");
        std::fs::remove_dir_all(&dir).ok();
    }
}
