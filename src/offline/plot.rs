//! SVG figures (plotters, SVG backend only), stacked in panels like the paper's figures, drawn
//! for a control engineer's first glance:
//!
//! * one colour per quantity across all panels of a figure: the true state in blue, the
//!   filter's estimate in vermillion, set points and other references dashed, the raw
//!   measurement as small light points behind the curves (never a filled band);
//! * the input U as a step plot; when it chatters (a bang-bang law switching every few
//!   samples), a step plot would be a solid block, so [`input_panels`] draws its duty cycle
//!   (the mean U over short windows) and a strip of the switching rate instead;
//! * legends beside the data, in a column of their own; room for the last x tick label;
//!   y axes scaled to the data (a constant U of 5e-4 is drawn at 5e-4, on an axis of U).

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

/// What a series is: decides its colour, line style and drawing order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The true (simulated) value: blue, solid.
    True,
    /// The true value of a constant (a parameter): blue, dashed.
    TrueConstant,
    /// The filter's estimate: vermillion, solid.
    Estimate,
    /// The raw measurement: small light grey points, drawn first.
    Measured,
    /// A set point or reference (T^d, c^d): black, dashed.
    SetPoint,
    /// A bound of the input: grey, dashed, thin.
    Bound,
    /// The input, or a quantity derived from it: black, drawn as steps (held between points).
    Input,
    /// Isolated events (a missed deadline, skipped starts): a black marker per point, never joined
    /// by lines — a line from one miss to the next would draw a sustained miss.
    Event,
    /// One case of a comparison across cases: a colour per case, the same in every panel;
    /// the estimate lighter and thinner than the true value.
    Case {
        /// The case's position in the comparison.
        index: usize,
        /// The filter's estimate rather than the true value.
        estimate: bool,
    },
}

/// One series of points.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// (x, y) points, in x order; non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
    /// What it is.
    pub role: Role,
}

impl Series {
    /// A series of `role`.
    pub fn new(name: impl Into<String>, role: Role, points: Vec<(f64, f64)>) -> Self {
        Series { name: name.into(), points, role }
    }

    /// A horizontal line at `y` over the x range of `over`.
    pub fn level(name: impl Into<String>, role: Role, y: f64, over: &[(f64, f64)]) -> Self {
        let (x0, x1) = x_extent(over).unwrap_or((0.0, 1.0));
        Series::new(name, role, vec![(x0, y), (x1, y)])
    }
}

/// One chart of a figure, sharing the figure's x axis.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Caption of the panel.
    pub title: String,
    /// y-axis label.
    pub y_label: String,
    /// Its series.
    pub series: Vec<Series>,
    /// Fixed y range; None: fitted to every series but the measurement.
    pub y_range: Option<(f64, f64)>,
    /// Height in pixels.
    pub height: u32,
}

impl Panel {
    /// A panel of the default height with a fitted y range.
    pub fn new(title: impl Into<String>, y_label: impl Into<String>, series: Vec<Series>) -> Self {
        Panel { title: title.into(), y_label: y_label.into(), series, y_range: None, height: 250 }
    }
}

/// Who held the actuator over a shaded period of a figure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BandKind {
    /// An operator's manual U.
    Manual,
    /// The fail-safe U (the controller's own: no samples, deadline misses, a failed filter),
    /// not tripped.
    FailSafe,
    /// The reactor tripped: the latched trip's most cooling, until an operator releases it
    /// (docs/ALARMS.md), over the law, the fail-safe and a manual U.
    Trip,
}

impl BandKind {
    fn color(self) -> RGBColor {
        match self {
            // Okabe–Ito sky blue and yellow: apart from every curve's colour when translucent.
            BandKind::Manual => RGBColor(86, 180, 233),
            BandKind::FailSafe => RGBColor(230, 159, 0),
            // Okabe–Ito reddish purple: an alarm's state, apart from the fail-safe's yellow.
            BandKind::Trip => RGBColor(204, 121, 167),
        }
    }

    fn name(self) -> &'static str {
        match self {
            BandKind::Manual => "manual U (operator)",
            BandKind::FailSafe => "fail-safe U (controller)",
            BandKind::Trip => "tripped (most cooling)",
        }
    }
}

/// A period shaded across every panel of a figure, from `t0` to `t1` on the x axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Band {
    /// Start, x units.
    pub t0: f64,
    /// End, x units.
    pub t1: f64,
    /// What it shades.
    pub kind: BandKind,
}

