//! Configuration shared by `sim`, the plant and the controller: raw serde structs with
//! `deny_unknown_fields` and units in the field names, validated once into runtime objects,
//! with errors that name the file, the field, the value and what is allowed.

use std::collections::BTreeMap;
use std::fmt;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::core::filter::FilterForm;
use crate::core::integrate::IntegratorConfig;
use crate::core::model::cstr::CstrPhysical;

/// One invalid field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// Dotted path of the field, e.g. `filter.m`.
    pub field: String,
    /// The value found.
    pub value: String,
    /// What is allowed.
    pub allowed: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "field `{}` = {}: allowed: {}", self.field, self.value, self.allowed)
    }
}

/// A configuration file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read. (The cause is part of the message and deliberately not
    /// also a `source()`, so that a chain printed with `{:#}` says it once.)
    #[error("{file}: cannot read: {cause}")]
    Io {
        /// The file.
        file: String,
        /// Why.
        cause: std::io::Error,
    },
    /// The file is not JSON (a syntax error, with its line and column), or not JSON of the
    /// expected shape (a wrong type, an unknown field: with the path of the field).
    #[error("{file}: {}{message}", .path.as_ref().map(|p| format!("{p}: ")).unwrap_or_default())]
    Parse {
        /// The file.
        file: String,
        /// Path of the offending field (`.` for the top level); `None` for a syntax error,
        /// which is not about any field.
        path: Option<String>,
        /// serde's message (names the unknown field and the expected ones; a syntax error's
        /// line and column).
        message: String,
    },
    /// Fields with values outside their allowed range.
    #[error("{file}: {}", .errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; "))]
    Invalid {
        /// The file.
        file: String,
        /// Every invalid field.
        errors: Vec<FieldError>,
    },
}

/// Collects field errors during validation.
#[derive(Debug, Default)]
pub struct Validator {
    prefix: String,
    /// Errors found so far.
    pub errors: Vec<FieldError>,
}

impl Validator {
    /// A validator whose field names start with `prefix` (e.g. `cases[2].`).
    pub fn with_prefix(prefix: impl Into<String>) -> Self {
        Validator { prefix: prefix.into(), errors: Vec::new() }
    }

    /// Whether `field` (without the prefix) already has an error: a check that derives from
    /// it would only repeat the same fault in other words.
    pub fn failed(&self, field: &str) -> bool {
        let full = format!("{}{}", self.prefix, field);
        self.errors.iter().any(|e| e.field == full)
    }

    /// Record an error.
    pub fn fail(&mut self, field: &str, value: impl fmt::Display, allowed: impl Into<String>) {
        self.errors.push(FieldError {
            field: format!("{}{}", self.prefix, field),
            value: value.to_string(),
            allowed: allowed.into(),
        });
    }

    /// Require lo ≤ v ≤ hi (and finite).
    pub fn range(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v >= lo && v <= hi) {
            self.fail(field, v, format!("a number in [{lo}, {hi}]"));
        }
    }

    /// Require lo < v ≤ hi (and finite).
    pub fn range_open_low(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v > lo && v <= hi) {
            self.fail(field, v, format!("a number in ({lo}, {hi}]"));
        }
    }

    /// Require an integer in lo..=hi.
    pub fn int_range(&mut self, field: &str, v: u64, lo: u64, hi: u64) {
        if !(lo..=hi).contains(&v) {
            self.fail(field, v, format!("an integer in [{lo}, {hi}]"));
        }
    }

    /// Finish: Ok, or every error at once.
    pub fn finish(self, file: &str) -> Result<(), ConfigError> {
        if self.errors.is_empty() {
            Ok(())
        } else {
            Err(ConfigError::Invalid { file: file.to_string(), errors: self.errors })
        }
    }
}

