//! The controller's pure core: datagrams and ticks in, commands and records out. No socket,
//! no clock, no log, no allocation: time comes in as arguments (monotonic ns for health,
//! plant seconds from the samples for the filter), so it is tested in simulated time.

use std::net::SocketAddr;

use nalgebra::{Vector1, Vector2};

use crate::core::control::{Actuator, BangBang, ControlMode};
use crate::core::estimator::{Estimate, Estimator};
use crate::core::model::Model;
use crate::core::model::cstr::Cstr;
use crate::core::protocol::{self, Command, Key, Mode, Plausibility, Reject, RejectCounts, Sample};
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

/// Counters of the core (all monotonic over the process lifetime).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CoreCounters {
    /// Samples accepted and fed to the filter.
    pub samples_ok: u64,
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
    /// Commands produced.
    pub commands: u64,
    /// Commands whose U differs from the previous command's: changes of U at the actuator
    /// (fail-safe ones included).
    pub u_changes: u64,
    /// What the actuator limits did (`control.min_dwell_s`, `control.rate_limit_…`).
    pub actuator: crate::core::control::ActuatorCounts,
    /// Plant time between consecutive accepted samples of a session, summed, s: the time the
    /// figures below are over.
    pub law_time_s: f64,
    /// ∫ U dt over `law_time_s`, with the U the plant was sent, cal/(cm² s K)·s.
    pub u_integral: f64,
    /// The part of `law_time_s` that followed a sample at which the law was singular
    /// (|β| ≤ ε: U = U^d), s.
    pub singular_time_s: f64,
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
    /// The law's figures so far (NaN before two samples).
    pub fn law_figures(&self) -> LawFigures {
        let t = self.law_time_s;
        let per = |x: f64| if t > 0.0 { x / t } else { f64::NAN };
        LawFigures {
            u_changes_per_minute: per(self.u_changes as f64 * 60.0),
            mean_u_cal_cm2_s_k: per(self.u_integral),
            singular_time_fraction: per(self.singular_time_s),
        }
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
}

/// The plant's stream of samples in this session: its replay window, its first and last
/// accepted samples.
#[derive(Debug, Clone)]
struct SampleStream {
    window: SessionWindow,
    /// A session's first sample has been accepted.
    started: bool,
    last: Option<LastSample>,
    /// The first sample of the session: (plant time, send stamp), to convert wall to plant
    /// time.
    anchor: Option<(f64, u64)>,
    /// The last accepted sample's send stamp (unix ns).
    last_sent_unix_ns: u64,
}

impl SampleStream {
    /// Plant seconds per wall nanosecond, from the send stamps of this session's samples
    /// (the plant's own clock: no clock of ours enters).
    fn plant_seconds_per_ns(&self) -> Option<f64> {
        let (t0, u0) = self.anchor?;
        let l = self.last?;
        let wall = self.last_sent_unix_ns.checked_sub(u0)?;
        (wall > 0 && l.plant_time_s > t0).then(|| (l.plant_time_s - t0) / wall as f64)
    }

