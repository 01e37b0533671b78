//! What an alarm is and how it is seen: its id, state and priority, and the loop's view of
//! them all (`Copy`, for the snapshot).

use serde::{Deserialize, Serialize};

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
pub(super) enum Direction {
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

    pub(super) fn direction(self) -> Direction {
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

    pub(super) fn index(self) -> usize {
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

    /// The state after the (debounced) condition became `active`.
    pub(super) fn on_condition(self, active: bool, latching: bool) -> AlarmState {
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
    pub(super) fn on_ack(self) -> AlarmState {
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
    pub(super) entries: [AlarmEntry; AlarmId::COUNT],
    pub(super) tripped: bool,
    pub(super) changes: u64,
    pub(super) measured_median_k: f64,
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