/// Parse JSON text into `T`, naming the field path of a type error, and the line and column
/// (only) of a syntax error.
pub fn parse_json<T: DeserializeOwned>(file: &str, text: &str) -> Result<T, ConfigError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    let v = serde_path_to_error::deserialize(&mut *de).map_err(|e| {
        let path = e.path().to_string();
        // Where the text stops being JSON between fields, or ends early, serde_path_to_error's
        // path is only how far the parser had got (`control.?` in a truncated file), not a
        // field at fault: then the line and column alone say where. A bad token in a field's
        // value (`"m": NaN`) keeps the field's path.
        let between_fields =
            e.path().iter().any(|s| matches!(s, serde_path_to_error::Segment::Unknown));
        let inner = e.into_inner();
        let no_field = inner.is_eof() || (inner.is_syntax() && between_fields);
        ConfigError::Parse {
            file: file.to_string(),
            path: (!no_field).then_some(path),
            message: syntax_message(&inner, text),
        }
    })?;
    // Anything after the first JSON value (a second object, a stray brace) is an error too.
    de.end().map_err(|e| ConfigError::Parse {
        file: file.to_string(),
        path: None,
        message: format!("after the configuration: {e}"),
    })?;
    Ok(v)
}

/// serde_json's message, with the character it stopped at named when its own words describe
/// what it expected rather than what it found: a doubled comma is "key must be a string".
fn syntax_message(e: &serde_json::Error, text: &str) -> String {
    // The one message that names what serde_json expected where a person needs to see what
    // it found (`"a": 1,,`; `{,`); its other messages say what was there ("expected value").
    let expected_only = e.to_string().starts_with("key must be a string");
    if !e.is_syntax() || e.line() == 0 || !expected_only {
        return e.to_string();
    }
    // serde_json counts columns in bytes, 1-based, and points at the offending character.
    let found = text
        .lines()
        .nth(e.line() - 1)
        .and_then(|l| l.get(e.column().saturating_sub(1)..))
        .and_then(|rest| rest.chars().next());
    match found {
        Some(c) if !c.is_whitespace() => {
            format!("unexpected '{c}' at line {} column {} ({e})", e.line(), e.column())
        }
        _ => e.to_string(),
    }
}

/// The top level of `text` as a JSON object, checking that every field in `required` is
/// there: for the daemons' files, where an empty object would otherwise load as all defaults.
pub fn require_fields(
    file: &str,
    text: &str,
    required: &[(&str, &str)],
) -> Result<(), ConfigError> {
    let v: serde_json::Value = parse_json(file, text)?;
    let Some(obj) = v.as_object() else {
        let kind = match v {
            serde_json::Value::Array(_) => "an array",
            serde_json::Value::String(_) => "a string",
            serde_json::Value::Number(_) => "a number",
            serde_json::Value::Bool(_) => "a boolean",
            _ => "null",
        };
        return Err(ConfigError::Parse {
            file: file.to_string(),
            path: None,
            message: format!("the configuration is {kind}; it must be a JSON object {{...}}"),
        });
    };
    let mut v = Validator::default();
    for (field, allowed) in required {
        if !obj.contains_key(*field) {
            v.fail(field, "(missing)", format!("{allowed} (required: there is no safe default)"));
        }
    }
    v.finish(file)
}

/// Parse an already-read JSON value into `T`, naming the field path on error.
pub fn parse_value<T: DeserializeOwned>(
    file: &str,
    prefix: &str,
    v: serde_json::Value,
) -> Result<T, ConfigError> {
    serde_path_to_error::deserialize(v).map_err(|e| ConfigError::Parse {
        file: file.to_string(),
        path: Some(format!("{prefix}{}", e.path())),
        message: e.into_inner().to_string(),
    })
}

/// The plant: physical parameters and initial state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantSpec {
    /// Physical parameters (CGS).
    pub physical: CstrPhysical,
    /// c(0).
    pub initial_concentration_mol_cm3: f64,
    /// T(0).
    pub initial_temperature_k: f64,
    /// RK4 steps per sample interval for the true plant, 1..=10000.
    pub substeps: u32,
    /// Steps of the true plant's parameters during the run (a drift the filter has to
    /// track): at plant time `at_s`, `parameter` (k, theta, e0 or l) becomes `value`.
    pub parameter_steps: Vec<ParameterStep>,
}

