//! Figures of merit of a run, from its time series: the same code for `sim` and `hil`.

use serde::Serialize;

/// One sample of a closed-loop run, as the metrics need it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// Plant time, s.
    pub t_s: f64,
    /// True dimensionless state x1, x2.
    pub x: [f64; 2],
    /// True temperature, K.
    pub temperature_k: f64,
    /// Applied U, cal/(cm² s K).
    pub u: f64,
    /// The set point in force, K (T^d of the design point unless an operator moved it).
    pub setpoint_k: f64,
    /// The set point's x^d, dimensionless (zero at the design point).
    pub x_desired: [f64; 2],
}

/// The control figures of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ControlFigures {
    /// ∫ |x − x^d|² dτ of the true state, against the set point in force, dimensionless
    /// (τ = t q/V).
    pub ise: f64,
    /// Mean |T − T^d| over the last 100 s of plant time (the whole run if shorter), against the
    /// set point in force, K.
    pub final_mean_abs_temperature_error_k: f64,
    /// Plant time after which |T − T^d| (the set point in force) stays below 1 K; None if it
    /// never does.
    pub settling_time_s: Option<f64>,
    /// Number of changes of U.
    pub switches: u64,
    /// Changes of U per minute of plant time.
    pub switches_per_minute: f64,
    /// Time-averaged U, cal/(cm² s K) (each sample's U held to the next sample).
    pub mean_u_cal_cm2_s_k: f64,
}

/// Settling band of `settling_time_s`, K.
pub const SETTLING_BAND_K: f64 = 1.0;
/// Final window of `final_mean_abs_temperature_error_k`, s.
pub const FINAL_WINDOW_S: f64 = 100.0;

/// Compute the control figures; `tau_s` is the residence time (seconds per unit τ). Each
/// point's error is against its own set point.
pub fn control_figures(points: &[Point], tau_s: f64) -> ControlFigures {
    let mut ise = 0.0;
    for w in points.windows(2) {
        let e = |p: &Point| {
            let (a, b) = (p.x[0] - p.x_desired[0], p.x[1] - p.x_desired[1]);
            a * a + b * b
        };
        ise += 0.5 * (e(&w[0]) + e(&w[1])) * (w[1].t_s - w[0].t_s) / tau_s;
    }
    let t_end = points.last().map_or(0.0, |p| p.t_s);
    let final_errs: Vec<f64> = points
        .iter()
        .filter(|p| p.t_s >= t_end - FINAL_WINDOW_S)
        .map(|p| (p.temperature_k - p.setpoint_k).abs())
        .collect();
    let final_mean = mean(&final_errs);
    let settling_time_s = match points
        .iter()
        .rposition(|p| (p.temperature_k - p.setpoint_k).abs() >= SETTLING_BAND_K)
    {
        None => points.first().map(|p| p.t_s),
        Some(i) if i + 1 < points.len() => Some(points[i + 1].t_s),
        Some(_) => None,
    };
    let switches = points.windows(2).filter(|w| w[0].u != w[1].u).count() as u64;
    let span_s = points.last().zip(points.first()).map_or(0.0, |(l, f)| l.t_s - f.t_s);
    let u_dt: f64 = points.windows(2).map(|w| w[0].u * (w[1].t_s - w[0].t_s)).sum();
    let per_span = |x: f64| if span_s > 0.0 { x / span_s } else { f64::NAN };
    ControlFigures {
        ise,
        final_mean_abs_temperature_error_k: final_mean,
        settling_time_s,
        switches,
        switches_per_minute: per_span(switches as f64 * 60.0),
        mean_u_cal_cm2_s_k: per_span(u_dt),
    }
}

/// For each change of the set point at plant time `changes_s[i]` (in order), how long after it
/// |T − T^d| (the set point in force) stays below [`SETTLING_BAND_K`] until the next change
/// or the end, s; None where it never does in that span. A ramp's time is in its figure.
pub fn settling_after(points: &[Point], changes_s: &[f64]) -> Vec<Option<f64>> {
    changes_s
        .iter()
        .enumerate()
        .map(|(i, &from)| {
            let until = changes_s.get(i + 1).copied().unwrap_or(f64::INFINITY);
            let span: Vec<&Point> =
                points.iter().filter(|p| p.t_s >= from && p.t_s < until).collect();
            let out = |p: &&Point| (p.temperature_k - p.setpoint_k).abs() >= SETTLING_BAND_K;
            match span.iter().rposition(out) {
                None => span.first().map(|p| p.t_s - from),
                Some(j) if j + 1 < span.len() => Some(span[j + 1].t_s - from),
                Some(_) => None,
            }
        })
        .collect()
}