/// The bands of `kind` over a run: each maximal stretch of points whose flag is set, from its
/// first point to the next point after it (or its last, at the end) — the mode held until the
/// next tick, as a step plot holds U.
pub fn bands(kind: BandKind, points: &[(f64, bool)]) -> Vec<Band> {
    let mut out = Vec::new();
    let mut start: Option<f64> = None;
    let mut last = f64::NAN;
    for &(t, on) in points.iter().filter(|p| p.0.is_finite()) {
        match (start, on) {
            (None, true) => start = Some(t),
            (Some(t0), false) => {
                out.push(Band { t0, t1: t, kind });
                start = None;
            }
            _ => {}
        }
        last = t;
    }
    if let Some(t0) = start {
        out.push(Band { t0, t1: last, kind });
    }
    out
}

/// Drawing failed (an I/O error writing the file, mostly).
#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {message}")]
pub struct PlotError {
    path: String,
    message: String,
}

const BLUE: RGBColor = RGBColor(0, 114, 178);
const VERMILLION: RGBColor = RGBColor(213, 94, 0);
const GREY: RGBColor = RGBColor(150, 150, 150);
/// Colours of the cases of a comparison (Okabe–Ito, without black, kept for references).
const CASE_COLORS: [RGBColor; 6] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
];

/// Figure width, and of it the legend column's.
const WIDTH: u32 = 1000;
const LEGEND_WIDTH: u32 = 220;

/// At most about this many points are drawn per line, and this many measurement points.
const MAX_POINTS: usize = 3000;
const MAX_MEASURED_POINTS: usize = 2500;

/// More switches than this in a figure's width make a step plot of U a solid block: then
/// [`input_panels`] draws the duty cycle and the switching rate.
pub const CHATTER_SWITCHES: usize = 80;

fn x_extent(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let mut it = points.iter().filter(|p| p.0.is_finite()).map(|p| p.0);
    let first = it.next()?;
    Some(it.fold((first, first), |(a, b), x| (a.min(x), b.max(x))))
}

/// Min–max decimation: each bucket keeps its lowest and highest point, in x order.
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

/// The corners of a step plot: each value held until the next point's x.
fn steps(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let finite: Vec<(f64, f64)> =
        points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(2 * finite.len());
    for (i, &(x, y)) in finite.iter().enumerate() {
        match out.last() {
            Some(&(_, prev)) if prev == y && i + 1 < finite.len() => continue,
            Some(&(_, prev)) => out.extend([(x, prev), (x, y)]),
            None => out.push((x, y)),
        }
    }
    out.dedup();
    out
}

/// The points of `s` as drawn: the input and set points as steps (a set point holds until the
/// operator moves it; a ramp becomes fine steps), the measurement thinned, curves decimated.
fn drawn(s: &Series) -> Vec<(f64, f64)> {
    match s.role {
        Role::Input => steps(&s.points),
        Role::SetPoint => {
            let held = steps(&s.points);
            if held.len() > MAX_POINTS { decimate(&held) } else { held }
        }
        Role::Event => s.points.clone(),
        Role::Measured => {
            let stride = s.points.len().div_ceil(MAX_MEASURED_POINTS).max(1);
            s.points.iter().copied().step_by(stride).collect()
        }
        _ => decimate(&s.points),
    }
}

/// A power of ten to divide the axis values by, so that the tick labels stay short (a
/// concentration of 1.5e-7 mol/cm³ is drawn as 1.5 on an axis "×10⁻⁷"), or 0 for none.
fn axis_exponent(y0: f64, y1: f64) -> i32 {
    let m = y0.abs().max(y1.abs());
    if m > 0.0 && !(1e-2..1e5).contains(&m) { m.log10().floor() as i32 } else { 0 }
}

fn superscript(n: i32) -> String {
    n.to_string()
        .chars()
        .map(|c| match c {
            '-' => '⁻',
            d => "⁰¹²³⁴⁵⁶⁷⁸⁹".chars().nth(d.to_digit(10).unwrap_or(0) as usize).unwrap_or(d),
        })
        .collect()
}

/// Tick labels with as many decimals as the (scaled) span needs.
fn format_tick(v: f64, span: f64) -> String {
    let decimals = if span > 0.0 { (1.0 - span.log10().floor()).clamp(0.0, 8.0) } else { 2.0 };
    let s = format!("{v:.*}", decimals as usize);
    if s.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') { "0".into() } else { s }
}

