//! The controller's pure core: datagrams and ticks in, commands and records out. No socket,
//! no clock, no log, no allocation: time comes in as arguments (monotonic ns for health,
//! plant seconds from the samples for the filter), so it is tested in simulated time.

use std::net::SocketAddr;

use nalgebra::{Vector1, Vector2};

use crate::core::actuator::{Discrepancy, ReadbackCheck, ReadbackCounts, Verdict};
use crate::core::alarms::{AlarmView, Alarms, AlarmsSpec, FilterHealth};
use crate::core::bank::{Bank, BankCounts, Gate, Input};
use crate::core::control::{Actuator, BangBang, ControlMode};
use crate::core::estimator::{Estimate, Estimator};
use crate::core::model::Model;
use crate::core::model::cstr::Cstr;
use crate::core::model::ignition::Separatrix;
use crate::core::operator::{
    Action, Authority, OperatorCommand, OperatorView, SetpointState, SteadyPoint,
};
use crate::core::persisted::Persisted;
use crate::core::protocol::{
    self, Command, Key, MAX_DATAGRAM, Mode, Negotiation, PlantState, Plausibility, ReadBack,
    Reject, RejectCounts, Sample, VersionSetting,
};
use crate::core::session::SessionWindow;
use crate::core::time::{MonoNs, UnixNs};

/// A reason for the controller to be in fail-safe mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailSafeReason {
    /// No valid sample yet, or none for `sample_timeout`.
    NoSamples,
    /// Too many consecutive deadline misses.
    DeadlineMisses,
    /// The filter failed and is recovering.
    Filter,
}

impl FailSafeReason {
    /// Every reason, in the order they are described.
    pub const ALL: [FailSafeReason; 3] =
        [FailSafeReason::NoSamples, FailSafeReason::DeadlineMisses, FailSafeReason::Filter];

    /// Its name in logs and stats.
    pub fn as_str(self) -> &'static str {
        match self {
            FailSafeReason::NoSamples => "no_samples",
            FailSafeReason::DeadlineMisses => "deadline_misses",
            FailSafeReason::Filter => "filter_failure",
        }
    }

    /// Its bit in [`FailSafeReasons::bits`].
    const fn bit(self) -> u8 {
        match self {
            FailSafeReason::NoSamples => 1,
            FailSafeReason::DeadlineMisses => 2,
            FailSafeReason::Filter => 4,
        }
    }
}

/// Why the controller is in fail-safe mode: a set of [`FailSafeReason`]s (empty: normal).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FailSafeReasons(u8);

impl From<FailSafeReason> for FailSafeReasons {
    fn from(r: FailSafeReason) -> Self {
        FailSafeReasons(r.bit())
    }
}

impl FailSafeReasons {
    /// No reason: normal operation.
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// `r` holds.
    pub fn contains(self, r: FailSafeReason) -> bool {
        self.0 & r.bit() != 0
    }

    /// `r` holds if `on`.
    pub fn set(&mut self, r: FailSafeReason, on: bool) {
        if on {
            self.0 |= r.bit();
        } else {
            self.0 &= !r.bit();
        }
    }

    /// The reasons that hold, in the order of [`FailSafeReason::ALL`].
    pub fn iter(self) -> impl Iterator<Item = FailSafeReason> {
        FailSafeReason::ALL.into_iter().filter(move |r| self.contains(*r))
    }

    /// As one byte (telemetry and stats keep the set so: no heap, `Copy`); see
    /// [`Self::from_bits`].
    pub fn bits(self) -> u8 {
        self.0
    }

    /// The set of [`Self::bits`]; bits of no reason are dropped.
    pub fn from_bits(bits: u8) -> Self {
        FailSafeReasons(bits & FailSafeReason::ALL.iter().fold(0, |m, r| m | r.bit()))
    }

    /// Names of the reasons, for logs ("no_samples+filter_failure"; "none" when empty).
    pub fn describe(self) -> String {
        let v: Vec<&str> = self.iter().map(FailSafeReason::as_str).collect();
        if v.is_empty() { "none".into() } else { v.join("+") }
    }
}

/// Settings of the core, validated (see `controller::ControllerConfig`).
#[derive(Debug, Clone)]
pub struct CoreSettings {
    /// Where β comes from: `Filtered`, `Unfiltered` or `OpenLoop` (never `Deterministic`).
    pub mode: ControlMode,
    /// The only source accepted.
    pub plant: SocketAddr,
    /// HMAC key; None: unauthenticated.
    pub key: Option<Key>,
    /// Plausible temperatures.
    pub plausibility: Plausibility,
    /// No valid sample for this long (monotonic ns): fail-safe.
    pub sample_timeout_ns: u64,
    /// This many consecutive deadline misses: fail-safe.
    pub max_consecutive_misses: u64,
    /// Valid samples after a filter failure before leaving fail-safe.
    pub filter_recovery_samples: u32,
    /// Filter failures within `filter_failure_window_s` of plant time that make the loop go
    /// fail-safe; fewer are met by a restart from the last good estimate alone.
    pub filter_max_failures: u32,
    /// The window of `filter_max_failures`, plant seconds.
    pub filter_failure_window_s: f64,
    /// U commanded in fail-safe mode, cal/(cm² s K).
    pub fail_safe_u_cal_cm2_s_k: f64,
    /// U held in open-loop mode, cal/(cm² s K).
    pub open_loop_u_cal_cm2_s_k: f64,
    /// The configured bounds of U, cal/(cm² s K): a normal command is clamped to them (u is
    /// dimensionless inside; U = u·U^d may round one ulp past a bound, and a plant checking
    /// its limits would refuse it).
    pub u_bounds_cal_cm2_s_k: (f64, f64),
    /// The innovation gate; None: off.
    pub gate: Option<InnovationGate>,
    /// The plant's command timeout (monotonic ns; 0: not known). When two commands are further
    /// apart than this (the controller stalled), the plant has applied its own fail-safe U for
    /// a while, which the filter cannot know: it restarts from its estimate with P(0) at the
    /// next sample, so that the measurements, not the wrong input, steer it back.
    pub plant_command_timeout_ns: u64,
    /// `protocol.version`: which version it speaks and accepts.
    pub version: VersionSetting,
    /// Sent in every version-2 command: the plant goes to its fail-safe U if no further
    /// command comes within this (monotonic ns; 0: its own timeout alone).
    pub plant_fail_safe_after_ns: u64,
    /// The alarms and the trip (`core::alarms`; off: none).
    pub alarms: AlarmsSpec,
    /// The point of no return of the least cooling (`model::ignition`): the `extinguished`
    /// alarm's test (None: no saddle at the lower bound of U, no such point).
    pub separatrix: Option<Separatrix>,
    /// The law's caution while the estimate is in doubt (`control.caution`; None: off).
    pub caution: Option<crate::core::caution::CautionSettings>,
}

/// Outlier rejection by the normalised innovation squared, NIS = r² / (H P Hᵀ + R), against a
/// χ² threshold (one degree of freedom), as robot_localization gates its measurements. A
/// sample that fails is counted (`innovation`) and never reaches the filter's update, but
/// it does enter the consistency window (a filter that has left the truth refuses the truth:
/// the monitor sees the refusals and inflates P, which widens the gate). After
/// `max_consecutive` failures in a row the estimate, not the samples, is taken to be wrong
/// at once: the filter restarts with its P(0) and the loop goes fail-safe while it
/// recovers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InnovationGate {
    /// R: the variance of the measurement noise, dimensionless ((σ/T0)²).
    pub r: f64,
    /// The χ² threshold.
    pub threshold: f64,
    /// Consecutive rejections before the filter is restarted.
    pub max_consecutive: u32,
}

/// Counters of the core (monotonic over the process lifetime, but the law's figures, which
/// are the current plant session's).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CoreCounters {
    /// Samples accepted and fed to the filter.
    pub samples_ok: u64,
    /// Entries into each fail-safe reason, in [`FailSafeReason::ALL`]'s order: the reason
    /// rising at a tick's health update (the start's `no_samples` counts as one).
    pub fail_safe_entries: [u64; FailSafeReason::ALL.len()],
    /// Datagrams rejected, by reason.
    pub rejected: RejectCounts,
    /// Filter failures (each followed by a re-initialisation from the last good estimate).
    pub filter_failures: u64,
    /// Times `filter_max_failures` within the window sent the loop fail-safe.
    pub filter_fail_safes: u64,
    /// Covariance inflations by the consistency monitor.
    pub consistency_inflations: u64,
    /// Polls (ticks) that found more than one new sample: a catch-up after a stall.
    pub catch_up_ticks: u64,
    /// The most samples one poll found.
    pub max_samples_per_tick: u64,
    /// New plant sessions detected (sequence numbers started over).
    pub sessions: u64,
    /// Changes between normal and fail-safe mode.
    pub mode_changes: u64,
    /// Filter restarts after `max_consecutive` innovation-gate rejections.
    pub gate_restarts: u64,
    /// Gaps between commands longer than the plant's command timeout (each restarted the
    /// filter's covariance at the next sample: `plant_command_timeout_ns`).
    pub command_gaps: u64,
    /// Samples whose send stamp (`sent_unix_ns`) disagreed with the controller's own
    /// observation of when it came (not a Unix clock, or a wrong one): their stamp was not used
    /// for the input timing (protocol v1; docs/PROTOCOL.md, "What sent_unix_ns is used for").
    pub implausible_stamps: u64,
    /// The version the plant was found to speak (None: not yet; `Negotiation::settled`:
    /// the version of its samples once it has held for a few of them).
    pub peer_version: Option<u8>,
    /// Commands produced before the plant's version was known (before its first accepted
    /// sample, and after a new session's): on `auto` these go out in version 2, and a
    /// version-1 plant refuses them (as `version`); no later one.
    pub commands_before_peer: u64,
    /// Samples that carried the plant's read-back (version 2).
    pub readback_samples: u64,
    /// What the plant last said it does with U (version 2; None: never said).
    pub plant_state: Option<PlantState>,
    /// Changes of `plant_state` (the first report included).
    pub plant_mode_changes: u64,
    /// Read-backs in which the plant, following commands, applied a U other than the one of
    /// the command it names (an actuator fault an operator must see).
    pub actuator_mismatches: u64,
    /// The read-back check: refusals by reason, disagreements by kind, the discrepancy time
    /// (`core::actuator`).
    pub readback: ReadbackCounts,
    /// The bank of two filters (`core::bank`): which hypothesis of U the estimate integrates.
    pub bank: BankCounts,
    /// Commands produced.
    pub commands: u64,
    /// Commands whose U differs from the previous command's: changes of U at the actuator
    /// (fail-safe ones included).
    pub u_changes: u64,
    /// What the actuator limits did (`control.min_dwell_s`, `control.rate_limit_…`).
    pub actuator: crate::core::control::ActuatorCounts,
    /// What the law's caution did (`control.caution`; zero without it).
    pub caution: crate::core::caution::CautionCounts,
    /// Plant time between consecutive accepted samples of the current session, summed, s:
    /// the time the figures below are over.
    pub law_time_s: f64,
    /// ∫ U dt over `law_time_s`, with the U the plant was sent, cal/(cm² s K)·s.
    pub u_integral: f64,
    /// The part of `law_time_s` that followed a sample at which the law was singular
    /// (|β| ≤ ε: U = U^d), s.
    pub singular_time_s: f64,
    /// Changes of U over the figures' span: `u_changes` since the current plant session
    /// started (the first session: since the start).
    pub law_u_changes: u64,
}

/// Per-run figures of the law, from [`CoreCounters`].
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct LawFigures {
    /// Changes of U per minute of plant time.
    pub u_changes_per_minute: f64,
    /// Time-averaged U, cal/(cm² s K).
    pub mean_u_cal_cm2_s_k: f64,
    /// Fraction of plant time in the singular interval.
    pub singular_time_fraction: f64,
}

impl CoreCounters {
    /// A count that moves when something about the plant's side of the wire is to be logged
    /// at once: the first implausible send stamp, the version the plant speaks, a change of
    /// the plant's mode, the first actuator mismatch, a refused read-back, the bank's two
    /// filters starting and the other taking over (the tokio side limits the rate of the
    /// lines a peer can drive).
    pub fn wire_events(&self) -> u64 {
        self.implausible_stamps.min(1)
            + u64::from(self.peer_version.unwrap_or(0))
            + self.plant_mode_changes
            + self.actuator_mismatches.min(1)
            + self.readback.refused_total()
            + self.bank.episodes
            + self.bank.switches
    }

    /// The law's figures in the current plant session (NaN before two samples).
    pub fn law_figures(&self) -> LawFigures {
        let t = self.law_time_s;
        let per = |x: f64| if t > 0.0 { x / t } else { f64::NAN };
        LawFigures {
            u_changes_per_minute: per(self.law_u_changes as f64 * 60.0),
            mean_u_cal_cm2_s_k: per(self.u_integral),
            singular_time_fraction: per(self.singular_time_s),
        }
    }

    /// A new plant session: the law's figures start over.
    fn restart_law_figures(&mut self) {
        self.law_time_s = 0.0;
        self.u_integral = 0.0;
        self.singular_time_s = 0.0;
        self.law_u_changes = 0;
    }
}

/// The state after the last accepted sample, for telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LastSample {
    /// Its sequence number.
    pub seq: u64,
    /// Its plant time, s.
    pub plant_time_s: f64,
    /// Its temperature, K.
    pub temperature_k: f64,
    /// The innovation y − h(x̂), K.
    pub innovation_k: f64,
}

/// Most failures a failure budget may count (config `filter.failures.max_failures`).
pub const MAX_FAILURE_BUDGET: usize = 64;

/// The failure budget: the plant times of the recent filter failures, a ring of the last
/// `filter_max_failures`.
#[derive(Debug, Clone)]
struct FailureBudget {
    times: [f64; MAX_FAILURE_BUDGET],
    /// The next slot.
    head: usize,
}

impl FailureBudget {
    fn new() -> Self {
        FailureBudget { times: [f64::NEG_INFINITY; MAX_FAILURE_BUDGET], head: 0 }
    }

