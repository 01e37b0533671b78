//! Alarms on the reactor's temperature and the filter's health, and the high-high trip.
//!
//! Pure, like the rest of the core: every evaluation takes the plant time of the sample it
//! answers (plant seconds), so delays run on the plant's clock and the state machine is tested
//! in simulated time. Nothing here allocates: the median window is a fixed array.
//!
//! **The alarms** (config `alarms`, docs/ALARMS.md):
//!
//! | name | on | raised when |
//! |---|---|---|
//! | `measured_high`, `measured_low` | the raw measurement, median of the last N samples | above / below the limit |
//! | `estimate_high`, `estimate_low` | T̂, the filter's estimate | above / below the limit |
//! | `measured_high_high`, `estimate_high_high` | as above | above the trip limit: the **trip** |
//! | `filter_inconsistent` | the core's filter events | a covariance inflation, a refused filter step or a gate restart within `hold_s` |
//! | `filter_fail_safe` | the core's health | the loop is fail-safe because the filter is not trusted (restarted, recovering) |
//! | `extinguished` | x̂ against the model's point of no return | the estimate is past the separatrix of the least cooling (`model::ignition`): no U in range re-ignites the reactor |
//! | `state_unknown` | the controller's start | the state saved before a restart could not be restored: the **trip** from the start |
//! | `actuator` | the plant's read-back (protocol v2) | it disagreed with the commands for `tolerance_s` (`core::actuator`'s discrepancy time) |
//!
//! A limit alarm is raised once its value has been past the limit for `on_delay_s` and cleared
//! once it has been back by more than `deadband_k` for `off_delay_s`; a value inside the
//! deadband restarts both delays, so noise about the limit cannot chatter it. The measured
//! alarms see a median, not the samples: under error model I a single sample is ±46 K
//! (docs/MODEL.md), and a median needs half its window past the limit, which one wild sample
//! never is. They are blind until the window is full (N samples of a session).
//!
//! **States** (ISA-18.2's alarm state model, states A–E): `NORM` (normal), `UNACK` (active,
//! unacknowledged), `ACKED` (active, acknowledged), `RTNUN` (returned to normal,
//! unacknowledged) and, for the trips, `LATCHED` (returned to normal, still latched). An
//! acknowledgement moves `UNACK` → `ACKED`, `RTNUN` → `NORM` and `LATCHED` → `NORM`. Shelving,
//! suppression by design and out-of-service (states F–H) are not implemented: every
//! configured alarm is always annunciated.
//!
//! **The trip** holds while either high-high alarm is not `NORM`: the command is maximum
//! cooling (the upper bound of U), whatever the law, the fail-safe U or the operator asked
//! (`ControllerCore::decide`). A trip alarm latches: when its temperature is back below the
//! limit less the deadband it goes to `LATCHED`, not `RTNUN`, and only an acknowledgement given
//! then releases it. An acknowledgement while the temperature is still high acknowledges the
//! alarm (`ACKED`) but does not pre-arm the release: the operator acknowledges again once it
//! is clear, as a trip's reset is done on a plant seen to be safe.

use serde::{Deserialize, Serialize};

use crate::core::config::Validator;

/// The most samples the measured alarms' median may span (`alarms.measured_median_samples`).
pub const MAX_MEDIAN_SAMPLES: usize = 255;

/// One alarm of the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AlarmId {
    /// The measured temperature (its median) above `alarms.measured_high.limit_k`.
    MeasuredHigh,
    /// The measured temperature (its median) below `alarms.measured_low.limit_k`.
    MeasuredLow,
    /// T̂ above `alarms.estimate_high.limit_k`.
    EstimateHigh,
    /// T̂ below `alarms.estimate_low.limit_k`.
    EstimateLow,
    /// The measured temperature (its median) above the trip limit: trips.
    MeasuredHighHigh,
    /// T̂ above the trip limit: trips.
    EstimateHighHigh,
    /// The filter was found inconsistent, refused a step or was restarted by the gate.
    FilterInconsistent,
    /// The loop is fail-safe because the filter is not trusted.
    FilterFailSafe,
    /// The estimate is past the point of no return: no U in range re-ignites the reactor.
    Extinguished,
    /// The state saved before a restart (trips, the operator's mode) could not be restored:
    /// trips from the start (`Alarms::raise_state_unknown`).
    StateUnknown,
    /// The plant's read-back disagrees with the commands (`core::actuator`).
    Actuator,
}

/// Which way a limit alarm looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Direction {
    High,
    Low,
    /// A condition, not a limit (the filter's alarms).
    Condition,
}

impl AlarmId {
    /// How many alarms there are.
    pub const COUNT: usize = 11;

    /// Every alarm, in the order they are listed (the trips first, then by what they watch).
    pub const ALL: [AlarmId; AlarmId::COUNT] = [
        AlarmId::EstimateHighHigh,
        AlarmId::MeasuredHighHigh,
        AlarmId::StateUnknown,
        AlarmId::Extinguished,
        AlarmId::EstimateHigh,
        AlarmId::EstimateLow,
        AlarmId::MeasuredHigh,
        AlarmId::MeasuredLow,
        AlarmId::FilterFailSafe,
        AlarmId::FilterInconsistent,
        AlarmId::Actuator,
    ];