/// The y range to draw: `fixed`, or fitted to every curve and to the measurement's central
/// 99 % (its cloud shown whole, a rare outlier left out) with a margin; a constant gets a
/// margin relative to its own size (not ±1, which rounds a small U away).
fn y_extent(lines: &[(&Series, Vec<(f64, f64)>)], fixed: Option<(f64, f64)>) -> (f64, f64) {
    let (y0, y1) = fixed.unwrap_or_else(|| {
        let curves = lines
            .iter()
            .filter(|(s, _)| s.role != Role::Measured)
            .flat_map(|(_, p)| p.iter())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let mut measured: Vec<f64> = lines
            .iter()
            .filter(|(s, _)| s.role == Role::Measured)
            .flat_map(|(_, p)| p.iter().map(|p| p.1))
            .filter(|y| y.is_finite())
            .collect();
        if measured.is_empty() {
            return curves;
        }
        measured.sort_by(f64::total_cmp);
        let at = |q: f64| measured[((measured.len() - 1) as f64 * q).round() as usize];
        (curves.0.min(at(0.005)), curves.1.max(at(0.995)))
    });
    if !(y0.is_finite() && y1.is_finite()) {
        (0.0, 1.0)
    } else if y1 > y0 {
        let pad = 0.08 * (y1 - y0);
        (y0 - pad, y1 + pad)
    } else {
        let pad = if y0 == 0.0 { 1.0 } else { 0.1 * y0.abs() };
        (y0 - pad, y0 + pad)
    }
}

fn color_of(role: Role) -> RGBColor {
    match role {
        Role::True | Role::TrueConstant => BLUE,
        Role::Estimate => VERMILLION,
        Role::Measured | Role::Bound => GREY,
        Role::SetPoint | Role::Input => BLACK,
        Role::Event => BLACK,
        Role::Case { index, .. } => CASE_COLORS[index % CASE_COLORS.len()],
    }
}

fn style_of(role: Role) -> ShapeStyle {
    let c = color_of(role);
    match role {
        Role::Case { estimate: true, .. } => c.mix(0.85).stroke_width(1),
        // Earlier cases wider, so a later one drawn over an equal curve (the filtered loop on
        // the deterministic one) leaves it visible as a border.
        Role::Case { index, estimate: false } => {
            c.stroke_width(4u32.saturating_sub(index as u32).max(2))
        }
        Role::Bound | Role::Input | Role::Measured | Role::Event => c.stroke_width(1),
        // A set point drawn over the curves that reach it, dashed, so both stay visible.
        Role::SetPoint => c.stroke_width(2),
        Role::TrueConstant => c.stroke_width(1),
        // The truth wider than the estimate drawn over it: where they agree the truth shows
        // as a border on both sides, not hidden under it.
        Role::True => c.mix(0.55).stroke_width(5),
        _ => c.stroke_width(2),
    }
}

fn is_dashed(role: Role) -> bool {
    matches!(role, Role::SetPoint | Role::Bound | Role::TrueConstant)
}

/// Drawing order: the measurement first (behind), bounds next, the curves, then the set
/// points (dashed, so the curve under them shows through) and events on top.
fn layer(role: Role) -> u8 {
    match role {
        Role::Measured => 0,
        Role::Bound | Role::TrueConstant => 1,
        Role::Case { estimate: true, .. } | Role::Estimate => 3,
        Role::SetPoint => 4,
        Role::Event => 5,
        _ => 2,
    }
}

/// How opaque a band's fill is: light enough that every curve over it stays legible.
const BAND_ALPHA: f64 = 0.22;

/// The legend column beside one panel: each series' glyph and name, in the panel's order,
/// then a swatch per kind of band in `bands`.
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    series: &[Series],
    bands: &[BandKind],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let font = ("sans-serif", 13).into_font().color(&BLACK);
    for (j, kind) in bands.iter().enumerate() {
        let y = 40 + 20 * (series.len() + j) as i32;
        let fill = kind.color().mix(BAND_ALPHA * 2.0).filled();
        area.draw(&Rectangle::new([(6, y - 6), (28, y + 6)], fill))?;
        area.draw(&Text::new(kind.name(), (36, y - 7), font.clone()))?;
    }
    for (i, s) in series.iter().enumerate() {
        let y = 40 + 20 * i as i32;
        let style = style_of(s.role);
        match s.role {
            Role::Event => area.draw(&Circle::new((17, y), 3, BLACK.filled()))?,
            Role::Measured => {
                for dx in [3, 9, 15, 21] {
                    area.draw(&Circle::new((6 + dx, y + (dx % 4) - 1), 2, GREY.filled()))?;
                }
            }
            r if is_dashed(r) => {
                for x in [6, 16] {
                    area.draw(&PathElement::new(vec![(x, y), (x + 7, y)], style))?;
                }
            }
            Role::Input => {
                let pts = vec![(6, y + 4), (14, y + 4), (14, y - 4), (22, y - 4), (22, y + 4)];
                area.draw(&PathElement::new(pts, style))?;
                area.draw(&PathElement::new(vec![(22, y + 4), (28, y + 4)], style))?;
            }
            _ => area.draw(&PathElement::new(vec![(6, y), (28, y)], style))?,
        }
        area.draw(&Text::new(s.name.clone(), (36, y - 7), font.clone()))?;
    }
    Ok(())
}