/// One step of a plant parameter (`plant.parameter_steps`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParameterStep {
    /// Plant time of the step, s (≥ 0).
    pub at_s: f64,
    /// Which dimensionless group: k, theta, e0 or l.
    pub parameter: String,
    /// Its new value.
    pub value: f64,
}

impl PlantSpec {
    /// The parameter steps as (time, index, value), in time order (validated names only).
    pub fn steps(&self) -> Vec<(f64, usize, f64)> {
        use crate::core::model::cstr::param::NAMES;
        let mut v: Vec<(f64, usize, f64)> = self
            .parameter_steps
            .iter()
            .filter_map(|s| {
                NAMES.iter().position(|n| *n == s.parameter).map(|i| (s.at_s, i, s.value))
            })
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        v
    }
}

impl Default for PlantSpec {
    fn default() -> Self {
        PlantSpec {
            physical: CstrPhysical::default(),
            initial_concentration_mol_cm3: 3.531e-7,
            initial_temperature_k: 440.91,
            substeps: 4,
            parameter_steps: Vec::new(),
        }
    }
}

impl PlantSpec {
    /// Check every field.
    pub fn validate(&self, v: &mut Validator, prefix: &str) {
        for (name, value) in self.physical.positive_fields() {
            if !(value.is_finite() && value > 0.0) {
                v.fail(&format!("{prefix}physical.{name}"), value, "a finite number > 0");
            }
        }
        // Bounded by c0, unless c0 itself is bad (then only its own error is reported).
        let c0_field = format!("{prefix}physical.feed_concentration_mol_cm3");
        let c0 =
            if v.failed(&c0_field) { f64::MAX } else { self.physical.feed_concentration_mol_cm3 };
        v.range(
            &format!("{prefix}initial_concentration_mol_cm3"),
            self.initial_concentration_mol_cm3,
            0.0,
            c0,
        );
        v.range(
            &format!("{prefix}initial_temperature_k"),
            self.initial_temperature_k,
            200.0,
            1000.0,
        );
        v.int_range(&format!("{prefix}substeps"), u64::from(self.substeps), 1, 10_000);
        use crate::core::model::cstr::param::NAMES;
        for (i, s) in self.parameter_steps.iter().enumerate() {
            let f = format!("{prefix}parameter_steps[{i}]");
            v.range(&format!("{f}.at_s"), s.at_s, 0.0, 1e9);
            match NAMES.iter().position(|n| *n == s.parameter) {
                None => v.fail(
                    &format!("{f}.parameter"),
                    format!("{:?}", s.parameter),
                    format!("one of {NAMES:?}"),
                ),
                Some(i) => {
                    // The group keeps its sign (L < 0: exothermic) and stays within 1e6.
                    let nominal = crate::core::model::augmented::Parametric::<2, 1>::get(
                        &self.physical.groups(),
                        i,
                    );
                    // (A nominal value already bad is reported at `physical`, not again here.)
                    let same_sign = !(nominal.is_finite() && nominal != 0.0)
                        || s.value.signum() == nominal.signum();
                    let ok =
                        s.value.is_finite() && s.value != 0.0 && same_sign && s.value.abs() <= 1e6;
                    if !ok {
                        let allowed = if nominal < 0.0 {
                            "a number in [-1000000, 0) (the sign of the nominal value)"
                        } else {
                            "a number in (0, 1000000] (the sign of the nominal value)"
                        };
                        v.fail(&format!("{f}.value"), s.value, allowed);
                    }
                }
            }
        }
    }
}

