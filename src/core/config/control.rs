//! The control law's schema (`control`).

use serde::{Deserialize, Serialize};

use super::Validator;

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
    /// |β| at or above which the law's request for a bound goes past the dwell (None: never).
    pub dwell_yield_beta: Option<f64>,
    /// Largest change of U per plant second, cal/(cm² s K) per s (None: none, the paper's law).
    pub rate_limit_cal_cm2_s_k_per_s: Option<f64>,
    /// U held in open-loop mode.
    pub open_loop_u_cal_cm2_s_k: f64,
    /// Caution while the estimate is in doubt of its side of the set point (None: off, the
    /// paper's certainty-equivalent law; `core::caution`, docs/CONTROL.md "The start").
    #[serde(skip_serializing_if = "Option::is_none")]
    pub caution: Option<CautionSpec>,
}

/// `control.caution`: the law's bound turned by the expected switching function of the
/// optimal return over the estimate's distribution (`core::caution`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CautionSpec {
    /// Plant time the law's rollout from each point of the estimate's distribution covers, s.
    pub horizon_s: f64,
    /// The rollout's step, plant s.
    pub step_s: f64,
    /// Least probability that the estimate is on the wrong side of the set point at which
    /// the caution is computed (below it: the law as it is).
    pub min_doubt: f64,
    /// σ of the quadrature over the filter's σ of T̂ (1: the filter's own).
    pub spread: f64,
    /// Longest start, plant s from a session's first sample.
    pub window_s: f64,
}

impl Default for CautionSpec {
    /// The shipped settings (docs/CONTROL.md, "The start").
    fn default() -> Self {
        CautionSpec { horizon_s: 60.0, step_s: 0.5, min_doubt: 1e-3, spread: 1.25, window_s: 60.0 }
    }
}

impl CautionSpec {
    /// The caution reads the filter's P as the estimate's covariance: with the paper's M
    /// (R = 1/(M Δτ), some 3000 times error model I's variance) it is not one, and a P that
    /// stays wide keeps the start in doubt (a law that heats whatever it sees). Needs an R
    /// that is the sensor's: `filter.r`, or `filter.measurement_noise`.
    pub fn check_filter(v: &mut Validator, field: &str, filter: &super::FilterSpec) {
        if filter.r.is_none() && filter.measurement_noise.is_none() {
            v.fail(
                field,
                "set with the paper's M",
                "only with filter.measurement_noise or filter.r (a P that is the estimate's covariance)",
            );
        }
    }

    /// The core's settings, in the model's time (`tau_s`: plant seconds per unit).
    pub fn settings(&self, tau_s: f64) -> crate::core::caution::CautionSettings {
        crate::core::caution::CautionSettings {
            steps: (self.horizon_s / self.step_s).round() as usize,
            step: self.step_s / tau_s,
            min_doubt: self.min_doubt,
            spread: self.spread,
            window_s: self.window_s,
        }
    }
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
            dwell_yield_beta: None,
            rate_limit_cal_cm2_s_k_per_s: None,
            open_loop_u_cal_cm2_s_k: 5e-4,
            caution: None,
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
                dwell_yield_beta: self.dwell_yield_beta.unwrap_or(f64::INFINITY),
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
        if let Some(b) = self.dwell_yield_beta {
            v.range_open_low(&format!("{prefix}dwell_yield_beta"), b, 0.0, 1e3);
        }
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
        if let Some(c) = &self.caution {
            let p = format!("{prefix}caution.");
            v.range(&format!("{p}step_s"), c.step_s, 0.01, 10.0);
            // The horizon in steps of a valid step_s (a bad one is named alone).
            if !v.failed(&format!("{p}step_s")) {
                let max_h = crate::core::caution::MAX_STEPS as f64 * c.step_s;
                v.range(&format!("{p}horizon_s"), c.horizon_s, c.step_s, max_h);
            }
            v.range_open_low(&format!("{p}min_doubt"), c.min_doubt, 0.0, 0.5);
            v.range(&format!("{p}spread"), c.spread, 0.5, 4.0);
            v.range_open_low(&format!("{p}window_s"), c.window_s, 0.0, 3600.0);
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::config::parse_json;
    use crate::core::model::cstr::CstrPhysical;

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
            (r#"{"dwell_yield_beta": 0}"#, "control.dwell_yield_beta", "(0, 1000]"),
            (r#"{"dwell_yield_beta": -1}"#, "control.dwell_yield_beta", "(0, 1000]"),
            (r#"{"caution": {"spread": 9}}"#, "control.caution.spread", "[0.5, 4]"),
            (r#"{"caution": {"step_s": 0}}"#, "control.caution.step_s", "[0.01, 10]"),
            (r#"{"caution": {"horizon_s": 1000}}"#, "control.caution.horizon_s", "[0.5, 200]"),
            (r#"{"caution": {"min_doubt": 0}}"#, "control.caution.min_doubt", "(0, 0.5]"),
        ] {
            let spec: ControlSpec = parse_json("c.json", json).unwrap();
            let mut v = Validator::default();
            spec.validate(&mut v, "control.");
            let s = v.finish("c.json").unwrap_err().to_string();
            assert!(s.contains(&format!("field `{field}`")) && s.contains(allowed), "{s}");
        }
        let spec: ControlSpec =
            parse_json("c.json", r#"{"min_dwell_s": 2, "rate_limit_cal_cm2_s_k_per_s": 1e-4, "dwell_yield_beta": 0.003}"#)
                .unwrap();
        let mut v = Validator::default();
        spec.validate(&mut v, "control.");
        assert!(v.errors.is_empty(), "{:?}", v.errors);
        let law = spec.law(&CstrPhysical::default().groups());
        assert_eq!(law.limits.min_dwell_s, 2.0);
        assert_eq!(law.limits.dwell_yield_beta, 0.003);
        assert_eq!(
            ControlSpec::default().law(&CstrPhysical::default().groups()).limits.dwell_yield_beta,
            f64::INFINITY
        );
        // U^d = 5e-4: 1e-4 of U per second is 0.2 of u per second.
        assert!((law.limits.rate_per_s - 0.2).abs() < 1e-12, "{}", law.limits.rate_per_s);
    }
}
