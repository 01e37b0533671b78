//! `cstrctl plot`: figures of a daemon run, from its recording (replayed to get the estimates)
//! or its telemetry CSV, drawn as the sim's are (`crate::offline::plot`).
//!
//! Three figures in the output directory: `control.svg` (T measured and estimated, ĉ, U, β),
//! `estimator.svg` (the innovations with the gate, P's diagonal) and `timing.svg` (wakeup
//! latency, deadline misses and skipped starts), all over the run's wall time: seconds after
//! the first tick, whose UTC clock time (from a recording) the axis names, so that a moment
//! in the figure can be found among the journal's timestamps.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};

use crate::core::operator::{Authority, OperatorView};
use crate::core::protocol::Mode;
use crate::offline::plot::{
    BandKind, InputRefs, Panel, Role, Series, bands, input_panels, write_svg, write_svg_with_bands,
};
use crate::runtime::controller::rt_loop::TickRecord;
use crate::runtime::controller::{ControllerConfig, ControllerSetup};

/// One tick of a run, as the figures need it.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Scheduled start, monotonic ns.
    pub scheduled_ns: u64,
    /// Wakeup latency, µs.
    pub wakeup_latency_us: f64,
    /// Missed its deadline.
    pub missed: bool,
    /// Starts skipped after it.
    pub skipped: u64,
    /// Samples accepted in it.
    pub new_samples: u32,
    /// The newest sample's sequence number.
    pub sample_seq: Option<u64>,
    /// Its temperature, K.
    pub y_k: f64,
    /// Its innovation, K.
    pub innovation_k: f64,
    /// ĉ, mol/cm³.
    pub c_hat_mol_cm3: f64,
    /// T̂, K.
    pub temperature_hat_k: f64,
    /// P's diagonal (dimensionless).
    pub p_diag: Vec<f64>,
    /// β.
    pub beta: f64,
    /// U commanded.
    pub u_cal_cm2_s_k: f64,
    /// Fail-safe (the command's mode; a trip commands it too).
    pub fail_safe: bool,
    /// Tripped: the latched trip's most cooling (replayed; from a telemetry CSV, a fail-safe
    /// row without a fail-safe reason, which only a trip commands).
    pub tripped: bool,
    /// The set point in force, K (NaN: not known, the config's is drawn).
    pub setpoint_k: f64,
    /// Its steady-state concentration c^d, mol/cm³ (NaN: not known).
    pub c_d_mol_cm3: f64,
    /// An operator held U (manual).
    pub manual: bool,
}

impl Row {
    /// The row of a tick record.
    pub fn of(r: &TickRecord, cfg: &ControllerConfig) -> Row {
        let m = cfg.physical.groups();
        let n = cfg.filter.dimension();
        Row {
            scheduled_ns: r.timing.scheduled_ns,
            wakeup_latency_us: r.outcome.wakeup_latency_ns as f64 / 1000.0,
            missed: r.outcome.missed,
            skipped: r.skipped,
            new_samples: r.new_samples,
            sample_seq: r.sample.map(|l| l.seq),
            y_k: r.sample.map_or(f64::NAN, |l| l.temperature_k),
            innovation_k: r.sample.map_or(f64::NAN, |l| l.innovation_k),
            c_hat_mol_cm3: m.concentration(r.estimate.x[0]),
            temperature_hat_k: m.temperature(r.estimate.x[1]),
            p_diag: r.estimate.p_diag[..n].to_vec(),
            beta: r.beta,
            u_cal_cm2_s_k: r.u_cal_cm2_s_k,
            fail_safe: r.mode != Mode::Normal,
            tripped: false,
            setpoint_k: f64::NAN,
            c_d_mol_cm3: f64::NAN,
            manual: false,
        }
    }

    /// This row with the operator's settings in force at its tick, and whether the reactor
    /// was tripped.
    pub fn with_operator(self, v: &OperatorView, tripped: bool) -> Row {
        Row {
            tripped,
            setpoint_k: v.setpoint.current_k,
            c_d_mol_cm3: v.setpoint.c_d_mol_cm3,
            manual: v.authority == Authority::Manual,
            ..self
        }
    }
}