    /// Its name: the config key under `alarms`, `ALARM=` in the journal.
    pub fn name(self) -> &'static str {
        match self {
            AlarmId::MeasuredHigh => "measured_high",
            AlarmId::MeasuredLow => "measured_low",
            AlarmId::EstimateHigh => "estimate_high",
            AlarmId::EstimateLow => "estimate_low",
            AlarmId::MeasuredHighHigh => "measured_high_high",
            AlarmId::EstimateHighHigh => "estimate_high_high",
            AlarmId::FilterInconsistent => "filter_inconsistent",
            AlarmId::FilterFailSafe => "filter_fail_safe",
            AlarmId::Extinguished => "extinguished",
            AlarmId::StateUnknown => "state_unknown",
            AlarmId::Actuator => "actuator",
        }
    }

    /// What it means, in words an operator reads.
    pub fn describe(self) -> &'static str {
        match self {
            AlarmId::MeasuredHigh => "measured temperature high",
            AlarmId::MeasuredLow => "measured temperature low",
            AlarmId::EstimateHigh => "estimated temperature high",
            AlarmId::EstimateLow => "estimated temperature low",
            AlarmId::MeasuredHighHigh => "measured temperature high-high",
            AlarmId::EstimateHighHigh => "estimated temperature high-high",
            AlarmId::FilterInconsistent => "filter inconsistent with the measurements",
            AlarmId::FilterFailSafe => "fail-safe: the filter is not trusted",
            AlarmId::Extinguished => {
                "reactor extinguished: the estimate is past the point of no return, no U in \
                 range re-ignites it"
            }
            AlarmId::StateUnknown => {
                "state at start unknown: the trips and the mode saved before the restart could \
                 not be restored"
            }
            AlarmId::Actuator => "actuator: the plant's read-back disagrees with the commands",
        }
    }

    /// It trips the reactor (latching, maximum cooling).
    pub fn is_trip(self) -> bool {
        matches!(
            self,
            AlarmId::MeasuredHighHigh | AlarmId::EstimateHighHigh | AlarmId::StateUnknown
        )
    }

    /// It watches the raw measurement (through the median), not the estimate.
    pub fn is_measured(self) -> bool {
        matches!(self, AlarmId::MeasuredHigh | AlarmId::MeasuredLow | AlarmId::MeasuredHighHigh)
    }

    fn direction(self) -> Direction {
        match self {
            AlarmId::MeasuredHigh
            | AlarmId::EstimateHigh
            | AlarmId::MeasuredHighHigh
            | AlarmId::EstimateHighHigh => Direction::High,
            AlarmId::MeasuredLow | AlarmId::EstimateLow => Direction::Low,
            AlarmId::FilterInconsistent
            | AlarmId::FilterFailSafe
            | AlarmId::Extinguished
            | AlarmId::StateUnknown
            | AlarmId::Actuator => Direction::Condition,
        }
    }

    fn index(self) -> usize {
        self as usize
    }

    /// The alarm of `name` (its config key, `ALARM=`).
    pub fn from_name(name: &str) -> Option<AlarmId> {
        AlarmId::ALL.into_iter().find(|id| id.name() == name)
    }
}

/// An alarm's state (ISA-18.2, states A–E; see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AlarmState {
    /// A: not active, nothing to acknowledge.
    #[default]
    Normal,
    /// B: active, not yet acknowledged.
    Unacknowledged,
    /// C: active, acknowledged.
    Acknowledged,
    /// D: no longer active, not yet acknowledged.
    ReturnedUnacknowledged,
    /// E: a trip whose cause has cleared, held until acknowledged.
    Latched,
}

impl AlarmState {
    /// Its short name: `ALARM_STATE=` in the journal, `status`.
    pub fn as_str(self) -> &'static str {
        match self {
            AlarmState::Normal => "NORM",
            AlarmState::Unacknowledged => "UNACK",
            AlarmState::Acknowledged => "ACKED",
            AlarmState::ReturnedUnacknowledged => "RTNUN",
            AlarmState::Latched => "LATCHED",
        }
    }

    /// The state of its short name.
    pub fn from_name(name: &str) -> Option<AlarmState> {
        use AlarmState::*;
        [Normal, Unacknowledged, Acknowledged, ReturnedUnacknowledged, Latched]
            .into_iter()
            .find(|s| s.as_str() == name)
    }

    /// Its condition holds (the alarm is active).
    pub fn is_active(self) -> bool {
        matches!(self, AlarmState::Unacknowledged | AlarmState::Acknowledged)
    }

    /// An acknowledgement would change it.
    pub fn awaits_ack(self) -> bool {
        matches!(
            self,
            AlarmState::Unacknowledged | AlarmState::ReturnedUnacknowledged | AlarmState::Latched
        )
    }

    /// The state after the (debounced) condition became `active`.
    fn on_condition(self, active: bool, latching: bool) -> AlarmState {
        use AlarmState::*;
        match (self, active) {
            (Normal | ReturnedUnacknowledged | Latched, true) => Unacknowledged,
            (Unacknowledged, false) if latching => Latched,
            (Unacknowledged, false) => ReturnedUnacknowledged,
            (Acknowledged, false) if latching => Latched,
            (Acknowledged, false) => Normal,
            (s, _) => s,
        }
    }

    /// The state after an acknowledgement.
    fn on_ack(self) -> AlarmState {
        match self {
            AlarmState::Unacknowledged => AlarmState::Acknowledged,
            AlarmState::ReturnedUnacknowledged | AlarmState::Latched => AlarmState::Normal,
            s => s,
        }
    }
}

/// An alarm's priority (ISA-18.2: a few levels, set by how soon and how much it matters); the
/// journal's level follows it (`critical`: error; `high`, `medium`: warning; `low`: info).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Priority {
    /// For awareness.
    Low,
    /// Act within minutes.
    Medium,
    /// Act now.
    High,
    /// The trips: the controller has acted already.
    Critical,
}

