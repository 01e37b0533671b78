//! The filter's schema (`filter`): the estimator's form, initial estimate, covariances,
//! measurement noise, consistency monitor and failure budget.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::Validator;
use crate::core::filter::FilterForm;
use crate::core::integrate::IntegratorConfig;

/// Where the filter starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InitialEstimate {
    /// `"desired"` (x̂ = 0, as the paper's Figs. 3–4 and 6–7) or `"true"` (simulation only:
    /// the plant's initial state, as the paper's parameter study).
    Named(String),
    /// An explicit physical state.
    State(InitialState),
}

/// An explicit initial estimate (unknown fields rejected).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialState {
    /// ĉ(0).
    pub concentration_mol_cm3: f64,
    /// T̂(0).
    pub temperature_k: f64,
}

/// P(0): one number for every element, the whole symmetric matrix, or the standard
/// deviations of the initial errors in physical units (a diagonal P(0)).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum P0Spec {
    /// Every element equal (the paper's P(0) = 2).
    All(f64),
    /// Row-major, n×n, symmetric.
    Matrix(Vec<Vec<f64>>),
    /// Independent initial errors of the given standard deviations.
    Sd(P0Sd),
}

/// How far off x̂(0) may be, one standard deviation per component (config `filter.p0` as
/// `{concentration_sd_mol_cm3, temperature_sd_k, parameter_sd}`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct P0Sd {
    /// σ of ĉ(0), mol/cm³.
    pub concentration_sd_mol_cm3: f64,
    /// σ of T̂(0), K.
    pub temperature_sd_k: f64,
    /// σ of each estimated parameter's initial guess (dimensionless, as the parameter), in
    /// the order of `filter.estimate`.
    #[serde(default)]
    pub parameter_sd: Vec<f64>,
}

// By hand, not `untagged`: an object with a key missing or misspelt is named as such, not
// "did not match any variant".
impl<'de> Deserialize<'de> for P0Spec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let v = serde_json::Value::deserialize(d)?;
        match v {
            serde_json::Value::Number(n) => {
                n.as_f64().map(P0Spec::All).ok_or_else(|| D::Error::custom("a finite number"))
            }
            serde_json::Value::Array(_) => {
                serde_json::from_value(v).map(P0Spec::Matrix).map_err(D::Error::custom)
            }
            serde_json::Value::Object(_) => {
                serde_json::from_value(v).map(P0Spec::Sd).map_err(D::Error::custom)
            }
            other => Err(D::Error::custom(format!(
                "expected a number, an n×n matrix or {{concentration_sd_mol_cm3, \
                 temperature_sd_k, parameter_sd}}, found {other}"
            ))),
        }
    }
}

impl P0Spec {
    /// The n×n matrix, dimensionless; `c0_mol_cm3` and `t0_k` are the model's scales.
    pub fn matrix(&self, n: usize, c0_mol_cm3: f64, t0_k: f64) -> nalgebra::DMatrix<f64> {
        match self {
            P0Spec::All(v) => nalgebra::DMatrix::repeat(n, n, *v),
            P0Spec::Matrix(rows) => nalgebra::DMatrix::from_fn(n, n, |i, j| rows[i][j]),
            P0Spec::Sd(sd) => nalgebra::DMatrix::from_fn(n, n, |i, j| match (i, j) {
                (0, 0) => (sd.concentration_sd_mol_cm3 / c0_mol_cm3).powi(2),
                (1, 1) => (sd.temperature_sd_k / t0_k).powi(2),
                (i, j) if i == j => sd.parameter_sd.get(i - 2).map_or(0.0, |v| v * v),
                _ => 0.0,
            }),
        }
    }
}