/// The rows of a telemetry CSV (`telemetry_path`), P's diagonal from its `pII` columns.
pub fn read_telemetry_rows(path: &Path) -> Result<Vec<Row>> {
    let mut r =
        csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let headers = r.headers().with_context(|| format!("{}: no header", path.display()))?.clone();
    let col = |name: &str| {
        headers.iter().position(|h| h == name).ok_or_else(|| {
            anyhow!("{}: no column {name:?}: not a cstrctl telemetry file", path.display())
        })
    };
    let cols = [
        "scheduled_ns",
        "wakeup_latency_us",
        "missed",
        "skipped",
        "new_samples",
        "sample_seq",
        "y_k",
        "innovation_k",
        "c_hat_mol_cm3",
        "temperature_hat_k",
        "beta",
        "u_cal_cm2_s_k",
        "mode",
    ]
    .map(col);
    let [sched, wake, missed, skipped, new, seq, y, inn, c, t, beta, u, mode] = cols;
    let (sched, wake, missed, skipped, new, seq, y, inn, c, t, beta, u, mode) =
        (sched?, wake?, missed?, skipped?, new?, seq?, y?, inn?, c?, t?, beta?, u?, mode?);
    // Older files have no reasons column: a trip is then drawn as fail-safe.
    let reasons = headers.iter().position(|h| h == "fail_safe_reasons");
    let p_cols: Vec<usize> =
        (0..).map_while(|i| headers.iter().position(|h| h == format!("p{i}{i}"))).collect();
    let mut rows = Vec::new();
    for (i, rec) in r.records().enumerate() {
        let line = i + 2;
        let rec = rec.with_context(|| format!("{}: line {line}", path.display()))?;
        let f = |k: usize| -> Result<f64> {
            let s = rec.get(k).unwrap_or("");
            if s.is_empty() {
                // Not defined yet (before the first sample): not drawn.
                return Ok(f64::NAN);
            }
            s.parse::<f64>().map_err(|_| {
                anyhow!(
                    "{}: line {line}, column {}: {s:?} is not a number",
                    path.display(),
                    &headers[k]
                )
            })
        };
        let n = |k: usize| -> Result<u64> {
            let s = rec.get(k).unwrap_or("");
            s.parse::<u64>().map_err(|_| {
                anyhow!(
                    "{}: line {line}, column {}: {s:?} is not an integer",
                    path.display(),
                    &headers[k]
                )
            })
        };
        rows.push(Row {
            scheduled_ns: n(sched)?,
            wakeup_latency_us: f(wake)?,
            missed: n(missed)? != 0,
            skipped: n(skipped)?,
            new_samples: n(new)? as u32,
            sample_seq: match rec.get(seq).unwrap_or("") {
                "" => None,
                _ => Some(n(seq)?),
            },
            y_k: f(y)?,
            innovation_k: f(inn)?,
            c_hat_mol_cm3: f(c)?,
            temperature_hat_k: f(t)?,
            p_diag: p_cols.iter().map(|&k| f(k)).collect::<Result<_>>()?,
            beta: f(beta)?,
            u_cal_cm2_s_k: f(u)?,
            fail_safe: rec.get(mode) != Some("normal"),
            tripped: rec.get(mode) != Some("normal")
                && reasons.is_some_and(|k| rec.get(k).is_some_and(str::is_empty)),
            // The telemetry has no operator columns: the config's set point is drawn.
            setpoint_k: f64::NAN,
            c_d_mol_cm3: f64::NAN,
            manual: false,
        });
    }
    if rows.is_empty() {
        bail!("{}: no rows", path.display());
    }
    Ok(rows)
}

/// `unix_ns` as `YYYY-MM-DD HH:MM:SS.mmm` UTC (the journal's clock; days to a civil date by
/// H. Hinnant's `civil_from_days`).
pub fn utc(unix_ns: u64) -> String {
    let secs = unix_ns / 1_000_000_000;
    let ms = (unix_ns / 1_000_000) % 1000;
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}.{ms:03}", rem / 3600, rem % 3600 / 60, rem % 60)
}

