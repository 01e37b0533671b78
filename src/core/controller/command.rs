//! A command out, and what changes it between ticks: the operator, a reload, a restore.

use crate::core::alarms::AlarmsSpec;
use crate::core::model::ignition::Separatrix;
use crate::core::operator::{Action, Authority, OperatorCommand, SteadyPoint};
use crate::core::persisted::Persisted;
use crate::core::protocol::{self, Command, Key, MAX_DATAGRAM, Mode};
use crate::core::time::{MonoNs, UnixNs};

use super::ControllerCore;
use super::reasons::FailSafeReason;

impl ControllerCore {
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
    /// The alarms' limits, deadbands, delays and priorities ([`crate::core::alarms::Alarms::reconfigure`]).
    pub alarms: AlarmsSpec,
    /// The point of no return of the new lower bound of U.
    pub separatrix: Option<Separatrix>,
}

#[cfg(test)]
mod tests {
    use super::super::tests::*;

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
}