impl Priority {
    /// Its name (config, `ALARM_PRIORITY=`).
    pub fn as_str(self) -> &'static str {
        match self {
            Priority::Low => "low",
            Priority::Medium => "medium",
            Priority::High => "high",
            Priority::Critical => "critical",
        }
    }
}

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

    fn condition(&self, id: AlarmId) -> Option<&ConditionSpec> {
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
    /// A SIGHUP may change it ([`Alarms::reconfigure`]); else only a restart can.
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

/// A condition held for a delay: the debounced `active`, and since when (plant time) the
/// opposite has held without a break.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Debounce {
    active: bool,
    pending_since: Option<f64>,
}

impl Debounce {
    /// The condition at `t_s`: Some(true) raise, Some(false) clear, None neither (inside the
    /// deadband, or no value: both delays start over). True when `active` changed.
    fn update(&mut self, t_s: f64, want: Option<bool>, on_delay_s: f64, off_delay_s: f64) -> bool {
        match want {
            Some(w) if w != self.active => {
                let since = *self.pending_since.get_or_insert(t_s);
                let delay = if w { on_delay_s } else { off_delay_s };
                if t_s - since >= delay {
                    self.active = w;
                    self.pending_since = None;
                    return true;
                }
                false
            }
            _ => {
                self.pending_since = None;
                false
            }
        }
    }
}

/// What the snapshot carries of one alarm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlarmEntry {
    /// Which.
    pub id: AlarmId,
    /// Configured (and `alarms.enabled`).
    pub enabled: bool,
    /// Its state.
    pub state: AlarmState,
    /// Its priority.
    pub priority: Priority,
    /// Its limit, K (NaN for the filter's alarms).
    pub limit_k: f64,
    /// The value that made its last change, K (NaN before one, and for the filter's alarms).
    pub value_k: f64,
    /// Plant time of its last change, s (NaN before one).
    pub changed_at_s: f64,
}

/// The alarms as the loop reports them (`Copy`, for the snapshot).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlarmView {
    entries: [AlarmEntry; AlarmId::COUNT],
    tripped: bool,
    changes: u64,
    measured_median_k: f64,
}

impl Default for AlarmView {
    fn default() -> Self {
        Alarms::new(&AlarmsSpec::default()).view()
    }
}

impl AlarmView {
    /// The reactor is tripped: maximum cooling, until both high-high alarms are `NORM`.
    pub fn tripped(&self) -> bool {
        self.tripped
    }

    /// State changes so far (a new one: a snapshot to log).
    pub fn changes(&self) -> u64 {
        self.changes
    }

    /// The median of the last `alarms.measured_median_samples` measurements, K: what the
    /// measured alarms see (NaN until its window is full, and with the alarms off).
    pub fn measured_median_k(&self) -> f64 {
        self.measured_median_k
    }

    /// Alarm `id`.
    pub fn get(&self, id: AlarmId) -> &AlarmEntry {
        &self.entries[id.index()]
    }

    /// The configured alarms, in the order of [`AlarmId::ALL`].
    pub fn entries(&self) -> impl Iterator<Item = &AlarmEntry> + '_ {
        AlarmId::ALL.into_iter().map(|id| self.get(id)).filter(|e| e.enabled)
    }

    /// (name, state, priority) of each configured alarm, for `status` and logs.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, AlarmState, Priority)> + '_ {
        self.entries().map(|e| (e.id.name(), e.state, e.priority))
    }

    /// Configured alarms not in `NORM`.
    pub fn standing(&self) -> usize {
        self.entries().filter(|e| e.state != AlarmState::Normal).count()
    }

    /// Every alarm's state, in the order of [`AlarmId::ALL`] (what a restart restores).
    pub fn states(&self) -> [AlarmState; AlarmId::COUNT] {
        AlarmId::ALL.map(|id| self.get(id).state)
    }
}

/// What the filter's alarms are judged from, at a sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FilterHealth {
    /// Covariance inflations, refused filter steps and gate restarts so far (monotonic).
    pub events: u64,
    /// The loop is fail-safe because of the filter.
    pub fail_safe: bool,
}

/// The median of the last N measurements, in a fixed ring.
#[derive(Debug, Clone)]
struct MedianWindow {
    ring: [f64; MAX_MEDIAN_SAMPLES],
    n: usize,
    len: usize,
    head: usize,
}

impl MedianWindow {
    fn new(n: usize) -> Self {
        let n = n.clamp(1, MAX_MEDIAN_SAMPLES);
        MedianWindow { ring: [0.0; MAX_MEDIAN_SAMPLES], n, len: 0, head: 0 }
    }

    fn clear(&mut self) {
        (self.len, self.head) = (0, 0);
    }

    /// Take `x`; the median once the window is full.
    fn push(&mut self, x: f64) -> Option<f64> {
        self.ring[self.head] = x;
        self.head = (self.head + 1) % self.n;
        self.len = (self.len + 1).min(self.n);
        if self.len < self.n {
            return None;
        }
        let mut w = [0.0; MAX_MEDIAN_SAMPLES];
        let w = &mut w[..self.n];
        w.copy_from_slice(&self.ring[..self.n]);
        let mid = self.n / 2;
        let (_, m, _) = w.select_nth_unstable_by(mid, f64::total_cmp);
        Some(*m)
    }
}

/// One alarm's settings and state.
#[derive(Debug, Clone, Copy)]
struct Alarm {
    entry: AlarmEntry,
    deadband_k: f64,
    on_delay_s: f64,
    off_delay_s: f64,
    debounce: Debounce,
}