/// Draw `rows` of a run under `cfg` into `out`; the files written. `first_tick_unix_ns`: the
/// clock time of the first row, when known, named on the x axis.
pub fn draw(
    rows: &[Row],
    cfg: &ControllerConfig,
    title: &str,
    first_tick_unix_ns: Option<u64>,
    out: &Path,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let x_label = match first_tick_unix_ns {
        Some(ns) => format!("s after the first tick, {} UTC", utc(ns)),
        None => "s after the first tick".to_string(),
    };
    let t0 = rows.first().map_or(0, |r| r.scheduled_ns);
    let t = |r: &Row| r.scheduled_ns.saturating_sub(t0) as f64 * 1e-9;
    let model = cfg.physical.groups();
    // The ticks that took a new sample (the first tick to show each one).
    let mut fresh: Vec<&Row> = Vec::new();
    for r in rows {
        if r.new_samples > 0
            && r.sample_seq.is_some()
            && fresh.last().is_none_or(|l| l.sample_seq != r.sample_seq)
        {
            fresh.push(r);
        }
    }
    let pts = |f: &dyn Fn(&Row) -> f64| rows.iter().map(|r| (t(r), f(r))).collect::<Vec<_>>();
    let fresh_pts =
        |f: &dyn Fn(&Row) -> f64| fresh.iter().map(|r| (t(r), f(r))).collect::<Vec<_>>();
    let t_hat = pts(&|r| r.temperature_hat_k);
    let c_hat = pts(&|r| r.c_hat_mol_cm3);
    let td = model.temperature(cfg.control.law(&model).x_desired[1]);
    let cd = model.concentration(cfg.control.law(&model).x_desired[0]);
    // The set point in force at each tick when the replay knows it (drawn as a step at each
    // operator change), else the config's, level.
    let (td_series, cd_series) = if rows.iter().any(|r| r.setpoint_k.is_finite()) {
        (
            Series::new("T^d (set point in force)", Role::SetPoint, pts(&|r| r.setpoint_k)),
            Series::new("c^d (its steady state)", Role::SetPoint, pts(&|r| r.c_d_mol_cm3)),
        )
    } else {
        (
            Series::level(format!("T^d = {td:.2} K"), Role::SetPoint, td, &t_hat),
            Series::level("c^d", Role::SetPoint, cd, &c_hat),
        )
    };
    let mut control = crate::offline::plot::with_close_up(Panel::new(
        format!("{title}: temperature"),
        "T (K)",
        vec![
            Series::new("y (measured)", Role::Measured, fresh_pts(&|r| r.y_k)),
            Series::new("T̂ (estimate)", Role::Estimate, t_hat.clone()),
            td_series,
        ],
    ));
    control.extend([Panel::new(
        "concentration",
        "c (mol/cm³)",
        vec![Series::new("ĉ (estimate)", Role::Estimate, c_hat.clone()), cd_series],
    )]);
    control.extend(input_panels(
        "U commanded",
        &pts(&|r| r.u_cal_cm2_s_k),
        InputRefs {
            lower: cfg.control.u_lower_cal_cm2_s_k,
            upper: cfg.control.u_upper_cal_cm2_s_k,
            design: model.u_physical(1.0),
            // The core's U before its first command is U^d: its `u_changes` counts from there.
            initial: Some(model.u_physical(1.0)),
        },
    ));
    control.push(Panel::new(
        "switching function",
        "β",
        vec![
            Series::new("β", Role::Estimate, pts(&|r| r.beta)),
            Series::level("0", Role::Bound, 0.0, &t_hat),
        ],
    ));
    control.push(Panel {
        y_range: Some((-0.05, 1.05)),
        ..Panel::new(
            "fail-safe",
            "1: fail-safe",
            vec![Series::new("fail-safe", Role::Input, pts(&|r| f64::from(u8::from(r.fail_safe))))],
        )
    });
    let g = &cfg.innovation_gate;
    let t0k = model.scales.t0;
    // The gate: NIS = r² / (P₂₂ + R) ≤ threshold, in K: |r| ≤ T0 √(threshold (P₂₂ + R)).
    let gate = |r: &Row| {
        let p = r.p_diag.get(1).copied().unwrap_or(f64::NAN);
        t0k * (g.threshold * (p + (g.noise_sd_k / t0k).powi(2))).sqrt()
    };
    let mut inn =
        vec![Series::new("innovation y − h(x̂)", Role::Measured, fresh_pts(&|r| r.innovation_k))];
    if g.enabled {
        inn.push(Series::new("gate +", Role::SetPoint, pts(&gate)));
        inn.push(Series::new("gate −", Role::SetPoint, pts(&|r| -gate(r))));
    }
    let mut estimator = vec![Panel::new(
        format!("{title}: innovations{}", if g.enabled { " and the gate" } else { " (gate off)" }),
        "K",
        inn,
    )];
    let names = ["c", "T", "p1", "p2", "p3", "p4"];
    let mut params = vec!["c".to_string(), "T".to_string()];
    params.extend(cfg.filter.estimate.iter().cloned());
    for i in 0..rows.first().map_or(0, |r| r.p_diag.len()) {
        let name = params.get(i).map_or(names[i.min(5)], String::as_str);
        estimator.push(Panel::new(
            format!("P's diagonal: {name}"),
            format!("log10 P{i}{i}"),
            vec![Series::new(
                format!("log10 P{i}{i}"),
                Role::Estimate,
                pts(&|r| r.p_diag.get(i).copied().unwrap_or(f64::NAN).log10()),
            )],
        ));
    }
    let missed: Vec<(f64, f64)> =
        rows.iter().filter(|r| r.missed).map(|r| (t(r), r.wakeup_latency_us)).collect();
    let skipped: Vec<(f64, f64)> =
        rows.iter().filter(|r| r.skipped > 0).map(|r| (t(r), r.skipped as f64)).collect();
    let timing = vec![
        Panel::new(
            format!(
                "{title}: wakeup latency ({} deadline misses)",
                rows.iter().filter(|r| r.missed).count()
            ),
            "µs",
            vec![
                Series::new("wakeup latency", Role::Estimate, pts(&|r| r.wakeup_latency_us)),
                Series::new("ticks that missed", Role::Event, missed),
            ],
        ),
        Panel::new(
            format!("starts skipped ({} in all)", rows.iter().map(|r| r.skipped).sum::<u64>()),
            "starts",
            vec![Series::new("skipped after the tick", Role::Event, skipped)],
        ),
    ];
    // Who set U, shaded across the control figure, each tick in one band at most: a trip
    // (over everything), else the controller's fail-safe (over the operator), else the
    // operator's manual U (issue 34: a trip was shaded as "fail-safe U").
    let flag = |f: &dyn Fn(&Row) -> bool| rows.iter().map(|r| (t(r), f(r))).collect::<Vec<_>>();
    let mut shaded = bands(BandKind::Trip, &flag(&|r| r.tripped));
    shaded.extend(bands(BandKind::FailSafe, &flag(&|r| r.fail_safe && !r.tripped)));
    shaded.extend(bands(BandKind::Manual, &flag(&|r| r.manual && !r.fail_safe)));
    let mut written = Vec::new();
    let p = out.join("control.svg");
    write_svg_with_bands(&p, &x_label, &control, &shaded)?;
    written.push(p);
    for (name, panels) in [("estimator", estimator), ("timing", timing)] {
        let p = out.join(format!("{name}.svg"));
        write_svg(&p, &x_label, &panels)?;
        written.push(p);
    }
    Ok(written)
}