/// The control law's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlSpec {
    /// Diagonal of Q, one weight ≥ 0 per state (x1, x2).
    pub q: [f64; 2],
    /// U_*, the lower bound of U.
    pub u_lower_cal_cm2_s_k: f64,
    /// U*, the upper bound of U.
    pub u_upper_cal_cm2_s_k: f64,
    /// ε of the singular-interval rule: |β| ≤ ε gives U = U^d.
    pub singular_epsilon: f64,
    /// Least plant time between the starts of two moves of U, s (0: none, the paper's law).
    pub min_dwell_s: f64,
    /// Largest change of U per plant second, cal/(cm² s K) per s (None: none, the paper's law).
    pub rate_limit_cal_cm2_s_k_per_s: Option<f64>,
    /// U held in open-loop mode.
    pub open_loop_u_cal_cm2_s_k: f64,
}

/// Longest `control.min_dwell_s` accepted, s (an hour: longer is no feedback at all).
pub const MAX_DWELL_S: f64 = 3600.0;
/// Largest `control.rate_limit_cal_cm2_s_k_per_s` accepted: the whole range of U
/// ([`U_MAX_CAL_CM2_S_K`]) in a millisecond; faster is no limit.
pub const MAX_RATE_CAL_CM2_S_K_PER_S: f64 = 10.0;

impl Default for ControlSpec {
    /// u between 0 and 3 (docs/MODEL.md, "Control bounds").
    fn default() -> Self {
        ControlSpec {
            q: [1.0, 1.0],
            u_lower_cal_cm2_s_k: 0.0,
            u_upper_cal_cm2_s_k: 1.5e-3,
            singular_epsilon: 0.0,
            min_dwell_s: 0.0,
            rate_limit_cal_cm2_s_k_per_s: None,
            open_loop_u_cal_cm2_s_k: 5e-4,
        }
    }
}

impl ControlSpec {
    /// The bang-bang law of Eq. (26) for the CSTR, in the model's dimensionless units.
    pub fn law(
        &self,
        model: &crate::core::model::cstr::Cstr,
    ) -> crate::core::control::BangBang<2, 1> {
        use nalgebra::{Vector1, Vector2};
        crate::core::control::BangBang {
            q: Vector2::new(self.q[0], self.q[1]),
            x_desired: Vector2::zeros(),
            lower: Vector1::new(model.u_of(self.u_lower_cal_cm2_s_k)),
            upper: Vector1::new(model.u_of(self.u_upper_cal_cm2_s_k)),
            u_desired: Vector1::new(1.0),
            singular_epsilon: self.singular_epsilon,
            limits: crate::core::control::ActuatorLimits {
                min_dwell_s: self.min_dwell_s,
                // u = U / U^d, so a rate of U is one of u scaled the same way.
                rate_per_s: self
                    .rate_limit_cal_cm2_s_k_per_s
                    .map_or(f64::INFINITY, |r| model.u_of(r)),
            },
        }
    }
}

/// Largest U accepted anywhere (20 × the design value of the paper).
pub const U_MAX_CAL_CM2_S_K: f64 = 1e-2;

impl ControlSpec {
    /// Check every field.
    pub fn validate(&self, v: &mut Validator, prefix: &str) {
        for (i, q) in self.q.iter().enumerate() {
            v.range(&format!("{prefix}q[{i}]"), *q, 0.0, 1e6);
        }
        v.range(
            &format!("{prefix}u_lower_cal_cm2_s_k"),
            self.u_lower_cal_cm2_s_k,
            0.0,
            U_MAX_CAL_CM2_S_K,
        );
        v.range(
            &format!("{prefix}u_upper_cal_cm2_s_k"),
            self.u_upper_cal_cm2_s_k,
            0.0,
            U_MAX_CAL_CM2_S_K,
        );
        let (lower, upper) =
            (format!("{prefix}u_lower_cal_cm2_s_k"), format!("{prefix}u_upper_cal_cm2_s_k"));
        if !v.failed(&lower)
            && !v.failed(&upper)
            && self.u_upper_cal_cm2_s_k < self.u_lower_cal_cm2_s_k
        {
            v.fail(
                &format!("{prefix}u_upper_cal_cm2_s_k"),
                self.u_upper_cal_cm2_s_k,
                format!("≥ u_lower_cal_cm2_s_k ({})", self.u_lower_cal_cm2_s_k),
            );
        }
        v.range(&format!("{prefix}singular_epsilon"), self.singular_epsilon, 0.0, 1e3);
        v.range(&format!("{prefix}min_dwell_s"), self.min_dwell_s, 0.0, MAX_DWELL_S);
        if let Some(r) = self.rate_limit_cal_cm2_s_k_per_s {
            v.range_open_low(
                &format!("{prefix}rate_limit_cal_cm2_s_k_per_s"),
                r,
                0.0,
                MAX_RATE_CAL_CM2_S_K_PER_S,
            );
        }
        v.range(
            &format!("{prefix}open_loop_u_cal_cm2_s_k"),
            self.open_loop_u_cal_cm2_s_k,
            0.0,
            U_MAX_CAL_CM2_S_K,
        );
    }
}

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
}