impl Alarm {
    fn new(id: AlarmId, spec: &AlarmsSpec) -> Self {
        let (enabled, priority, limit_k, deadband_k, on_delay_s, off_delay_s) =
            match (spec.limit(id), spec.condition(id)) {
                (Some(l), _) => {
                    let p = if id.is_trip() { Priority::Critical } else { l.priority };
                    (l.enabled, p, l.limit_k, l.deadband_k, l.on_delay_s, l.off_delay_s)
                }
                (None, Some(c)) => (c.enabled, c.priority, f64::NAN, 0.0, 0.0, c.hold_s),
                (None, None) if id == AlarmId::Actuator => {
                    let a = &spec.actuator;
                    (a.enabled, a.priority, f64::NAN, 0.0, 0.0, a.hold_s)
                }
                (None, None) if id == AlarmId::Extinguished => {
                    let e = &spec.extinguished;
                    (e.enabled, e.priority, f64::NAN, 0.0, e.on_delay_s, e.off_delay_s)
                }
                // state_unknown: not configured on its own (there whenever the alarms are),
                // critical as a trip is; its condition clears at once (`handle_reactor`).
                (None, None) => (true, Priority::Critical, f64::NAN, 0.0, 0.0, 0.0),
            };
        Alarm {
            entry: AlarmEntry {
                id,
                enabled: enabled && spec.enabled,
                state: AlarmState::Normal,
                priority,
                limit_k,
                value_k: f64::NAN,
                changed_at_s: f64::NAN,
            },
            deadband_k,
            on_delay_s,
            off_delay_s,
            debounce: Debounce::default(),
        }
    }

    /// The raise/clear condition of a limit alarm at `value`.
    fn limit_condition(&self, value: f64) -> Option<bool> {
        let (l, d) = (self.entry.limit_k, self.deadband_k);
        match self.entry.id.direction() {
            Direction::High if value > l => Some(true),
            Direction::High if value < l - d => Some(false),
            Direction::Low if value < l => Some(true),
            Direction::Low if value > l + d => Some(false),
            _ => None,
        }
    }

    /// The condition `want` at `t_s` with `value`; true when the state changed.
    fn step(&mut self, t_s: f64, want: Option<bool>, value: f64) -> bool {
        if !self.entry.enabled
            || !self.debounce.update(t_s, want, self.on_delay_s, self.off_delay_s)
        {
            return false;
        }
        let next = self.entry.state.on_condition(self.debounce.active, self.entry.id.is_trip());
        self.set(next, t_s, value)
    }

    fn set(&mut self, next: AlarmState, t_s: f64, value: f64) -> bool {
        if next == self.entry.state {
            return false;
        }
        self.entry.state = next;
        self.entry.changed_at_s = t_s;
        self.entry.value_k = value;
        true
    }
}

/// The controller's alarms: their settings, states and the median of the measurements.
#[derive(Debug, Clone)]
pub struct Alarms {
    alarms: [Alarm; AlarmId::COUNT],
    median: MedianWindow,
    /// Plant time of the last evaluation (a new session starts plant time over).
    last_t_s: f64,
    /// [`FilterHealth::events`] at the last evaluation.
    filter_events: u64,
    /// The latest median of the measurements, K (NaN until the window is full).
    median_k: f64,
    changes: u64,
    /// `alarms.actuator.tolerance_s` (kept with the alarms off too: the read-back's
    /// discrepancy time is capped at it, `core::actuator`).
    actuator_tolerance_s: f64,
}

impl Alarms {
    /// The alarms `spec` describes (validated), all `NORM`.
    pub fn new(spec: &AlarmsSpec) -> Self {
        let alarms = AlarmId::ALL.map(|id| Alarm::new(id, spec));
        // Indexed by AlarmId::index, not in the order of ALL.
        let mut by_index = alarms;
        for a in alarms {
            by_index[a.entry.id.index()] = a;
        }
        Alarms {
            alarms: by_index,
            median: MedianWindow::new(spec.measured_median_samples as usize),
            last_t_s: f64::NEG_INFINITY,
            filter_events: 0,
            median_k: f64::NAN,
            changes: 0,
            actuator_tolerance_s: spec.actuator.tolerance_s,
        }
    }

    /// Take the limits, deadbands, delays and priorities of `spec` (a SIGHUP's, validated)
    /// from the next sample on. Every state stays, a latched trip included, and so do the
    /// delays under way: each sample's condition is read against the limits in force, so a
    /// value already past a lowered limit has been past it at least as long as its pending
    /// delay says. Which alarms exist and the median's length stay as started
    /// ([`AlarmsSpec::differences`]). No allocation.
    pub fn reconfigure(&mut self, spec: &AlarmsSpec) {
        for a in &mut self.alarms {
            let new = Alarm::new(a.entry.id, spec);
            a.entry.priority = new.entry.priority;
            a.entry.limit_k = new.entry.limit_k;
            a.deadband_k = new.deadband_k;
            a.on_delay_s = new.on_delay_s;
            a.off_delay_s = new.off_delay_s;
        }
        self.actuator_tolerance_s = spec.actuator.tolerance_s;
    }

    /// Any alarm is configured.
    pub fn enabled(&self) -> bool {
        self.alarms.iter().any(|a| a.entry.enabled)
    }

    /// Plant time went back (a new session): delays and the median start over; states stay.
    fn clock(&mut self, t_s: f64) {
        if t_s < self.last_t_s {
            self.median.clear();
            self.median_k = f64::NAN;
            for a in &mut self.alarms {
                a.debounce.pending_since = None;
            }
        }
        self.last_t_s = t_s;
    }

    fn step(&mut self, id: AlarmId, t_s: f64, want: Option<bool>, value: f64) {
        if self.alarms[id.index()].step(t_s, want, value) {
            self.changes += 1;
        }
    }

    fn step_limit(&mut self, id: AlarmId, t_s: f64, value: f64) {
        let want = self.alarms[id.index()].limit_condition(value);
        self.step(id, t_s, want, value);
    }

