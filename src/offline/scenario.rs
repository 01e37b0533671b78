//! Scenarios: a named list of cases (one simulated run each) in a JSON file.
//!
//! ```json
//! { "name": "paper-control", "description": "…",
//!   "defaults": { "duration_s": 500, "noise": { "model": "I" } },
//!   "cases": [ { "name": "filtered", "mode": "filtered" }, … ] }
//! ```
//!
//! Each case is `defaults` deep-merged with the case's own fields, then read as a
//! [`CaseSpec`] (unknown fields rejected) and validated. The built-in scenarios are the files
//! under `config/scenarios/`, compiled in so that `cstrctl sim --scenario NAME` works anywhere.
//!
//! A case is also the pair of daemon configs it runs with ([`configs_for`]): the same for
//! `cstrctl sim` (in memory) and `cstrctl hil` (as processes), and checked with the case
//! ([`check_case`]).

use std::path::Path;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use crate::core::config::FieldError;
use crate::core::config::{
    ConfigError, ControlSpec, FilterSpec, PlantSpec, Validator, parse_json, parse_value,
};
use crate::core::control::ControlMode;
use crate::core::noise::NoiseModel;
use crate::core::operator::{OperatorCommand, Request};
use crate::runtime::controller::ControllerConfig;
use crate::runtime::files::read_file;
use crate::runtime::net::Endpoint;
use crate::runtime::plant::{Faults, PlantConfig};

/// The built-in scenarios: (name, JSON text).
pub const BUILTIN: [(&str, &str); 9] = [
    ("paper-estimation", include_str!("../../config/scenarios/paper-estimation.json")),
    ("paper-parameter", include_str!("../../config/scenarios/paper-parameter.json")),
    ("paper-control", include_str!("../../config/scenarios/paper-control.json")),
    ("drift", include_str!("../../config/scenarios/drift.json")),
    ("law-tradeoff", include_str!("../../config/scenarios/law-tradeoff.json")),
    ("shipped-law", include_str!("../../config/scenarios/shipped-law.json")),
    ("estimation-benchmark", include_str!("../../config/scenarios/estimation-benchmark.json")),
    ("tuned-control", include_str!("../../config/scenarios/tuned-control.json")),
    ("setpoint-change", include_str!("../../config/scenarios/setpoint-change.json")),
];

/// One simulated run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaseSpec {
    /// Name, used in file names: letters, digits, `-`, `_`, `.`.
    pub name: String,
    /// Where β comes from, or `open-loop`.
    pub mode: ControlMode,
    /// Plant time simulated, s.
    pub duration_s: f64,
    /// Time between temperature samples, s.
    pub sample_period_s: f64,
    /// Seed of the measurement noise.
    pub seed: u64,
    /// Time from a sample to its command taking effect at the plant, s (0: at once; a real
    /// loop has its round trip here).
    pub actuation_delay_s: f64,
    /// The measurement noise.
    pub noise: NoiseModel,
    /// The true plant.
    pub plant: PlantSpec,
    /// The control law.
    pub control: ControlSpec,
    /// The filter.
    pub filter: FilterSpec,
    /// Settings of a hardware-in-the-loop run of this case (`cstrctl hil`; ignored by `sim`).
    pub hil: HilSpec,
    /// The operator's actions, by plant time (`sim` and `sweep` apply them in the loop; see
    /// [`schedule`]).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub operator: Vec<OperatorStep>,
    /// J*: the least ISE any law could reach from this case's initial state knowing the true
    /// state, and where the figure comes from (`bench/jstar.py`); `sweep` reports each run's
    /// ISE over it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub optimal_ise: Option<OptimalIse>,
}

/// A case's J* (scenario field `optimal_ise`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimalIse {
    /// J*, dimensionless (the ISE of src/offline/metrics.rs).
    pub value: f64,
    /// The command that computed it, and how it was checked.
    pub source: String,
}

/// One action of a case's operator schedule (scenario field `operator`): at plant time `at_s`,
/// exactly one of a set point (with an optional ramp), a manual U, `auto`, `reset_filter` or
/// `ack`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatorStep {
    /// Plant time, s.
    pub at_s: f64,
    /// A new set point, K.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setpoint_k: Option<f64>,
    /// Its ramp, K per minute (with `setpoint_k` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ramp_k_per_min: Option<f64>,
    /// A manual U, cal/(cm² s K).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub manual_u: Option<f64>,
    /// Back to the law.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub auto: bool,
    /// Restart the filter's covariance.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub reset_filter: bool,
    /// Acknowledge.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub ack: bool,
}

