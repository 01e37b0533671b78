//! Offline simulation in simulated time: plant, noise, filter and controller in one process,
//! no sockets, no clock. The loop mirrors the daemon's: at each sample the filter takes the
//! measurement, the law picks u, and the plant integrates with that u held until the next.

use std::collections::BTreeMap;

use nalgebra::{Vector1, Vector2};
use serde::Serialize;

use crate::config::ConfigError;
use crate::control::ControlMode;
use crate::estimator::{Estimate, Estimator};
use crate::integrate::{Integrator, IntegratorConfig};
use crate::metrics::{self, ControlFigures, Point};
use crate::model::Model;
use crate::model::cstr::{Cstr, param};
use crate::noise::Noise;
use crate::scenario::CaseSpec;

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
    /// Plant time of the first inflation, s.
    pub first_inflation_s: Option<f64>,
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

/// Run one case.
pub fn run_case(spec: &CaseSpec) -> Result<CaseRun, ConfigError> {
    let invalid = |errors| ConfigError::Invalid { file: format!("case {}", spec.name), errors };
    let plant = spec.plant.physical.groups();
    let x_true0 =
        plant.to_state(spec.plant.initial_concentration_mol_cm3, spec.plant.initial_temperature_k);
    let mut est =
        Estimator::new(&spec.filter, plant, x_true0, spec.sample_period_s).map_err(invalid)?;
    let c = &spec.control;
    let law = c.law(&plant);
    let mut noise = Noise::new(spec.noise, plant.psi, plant.scales.t0, spec.seed);
    let mut integ = Integrator::new(IntegratorConfig::Rk4 { substeps: spec.plant.substeps });
    let tau_s = plant.seconds_per_time_unit();
    let n = (spec.duration_s / spec.sample_period_s).round() as usize;
    let mut records = Vec::with_capacity(n + 1);
    let mut x = x_true0;
    let mut u_prev = plant.u_of(c.open_loop_u_cal_cm2_s_k);
    let mut failures = 0;
    let mut first_inflation = None;
    // The true plant, whose parameters may step during the run; the filter keeps `plant`.
    let mut truth = plant;
    let steps = spec.plant.steps();
    let mut next_step = 0;
    for k in 0..=n {
        let t_s = k as f64 * spec.sample_period_s;
        let y = noise.measure(x[1]);
        let filter_failed = match est.handle_sample(t_s, u_prev, y) {
            Ok(o) => {
                if o.inflated.is_some() && first_inflation.is_none() {
                    first_inflation = Some(t_s);
                }
                false
            }
            Err(_) => {
                est.reset_keep_estimate(t_s);
                failures += 1;
                true
            }
        };
        let e = est.estimate();
        let (beta, u) = match spec.mode {
            ControlMode::OpenLoop => (f64::NAN, plant.u_of(c.open_loop_u_cal_cm2_s_k)),
            ControlMode::Filtered => {
                let (b, u) = law.compute(&est.control_model(), &Vector2::new(e.x[0], e.x[1]));
                (b[0], u[0])
            }
            ControlMode::Unfiltered => {
                let xs = plant.state_from_measurement(&Vector1::new(y), &Vector2::zeros());
                let (b, u) = law.compute(&plant, &xs);
                (b[0], u[0])
            }
            ControlMode::Deterministic => {
                let (b, u) = law.compute(&truth, &x);
                (b[0], u[0])
            }
        };
        records.push(Record {
            t_s,
            x: [x[0], x[1]],
            y_k: plant.temperature(y),
            estimate: e,
            beta,
            u: plant.u_physical(u),
            filter_failed,
        });
        if k < n {
            // The command takes effect `actuation_delay_s` after the sample (0: at once).
            let d = spec.actuation_delay_s.min(spec.sample_period_s) / tau_s;
            let dt = spec.sample_period_s / tau_s;
            let t = t_s / tau_s;
            for (a, b, uu) in [(t, t + d, u_prev), (t + d, t + dt, u)] {
                let uu = Vector1::new(uu);
                // A parameter step applies from the first interval that starts at or after it.
                while let Some(&(at, i, v)) = steps.get(next_step) {
                    if at / tau_s > a {
                        break;
                    }
                    crate::model::augmented::Parametric::<2, 1>::set(&mut truth, i, v);
                    next_step += 1;
                }
                let m = truth;
                x = integ.integrate(|_, x: &Vector2<f64>| m.f(x, &uu), a, x, b).map_err(|e| {
                    invalid(vec![crate::config::FieldError {
                        field: "plant".into(),
                        value: format!("integration failed at t = {t_s} s: {e}"),
                        allowed: "a plant that stays finite (check physical and substeps)".into(),
                    }])
                })?;
            }
        }
        u_prev = u;
    }
    let mut summary = summarize(spec, &plant, &records, failures);
    summary.consistency_inflations = est.inflations();
    summary.first_inflation_s = first_inflation;
    Ok(CaseRun { spec: spec.clone(), records, summary, model: plant })
}

fn summarize(spec: &CaseSpec, m: &Cstr, records: &[Record], failures: u64) -> CaseSummary {
    let points: Vec<Point> = records
        .iter()
        .map(|r| Point { t_s: r.t_s, x: r.x, temperature_k: m.temperature(r.x[1]), u: r.u })
        .collect();
    let tau_s = m.seconds_per_time_unit();
    let control = metrics::control_figures(&points, tau_s, m.scales.t_d);
    let t_end = records.last().map_or(0.0, |r| r.t_s);
    let last = |r: &&Record| r.t_s >= t_end - metrics::FINAL_WINDOW_S;
    let t_err = |r: &Record| (m.temperature(r.estimate.x[1]) - m.temperature(r.x[1])).abs();
    let c_err = |r: &Record| (r.estimate.x[0] - r.x[0]).abs() * m.scales.c0;
    let meas: Vec<f64> = records.iter().map(|r| r.y_k - m.temperature(r.x[1])).collect();
    let mut parameters = BTreeMap::new();
    for (j, name) in spec.filter.estimate.iter().enumerate() {
        let i = param::NAMES.iter().position(|n| n == name).unwrap_or(0);
        let vals: Vec<f64> = records.iter().filter(last).map(|r| r.estimate.params[j]).collect();
        let truth = spec
            .plant
            .parameter_steps
            .iter()
            .rev()
            .find(|s| s.parameter == *name)
            .map_or_else(|| crate::model::augmented::Parametric::get(m, i), |s| s.value);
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
    }
}