    /// The plant time at which a command sent at `now_unix_ns` reaches the plant: the last
    /// sample's plant time plus (now − its send stamp) in plant seconds.
    fn arrival_s(&self, now_unix_ns: u64) -> Option<f64> {
        let (l, rate) = (self.last?, self.plant_seconds_per_ns()?);
        let delay_s = now_unix_ns.saturating_sub(self.last_sent_unix_ns) as f64 * rate;
        Some(l.plant_time_s + delay_s)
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
}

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
        ControllerCore {
            s,
            est,
            model,
            law: LawState { law, actuator: Actuator::new(1.0), u, beta: f64::NAN, singular: false },
            stream: SampleStream {
                window: SessionWindow::new(),
                started: false,
                last: None,
                anchor: None,
                last_sent_unix_ns: 0,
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
            counters: CoreCounters::default(),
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
        let sample = protocol::decode_sample(buf, self.s.key.as_ref())?;
        protocol::check_sample_plausible(&sample, &self.s.plausibility)?;
        self.sequence(&sample)?;
        self.gate(&sample)?;
        self.use_sample(&sample, now_ns);
        Ok(())
    }

    /// The innovation test (see [`InnovationGate`]); not applied to a session's first sample.
    fn gate(&mut self, sample: &Sample) -> Result<(), Reject> {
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
        if let Some(kind) = self.est.observe_refused(y) {
            self.counters.consistency_inflations += 1;
            self.last_inconsistency = Some(kind);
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
    /// session: the filter starts afresh (`crate::core::session`).
    fn sequence(&mut self, sample: &Sample) -> Result<(), Reject> {
        let st = &mut self.stream;
        let older = st.last.is_some_and(|l| sample.plant_time_s < l.plant_time_s);
        if st.window.check(sample.seq, older)? {
            st.started = false;
            st.last = None;
        }
        Ok(())
    }

    fn use_sample(&mut self, sample: &Sample, now_ns: u64) {
        let y = self.model.x2_of_temperature(sample.temperature_k);
        // The previous sample of this session (None at a session's first).
        let previous = self.stream.last.filter(|_| self.stream.started);
        if !self.stream.started {
            // A new session (the first, or the plant started over): the filter starts from
            // its prior at the first sample's plant time.
            self.est.reset_to_prior(sample.plant_time_s);
            self.stream.started = true;
            self.counters.sessions += 1;
            self.stream.anchor = Some((sample.plant_time_s, sample.sent_unix_ns));
            self.input.switch = None;
            self.law.actuator.restart_clock();
        }
        let (u_before, switch_at) = self.input.interval_until(sample.plant_time_s);
        let u_sent = self.input.u_sent;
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
        let innovation = match self.est.handle_sample_switched(
            sample.plant_time_s,
            u_before,
            switch_at,
            u_sent,
            y,
        ) {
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
        self.stream.last = Some(LastSample {
            seq: sample.seq,
            plant_time_s: sample.plant_time_s,
            temperature_k: sample.temperature_k,
            innovation_k: innovation * self.model.scales.t0,
        });
        let law = &mut self.law;
        let (beta, u, singular) = match self.s.mode {
            ControlMode::OpenLoop | ControlMode::Deterministic => {
                (f64::NAN, self.model.u_of(self.s.open_loop_u_cal_cm2_s_k), false)
            }
            ControlMode::Filtered => {
                let e = self.est.estimate();
                let (b, u) =
                    law.law.compute(&self.est.control_model(), &Vector2::new(e.x[0], e.x[1]));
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
        self.note_sent(cmd.u_cal_cm2_s_k, now_unix_ns);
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
        self.note_sent(applied_u_cal_cm2_s_k, now_unix_ns);
        cmd
    }

    /// The health update and the command of this tick (the input timeline not yet told).
    fn decide(&mut self, now_ns: u64, consecutive_misses: u64) -> Command {
        if self.input.command_at(now_ns, self.s.plant_command_timeout_ns) {
            self.counters.command_gaps += 1;
        }
        if self.samples_since_poll > 1 {
            self.counters.catch_up_ticks += 1;
        }
        self.counters.max_samples_per_tick =
            self.counters.max_samples_per_tick.max(self.samples_since_poll);
        self.samples_since_poll = 0;
        if self.health.update(now_ns, consecutive_misses, &self.s) {
            self.counters.mode_changes += 1;
        }
        let (lo, hi) = self.s.u_bounds_cal_cm2_s_k;
        let last = self.stream.last;
        // The actuator limits run on the plant time of the sample the command answers.
        let t_s = last.map_or(0.0, |l| l.plant_time_s);
        let law = &mut self.law;
        let (u_phys, mode) = if self.health.reasons.is_empty() {
            let u = law.actuator.step_at(&law.law.limits, law.u, law.beta, t_s);
            (self.model.u_physical(u).clamp(lo, hi), Mode::Normal)
        } else {
            // Fail-safe goes past the limits at once: safety before the actuator's wear.
            let u_fs = self.s.fail_safe_u_cal_cm2_s_k;
            law.actuator.force(self.model.u_of(u_fs), t_s);
            (u_fs, Mode::FailSafe)
        };
        self.cmd_seq += 1;
        self.counters.commands += 1;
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
    fn note_sent(&mut self, u_phys: f64, now_unix_ns: u64) {
        let u_new = self.model.u_of(u_phys);
        if u_new != self.input.u_sent {
            self.counters.u_changes += 1;
            self.input.switch_to(u_new, self.stream.arrival_s(now_unix_ns));
        }
    }

    /// The command to send on shutdown: fail-safe, so the plant goes safe at once.
    pub fn shutdown_command(&mut self) -> Command {
        self.cmd_seq += 1;
        self.counters.commands += 1;
        Command {
            seq: self.cmd_seq,
            reply_to: self.stream.last.map_or(0, |l| l.seq),
            u_cal_cm2_s_k: self.s.fail_safe_u_cal_cm2_s_k,
            mode: Mode::FailSafe,
        }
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

    /// β and u (dimensionless) of the law at the last sample.
    pub fn law_output(&self) -> (f64, f64) {
        (self.law.beta, self.law.u)
    }

    /// The model (for unit conversions).
    pub fn model(&self) -> &Cstr {
        &self.model
    }

    /// Apply run-time changes (SIGHUP): the law (with its actuator limits, which go on from
    /// the actuator's present state), and the open-loop and fail-safe U. Takes effect at the
    /// next sample (the law) or the next command (the U and the limits).
    pub fn reconfigure(&mut self, r: &Reconfig) {
        self.law.law = r.law;
        self.s.open_loop_u_cal_cm2_s_k = r.open_loop_u_cal_cm2_s_k;
        self.s.fail_safe_u_cal_cm2_s_k = r.fail_safe_u_cal_cm2_s_k;
        self.s.u_bounds_cal_cm2_s_k = r.u_bounds_cal_cm2_s_k;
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
    /// U in fail-safe mode.
    pub fail_safe_u_cal_cm2_s_k: f64,
    /// Bounds of U.
    pub u_bounds_cal_cm2_s_k: (f64, f64),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::config::FilterSpec;
    use crate::core::model::cstr::CstrPhysical;
    use crate::core::protocol::{MAX_DATAGRAM, encode_sample};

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
            max_consecutive_misses: 5,
            filter_recovery_samples: 3,
            filter_max_failures: 1,
            filter_failure_window_s: 60.0,
            fail_safe_u_cal_cm2_s_k: 1.5e-3,
            open_loop_u_cal_cm2_s_k: 5e-4,
            u_bounds_cal_cm2_s_k: (0.0, 1.5e-3),
            gate: None,
        };
        ControllerCore::new(s, est, law, model, 0)
    }

    fn dgram(seq: u64, t: f64, temp: f64) -> ([u8; MAX_DATAGRAM], usize) {
        let mut b = [0u8; MAX_DATAGRAM];
        let n = encode_sample(
            &Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns: 0 },
            None,
            &mut b,
        );
        (b, n)
    }

    fn feed(c: &mut ControllerCore, seq: u64, t: f64, temp: f64, now: u64) -> Result<(), Reject> {
        let (b, n) = dgram(seq, t, temp);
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

    #[test]
    fn deadline_misses_and_filter_failures_go_fail_safe_and_recover() {
        let mut c = core(ControlMode::Filtered);
        feed(&mut c, 0, 0.0, 460.0, 0).unwrap();
        assert_eq!(c.poll_command(MonoNs(1), UnixNs(0), 4).mode, Mode::Normal);
        assert_eq!(c.poll_command(MonoNs(2), UnixNs(0), 5).mode, Mode::FailSafe);
        assert_eq!(c.reasons().describe(), "deadline_misses");
        assert_eq!(c.poll_command(MonoNs(3), UnixNs(0), 0).mode, Mode::Normal);
        // A gap the filter cannot bridge (> max_gap_s = 60 s) is a filter failure.
        feed(&mut c, 1, 100.0, 460.0, 4).unwrap();
        assert_eq!(c.counters().filter_failures, 1);
        assert_eq!(c.poll_command(MonoNs(5), UnixNs(0), 0).mode, Mode::FailSafe);
        for k in 2..5 {
            feed(&mut c, k, 100.0 + k as f64 * 0.1, 460.0, 5 + k).unwrap();
        }
        assert_eq!(c.poll_command(MonoNs(20), UnixNs(0), 0).mode, Mode::Normal);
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
}
