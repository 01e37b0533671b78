//! Offline simulation in simulated time: the daemons' own cores, plant and controller, on
//! the in-memory closed loop of [`crate::runtime::closed_loop`], so `sim`'s figures come from
//! the code that runs in production (the codec included) and not from a second implementation.
//!
//! A case runs as `cstrctl hil` would run it (the configs of `scenario::configs_for`, without the
//! case's `hil` overrides), with two differences that make it the paper's scheme in
//! simulated time: the controller ticks once per sample, at the sample's instant, and its
//! command reaches the plant `actuation_delay_s` later (0: at the sample's plant time); and
//! the daemon's safeguards that are not part of the paper's scheme are off or at their least
//! (no innovation gate, plausibility limits at their widest, and a failed filter recovers
//! after one good sample: the command of the failing sample's tick is still fail-safe, where
//! the paper's scheme has no fail-safe at all; the daemon's default of 20 samples, 2 s of
//! maximum cooling after each fail-safe, would move the figures: docs/ESTIMATOR.md). Still the
//! daemon's: fail-safe before the first sample, and the filter integrating with the command
//! actually sent.
//!
//! The deterministic mode (β from the true state) is the oracle. The core never runs it: like
//! `hil`, the case runs the unfiltered law on exact measurements (no noise). For this CSTR β
//! depends on the state only through the temperature (Eq. 35), so that is β of the true
//! state, up to the rounding of the temperature in the datagram; the filter then runs on the
//! exact measurements too, so its figures in this mode are those of noise-free samples.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::core::config::{ConfigError, FieldError};
use crate::core::estimator::Estimate;
use crate::core::model::Model;
use crate::core::model::cstr::{Cstr, param};
use crate::offline::metrics::{self, ControlFigures, Point};
use crate::offline::scenario::{self, CaseSpec, HilSpec};
use crate::runtime::closed_loop::{Pair, PairSpec};
use crate::runtime::controller::ControllerSetup;

/// One sample of a simulated run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// Plant time, s.
    pub t_s: f64,
    /// True dimensionless state.
    pub x: [f64; 2],
    /// Measured (noisy) temperature, K.
    pub y_k: f64,
    /// The filter's estimate after this sample.
    pub estimate: Estimate,
    /// β of the law (NaN in open loop).
    pub beta: f64,
    /// U applied from this sample to the next, cal/(cm² s K).
    pub u: f64,
    /// The filter refused this sample (and was re-initialised).
    pub filter_failed: bool,
    /// The set point in force at this sample, K.
    pub setpoint_k: f64,
    /// Its x^d, dimensionless.
    pub x_desired: [f64; 2],
    /// U was the operator's (manual) from this sample to the next.
    pub manual: bool,
    /// U was fail-safe from this sample to the next.
    pub fail_safe: bool,
}

/// Estimation figures (for every case: the filter runs in every mode).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EstimationFigures {
    /// Mean |T̂ − T| over the last 100 s, K.
    pub final_temperature_error_k: f64,
    /// Mean |ĉ − c| over the last 100 s, mol/cm³.
    pub final_concentration_error_mol_cm3: f64,
    /// Mean |T̂ − T| over plant time 40–50 s, K (convergence within the first 50 s).
    pub temperature_error_40_50s_k: f64,
    /// RMS of T̂ − T from 50 s of plant time to the end, K (the estimator's accuracy once
    /// converged).
    pub rms_temperature_error_k: f64,
    /// RMS of T̂ − T over the first 50 s, K (its convergence).
    pub rms_temperature_error_0_50s_k: f64,
    /// σ of the measurement noise the filter assumed at the last sample, K (the declared or
    /// adaptive one; with the paper's M, the σ it stands for).
    pub final_measurement_sd_k: f64,
    /// Standard deviation of the measurement error y − T over the run, K.
    pub measurement_error_sd_k: f64,
    /// Largest |y − T| over the run, K.
    pub measurement_error_max_k: f64,
    /// Per estimated parameter: final estimate (mean over the last 100 s) and truth.
    pub parameters: BTreeMap<String, ParameterFigure>,
}

/// The final estimate of one parameter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ParameterFigure {
    /// Mean estimate over the last 100 s.
    pub final_estimate: f64,
    /// The plant's true value.
    pub true_value: f64,
    /// Its initial guess.
    pub initial_estimate: f64,
}