impl OperatorStep {
    /// Its request; the error says what is wrong with the step's fields.
    pub fn request(&self) -> Result<Request, &'static str> {
        let n = [
            self.setpoint_k.is_some(),
            self.manual_u.is_some(),
            self.auto,
            self.reset_filter,
            self.ack,
        ]
        .iter()
        .filter(|b| **b)
        .count();
        if n != 1 {
            return Err("exactly one of setpoint_k, manual_u, auto, reset_filter, ack");
        }
        if self.ramp_k_per_min.is_some() && self.setpoint_k.is_none() {
            return Err("ramp_k_per_min only with setpoint_k");
        }
        Ok(match (self.setpoint_k, self.manual_u) {
            (Some(t), _) => {
                Request::Setpoint { temperature_k: t, ramp_k_per_min: self.ramp_k_per_min }
            }
            (_, Some(u)) => Request::Manual { u_cal_cm2_s_k: u },
            _ if self.auto => Request::Auto,
            _ if self.reset_filter => Request::ResetFilter,
            _ => Request::Ack,
        })
    }
}

/// One validated action of a schedule: a request at a plant time (what `hil` hands to the
/// control socket) and the command the loop applies (what `sim` hands to the core).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScheduledCommand {
    /// Plant time, s.
    pub at_s: f64,
    /// The request, as a client sends it.
    pub request: Request,
    /// Validated, numbered from 1.
    pub command: OperatorCommand,
}

/// The operator schedule of `case`, validated against the model and the limits of the
/// controller it runs (`operator`, `control`): a field error per bad step, naming it.
pub fn schedule(case: &CaseSpec) -> Result<Vec<ScheduledCommand>, Vec<FieldError>> {
    if case.operator.is_empty() {
        return Ok(Vec::new());
    }
    let limits = match configs_for(case, Path::new(".")) {
        Ok(c) => c.controller.operator_limits(),
        Err(e) => {
            let value = "(the case's controller)".to_string();
            return Err(vec![FieldError {
                field: "operator".into(),
                value,
                allowed: e.to_string(),
            }]);
        }
    };
    let model = case.plant.physical.groups();
    let mut out = Vec::with_capacity(case.operator.len());
    let mut errors = Vec::new();
    let mut last = 0.0;
    for (i, step) in case.operator.iter().enumerate() {
        let field = |f: &str| format!("operator[{i}].{f}");
        if !(step.at_s.is_finite() && step.at_s >= last && step.at_s <= case.duration_s) {
            errors.push(FieldError {
                field: field("at_s"),
                value: step.at_s.to_string(),
                allowed: format!(
                    "a plant time from {last} (the step before) to duration_s = {} s",
                    case.duration_s
                ),
            });
            continue;
        }
        last = step.at_s;
        let request = match step.request() {
            Ok(r) => r,
            Err(allowed) => {
                let value = serde_json::to_string(step).unwrap_or_default();
                errors.push(FieldError {
                    field: format!("operator[{i}]"),
                    value,
                    allowed: allowed.into(),
                });
                continue;
            }
        };
        match crate::core::operator::validate(request, &model, &limits, i as u64 + 1) {
            Ok(command) => out.push(ScheduledCommand { at_s: step.at_s, request, command }),
            Err(why) => {
                let (name, value) = match request {
                    Request::Manual { u_cal_cm2_s_k } => ("manual_u", u_cal_cm2_s_k),
                    Request::Setpoint { ramp_k_per_min: Some(r), .. }
                        if matches!(why, crate::core::operator::Refusal::Ramp { .. }) =>
                    {
                        ("ramp_k_per_min", r)
                    }
                    Request::Setpoint { temperature_k, .. } => ("setpoint_k", temperature_k),
                    _ => ("at_s", step.at_s),
                };
                errors.push(FieldError {
                    field: field(name),
                    value: value.to_string(),
                    allowed: why.to_string(),
                });
            }
        }
    }
    if errors.is_empty() { Ok(out) } else { Err(errors) }
}