    /// Record a filter failure at plant time `t_s`; true when `max_failures` of them fall
    /// within the window ending at it.
    fn spend(&mut self, t_s: f64, max_failures: u32, window_s: f64) -> bool {
        let n = (max_failures as usize).clamp(1, MAX_FAILURE_BUDGET);
        self.times[self.head % n] = t_s;
        self.head = (self.head + 1) % n;
        // The oldest of the last n failures is the slot to be written next.
        let oldest = self.times[self.head % n];
        t_s - oldest <= window_s
    }
}

/// The innovation gate's run of refusals in a row (its settings: [`InnovationGate`]).
#[derive(Debug, Clone, Copy, Default)]
struct GateRun {
    refused_in_a_row: u32,
}

impl GateRun {
    /// The run is over: a sample passed, or the refusal was the monitor's to answer.
    fn reset(&mut self) {
        self.refused_in_a_row = 0;
    }

    /// One more refusal; true when it makes `max_consecutive` in a row (the filter is to
    /// restart, and the run starts over).
    fn refused(&mut self, max_consecutive: u32) -> bool {
        self.refused_in_a_row += 1;
        if self.refused_in_a_row >= max_consecutive.max(1) {
            self.refused_in_a_row = 0;
            return true;
        }
        false
    }
}

/// The input timeline: what the plant is applying, so what the filter integrates with.
#[derive(Debug, Clone, Copy)]
struct InputTimeline {
    /// u of the last command sent. Not the law's u: when two samples arrive within one tick,
    /// the law's u after the first is never sent, and a filter that assumed it would drift
    /// off the plant for good once P is small.
    u_sent: f64,
    /// The command in force before the last change of `u_sent`, and the plant time at which
    /// the change reached the plant (estimated from the sample's send stamp; see
    /// `ControllerCore::poll_command`). The filter integrates the interval piecewise with it.
    switch: Option<(f64, f64)>,
    /// Monotonic time of the last command produced.
    last_command_ns: Option<u64>,
    /// A command gap beyond the plant's timeout was seen: the input over it is unknown.
    unknown: bool,
}

impl InputTimeline {
    fn new() -> Self {
        // The plant's U before any command is U^d: u = 1.
        InputTimeline { u_sent: 1.0, switch: None, last_command_ns: None, unknown: false }
    }

    /// The input over the interval that ends at a sample at plant time `t_s`: the u before
    /// the pending switch and its time (−∞: none, `u_sent` throughout). A switch still ahead
    /// of this sample (a command that reached the plant after several queued samples, as
    /// after a stall) stays pending for the samples after it: until it, the plant applied
    /// the u before.
    fn interval_until(&mut self, t_s: f64) -> (f64, f64) {
        match self.switch {
            Some((u_before, at)) => {
                if at <= t_s {
                    self.switch = None;
                }
                (u_before, at)
            }
            None => (self.u_sent, f64::NEG_INFINITY),
        }
    }

    /// What [`Self::interval_until`] would answer, without moving past the sample.
    fn peek(&self) -> (f64, f64) {
        match self.switch {
            Some((u_before, at)) => (u_before, at),
            None => (self.u_sent, f64::NEG_INFINITY),
        }
    }

    /// A new plant session: the plant started over, and applies its start-up U (taken to be
    /// U^d, as at the core's start) until a command sent to it reaches it. The commands of the
    /// old session, the last one and a pending switch, went to the plant that stopped.
    fn start_session(&mut self) {
        self.u_sent = InputTimeline::new().u_sent;
        self.switch = None;
    }

    /// A command at `now_ns`; true when it follows the previous one by more than
    /// `timeout_ns` (0: not known), which leaves the input over the gap unknown.
    fn command_at(&mut self, now_ns: u64, timeout_ns: u64) -> bool {
        if let Some(last) = self.last_command_ns.replace(now_ns)
            && timeout_ns > 0
            && now_ns.saturating_sub(last) > timeout_ns
        {
            self.unknown = true;
            return true;
        }
        false
    }

    /// The plant was sent `u` (a change of u_sent), reaching it at plant time `arrival_s`
    /// (None: not known). The first change since the last sample splits the interval.
    fn switch_to(&mut self, u: f64, arrival_s: Option<f64>) {
        if let Some(at) = arrival_s
            && self.switch.is_none()
        {
            self.switch = Some((self.u_sent, at));
        }
        self.u_sent = u;
    }

    /// A command leaves now and reaches the plant at `arrival_s`: the plant applies commands
    /// in order, so a pending switch took effect by then at the latest. A switch estimated
    /// ahead of it (a bad estimate) is pulled back, so no pending switch outlives the commands
    /// after it.
    fn bound_pending(&mut self, arrival_s: Option<f64>) {
        if let (Some((_, at)), Some(a)) = (&mut self.switch, arrival_s)
            && a < *at
        {
            *at = a;
        }
    }
}

/// How far a sample's send stamp may say it was sent before the controller received it,
/// beyond what the controller itself saw (wall ns): the network's delay and a queue behind a
/// stall fit in it; a clock that is not a Unix clock, or is wrong by more, does not.
pub const STAMP_MAX_AGE_NS: u64 = 1_000_000_000;
/// How far a sample's send stamp may say it was sent after the controller received it (wall
/// ns): two hosts' clocks disagree by that much at most when both are synchronised.
pub const STAMP_MAX_SKEW_NS: u64 = 20_000_000;

/// The plant's stream of samples in this session: its replay window, its first and last
/// accepted samples, and what tells when a command reaches the plant (protocol v1: the plant
/// does not say; docs/PROTOCOL.md, "What sent_unix_ns is used for").
#[derive(Debug, Clone)]
struct SampleStream {
    window: SessionWindow,
    /// A session's first sample has been accepted.
    started: bool,
    last: Option<LastSample>,
    /// (plant time, send stamp) of the first sample of this session whose stamp agreed with
    /// the controller's own observation; None after one that did not. The plant's rate on its
    /// own clock, which is exact where the receipt times carry the loop's jitter.
    anchor: Option<(f64, u64)>,
    /// The last accepted sample's send stamp (unix ns).
    last_sent_unix_ns: u64,
    /// (plant time, monotonic receipt) of the session's first sample: the plant's rate as the
    /// controller sees it, on its own clock.
    observed_anchor: Option<(f64, u64)>,
    /// The last accepted sample's receipt (monotonic ns, the controller's).
    last_received_ns: u64,
    /// The last sample's stamp checked against its receipt (at the poll after it): Some(true)
    /// it agreed, Some(false) it did not; None: not checked yet.
    stamp_ok: Option<bool>,
}

impl SampleStream {
    /// A new session's first sample, received at `now_ns`.
    fn start_session(&mut self, t_s: f64, now_ns: u64) {
        self.started = true;
        self.anchor = None;
        self.observed_anchor = Some((t_s, now_ns));
    }

    /// Check the last sample's stamp, once, at the poll at `now_ns` / `now_unix_ns` (the
    /// controller's two clocks read together): the age its stamp gives must lie within
    /// [`STAMP_MAX_SKEW_NS`] below and [`STAMP_MAX_AGE_NS`] above the age the controller saw
    /// (from its receipt: the sample was sent before it was received). True when it did not
    /// agree (counted by the caller).
    fn check_stamp(&mut self, now_ns: u64, now_unix_ns: u64) -> bool {
        let Some(l) = self.last else { return false };
        if self.stamp_ok.is_some() {
            return false;
        }
        let seen = i128::from(now_ns.saturating_sub(self.last_received_ns));
        let stamped = i128::from(now_unix_ns) - i128::from(self.last_sent_unix_ns);
        let ok = stamped >= seen - i128::from(STAMP_MAX_SKEW_NS)
            && stamped <= seen + i128::from(STAMP_MAX_AGE_NS);
        self.stamp_ok = Some(ok);
        if !ok {
            self.anchor = None;
        } else if self.anchor.is_none() {
            self.anchor = Some((l.plant_time_s, self.last_sent_unix_ns));
        }
        !ok
    }

    /// Plant seconds per wall nanosecond from the send stamps since the anchor (both checked).
    fn stamped_rate(&self) -> Option<f64> {
        let (t0, u0) = self.anchor?;
        let l = self.last?;
        let wall = self.last_sent_unix_ns.checked_sub(u0)?;
        (wall > 0 && l.plant_time_s > t0).then(|| (l.plant_time_s - t0) / wall as f64)
    }

    /// Plant seconds per monotonic nanosecond of the controller, from the receipts.
    fn observed_rate(&self) -> Option<f64> {
        let (t0, r0) = self.observed_anchor?;
        let l = self.last?;
        let wall = self.last_received_ns.checked_sub(r0)?;
        (wall > 0 && l.plant_time_s > t0).then(|| (l.plant_time_s - t0) / wall as f64)
    }

    /// The plant time at which a command sent at `now_ns` / `now_unix_ns` reaches the plant:
    /// the last sample's plant time plus the time since it was sent, in plant seconds. Since
    /// it was sent by its stamp when that agreed with the receipt; else since its receipt
    /// (the receipt is later than the send by up to a tick: the switch is put that much
    /// early).
    fn arrival_s(&self, now_ns: u64, now_unix_ns: u64) -> Option<f64> {
        let l = self.last?;
        if self.stamp_ok == Some(true)
            && let Some(rate) = self.stamped_rate()
        {
            let delay_s = now_unix_ns.saturating_sub(self.last_sent_unix_ns) as f64 * rate;
            return Some(l.plant_time_s + delay_s);
        }
        let rate = self.observed_rate()?;
        Some(l.plant_time_s + now_ns.saturating_sub(self.last_received_ns) as f64 * rate)
    }
}

/// The loop's health: why it is fail-safe, and what that is judged from.
#[derive(Debug, Clone, Copy)]
struct Health {
    reasons: FailSafeReasons,
    /// Monotonic time of the last valid sample.
    last_valid_ns: Option<u64>,
    /// Monotonic time the core started (the sample timeout counts from it before a sample).
    start_ns: u64,
    /// Valid samples still to come before a filter failure stops holding the loop fail-safe.
    recovering: u32,
}

impl Health {
    /// The filter failed or restarted: `samples` valid samples (at least one) before it is
    /// trusted again.
    fn recover(&mut self, samples: u32) {
        self.recovering = samples.max(1);
    }

    /// The reasons at `now_ns` with `consecutive_misses`; true when the mode changed.
    fn update(&mut self, now_ns: u64, consecutive_misses: u64, s: &CoreSettings) -> bool {
        let before = self.reasons;
        let since = self.last_valid_ns.unwrap_or(self.start_ns);
        let stale =
            self.last_valid_ns.is_none() || now_ns.saturating_sub(since) > s.sample_timeout_ns;
        self.reasons.set(FailSafeReason::NoSamples, stale);
        self.reasons.set(
            FailSafeReason::DeadlineMisses,
            s.max_consecutive_misses > 0 && consecutive_misses >= s.max_consecutive_misses,
        );
        self.reasons.set(FailSafeReason::Filter, self.recovering > 0);
        before.is_empty() != self.reasons.is_empty()
    }
}

/// The control law with its actuator limits, and its output at the last sample.
#[derive(Debug, Clone)]
struct LawState {
    law: BangBang<2, 1>,
    /// The actuator limits' state (u, dimensionless).
    actuator: Actuator,
    /// u of the law at the last sample (sent at the next poll, unless fail-safe).
    u: f64,
    beta: f64,
    /// The law took its singular branch at the last sample.
    singular: bool,
    caution: Option<Box<crate::core::caution::Caution>>,
}

impl LawState {
    /// The law's x^d and u^d (Eq. 26, and U^d of the singular interval) at `p`.
    fn aim(&mut self, p: &SteadyPoint) {
        self.law.x_desired = p.x;
        self.law.u_desired = Vector1::new(p.u);
    }
}

/// What the operator has set: who drives U, the set point, and the commands applied.
#[derive(Debug, Clone, Copy)]
struct Operated {
    authority: Authority,
    /// The manual U, cal/(cm² s K) (NaN in auto).
    manual_u_cal_cm2_s_k: f64,
    setpoint: SetpointState,
    last_applied_id: u64,
    applied: u64,
    filter_resets: u64,
    /// U of the last command sent, cal/(cm² s K), exactly as sent.
    last_sent_u: f64,
    /// After `auto`: the actuator's level then and the U sent with it, sent again while the
    /// level holds (u·U^d need not give back the very U sent: no bump of an ulp either).
    bumpless: Option<(f64, f64)>,
}

impl CoreCounters {
    /// The law's accounting over the interval from `t0` to `t1` between two samples: the
    /// plant applied `u_before` (dimensionless) up to `split`, then `u_after`.
    fn account_law(
        &mut self,
        model: &Cstr,
        (t0, t1): (f64, f64),
        u_before: f64,
        split: f64,
        u_after: f64,
        singular: bool,
    ) {
        self.law_time_s += t1 - t0;
        self.u_integral +=
            model.u_physical(u_before) * (split - t0) + model.u_physical(u_after) * (t1 - split);
        if singular {
            self.singular_time_s += t1 - t0;
        }
    }
}

/// The controller core.
#[derive(Debug, Clone)]
pub struct ControllerCore {
    s: CoreSettings,
    est: Estimator,
    model: Cstr,
    law: LawState,
    stream: SampleStream,
    input: InputTimeline,
    health: Health,
    gate: GateRun,
    failures: FailureBudget,
    /// Samples accepted since the last poll.
    samples_since_poll: u64,
    /// The last consistency detection, for telemetry and logs.
    last_inconsistency: Option<crate::core::consistency::Inconsistency>,
    cmd_seq: u64,
    counters: CoreCounters,
    negotiation: Negotiation,
    /// The commands sent, what a version-2 read-back is checked against (`core::actuator`).
    check: ReadbackCheck,
    /// The second hypothesis of U, filtered while the read-back disagrees (`core::bank`).
    bank: Bank,
    /// The read-back is integrated as it comes, with one filter, as before the bank
    /// ([`ControllerCore::without_bank`]).
    trust_readback: bool,
    op: Operated,
    alarms: Alarms,
    /// Monotonic time of the last acknowledgement that changed an alarm.
    acked_at_ns: Option<u64>,
    /// The trip's U, cal/(cm² s K): the upper bound of U at the start, fixed for the run (a
    /// reload may not weaken the safe state: `ControllerSetup::check_reload`, and the core
    /// keeps it whatever a reconfiguration says).
    trip_u_cal_cm2_s_k: f64,
}

