//! The alarms' settings (config `alarms`): the file as written, the defaults of each alarm,
//! its validation and what a reload may change.

use serde::{Deserialize, Serialize};

use crate::core::config::Validator;

use super::view::{AlarmId, Priority};

/// The most samples the measured alarms' median may span (`alarms.measured_median_samples`).
pub const MAX_MEDIAN_SAMPLES: usize = 255;

/// A limit alarm on a temperature (config `alarms.estimate_high` and the like). A key left
/// out of a given object takes that alarm's default ([`AlarmsSpec::default`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LimitSpec {
    /// Annunciate it.
    pub enabled: bool,
    /// The limit, K.
    pub limit_k: f64,
    /// The value must be back past the limit by this much to clear, K.
    pub deadband_k: f64,
    /// Past the limit this long (plant time) before it is raised, s.
    pub on_delay_s: f64,
    /// Back past limit and deadband this long before it clears, s.
    pub off_delay_s: f64,
    /// Its priority (a trip's must be `critical`).
    pub priority: Priority,
}

/// An alarm on the filter's health (config `alarms.filter_inconsistent`,
/// `alarms.filter_fail_safe`); a key left out takes that alarm's default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ConditionSpec {
    /// Annunciate it.
    pub enabled: bool,
    /// It clears this long (plant time) after its condition last held, s.
    pub hold_s: f64,
    /// Its priority.
    pub priority: Priority,
}

/// An alarm on a condition with delays both ways (config `alarms.extinguished`); a key left
/// out takes that alarm's default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DelaySpec {
    /// Annunciate it.
    pub enabled: bool,
    /// Its condition must hold this long (plant time) to raise it, s.
    pub on_delay_s: f64,
    /// And be gone this long to clear it, s.
    pub off_delay_s: f64,
    /// Its priority.
    pub priority: Priority,
}

/// The actuator alarm (config `alarms.actuator`): the plant's read-back against the commands
/// (`core::actuator`); a key left out takes its default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ActuatorSpec {
    /// Annunciate it.
    pub enabled: bool,
    /// Raised once the read-back's discrepancy time has reached this, plant s: the time a
    /// read-back may disagree with the commands (an agreeing interval pays back a tenth of
    /// itself, `core::actuator::PAYBACK`).
    pub tolerance_s: f64,
    /// It clears this long (plant time) after the discrepancy time is back at 0, s.
    pub hold_s: f64,
    /// Its priority.
    pub priority: Priority,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActuatorFile {
    enabled: Option<bool>,
    tolerance_s: Option<f64>,
    hold_s: Option<f64>,
    priority: Option<Priority>,
}

fn actuator_over(f: Option<ActuatorFile>, d: ActuatorSpec) -> ActuatorSpec {
    let Some(f) = f else { return d };
    ActuatorSpec {
        enabled: f.enabled.unwrap_or(d.enabled),
        tolerance_s: f.tolerance_s.unwrap_or(d.tolerance_s),
        hold_s: f.hold_s.unwrap_or(d.hold_s),
        priority: f.priority.unwrap_or(d.priority),
    }
}

/// The file's `alarms` section as written: every key may be left out, and takes the default
/// of its own alarm (a field default of serde's could not tell `estimate_high` from
/// `estimate_high_high`).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct AlarmsFile {
    enabled: Option<bool>,
    measured_median_samples: Option<u32>,
    estimate_high_high: Option<LimitFile>,
    measured_high_high: Option<LimitFile>,
    estimate_high: Option<LimitFile>,
    estimate_low: Option<LimitFile>,
    measured_high: Option<LimitFile>,
    measured_low: Option<LimitFile>,
    filter_fail_safe: Option<ConditionFile>,
    filter_inconsistent: Option<ConditionFile>,
    actuator: Option<ActuatorFile>,
    extinguished: Option<DelayFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DelayFile {
    enabled: Option<bool>,
    on_delay_s: Option<f64>,
    off_delay_s: Option<f64>,
    priority: Option<Priority>,
}