impl Default for CaseSpec {
    /// The paper's filtered closed loop (`paper-control`).
    fn default() -> Self {
        CaseSpec {
            name: "case".into(),
            mode: ControlMode::Filtered,
            duration_s: 500.0,
            sample_period_s: 0.1,
            seed: 1,
            actuation_delay_s: 0.0,
            noise: NoiseModel::ModelI {},
            plant: PlantSpec::default(),
            control: ControlSpec::default(),
            filter: FilterSpec::default(),
            hil: HilSpec::default(),
            operator: Vec::new(),
            optimal_ise: None,
        }
    }
}

impl CaseSpec {
    /// Check every field; `prefix` locates the case in its file.
    pub fn validate(&self, v: &mut Validator, prefix: &str) {
        let ok_name = !self.name.is_empty()
            && self.name.len() <= 64
            && self.name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
        if !ok_name {
            v.fail(
                &format!("{prefix}name"),
                format!("{:?}", self.name),
                "1 to 64 of [A-Za-z0-9._-]",
            );
        }
        v.range_open_low(&format!("{prefix}duration_s"), self.duration_s, 0.0, 1e6);
        v.range(&format!("{prefix}sample_period_s"), self.sample_period_s, 1e-4, 100.0);
        v.range(
            &format!("{prefix}actuation_delay_s"),
            self.actuation_delay_s,
            0.0,
            self.sample_period_s.max(0.0),
        );
        if self.duration_s / self.sample_period_s > 1e7 {
            v.fail(&format!("{prefix}duration_s"), self.duration_s, "at most 1e7 sample periods");
        }
        match self.noise {
            NoiseModel::ModelII { sigma } => {
                v.range(&format!("{prefix}noise.sigma"), sigma, 0.0, 10.0)
            }
            NoiseModel::Gaussian { sigma_k } => {
                v.range(&format!("{prefix}noise.sigma_k"), sigma_k, 0.0, 1000.0)
            }
            NoiseModel::None {} | NoiseModel::ModelI {} => {}
        }
        self.plant.validate(v, &format!("{prefix}plant."));
        self.control.validate(v, &format!("{prefix}control."));
        if self.control.caution.is_some() {
            crate::core::config::CautionSpec::check_filter(
                v,
                &format!("{prefix}control.caution"),
                &self.filter,
            );
        }
        self.filter.validate(v, &format!("{prefix}filter."), true);
        self.hil.validate(v, &format!("{prefix}hil."));
        if let Some(o) = &self.optimal_ise {
            v.range_open_low(&format!("{prefix}optimal_ise.value"), o.value, 0.0, 1e6);
            if o.source.trim().is_empty() {
                v.fail(
                    &format!("{prefix}optimal_ise.source"),
                    "\"\"",
                    "where the figure comes from",
                );
            }
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    #[serde(default)]
    description: String,
    #[serde(default)]
    defaults: serde_json::Map<String, serde_json::Value>,
    cases: Vec<serde_json::Map<String, serde_json::Value>>,
}

/// A validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Name.
    pub name: String,
    /// What it reproduces.
    pub description: String,
    /// Its cases, defaults applied.
    pub cases: Vec<CaseSpec>,
}

fn merge(base: &mut serde_json::Value, over: serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                merge(b.entry(k).or_insert(serde_json::Value::Null), v);
            }
        }
        (b, o) => *b = o,
    }
}

impl Scenario {
    /// Parse scenario JSON; `file` names it in errors.
    pub fn parse(file: &str, text: &str) -> Result<Scenario, ConfigError> {
        let raw: RawScenario = parse_json(file, text)?;
        let mut v = Validator::default();
        if raw.cases.is_empty() {
            v.fail("cases", "[]", "at least one case");
        }
        let mut cases = Vec::with_capacity(raw.cases.len());
        for (i, case) in raw.cases.into_iter().enumerate() {
            let mut merged = serde_json::Value::Object(raw.defaults.clone());
            merge(&mut merged, serde_json::Value::Object(case));
            let prefix = format!("cases[{i}].");
            let spec: CaseSpec = parse_value(file, &prefix, merged)?;
            let before = v.errors.len();
            spec.validate(&mut v, &prefix);
            // The configs a HIL run would generate from this case (its `hil` overrides
            // included) must be valid too: found now, not when `cstrctl hil` starts.
            for e in if v.errors.len() == before { check_case(&spec) } else { Vec::new() } {
                v.fail(&format!("{prefix}{}", e.field), e.value, e.allowed);
            }
            if v.errors.len() == before
                && let Err(errors) = schedule(&spec)
            {
                for e in errors {
                    v.fail(&format!("{prefix}{}", e.field), e.value, e.allowed);
                }
            }
            if cases.iter().any(|c: &CaseSpec| c.name == spec.name) {
                v.fail(
                    &format!("{prefix}name"),
                    format!("{:?}", spec.name),
                    "a name not used by another case",
                );
            }
            cases.push(spec);
        }
        v.finish(file)?;
        Ok(Scenario { name: raw.name, description: raw.description, cases })
    }