/// Write a figure of stacked panels to `path`.
pub fn write_svg(path: &Path, x_label: &str, panels: &[Panel]) -> Result<(), PlotError> {
    write_svg_with_bands(path, x_label, panels, &[])
}

/// Write a figure of stacked panels to `path`, `bands` shaded behind the curves of every panel
/// (so a manual or fail-safe period reads down the whole figure) and named in the first
/// panel's legend.
pub fn write_svg_with_bands(
    path: &Path,
    x_label: &str,
    panels: &[Panel],
    bands: &[Band],
) -> Result<(), PlotError> {
    let mut kinds: Vec<BandKind> = Vec::new();
    for b in bands {
        if !kinds.contains(&b.kind) {
            kinds.push(b.kind);
        }
    }
    let err = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let height: u32 = panels.iter().map(|p| p.height).sum::<u32>().max(100);
    let root = SVGBackend::new(path, (WIDTH, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    // The same x range in every panel: the widest.
    let (x0, x1) = panels
        .iter()
        .flat_map(|p| p.series.iter())
        .filter_map(|s| x_extent(&s.points))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (lo, hi)| (a.min(lo), b.max(hi)));
    let (x0, x1) = if x0.is_finite() && x1 > x0 { (x0, x1) } else { (0.0, 1.0) };
    let mut top = 0i32;
    for (index, panel) in panels.iter().enumerate() {
        let area = root.clone().shrink((0, top), (WIDTH, panel.height));
        top += panel.height as i32;
        let (plot_area, legend_area) = area.split_horizontally(WIDTH - LEGEND_WIDTH);
        let mut lines: Vec<(&Series, Vec<(f64, f64)>)> =
            panel.series.iter().map(|s| (s, drawn(s))).collect();
        lines.sort_by_key(|(s, _)| layer(s.role));
        let (y0, y1) = y_extent(&lines, panel.y_range);
        let exp = axis_exponent(y0, y1);
        let scale = 10f64.powi(-exp);
        let (sy0, sy1) = (y0 * scale, y1 * scale);
        let y_label = if exp == 0 {
            panel.y_label.clone()
        } else {
            format!("{} ×10{}", panel.y_label, superscript(exp))
        };
        let mut chart = ChartBuilder::on(&plot_area)
            .caption(&panel.title, ("sans-serif", 15))
            .margin_top(6)
            .margin_left(6)
            // Room for the last x tick label, centred on the right edge.
            .margin_right(28)
            .margin_bottom(4)
            .x_label_area_size(36)
            .y_label_area_size(72)
            .build_cartesian_2d(x0..x1, sy0..sy1)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label.as_str())
            .y_labels(6)
            .x_labels(11)
            .y_label_formatter(&|v| format_tick(*v, sy1 - sy0))
            .x_label_formatter(&|v| format_tick(*v, x1 - x0))
            .label_style(("sans-serif", 12))
            .axis_desc_style(("sans-serif", 13))
            .light_line_style(WHITE.mix(0.0))
            .bold_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| err(&e))?;
        let shaded = bands.iter().filter(|b| b.t1 >= b.t0).map(|b| {
            let fill = b.kind.color().mix(BAND_ALPHA).filled();
            Rectangle::new([(b.t0.max(x0), sy0), (b.t1.min(x1), sy1)], fill)
        });
        chart.draw_series(shaded).map_err(|e| err(&e))?;
        for (s, pts) in &lines {
            let style = style_of(s.role);
            let scaled = |&(x, y): &(f64, f64)| (x, y * scale);
            match s.role {
                Role::Event => {
                    let color = BLACK.filled();
                    let inside = pts.iter().map(scaled).filter(|p| p.1 >= sy0 && p.1 <= sy1);
                    chart
                        .draw_series(inside.map(|p| Circle::new(p, 3, color)))
                        .map_err(|e| err(&e))?;
                }
                Role::Measured => {
                    let color = GREY.mix(0.45).filled();
                    let inside = pts.iter().map(scaled).filter(|p| p.1 >= sy0 && p.1 <= sy1);
                    chart
                        .draw_series(inside.map(|p| Circle::new(p, 1, color)))
                        .map_err(|e| err(&e))?;
                }
                r if is_dashed(r) => {
                    let clamped: Vec<(f64, f64)> =
                        pts.iter().map(scaled).map(|(x, y)| (x, y.clamp(sy0, sy1))).collect();
                    chart
                        .draw_series(DashedLineSeries::new(clamped, 7, 5, style))
                        .map_err(|e| err(&e))?;
                }
                _ => {
                    let clamped = pts.iter().map(scaled).map(|(x, y)| (x, y.clamp(sy0, sy1)));
                    chart.draw_series(LineSeries::new(clamped, style)).map_err(|e| err(&e))?;
                }
            }
        }
        let legend_bands = if index == 0 { &kinds[..] } else { &[] };
        draw_legend(&legend_area, &panel.series, legend_bands).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// `panel`, and when its measurement's cloud is much wider than its curves (±50 K of noise
/// around curves within a few K of each other), a close-up of the curves without the
/// measurement below it: the first shows the whole cloud, the second the truth, the estimate
/// and the set point apart.
pub fn with_close_up(panel: Panel) -> Vec<Panel> {
    let span = |f: &dyn Fn(&Series) -> bool| {
        let ys = panel.series.iter().filter(|s| f(s)).flat_map(|s| s.points.iter().map(|p| p.1));
        let (a, b) = ys
            .filter(|y| y.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
        b - a
    };
    let curves = span(&|s| s.role != Role::Measured);
    let cloud = span(&|s| s.role == Role::Measured);
    if !(cloud.is_finite() && curves.is_finite() && cloud > 3.0 * curves) {
        return vec![panel];
    }
    let close = Panel {
        title: format!("{}, close up (without the measurement)", panel.title),
        series: panel.series.iter().filter(|s| s.role != Role::Measured).cloned().collect(),
        ..panel.clone()
    };
    vec![panel, close]
}

/// U (cal/(cm² s K)) as drawn: in units of 10⁻³, so the tick labels read 0 … 1.5.
const U_SCALE: f64 = 1e3;
const U_LABEL: &str = "U (10⁻³ cal/cm² s K)";

/// A round window length near `span / 100`: 1, 2 or 5 times a power of ten.
fn window_for(span: f64) -> f64 {
    let raw = (span / 100.0).max(1e-9);
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * p).find(|w| *w >= raw).unwrap_or(10.0 * p)
}

/// Changes of U, as the controller counts them (`u_changes`): every point whose U differs
/// from the U in force before it — from `initial` (the U before the first point: the
/// plant's initial U, U^d, for a controller's commands) if given, else from the first point.
pub fn u_changes(initial: Option<f64>, points: &[(f64, f64)]) -> usize {
    let mut before = initial;
    let mut n = 0;
    for &(_, u) in points.iter().filter(|(t, u)| t.is_finite() && u.is_finite()) {
        if before.is_some_and(|b| b != u) {
            n += 1;
        }
        before = Some(u);
    }
    n
}

/// What [`input_panels`] draws U against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputRefs {
    /// The control's lower bound U_*.
    pub lower: f64,
    /// The control's upper bound U*.
    pub upper: f64,
    /// U^d, the design U (the singular arc's): drawn dashed, where U sits while |β| ≤ ε.
    pub design: f64,
    /// The U before the first point, counted by [`u_changes`] (None: count from the first).
    pub initial: Option<f64>,
}