/// The plant's command timeout the read-back check assumes when it is not configured
/// (`plant_command_timeout_ms: 0`), ns: the plant's default.
const DEFAULT_PLANT_TIMEOUT_NS: u64 = 1_000_000_000;

impl ControllerCore {
    /// A core started at monotonic time `now_ns`, in fail-safe until the first valid sample.
    pub fn new(
        s: CoreSettings,
        est: Estimator,
        law: BangBang<2, 1>,
        model: Cstr,
        now_ns: u64,
    ) -> Self {
        let u = match s.mode {
            ControlMode::OpenLoop => model.u_of(s.open_loop_u_cal_cm2_s_k),
            _ => law.u_desired[0],
        };
        let s_version = s.version;
        let bank = Bank::new(&est, model.scales.t0);
        ControllerCore {
            est,
            model,
            law: LawState {
                law,
                actuator: Actuator::new(1.0),
                u,
                beta: f64::NAN,
                singular: false,
                caution: s.caution.map(|c| Box::new(crate::core::caution::Caution::new(c))),
            },
            stream: SampleStream {
                window: SessionWindow::new(),
                started: false,
                last: None,
                anchor: None,
                last_sent_unix_ns: 0,
                observed_anchor: None,
                last_received_ns: 0,
                stamp_ok: None,
            },
            input: InputTimeline::new(),
            health: Health {
                reasons: FailSafeReason::NoSamples.into(),
                last_valid_ns: None,
                start_ns: now_ns,
                recovering: 0,
            },
            gate: GateRun::default(),
            failures: FailureBudget::new(),
            samples_since_poll: 0,
            last_inconsistency: None,
            cmd_seq: 0,
            counters: CoreCounters {
                fail_safe_entries: FailSafeReason::ALL
                    .map(|r| u64::from(r == FailSafeReason::NoSamples)),
                ..CoreCounters::default()
            },
            negotiation: Negotiation::new(s_version),
            check: ReadbackCheck::new(),
            bank,
            trust_readback: false,
            op: Operated {
                authority: Authority::Auto,
                manual_u_cal_cm2_s_k: f64::NAN,
                setpoint: SetpointState::design(&model),
                last_applied_id: 0,
                applied: 0,
                filter_resets: 0,
                last_sent_u: model.scales.u_d,
                bumpless: None,
            },
            alarms: Alarms::new(&s.alarms),
            acked_at_ns: None,
            trip_u_cal_cm2_s_k: s.u_bounds_cal_cm2_s_k.1,
            s,
        }
    }

    /// Handle one received datagram. Rejections are counted here; the reason is returned too.
    pub fn handle_datagram(
        &mut self,
        buf: &[u8],
        src: SocketAddr,
        now_ns: u64,
    ) -> Result<(), Reject> {
        let r = self.accept(buf, src, now_ns);
        if let Err(reason) = r {
            self.counters.rejected.record(reason);
        }
        r
    }

    fn accept(&mut self, buf: &[u8], src: SocketAddr, now_ns: u64) -> Result<(), Reject> {
        if src != self.s.plant {
            return Err(Reject::Source);
        }
        let frame = protocol::decode_frame(buf, self.s.key.as_ref())?;
        self.negotiation.check(frame.version)?;
        let protocol::Message::Sample(sample) = frame.message else {
            return Err(Reject::WrongKind);
        };
        protocol::check_sample_plausible(&sample, &self.s.plausibility)?;
        self.sequence(&sample, now_ns)?;
        // The sample is authentic and of the session: the plant speaks its version, whatever
        // the innovation gate says of its measurement.
        self.negotiation.accepted(frame.version);
        self.counters.peer_version = self.negotiation.settled();
        // The measured alarms see every sample of the session; the gate has no say in them.
        self.alarms.handle_measurement(sample.plant_time_s, sample.temperature_k);
        // So does the read-back check (version 2): the read-back is not the temperature.
        let verdict = (frame.readback.is_some() || frame.readback_refused.is_some())
            .then(|| self.check_readback(&sample, &frame, now_ns));
        let gated = self.gate(&sample, frame.readback.as_ref(), verdict);
        if gated.is_ok() {
            self.use_sample(&sample, frame.readback.as_ref(), verdict, now_ns);
        }
        if self.alarms.enabled() {
            let t_hat_k = self.model.temperature(self.est.estimate().x[1]);
            let c = &self.counters;
            let filter = FilterHealth {
                events: c.filter_failures + c.consistency_inflations + c.gate_restarts,
                fail_safe: self.health.recovering > 0,
            };
            self.alarms.handle_estimate(sample.plant_time_s, t_hat_k, filter);
            let x = self.est.estimate().x;
            let past = self.s.separatrix.is_some_and(|p| p.extinguished(&Vector2::new(x[0], x[1])));
            self.alarms.handle_reactor(sample.plant_time_s, t_hat_k, past);
        }
        gated
    }

    /// The plant's command timeout as the read-back check takes it, ns: the configured one,
    /// or the command's own deadline when shorter (`plant_fail_safe_after_ns`).
    fn plant_timeout_ns(&self) -> u64 {
        let t = match self.s.plant_command_timeout_ns {
            0 => DEFAULT_PLANT_TIMEOUT_NS,
            t => t,
        };
        match self.s.plant_fail_safe_after_ns {
            0 => t,
            d => d.min(t),
        }
    }

    /// A version-2 sample's read-back, judged against the commands (`core::actuator`): the
    /// plant's mode, the verdict, the discrepancy time and the actuator alarm.
    fn check_readback(&mut self, sample: &Sample, frame: &protocol::Frame, now_ns: u64) -> Verdict {
        if !self.stream.started {
            // This sample opens a session (`use_sample` starts the filter's).
            self.check.start_session();
        }
        let rb = frame.readback.as_ref();
        self.counters.readback_samples += 1;
        if let Some(r) = rb
            && self.counters.plant_state != Some(r.plant_state)
        {
            self.counters.plant_state = Some(r.plant_state);
            self.counters.plant_mode_changes += 1;
        }
        let grace = self.plant_timeout_ns();
        // The previous sample of this session: two intervals are the slack of a command's
        // estimated arrival.
        let interval = self
            .stream
            .last
            .filter(|_| self.stream.started)
            .map_or(0.0, |l| sample.plant_time_s - l.plant_time_s);
        let v = self.check.verdict(
            rb,
            frame.readback_refused,
            (sample.seq, sample.plant_time_s, 2.0 * interval),
            now_ns,
            self.s.u_bounds_cal_cm2_s_k,
            grace,
        );
        if v == Verdict::Disagrees(Discrepancy::Value) {
            self.counters.actuator_mismatches += 1;
        }
        let tolerance = self.alarms.actuator_tolerance_s();
        let d = self.check.account(v, rb, sample.seq, sample.plant_time_s, tolerance);
        self.counters.readback = self.check.counts();
        self.alarms.handle_actuator(sample.plant_time_s, d);
        v
    }

    /// The innovation test (see [`InnovationGate`]); not applied to a session's first sample.
    fn gate(
        &mut self,
        sample: &Sample,
        readback: Option<&ReadBack>,
        verdict: Option<Verdict>,
    ) -> Result<(), Reject> {
        let Some(g) = self.s.gate else { return Ok(()) };
        if !self.stream.started {
            return Ok(());
        }
        let e = self.est.estimate();
        let y = self.model.x2_of_temperature(sample.temperature_k);
        let r = y - e.x[1];
        let nis = r * r / (e.p_diag[1] + g.r);
        if nis.is_finite() && nis <= g.threshold {
            self.gate.reset();
            return Ok(());
        }
        // While two filters run, the other takes the sample through its own gate.
        let mut swapped = false;
        if self.bank.counts().active {
            let inputs = self.hypotheses(sample, readback, verdict, false);
            let bank_gate = self.bank_gate();
            swapped = self.bank.refused(&mut self.est, sample.plant_time_s, inputs, y, bank_gate);
            self.counters.bank = self.bank.counts();
        }
        if let Some(kind) = self.est.observe_refused(y) {
            self.counters.consistency_inflations += 1;
            self.last_inconsistency = Some(kind);
            self.gate.reset();
            return Err(Reject::Innovation);
        }
        if swapped {
            // The other hypothesis took over: the refusals were the old driver's.
            self.gate.reset();
            return Err(Reject::Innovation);
        }
        if self.gate.refused(g.max_consecutive) {
            self.est.reset_keep_estimate(self.est.time_s());
            self.counters.gate_restarts += 1;
            self.health.recover(self.s.filter_recovery_samples);
        }
        Err(Reject::Innovation)
    }

    /// Duplicates, replays and late samples are refused; a sender that started over is a new
    /// session: the filter starts afresh (`crate::core::session`), unless the session start is
    /// older than what was accepted (`OldSession`). A sample further ahead of the last one
    /// used than any plant could run is implausible, and leaves the window as it was.
    fn sequence(&mut self, sample: &Sample, now_ns: u64) -> Result<(), Reject> {
        let st = &mut self.stream;
        // Not after the sample in force is stale (PROTOCOL.md): an equal plant time too.
        let older = st.last.is_some_and(|l| sample.plant_time_s <= l.plant_time_s);
        let mut window = st.window;
        let r = window.check(sample.seq, older, Some(sample.sent_unix_ns));
        if r == Ok(false)
            && let (Some(l), Some(at)) = (st.last, self.health.last_valid_ns)
            && !protocol::plant_time_jump_plausible(
                l.plant_time_s,
                sample.plant_time_s,
                now_ns.saturating_sub(at),
            )
        {
            return Err(Reject::Implausible);
        }
        st.window = window;
        if r? {
            st.started = false;
            st.last = None;
            // A plant that started over may speak another version.
            self.negotiation.reset();
        }
        Ok(())
    }

    /// The loop's innovation gate, for the bank's other filter.
    fn bank_gate(&self) -> Option<Gate> {
        self.s.gate.map(|g| Gate {
            r: g.r,
            threshold: g.threshold,
            max_consecutive: g.max_consecutive,
        })
    }

    /// The two hypotheses' inputs over the interval that ends at `sample` (the commanded
    /// and the reported: `core::bank`); `consume`: the input timeline moves past the sample
    /// (it is used), else it is only read (a sample the gate refused).
    fn hypotheses(
        &mut self,
        sample: &Sample,
        readback: Option<&ReadBack>,
        verdict: Option<Verdict>,
        consume: bool,
    ) -> (Input, Input) {
        let t_s = sample.plant_time_s;
        // The commanded hypothesis: what this controller sent, as it reached the plant (the
        // switch placed by the send stamps, docs/PROTOCOL.md). Version 1 knows no other.
        let (u_before, switch_at) =
            if consume { self.input.interval_until(t_s) } else { self.input.peek() };
        let mut commanded: Input = (u_before, switch_at, self.input.u_sent);
        let mut reported = commanded;
        if let Some(r) = readback {
            // Version 2: the plant says what it applied over the interval.
            let previous = self.stream.last.filter(|_| self.stream.started);
            let u_now = self.model.u_of(r.u_cal_cm2_s_k);
            let since_start = previous.is_none_or(|p| r.u_since_s > p.plant_time_s);
            reported = if since_start {
                (self.model.u_of(r.u_start_cal_cm2_s_k), r.u_since_s, u_now)
            } else {
                (u_now, f64::NEG_INFINITY, u_now)
            };
        }
        match verdict {
            // The plant's own U with cause: the commands say nothing of it.
            Some(Verdict::Excused) => commanded = reported,
            // A refused read-back says nothing of U (1e300 is no hypothesis to filter): the
            // commands are all there is.
            Some(Verdict::Refused(_)) => reported = commanded,
            _ => {}
        }
        (commanded, reported)
    }