    /// A built-in scenario by name, or a scenario file by path.
    pub fn load(name_or_path: &str) -> Result<Scenario, ConfigError> {
        let path = Path::new(name_or_path);
        if path.exists() {
            return Scenario::parse(name_or_path, &read_file(path)?);
        }
        match BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            Some((n, text)) => Scenario::parse(&format!("built-in scenario {n}"), text),
            None => Err(ConfigError::Io {
                file: name_or_path.to_string(),
                cause: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    format!(
                        "no such file, and not a built-in scenario (built-in: {})",
                        BUILTIN.map(|(n, _)| n).join(", ")
                    ),
                ),
            }),
        }
    }
}

/// HIL settings of a case (scenario field `hil`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HilSpec {
    /// Plant seconds per wall second.
    pub time_scale: f64,
    /// The controller's period, µs; default: one sample period of wall time.
    pub period_us: Option<u64>,
    /// Plant: no command for this long (wall) → fail-safe, ms.
    pub command_timeout_ms: u64,
    /// Controller: no sample for this long (wall) → fail-safe, ms.
    pub sample_timeout_ms: u64,
    /// Faults injected by the plant.
    pub faults: Faults,
    /// Fields merged into the generated controller config (e.g. `rt`, `align`).
    pub controller: serde_json::Map<String, serde_json::Value>,
    /// Fields merged into the generated plant config.
    pub plant: serde_json::Map<String, serde_json::Value>,
    /// Authenticate both directions with a fresh random HMAC key (written to the case
    /// directory, mode 0600).
    pub key: bool,
}

impl Default for HilSpec {
    fn default() -> Self {
        HilSpec {
            time_scale: 100.0,
            period_us: None,
            command_timeout_ms: 200,
            sample_timeout_ms: 200,
            faults: Faults::default(),
            controller: serde_json::Map::new(),
            plant: serde_json::Map::new(),
            key: false,
        }
    }
}

impl HilSpec {
    /// Check the fields that can be checked without generating the configs.
    pub fn validate(&self, v: &mut Validator, prefix: &str) {
        v.range(&format!("{prefix}time_scale"), self.time_scale, 1e-3, 1e4);
        if let Some(p) = self.period_us {
            v.int_range(&format!("{prefix}period_us"), p, 100, 1_000_000);
        }
        v.int_range(&format!("{prefix}command_timeout_ms"), self.command_timeout_ms, 1, 3_600_000);
        v.int_range(&format!("{prefix}sample_timeout_ms"), self.sample_timeout_ms, 1, 3_600_000);
    }
}

/// The generated pair of configs of a case, with the directory they run in.
#[derive(Debug, Clone)]
pub struct CaseConfigs {
    /// The plant's.
    pub plant: PlantConfig,
    /// The controller's.
    pub controller: ControllerConfig,
}

fn merge_into<T: Serialize + serde::de::DeserializeOwned>(
    base: &T,
    over: &serde_json::Map<String, serde_json::Value>,
    what: &str,
    prefix: &str,
) -> Result<T> {
    let mut v = serde_json::to_value(base)?;
    if let serde_json::Value::Object(m) = &mut v {
        for (k, x) in over {
            m.insert(k.clone(), x.clone());
        }
    }
    Ok(parse_value(what, prefix, v)?)
}

/// The key file of a case with `hil.key`, in its directory; `hil::run_case` writes it.
pub const KEY_FILE: &str = "hmac.key";