    /// A measured temperature at plant time `t_s` (every sample that passed the codec, the
    /// plausibility check and the sequence check: the filter's gate has no say here).
    pub fn handle_measurement(&mut self, t_s: f64, temperature_k: f64) {
        if !self.enabled() {
            return;
        }
        self.clock(t_s);
        let Some(m) = self.median.push(temperature_k) else { return };
        self.median_k = m;
        for id in [AlarmId::MeasuredHighHigh, AlarmId::MeasuredHigh, AlarmId::MeasuredLow] {
            self.step_limit(id, t_s, m);
        }
    }

    /// The estimate T̂ and the filter's health after the sample at plant time `t_s`.
    pub fn handle_estimate(&mut self, t_s: f64, t_hat_k: f64, filter: FilterHealth) {
        if !self.enabled() {
            return;
        }
        self.clock(t_s);
        for id in [AlarmId::EstimateHighHigh, AlarmId::EstimateHigh, AlarmId::EstimateLow] {
            self.step_limit(id, t_s, t_hat_k);
        }
        let new_events = filter.events > self.filter_events;
        self.filter_events = filter.events;
        self.step(AlarmId::FilterInconsistent, t_s, Some(new_events), f64::NAN);
        self.step(AlarmId::FilterFailSafe, t_s, Some(filter.fail_safe), f64::NAN);
    }

    /// The read-back's discrepancy time (`core::actuator`) after the sample at plant time
    /// `t_s`: the actuator alarm's condition holds once it has reached the tolerance and
    /// stops once it is back at 0 (between, neither: the alarm stays as it is, and a hold
    /// under way starts over).
    pub fn handle_actuator(&mut self, t_s: f64, discrepancy_s: f64) {
        if !self.enabled() {
            return;
        }
        self.clock(t_s);
        let want = if discrepancy_s >= self.actuator_tolerance_s {
            Some(true)
        } else if discrepancy_s <= 0.0 {
            Some(false)
        } else {
            None
        };
        self.step(AlarmId::Actuator, t_s, want, f64::NAN);
    }

    /// `alarms.actuator.tolerance_s` in force, s.
    pub fn actuator_tolerance_s(&self) -> f64 {
        self.actuator_tolerance_s
    }

    /// The reactor as the model sees it after the sample at plant time `t_s` (after
    /// [`Self::handle_estimate`]): `extinguished`, the estimate (T̂ `t_hat_k`) is past the
    /// point of no return (`model::ignition`); and a `state_unknown` trip raised at the start
    /// latches at the first sample (its cause, a start without the saved state, is over once
    /// the controller sees the reactor; the trip holds until acknowledged).
    pub fn handle_reactor(&mut self, t_s: f64, t_hat_k: f64, extinguished: bool) {
        if !self.enabled() {
            return;
        }
        self.step(AlarmId::Extinguished, t_s, Some(extinguished), t_hat_k);
        self.step(AlarmId::StateUnknown, t_s, Some(false), f64::NAN);
    }

    /// The state saved before a restart could not be restored: `state_unknown` is raised
    /// (unacknowledged, a trip: maximum cooling until it is acknowledged once latched) at
    /// plant time `t_s`. Nothing without the alarms (false).
    pub fn raise_state_unknown(&mut self, t_s: f64) -> bool {
        if !self.enabled() {
            return false;
        }
        let a = &mut self.alarms[AlarmId::StateUnknown.index()];
        a.debounce = Debounce { active: true, pending_since: None };
        if a.set(AlarmState::Unacknowledged, t_s, f64::NAN) {
            self.changes += 1;
        }
        true
    }

    /// Take the states saved before a restart (`states[i]` for [`AlarmId::ALL`]`[i]`), as
    /// they were: an active one active (it clears through its off-delay like any other), a
    /// latched trip latched. Not counted as changes (nothing happened in this run); the
    /// values and times of the changes are this run's (NaN). Alarms not configured stay out.
    pub fn restore(&mut self, states: &[AlarmState; AlarmId::COUNT]) {
        for (id, st) in AlarmId::ALL.into_iter().zip(states) {
            let a = &mut self.alarms[id.index()];
            if !a.entry.enabled {
                continue;
            }
            a.entry.state = *st;
            a.debounce = Debounce { active: st.is_active(), pending_since: None };
        }
    }

    /// Acknowledge every alarm (ISA-18.2: `UNACK` → `ACKED`, `RTNUN` → `NORM`, a `LATCHED`
    /// trip released); `t_s` is the plant time it takes effect at. The number changed.
    pub fn acknowledge(&mut self, t_s: f64) -> usize {
        let mut n = 0;
        for a in &mut self.alarms {
            let next = a.entry.state.on_ack();
            let value = a.entry.value_k;
            if a.set(next, t_s, value) {
                n += 1;
            }
        }
        self.changes += n as u64;
        n
    }

    /// The reactor is tripped (see the module docs).
    pub fn tripped(&self) -> bool {
        self.alarms.iter().any(|a| a.entry.id.is_trip() && a.entry.state != AlarmState::Normal)
    }

    /// The latest median of the measurements, K (NaN until its window is full).
    pub fn measured_median_k(&self) -> f64 {
        self.median_k
    }

    /// Every alarm's state, in the order of [`AlarmId::ALL`] (what a restart restores).
    pub fn states(&self) -> [AlarmState; AlarmId::COUNT] {
        AlarmId::ALL.map(|id| self.alarms[id.index()].entry.state)
    }