impl Default for AdaptiveNoiseSpec {
    fn default() -> Self {
        AdaptiveNoiseSpec { initial_sd_k: 50.0, window_samples: 150 }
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

    #[test]
    fn a_doubled_comma_is_named_as_the_character_found() {
        let text = "{\n  \"listen\": \"127.0.0.1:9100\",\n  \"plant\": \"127.0.0.1:9101\",,\n  \"mode\": \"filtered\"\n}";
        let s = parse_json::<serde_json::Value>("c.json", text).unwrap_err().to_string();
        assert!(s.starts_with("c.json: unexpected ',' at line 3 column "), "{s}");
        // A syntax error serde_json already words by what it found keeps its own words.
        let s = parse_json::<serde_json::Value>("c.json", "{\"a\": 1").unwrap_err().to_string();
        assert!(s.contains("EOF while parsing") && !s.contains("unexpected '"), "{s}");
        let s = parse_json::<serde_json::Value>("c.json", "{\"a\": NaN}").unwrap_err().to_string();
        assert!(
            s.contains("expected value at line 1 column 7") && !s.contains("unexpected '"),
            "{s}"
        );
    }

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
    fn actuator_limits_are_checked_naming_the_field_and_range() {
        for (json, field, allowed) in [
            (r#"{"min_dwell_s": -1}"#, "control.min_dwell_s", "[0, 3600]"),
            (r#"{"min_dwell_s": 1e300}"#, "control.min_dwell_s", "[0, 3600]"),
            (
                r#"{"rate_limit_cal_cm2_s_k_per_s": 0}"#,
                "control.rate_limit_cal_cm2_s_k_per_s",
                "(0, 10]",
            ),
            (
                r#"{"rate_limit_cal_cm2_s_k_per_s": 1e300}"#,
                "control.rate_limit_cal_cm2_s_k_per_s",
                "(0, 10]",
            ),
        ] {
            let spec: ControlSpec = parse_json("c.json", json).unwrap();
            let mut v = Validator::default();
            spec.validate(&mut v, "control.");
            let s = v.finish("c.json").unwrap_err().to_string();
            assert!(s.contains(&format!("field `{field}`")) && s.contains(allowed), "{s}");
        }
        let spec: ControlSpec =
            parse_json("c.json", r#"{"min_dwell_s": 2, "rate_limit_cal_cm2_s_k_per_s": 1e-4}"#)
                .unwrap();
        let mut v = Validator::default();
        spec.validate(&mut v, "control.");
        assert!(v.errors.is_empty(), "{:?}", v.errors);
        let law = spec.law(&CstrPhysical::default().groups());
        assert_eq!(law.limits.min_dwell_s, 2.0);
        // U^d = 5e-4: 1e-4 of U per second is 0.2 of u per second.
        assert!((law.limits.rate_per_s - 0.2).abs() < 1e-12, "{}", law.limits.rate_per_s);
    }

    #[test]
    fn the_defaults_are_valid() {
        let mut v = Validator::default();
        FilterSpec::default().validate(&mut v, "", false);
        ControlSpec::default().validate(&mut v, "");
        PlantSpec::default().validate(&mut v, "");
        assert!(v.errors.is_empty(), "{:?}", v.errors);
    }
}
