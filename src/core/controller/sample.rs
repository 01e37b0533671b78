//! A datagram in: its checks, the read-back, the innovation gate and the filter's step.

use std::net::SocketAddr;

use nalgebra::{Vector1, Vector2};

use crate::core::actuator::{Discrepancy, Verdict};
use crate::core::alarms::FilterHealth;
use crate::core::bank::{Gate, Input};
use crate::core::control::ControlMode;
use crate::core::model::Model;
use crate::core::protocol::{self, ReadBack, Reject, Sample};

use super::ControllerCore;
use super::inputs::LastSample;

impl ControllerCore {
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
}

#[cfg(test)]
mod tests {
    use super::super::tests::*;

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