/// The panels of an input U held between its points (`(t, U)`, U in cal/(cm² s K)) with the
/// control's bounds and U^d: a step plot of U if it changes at most [`CHATTER_SWITCHES`]
/// times; else the mean U over short windows (its duty cycle between the bounds) and a strip
/// of the switching rate. The count in the title is [`u_changes`].
pub fn input_panels(title: &str, points: &[(f64, f64)], refs: InputRefs) -> Vec<Panel> {
    let InputRefs { lower, upper, design, initial } = refs;
    let finite: Vec<(f64, f64)> =
        points.iter().copied().filter(|(t, u)| t.is_finite() && u.is_finite()).collect();
    let switches = u_changes(initial, &finite);
    let lo = lower.min(finite.iter().map(|p| p.1).fold(f64::INFINITY, f64::min));
    let hi = upper.max(finite.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max));
    let y_range = (lo.is_finite() && hi.is_finite()).then_some((lo * U_SCALE, hi * U_SCALE));
    let bounds = |over: &[(f64, f64)]| {
        vec![
            Series::level(
                format!("U* = {:.2}", upper * U_SCALE),
                Role::Bound,
                upper * U_SCALE,
                over,
            ),
            Series::level(
                format!("U_* = {:.2}", lower * U_SCALE),
                Role::Bound,
                lower * U_SCALE,
                over,
            ),
            Series::level(
                format!("U^d = {:.2}", design * U_SCALE),
                Role::SetPoint,
                design * U_SCALE,
                over,
            ),
        ]
    };
    let scaled: Vec<(f64, f64)> = finite.iter().map(|&(t, u)| (t, u * U_SCALE)).collect();
    let Some((t0, t1)) = x_extent(&finite).filter(|(a, b)| b > a) else {
        let mut series = vec![Series::new("U", Role::Input, scaled.clone())];
        series.extend(bounds(&scaled));
        return vec![Panel { y_range, ..Panel::new(title, U_LABEL, series) }];
    };
    if switches <= CHATTER_SWITCHES {
        let mut series = vec![Series::new("U (held)", Role::Input, scaled.clone())];
        series.extend(bounds(&scaled));
        let title = match switches {
            0 => format!("{title}: constant"),
            1 => format!("{title}: 1 change of U"),
            n => format!("{title}: {n} changes of U"),
        };
        return vec![Panel { y_range, ..Panel::new(title, U_LABEL, series) }];
    }
    // Chattering: per window, the time-weighted mean of U (held between points) and the
    // number of switches per second.
    let w = window_for(t1 - t0);
    let n = ((t1 - t0) / w).ceil() as usize;
    let (mut integral, mut count) = (vec![0.0; n], vec![0usize; n]);
    for pair in finite.windows(2) {
        let ((ta, ua), (tb, ub)) = (pair[0], pair[1]);
        if ua != ub {
            count[(((tb - t0) / w) as usize).min(n - 1)] += 1;
        }
        // Spread ua over [ta, tb) across the windows it covers.
        let mut a = ta;
        while a < tb {
            let mut i = (((a - t0) / w) as usize).min(n - 1);
            if t0 + (i + 1) as f64 * w <= a && i + 1 < n {
                i += 1; // a on a window's edge, rounded down
            }
            let end = if i + 1 == n { tb } else { (t0 + (i + 1) as f64 * w).min(tb) };
            integral[i] += ua * (end - a);
            a = end;
        }
    }
    let mut mean = Vec::with_capacity(n + 1);
    let mut rate = Vec::with_capacity(n + 1);
    for i in 0..n {
        let a = t0 + i as f64 * w;
        let len = (t1.min(a + w) - a).max(f64::MIN_POSITIVE);
        mean.push((a, integral[i] / len * U_SCALE));
        rate.push((a, count[i] as f64 / len));
    }
    if let (Some(&(_, m)), Some(&(_, r))) = (mean.last(), rate.last()) {
        mean.push((t1, m));
        rate.push((t1, r));
    }
    let per = (t1 - t0) / switches as f64;
    let mut series = vec![Series::new(format!("mean U over {w} s (duty)"), Role::Input, mean)];
    series.extend(bounds(&scaled));
    let title = format!("{title}: {switches} changes of U (one per {per:.2} s), mean over {w} s");
    let u_panel = Panel { y_range, ..Panel::new(title, U_LABEL, series) };
    let rate_panel = Panel {
        height: 150,
        ..Panel::new(
            format!("rate of changes of U ({w} s windows)"),
            "changes/s",
            vec![Series::new("changes of U per second", Role::Input, rate)],
        )
    };
    vec![u_panel, rate_panel]
}