fn delay_over(f: Option<DelayFile>, d: DelaySpec) -> DelaySpec {
    let Some(f) = f else { return d };
    DelaySpec {
        enabled: f.enabled.unwrap_or(d.enabled),
        on_delay_s: f.on_delay_s.unwrap_or(d.on_delay_s),
        off_delay_s: f.off_delay_s.unwrap_or(d.off_delay_s),
        priority: f.priority.unwrap_or(d.priority),
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LimitFile {
    enabled: Option<bool>,
    limit_k: Option<f64>,
    deadband_k: Option<f64>,
    on_delay_s: Option<f64>,
    off_delay_s: Option<f64>,
    priority: Option<Priority>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConditionFile {
    enabled: Option<bool>,
    hold_s: Option<f64>,
    priority: Option<Priority>,
}

fn limit_over(f: Option<LimitFile>, d: LimitSpec) -> LimitSpec {
    let Some(f) = f else { return d };
    LimitSpec {
        enabled: f.enabled.unwrap_or(d.enabled),
        limit_k: f.limit_k.unwrap_or(d.limit_k),
        deadband_k: f.deadband_k.unwrap_or(d.deadband_k),
        on_delay_s: f.on_delay_s.unwrap_or(d.on_delay_s),
        off_delay_s: f.off_delay_s.unwrap_or(d.off_delay_s),
        priority: f.priority.unwrap_or(d.priority),
    }
}

fn condition_over(f: Option<ConditionFile>, d: ConditionSpec) -> ConditionSpec {
    let Some(f) = f else { return d };
    ConditionSpec {
        enabled: f.enabled.unwrap_or(d.enabled),
        hold_s: f.hold_s.unwrap_or(d.hold_s),
        priority: f.priority.unwrap_or(d.priority),
    }
}

impl From<AlarmsFile> for AlarmsSpec {
    fn from(f: AlarmsFile) -> Self {
        let d = AlarmsSpec::default();
        AlarmsSpec {
            enabled: f.enabled.unwrap_or(d.enabled),
            measured_median_samples: f.measured_median_samples.unwrap_or(d.measured_median_samples),
            estimate_high_high: limit_over(f.estimate_high_high, d.estimate_high_high),
            measured_high_high: limit_over(f.measured_high_high, d.measured_high_high),
            estimate_high: limit_over(f.estimate_high, d.estimate_high),
            estimate_low: limit_over(f.estimate_low, d.estimate_low),
            measured_high: limit_over(f.measured_high, d.measured_high),
            measured_low: limit_over(f.measured_low, d.measured_low),
            filter_fail_safe: condition_over(f.filter_fail_safe, d.filter_fail_safe),
            filter_inconsistent: condition_over(f.filter_inconsistent, d.filter_inconsistent),
            extinguished: delay_over(f.extinguished, d.extinguished),
            actuator: actuator_over(f.actuator, d.actuator),
        }
    }
}

impl LimitSpec {
    fn new(limit_k: f64, deadband_k: f64, on_delay_s: f64, off_delay_s: f64, p: Priority) -> Self {
        LimitSpec { enabled: true, limit_k, deadband_k, on_delay_s, off_delay_s, priority: p }
    }
}

/// The alarms and the trip (config `alarms`; docs/ALARMS.md). Without the section, or with
/// `enabled: false`, there are none and the loop runs as before them. Any key left out takes
/// its default here.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "AlarmsFile")]
pub struct AlarmsSpec {
    /// Evaluate the alarms (and the trip) at all.
    pub enabled: bool,
    /// The measured alarms see the median of this many samples (odd, 1..=255).
    pub measured_median_samples: u32,
    /// T̂ high-high: the trip on the estimate.
    pub estimate_high_high: LimitSpec,
    /// The measured temperature high-high: the trip on the measurement.
    pub measured_high_high: LimitSpec,
    /// T̂ high.
    pub estimate_high: LimitSpec,
    /// T̂ low.
    pub estimate_low: LimitSpec,
    /// The measured temperature high.
    pub measured_high: LimitSpec,
    /// The measured temperature low.
    pub measured_low: LimitSpec,
    /// The loop is fail-safe for the filter.
    pub filter_fail_safe: ConditionSpec,
    /// The filter inflated, refused a step or was restarted.
    pub filter_inconsistent: ConditionSpec,
    /// The estimate is past the point of no return (docs/ALARMS.md, "Extinguished").
    pub extinguished: DelaySpec,
    /// The plant's read-back disagrees with the commands.
    pub actuator: ActuatorSpec,
}

impl Default for AlarmsSpec {
    /// Off, with the values the shipped configs turn on (for the 460.91 K design point under
    /// error model I; docs/ALARMS.md, "Choosing the limits").
    fn default() -> Self {
        use Priority::*;
        AlarmsSpec {
            enabled: false,
            measured_median_samples: 255,
            estimate_high_high: LimitSpec::new(480.0, 5.0, 3.0, 5.0, Critical),
            measured_high_high: LimitSpec::new(500.0, 5.0, 1.0, 5.0, Critical),
            estimate_high: LimitSpec::new(470.0, 2.0, 5.0, 5.0, High),
            estimate_low: LimitSpec::new(430.0, 2.0, 20.0, 5.0, Medium),
            measured_high: LimitSpec::new(490.0, 2.0, 10.0, 10.0, Medium),
            measured_low: LimitSpec::new(430.0, 2.0, 10.0, 10.0, Low),
            filter_fail_safe: ConditionSpec { enabled: true, hold_s: 0.0, priority: High },
            filter_inconsistent: ConditionSpec { enabled: true, hold_s: 60.0, priority: Low },
            extinguished: DelaySpec {
                enabled: true,
                on_delay_s: 20.0,
                off_delay_s: 5.0,
                priority: Critical,
            },
            actuator: ActuatorSpec { enabled: true, tolerance_s: 1.0, hold_s: 0.0, priority: High },
        }
    }
}

impl AlarmsSpec {
    /// The limit settings of alarm `id` (None for the filter's).
    pub fn limit(&self, id: AlarmId) -> Option<&LimitSpec> {
        match id {
            AlarmId::MeasuredHigh => Some(&self.measured_high),
            AlarmId::MeasuredLow => Some(&self.measured_low),
            AlarmId::EstimateHigh => Some(&self.estimate_high),
            AlarmId::EstimateLow => Some(&self.estimate_low),
            AlarmId::MeasuredHighHigh => Some(&self.measured_high_high),
            AlarmId::EstimateHighHigh => Some(&self.estimate_high_high),
            AlarmId::FilterInconsistent
            | AlarmId::FilterFailSafe
            | AlarmId::Extinguished
            | AlarmId::StateUnknown
            | AlarmId::Actuator => None,
        }
    }

    pub(super) fn condition(&self, id: AlarmId) -> Option<&ConditionSpec> {
        match id {
            AlarmId::FilterInconsistent => Some(&self.filter_inconsistent),
            AlarmId::FilterFailSafe => Some(&self.filter_fail_safe),
            _ => None,
        }
    }

    /// Check every field; names start with `prefix` (`alarms.`).
    pub fn validate(&self, v: &mut Validator, prefix: &str) {
        if !self.enabled {
            return;
        }
        let n = self.measured_median_samples;
        if !(1..=MAX_MEDIAN_SAMPLES as u32).contains(&n) || n % 2 == 0 {
            v.fail(
                &format!("{prefix}measured_median_samples"),
                n,
                format!("an odd integer in [1, {MAX_MEDIAN_SAMPLES}]"),
            );
        }
        for id in AlarmId::ALL {
            let field = |f: &str| format!("{prefix}{}.{f}", id.name());
            if let Some(l) = self.limit(id) {
                v.range(&field("limit_k"), l.limit_k, 1.0, 5000.0);
                v.range(&field("deadband_k"), l.deadband_k, 0.0, 100.0);
                v.range(&field("on_delay_s"), l.on_delay_s, 0.0, 3600.0);
                v.range(&field("off_delay_s"), l.off_delay_s, 0.0, 3600.0);
                if id.is_trip() && l.priority != Priority::Critical {
                    v.fail(&field("priority"), l.priority.as_str(), "\"critical\" (a trip)");
                }
            } else if let Some(c) = self.condition(id) {
                v.range(&field("hold_s"), c.hold_s, 0.0, 3600.0);
            } else if id == AlarmId::Extinguished {
                let e = &self.extinguished;
                v.range(&field("on_delay_s"), e.on_delay_s, 0.0, 3600.0);
                v.range(&field("off_delay_s"), e.off_delay_s, 0.0, 3600.0);
            }
        }
        let a = &self.actuator;
        v.range_open_low(&format!("{prefix}actuator.tolerance_s"), a.tolerance_s, 0.0, 3600.0);
        v.range(&format!("{prefix}actuator.hold_s"), a.hold_s, 0.0, 3600.0);
        // Low below high below high-high on each signal, or the alarms contradict each other
        // (a high-high that trips before its high warns).
        for (lo, hi, hh) in [
            (AlarmId::EstimateLow, AlarmId::EstimateHigh, AlarmId::EstimateHighHigh),
            (AlarmId::MeasuredLow, AlarmId::MeasuredHigh, AlarmId::MeasuredHighHigh),
        ] {
            let (l, h, x) = (self.limit(lo), self.limit(hi), self.limit(hh));
            let (Some(l), Some(h), Some(x)) = (l, h, x) else { continue };
            if l.enabled && h.enabled && l.limit_k >= h.limit_k {
                v.fail(
                    &format!("{prefix}{}.limit_k", lo.name()),
                    l.limit_k,
                    format!("below {prefix}{}.limit_k ({} K)", hi.name(), h.limit_k),
                );
            }
            if h.enabled && x.enabled && h.limit_k >= x.limit_k {
                v.fail(
                    &format!("{prefix}{}.limit_k", hh.name()),
                    x.limit_k,
                    format!("above {prefix}{}.limit_k ({} K)", hi.name(), h.limit_k),
                );
            }
        }
    }
}

/// One field that differs between two `alarms` sections ([`AlarmsSpec::differences`]).
#[derive(Debug, Clone, PartialEq)]
pub struct SpecChange {
    /// Its name below `alarms.`, e.g. `estimate_high.limit_k`.
    pub field: String,
    /// The running value and the new one, as the file writes them.
    pub before: String,
    /// The new value.
    pub after: String,
    /// A SIGHUP may change it ([`super::Alarms::reconfigure`]); else only a restart can.
    pub reloadable: bool,
}

impl AlarmsSpec {
    /// What differs from `self` in `new`, in the order of [`AlarmId::ALL`]. Limits, deadbands, delays and
    /// priorities may change at run time; which alarms exist (`enabled`, each alarm's
    /// `enabled`) and the median's length only at a restart: turning an alarm or the trip
    /// on or off is a change of the protection itself, and a new median would start empty.
    pub fn differences(&self, new: &AlarmsSpec) -> Vec<SpecChange> {
        use std::fmt::Display;
        let mut out = Vec::new();
        let mut diff = |field: String, a: &dyn Display, b: &dyn Display, reloadable: bool| {
            let (before, after) = (a.to_string(), b.to_string());
            if before != after {
                out.push(SpecChange { field, before, after, reloadable });
            }
        };
        diff("enabled".into(), &self.enabled, &new.enabled, false);
        let (a, b) = (self.measured_median_samples, new.measured_median_samples);
        diff("measured_median_samples".into(), &a, &b, false);
        for id in AlarmId::ALL {
            let f = |name: &str| format!("{}.{name}", id.name());
            match (self.limit(id), new.limit(id), self.condition(id), new.condition(id)) {
                (Some(a), Some(b), _, _) => {
                    diff(f("enabled"), &a.enabled, &b.enabled, false);
                    diff(f("limit_k"), &a.limit_k, &b.limit_k, true);
                    diff(f("deadband_k"), &a.deadband_k, &b.deadband_k, true);
                    diff(f("on_delay_s"), &a.on_delay_s, &b.on_delay_s, true);
                    diff(f("off_delay_s"), &a.off_delay_s, &b.off_delay_s, true);
                    diff(f("priority"), &a.priority.as_str(), &b.priority.as_str(), true);
                }
                (_, _, Some(a), Some(b)) => {
                    diff(f("enabled"), &a.enabled, &b.enabled, false);
                    diff(f("hold_s"), &a.hold_s, &b.hold_s, true);
                    diff(f("priority"), &a.priority.as_str(), &b.priority.as_str(), true);
                }
                _ if id == AlarmId::Extinguished => {
                    let (a, b) = (&self.extinguished, &new.extinguished);
                    diff(f("enabled"), &a.enabled, &b.enabled, false);
                    diff(f("on_delay_s"), &a.on_delay_s, &b.on_delay_s, true);
                    diff(f("off_delay_s"), &a.off_delay_s, &b.off_delay_s, true);
                    diff(f("priority"), &a.priority.as_str(), &b.priority.as_str(), true);
                }
                _ => {}
            }
        }
        let (a, b) = (&self.actuator, &new.actuator);
        diff("actuator.enabled".into(), &a.enabled, &b.enabled, false);
        diff("actuator.tolerance_s".into(), &a.tolerance_s, &b.tolerance_s, true);
        diff("actuator.hold_s".into(), &a.hold_s, &b.hold_s, true);
        diff("actuator.priority".into(), &a.priority.as_str(), &b.priority.as_str(), true);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::*;
    use super::*;
    use crate::core::config::Validator;

    #[test]
    fn the_differences_of_two_sections_say_which_a_reload_may_change() {
        let a = on();
        assert!(a.differences(&a).is_empty());
        let mut b = on();
        b.estimate_high.limit_k = 465.0;
        b.filter_inconsistent.hold_s = 30.0;
        b.measured_median_samples = 7;
        b.estimate_high_high.enabled = false;
        let d: Vec<(String, String, String, bool)> = a
            .differences(&b)
            .into_iter()
            .map(|c| (c.field, c.before, c.after, c.reloadable))
            .collect();
        let want = [
            ("measured_median_samples", "5", "7", false),
            ("estimate_high_high.enabled", "true", "false", false),
            ("estimate_high.limit_k", "470", "465", true),
            ("filter_inconsistent.hold_s", "60", "30", true),
        ];
        assert_eq!(
            d,
            want.map(|(f, x, y, r)| (f.to_string(), x.to_string(), y.to_string(), r)).to_vec()
        );
    }

    #[test]
    fn validation_names_the_field_and_what_is_allowed() {
        let check = |s: AlarmsSpec| {
            let mut v = Validator::default();
            s.validate(&mut v, "alarms.");
            v.errors.into_iter().map(|e| (e.field, e.allowed)).collect::<Vec<_>>()
        };
        assert!(check(on()).is_empty());
        assert!(check(AlarmsSpec { enabled: true, ..AlarmsSpec::default() }).is_empty());
        let mut s = on();
        s.measured_median_samples = 64;
        s.estimate_high_high.limit_k = 465.0;
        s.estimate_low.deadband_k = -1.0;
        s.filter_inconsistent.hold_s = f64::NAN;
        s.measured_high_high.priority = Priority::Low;
        let e = check(s);
        let fields: Vec<&str> = e.iter().map(|(f, _)| f.as_str()).collect();
        assert_eq!(
            fields,
            [
                "alarms.measured_median_samples",
                "alarms.measured_high_high.priority",
                "alarms.estimate_low.deadband_k",
                "alarms.filter_inconsistent.hold_s",
                "alarms.estimate_high_high.limit_k",
            ]
        );
        assert_eq!(e[0].1, "an odd integer in [1, 255]");
        assert_eq!(e[4].1, "above alarms.estimate_high.limit_k (470 K)");
        // Off: nothing is checked, as nothing is used.
        assert!(check(AlarmsSpec { enabled: false, ..s }).is_empty());
    }

    #[test]
    fn a_partial_section_takes_the_defaults_of_the_rest() {
        let s: AlarmsSpec = serde_json::from_str(
            r#"{ "enabled": true, "estimate_high": { "limit_k": 475, "priority": "medium" },
                 "estimate_high_high": { "on_delay_s": 2 } }"#,
        )
        .unwrap();
        let d = AlarmsSpec::default();
        assert_eq!(s.estimate_high, LimitSpec::new(475.0, 2.0, 5.0, 5.0, Priority::Medium));
        // Each alarm's own defaults: the trip's deadband is 5 K, not the high alarm's 2 K.
        assert_eq!(s.estimate_high_high, LimitSpec { on_delay_s: 2.0, ..d.estimate_high_high });
        assert_eq!(s.measured_low, d.measured_low);
        let back: AlarmsSpec = serde_json::from_value(serde_json::to_value(s).unwrap()).unwrap();
        assert_eq!(back, s, "reads back unchanged (the recorder's config)");
        let e = serde_json::from_str::<AlarmsSpec>(r#"{ "estimate_high": { "limit": 1 } }"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `limit`"), "{e}");
    }
}
