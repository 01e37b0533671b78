//! SVG line charts (plotters, SVG backend only), stacked in panels like the paper's figures.

use std::path::Path;

use plotters::prelude::*;

/// One line.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// (x, y) points; non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
    /// Draw faint and thin (e.g. the raw noisy measurement).
    pub faint: bool,
}

/// One chart of a figure, sharing the figure's x axis.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Caption of the panel.
    pub title: String,
    /// y-axis label.
    pub y_label: String,
    /// Its lines.
    pub series: Vec<Series>,
    /// Fixed y range; None: fitted to the non-faint series.
    pub y_range: Option<(f64, f64)>,
}

/// Drawing failed (an I/O error writing the file, mostly).
#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {message}")]
pub struct PlotError {
    path: String,
    message: String,
}

const COLORS: [RGBColor; 6] = [
    RGBColor(0, 0, 0),
    RGBColor(200, 30, 30),
    RGBColor(20, 90, 200),
    RGBColor(20, 150, 60),
    RGBColor(180, 110, 0),
    RGBColor(120, 40, 160),
];

/// At most about this many points are drawn per line.
const MAX_POINTS: usize = 3000;

/// Min–max decimation: each bucket keeps its lowest and highest point, in time order, so a
/// chattering signal (a bang-bang input) still draws as the band it is, not as an alias.
fn decimate(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let finite: Vec<(f64, f64)> =
        points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let bucket = finite.len().div_ceil(MAX_POINTS / 2).max(1);
    if bucket <= 2 {
        return finite;
    }
    let mut out = Vec::with_capacity(2 * finite.len() / bucket + 2);
    for chunk in finite.chunks(bucket) {
        let lo = chunk.iter().enumerate().min_by(|a, b| a.1.1.total_cmp(&b.1.1));
        let hi = chunk.iter().enumerate().max_by(|a, b| a.1.1.total_cmp(&b.1.1));
        if let (Some((i, &a)), Some((j, &b))) = (lo, hi) {
            if i <= j {
                out.extend([a, b]);
            } else {
                out.extend([b, a]);
            }
        }
    }
    out
}

/// Tick labels that stay readable for tiny quantities (concentrations in mol/cm³).
fn format_tick(v: f64, span: f64) -> String {
    if span < 1e-3 && v != 0.0 {
        format!("{v:.2e}")
    } else {
        let decimals = (2.0 - span.log10().floor()).clamp(0.0, 8.0) as usize;
        format!("{v:.decimals$}")
    }
}

/// A series with its colour index and decimated points.
type Line<'a> = (usize, &'a Series, Vec<(f64, f64)>);

/// Write a figure of stacked panels to `path`.
pub fn write_svg(path: &Path, x_label: &str, panels: &[Panel]) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let height = 260 * panels.len().max(1) as u32;
    let root = SVGBackend::new(path, (900, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let lines: Vec<Line> =
            panel.series.iter().enumerate().map(|(i, s)| (i, s, decimate(&s.points))).collect();
        let all = || lines.iter().flat_map(|(_, _, p)| p.iter());
        let (x0, x1) =
            all().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (y0, y1) = panel.y_range.unwrap_or_else(|| {
            lines
                .iter()
                .filter(|(_, s, _)| !s.faint)
                .flat_map(|(_, _, p)| p.iter())
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)))
        });
        let (x0, x1) = if x0.is_finite() && x1 > x0 { (x0, x1) } else { (0.0, 1.0) };
        let (y0, y1) = if y0.is_finite() && y1 > y0 {
            let pad = 0.05 * (y1 - y0);
            (y0 - pad, y1 + pad)
        } else if y0.is_finite() {
            (y0 - 1.0, y0 + 1.0)
        } else {
            (0.0, 1.0)
        };
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(panel.y_label.as_str())
            .y_label_formatter(&|v| format_tick(*v, y1 - y0))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|e| err(&e))?;
        for (i, s, pts) in &lines {
            let color = if s.faint { RGBColor(170, 170, 170) } else { COLORS[i % COLORS.len()] };
            let clipped = pts.iter().map(|&(x, y)| (x, y.clamp(y0, y1)));
            chart
                .draw_series(LineSeries::new(
                    clipped,
                    color.stroke_width(if s.faint { 1 } else { 2 }),
                ))
                .map_err(|e| err(&e))?
                .label(s.name.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