/// The configs a case runs with (before the sockets are filled in). Pure: with `hil.key` they
/// name the key file [`KEY_FILE`] in `dir`, which the caller writes (`hil::run_case`).
pub fn configs_for(case: &CaseSpec, dir: &Path) -> Result<CaseConfigs> {
    let h = &case.hil;
    // Deterministic = exact measurements with β from them: the closest a real loop gets to
    // "β from the true state".
    let (noise, mode) = match case.mode {
        ControlMode::Deterministic => (NoiseModel::None {}, ControlMode::Unfiltered),
        m => (case.noise, m),
    };
    let wall_period_s = case.sample_period_s / h.time_scale;
    let period_us = h.period_us.unwrap_or_else(|| (wall_period_s * 1e6).round().max(100.0) as u64);
    let plant = PlantConfig {
        listen: Endpoint::Fd(3),
        controller: ([127, 0, 0, 1], 1).into(),
        plant: case.plant.clone(),
        noise,
        seed: case.seed,
        sample_period_s: case.sample_period_s,
        time_scale: h.time_scale,
        duration_s: Some(case.duration_s),
        initial_u_cal_cm2_s_k: case.control.open_loop_u_cal_cm2_s_k,
        command_timeout_ms: h.command_timeout_ms,
        fail_safe_u_cal_cm2_s_k: None,
        u_min_cal_cm2_s_k: case.control.u_lower_cal_cm2_s_k,
        u_max_cal_cm2_s_k: case.control.u_upper_cal_cm2_s_k,
        record_path: Some(dir.join("plant.csv")),
        summary_path: Some(dir.join("plant-summary.json")),
        stats_interval_s: PlantConfig::default().stats_interval_s,
        key_file: None,
        faults: h.faults.clone(),
        log: crate::runtime::service::LogSpec::default(),
        ..PlantConfig::default()
    };
    let mut filter = case.filter.clone();
    if filter.initial_state == crate::core::config::InitialEstimate::Named("true".into()) {
        filter.initial_state =
            crate::core::config::InitialEstimate::State(crate::core::config::InitialState {
                concentration_mol_cm3: case.plant.initial_concentration_mol_cm3,
                temperature_k: case.plant.initial_temperature_k,
            });
    }
    let controller = ControllerConfig {
        listen: Endpoint::Fd(3),
        plant: ([127, 0, 0, 1], 1).into(),
        period_us,
        mode,
        physical: case.plant.physical,
        sample_period_s: case.sample_period_s,
        filter,
        control: case.control.clone(),
        sample_timeout_ms: h.sample_timeout_ms,
        plant_command_timeout_ms: h.command_timeout_ms,
        stats_interval_s: 1.0,
        stats_path: Some(dir.join("controller-stats.json")),
        telemetry_path: Some(dir.join("telemetry.csv")),
        // The flight recorder, as under the systemd unit: `cstrctl replay DIR/recording`.
        recorder: crate::runtime::recorder::RecorderSpec {
            enabled: true,
            dir: dir.join("recording"),
            ..Default::default()
        },
        ..ControllerConfig::default()
    };
    let (mut plant, mut controller) = (plant, controller);
    if h.key {
        let path = dir.join(KEY_FILE);
        plant.key_file = Some(path.clone());
        controller.key_file = Some(path);
    }
    let plant = merge_into(&plant, &h.plant, &format!("case {}", case.name), "hil.plant.")?;
    let controller =
        merge_into(&controller, &h.controller, &format!("case {}", case.name), "hil.controller.")?;
    Ok(CaseConfigs { plant, controller })
}