    /// What the snapshot carries.
    pub fn view(&self) -> AlarmView {
        AlarmView {
            entries: self.alarms.map(|a| a.entry),
            tripped: self.tripped(),
            changes: self.changes,
            measured_median_k: self.median_k,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use AlarmState::*;

    fn on() -> AlarmsSpec {
        AlarmsSpec { enabled: true, measured_median_samples: 5, ..AlarmsSpec::default() }
    }

    fn state(a: &Alarms, id: AlarmId) -> AlarmState {
        a.view().get(id).state
    }

    /// T̂ at `t_k` every 0.1 s from `from_s` for `secs`, filter healthy.
    fn hold(a: &mut Alarms, from_s: f64, secs: f64, t_k: f64) -> f64 {
        let n = (secs * 10.0).round() as u64;
        for k in 0..n {
            a.handle_estimate(from_s + k as f64 * 0.1, t_k, FilterHealth::default());
        }
        from_s + n as f64 * 0.1
    }

    #[test]
    fn an_alarm_is_raised_after_its_on_delay_and_cleared_past_its_deadband_after_its_off_delay() {
        let mut a = Alarms::new(&on());
        let id = AlarmId::EstimateHigh; // 470 K, deadband 2 K, 5 s both ways
        // 4.9 s above: not yet. The delay counts from the first sample above (t = 0).
        let t = hold(&mut a, 0.0, 5.0, 471.0);
        assert_eq!(state(&a, id), Normal);
        a.handle_estimate(t, 471.0, FilterHealth::default());
        assert_eq!(state(&a, id), Unacknowledged);
        assert_eq!(a.view().get(id).value_k, 471.0);
        assert_eq!(a.view().get(id).changed_at_s, t);
        // Inside the deadband (468..470 K) it never clears, however long.
        let t = hold(&mut a, t + 0.1, 100.0, 469.0);
        assert_eq!(state(&a, id), Unacknowledged);
        // Below 468 K for 5 s: returned to normal, unacknowledged.
        let t = hold(&mut a, t, 5.0, 467.0);
        assert_eq!(state(&a, id), Unacknowledged);
        a.handle_estimate(t, 467.0, FilterHealth::default());
        assert_eq!(state(&a, id), ReturnedUnacknowledged);
        assert_eq!(a.view().changes(), 2);
    }

    /// A SIGHUP's limits take effect from the next sample; the states and the delays under way
    /// stay, a latched trip included; which alarms exist does not change.
    #[test]
    fn new_limits_apply_from_the_next_sample_and_every_state_stays() {
        let mut a = Alarms::new(&on());
        let (hi, hh) = (AlarmId::EstimateHigh, AlarmId::EstimateHighHigh);
        // 466 K for 3 s: below the 470 K limit.
        let t = hold(&mut a, 0.0, 3.0, 466.0);
        assert_eq!(state(&a, hi), Normal);
        let mut lower = on();
        lower.estimate_high.limit_k = 465.0;
        lower.estimate_high.priority = Priority::Medium;
        lower.estimate_low.enabled = false;
        a.reconfigure(&lower);
        let e = *a.view().get(hi);
        assert_eq!((e.limit_k, e.priority, e.state), (465.0, Priority::Medium, Normal));
        assert!(a.view().get(AlarmId::EstimateLow).enabled, "enabled stays as started");
        // Past the new limit: raised after its 5 s on-delay, counted from the first sample
        // after the change (the value was not past the old limit before).
        let t2 = hold(&mut a, t, 5.0, 466.0);
        assert_eq!(state(&a, hi), Normal);
        a.handle_estimate(t2, 466.0, FilterHealth::default());
        assert_eq!(state(&a, hi), Unacknowledged);
        assert_eq!(a.view().get(hi).changed_at_s, t2);
        // A tripped, acknowledged reactor: a higher trip limit does not release the latch; the
        // trip clears against the new limit and its deadband, then waits for its ack.
        let mut a = Alarms::new(&on());
        let t = hold(&mut a, 0.0, 3.5, 485.0);
        a.acknowledge(t);
        let mut higher = on();
        higher.estimate_high_high.limit_k = 490.0;
        a.reconfigure(&higher);
        assert!(a.tripped());
        assert_eq!(state(&a, hh), Acknowledged);
        // 484 K is clear of 490 − 5 K: after the 5 s off-delay the trip is latched, not gone.
        let t = hold(&mut a, t, 5.5, 484.0);
        assert_eq!(state(&a, hh), Latched);
        assert!(a.tripped());
        a.acknowledge(t);
        assert!(!a.tripped());
        // The same spec again changes nothing (a replayed reconfiguration).
        let seen = |a: &Alarms| -> Vec<_> {
            a.view().entries().map(|e| (e.state, e.priority, e.limit_k.to_bits())).collect()
        };
        let before = seen(&a);
        a.reconfigure(&higher);
        assert_eq!(seen(&a), before);
    }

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
    fn noise_about_the_limit_restarts_the_delays_and_does_not_chatter() {
        let mut a = Alarms::new(&on());
        // Alternating 471 / 469 K (above, inside the deadband) every 0.1 s for 10 min: never
        // 5 s above without a break, so never raised.
        for k in 0..6000u64 {
            let v = if k % 2 == 0 { 471.0 } else { 469.0 };
            a.handle_estimate(k as f64 * 0.1, v, FilterHealth::default());
        }
        assert_eq!(state(&a, AlarmId::EstimateHigh), Normal);
        // Raised, then 471 / 467 K alternating: each sample inside or past the limit
        // restarts the off-delay, so it stays raised: one raise, no clear.
        let t = hold(&mut a, 600.0, 6.0, 471.0);
        for k in 0..600u64 {
            let v = if k % 2 == 0 { 471.0 } else { 467.0 };
            a.handle_estimate(t + k as f64 * 0.1, v, FilterHealth::default());
        }
        assert_eq!(state(&a, AlarmId::EstimateHigh), Unacknowledged);
        assert_eq!(a.view().changes(), 1);
    }

    #[test]
    fn acknowledgement_follows_isa_18_2() {
        let mut a = Alarms::new(&on());
        let id = AlarmId::EstimateHigh;
        // Active, acknowledged, then back to normal: NORM without a second ack.
        let t = hold(&mut a, 0.0, 6.0, 475.0);
        assert_eq!(state(&a, id), Unacknowledged);
        assert_eq!(a.acknowledge(t), 1);
        assert_eq!(state(&a, id), Acknowledged);
        assert_eq!(a.acknowledge(t), 0, "nothing left to acknowledge");
        let t = hold(&mut a, t, 6.0, 460.0);
        assert_eq!(state(&a, id), Normal);
        // Active and back unacknowledged: RTNUN, and the ack makes it NORM.
        let t = hold(&mut a, t, 6.0, 475.0);
        let t = hold(&mut a, t, 6.0, 460.0);
        assert_eq!(state(&a, id), ReturnedUnacknowledged);
        // RTNUN that comes back before the ack is active and unacknowledged again.
        let t = hold(&mut a, t, 6.0, 475.0);
        assert_eq!(state(&a, id), Unacknowledged);
        let t = hold(&mut a, t, 6.0, 460.0);
        a.acknowledge(t);
        assert_eq!(state(&a, id), Normal);
        assert!(!a.tripped(), "a high alarm does not trip");
    }

    #[test]
    fn a_trip_latches_until_acknowledged_once_clear() {
        let mut a = Alarms::new(&on());
        let id = AlarmId::EstimateHighHigh; // 480 K, deadband 5 K, 3 s on, 5 s off
        let t = hold(&mut a, 0.0, 3.5, 485.0);
        assert_eq!(state(&a, id), Unacknowledged);
        assert!(a.tripped());
        // An acknowledgement while still hot acknowledges, and the trip holds.
        a.acknowledge(t);
        assert_eq!(state(&a, id), Acknowledged);
        assert!(a.tripped());
        // Below the limit but inside the deadband (475..480 K): still active.
        let t = hold(&mut a, t, 60.0, 477.0);
        assert_eq!(state(&a, id), Acknowledged);
        // Clear (below 475 K for 5 s): latched, not released by the earlier ack.
        let t = hold(&mut a, t, 5.5, 470.0);
        assert_eq!(state(&a, id), Latched);
        assert!(a.tripped());
        let t = hold(&mut a, t, 600.0, 460.0);
        assert!(a.tripped(), "a latched trip does not release by itself");
        // The ack given now, with the cause gone, releases it.
        a.acknowledge(t);
        assert_eq!(state(&a, id), Normal);
        assert!(!a.tripped());
        // A trip that comes back while latched is active again.
        let t = hold(&mut a, t, 3.5, 485.0);
        let t = hold(&mut a, t, 5.5, 460.0);
        assert_eq!(state(&a, id), Latched);
        let _ = hold(&mut a, t, 3.5, 485.0);
        assert_eq!(state(&a, id), Unacknowledged);
    }

    /// `extinguished` follows the model's verdict on the estimate with its delays; critical,
    /// but no trip (there is nothing left to cool).
    #[test]
    fn extinguished_follows_the_point_of_no_return_with_its_delays_and_does_not_trip() {
        let mut a = Alarms::new(&on());
        let id = AlarmId::Extinguished; // 20 s on, 5 s off
        for k in 0..200u64 {
            a.handle_reactor(k as f64 * 0.1, 405.0, true);
        }
        assert_eq!(state(&a, id), Normal, "19.9 s: not yet");
        a.handle_reactor(20.0, 405.0, true);
        assert_eq!(state(&a, id), Unacknowledged);
        assert_eq!(a.view().get(id).priority, Priority::Critical);
        assert_eq!(a.view().get(id).value_k, 405.0);
        assert!(!a.tripped());
        // A plant started over: no longer past it; cleared after 5 s.
        for k in 0..=50u64 {
            a.handle_reactor(20.1 + k as f64 * 0.1, 440.0, false);
        }
        assert_eq!(state(&a, id), ReturnedUnacknowledged);
        // Off: not evaluated.
        let mut spec = on();
        spec.extinguished.enabled = false;
        let mut b = Alarms::new(&spec);
        for k in 0..300u64 {
            b.handle_reactor(k as f64 * 0.1, 405.0, true);
        }
        assert_eq!(b.view().standing(), 0);
    }

    /// A start without the saved state: `state_unknown` trips at once; at the first sample
    /// its cause is over and it latches; an acknowledgement then releases it. One given
    /// before the first sample acknowledges it and the latch still waits for another.
    #[test]
    fn a_start_without_the_saved_state_trips_until_acknowledged_once_latched() {
        let id = AlarmId::StateUnknown;
        let mut a = Alarms::new(&on());
        assert!(a.raise_state_unknown(0.0));
        assert!(a.tripped());
        assert_eq!((state(&a, id), a.view().changes()), (Unacknowledged, 1));
        a.acknowledge(0.0);
        assert_eq!(state(&a, id), Acknowledged);
        a.handle_estimate(0.0, 460.0, FilterHealth::default());
        a.handle_reactor(0.0, 460.0, false);
        assert_eq!(state(&a, id), Latched);
        assert!(a.tripped());
        a.acknowledge(0.1);
        assert!(!a.tripped());
        // Without the alarms there is no such trip to start in.
        let mut off = Alarms::new(&AlarmsSpec::default());
        assert!(!off.raise_state_unknown(0.0));
        assert!(!off.tripped());
    }

    /// Saved states come back as they were: an active trip clears through its off-delay to
    /// `LATCHED` and waits for its acknowledgement; a latched one is released by one; an
    /// alarm not configured now stays out. Not counted as changes of this run.
    #[test]
    fn restored_states_go_on_as_they_were() {
        let mut saved = [Normal; AlarmId::COUNT];
        let at = |id| AlarmId::ALL.iter().position(|a| *a == id).unwrap();
        saved[at(AlarmId::EstimateHighHigh)] = Acknowledged;
        saved[at(AlarmId::MeasuredHighHigh)] = Latched;
        saved[at(AlarmId::EstimateHigh)] = ReturnedUnacknowledged;
        saved[at(AlarmId::MeasuredLow)] = Unacknowledged;
        let mut spec = on();
        spec.measured_low.enabled = false;
        let mut a = Alarms::new(&spec);
        a.restore(&saved);
        assert!(a.tripped());
        assert_eq!(a.view().changes(), 0);
        assert_eq!(state(&a, AlarmId::MeasuredLow), Normal, "not configured");
        let mut want = saved;
        want[at(AlarmId::MeasuredLow)] = Normal;
        assert_eq!(a.states(), want);
        assert_eq!(a.view().states(), want);
        // T̂ clear of the trip: after its 5 s off-delay the acknowledged trip is latched.
        let t = hold(&mut a, 0.0, 5.5, 460.0);
        assert_eq!(state(&a, AlarmId::EstimateHighHigh), Latched);
        assert!(a.tripped());
        a.acknowledge(t);
        assert!(!a.tripped());
        assert_eq!(a.view().standing(), 0);
    }

    #[test]
    fn the_measured_alarms_see_a_median_that_ignores_single_wild_samples() {
        let mut a = Alarms::new(&on()); // median of 5; measured_high_high at 500 K, 1 s
        let mut t = 0.0;
        // Every other sample 900 K (two in five at most): the median stays at 460 K.
        for k in 0..200u64 {
            a.handle_measurement(t, if k % 5 < 2 { 900.0 } else { 460.0 });
            t += 0.1;
        }
        assert!(!a.tripped());
        assert_eq!(a.measured_median_k(), 460.0);
        // Three in five above: the median is above, and after 1 s it trips.
        for k in 0..20u64 {
            a.handle_measurement(t, if k % 5 < 3 { 510.0 } else { 460.0 });
            t += 0.1;
        }
        assert!(a.tripped());
        assert_eq!(state(&a, AlarmId::MeasuredHighHigh), Unacknowledged);
        // The median window must fill before the measured alarms see anything.
        let mut b = Alarms::new(&on());
        for k in 0..4 {
            b.handle_measurement(k as f64, 900.0);
            assert!(b.measured_median_k().is_nan());
        }
    }

    #[test]
    fn the_filter_alarms_follow_its_events_and_its_fail_safe() {
        let mut a = Alarms::new(&on());
        let f = |events, fail_safe| FilterHealth { events, fail_safe };
        a.handle_estimate(0.0, 460.0, f(0, false));
        assert_eq!(a.view().standing(), 0);
        // An inflation: raised at once, cleared 60 s after the last one.
        a.handle_estimate(0.1, 460.0, f(1, true));
        assert_eq!(state(&a, AlarmId::FilterInconsistent), Unacknowledged);
        assert_eq!(state(&a, AlarmId::FilterFailSafe), Unacknowledged);
        a.handle_estimate(0.2, 460.0, f(1, false));
        assert_eq!(state(&a, AlarmId::FilterFailSafe), ReturnedUnacknowledged);
        // Another at 30 s: the hold starts over from the first sample after it (30.1 s).
        // (At 90.1 s exactly the hold's end is a matter of rounding: not asserted.)
        for k in 3..=902u64 {
            let t = k as f64 * 0.1;
            a.handle_estimate(t, 460.0, f(if k >= 300 { 2 } else { 1 }, false));
            let want = if k <= 900 { Unacknowledged } else { ReturnedUnacknowledged };
            if k != 901 {
                assert_eq!(state(&a, AlarmId::FilterInconsistent), want, "at {t} s");
            }
        }
    }

    #[test]
    fn a_new_session_restarts_the_delays_and_the_median() {
        let mut a = Alarms::new(&on());
        let t = hold(&mut a, 100.0, 4.0, 475.0);
        assert_eq!(state(&a, AlarmId::EstimateHigh), Normal);
        // Plant time starts over at 0: the 4 s above before it do not count.
        let _ = hold(&mut a, 0.0, 4.0, 475.0);
        assert_eq!(state(&a, AlarmId::EstimateHigh), Normal);
        assert!(t > 0.0);
        for k in 0..5 {
            a.handle_measurement(200.0 + k as f64, 460.0);
        }
        assert_eq!(a.measured_median_k(), 460.0);
        a.handle_measurement(0.0, 460.0);
        assert!(a.measured_median_k().is_nan(), "the window starts over");
    }

    #[test]
    fn disabled_alarms_do_nothing_and_are_not_listed() {
        let mut a = Alarms::new(&AlarmsSpec::default());
        let _ = hold(&mut a, 0.0, 60.0, 600.0);
        assert!(!a.tripped());
        assert_eq!(a.view().iter().count(), 0);
        let mut spec = on();
        spec.measured_high.enabled = false;
        let v = Alarms::new(&spec).view();
        let names: Vec<_> = v.iter().map(|(n, _, _)| n).collect();
        assert_eq!(
            names,
            [
                "estimate_high_high",
                "measured_high_high",
                "state_unknown",
                "extinguished",
                "estimate_high",
                "estimate_low",
                "measured_low",
                "filter_fail_safe",
                "filter_inconsistent",
                "actuator"
            ]
        );
        assert_eq!(v.get(AlarmId::EstimateHighHigh).priority, Priority::Critical);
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