    fn use_sample(
        &mut self,
        sample: &Sample,
        readback: Option<&ReadBack>,
        verdict: Option<Verdict>,
        now_ns: u64,
    ) {
        let y = self.model.x2_of_temperature(sample.temperature_k);
        // The previous sample of this session (None at a session's first).
        let previous = self.stream.last.filter(|_| self.stream.started);
        if !self.stream.started {
            // A new session (the first, or the plant started over): the filter starts from
            // its prior at the first sample's plant time.
            self.est.reset_to_prior(sample.plant_time_s);
            self.bank.new_session();
            if let Some(c) = &mut self.law.caution {
                c.start(sample.plant_time_s);
            }
            self.stream.start_session(sample.plant_time_s, now_ns);
            if self.counters.sessions > 0 {
                // The law's figures are the session's: a plant that started over, or an absurd
                // time of an earlier session, says nothing about this one.
                self.counters.restart_law_figures();
            }
            self.counters.sessions += 1;
            self.input.start_session();
            self.law.actuator.restart_clock();
        }
        if verdict.is_some() {
            // Version 2: the plant's read-back says what it applied over a command gap.
            self.input.unknown = false;
        }
        let (commanded, reported) = self.hypotheses(sample, readback, verdict, true);
        // Disagreeing (or not yet agreeing for long enough): two hypotheses.
        let disagree =
            verdict.is_some() && self.counters.readback.discrepancy_s > 0.0 && !self.trust_readback;
        let (u_before, switch_at, u_sent) = reported;
        if std::mem::take(&mut self.input.unknown) && previous.is_some() {
            // The plant went its own way during the gap (`CoreSettings::
            // plant_command_timeout_ns`): keep the estimate, forget the confidence.
            self.est.reset_keep_estimate(self.est.time_s());
        }
        if let Some(p) = previous {
            let (t0, t1) = (p.plant_time_s, sample.plant_time_s);
            if t1 > t0 {
                let split = switch_at.clamp(t0, t1);
                self.counters.account_law(
                    &self.model,
                    (t0, t1),
                    u_before,
                    split,
                    u_sent,
                    self.law.singular,
                );
            }
        }
        let bank_gate = self.bank_gate();
        let stepped = self.bank.step(
            &mut self.est,
            sample.plant_time_s,
            (commanded, reported),
            y,
            disagree,
            bank_gate,
        );
        self.counters.bank = self.bank.counts();
        let innovation = match stepped {
            Ok(o) => {
                if let Some(kind) = o.inflated {
                    self.counters.consistency_inflations += 1;
                    self.last_inconsistency = Some(kind);
                }
                o.innovation
            }
            Err(_) => {
                // Keep what was learnt, forget the covariance, keep controlling; fail-safe
                // only when failures come faster than the budget allows.
                self.est.reset_keep_estimate(sample.plant_time_s);
                self.counters.filter_failures += 1;
                let spent = self.failures.spend(
                    sample.plant_time_s,
                    self.s.filter_max_failures,
                    self.s.filter_failure_window_s,
                );
                // Only a loop that acts on the estimate needs to wait for it.
                if spent && self.s.mode == ControlMode::Filtered {
                    self.counters.filter_fail_safes += 1;
                    self.health.recover(self.s.filter_recovery_samples);
                }
                f64::NAN
            }
        };
        if innovation.is_finite() && self.health.recovering > 0 {
            self.health.recovering -= 1;
        }
        self.counters.samples_ok += 1;
        self.samples_since_poll += 1;
        self.health.last_valid_ns = Some(now_ns);
        self.stream.last_sent_unix_ns = sample.sent_unix_ns;
        self.stream.last_received_ns = now_ns;
        self.stream.stamp_ok = None;
        self.stream.last = Some(LastSample {
            seq: sample.seq,
            plant_time_s: sample.plant_time_s,
            temperature_k: sample.temperature_k,
            innovation_k: innovation * self.model.scales.t0,
        });
        if self.op.setpoint.advance(&self.model, sample.plant_time_s) {
            self.law.aim(&self.op.setpoint.current);
        }
        let law = &mut self.law;
        let (beta, u, singular) = match self.s.mode {
            ControlMode::OpenLoop | ControlMode::Deterministic => {
                (f64::NAN, self.model.u_of(self.s.open_loop_u_cal_cm2_s_k), false)
            }
            ControlMode::Filtered => {
                let e = self.est.estimate();
                let (b, mut u) =
                    law.law.compute(&self.est.control_model(), &Vector2::new(e.x[0], e.x[1]));
                if let Some(c) = law.caution.as_deref_mut().filter(|c| c.in_start()) {
                    // Not certainty-equivalent while the start's estimate is in doubt of its
                    // side (after the start: nothing computed, the law as it is).
                    let x = Vector2::new(e.x[0], e.x[1]);
                    let p = self.est.state_covariance();
                    let t = sample.plant_time_s;
                    u[0] = c.decide(&self.est.control_model(), &law.law, t, &x, &p, u[0]);
                    self.counters.caution = c.counts;
                }
                (b[0], u[0], law.law.is_singular(&b, 0))
            }
            ControlMode::Unfiltered => {
                let xs = self.model.state_from_measurement(&Vector1::new(y), &Vector2::zeros());
                let (b, u) = law.law.compute(&self.model, &xs);
                (b[0], u[0], law.law.is_singular(&b, 0))
            }
        };
        (law.beta, law.u, law.singular) = (beta, u, singular);
    }

    /// The command of this tick, given the current count of consecutive deadline misses and
    /// the wall clock (unix ns, the clock of the samples' send stamps) at which it is sent.
    /// Updates the health state first; the command is fail-safe while any reason holds.
    ///
    /// When the command changes U, the plant applies it from its arrival on, part-way through
    /// the interval after the last sample; that time is estimated as the last sample's plant
    /// time plus (now − its send stamp) in plant seconds, so the filter integrates the next
    /// interval with the input the plant really had. Without this, the jitter of the round
    /// trip leaves a bias the filter, once P is small, never removes.
    pub fn poll_command(
        &mut self,
        MonoNs(now_ns): MonoNs,
        UnixNs(now_unix_ns): UnixNs,
        consecutive_misses: u64,
    ) -> Command {
        let cmd = self.decide(now_ns, consecutive_misses);
        self.note_sent(cmd.u_cal_cm2_s_k, now_ns, now_unix_ns);
        cmd
    }

    /// As [`Self::poll_command`], but the plant is taken to have been sent
    /// `applied_u_cal_cm2_s_k`, not this command's U: the filter and the law's accounting go
    /// on with the input the plant really had. For `cstrctl replay --config`, where another
    /// configuration answers recorded samples that came from the recorded commands.
    pub fn poll_command_applied(
        &mut self,
        MonoNs(now_ns): MonoNs,
        UnixNs(now_unix_ns): UnixNs,
        consecutive_misses: u64,
        applied_u_cal_cm2_s_k: f64,
    ) -> Command {
        let cmd = self.decide(now_ns, consecutive_misses);
        self.note_sent(applied_u_cal_cm2_s_k, now_ns, now_unix_ns);
        cmd
    }

    /// The health update and the command of this tick (the input timeline not yet told).
    fn decide(&mut self, now_ns: u64, consecutive_misses: u64) -> Command {
        if self.input.command_at(now_ns, self.s.plant_command_timeout_ns) {
            if self.negotiation.peer() == Some(protocol::VERSION_2) {
                // The plant's read-back will say what it applied over the gap.
                self.input.unknown = false;
            } else {
                self.counters.command_gaps += 1;
            }
        }
        if self.samples_since_poll > 1 {
            self.counters.catch_up_ticks += 1;
        }
        self.counters.max_samples_per_tick =
            self.counters.max_samples_per_tick.max(self.samples_since_poll);
        self.samples_since_poll = 0;
        let before = self.health.reasons;
        if self.health.update(now_ns, consecutive_misses, &self.s) {
            self.counters.mode_changes += 1;
        }
        let now = self.health.reasons;
        for (n, r) in self.counters.fail_safe_entries.iter_mut().zip(FailSafeReason::ALL) {
            *n += u64::from(now.contains(r) && !before.contains(r));
        }
        let (lo, hi) = self.s.u_bounds_cal_cm2_s_k;
        let last = self.stream.last;
        // The actuator limits run on the plant time of the sample the command answers.
        let t_s = last.map_or(0.0, |l| l.plant_time_s);
        let law = &mut self.law;
        let (u_phys, mode) = if self.alarms.tripped() {
            // The trip overrides everything: the law, the fail-safe U (configurable, maybe
            // less than the most cooling) and the operator. For an exothermic runaway the
            // safe side is the most cooling there is (core::alarms, docs/ALARMS.md).
            let u_trip = self.trip_u_cal_cm2_s_k;
            law.actuator.force(self.model.u_of(u_trip), t_s);
            (u_trip, Mode::FailSafe)
        } else if self.health.reasons.is_empty() {
            if self.op.authority == Authority::Manual {
                // The operator's U at once, past the actuator limits as fail-safe goes; the
                // limits go on from it when the law takes over again.
                let u_man = self.op.manual_u_cal_cm2_s_k.clamp(lo, hi);
                law.actuator.force(self.model.u_of(u_man), t_s);
                (u_man, Mode::Normal)
            } else {
                let u = law.actuator.step_at(&law.law.limits, law.u, law.beta, t_s);
                match self.op.bumpless {
                    Some((level, sent)) if level == u => (sent, Mode::Normal),
                    _ => {
                        self.op.bumpless = None;
                        (self.model.u_physical(u).clamp(lo, hi), Mode::Normal)
                    }
                }
            }
        } else {
            // Fail-safe goes past the limits at once: safety before the actuator's wear.
            let u_fs = self.s.fail_safe_u_cal_cm2_s_k;
            law.actuator.force(self.model.u_of(u_fs), t_s);
            (u_fs, Mode::FailSafe)
        };
        self.cmd_seq += 1;
        self.counters.commands += 1;
        self.counters.commands_before_peer += u64::from(!self.negotiation.knows_peer());
        self.counters.actuator = law.actuator.counts;
        Command {
            seq: self.cmd_seq,
            reply_to: last.map_or(0, |l| l.seq),
            u_cal_cm2_s_k: u_phys,
            mode,
        }
    }

    /// The plant was sent `u_phys` at `now_unix_ns`: a change of U splits the interval after
    /// the last sample (see [`Self::poll_command`]).
    fn note_sent(&mut self, u_phys: f64, now_ns: u64, now_unix_ns: u64) {
        self.op.last_sent_u = u_phys;
        if self.stream.check_stamp(now_ns, now_unix_ns) {
            self.counters.implausible_stamps += 1;
        }
        let arrival = self.stream.arrival_s(now_ns, now_unix_ns);
        let grace = self.plant_timeout_ns();
        let reaches = arrival.or(self.stream.last.map(|l| l.plant_time_s));
        self.check.sent(self.cmd_seq, u_phys, now_ns, reaches, grace);
        self.input.bound_pending(arrival);
        let u_new = self.model.u_of(u_phys);
        if u_new != self.input.u_sent {
            self.counters.u_changes += 1;
            self.counters.law_u_changes += 1;
            self.input.switch_to(u_new, arrival);
        }
    }

    /// Encode `cmd` into `out` in the version this controller speaks now (version 2 with the
    /// plant's fail-safe deadline), signed with `key`; the datagram's length.
    pub fn encode_command(
        &self,
        cmd: &Command,
        key: Option<&Key>,
        out: &mut [u8; MAX_DATAGRAM],
    ) -> usize {
        let v = self.negotiation.speak();
        protocol::encode_command_as(v, cmd, self.s.plant_fail_safe_after_ns, key, out)
    }

    /// The command to send on shutdown: fail-safe, so the plant goes safe at once.
    pub fn shutdown_command(&mut self) -> Command {
        self.cmd_seq += 1;
        self.counters.commands += 1;
        self.counters.commands_before_peer += u64::from(!self.negotiation.knows_peer());
        Command {
            seq: self.cmd_seq,
            reply_to: self.stream.last.map_or(0, |l| l.seq),
            u_cal_cm2_s_k: self.s.fail_safe_u_cal_cm2_s_k,
            mode: Mode::FailSafe,
        }
    }

    /// Acknowledge every alarm at monotonic `now` (ISA-18.2: an active alarm becomes
    /// acknowledged, one returned to normal goes back to normal, and a latched trip whose
    /// temperature is back below its limit less the deadband is released). The number of
    /// alarms it changed.
    pub fn acknowledge(&mut self, MonoNs(now_ns): MonoNs) -> usize {
        // The alarms run on plant time: the ack takes effect at the last sample's.
        let t_s = self.stream.last.map_or(0.0, |l| l.plant_time_s);
        let n = self.alarms.acknowledge(t_s);
        if n > 0 {
            self.acked_at_ns = Some(now_ns);
        }
        n
    }

    /// The alarms now, and the monotonic time of the last acknowledgement that changed one.
    pub fn alarms(&self) -> (AlarmView, Option<u64>) {
        (self.alarms.view(), self.acked_at_ns)
    }

    /// The reactor is tripped: the command is the most cooling (see [`Self::acknowledge`]).
    pub fn tripped(&self) -> bool {
        self.alarms.tripped()
    }

    /// Why the core is fail-safe (empty: normal).
    pub fn reasons(&self) -> FailSafeReasons {
        self.health.reasons
    }

    /// Counters.
    pub fn counters(&self) -> &CoreCounters {
        &self.counters
    }

    /// The filter's estimate.
    pub fn estimate(&self) -> Estimate {
        self.est.estimate()
    }

    /// The loop as it was before the bank of two filters (issue 32): one filter, and it
    /// integrates the U the plant reports whatever the commands were (the read-back is still
    /// checked, refused when out of bounds and alarmed on). For the measurements that compare
    /// the bank against it (tests/it/actuator.rs); not a setting.
    #[doc(hidden)]
    pub fn without_bank(mut self) -> Self {
        self.trust_readback = true;
        self
    }

    /// The other hypothesis's estimate while the read-back disagrees with the commands and
    /// two filters run (`core::bank`; None: one filter).
    pub fn other_estimate(&self) -> Option<Estimate> {
        self.bank.other().map(Estimator::estimate)
    }

    /// The consistency monitor's last full window and its last detection (None: no monitor).
    pub fn consistency(
        &self,
    ) -> Option<(
        crate::core::consistency::WindowStats,
        Option<crate::core::consistency::Inconsistency>,
    )> {
        self.est.consistency().map(|w| (w, self.last_inconsistency))
    }

    /// The last accepted sample.
    pub fn last_sample(&self) -> Option<LastSample> {
        self.stream.last
    }

    /// The send stamp (plant's unix ns) of the last accepted sample.
    pub fn last_sample_sent_unix_ns(&self) -> u64 {
        self.stream.last_sent_unix_ns
    }

    /// When the last accepted sample left the plant, on the monotonic clock, at `now_ns`
    /// (`now_unix_ns` read with it): its send stamp less its age on our wall clock while that
    /// age agrees with the receipt's (the bounds of the input timing's check); None when it
    /// does not: the receipt cannot stand in, since a sample drained at a tick's start was
    /// received then whenever it was sent. A stamp from the future reads as now.
    pub fn last_sample_sent_mono_ns(&self, now_ns: u64, now_unix_ns: u64) -> Option<u64> {
        let s = &self.stream;
        let seen = i128::from(now_ns.saturating_sub(s.last_received_ns));
        let stamped = i128::from(now_unix_ns) - i128::from(s.last_sent_unix_ns);
        let agrees = stamped >= seen - i128::from(STAMP_MAX_SKEW_NS)
            && stamped <= seen + i128::from(STAMP_MAX_AGE_NS);
        agrees.then(|| now_ns.saturating_sub(u64::try_from(stamped.max(0)).unwrap_or(u64::MAX)))
    }

    /// β and u (dimensionless) of the law at the last sample.
    pub fn law_output(&self) -> (f64, f64) {
        (self.law.beta, self.law.u)
    }

    /// The model (for unit conversions).
    pub fn model(&self) -> &Cstr {
        &self.model
    }