/// `cstrctl plot`: a recording (file or directory: replayed) or a telemetry CSV (with the
/// controller config of the run, for the bounds, set points and gate; default: the defaults).
pub fn run(
    input: &Path,
    out: &Path,
    config: Option<&Path>,
    key_file: Option<&Path>,
) -> Result<(Vec<PathBuf>, String)> {
    let is_csv = input.extension().is_some_and(|e| e == "csv");
    if is_csv {
        let cfg = match config {
            Some(c) => ControllerSetup::load(c)?.into_config(),
            None => ControllerConfig::default(),
        };
        let rows = read_telemetry_rows(input)?;
        let title = input.file_name().map_or("run".into(), |n| n.to_string_lossy().into_owned());
        let files = draw(&rows, &cfg, &title, None, out)?;
        return Ok((files, format!("{} telemetry rows", rows.len())));
    }
    let files = crate::offline::replay::resolve(&[input.to_path_buf()])?;
    let l = crate::offline::replay::load(&files)?;
    let cfg = crate::offline::replay::recorded_config(&l)?;
    let key = key_file.map(crate::runtime::files::load_key).transpose()?;
    let o = crate::offline::replay::replay(
        &l,
        crate::offline::replay::Options { key, other: None, keep_ticks: true },
    )?;
    if o.ticks.is_empty() {
        bail!(
            "{}: no ticks to draw{}",
            input.display(),
            o.stopped.map_or(String::new(), |s| format!(" ({s})"))
        );
    }
    let rows: Vec<Row> = o
        .ticks
        .iter()
        .zip(&o.operator)
        .zip(&o.tripped)
        .map(|((r, v), &tripped)| Row::of(r, &cfg).with_operator(v, tripped))
        .collect();
    // The run id is the recorder's start, unix ns, taken as the core started: the first
    // tick's clock time is that plus the tick's offset from the core's start.
    let started = l.header.run_id.parse::<u64>().ok();
    let first =
        o.ticks.first().map(|r| r.timing.scheduled_ns.saturating_sub(l.header.core_start_ns));
    let first_unix = started.zip(first).map(|(s, d)| s + d);
    let title = match first_unix {
        Some(ns) => format!("controller run of {} UTC", &utc(ns)[..19]),
        None => format!("run {}", l.header.run_id),
    };
    let drawn = draw(&rows, &cfg, &title, first_unix, out)?;
    let mut note = format!("{} ticks replayed", rows.len());
    if !o.exact() {
        note += &format!(
            "; the replay was not exact ({}): the figures stop there",
            o.stopped
                .clone()
                .or(o.mismatch.map(|m| format!("mismatch at tick {}", m.tick)))
                .unwrap_or_default()
        );
    }
    Ok((drawn, note))
}

#[cfg(test)]
mod tests {
    #[test]
    fn clock_times_read_as_the_journal_prints_them() {
        // A run id in Unix ns, as the recorder names its files (`date -u -d @1797481460`).
        assert_eq!(super::utc(1_797_481_460_278_069_759), "2026-12-17 04:24:20.278");
        assert_eq!(super::utc(0), "1970-01-01 00:00:00.000");
        assert_eq!(super::utc(951_782_400_000_000_000), "2000-02-29 00:00:00.000");
    }
}
