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

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::core::config::{
    ConfigError, ControlSpec, FilterSpec, PlantSpec, Validator, parse_json, parse_value, read_file,
};
use crate::core::control::ControlMode;
use crate::core::noise::NoiseModel;

/// The built-in scenarios: (name, JSON text).
pub const BUILTIN: [(&str, &str); 6] = [
    ("paper-estimation", include_str!("../../config/scenarios/paper-estimation.json")),
    ("paper-parameter", include_str!("../../config/scenarios/paper-parameter.json")),
    ("paper-control", include_str!("../../config/scenarios/paper-control.json")),
    ("drift", include_str!("../../config/scenarios/drift.json")),
    ("law-tradeoff", include_str!("../../config/scenarios/law-tradeoff.json")),
    ("shipped-law", include_str!("../../config/scenarios/shipped-law.json")),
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
    pub hil: crate::hil::HilSpec,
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
            hil: crate::hil::HilSpec::default(),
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
        self.filter.validate(v, &format!("{prefix}filter."), true);
        self.hil.validate(v, &format!("{prefix}hil."));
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
            for e in
                if v.errors.len() == before { crate::hil::check_case(&spec) } else { Vec::new() }
            {
                v.fail(&format!("{prefix}{}", e.field), e.value, e.allowed);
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
        let e = Scenario::load("no-such-scenario").unwrap_err().to_string();
        assert!(e.contains("paper-control"), "{e}");
    }
}