/// The filter's settings (all dimensionless but the times).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterSpec {
    /// `continuous` (paper Eqs. 16–17) or `continuous-discrete` (EKF, Joseph update).
    pub form: FilterForm,
    /// Parameters estimated by state augmentation (Eqs. 18–19): any of k, theta, e0, l.
    pub estimate: Vec<String>,
    /// x̂(0).
    pub initial_state: InitialEstimate,
    /// Initial guesses of the estimated parameters, by name (default: the model's value).
    pub initial_parameters: BTreeMap<String, f64>,
    /// P(0), dimensionless.
    pub p0: P0Spec,
    /// M, the residual weight of Eq. (16), dimensionless (per unit of τ).
    pub m: f64,
    /// R, the measurement variance of the discrete update (dimensionless); default 1/(M Δτ).
    pub r: Option<f64>,
    /// Where R comes from instead of M: the sensor's declared noise, or an estimate from
    /// the innovations (`filter.measurement_noise`; null: the paper's M, or `r`).
    pub measurement_noise: Option<MeasurementNoiseSpec>,
    /// Diagonal of the fictitious process noise added to P' (one per element of z); empty: off.
    pub process_noise: Vec<f64>,
    /// Apply `process_noise` only while the innovations are correlated (a model that does
    /// not fit); null: always (`filter.process_noise_gate`, `estimator::ProcessNoiseGate`).
    pub process_noise_gate: Option<ProcessNoiseGateSpec>,
    /// The integrator of the filter equations.
    pub integrator: IntegratorConfig,
    /// Longest single integration interval, plant seconds (longer gaps are split).
    pub max_step_s: f64,
    /// Longest gap between samples the filter bridges; beyond, it is re-initialised.
    pub max_gap_s: f64,
    /// Largest trace of P accepted (dimensionless); beyond, the step is a filter failure.
    pub p_max: f64,
    /// The consistency monitor (`consistency`): off unless given.
    pub consistency: Option<ConsistencySpec>,
    /// What the estimator does when a step fails.
    pub failures: FailureSpec,
}

/// The measurement noise the filter assumes (config `filter.measurement_noise`): declared
/// from the sensor's data sheet, σ(T) = √(sd_k² + (relative · T_rel)²), or estimated from the
/// innovations (`adaptive`); either way bounded by `min_sd_k` and `max_sd_k`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeasurementNoiseSpec {
    /// Additive standard deviation, K.
    pub sd_k: Option<f64>,
    /// Multiplicative part: this fraction of the temperature named by `relative_to`.
    pub relative: Option<f64>,
    /// What `relative` multiplies: `absolute` (T in K, as error model I) or `desired`
    /// (|T − T^d|, as error model II).
    pub relative_to: RelativeTo,
    /// Estimate σ from the innovations instead (excludes `sd_k` and `relative`).
    pub adaptive: Option<AdaptiveNoiseSpec>,
    /// Smallest σ used, K: a sensor is never exact, and R = 0 would make the filter
    /// trust one sample absolutely.
    pub min_sd_k: f64,
    /// Largest σ used, K.
    pub max_sd_k: f64,
}

impl Default for MeasurementNoiseSpec {
    fn default() -> Self {
        MeasurementNoiseSpec {
            sd_k: None,
            relative: None,
            relative_to: RelativeTo::Absolute,
            adaptive: None,
            min_sd_k: 0.01,
            max_sd_k: 500.0,
        }
    }
}

/// The temperature a multiplicative measurement error is proportional to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RelativeTo {
    /// T itself, K.
    #[default]
    Absolute,
    /// |T − T^d|.
    Desired,
}

/// Covariance matching on the innovations (config `filter.measurement_noise.adaptive`; see
/// `crate::core::estimator`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptiveNoiseSpec {
    /// σ assumed for the first 30 samples (`window_samples` if fewer), K (err large:
    /// docs/ESTIMATOR.md).
    pub initial_sd_k: f64,
    /// Length of the exponential window, samples, 10..=100000.
    pub window_samples: u32,
    /// While the window fills, R is at most an upper confidence bound, at this one-sided
    /// confidence, on the noise's variance from the second differences of the samples so
    /// far, (0.5, 0.9999]; null: off (`initial_sd_k`, then the filling window, as before;
    /// `estimator::StartR`).
    pub start_confidence: Option<f64>,
}

impl Default for AdaptiveNoiseSpec {
    fn default() -> Self {
        AdaptiveNoiseSpec { initial_sd_k: 50.0, window_samples: 150, start_confidence: None }
    }
}

