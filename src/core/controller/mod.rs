//! The controller's pure core: datagrams and ticks in, commands and records out. No socket,
//! no clock, no log, no allocation: time comes in as arguments (monotonic ns for health,
//! plant seconds from the samples for the filter), so it is tested in simulated time.

mod command;
mod counters;
mod inputs;
mod reasons;
mod sample;

pub use command::Reconfig;
pub use counters::{CoreCounters, LawFigures};
pub use inputs::{LastSample, STAMP_MAX_AGE_NS, STAMP_MAX_SKEW_NS};
pub use reasons::{FailSafeReason, FailSafeReasons, MAX_FAILURE_BUDGET};

use std::net::SocketAddr;

use nalgebra::Vector1;

use crate::core::actuator::ReadbackCheck;
use crate::core::alarms::{AlarmView, Alarms, AlarmsSpec};
use crate::core::bank::Bank;
use crate::core::control::{Actuator, BangBang, ControlMode};
use crate::core::estimator::{Estimate, Estimator};
use crate::core::model::cstr::Cstr;
use crate::core::model::ignition::Separatrix;
use crate::core::operator::{Authority, OperatorView, SetpointState, SteadyPoint};
use crate::core::protocol::{Key, Negotiation, Plausibility, VersionSetting};
use crate::core::session::SessionWindow;

use inputs::{GateRun, InputTimeline, SampleStream};
use reasons::{FailureBudget, Health};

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

    /// The trip's U and the fail-safe U, cal/(cm² s K): fixed for the run.
    pub fn safe_state_u(&self) -> (f64, f64) {
        (self.trip_u_cal_cm2_s_k, self.s.fail_safe_u_cal_cm2_s_k)
    }

    /// The point of no return the `extinguished` alarm tests against (None: none).
    pub fn separatrix(&self) -> Option<&Separatrix> {
        self.s.separatrix.as_ref()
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

#[cfg(test)]
mod tests {
    //! The helpers every file's tests use (`super::super::tests::*`), and the whole core's
    //! first test.
    pub(super) use super::*;
    pub(super) use crate::core::alarms::{Alarms, AlarmsSpec};
    pub(super) use crate::core::config::FilterSpec;
    pub(super) use crate::core::control::ControlMode;
    pub(super) use crate::core::estimator::Estimator;
    pub(super) use crate::core::model::cstr::CstrPhysical;
    pub(super) use crate::core::model::ignition::Separatrix;
    pub(super) use crate::core::operator::Authority;
    pub(super) use crate::core::protocol::{
        Key, MAX_DATAGRAM, Mode, Plausibility, Reject, Sample, VersionSetting, encode_sample,
    };
    pub(super) use crate::core::time::{MonoNs, UnixNs};
    pub(super) use nalgebra::Vector2;

    pub(super) const PLANT: ([u8; 4], u16) = ([127, 0, 0, 1], 9001);

    pub(super) fn core(mode: ControlMode) -> ControllerCore {
        core_with(mode, &FilterSpec::default())
    }

    pub(super) fn core_with(mode: ControlMode, spec: &FilterSpec) -> ControllerCore {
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
    pub(super) fn dgram_at(
        seq: u64,
        t: f64,
        temp: f64,
        sent_unix_ns: u64,
    ) -> ([u8; MAX_DATAGRAM], usize) {
        let mut b = [0u8; MAX_DATAGRAM];
        let n = encode_sample(
            &Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns },
            None,
            &mut b,
        );
        (b, n)
    }

    pub(super) fn dgram(seq: u64, t: f64, temp: f64) -> ([u8; MAX_DATAGRAM], usize) {
        dgram_at(seq, t, temp, 0)
    }

    /// A sample received at `now`, stamped by a plant whose wall clock reads `now` too.
    pub(super) fn feed(
        c: &mut ControllerCore,
        seq: u64,
        t: f64,
        temp: f64,
        now: u64,
    ) -> Result<(), Reject> {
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

    /// Samples alternating 470 K / 450 K every 0.1 s (the unfiltered law asks for a change at
    /// every sample), one poll per sample: (plant time, U) of each command.
    pub(super) fn alternate(c: &mut ControllerCore, n: u64) -> Vec<(f64, f64)> {
        (0..n)
            .map(|k| {
                let t = k as f64 * 0.1;
                feed(c, k, t, if k % 2 == 0 { 470.0 } else { 450.0 }, k * 100_000_000).unwrap();
                (t, c.poll_command(MonoNs(k * 100_000_000 + 1), UnixNs(0), 0).u_cal_cm2_s_k)
            })
            .collect()
    }

    pub(super) fn changes(cmds: &[(f64, f64)]) -> Vec<f64> {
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
}
