//! What the core keeps of the plant's stream: the samples of the session, the input the
//! plant applies, and the innovation gate's run.

use crate::core::session::SessionWindow;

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

/// The innovation gate's run of refusals in a row (its settings: [`InnovationGate`]).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct GateRun {
    pub(super) refused_in_a_row: u32,
}

impl GateRun {
    /// The run is over: a sample passed, or the refusal was the monitor's to answer.
    pub(super) fn reset(&mut self) {
        self.refused_in_a_row = 0;
    }

    /// One more refusal; true when it makes `max_consecutive` in a row (the filter is to
    /// restart, and the run starts over).
    pub(super) fn refused(&mut self, max_consecutive: u32) -> bool {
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
pub(super) struct InputTimeline {
    /// u of the last command sent. Not the law's u: when two samples arrive within one tick,
    /// the law's u after the first is never sent, and a filter that assumed it would drift
    /// off the plant for good once P is small.
    pub(super) u_sent: f64,
    /// The command in force before the last change of `u_sent`, and the plant time at which
    /// the change reached the plant (estimated from the sample's send stamp; see
    /// `ControllerCore::poll_command`). The filter integrates the interval piecewise with it.
    pub(super) switch: Option<(f64, f64)>,
    /// Monotonic time of the last command produced.
    pub(super) last_command_ns: Option<u64>,
    /// A command gap beyond the plant's timeout was seen: the input over it is unknown.
    pub(super) unknown: bool,
}

impl InputTimeline {
    pub(super) fn new() -> Self {
        // The plant's U before any command is U^d: u = 1.
        InputTimeline { u_sent: 1.0, switch: None, last_command_ns: None, unknown: false }
    }

    /// The input over the interval that ends at a sample at plant time `t_s`: the u before
    /// the pending switch and its time (−∞: none, `u_sent` throughout). A switch still ahead
    /// of this sample (a command that reached the plant after several queued samples, as
    /// after a stall) stays pending for the samples after it: until it, the plant applied
    /// the u before.
    pub(super) fn interval_until(&mut self, t_s: f64) -> (f64, f64) {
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
    pub(super) fn peek(&self) -> (f64, f64) {
        match self.switch {
            Some((u_before, at)) => (u_before, at),
            None => (self.u_sent, f64::NEG_INFINITY),
        }
    }

    /// A new plant session: the plant started over, and applies its start-up U (taken to be
    /// U^d, as at the core's start) until a command sent to it reaches it. The commands of the
    /// old session, the last one and a pending switch, went to the plant that stopped.
    pub(super) fn start_session(&mut self) {
        self.u_sent = InputTimeline::new().u_sent;
        self.switch = None;
    }

    /// A command at `now_ns`; true when it follows the previous one by more than
    /// `timeout_ns` (0: not known), which leaves the input over the gap unknown.
    pub(super) fn command_at(&mut self, now_ns: u64, timeout_ns: u64) -> bool {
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
    pub(super) fn switch_to(&mut self, u: f64, arrival_s: Option<f64>) {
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
    pub(super) fn bound_pending(&mut self, arrival_s: Option<f64>) {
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
pub(super) struct SampleStream {
    pub(super) window: SessionWindow,
    /// A session's first sample has been accepted.
    pub(super) started: bool,
    pub(super) last: Option<LastSample>,
    /// (plant time, send stamp) of the first sample of this session whose stamp agreed with
    /// the controller's own observation; None after one that did not. The plant's rate on its
    /// own clock, which is exact where the receipt times carry the loop's jitter.
    pub(super) anchor: Option<(f64, u64)>,
    /// The last accepted sample's send stamp (unix ns).
    pub(super) last_sent_unix_ns: u64,
    /// (plant time, monotonic receipt) of the session's first sample: the plant's rate as the
    /// controller sees it, on its own clock.
    pub(super) observed_anchor: Option<(f64, u64)>,
    /// The last accepted sample's receipt (monotonic ns, the controller's).
    pub(super) last_received_ns: u64,
    /// The last sample's stamp checked against its receipt (at the poll after it): Some(true)
    /// it agreed, Some(false) it did not; None: not checked yet.
    pub(super) stamp_ok: Option<bool>,
}

impl SampleStream {
    /// A new session's first sample, received at `now_ns`.
    pub(super) fn start_session(&mut self, t_s: f64, now_ns: u64) {
        self.started = true;
        self.anchor = None;
        self.observed_anchor = Some((t_s, now_ns));
    }

    /// Check the last sample's stamp, once, at the poll at `now_ns` / `now_unix_ns` (the
    /// controller's two clocks read together): the age its stamp gives must lie within
    /// [`STAMP_MAX_SKEW_NS`] below and [`STAMP_MAX_AGE_NS`] above the age the controller saw
    /// (from its receipt: the sample was sent before it was received). True when it did not
    /// agree (counted by the caller).
    pub(super) fn check_stamp(&mut self, now_ns: u64, now_unix_ns: u64) -> bool {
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
    pub(super) fn stamped_rate(&self) -> Option<f64> {
        let (t0, u0) = self.anchor?;
        let l = self.last?;
        let wall = self.last_sent_unix_ns.checked_sub(u0)?;
        (wall > 0 && l.plant_time_s > t0).then(|| (l.plant_time_s - t0) / wall as f64)
    }

    /// Plant seconds per monotonic nanosecond of the controller, from the receipts.
    pub(super) fn observed_rate(&self) -> Option<f64> {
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
    pub(super) fn arrival_s(&self, now_ns: u64, now_unix_ns: u64) -> Option<f64> {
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

#[cfg(test)]
mod tests {
    use super::super::tests::*;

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
}