/// The process-noise gate (config `filter.process_noise_gate`; see
/// `crate::core::estimator::ProcessNoiseGate`): Qn scaled by how far the lag-1
/// autocorrelation ρ of the normalised innovations exceeds `autocorrelation`, from 0 at
/// ρ ≤ ρ0 to all of it at ρ ≥ 2ρ0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProcessNoiseGateSpec {
    /// Length of the exponential window over which ρ is estimated, samples, 10..=100000.
    pub window_samples: u32,
    /// ρ0, the autocorrelation below which no process noise is applied, (0, 0.5].
    pub autocorrelation: f64,
}

impl Default for ProcessNoiseGateSpec {
    fn default() -> Self {
        ProcessNoiseGateSpec { window_samples: 300, autocorrelation: 0.2 }
    }
}

/// The filter-consistency monitor (config `filter.consistency`; see `crate::core::consistency`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsistencySpec {
    /// Standard deviation of the measurement noise, K, that normalises the innovations;
    /// null: the filter's own R when `measurement_noise` gives one, else 46 K (error model I
    /// at T^d).
    pub measurement_sd_k: Option<f64>,
    /// Samples in the sliding window, 10..=100000.
    pub window_samples: u32,
    /// Significance of each test per evaluation, (0, 0.1].
    pub significance: f64,
    /// Samples running on which the NIS test must exceed its bound to count as a
    /// detection, 1..=window_samples.
    pub persist_samples: u32,
    /// κ of the bias CUSUM, in σ of the innovation: half the smallest bias to find quickly,
    /// (0, 10].
    pub bias_allowance: f64,
    /// h of the bias CUSUM, (0, 1e6].
    pub bias_threshold: f64,
    /// Added to P on a detection; default (null): the configured P(0).
    pub inflate_p: Option<P0Spec>,
}

impl Default for ConsistencySpec {
    fn default() -> Self {
        ConsistencySpec {
            measurement_sd_k: None,
            window_samples: 300,
            significance: 1e-5,
            persist_samples: 30,
            bias_allowance: 0.15,
            bias_threshold: 40.0,
            inflate_p: None,
        }
    }
}

/// How filter failures are met (config `filter.failures`): each one re-initialises the
/// filter from its last good estimate with P(0) and control goes on; only `max_failures`
/// within `window_s` of plant time send the loop fail-safe (a watchdog's error budget).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailureSpec {
    /// Failures within the window that make the loop go fail-safe, 1..=64.
    pub max_failures: u32,
    /// The window, plant seconds, (0, 1e6].
    pub window_s: f64,
}

impl Default for FailureSpec {
    fn default() -> Self {
        FailureSpec { max_failures: 3, window_s: 60.0 }
    }
}

impl Default for FilterSpec {
    /// The paper's state-only settings: x̂(0) = desired, P(0) = 2, M = 20.
    fn default() -> Self {
        FilterSpec {
            form: FilterForm::Continuous,
            estimate: Vec::new(),
            initial_state: InitialEstimate::Named("desired".into()),
            initial_parameters: BTreeMap::new(),
            p0: P0Spec::All(2.0),
            m: 20.0,
            r: None,
            measurement_noise: None,
            process_noise: Vec::new(),
            process_noise_gate: None,
            integrator: IntegratorConfig::Rk4 { substeps: 1 },
            max_step_s: 1.0,
            max_gap_s: 60.0,
            p_max: 1e6,
            consistency: None,
            failures: FailureSpec::default(),
        }
    }
}