    /// Apply run-time changes (SIGHUP): the law (with its actuator limits, which go on from
    /// the actuator's present state), the open-loop U, the bounds of U and the point of no
    /// return they give, and the alarms' limits. Takes effect at the next sample (the law, the
    /// alarms) or the next command (the U and the limits). The safe state is not changed: the
    /// trip's U and the fail-safe U stay as the core started (a reload that would change
    /// them is refused before it comes here).
    pub fn reconfigure(&mut self, r: &Reconfig) {
        self.alarms.reconfigure(&r.alarms);
        self.law.law = r.law;
        // The configured law has the design point; the operator's set point stays in force.
        self.law.aim(&self.op.setpoint.current);
        self.s.open_loop_u_cal_cm2_s_k = r.open_loop_u_cal_cm2_s_k;
        self.s.u_bounds_cal_cm2_s_k = r.u_bounds_cal_cm2_s_k;
        self.s.separatrix = r.separatrix;
    }

    /// The trip's U and the fail-safe U, cal/(cm² s K): fixed for the run.
    pub fn safe_state_u(&self) -> (f64, f64) {
        (self.trip_u_cal_cm2_s_k, self.s.fail_safe_u_cal_cm2_s_k)
    }

    /// The point of no return the `extinguished` alarm tests against (None: none).
    pub fn separatrix(&self) -> Option<&Separatrix> {
        self.s.separatrix.as_ref()
    }

    /// Start from the state saved before a restart (`core::persisted`; the set points and the
    /// manual U checked against the configuration by the caller): every alarm's state, auto
    /// or manual with its U, the set point and a ramp in progress (which goes on from the
    /// point it had reached, from the next sample). Before the first tick; no allocation.
    pub fn restore(&mut self, p: &Persisted) {
        self.alarms.restore(&p.alarms);
        if p.authority == Authority::Manual && p.manual_u_cal_cm2_s_k.is_finite() {
            self.op.authority = Authority::Manual;
            self.op.manual_u_cal_cm2_s_k = p.manual_u_cal_cm2_s_k;
        }
        let at = |t: f64| crate::core::operator::steady_state_at(&self.model, t);
        if let (Some(target), Some(current)) = (at(p.setpoint_target_k), at(p.setpoint_current_k)) {
            self.op.setpoint.target = target;
            self.op.setpoint.current = current;
            self.op.setpoint.ramp_k_per_min =
                if target.temperature_k == current.temperature_k { 0.0 } else { p.ramp_k_per_min };
            self.op.setpoint.ramp_at_s = None;
            self.law.aim(&current);
        }
    }

    /// The saved state could not be restored (in full or in part): start with the
    /// `state_unknown` trip, maximum cooling until it is acknowledged (`core::alarms`). False
    /// when the alarms are off (there is no trip to start in).
    pub fn raise_state_unknown(&mut self) -> bool {
        let t_s = self.stream.last.map_or(0.0, |l| l.plant_time_s);
        self.alarms.raise_state_unknown(t_s)
    }
}

impl ControllerCore {
    /// Start at set point `p` (config `operator.setpoint_k`) instead of the design point, as
    /// if it had always been the law's: no command is counted.
    pub fn start_at_setpoint(&mut self, p: SteadyPoint) {
        self.op.setpoint.aim(p, 0.0, None);
        self.law.aim(&p);
    }

    /// Apply an operator's command (validated: `core::operator::validate`), between ticks at
    /// monotonic `now`. No allocation.
    ///
    /// Who sends U, in order: fail-safe (any reason) overrides everything, a manual U
    /// included; then the operator's manual U; then the law. A set point moves the law's x^d
    /// and u^d at once (the law's output changes at the next sample) or, with a ramp, at each
    /// sample. `Auto` is bumpless: the actuator goes on from the U in force, which the law
    /// holds until its next sample, and the law's own `min_dwell_s` counts from the instant
    /// of `auto`.
    pub fn operate(&mut self, cmd: &OperatorCommand, now: MonoNs) {
        let t_s = self.stream.last.map(|l| l.plant_time_s);
        match cmd.action {
            Action::Setpoint { target, ramp_k_per_min } => {
                self.op.setpoint.aim(target, ramp_k_per_min, t_s);
                self.law.aim(&self.op.setpoint.current);
            }
            Action::Manual { u_cal_cm2_s_k } => {
                self.op.authority = Authority::Manual;
                self.op.manual_u_cal_cm2_s_k = u_cal_cm2_s_k;
            }
            Action::Auto => {
                if self.op.authority == Authority::Manual {
                    self.op.authority = Authority::Auto;
                    self.op.manual_u_cal_cm2_s_k = f64::NAN;
                    let law = &mut self.law;
                    law.u = law.actuator.level;
                    law.actuator.target = law.actuator.level;
                    law.actuator.moved_at_s = t_s.unwrap_or(f64::NEG_INFINITY);
                    self.op.bumpless = Some((law.actuator.level, self.op.last_sent_u));
                }
            }
            Action::ResetFilter => {
                self.est.reset_keep_estimate(self.est.time_s());
                self.bank.reset_keep_estimate(self.est.time_s());
                self.op.filter_resets += 1;
            }
            Action::Ack => {
                self.acknowledge(now);
            }
        }
        self.op.last_applied_id = cmd.id;
        self.op.applied += 1;
    }

    /// What the operator has set, for the snapshots.
    pub fn operator_view(&self) -> OperatorView {
        OperatorView {
            authority: self.op.authority,
            manual_u_cal_cm2_s_k: self.op.manual_u_cal_cm2_s_k,
            setpoint: self.op.setpoint.view(),
            last_applied_id: self.op.last_applied_id,
            applied: self.op.applied,
            filter_resets: self.op.filter_resets,
        }
    }

    /// The set point the law uses now (its steady state: x^d, u^d).
    pub fn setpoint(&self) -> SteadyPoint {
        self.op.setpoint.current
    }

    /// U of the last command sent, cal/(cm² s K) (U^d before the first).
    pub fn u_in_force(&self) -> f64 {
        self.op.last_sent_u
    }
}