/// Test helpers reading a figure back: also used by the `cstrctl plot` tests.
#[cfg(test)]
pub(crate) mod svg_probe {
    fn attr(el: &str, name: &str) -> Option<String> {
        let at = el.find(&format!(" {name}=\""))? + name.len() + 3;
        Some(el[at..].split('"').next()?.to_string())
    }

    /// The (x, width) of each `<rect>` of `fill` (a band or its legend swatch).
    pub(crate) fn svg_rects(svg: &str, fill: &str) -> Vec<(f64, f64)> {
        svg.split("<rect")
            .skip(1)
            .filter(|el| attr(el, "fill").as_deref() == Some(fill))
            .filter_map(|el| Some((attr(el, "x")?.parse().ok()?, attr(el, "width")?.parse().ok()?)))
            .collect()
    }

    /// A dash of a set point (black, 2 px: no other line is) that is vertical and not a point:
    /// the set point drawn as a step.
    pub(crate) fn has_vertical_set_point_dash(svg: &str) -> bool {
        svg.split("<polyline").skip(1).any(|el| {
            if attr(el, "stroke").as_deref() != Some("#000000")
                || attr(el, "stroke-width").as_deref() != Some("2")
            {
                return false;
            }
            let pts: Vec<(i64, i64)> = attr(el, "points")
                .unwrap_or_default()
                .split_whitespace()
                .filter_map(|p| {
                    let (x, y) = p.split_once(',')?;
                    Some((x.parse().ok()?, y.parse().ok()?))
                })
                .collect();
            pts.len() >= 2
                && pts.iter().all(|p| p.0 == pts[0].0)
                && pts.iter().any(|p| (p.1 - pts[0].1).abs() >= 3)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::svg_probe::{has_vertical_set_point_dash, svg_rects};
    use super::*;

    #[test]
    fn steps_hold_each_value_until_the_next_point() {
        let s = steps(&[(0.0, 1.0), (1.0, 1.0), (2.0, 3.0), (3.0, 3.0)]);
        assert_eq!(s, vec![(0.0, 1.0), (2.0, 1.0), (2.0, 3.0), (3.0, 3.0)]);
    }

    #[test]
    fn a_constant_small_u_keeps_its_value_on_the_axis() {
        let s = Series::new("U", Role::Input, vec![(0.0, 5e-4), (1.0, 5e-4)]);
        let (y0, y1) = y_extent(&[(&s, s.points.clone())], None);
        assert!(y0 > 4e-4 && y1 < 6e-4, "({y0}, {y1})");
        assert_eq!(axis_exponent(y0, y1), -4);
        assert_eq!(superscript(-4), "⁻⁴");
    }

    #[test]
    fn a_chattering_input_is_drawn_as_its_duty_cycle_and_switching_rate() {
        // U held for 0.1 s at a time over 100 s: at 0 one sample in five, else at 1.5e-3, so
        // 80 % of each 1 s window at the top (mean 1.2e-3) with 4 switches.
        let pts: Vec<(f64, f64)> =
            (0..=1000).map(|i| (i as f64 * 0.1, if i % 5 == 0 { 0.0 } else { 1.5e-3 })).collect();
        let refs = InputRefs { lower: 0.0, upper: 1.5e-3, design: 5e-4, initial: None };
        let panels = input_panels("U", &pts, refs);
        assert_eq!(panels.len(), 2, "{:?}", panels.iter().map(|p| &p.title).collect::<Vec<_>>());
        let mean = &panels[0].series[0].points;
        let inner = &mean[1..mean.len() - 2];
        assert!(inner.iter().all(|p| (p.1 - 1.2).abs() < 1e-9), "{inner:?}");
        let rate = &panels[1].series[0].points;
        assert!(rate[1..rate.len() - 2].iter().all(|p| (p.1 - 4.0).abs() < 1e-9), "{rate:?}");
        // A step plot for an input that switches a few times.
        let few: Vec<(f64, f64)> =
            (0..=100).map(|i| (i as f64, if i < 50 { 0.0 } else { 5e-4 })).collect();
        let panels = input_panels("U", &few, refs);
        assert_eq!(panels.len(), 1);
        assert!(panels[0].title.ends_with(": 1 change of U"), "{}", panels[0].title);
        // U^d drawn, dashed, among the references.
        let ud = panels[0].series.iter().find(|s| s.name.starts_with("U^d")).unwrap();
        assert_eq!((ud.role, ud.points[0].1), (Role::SetPoint, 0.5));
        // Counted as the controller counts: the first command away from U^d is a change.
        let panels = input_panels("U", &few[50..], InputRefs { initial: Some(5e-4), ..refs });
        assert!(panels[0].title.ends_with(": constant"), "{}", panels[0].title);
        let panels = input_panels("U", &few, InputRefs { initial: Some(5e-4), ..refs });
        assert!(panels[0].title.ends_with(": 2 changes of U"), "{}", panels[0].title);
        assert_eq!(panels[0].y_range, Some((0.0, 1.5)));
    }

    #[test]
    fn the_measurement_cloud_is_inside_the_axis_and_events_are_not_joined() {
        // ±50 K around 460 K, the curves within ±1 K: the axis holds the cloud's central 99 %.
        let y: Vec<(f64, f64)> = (0..1000)
            .map(|i| (i as f64, 460.0 + 50.0 * ((i * 37 % 200) as f64 / 100.0 - 1.0)))
            .collect();
        let m = Series::new("y", Role::Measured, y);
        let t = Series::new("T", Role::True, vec![(0.0, 459.0), (999.0, 461.0)]);
        let (y0, y1) = y_extent(&[(&m, m.points.clone()), (&t, t.points.clone())], None);
        assert!(y0 < 411.0 && y1 > 509.0, "({y0}, {y1})");
        // Set points over the curves, events over everything, the truth wider than the estimate.
        assert!(layer(Role::SetPoint) > layer(Role::Estimate));
        assert!(layer(Role::Event) > layer(Role::SetPoint));
        assert!(style_of(Role::True).stroke_width > style_of(Role::Estimate).stroke_width);
    }

    #[test]
    fn a_wide_measurement_cloud_gets_a_close_up_of_the_curves() {
        let y: Vec<(f64, f64)> =
            (0..100).map(|i| (i as f64, 410.0 + (i % 2) as f64 * 100.0)).collect();
        let t = vec![(0.0, 455.0), (99.0, 461.0)];
        let p = Panel::new(
            "T",
            "K",
            vec![Series::new("y", Role::Measured, y), Series::new("T", Role::True, t.clone())],
        );
        let v = with_close_up(p);
        assert_eq!(v.len(), 2);
        assert!(v[1].series.iter().all(|s| s.role != Role::Measured));
        let p = Panel::new("T", "K", vec![Series::new("T", Role::True, t)]);
        assert_eq!(with_close_up(p).len(), 1);
    }

    #[test]
    fn bands_shade_every_panel_and_set_points_are_steps() {
        // Manual at points 20..30, fail-safe from 90 to the end.
        let flags = |r: std::ops::Range<i32>| {
            (0..100).map(|i| (i as f64, r.contains(&i))).collect::<Vec<_>>()
        };
        let manual = bands(BandKind::Manual, &flags(20..30));
        assert_eq!(manual, vec![Band { t0: 20.0, t1: 30.0, kind: BandKind::Manual }]);
        let fail = bands(BandKind::FailSafe, &flags(90..200));
        assert_eq!(fail, vec![Band { t0: 90.0, t1: 99.0, kind: BandKind::FailSafe }]);
        assert!(bands(BandKind::Manual, &flags(0..0)).is_empty());
        // A set point known at three times only: a step at 50, not a slope from 0 to 100.
        let sp =
            Series::new("T^d", Role::SetPoint, vec![(0.0, 460.0), (50.0, 450.0), (100.0, 450.0)]);
        assert_eq!(drawn(&sp), vec![(0.0, 460.0), (50.0, 460.0), (50.0, 450.0), (100.0, 450.0)]);
        let t = Series::new("T", Role::True, vec![(0.0, 455.0), (100.0, 455.0)]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.svg");
        let panels = [Panel::new("a", "K", vec![sp, t.clone()]), Panel::new("b", "K", vec![t])];
        let all: Vec<Band> = manual.iter().chain(&fail).copied().collect();
        write_svg_with_bands(&path, "t", &panels, &all).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        // One translucent rectangle per band and panel, and a swatch each in the first legend.
        let rects = |fill: &str| svg_rects(&svg, fill);
        assert_eq!(rects("#56B4E9").len(), 3, "{svg}");
        assert_eq!(rects("#E69F00").len(), 3, "{svg}");
        assert!(svg.contains("manual U (operator)") && svg.contains("fail-safe U"));
        // The manual band spans t 20..30 of 0..100: a tenth of the plot's width.
        let (w_band, w_fail) = (rects("#56B4E9")[0].1, rects("#E69F00")[0].1);
        assert!((w_fail / w_band - 0.9).abs() < 0.05, "{w_band} {w_fail}");
        assert!(has_vertical_set_point_dash(&svg), "no vertical step in the set point");
    }

    #[test]
    fn ticks_are_short() {
        assert_eq!(format_tick(1.5, 1.5), "1.5");
        assert_eq!(format_tick(460.0, 40.0), "460");
        assert_eq!(format_tick(-0.0000001, 1.0), "0");
    }
}