impl MeasurementNoiseSpec {
    fn validate(&self, v: &mut Validator, p: &str, filter: &FilterSpec) {
        if let Some(sd) = self.sd_k {
            v.range(&format!("{p}sd_k"), sd, 0.0, 1000.0);
        }
        if let Some(rel) = self.relative {
            v.range(&format!("{p}relative"), rel, 0.0, 1.0);
        }
        v.range_open_low(&format!("{p}min_sd_k"), self.min_sd_k, 0.0, 1000.0);
        v.range(&format!("{p}max_sd_k"), self.max_sd_k, self.min_sd_k, 1e4);
        match &self.adaptive {
            Some(a) => {
                if self.sd_k.is_some() || self.relative.is_some() {
                    v.fail(
                        &format!("{p}adaptive"),
                        "given with sd_k or relative",
                        "either a declared noise (sd_k, relative) or adaptive, not both",
                    );
                }
                if filter.form != crate::core::filter::FilterForm::ContinuousDiscrete {
                    v.fail(
                        &format!("{p}adaptive"),
                        format!("with filter.form {:?}", filter.form),
                        "only with filter.form \"continuous-discrete\" (it matches the \
                         innovations of the discrete update)",
                    );
                }
                v.range(
                    &format!("{p}adaptive.initial_sd_k"),
                    a.initial_sd_k,
                    self.min_sd_k,
                    self.max_sd_k,
                );
                v.int_range(
                    &format!("{p}adaptive.window_samples"),
                    u64::from(a.window_samples),
                    10,
                    100_000,
                );
                if let Some(c) = a.start_confidence {
                    v.range_open_low(&format!("{p}adaptive.start_confidence"), c, 0.5, 0.9999);
                }
            }
            None if self.sd_k.is_none() && self.relative.is_none() => v.fail(
                &format!("{p}sd_k"),
                "none of sd_k, relative, adaptive",
                "at least one of sd_k, relative (a declared noise) or adaptive",
            ),
            None => {}
        }
        if let Some(r) = filter.r {
            let r_field = format!("{}r", p.strip_suffix("measurement_noise.").unwrap_or(p));
            v.fail(
                &r_field,
                format!("{r} (with measurement_noise)"),
                "either filter.r or filter.measurement_noise, not both",
            );
        }
    }
}

impl FilterSpec {
    /// The augmented dimension n = 2 + the number of estimated parameters.
    pub fn dimension(&self) -> usize {
        2 + self.estimate.len()
    }