/// Settings changed at run time (SIGHUP), handed to the real-time loop
/// through a wait-free queue; the loop takes `snapshot_every`, [`ControllerCore::reconfigure`]
/// the rest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reconfig {
    /// The control law (bounds, Q, ε).
    pub law: crate::core::control::BangBang<2, 1>,
    /// Ticks between periodic snapshots.
    pub snapshot_every: u64,
    /// U in open-loop mode.
    pub open_loop_u_cal_cm2_s_k: f64,
    /// Bounds of U (the upper one, the trip's U, unchanged: `ControllerSetup::check_reload`).
    pub u_bounds_cal_cm2_s_k: (f64, f64),
    /// The alarms' limits, deadbands, delays and priorities ([`Alarms::reconfigure`]).
    pub alarms: AlarmsSpec,
    /// The point of no return of the new lower bound of U.
    pub separatrix: Option<Separatrix>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::config::FilterSpec;
    use crate::core::model::cstr::CstrPhysical;
    use crate::core::protocol::{Key, MAX_DATAGRAM, encode_sample};

    const PLANT: ([u8; 4], u16) = ([127, 0, 0, 1], 9001);

    fn core(mode: ControlMode) -> ControllerCore {
        core_with(mode, &FilterSpec::default())
    }

    fn core_with(mode: ControlMode, spec: &FilterSpec) -> ControllerCore {
        let model = CstrPhysical::default().groups();
        let est = Estimator::new(spec, model, Vector2::zeros(), 0.1).unwrap();
        // The default bounds: u from 0 to 3.
        let law = crate::core::config::ControlSpec::default().law(&model);
        let s = CoreSettings {
            mode,
            plant: PLANT.into(),
            key: None,
            plausibility: Plausibility { temperature_min_k: 250.0, temperature_max_k: 800.0 },
            sample_timeout_ns: 500_000_000,
            plant_command_timeout_ns: 0,
            version: VersionSetting::V1,
            plant_fail_safe_after_ns: 0,
            max_consecutive_misses: 5,
            filter_recovery_samples: 3,
            filter_max_failures: 1,
            filter_failure_window_s: 60.0,
            fail_safe_u_cal_cm2_s_k: 1.5e-3,
            open_loop_u_cal_cm2_s_k: 5e-4,
            u_bounds_cal_cm2_s_k: (0.0, 1.5e-3),
            gate: None,
            alarms: AlarmsSpec::default(),
            separatrix: Separatrix::new(&model, 0.0),
            caution: None,
        };
        ControllerCore::new(s, est, law, model, 0)
    }

    /// A sample stamped `sent_unix_ns` (the plant's wall clock: a restarted plant's is later).
    fn dgram_at(seq: u64, t: f64, temp: f64, sent_unix_ns: u64) -> ([u8; MAX_DATAGRAM], usize) {
        let mut b = [0u8; MAX_DATAGRAM];
        let n = encode_sample(
            &Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns },
            None,
            &mut b,
        );
        (b, n)
    }

    fn dgram(seq: u64, t: f64, temp: f64) -> ([u8; MAX_DATAGRAM], usize) {
        dgram_at(seq, t, temp, 0)
    }

    /// A sample received at `now`, stamped by a plant whose wall clock reads `now` too.
    fn feed(c: &mut ControllerCore, seq: u64, t: f64, temp: f64, now: u64) -> Result<(), Reject> {
        let (b, n) = dgram_at(seq, t, temp, now);
        c.handle_datagram(&b[..n], PLANT.into(), now)
    }

    #[test]
    fn fail_safe_until_the_first_sample_then_normal_then_timeout() {
        let mut c = core(ControlMode::Filtered);
        let cmd = c.poll_command(MonoNs(1_000_000), UnixNs(0), 0);
        assert_eq!((cmd.mode, cmd.u_cal_cm2_s_k), (Mode::FailSafe, 1.5e-3));
        feed(&mut c, 0, 0.0, 440.0, 2_000_000).unwrap();
        let cmd = c.poll_command(MonoNs(2_000_000), UnixNs(0), 0);
        assert_eq!(cmd.mode, Mode::Normal);
        assert_eq!(cmd.reply_to, 0);
        // Too cold (x̂ below T^d once the estimate follows): least cooling, per Eq. (35).
        for k in 1..50 {
            feed(&mut c, k, k as f64 * 0.1, 440.0, 2_000_000 + k * 1_000_000).unwrap();
        }
        let cmd = c.poll_command(MonoNs(60_000_000), UnixNs(0), 0);
        assert_eq!((cmd.mode, cmd.u_cal_cm2_s_k, cmd.reply_to), (Mode::Normal, 0.0, 49));
        // 0.5 s without a sample: fail-safe, counted as one change.
        let cmd = c.poll_command(MonoNs(49 * 1_000_000 + 2_000_000 + 500_000_001), UnixNs(0), 0);
        assert_eq!(cmd.mode, Mode::FailSafe);
        assert_eq!(c.reasons().describe(), "no_samples");
        assert_eq!(c.counters().mode_changes, 2);
    }

    #[test]
    fn fail_safe_reasons_are_a_set_that_iterates_in_order_and_keeps_its_bits() {
        let mut r = FailSafeReasons::default();
        assert_eq!((r.is_empty(), r.describe()), (true, "none".to_string()));
        r.set(FailSafeReason::Filter, true);
        r.set(FailSafeReason::NoSamples, true);
        r.set(FailSafeReason::DeadlineMisses, true);
        r.set(FailSafeReason::DeadlineMisses, false);
        assert_eq!(
            r.iter().collect::<Vec<_>>(),
            [FailSafeReason::NoSamples, FailSafeReason::Filter]
        );
        assert_eq!(r.describe(), "no_samples+filter_failure");
        assert!(r.contains(FailSafeReason::Filter) && !r.contains(FailSafeReason::DeadlineMisses));
        assert_eq!(FailSafeReasons::from_bits(r.bits()), r);
        assert_eq!(FailSafeReasons::from_bits(0xf8), FailSafeReasons::default());
    }

    #[test]
    fn rejections_are_counted_by_reason_and_never_reach_the_filter() {
        let mut c = core(ControlMode::Filtered);
        feed(&mut c, 5, 0.5, 450.0, 1).unwrap();
        let before = c.estimate();
        let (b, n) = dgram(6, 0.6, 450.0);
        assert_eq!(
            c.handle_datagram(&b[..n], ([127, 0, 0, 2], 9001).into(), 2),
            Err(Reject::Source)
        );
        assert_eq!(c.handle_datagram(&b[..n - 1], PLANT.into(), 2), Err(Reject::Length));
        assert_eq!(feed(&mut c, 6, 0.6, f64::NAN, 2), Err(Reject::NonFinite));
        assert_eq!(feed(&mut c, 6, 0.6, 5000.0, 2), Err(Reject::Implausible));
        assert_eq!(feed(&mut c, 6, 0.6, -3.0, 2), Err(Reject::Implausible));
        assert_eq!(feed(&mut c, 5, 0.5, 450.0, 2), Err(Reject::Replay));
        assert_eq!(feed(&mut c, 4, 0.4, 450.0, 2), Err(Reject::Stale));
        assert_eq!(feed(&mut c, 4, 0.4, 450.0, 2), Err(Reject::Replay));
        assert_eq!(c.estimate(), before);
        let r = &c.counters().rejected;
        for (reason, n) in [
            (Reject::Source, 1),
            (Reject::Length, 1),
            (Reject::NonFinite, 1),
            (Reject::Implausible, 2),
            (Reject::Replay, 2),
            (Reject::Stale, 1),
        ] {
            assert_eq!(r.get(reason), n, "{reason:?}");
        }
        assert_eq!(c.counters().samples_ok, 1);
        feed(&mut c, 7, 0.7, 450.0, 3).unwrap();
        assert_eq!(c.counters().samples_ok, 2);
    }

    #[test]
    fn a_plant_restart_is_a_new_session() {
        let mut c = core(ControlMode::Filtered);
        for k in 0..100 {
            feed(&mut c, k, k as f64 * 0.1, 460.0, k).unwrap();
        }
        assert_eq!(c.counters().sessions, 1);
        // The plant restarts: seq and plant time from 0 again.
        feed(&mut c, 0, 0.0, 440.0, 200).unwrap();
        feed(&mut c, 1, 0.1, 440.0, 201).unwrap();
        assert_eq!(c.counters().sessions, 2);
        assert_eq!(c.last_sample().unwrap().seq, 1);
        // A late datagram of the old session is not applied to the new one: it jumps far
        // ahead of the new count. (One within 64 of the new count cannot be told from a new
        // sample by its sequence number; docs/SECURITY.md.)
        assert_eq!(feed(&mut c, 99, 9.9, 460.0, 202), Err(Reject::Replay));
        assert_eq!(feed(&mut c, 80, 8.0, 460.0, 203), Err(Reject::Replay));
        assert_eq!(c.last_sample().unwrap().seq, 1);
        // The new session goes on through the old range once it is past it.
        for k in 2..200 {
            feed(&mut c, k, k as f64 * 0.1, 460.0, 300 + k).unwrap();
        }
        assert_eq!(c.counters().sessions, 2);
    }

    /// The law's caution on the core, in simulated time: a session's first sample 20 K above
    /// T^d leaves the estimate (σ about 29 K) in doubt of its side, so the law's cooling is
    /// turned into heating where the same core without the caution cools at once; once the
    /// samples have said it, the law cools; a plant restart is a new session, whose start is
    /// in doubt again (the caution keeps no state of its own: it reads P).
    #[test]
    fn the_caution_heats_a_doubtful_start_and_again_after_a_plant_restart() {
        let spec: FilterSpec = crate::core::config::parse_json(
            "f.json",
            r#"{"form": "continuous-discrete", "initial_state": "desired",
                "p0": {"concentration_sd_mol_cm3": 2e-7, "temperature_sd_k": 35}, "r": 0.0204}"#,
        )
        .unwrap();
        let model = CstrPhysical::default().groups();
        let control = crate::core::config::ControlSpec {
            singular_epsilon: 0.002,
            caution: Some(crate::core::config::CautionSpec::default()),
            ..Default::default()
        };
        let mut c = core_with(ControlMode::Filtered, &spec);
        c.law.law = control.law(&model);
        let mut plain = c.clone();
        c.law.caution = control
            .caution
            .map(|k| Box::new(crate::core::caution::Caution::new(k.settings(100.0))));
        let first = |c: &mut ControllerCore, seq: u64, now: u64| {
            feed(c, seq, seq as f64 * 0.1, 480.91, now).unwrap();
            c.poll_command(MonoNs(now), UnixNs(now), 0).u_cal_cm2_s_k
        };
        assert_eq!(first(&mut plain, 0, 1_000), 1.5e-3, "certainty-equivalent: cool");
        assert_eq!(first(&mut c, 0, 1_000), 0.0, "in doubt: heat");
        assert_eq!(c.counters().caution.turned, 1);
        let mut u = f64::NAN;
        for k in 1..100 {
            u = first(&mut c, k, 1_000 + k * 100_000_000);
        }
        assert_eq!(u, 1.5e-3, "the samples say hot: the law's cooling");
        let turned = c.counters().caution.turned;
        // The plant starts over: the estimate from its prior, in doubt again.
        assert_eq!(first(&mut c, 0, 20_000_000_000), 0.0);
        assert_eq!(c.counters().sessions, 2);
        assert_eq!(c.counters().caution.turned, turned + 1);
    }

    #[test]
    fn each_entry_into_a_fail_safe_reason_is_counted_once() {
        let mut c = core(ControlMode::Filtered);
        let entries = |c: &ControllerCore| c.counters().fail_safe_entries;
        // The start holds no_samples: one entry, however many ticks it lasts.
        c.poll_command(MonoNs(1), UnixNs(0), 0);
        c.poll_command(MonoNs(2), UnixNs(0), 0);
        assert_eq!(entries(&c), [1, 0, 0]);
        feed(&mut c, 0, 0.0, 460.0, 3).unwrap();
        c.poll_command(MonoNs(4), UnixNs(0), 0);
        // Deadline misses in a row, twice, with a good tick between.
        for k in 0..2 {
            c.poll_command(MonoNs(5 + 3 * k), UnixNs(0), 5);
            c.poll_command(MonoNs(6 + 3 * k), UnixNs(0), 5);
            c.poll_command(MonoNs(7 + 3 * k), UnixNs(0), 0);
        }
        let i = FailSafeReason::ALL.iter().position(|r| *r == FailSafeReason::DeadlineMisses);
        let mut want = [1, 0, 0];
        want[i.unwrap()] += 2;
        assert_eq!(entries(&c), want);
    }

    #[test]
    fn deadline_misses_and_filter_failures_go_fail_safe_and_recover() {
        let mut c = core(ControlMode::Filtered);
        feed(&mut c, 0, 0.0, 460.0, 0).unwrap();
        assert_eq!(c.poll_command(MonoNs(1), UnixNs(0), 4).mode, Mode::Normal);
        assert_eq!(c.poll_command(MonoNs(2), UnixNs(0), 5).mode, Mode::FailSafe);
        assert_eq!(c.reasons().describe(), "deadline_misses");
        assert_eq!(c.poll_command(MonoNs(3), UnixNs(0), 0).mode, Mode::Normal);
        // A gap the filter cannot bridge (> max_gap_s = 60 s) is a filter failure. (10 ms
        // later: a plant could have run that far by then, so it is not implausible.)
        let ms = 1_000_000;
        feed(&mut c, 1, 100.0, 460.0, 10 * ms).unwrap();
        assert_eq!(c.counters().filter_failures, 1);
        assert_eq!(c.poll_command(MonoNs(10 * ms + 1), UnixNs(0), 0).mode, Mode::FailSafe);
        for k in 2..5 {
            feed(&mut c, k, 100.0 + k as f64 * 0.1, 460.0, 10 * ms + k).unwrap();
        }
        assert_eq!(c.poll_command(MonoNs(11 * ms), UnixNs(0), 0).mode, Mode::Normal);
        assert!(c.estimate().x.iter().all(|v| v.is_finite()));
    }

    /// After a stall the plant sends its queued samples in a burst, and the command sent at
    /// the end of the stall reaches it only after them: every sample before the switch is
    /// integrated with the old U, not only the first: integrating the rest with the new U
    /// puts the filter's input off for the whole burst, which a filter with a faded P does
    /// not recover from (docs/ESTIMATOR.md, "Catch-up after a stall").
    #[test]
    fn a_switch_after_queued_samples_applies_to_all_samples_before_it() {
        let ms = 1_000_000u64;
        let mut c = core(ControlMode::OpenLoop);
        // Plant time runs at 100 plant seconds per wall second: a sample every 1 ms of wall
        // time, stamped with its send time (the core's plant-clock anchor).
        let dgram_at = |seq: u64, unix_ns: u64| {
            let mut b = [0u8; MAX_DATAGRAM];
            let t = seq as f64 * 0.1;
            let n = encode_sample(
                &Sample { seq, plant_time_s: t, temperature_k: 460.0, sent_unix_ns: unix_ns },
                None,
                &mut b,
            );
            (b, n)
        };
        let unix0 = 1_000_000_000 * ms;
        for k in 0..100u64 {
            let (b, n) = dgram_at(k, unix0 + k * ms);
            c.handle_datagram(&b[..n], PLANT.into(), k * ms).unwrap();
            c.poll_command(MonoNs(k * ms), UnixNs(unix0 + k * ms), 0);
        }
        let before = c.counters().u_integral;
        // The stall: the last sample (seq 99) was sent at unix0 + 99 ms; the command of the
        // late tick leaves 10 ms later, so it takes effect 1 s of plant time after 9.9 s. It
        // changes U: open loop held 5e-4, and the late tick's misses send it fail-safe (1.5e-3).
        let cmd = c.poll_command(MonoNs(109 * ms), UnixNs(unix0 + 109 * ms), 5);
        assert_eq!((cmd.mode, cmd.u_cal_cm2_s_k), (Mode::FailSafe, 1.5e-3));
        for k in 100..=110u64 {
            let (b, n) = dgram_at(k, unix0 + k * ms);
            c.handle_datagram(&b[..n], PLANT.into(), 110 * ms).unwrap();
        }
        // 9.9 → 11.0 s: 5e-4 until the switch at 10.9 s, 1.5e-3 after.
        let got = c.counters().u_integral - before;
        let want = 5e-4 * 1.0 + 1.5e-3 * 0.1;
        assert!((got - want).abs() < 1e-12, "∫U dt over the burst {got:e}, want {want:e}");
    }

    /// A restarted plant applies its start-up U until a command of the new session reaches
    /// it. Version 1 took the U it last sent to the old plant to be in force: with samples of
    /// the new session queued before the first command answering them (the controller late
    /// at the restart), the filter integrated them with the old session's U.
    #[test]
    fn a_new_session_starts_from_the_plants_start_up_u_not_the_old_sessions() {
        let ms = 1_000_000u64;
        let mut c = core(ControlMode::OpenLoop);
        for k in 0..100u64 {
            feed(&mut c, k, k as f64 * 0.1, 460.0, k * ms).unwrap();
            c.poll_command(MonoNs(k * ms), UnixNs(k * ms), 0);
        }
        // The old session's last command: fail-safe on deadline misses, not U^d.
        let cmd = c.poll_command(MonoNs(100 * ms), UnixNs(100 * ms), 5);
        assert_eq!(cmd.u_cal_cm2_s_k, 1.5e-3);
        // The plant restarts; three of its samples arrive before the next command.
        for k in 0..3u64 {
            feed(&mut c, k, k as f64 * 0.1, 460.0, 200 * ms + k * ms).unwrap();
        }
        assert_eq!(c.counters().sessions, 2);
        // The session's figures: 0 → 0.2 s at the start-up U^d (5e-4), not at 1.5e-3.
        let got = c.counters().u_integral;
        assert!((got - 5e-4 * 0.2).abs() < 1e-15, "∫U dt {got:e}");
    }

    /// A stall of the controller longer than the plant's command timeout: the plant applied
    /// its own fail-safe U meanwhile, unseen by the filter. The next sample restarts P from
    /// P(0) around the estimate (counted once per gap); gaps within the timeout change
    /// nothing. Without the restart the paper's filter (no monitor, P faded) stays off the
    /// plant for good (docs/ESTIMATOR.md, "A stall longer than the plant's command timeout").
    #[test]
    fn a_command_gap_beyond_the_plants_timeout_restarts_the_covariance() {
        let ms = 1_000_000;
        let run = |timeout_ns: u64| {
            let mut c = core(ControlMode::Filtered);
            c.s.plant_command_timeout_ns = timeout_ns;
            let mut now = 0;
            for k in 0..3000u64 {
                now = k * ms;
                feed(&mut c, k, k as f64 * 0.1, 460.91, now).unwrap();
                c.poll_command(MonoNs(now), UnixNs(0), 0);
            }
            let faded = c.estimate().p_diag[1];
            // The stall: 80 ms without a command, then the queued samples.
            now += 80 * ms;
            c.poll_command(MonoNs(now), UnixNs(0), 0);
            feed(&mut c, 3000, 300.0, 460.91, now).unwrap();
            (c.counters().command_gaps, faded, c.estimate().p_diag[1])
        };
        let (gaps, faded, after) = run(50 * ms);
        assert_eq!(gaps, 1);
        assert!(after > 100.0 * faded, "P22 {faded:e} → {after:e}: restarted");
        let (gaps, faded, after) = run(100 * ms);
        assert_eq!(gaps, 0, "80 ms is within a 100 ms timeout");
        assert!(after <= faded * 1.01, "P22 {faded:e} → {after:e}: untouched");
        assert_eq!(run(0).0, 0, "0: the timeout is not known, nothing is assumed");
    }

    /// A plant stamping its monotonic clock (issue 22.1): its stamps are far from the
    /// controller's wall clock, so a delay taken from them puts the first switch days ahead,
    /// where it stayed pending and every later change of U was integrated as the U before it.
    /// The stamps are refused (counted) and the receipts give the timing: each interval is
    /// integrated with the U of the command sent at its start.
    #[test]
    fn a_pending_switch_never_blocks_the_later_ones() {
        let ms = 1_000_000u64;
        let unix0 = 1_700_000_000_000_000_000u64;
        let mut c = core(ControlMode::Unfiltered);
        let mut want = 0.0;
        let mut last_u = None;
        for k in 0..100u64 {
            let mut b = [0u8; MAX_DATAGRAM];
            let s = Sample {
                seq: k,
                plant_time_s: k as f64 * 0.1,
                temperature_k: if k % 2 == 0 { 470.0 } else { 450.0 },
                sent_unix_ns: k * ms,
            };
            let n = encode_sample(&s, None, &mut b);
            c.handle_datagram(&b[..n], PLANT.into(), k * ms).unwrap();
            if let Some(u) = last_u {
                want += u * 0.1;
            }
            let cmd = c.poll_command(MonoNs(k * ms), UnixNs(unix0 + k * ms), 0);
            last_u = Some(cmd.u_cal_cm2_s_k);
        }
        assert_eq!(c.counters().u_changes, 100, "the law changes U at every sample");
        let got = c.counters().u_integral;
        assert!((got - want).abs() < 1e-12, "∫U dt {got:e}, want {want:e}");
        assert_eq!(c.counters().implausible_stamps, 100);
    }

    /// A switch estimated beyond the plant time its later commands reach the plant at is
    /// pulled back to that: the plant applies commands in order.
    #[test]
    fn a_pending_switch_is_bounded_by_the_arrival_of_the_next_command() {
        let mut t = InputTimeline::new();
        t.switch_to(2.0, Some(1e9));
        t.bound_pending(Some(5.0));
        t.bound_pending(Some(7.0));
        assert_eq!(t.interval_until(6.0), (1.0, 5.0));
        assert_eq!(t.interval_until(7.0), (2.0, f64::NEG_INFINITY));
    }

    #[test]
    fn the_innovation_gate_refuses_jumps_and_restarts_a_lost_filter() {
        let mut c = core(ControlMode::Filtered);
        // σ = 50 K (error model I), χ²₁ at 99.9 %.
        let r = (50.0_f64 / 350.0).powi(2);
        c.s.gate = Some(InnovationGate { r, threshold: 10.83, max_consecutive: 5 });
        for k in 0..2000 {
            feed(&mut c, k, k as f64 * 0.1, 460.91, k).unwrap();
        }
        let before = c.estimate();
        // 300 K above, with P small after 200 s: NIS ≈ 36 → refused, counted, the estimate
        // untouched.
        assert_eq!(feed(&mut c, 2000, 200.0, 760.0, 2000), Err(Reject::Innovation));
        assert_eq!(c.estimate(), before);
        assert_eq!(c.counters().rejected.get(Reject::Innovation), 1);
        // Ordinary noise passes.
        feed(&mut c, 2001, 200.1, 480.0, 2001).unwrap();
        // A plant really elsewhere: after 5 refusals in a row the filter restarts, and the
        // loop is fail-safe while it recovers.
        for k in 2002..2007 {
            assert_eq!(feed(&mut c, k, k as f64 * 0.1, 700.0, k), Err(Reject::Innovation));
        }
        assert_eq!(c.counters().gate_restarts, 1);
        assert_eq!(c.poll_command(MonoNs(2010), UnixNs(0), 0).mode, Mode::FailSafe);
        assert!(
            feed(&mut c, 2007, 200.7, 700.0, 2011).is_ok(),
            "the restarted filter's P(0) widens the gate"
        );
    }

    /// A filter that has left the truth, with a P that claims it knows better, refuses the
    /// truth at its gate. With the plant's noise one sample in a few still passes, so the
    /// gate's own restart (`max_consecutive` refusals in a row) never comes; the refusals in
    /// the consistency window do: P is inflated, the gate opens, the estimate comes back.
    #[test]
    fn a_gate_that_locks_the_truth_out_is_a_diverged_filter() {
        let sd_k = 5.0;
        let spec = FilterSpec {
            p0: crate::core::config::P0Spec::Matrix(vec![vec![1e-8, 0.0], vec![0.0, 1e-8]]),
            consistency: Some(crate::core::config::ConsistencySpec {
                measurement_sd_k: Some(sd_k),
                inflate_p: Some(crate::core::config::P0Spec::Matrix(vec![
                    vec![1e-3, 0.0],
                    vec![0.0, 1.0],
                ])),
                ..Default::default()
            }),
            ..FilterSpec::default()
        };
        let model = CstrPhysical::default().groups();
        let run = |spec: &FilterSpec| {
            let mut c = core_with(ControlMode::OpenLoop, spec);
            // σ = 5 K, χ²₁ at 99.9 %: |r| ≤ 16.5 K passes, and 20 in a row restart.
            let r = (sd_k / 350.0).powi(2);
            c.s.gate = Some(InnovationGate { r, threshold: 10.83, max_consecutive: 20 });
            // The estimate starts at T^d = 460.91 K and holds it (P tiny); the plant is 20 K
            // hotter, and every tenth sample scatters to within the gate.
            for k in 0..1200u64 {
                let temp = if k % 10 == 9 { 470.91 } else { 480.91 };
                let _ = feed(&mut c, k, k as f64 * 0.1, temp, k);
            }
            c
        };
        let t_hat = |c: &ControllerCore| model.temperature(c.estimate().x[1]);
        let locked = run(&FilterSpec { consistency: None, ..spec.clone() });
        assert_eq!(locked.counters().gate_restarts, 0, "never 20 refusals in a row");
        assert!(t_hat(&locked) < 465.0, "without the monitor it stays out: {}", t_hat(&locked));
        let c = run(&spec);
        let k = c.counters();
        assert!(k.consistency_inflations >= 1 && k.filter_failures == 0, "{k:?}");
        // More than half the way to the plant (480.91 K) after 2 min, where it had not moved.
        assert!(t_hat(&c) > 470.91, "with it the estimate comes back: {}", t_hat(&c));
        assert!(
            k.rejected.get(Reject::Innovation)
                < locked.counters().rejected.get(Reject::Innovation) / 2,
            "and the gate opens: {k:?}"
        );
    }

    /// Samples alternating 470 K / 450 K every 0.1 s (the unfiltered law asks for a change at
    /// every sample), one poll per sample: (plant time, U) of each command.
    fn alternate(c: &mut ControllerCore, n: u64) -> Vec<(f64, f64)> {
        (0..n)
            .map(|k| {
                let t = k as f64 * 0.1;
                feed(c, k, t, if k % 2 == 0 { 470.0 } else { 450.0 }, k * 100_000_000).unwrap();
                (t, c.poll_command(MonoNs(k * 100_000_000 + 1), UnixNs(0), 0).u_cal_cm2_s_k)
            })
            .collect()
    }

    fn changes(cmds: &[(f64, f64)]) -> Vec<f64> {
        let mut prev = 5e-4; // U^d, the plant's U before any command
        let mut at = Vec::new();
        for &(t, u) in cmds {
            if u != prev {
                at.push(t);
            }
            prev = u;
        }
        at
    }

    #[test]
    fn the_core_honours_the_minimum_dwell() {
        let mut c = core(ControlMode::Unfiltered);
        let paper = changes(&alternate(&mut c, 100));
        assert_eq!(paper.len(), 100, "the paper's law changes U at every sample");
        assert_eq!(c.counters().u_changes, 100);
        let mut c = core(ControlMode::Unfiltered);
        c.law.law.limits.min_dwell_s = 1.0;
        let at = changes(&alternate(&mut c, 100));
        assert!(at.len() >= 9, "{at:?}");
        for w in at.windows(2) {
            assert!(w[1] - w[0] >= 1.0 - 1e-9, "changes at {at:?}");
        }
        assert_eq!(c.counters().u_changes as usize, at.len());
        assert_eq!(c.counters().actuator.moves as usize, at.len());
        assert!(c.counters().actuator.dwell_holds > 0);
    }

    #[test]
    fn the_core_honours_the_rate_limit() {
        let mut c = core(ControlMode::Unfiltered);
        // 1e-3 cal/(cm² s K) per s: at most 1e-4 per 0.1 s sample.
        c.law.law.limits.rate_per_s = c.model.u_of(1e-3);
        let cmds = alternate(&mut c, 100);
        let mut prev = (0.0, 5e-4);
        for &(t, u) in &cmds {
            assert!((u - prev.1).abs() <= 1e-3 * (t - prev.0) + 1e-15, "{prev:?} → ({t}, {u})");
            prev = (t, u);
        }
        assert!(c.counters().actuator.rate_limited > 0);
        let mut c = core(ControlMode::Unfiltered);
        c.law.law.limits.rate_per_s = c.model.u_of(1e-3);
        // A steady request is reached: too hot throughout → U ramps to U* and stays.
        for k in 0..30 {
            feed(&mut c, k, k as f64 * 0.1, 470.0, k).unwrap();
            c.poll_command(MonoNs(k), UnixNs(0), 0);
        }
        assert_eq!(c.poll_command(MonoNs(31), UnixNs(0), 0).u_cal_cm2_s_k, 1.5e-3);
    }

    #[test]
    fn the_law_figures_are_time_averages() {
        let mut c = core(ControlMode::Unfiltered);
        // Before two samples there is no time to average over: null in the stats report
        // (which must read back: `hil` reads the controller's stats file).
        let r = crate::runtime::controller::stats::LawReport::from(c.counters().law_figures());
        assert_eq!(r, Default::default());
        let json = serde_json::to_string(&r).unwrap();
        assert_eq!(
            serde_json::from_str::<crate::runtime::controller::stats::LawReport>(&json).unwrap(),
            r
        );
        c.law.law.singular_epsilon = f64::INFINITY;
        // Always singular: U = U^d all the time.
        alternate(&mut c, 101);
        let f = c.counters().law_figures();
        assert!((c.counters().law_time_s - 10.0).abs() < 1e-9);
        assert!((f.mean_u_cal_cm2_s_k - 5e-4).abs() < 1e-15, "{f:?}");
        assert!((f.singular_time_fraction - 1.0).abs() < 1e-12, "{f:?}");
        assert_eq!(f.u_changes_per_minute, 0.0);
        let mut c = core(ControlMode::Unfiltered);
        alternate(&mut c, 101);
        let f = c.counters().law_figures();
        // 0 and 1.5e-3 in turn, each for half the time; 101 changes in 10 s.
        assert!((f.mean_u_cal_cm2_s_k - 7.5e-4).abs() < 1e-12, "{f:?}");
        assert_eq!(f.singular_time_fraction, 0.0);
        assert!((f.u_changes_per_minute - 606.0).abs() < 1e-9, "{f:?}");
        let r = crate::runtime::controller::stats::LawReport::from(f);
        assert_eq!(r.singular_time_fraction, Some(0.0));
        assert_eq!(r.u_changes_per_minute, Some(f.u_changes_per_minute));
    }

    fn op(c: &mut ControllerCore, id: u64, req: crate::core::operator::Request) {
        let limits = crate::core::operator::OperatorLimits {
            setpoint_min_k: 400.0,
            setpoint_max_k: 520.0,
            max_ramp_k_per_min: 600.0,
            u_bounds_cal_cm2_s_k: (0.0, 1.5e-3),
            clearances: Default::default(),
        };
        let m = *c.model();
        let cmd = crate::core::operator::validate(req, &m, &limits, id).unwrap();
        c.operate(&cmd, MonoNs(0));
    }

    #[test]
    fn a_set_point_moves_the_laws_desired_state_and_input_to_its_steady_state() {
        use crate::core::operator::{Request, steady_state_at};
        let mut c = core(ControlMode::Filtered);
        let design = c.law.law;
        feed(&mut c, 0, 0.0, 460.91, 0).unwrap();
        op(&mut c, 1, Request::Setpoint { temperature_k: 450.0, ramp_k_per_min: None });
        let p = steady_state_at(c.model(), 450.0).unwrap();
        assert_eq!((c.law.law.x_desired, c.law.law.u_desired[0]), (p.x, p.u));
        assert_eq!(
            (c.law.law.q, c.law.law.lower, c.law.law.upper),
            (design.q, design.lower, design.upper)
        );
        let v = c.operator_view();
        assert_eq!(
            (v.setpoint.target_k, v.setpoint.current_k, v.setpoint.ramp_k_per_min),
            (450.0, 450.0, 0.0)
        );
        assert_eq!((v.last_applied_id, v.applied), (1, 1));
        assert_eq!(v.setpoint.u_d_cal_cm2_s_k, p.u_cal_cm2_s_k);
        // A SIGHUP's law keeps the operator's set point.
        let r = Reconfig {
            law: design,
            snapshot_every: 1,
            open_loop_u_cal_cm2_s_k: 5e-4,
            u_bounds_cal_cm2_s_k: (0.0, 1.5e-3),
            alarms: AlarmsSpec::default(),
            separatrix: None,
        };
        c.reconfigure(&r);
        assert_eq!(c.law.law.x_desired, p.x);
        // At 460.91 K the estimate is now 10.91 K above x^d: most cooling.
        feed(&mut c, 1, 0.1, 460.91, 1).unwrap();
        assert_eq!(c.poll_command(MonoNs(2), UnixNs(0), 0).u_cal_cm2_s_k, 1.5e-3);
    }

    #[test]
    fn a_ramp_moves_the_set_point_at_its_rate_in_plant_time_through_steady_states() {
        use crate::core::model::Model;
        use crate::core::operator::Request;
        let mut c = core(ControlMode::Filtered);
        feed(&mut c, 0, 10.0, 460.91, 0).unwrap();
        // 6 K/min = 0.01 K per 0.1 s sample.
        op(&mut c, 1, Request::Setpoint { temperature_k: 450.0, ramp_k_per_min: Some(6.0) });
        assert_eq!(c.operator_view().setpoint.current_k, 460.91, "moves from the next sample");
        for k in 1..=100u64 {
            feed(&mut c, k, 10.0 + k as f64 * 0.1, 460.91, k).unwrap();
            let v = c.operator_view().setpoint;
            let want = 460.91 - 0.01 * k as f64;
            assert!((v.current_k - want).abs() < 1e-9, "sample {k}: {} vs {want}", v.current_k);
            assert_eq!((v.target_k, v.ramp_k_per_min), (450.0, 6.0));
            // x^d and u^d a steady state of the model, at each step.
            let (x, u) = (c.law.law.x_desired, c.law.law.u_desired);
            let f = c.model().drift(&x) + c.model().input_matrix(&x) * u;
            assert!(f.norm() < 1e-12, "{f:?}");
        }
        // 10.91 K at 6 K/min: 109.1 s; the last step lands on the target exactly.
        for k in 101..=1100u64 {
            feed(&mut c, k, 10.0 + k as f64 * 0.1, 460.91, k).unwrap();
        }
        let v = c.operator_view().setpoint;
        assert_eq!((v.current_k, v.ramp_k_per_min), (450.0, 0.0));
    }

    #[test]
    fn a_manual_u_is_sent_and_integrated_by_the_filter_and_fail_safe_overrides_it() {
        use crate::core::operator::Request;
        let mut c = core(ControlMode::Filtered);
        feed(&mut c, 0, 0.0, 460.91, 0).unwrap();
        op(&mut c, 1, Request::Manual { u_cal_cm2_s_k: 2e-4 });
        assert_eq!(c.operator_view().authority, Authority::Manual);
        let before = c.counters().u_integral;
        for k in 1..=10u64 {
            assert_eq!(c.poll_command(MonoNs(k), UnixNs(0), 0).u_cal_cm2_s_k, 2e-4);
            feed(&mut c, k, k as f64 * 0.1, 480.0, k).unwrap();
        }
        // The filter's input (and the law's accounting) is the U sent: 1 s of 2e-4.
        assert!((c.counters().u_integral - before - 2e-4).abs() < 1e-15);
        // Deadline misses: fail-safe, manual or not; then manual again.
        assert_eq!(c.poll_command(MonoNs(20), UnixNs(0), 5).u_cal_cm2_s_k, 1.5e-3);
        assert_eq!(c.poll_command(MonoNs(21), UnixNs(0), 0).u_cal_cm2_s_k, 2e-4);
        // Outside the bounds a manual U is refused before it reaches the core.
        let l = crate::core::operator::OperatorLimits {
            setpoint_min_k: 400.0,
            setpoint_max_k: 520.0,
            max_ramp_k_per_min: 60.0,
            u_bounds_cal_cm2_s_k: (0.0, 1.5e-3),
            clearances: Default::default(),
        };
        assert!(
            crate::core::operator::validate(
                Request::Manual { u_cal_cm2_s_k: 2e-3 },
                c.model(),
                &l,
                2
            )
            .is_err()
        );
    }

    /// Bumpless transfer: at `auto` U stays what it was, and the law's first change comes no
    /// sooner than its dwell after the instant of `auto`.
    #[test]
    fn auto_is_bumpless_no_change_at_the_instant_and_none_before_the_dwell() {
        use crate::core::operator::Request;
        let mut c = core(ControlMode::Unfiltered);
        c.law.law.limits.min_dwell_s = 2.0;
        // The unfiltered law asks for 0 or 1.5e-3 at every sample (470 K / 450 K in turn).
        let temp = |k: u64| if k % 2 == 0 { 470.0 } else { 450.0 };
        let mut k = 0u64;
        let step = |c: &mut ControllerCore, k: &mut u64| {
            feed(c, *k, *k as f64 * 0.1, temp(*k), *k).unwrap();
            let u = c.poll_command(MonoNs(*k), UnixNs(0), 0).u_cal_cm2_s_k;
            *k += 1;
            u
        };
        for _ in 0..30 {
            step(&mut c, &mut k);
        }
        // 6e-4 / U^d · U^d is not 6e-4 to the ulp: what is sent after auto must be.
        op(&mut c, 1, Request::Manual { u_cal_cm2_s_k: 6e-4 });
        for _ in 0..30 {
            assert_eq!(step(&mut c, &mut k), 6e-4);
        }
        let auto_at_s = c.last_sample().unwrap().plant_time_s;
        op(&mut c, 2, Request::Auto);
        assert_eq!(c.operator_view().authority, Authority::Auto);
        // The instant of auto: the next command, before any new sample, is the U in force.
        assert_eq!(c.poll_command(MonoNs(k), UnixNs(0), 0).u_cal_cm2_s_k, 6e-4);
        let mut first_change = None;
        for _ in 0..60 {
            let t = k as f64 * 0.1;
            let u = step(&mut c, &mut k);
            if u != 6e-4 && first_change.is_none() {
                first_change = Some(t);
            }
        }
        let at = first_change.expect("the law takes over");
        assert!(at - auto_at_s >= 2.0 - 1e-9, "first change {at} s, auto at {auto_at_s} s");
        assert!(at - auto_at_s < 2.2, "and once the dwell is over: {at} s");
    }

    #[test]
    fn an_operators_filter_reset_restarts_the_covariance_around_the_estimate_and_is_counted() {
        use crate::core::operator::Request;
        let mut c = core(ControlMode::Filtered);
        for k in 0..2000 {
            feed(&mut c, k, k as f64 * 0.1, 460.91, k).unwrap();
        }
        let before = c.estimate();
        op(&mut c, 1, Request::ResetFilter);
        let after = c.estimate();
        assert_eq!(after.x, before.x);
        assert!(after.p_diag[1] > 100.0 * before.p_diag[1], "{before:?} → {after:?}");
        assert_eq!(c.operator_view().filter_resets, 1);
        op(&mut c, 2, Request::Ack);
        assert_eq!((c.operator_view().applied, c.operator_view().last_applied_id), (2, 2));
    }

    /// A SIGHUP's alarm limits reach the core's alarms (the loop and replay both call
    /// `reconfigure`): a trip limit lowered below the temperature in force trips the reactor
    /// after its on-delay.
    #[test]
    fn a_reconfiguration_moves_the_alarms_limits() {
        use crate::core::alarms::AlarmId;
        let mut c = core(ControlMode::OpenLoop);
        let on = AlarmsSpec { enabled: true, ..AlarmsSpec::default() };
        c.alarms = Alarms::new(&on);
        let ms = 1_000_000;
        for k in 0..100u64 {
            feed(&mut c, k, k as f64 * 0.1, 470.0, k * ms).unwrap();
            c.poll_command(MonoNs(k * ms + 1), UnixNs(0), 0);
        }
        assert!(!c.tripped());
        let mut lower = on;
        lower.estimate_high_high.limit_k = 465.0;
        lower.estimate_high.limit_k = 462.0;
        let r = Reconfig {
            law: c.law.law,
            snapshot_every: 1,
            open_loop_u_cal_cm2_s_k: c.s.open_loop_u_cal_cm2_s_k,
            u_bounds_cal_cm2_s_k: c.s.u_bounds_cal_cm2_s_k,
            alarms: lower,
            separatrix: c.s.separatrix,
        };
        c.reconfigure(&r);
        assert_eq!(c.alarms().0.get(AlarmId::EstimateHighHigh).limit_k, 465.0);
        for k in 100..140u64 {
            feed(&mut c, k, k as f64 * 0.1, 470.0, k * ms).unwrap();
            c.poll_command(MonoNs(k * ms + 1), UnixNs(0), 0);
        }
        assert!(c.tripped(), "T̂ {}", c.model.temperature(c.estimate().x[1]));
    }

    /// The trip comes before everything: the open-loop U, a fail-safe U configured below the
    /// most cooling, and the law; it holds the upper bound of U (as reconfigured) until an
    /// acknowledgement with the temperature clear, then the command is what it was before.
    #[test]
    fn the_trip_forces_the_upper_bound_of_u_over_open_loop_and_fail_safe_until_released() {
        let mut c = core(ControlMode::OpenLoop);
        c.s.fail_safe_u_cal_cm2_s_k = 5e-4;
        c.alarms = Alarms::new(&AlarmsSpec { enabled: true, ..AlarmsSpec::default() });
        let ms = 1_000_000;
        let mut k = 0u64;
        let run = |c: &mut ControllerCore, k: &mut u64, temp: f64, n: u64| {
            let mut cmd = None;
            for _ in 0..n {
                feed(c, *k, *k as f64 * 0.1, temp, *k * ms).unwrap();
                cmd = Some(c.poll_command(MonoNs(*k * ms + 1), UnixNs(0), 0));
                *k += 1;
            }
            cmd.unwrap()
        };
        let cmd = run(&mut c, &mut k, 460.0, 50);
        assert_eq!((cmd.mode, cmd.u_cal_cm2_s_k), (Mode::Normal, 5e-4), "open loop at U^d");
        // Hot: the estimate follows the measurement above 480 K, and the trip holds U*.
        let cmd = run(&mut c, &mut k, 520.0, 300);
        assert!(c.tripped(), "T̂ {}", c.model.temperature(c.estimate().x[1]));
        assert_eq!((cmd.mode, cmd.u_cal_cm2_s_k), (Mode::FailSafe, 1.5e-3));
        // Fail-safe (deadline misses) with its U below the most cooling: still U*.
        let cmd = c.poll_command(MonoNs(k * ms + 2), UnixNs(0), 10);
        assert_eq!((c.reasons().is_empty(), cmd.u_cal_cm2_s_k), (false, 1.5e-3));
        // An ack while hot does not release it; nor does the temperature coming back alone.
        c.acknowledge(MonoNs(k * ms + 3));
        let cmd = run(&mut c, &mut k, 460.0, 600);
        assert!(c.tripped());
        assert_eq!(cmd.u_cal_cm2_s_k, 1.5e-3);
        // The trip's U is fixed for the run: a reconfiguration that lowers the upper bound of U
        // (which a reload refuses before it gets here) leaves it at the most cooling.
        let mut r = Reconfig {
            law: c.law.law,
            snapshot_every: 1,
            open_loop_u_cal_cm2_s_k: c.s.open_loop_u_cal_cm2_s_k,
            u_bounds_cal_cm2_s_k: (0.0, 0.0),
            alarms: AlarmsSpec { enabled: true, ..AlarmsSpec::default() },
            separatrix: c.s.separatrix,
        };
        c.reconfigure(&r);
        assert_eq!(run(&mut c, &mut k, 460.0, 1).u_cal_cm2_s_k, 1.5e-3);
        assert_eq!(c.safe_state_u(), (1.5e-3, 5e-4));
        r.u_bounds_cal_cm2_s_k = (0.0, 1.5e-3);
        c.reconfigure(&r);
        // Acknowledged clear: released, open loop again.
        assert!(c.acknowledge(MonoNs(k * ms + 4)) >= 1);
        assert!(!c.tripped());
        assert_eq!(c.alarms().1, Some(k * ms + 4));
        let cmd = run(&mut c, &mut k, 460.0, 1);
        assert_eq!((cmd.mode, cmd.u_cal_cm2_s_k), (Mode::Normal, 5e-4));
    }

    #[test]
    fn the_unfiltered_law_switches_on_the_raw_measurement() {
        let mut c = core(ControlMode::Unfiltered);
        feed(&mut c, 0, 0.0, 470.0, 0).unwrap();
        assert_eq!(
            c.poll_command(MonoNs(1), UnixNs(0), 0).u_cal_cm2_s_k,
            1.5e-3,
            "too hot → most cooling"
        );
        feed(&mut c, 1, 0.1, 450.0, 2).unwrap();
        assert_eq!(
            c.poll_command(MonoNs(3), UnixNs(0), 0).u_cal_cm2_s_k,
            0.0,
            "too cold → no cooling"
        );
    }
    /// Issue 22, point 2: with a key, a captured first sample of an earlier session, sent
    /// again, opened a new session and restarted the filter. Its send stamp is older than the
    /// newest accepted: refused as `old_session`, and nothing of the live session changes. A
    /// genuine restart (a later stamp) still opens one.
    #[test]
    fn a_replayed_session_start_is_refused_and_a_genuine_restart_is_not() {
        let mut c = core(ControlMode::Filtered);
        let key = Key::new(b"an operator's 32-byte secret key").unwrap();
        c.s.key = Some(key.clone());
        let sealed = |seq: u64, t: f64, temp: f64, stamp: u64| {
            let mut b = [0u8; MAX_DATAGRAM];
            let s = Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns: stamp };
            let n = encode_sample(&s, Some(&key), &mut b);
            b[..n].to_vec()
        };
        let first = sealed(3, 0.3, 440.0, 1_000);
        c.handle_datagram(&first, PLANT.into(), 0).unwrap();
        for k in 4..100 {
            c.handle_datagram(&sealed(k, k as f64 * 0.1, 460.0, 1_000 + k), PLANT.into(), k)
                .unwrap();
        }
        let (est, last) = (c.estimate(), c.last_sample());
        assert_eq!(c.handle_datagram(&first, PLANT.into(), 100), Err(Reject::OldSession));
        assert_eq!(c.counters().rejected.get(Reject::OldSession), 1);
        assert_eq!((c.counters().sessions, c.estimate(), c.last_sample()), (1, est, last));
        // The live stream goes on as before, not refused as stragglers.
        c.handle_datagram(&sealed(100, 10.0, 460.0, 1_100), PLANT.into(), 101).unwrap();
        // A restarted plant: seq and plant time from 0, its clock later.
        c.handle_datagram(&sealed(0, 0.0, 440.0, 5_000), PLANT.into(), 200).unwrap();
        assert_eq!(c.counters().sessions, 2);
        // A clock that stepped back: refused, counted, and the session in force goes on.
        for k in 1..100 {
            c.handle_datagram(&sealed(k, k as f64 * 0.1, 460.0, 5_000 + k), PLANT.into(), 200 + k)
                .unwrap();
        }
        assert_eq!(
            c.handle_datagram(&sealed(0, 0.0, 440.0, 10), PLANT.into(), 400),
            Err(Reject::OldSession)
        );
        assert_eq!(c.counters().sessions, 2);
    }

    /// Issue 22, point 6: one sample at plant time 1e300 left the law's figures wrong for the
    /// life of the process (mean U 4.4e-301). Absurd times and jumps are implausible, and a new
    /// session starts the figures over.
    #[test]
    fn absurd_plant_times_are_implausible_and_a_new_session_starts_the_figures_over() {
        let mut c = core(ControlMode::Filtered);
        let ms = 1_000_000;
        for k in 0..100 {
            feed(&mut c, k, k as f64 * 0.1, 460.0, k * ms).unwrap();
        }
        assert_eq!(feed(&mut c, 100, 1e300, 460.0, 100 * ms), Err(Reject::Implausible));
        assert_eq!(feed(&mut c, 100, 2e9, 460.0, 100 * ms), Err(Reject::Implausible));
        // 61 s ahead after 1 ms: no plant runs that fast (10⁴ × 1 ms = 10 s, + 60 s).
        assert_eq!(feed(&mut c, 100, 9.9 + 71.0, 460.0, 100 * ms), Err(Reject::Implausible));
        assert_eq!(c.counters().rejected.get(Reject::Implausible), 3);
        // The refused ones did not move the window: the next live sample is taken.
        feed(&mut c, 100, 10.0, 460.0, 100 * ms).unwrap();
        let f = c.counters().law_figures();
        assert!((c.counters().law_time_s - 10.0).abs() < 1e-9, "{f:?}");
        // A restarted plant, later: the figures are its session's alone.
        for k in 0..11 {
            feed(&mut c, k, 1.0 + k as f64 * 0.1, 460.0, (200 + k) * ms).unwrap();
        }
        assert_eq!(c.counters().sessions, 2);
        assert!((c.counters().law_time_s - 1.0).abs() < 1e-9, "{:?}", c.counters());
        assert!(c.counters().law_figures().mean_u_cal_cm2_s_k.is_finite());
    }

    /// Issue 22, point 7: a fresh seq at the plant time of the sample in force was accepted;
    /// PROTOCOL.md says a sample not after it is stale.
    #[test]
    fn a_sample_at_the_same_plant_time_is_stale() {
        let mut c = core(ControlMode::Filtered);
        feed(&mut c, 0, 0.0, 460.0, 0).unwrap();
        feed(&mut c, 1, 0.1, 460.0, 1).unwrap();
        assert_eq!(feed(&mut c, 2, 0.1, 460.0, 2), Err(Reject::Stale));
        assert_eq!(c.counters().samples_ok, 2);
        feed(&mut c, 3, 0.2, 460.0, 3).unwrap();
    }
}
