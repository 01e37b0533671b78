//! The true plant's schema (`plant` in a scenario case and the plant daemon's config).

use serde::{Deserialize, Serialize};

use super::Validator;
use crate::core::model::cstr::CstrPhysical;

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