    /// Check every field (`simulation` allows `initial_state: "true"`).
    pub fn validate(&self, v: &mut Validator, prefix: &str, simulation: bool) {
        use crate::core::model::cstr::param::NAMES;
        let n = self.dimension();
        if self.estimate.len() > 3 {
            v.fail(
                &format!("{prefix}estimate"),
                format!("{:?}", self.estimate),
                "at most 3 parameters",
            );
        }
        for (i, name) in self.estimate.iter().enumerate() {
            if !NAMES.contains(&name.as_str()) || self.estimate[..i].contains(name) {
                v.fail(
                    &format!("{prefix}estimate[{i}]"),
                    format!("{name:?}"),
                    format!("one of {NAMES:?}, each at most once"),
                );
            }
        }
        for (name, value) in &self.initial_parameters {
            if !self.estimate.contains(name) {
                v.fail(
                    &format!("{prefix}initial_parameters.{name}"),
                    value,
                    format!("only the estimated parameters {:?}", self.estimate),
                );
            } else if !value.is_finite() {
                v.fail(&format!("{prefix}initial_parameters.{name}"), value, "a finite number");
            }
        }
        match &self.initial_state {
            InitialEstimate::Named(s) if s == "desired" => {}
            InitialEstimate::Named(s) if s == "true" && simulation => {}
            InitialEstimate::Named(s) => v.fail(
                &format!("{prefix}initial_state"),
                format!("{s:?}"),
                if simulation {
                    "\"desired\", \"true\" or {concentration_mol_cm3, temperature_k}"
                } else {
                    "\"desired\" or {concentration_mol_cm3, temperature_k}"
                },
            ),
            InitialEstimate::State(crate::core::config::InitialState {
                concentration_mol_cm3,
                temperature_k,
            }) => {
                v.range(
                    &format!("{prefix}initial_state.concentration_mol_cm3"),
                    *concentration_mol_cm3,
                    0.0,
                    1.0,
                );
                v.range(
                    &format!("{prefix}initial_state.temperature_k"),
                    *temperature_k,
                    200.0,
                    1000.0,
                );
            }
        }
        v.range_open_low(&format!("{prefix}m"), self.m, 0.0, 1e9);
        if let Some(r) = self.r {
            v.range_open_low(&format!("{prefix}r"), r, 0.0, 1e12);
        }
        if !self.process_noise.is_empty() && self.process_noise.len() != n {
            v.fail(
                &format!("{prefix}process_noise"),
                format!("{:?}", self.process_noise),
                format!("empty or {n} numbers ≥ 0"),
            );
        }
        for (i, q) in self.process_noise.iter().enumerate() {
            v.range(&format!("{prefix}process_noise[{i}]"), *q, 0.0, 1e6);
        }
        if let Some(g) = &self.process_noise_gate {
            let p = format!("{prefix}process_noise_gate.");
            if self.process_noise.iter().all(|q| *q == 0.0) {
                v.fail(
                    &format!("{prefix}process_noise_gate"),
                    "given without process noise",
                    "only with a non-zero filter.process_noise (it gates it)",
                );
            }
            v.int_range(&format!("{p}window_samples"), u64::from(g.window_samples), 10, 100_000);
            v.range_open_low(&format!("{p}autocorrelation"), g.autocorrelation, 0.0, 0.5);
        }
        match self.integrator {
            IntegratorConfig::Rk4 { substeps } => {
                v.int_range(&format!("{prefix}integrator.substeps"), u64::from(substeps), 1, 10_000)
            }
            IntegratorConfig::Merson { atol, rtol, max_steps } => {
                v.range_open_low(&format!("{prefix}integrator.atol"), atol, 0.0, 1.0);
                v.range(&format!("{prefix}integrator.rtol"), rtol, 0.0, 1.0);
                v.int_range(
                    &format!("{prefix}integrator.max_steps"),
                    u64::from(max_steps),
                    1,
                    1_000_000,
                );
            }
        }
        v.range_open_low(&format!("{prefix}max_step_s"), self.max_step_s, 0.0, 100.0);
        v.range_open_low(&format!("{prefix}max_gap_s"), self.max_gap_s, 0.0, 1e5);
        v.range_open_low(&format!("{prefix}p_max"), self.p_max, 0.0, 1e12);
        if let Some(c) = &self.consistency {
            let p = format!("{prefix}consistency.");
            if let Some(sd) = c.measurement_sd_k {
                v.range_open_low(&format!("{p}measurement_sd_k"), sd, 0.0, 1000.0);
            }
            v.int_range(&format!("{p}window_samples"), u64::from(c.window_samples), 10, 100_000);
            v.range_open_low(&format!("{p}significance"), c.significance, 0.0, 0.1);
            v.int_range(
                &format!("{p}persist_samples"),
                u64::from(c.persist_samples),
                1,
                u64::from(c.window_samples.max(1)),
            );
            v.range_open_low(&format!("{p}bias_allowance"), c.bias_allowance, 0.0, 10.0);
            v.range_open_low(&format!("{p}bias_threshold"), c.bias_threshold, 0.0, 1e6);
            if let Some(ip) = &c.inflate_p {
                validate_covariance(v, &format!("{p}inflate_p"), ip, n);
            }
        }
        if let Some(mn) = &self.measurement_noise {
            mn.validate(v, &format!("{prefix}measurement_noise."), self);
        }
        validate_covariance(v, &format!("{prefix}p0"), &self.p0, n);
        let f = &self.failures;
        v.int_range(&format!("{prefix}failures.max_failures"), u64::from(f.max_failures), 1, 64);
        v.range_open_low(&format!("{prefix}failures.window_s"), f.window_s, 0.0, 1e6);
    }
}