/// The summary of one case, as written to `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CaseSummary {
    /// Case name.
    pub name: String,
    /// Control mode.
    pub mode: &'static str,
    /// Noise model.
    pub noise: &'static str,
    /// Samples simulated.
    pub samples: usize,
    /// The control figures.
    #[serde(flatten)]
    pub control: ControlFigures,
    /// The estimation figures.
    pub estimation: EstimationFigures,
    /// Samples the filter refused.
    pub filter_failures: u64,
    /// Covariance inflations by the consistency monitor (0 without one).
    pub consistency_inflations: u64,
    /// Plant time of the sample after which the first inflation was seen, s.
    pub first_inflation_s: Option<f64>,
    /// Fraction of plant time in the law's singular interval (|β| ≤ ε: U = U^d), from the
    /// controller core's counters.
    pub singular_time_fraction: f64,
    /// Moves of U started, requests held by the minimum dwell, and commands cut short by
    /// the rate limit (`control.min_dwell_s`, `control.rate_limit_cal_cm2_s_k_per_s`).
    pub actuator: crate::core::control::ActuatorCounts,
    /// Samples at which the law's caution was computed and at which it sent the other bound
    /// (`control.caution`; zero without it).
    pub caution: crate::core::caution::CautionCounts,
    /// Per set-point change of the case's operator schedule: the settling time after it
    /// (`metrics::settling_after`), s; None: it never settled before the next.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub setpoint_settling_s: Vec<Option<f64>>,
}

/// A finished case.
#[derive(Debug, Clone)]
pub struct CaseRun {
    /// Its spec.
    pub spec: CaseSpec,
    /// Per-sample records.
    pub records: Vec<Record>,
    /// Its summary.
    pub summary: CaseSummary,
    /// T^d, T0 and the like, to draw the records.
    pub model: Cstr,
}

fn case_error(spec: &CaseSpec, field: &str, value: String, allowed: &str) -> ConfigError {
    ConfigError::Invalid {
        file: format!("case {}", spec.name),
        errors: vec![FieldError { field: field.into(), value, allowed: allowed.into() }],
    }
}

/// The closed loop a case runs on (see the module docs), before it runs.
pub fn pair_for(spec: &CaseSpec) -> Result<Pair, ConfigError> {
    let invalid =
        |field: &str, value: String, allowed: &str| case_error(spec, field, value, allowed);
    // `sim` ignores the case's `hil` section (and so writes no key file).
    let case = CaseSpec { hil: HilSpec::default(), ..spec.clone() };
    let cfgs = scenario::configs_for(&case, std::path::Path::new("."))
        .map_err(|e| invalid("hil", e.to_string(), "a case hil can run"))?;
    let (plant, mut ctl) = (cfgs.plant, cfgs.controller);
    ctl.innovation_gate.enabled = false;
    ctl.filter_recovery_samples = 1;
    ctl.plausibility.temperature_min_k = 0.0;
    ctl.plausibility.temperature_max_k = 5000.0;
    let mut pair = PairSpec::from_configs(&plant, &ctl, None);
    pair.controller_period_ns = pair.sample_period_ns;
    pair.deadline_ns = pair.sample_period_ns;
    pair.downlink.latency_ns = (spec.actuation_delay_s / spec.sample_period_s
        * pair.sample_period_ns as f64)
        .round() as u64;
    let core = ControllerSetup::in_process(&format!("case {}", spec.name), ctl)?.core(None, 0);
    let schedule = scenario::schedule(spec)
        .map_err(|errors| ConfigError::Invalid { file: format!("case {}", spec.name), errors })?;
    let mut pair = Pair::new(plant.core(None, 0), core, pair)
        .map_err(|e| invalid("sample_period_s", e.to_string(), "at least 1 ns of wall time"))?;
    pair.schedule_operator(schedule.iter().map(|c| (c.at_s, c.command)));
    Ok(pair)
}

/// Run one case.
pub fn run_case(spec: &CaseSpec) -> Result<CaseRun, ConfigError> {
    let invalid =
        |field: &str, value: String, allowed: &str| case_error(spec, field, value, allowed);
    let mut pair = pair_for(spec)?;
    pair.run_to_end();
    let plant = *pair.plant().model();
    let mut by_seq = vec![None; pair.samples().len()];
    for a in pair.accepted() {
        if let Some(slot) = by_seq.get_mut(a.seq as usize) {
            slot.get_or_insert(*a);
        }
    }
    let mut records = Vec::with_capacity(pair.samples().len());
    for (s, a) in pair.samples().iter().zip(&by_seq) {
        if !(s.x[0].is_finite() && s.x[1].is_finite()) {
            return Err(invalid(
                "plant",
                format!("a non-finite state at t = {} s", s.t_s),
                "a plant that stays finite (check physical and substeps)",
            ));
        }
        let Some(a) = a else {
            return Err(invalid(
                "filter",
                format!("sample {} (t = {} s) refused by the controller", s.seq, s.t_s),
                "a case whose every sample the controller accepts",
            ));
        };
        records.push(Record {
            t_s: s.t_s,
            x: s.x,
            y_k: s.measured_k,
            estimate: a.estimate,
            beta: a.beta,
            // The command of the tick that took the sample: U from then to the next one.
            u: pair.ticks()[a.tick as usize].command.u_cal_cm2_s_k,
            filter_failed: a.filter_failed,
            setpoint_k: a.setpoint_k,
            x_desired: a.x_desired,
            manual: a.manual,
            fail_safe: pair.ticks()[a.tick as usize].command.mode
                == crate::core::protocol::Mode::FailSafe,
        });
    }
    let failures = pair.controller().counters().filter_failures;
    let mut summary = summarize(spec, &plant, &records, failures);
    let counters = pair.controller().counters();
    summary.consistency_inflations = counters.consistency_inflations;
    summary.singular_time_fraction = counters.law_figures().singular_time_fraction;
    summary.actuator = counters.actuator;
    summary.caution = counters.caution;
    summary.first_inflation_s = pair
        .ticks()
        .iter()
        .find(|t| t.counters.consistency_inflations > 0)
        .and_then(|t| t.record.sample.map(|s| s.plant_time_s));
    Ok(CaseRun { spec: spec.clone(), records, summary, model: plant })
}

