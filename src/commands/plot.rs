//! Line charts (AP against a swept quantity) as PNG, with plotters. Text
//! needs a TrueType font: the first of a few common system fonts found (or
//! `V2X_FONT`); without one the chart is drawn without labels.

use anyhow::{Context, Result};
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// One line of a chart.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Registers a font once; false when none was found.
fn font_available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        let env = std::env::var("V2X_FONT").ok();
        let paths = env.iter().map(String::as_str).chain(FONT_CANDIDATES.iter().copied());
        for p in paths {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

const COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// How a line is stroked: the first eight series solid, the next eight
/// dashed, then dotted, so a chart of more than eight variants (the latency
/// curves have eleven) still tells every line apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stroke {
    Solid,
    Dashed,
    Dotted,
}

impl Stroke {
    /// Dash and gap lengths in pixels; none for a solid line.
    fn dashes(self) -> Option<(u32, u32)> {
        match self {
            Stroke::Solid => None,
            Stroke::Dashed => Some((8, 5)),
            Stroke::Dotted => Some((2, 4)),
        }
    }
}

/// The marker at each point, changing with the stroke for the same reason
/// (and so a legend-less chart, drawn without a font, stays readable).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Marker {
    Circle,
    Triangle,
    Cross,
}

/// The look of the `i`-th series: colour `i mod 8`, stroke and marker
/// from `i / 8` (wrapping after 24 series).
fn series_look(i: usize) -> (RGBColor, Stroke, Marker) {
    let colour = COLOURS[i % COLOURS.len()];
    match (i / COLOURS.len()) % 3 {
        0 => (colour, Stroke::Solid, Marker::Circle),
        1 => (colour, Stroke::Dashed, Marker::Triangle),
        _ => (colour, Stroke::Dotted, Marker::Cross),
    }
}

/// The x axis of a chart: the points' span with 3% room either side, so
/// points at the ends are drawn whole; one x for every point (a one-value
/// grid) sits in the middle; no points: [0, 1].
fn x_range(xs: &[f64]) -> (f64, f64) {
    let (x0, x1) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    if x0.is_finite() && x1 > x0 {
        let pad = 0.03 * (x1 - x0);
        (x0 - pad, x1 + pad)
    } else if x0.is_finite() {
        let half = 0.5 * x0.abs().max(1.0);
        (x0 - half, x0 + half)
    } else {
        (0.0, 1.0)
    }
}

/// Writes a line chart of `series` to `path` (y in [0, 1]).
pub fn line_chart(path: &Path, title: &str, x_label: &str, y_label: &str, series: &[Series]) -> Result<()> {
    let xs: Vec<f64> = series.iter().flat_map(|s| s.points.iter().map(|p| p.0)).collect();
    let (x0, x1) = x_range(&xs);
    let ys: Vec<f64> = series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).collect();
    let y_min = ys.iter().copied().fold(1.0, f64::min);
    let y0 = ((y_min - 0.05) * 10.0).floor().max(0.0) / 10.0;
    let text = font_available();
    let draw = || -> std::result::Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::new(path, (800, 520)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut builder = ChartBuilder::on(&root);
        builder.margin(16);
        if text {
            builder
                .caption(title, ("sans-serif", 22))
                .x_label_area_size(44)
                .y_label_area_size(56);
        }
        let mut chart = builder.build_cartesian_2d(x0..x1, y0..1.0)?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc(x_label).y_desc(y_label);
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw()?;
        for (i, s) in series.iter().enumerate() {
            let (c, stroke, marker) = series_look(i);
            let style = c.stroke_width(2);
            let dashes = stroke.dashes();
            let line = match dashes {
                None => chart.draw_series(LineSeries::new(s.points.clone(), style))?,
                Some((dash, gap)) => chart.draw_series(DashedLineSeries::new(s.points.clone(), dash, gap, style))?,
            };
            if text {
                // The legend's sample of the line, 20 px: a solid one as
                // charts of up to eight series have always drawn it.
                line.label(s.name.clone()).legend(move |(x, y)| {
                    let sample = vec![(x, y), (x + 20, y)];
                    match dashes {
                        None => PathElement::new(sample, style).into_dyn(),
                        Some((dash, gap)) => DashedPathElement::new(sample, dash, gap, style).into_dyn(),
                    }
                });
            }
            match marker {
                Marker::Circle => chart.draw_series(s.points.iter().map(|&p| Circle::new(p, 4, c.filled())))?,
                Marker::Triangle => {
                    chart.draw_series(s.points.iter().map(|&p| TriangleMarker::new(p, 5, c.filled())))?
                }
                Marker::Cross => chart.draw_series(s.points.iter().map(|&p| Cross::new(p, 4, style)))?,
            };
        }
        if text {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::LowerLeft)
                .draw()?;
        }
        root.present()?;
        Ok(())
    };
    draw()
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("{}: cannot draw the chart", path.display()))
}

#[cfg(test)]
mod tests {
    use super::{series_look, x_range};

    #[test]
    fn the_first_24_series_each_look_different() {
        let looks: Vec<_> = (0..24).map(series_look).collect();
        for (i, a) in looks.iter().enumerate() {
            for b in &looks[i + 1..] {
                assert_ne!(a, b);
            }
        }
        // The ninth series shares the first one's colour, not its stroke.
        assert_eq!(looks[8].0, looks[0].0);
        assert_ne!(looks[8].1, looks[0].1);
    }

    #[test]
    fn the_x_axis_holds_every_point_with_room_at_the_ends() {
        assert_eq!(x_range(&[0.0, 100.0, 50.0]), (-3.0, 103.0));
        // One value (a one-value grid, log10 of 100 Mb/s): centred, not off the axis.
        assert_eq!(x_range(&[2.0, 2.0]), (1.0, 3.0));
        assert_eq!(x_range(&[0.0]), (-0.5, 0.5));
        assert_eq!(x_range(&[]), (0.0, 1.0));
    }
}