/// A covariance setting: a number > 0 for every element, or a symmetric n×n positive
/// semi-definite matrix.
fn validate_covariance(v: &mut Validator, field: &str, p: &P0Spec, n: usize) {
    match p {
        P0Spec::All(x) => v.range_open_low(field, *x, 0.0, 1e6),
        P0Spec::Sd(sd) => {
            v.range_open_low(
                &format!("{field}.concentration_sd_mol_cm3"),
                sd.concentration_sd_mol_cm3,
                0.0,
                1.0,
            );
            v.range_open_low(
                &format!("{field}.temperature_sd_k"),
                sd.temperature_sd_k,
                0.0,
                1000.0,
            );
            if sd.parameter_sd.len() != n - 2 {
                v.fail(
                    &format!("{field}.parameter_sd"),
                    format!("{:?}", sd.parameter_sd),
                    format!("{} numbers, one per estimated parameter", n - 2),
                );
            }
            for (i, x) in sd.parameter_sd.iter().enumerate() {
                v.range_open_low(&format!("{field}.parameter_sd[{i}]"), *x, 0.0, 1000.0);
            }
        }
        P0Spec::Matrix(rows) => {
            let square = rows.len() == n && rows.iter().all(|r| r.len() == n);
            if !square {
                v.fail(
                    field,
                    format!("{rows:?}"),
                    format!("a {n}×{n} matrix (n = 2 + estimated parameters)"),
                );
                return;
            }
            let mut ok = true;
            for (i, row) in rows.iter().enumerate() {
                for (j, &x) in row.iter().enumerate() {
                    if !x.is_finite()
                        || x.abs() > 1e6
                        || (rows[j][i] - x).abs() > 1e-12 * x.abs().max(1.0)
                    {
                        v.fail(
                            &format!("{field}[{i}][{j}]"),
                            x,
                            "in [-1000000, 1000000] and equal to [j][i] (symmetric)",
                        );
                        ok = false;
                    } else if i == j && x <= 0.0 {
                        v.fail(&format!("{field}[{i}][{i}]"), x, "a diagonal element > 0");
                        ok = false;
                    }
                }
            }
            if ok {
                let m = nalgebra::DMatrix::from_fn(n, n, |i, j| rows[i][j]);
                let min = m.symmetric_eigenvalues().min();
                let scale = (0..n).map(|i| rows[i][i]).fold(0.0, f64::max);
                if min < -1e-12 * scale {
                    v.fail(
                        field,
                        format!("{rows:?} (smallest eigenvalue {min:.3e})"),
                        "a positive semi-definite matrix",
                    );
                }
            }
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::config::parse_json;

    #[test]
    fn unknown_fields_are_named() {
        let e = parse_json::<FilterSpec>("f.json", r#"{"m": 20, "mm": 3}"#).unwrap_err();
        let s = e.to_string();
        assert!(s.contains("f.json") && s.contains("unknown field `mm`"), "{s}");
    }

    #[test]
    fn out_of_range_fields_are_named_with_value_and_range() {
        let spec: FilterSpec =
            parse_json("f.json", r#"{"m": -1, "estimate": ["k", "zz"], "p0": [[1, 2], [3, 4]]}"#)
                .unwrap();
        let mut v = Validator::default();
        spec.validate(&mut v, "filter.", true);
        let s = v.finish("f.json").unwrap_err().to_string();
        assert!(s.contains("field `filter.m` = -1: allowed: a number in (0, 1000000000]"), "{s}");
        assert!(s.contains("filter.estimate[1]"), "{s}");
        assert!(s.contains("filter.p0") && s.contains("4×4"), "{s}");
    }

    #[test]
    fn the_start_confidence_is_checked_and_defaults_to_off() {
        let json = |c: &str| {
            format!(
                r#"{{"form": "continuous-discrete", "measurement_noise": {{"adaptive":
                    {{"initial_sd_k": 50, "start_confidence": {c}}}}}}}"#
            )
        };
        for bad in ["0.5", "1", "0.3"] {
            let spec: FilterSpec = parse_json("f.json", &json(bad)).unwrap();
            let mut v = Validator::default();
            spec.validate(&mut v, "filter.", true);
            let s = v.finish("f.json").unwrap_err().to_string();
            assert!(
                s.contains("field `filter.measurement_noise.adaptive.start_confidence`")
                    && s.contains("(0.5, 0.9999]"),
                "{s}"
            );
        }
        let spec: FilterSpec = parse_json("f.json", &json("0.99")).unwrap();
        let mut v = Validator::default();
        spec.validate(&mut v, "filter.", true);
        assert!(v.errors.is_empty(), "{:?}", v.errors);
        // Absent (an older config or recording): off, the behaviour before.
        let old: AdaptiveNoiseSpec =
            parse_json("f.json", r#"{"initial_sd_k": 50, "window_samples": 100}"#).unwrap();
        assert_eq!(old.start_confidence, None);
    }
}