/// Root mean square (NaN when empty).
fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (n, s) = v.fold((0usize, 0.0), |(n, s), e| (n + 1, s + e * e));
    (s / n as f64).sqrt()
}

fn summarize(spec: &CaseSpec, m: &Cstr, records: &[Record], failures: u64) -> CaseSummary {
    let points: Vec<Point> = records
        .iter()
        .map(|r| Point {
            t_s: r.t_s,
            x: r.x,
            temperature_k: m.temperature(r.x[1]),
            u: r.u,
            setpoint_k: r.setpoint_k,
            x_desired: r.x_desired,
        })
        .collect();
    let tau_s = m.seconds_per_time_unit();
    let control = metrics::control_figures(&points, tau_s);
    let changes: Vec<f64> =
        spec.operator.iter().filter(|o| o.setpoint_k.is_some()).map(|o| o.at_s).collect();
    let setpoint_settling_s = metrics::settling_after(&points, &changes);
    let t_end = records.last().map_or(0.0, |r| r.t_s);
    let last = |r: &&Record| r.t_s >= t_end - metrics::FINAL_WINDOW_S;
    let t_err = |r: &Record| (m.temperature(r.estimate.x[1]) - m.temperature(r.x[1])).abs();
    let c_err = |r: &Record| (r.estimate.x[0] - r.x[0]).abs() * m.scales.c0;
    let meas: Vec<f64> = records.iter().map(|r| r.y_k - m.temperature(r.x[1])).collect();
    let mut parameters = BTreeMap::new();
    for (j, name) in spec.filter.estimate.iter().enumerate() {
        let i = param::NAMES.iter().position(|n| n == name).unwrap_or(0);
        let vals: Vec<f64> = records.iter().filter(last).map(|r| r.estimate.params[j]).collect();
        let truth = crate::core::model::augmented::Parametric::get(m, i);
        parameters.insert(
            name.clone(),
            ParameterFigure {
                final_estimate: metrics::mean(&vals),
                true_value: truth,
                initial_estimate: records.first().map_or(f64::NAN, |r| r.estimate.params[j]),
            },
        );
    }
    let estimation = EstimationFigures {
        final_temperature_error_k: metrics::mean(
            &records.iter().filter(last).map(t_err).collect::<Vec<_>>(),
        ),
        final_concentration_error_mol_cm3: metrics::mean(
            &records.iter().filter(last).map(c_err).collect::<Vec<_>>(),
        ),
        temperature_error_40_50s_k: metrics::mean(
            &records
                .iter()
                .filter(|r| (40.0..=50.0).contains(&r.t_s))
                .map(t_err)
                .collect::<Vec<_>>(),
        ),
        rms_temperature_error_k: rms(records.iter().filter(|r| r.t_s >= 50.0).map(t_err)),
        rms_temperature_error_0_50s_k: rms(records.iter().filter(|r| r.t_s < 50.0).map(t_err)),
        final_measurement_sd_k: records.last().map_or(f64::NAN, |r| r.estimate.measurement_sd_k),
        measurement_error_sd_k: metrics::std_dev(&meas),
        measurement_error_max_k: meas.iter().fold(0.0, |a: f64, b| a.max(b.abs())),
        parameters,
    };
    CaseSummary {
        name: spec.name.clone(),
        mode: spec.mode.as_str(),
        noise: spec.noise.label(),
        samples: records.len(),
        control,
        estimation,
        filter_failures: failures,
        consistency_inflations: 0,
        first_inflation_s: None,
        singular_time_fraction: f64::NAN,
        actuator: Default::default(),
        caution: Default::default(),
        setpoint_settling_s,
    }
}