/// Arithmetic mean; NaN for no values.
pub fn mean(v: &[f64]) -> f64 {
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

/// Sample standard deviation; NaN for fewer than two values.
pub fn std_dev(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return f64::NAN;
    }
    let m = mean(v);
    (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pt(t_s: f64, x2: f64, u: f64) -> Point {
        Point {
            t_s,
            x: [0.0, x2],
            temperature_k: 460.0 + 350.0 * x2,
            u,
            setpoint_k: 460.0,
            x_desired: [0.0; 2],
        }
    }

    /// Against the set point in force: an error that is the set point's own is none, and each
    /// change's settling counts from the change to the last exit from the band before the next.
    #[test]
    fn ise_and_settling_are_against_the_set_point_in_force() {
        let pts: Vec<Point> = (0..=300)
            .map(|i| {
                let t = i as f64;
                // The set point steps to 450 K at 100 s and back at 200 s; T follows 10 s late.
                let sp = |t: f64| if (100.0..200.0).contains(&t) { 450.0 } else { 460.0 };
                let temp = sp(t - 10.0);
                let xd = (sp(t) - 460.0) / 350.0;
                Point {
                    t_s: t,
                    x: [0.0, (temp - 460.0) / 350.0],
                    temperature_k: temp,
                    u: 1.0,
                    setpoint_k: sp(t),
                    x_desired: [0.0, xd],
                }
            })
            .collect();
        let f = control_figures(&pts, 100.0);
        // 10 s off by 10 K twice: 2 · (10/350)² · 10 s / 100 s per unit τ.
        let want = 2.0 * (10.0_f64 / 350.0).powi(2) * 10.0 / 100.0;
        assert!((f.ise - want).abs() < 1e-12, "{} vs {want}", f.ise);
        // The last 100 s (200..=300 s, 101 points) hold the 10 late points of the step back.
        assert!((f.final_mean_abs_temperature_error_k - 100.0 / 101.0).abs() < 1e-12);
        assert_eq!(settling_after(&pts, &[100.0, 200.0]), vec![Some(10.0), Some(10.0)]);
        // A change at 105 s has the step back at 200 s in its span: it settles at 210 s.
        assert_eq!(settling_after(&pts, &[100.0, 105.0]), vec![None, Some(105.0)]);
    }

    #[test]
    fn ise_of_a_constant_error_is_error_squared_times_duration_in_tau() {
        let pts: Vec<Point> = (0..=100).map(|i| pt(i as f64, 0.1, 1.0)).collect();
        let f = control_figures(&pts, 100.0);
        assert!((f.ise - 0.01 * 1.0).abs() < 1e-12, "{}", f.ise);
        assert_eq!(f.switches, 0);
        assert_eq!(f.settling_time_s, None);
        assert!((f.final_mean_abs_temperature_error_k - 35.0).abs() < 1e-9);
    }

    #[test]
    fn settling_time_is_the_first_sample_after_the_last_excursion() {
        let mut pts: Vec<Point> = (0..10).map(|i| pt(i as f64, 0.0, (i % 2) as f64)).collect();
        pts[3].temperature_k = 462.0;
        let f = control_figures(&pts, 100.0);
        assert_eq!(f.settling_time_s, Some(4.0));
        assert_eq!(f.switches, 9);
        // 9 changes in 9 s; U = 0, 1, 0, … held for 1 s each: 4 of the 9 seconds at 1.
        assert!((f.switches_per_minute - 60.0).abs() < 1e-12);
        assert!((f.mean_u_cal_cm2_s_k - 4.0 / 9.0).abs() < 1e-12);
        pts[3].temperature_k = 460.0;
        assert_eq!(control_figures(&pts, 100.0).settling_time_s, Some(0.0));
    }
}