/// Check that the configs a case would run with are valid (without writing anything); the
/// errors name the case's fields (`hil.controller.period_us`, `hil.faults.drop_rate`, …).
pub fn check_case(case: &CaseSpec) -> Vec<crate::core::config::FieldError> {
    use crate::core::config::{ConfigError, FieldError};
    let remap = |e: ConfigError, side: &str| -> Vec<FieldError> {
        match e {
            ConfigError::Parse { path, message, .. } => vec![FieldError {
                field: path.unwrap_or_else(|| "hil".into()),
                value: "(override)".into(),
                allowed: message,
            }],
            ConfigError::Invalid { errors, .. } => errors
                .into_iter()
                .map(|mut f| {
                    f.field = match f.field.strip_prefix("faults.") {
                        Some(rest) if side == "plant" => format!("hil.faults.{rest}"),
                        _ => format!("hil.{side}.{}", f.field),
                    };
                    f
                })
                .collect(),
            ConfigError::Io { file, cause } => {
                vec![FieldError { field: "hil".into(), value: file, allowed: cause.to_string() }]
            }
        }
    };
    let cfgs = match configs_for(case, Path::new(".")) {
        Ok(c) => c,
        Err(e) => {
            return match e.downcast::<ConfigError>() {
                Ok(ce) => remap(ce, ""),
                Err(e) => vec![FieldError {
                    field: "hil".into(),
                    value: "(overrides)".into(),
                    allowed: e.to_string(),
                }],
            };
        }
    };
    let mut out = Vec::new();
    if let Err(e) = cfgs.plant.validate("") {
        out.extend(remap(e, "plant"));
    }
    if let Err(e) = cfgs.controller.validate("") {
        out.extend(remap(e, "controller"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_scenarios_parse_and_validate() {
        for (name, _) in BUILTIN {
            let s = Scenario::load(name).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(s.name, name);
            assert!(!s.cases.is_empty());
        }
    }

    #[test]
    fn case_fields_override_defaults_deeply() {
        let s = Scenario::parse(
            "t.json",
            r#"{"name": "t", "defaults": {"filter": {"m": 5, "p0": 1}, "duration_s": 10},
                "cases": [{"name": "a"}, {"name": "b", "filter": {"m": 7}}]}"#,
        )
        .unwrap();
        assert_eq!((s.cases[0].filter.m, s.cases[1].filter.m), (5.0, 7.0));
        assert_eq!(s.cases[1].duration_s, 10.0);
        assert_eq!(s.cases[1].filter.p0, crate::core::config::P0Spec::All(1.0));
    }

    #[test]
    fn bad_cases_name_the_file_the_case_and_the_field() {
        let e = Scenario::parse(
            "bad.json",
            r#"{"name": "t", "cases": [{"name": "a", "sample_period_s": 0}]}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with("bad.json:")
                && e.contains("cases[0].sample_period_s")
                && e.contains("[0.0001, 100]"),
            "{e}"
        );
        let e = Scenario::parse(
            "bad.json",
            r#"{"name": "t", "cases": [{"name": "a", "filter": {"mx": 1}}]}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("cases[0].filter") && e.contains("unknown field `mx`"), "{e}");
        let e = Scenario::parse(
            "bad.json",
            r#"{"name": "t", "cases": [{"name": "a"}, {"name": "a"}]}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("cases[1].name"), "{e}");
        for (steps, field, allowed) in [
            (
                r#"[{"at_s": 10, "setpoint_k": 450, "auto": true}]"#,
                "cases[0].operator[0]",
                "exactly one of",
            ),
            (
                r#"[{"at_s": 10, "auto": true, "ramp_k_per_min": 1}]"#,
                "cases[0].operator[0]",
                "only with setpoint_k",
            ),
            (
                r#"[{"at_s": 20, "auto": true}, {"at_s": 10, "auto": true}]"#,
                "cases[0].operator[1].at_s",
                "from 20",
            ),
            (r#"[{"at_s": 600, "auto": true}]"#, "cases[0].operator[0].at_s", "duration_s = 500"),
            (
                r#"[{"at_s": 1, "setpoint_k": 495}]"#,
                "cases[0].operator[0].setpoint_k",
                "operator limits 448..465",
            ),
            (
                r#"[{"at_s": 1, "setpoint_k": 450, "ramp_k_per_min": 1e4}]"#,
                "cases[0].operator[0].ramp_k_per_min",
                "to 60 K/min",
            ),
            (
                r#"[{"at_s": 1, "manual_u": 2e-3}]"#,
                "cases[0].operator[0].manual_u",
                "outside the bounds",
            ),
            (
                r#"[{"at_s": 1, "setpont_k": 450}]"#,
                "cases[0].operator",
                "unknown field `setpont_k`",
            ),
        ] {
            let text =
                format!(r#"{{"name": "t", "cases": [{{"name": "a", "operator": {steps}}}]}}"#);
            let e = Scenario::parse("bad.json", &text).unwrap_err().to_string();
            assert!(e.contains(field) && e.contains(allowed), "{steps}: {e}");
        }
        let e = Scenario::load("no-such-scenario").unwrap_err().to_string();
        assert!(e.contains("paper-control"), "{e}");
    }
}
