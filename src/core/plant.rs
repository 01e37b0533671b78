//! The plant simulator's pure core: the true CSTR integrated in plant time with the latest U
//! held, noisy samples, command validation, the command timeout and round-trip bookkeeping.
//! Time comes in as arguments (plant seconds for the model, monotonic ns for timeouts).

use std::net::SocketAddr;

use nalgebra::{Vector1, Vector2};

use crate::core::faults::ActuatorFault;
use crate::core::integrate::rk4_step;
use crate::core::model::Model;
use crate::core::model::cstr::Cstr;
use crate::core::noise::Noise;
use crate::core::protocol::{
    self, Command, CommandLimits, Key, MAX_DATAGRAM, Mode, Negotiation, PlantState, ReadBack,
    Reject, RejectCounts, Sample, VersionSetting,
};
use crate::core::session::SessionWindow;

/// What U the plant applies and why (named in the record as [`PlantMode::as_str`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlantMode {
    /// The initial U, before any command.
    Initial,
    /// The latest command's U.
    Commanded,
    /// No command for the timeout: the configured fail-safe U.
    #[serde(rename = "fail-safe")]
    TimedOut,
}

impl PlantMode {
    /// Name as in the CSV and the logs.
    pub fn as_str(self) -> &'static str {
        match self {
            PlantMode::Initial => "initial",
            PlantMode::Commanded => "commanded",
            PlantMode::TimedOut => "fail-safe",
        }
    }
}

/// Settings of the plant core.
#[derive(Debug, Clone)]
pub struct PlantSettings {
    /// The only source of commands accepted.
    pub controller: SocketAddr,
    /// HMAC key; None: unauthenticated.
    pub key: Option<Key>,
    /// Commands outside these U are rejected.
    pub limits: CommandLimits,
    /// No command for this long: fail-safe, ns (monotonic).
    pub command_timeout_ns: u64,
    /// U applied on timeout.
    pub fail_safe_u_cal_cm2_s_k: f64,
    /// U before any command.
    pub initial_u_cal_cm2_s_k: f64,
    /// Largest RK4 step, plant seconds.
    pub max_step_s: f64,
    /// `protocol.version`: which version it speaks and accepts.
    pub version: VersionSetting,
}

/// Counters of the plant.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlantCounters {
    /// Commands applied.
    pub commands_ok: u64,
    /// Commands in fail-safe mode among them.
    pub commands_fail_safe: u64,
    /// Datagrams rejected, by reason.
    pub rejected: RejectCounts,
    /// Times the plant went to its fail-safe U on timeout.
    pub timeouts: u64,
    /// Controller sessions seen (its sequence numbers started over).
    pub sessions: u64,
    /// Commands that set a deadline for the fail-safe (version 2's `fail_safe_after_ns`)
    /// shorter than the plant's own timeout.
    pub deadlines_set: u64,
}

const RTT_SLOTS: usize = 4096;

/// The plant core.
#[derive(Debug, Clone)]
pub struct PlantCore {
    s: PlantSettings,
    model: Cstr,
    x: Vector2<f64>,
    t_s: f64,
    u_phys: f64,
    mode: PlantMode,
    noise: Noise,
    window: SessionWindow,
    last_cmd_ns: u64,
    last_cmd_seq: Option<u64>,
    seq: u64,
    sent: Box<[(u64, u64, bool); RTT_SLOTS]>,
    counters: PlantCounters,
    /// Parameter steps still to come: (plant time, parameter index, value), in time order.
    steps: Vec<(f64, usize, f64)>,
    next_step: usize,
    negotiation: Negotiation,
    /// U at the previous sample (the start of the next sample's interval).
    u_start: f64,
    /// Plant time since which U has been `u_phys`.
    u_since_s: f64,
    /// The last command's deadline for the fail-safe, ns (0: none).
    deadline_ns: u64,
    /// The read-back of the last sample made.
    readback: ReadBack,
    /// The version the last sample made goes out in.
    sample_version: u8,
    /// A fault of the actuator or of its read-back (`core::faults::ActuatorFault`).
    actuator_fault: Option<ActuatorFault>,
    /// The actuator is stuck (an `ActuatorFault::Stuck` that has started): U moves no more.
    stuck: bool,
}

impl PlantCore {
    /// A plant in state (c, T) = `x0` (dimensionless) at plant time 0, started at `now_ns`.
    pub fn new(s: PlantSettings, model: Cstr, x0: Vector2<f64>, noise: Noise, now_ns: u64) -> Self {
        let u0 = s.initial_u_cal_cm2_s_k;
        let version = s.version;
        PlantCore {
            u_phys: s.initial_u_cal_cm2_s_k,
            s,
            model,
            x: x0,
            t_s: 0.0,
            mode: PlantMode::Initial,
            noise,
            window: SessionWindow::new(),
            last_cmd_ns: now_ns,
            last_cmd_seq: None,
            seq: 0,
            sent: Box::new([(u64::MAX, 0, false); RTT_SLOTS]),
            counters: PlantCounters::default(),
            steps: Vec::new(),
            next_step: 0,
            negotiation: Negotiation::looking(version),
            u_start: u0,
            u_since_s: 0.0,
            deadline_ns: 0,
            readback: ReadBack {
                applied_seq: 0,
                u_cal_cm2_s_k: u0,
                u_since_s: 0.0,
                u_start_cal_cm2_s_k: u0,
                plant_state: PlantState::Initial,
            },
            sample_version: protocol::VERSION_2,
            actuator_fault: None,
            stuck: false,
        }
    }

    /// The actuator or its read-back fails from the fault's plant time on (a stuck valve, or
    /// a read-back that lies about the U applied; `ActuatorFault`). A start at or before the
    /// current time applies at once.
    pub fn with_actuator_fault(mut self, fault: Option<ActuatorFault>) -> Self {
        self.actuator_fault = fault;
        self.stuck = false;
        self.advance_to(self.t_s);
        self
    }

    /// The plant time a stuck actuator is still to stick at, if any.
    fn stuck_due(&self) -> Option<f64> {
        match self.actuator_fault {
            Some(ActuatorFault::Stuck { from_s, .. }) if !self.stuck => Some(from_s),
            _ => None,
        }
    }

    /// The true plant's parameters step during the run: (plant time, index, value) in time
    /// order (`PlantSpec::steps`). A step at or before the current time applies at once.
    pub fn with_parameter_steps(mut self, steps: Vec<(f64, usize, f64)>) -> Self {
        self.steps = steps;
        self.next_step = 0;
        self.apply_steps_until(self.t_s);
        self
    }

    fn apply_steps_until(&mut self, t_s: f64) {
        use crate::core::model::augmented::Parametric;
        while let Some(&(at, i, v)) = self.steps.get(self.next_step) {
            if at > t_s {
                break;
            }
            <Cstr as Parametric<2, 1>>::set(&mut self.model, i, v);
            self.next_step += 1;
        }
    }

    /// Integrate the true plant to plant time `t_s` with the current U held (and the
    /// parameter steps on the way applied at their times).
    pub fn advance_to(&mut self, t_s: f64) {
        if let Some(at) = self.stuck_due().filter(|&at| at <= t_s) {
            self.advance_steps_to(at);
            if let Some(ActuatorFault::Stuck { u_cal_cm2_s_k, .. }) = self.actuator_fault {
                self.set_u(u_cal_cm2_s_k);
            }
            self.stuck = true;
        }
        self.advance_steps_to(t_s);
    }

    fn advance_steps_to(&mut self, t_s: f64) {
        while let Some(&(at, _, _)) = self.steps.get(self.next_step) {
            if at > t_s {
                break;
            }
            self.integrate_to(at);
            self.apply_steps_until(at);
        }
        self.integrate_to(t_s);
    }

    fn integrate_to(&mut self, t_s: f64) {
        if t_s <= self.t_s {
            return;
        }
        let tau = self.model.seconds_per_time_unit();
        let span = t_s - self.t_s;
        let n = (span / self.s.max_step_s).ceil().max(1.0);
        let h = span / n / tau;
        let u = Vector1::new(self.model.u_of(self.u_phys));
        let m = self.model;
        let mut f = |_t: f64, x: &Vector2<f64>| m.f(x, &u);
        let t0 = self.t_s / tau;
        for i in 0..n as u64 {
            self.x = rk4_step(&mut f, t0 + h * i as f64, &self.x, h);
        }
        self.t_s = t_s;
    }

    /// Handle a datagram received at monotonic `now_ns`, plant time `t_s` (the plant is
    /// integrated to `t_s` first: the command applies from its receipt on). Returns the round
    /// trip of the sample it answers, if this is the first command answering it.
    pub fn handle_datagram(
        &mut self,
        buf: &[u8],
        src: SocketAddr,
        now_ns: u64,
        t_s: f64,
    ) -> Result<Option<u64>, Reject> {
        let r = self.accept(buf, src, now_ns, t_s);
        if let Err(reason) = r {
            self.counters.rejected.record(reason);
        }
        r
    }

    fn accept(
        &mut self,
        buf: &[u8],
        src: SocketAddr,
        now_ns: u64,
        t_s: f64,
    ) -> Result<Option<u64>, Reject> {
        if src != self.s.controller {
            return Err(Reject::Source);
        }
        let frame = protocol::decode_frame(buf, self.s.key.as_ref())?;
        self.negotiation.check(frame.version)?;
        let protocol::Message::Command(cmd) = frame.message else {
            return Err(Reject::WrongKind);
        };
        protocol::check_command(&cmd, &self.s.limits)?;
        // A restarted controller counts from 1 again: a new session (`crate::core::session`).
        // Its anchor is the sample it answers, by this plant's own count: a genuine restart
        // answers a sample newer than any the old session answered; a replayed session start
        // answers an old one. A `reply_to` this plant never sent (one of an earlier run of
        // the plant, or 0 before any sample) anchors nothing.
        let anchor = (cmd.reply_to < self.seq).then_some(cmd.reply_to);
        self.window.check(cmd.seq, false, anchor)?;
        if self.window.sessions() != self.counters.sessions {
            // A controller that started over may speak another version.
            self.negotiation.reset();
        }
        self.counters.sessions = self.window.sessions();
        self.negotiation.accepted(frame.version);
        self.apply(&cmd, now_ns, t_s);
        self.deadline_ns = frame.fail_safe_after_ns;
        if self.deadline_ns > 0 && self.deadline_ns < self.s.command_timeout_ns {
            self.counters.deadlines_set += 1;
        }
        Ok(self.round_trip(cmd.reply_to, now_ns))
    }

    fn apply(&mut self, cmd: &Command, now_ns: u64, t_s: f64) {
        self.advance_to(t_s);
        self.set_u(cmd.u_cal_cm2_s_k);
        self.mode = PlantMode::Commanded;
        self.last_cmd_ns = now_ns;
        self.last_cmd_seq = Some(cmd.seq);
        self.counters.commands_ok += 1;
        if cmd.mode == Mode::FailSafe {
            self.counters.commands_fail_safe += 1;
        }
    }

    fn round_trip(&mut self, reply_to: u64, now_ns: u64) -> Option<u64> {
        let slot = &mut self.sent[(reply_to % RTT_SLOTS as u64) as usize];
        if slot.0 == reply_to && !slot.2 {
            slot.2 = true;
            Some(now_ns.saturating_sub(slot.1))
        } else {
            None
        }
    }

    /// U becomes `u` from the current plant time on (the read-back notes a change).
    fn set_u(&mut self, u: f64) {
        if self.stuck {
            // A stuck actuator moves for nothing: commands, the timeout's fail-safe.
            return;
        }
        if u.to_bits() != self.u_phys.to_bits() {
            self.u_since_s = self.t_s;
        }
        self.u_phys = u;
    }

    /// The command timeout in force: the plant's own, or the last command's deadline when
    /// that is shorter (never longer: the plant's own limit stands).
    fn timeout_ns(&self) -> u64 {
        match self.deadline_ns {
            0 => self.s.command_timeout_ns,
            d => d.min(self.s.command_timeout_ns),
        }
    }

    /// Check the command timeout at `now_ns`; true if the plant just went fail-safe.
    pub fn poll_timeout(&mut self, now_ns: u64, t_s: f64) -> bool {
        if self.mode != PlantMode::TimedOut
            && now_ns.saturating_sub(self.last_cmd_ns) > self.timeout_ns()
        {
            self.advance_to(t_s);
            self.mode = PlantMode::TimedOut;
            self.set_u(self.s.fail_safe_u_cal_cm2_s_k);
            self.deadline_ns = 0;
            self.counters.timeouts += 1;
            // A controller that comes back starts a new session, and may speak another
            // version: looked for again (docs/PROTOCOL.md).
            self.window.reset();
            self.negotiation.reset();
            self.last_cmd_seq = None;
            true
        } else {
            false
        }
    }

    /// The next sample (plant time now, noisy temperature); `sent_ns` is when it will be
    /// sent (monotonic, for the round trip), `unix_ns` the wall clock for the datagram.
    pub fn make_sample(&mut self, sent_ns: u64, unix_ns: u64) -> Sample {
        let y = self.noise.measure(self.x[1]);
        let s = Sample {
            seq: self.seq,
            plant_time_s: self.t_s,
            temperature_k: self.model.temperature(y),
            sent_unix_ns: unix_ns,
        };
        self.sent[(self.seq % RTT_SLOTS as u64) as usize] = (self.seq, sent_ns, false);
        self.seq += 1;
        self.readback = ReadBack {
            applied_seq: self.last_cmd_seq.unwrap_or(0),
            u_cal_cm2_s_k: self.u_phys,
            u_since_s: self.u_since_s,
            u_start_cal_cm2_s_k: self.u_start,
            plant_state: match self.mode {
                PlantMode::Initial => PlantState::Initial,
                PlantMode::Commanded => PlantState::Commanded,
                PlantMode::TimedOut => PlantState::FailSafe,
            },
        };
        if let Some(f) = self.actuator_fault.filter(|f| self.t_s >= f.from_s()) {
            self.readback = lie(self.readback, f, self.t_s);
        }
        self.u_start = self.u_phys;
        self.sample_version = self.negotiation.speak();
        self.negotiation.sent(self.sample_version);
        s
    }

    /// The read-back of the last sample made (what version 2 sends with it).
    pub fn readback(&self) -> ReadBack {
        self.readback
    }

    /// Encode sample `s` (the last made) into `out` in the version chosen for it when it was
    /// made, signed with `key`; the datagram's length.
    pub fn encode_sample(
        &self,
        s: &Sample,
        key: Option<&Key>,
        out: &mut [u8; MAX_DATAGRAM],
    ) -> usize {
        if self.sample_version == protocol::VERSION_2 {
            protocol::encode_sample_v2(s, &self.readback, key, out)
        } else {
            protocol::encode_sample(s, key, out)
        }
    }

    /// The version the controller was found to speak (None: not yet;
    /// [`Negotiation::settled`]).
    pub fn peer_version(&self) -> Option<u8> {
        self.negotiation.settled()
    }

    /// How the versions stand with the controller.
    pub fn negotiation(&self) -> &Negotiation {
        &self.negotiation
    }

    /// Re-stamp when sample `seq` was sent (monotonic ns), for its round trip.
    pub fn mark_sent(&mut self, seq: u64, sent_ns: u64) {
        let slot = &mut self.sent[(seq % RTT_SLOTS as u64) as usize];
        if slot.0 == seq {
            slot.1 = sent_ns;
        }
    }

    /// Plant time, s.
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// True state (dimensionless).
    pub fn state(&self) -> Vector2<f64> {
        self.x
    }

    /// U applied now.
    pub fn u(&self) -> f64 {
        self.u_phys
    }

    /// Why that U.
    pub fn mode(&self) -> PlantMode {
        self.mode
    }

    /// Sequence number of the last applied command.
    pub fn last_command_seq(&self) -> Option<u64> {
        self.last_cmd_seq
    }

    /// Counters.
    pub fn counters(&self) -> &PlantCounters {
        &self.counters
    }

    /// The model.
    pub fn model(&self) -> &Cstr {
        &self.model
    }
}

/// What a read-back that lies says instead of `rb` at plant time `t_s` (a stuck actuator
/// reports the truth).
fn lie(rb: ReadBack, f: ActuatorFault, t_s: f64) -> ReadBack {
    let since = f.from_s().min(t_s);
    match f {
        ActuatorFault::Stuck { .. } => rb,
        ActuatorFault::ReportConstant { u_cal_cm2_s_k: u, .. } => {
            ReadBack { u_cal_cm2_s_k: u, u_start_cal_cm2_s_k: u, u_since_s: since, ..rb }
        }
        ActuatorFault::ReportFailSafe { u_cal_cm2_s_k: u, .. } => ReadBack {
            applied_seq: 0,
            u_cal_cm2_s_k: u,
            u_start_cal_cm2_s_k: u,
            u_since_s: since,
            plant_state: PlantState::FailSafe,
        },
        ActuatorFault::ReportScaled { factor, .. } => ReadBack {
            u_cal_cm2_s_k: rb.u_cal_cm2_s_k * factor,
            u_start_cal_cm2_s_k: rb.u_start_cal_cm2_s_k * factor,
            ..rb
        },
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::core::model::cstr::CstrPhysical;
    use crate::core::noise::NoiseModel;
    use crate::core::protocol::{MAX_DATAGRAM, encode_command};

    const CTRL: ([u8; 4], u16) = ([127, 0, 0, 1], 7000);

    /// A plant of the design point, V1, no noise, a 1 s command timeout, started at 0.
    pub(crate) fn plant() -> PlantCore {
        let m = CstrPhysical::default().groups();
        let s = PlantSettings {
            controller: CTRL.into(),
            key: None,
            limits: CommandLimits { u_min: 0.0, u_max: 1.5e-3 },
            command_timeout_ns: 1_000_000_000,
            fail_safe_u_cal_cm2_s_k: 1.5e-3,
            initial_u_cal_cm2_s_k: 5e-4,
            max_step_s: 0.025,
            version: VersionSetting::V1,
        };
        let x0 = m.to_state(3.531e-7, 440.91);
        PlantCore::new(s, m, x0, Noise::new(NoiseModel::None {}, m.psi, 350.0, 1), 0)
    }

    fn cmd(
        p: &mut PlantCore,
        seq: u64,
        reply_to: u64,
        u: f64,
        now: u64,
        t: f64,
    ) -> Result<Option<u64>, Reject> {
        let mut b = [0u8; MAX_DATAGRAM];
        let n = encode_command(
            &Command { seq, reply_to, u_cal_cm2_s_k: u, mode: Mode::Normal },
            None,
            &mut b,
        );
        p.handle_datagram(&b[..n], CTRL.into(), now, t)
    }

    #[test]
    fn the_open_loop_plant_decays_to_the_desired_state() {
        let mut p = plant();
        p.advance_to(1000.0);
        assert!((p.model().temperature(p.state()[1]) - 460.91).abs() < 0.01);
    }

    #[test]
    fn commands_apply_on_receipt_and_round_trips_are_matched_once() {
        let mut p = plant();
        let s = p.make_sample(100, 0);
        assert_eq!(s.seq, 0);
        assert_eq!(cmd(&mut p, 1, 0, 1.0e-3, 350, 0.05), Ok(Some(250)));
        assert_eq!(p.time_s(), 0.05);
        assert_eq!((p.u(), p.mode()), (1.0e-3, PlantMode::Commanded));
        assert_eq!(cmd(&mut p, 2, 0, 1.0e-3, 400, 0.06), Ok(None), "second answer to sample 0");
        assert_eq!(cmd(&mut p, 2, 0, 0.0, 500, 0.07), Err(Reject::Replay));
        assert_eq!(cmd(&mut p, 3, 0, 2e-3, 500, 0.07), Err(Reject::Implausible));
        assert_eq!(cmd(&mut p, 3, 0, f64::NAN, 500, 0.07), Err(Reject::NonFinite));
        assert_eq!(p.u(), 1.0e-3, "rejected commands leave U alone");
        let mut b = [0u8; MAX_DATAGRAM];
        let n = encode_command(
            &Command { seq: 9, reply_to: 0, u_cal_cm2_s_k: 0.0, mode: Mode::Normal },
            None,
            &mut b,
        );
        assert_eq!(
            p.handle_datagram(&b[..n], ([10, 0, 0, 1], 7000).into(), 600, 0.08),
            Err(Reject::Source)
        );
        assert_eq!(p.u(), 1.0e-3, "a forged source cannot move U");
        assert_eq!(p.counters().rejected.total(), 4);
    }

    #[test]
    fn with_a_key_a_forged_or_replayed_command_cannot_move_u() {
        let mut p = plant();
        let key = Key::new(b"an operator's 32-byte secret key").unwrap();
        let wrong = Key::new(b"an attacker's guess at that key!").unwrap();
        p.s.key = Some(key.clone());
        let send = |p: &mut PlantCore, k: Option<&Key>, seq: u64, u: f64| {
            let mut b = [0u8; MAX_DATAGRAM];
            let c = Command { seq, reply_to: 0, u_cal_cm2_s_k: u, mode: Mode::Normal };
            let n = encode_command(&c, k, &mut b);
            p.handle_datagram(&b[..n], CTRL.into(), seq, 0.0)
        };
        assert!(send(&mut p, Some(&key), 1, 1.0e-3).is_ok());
        assert_eq!(send(&mut p, None, 2, 0.0), Err(Reject::TagMissing));
        assert_eq!(send(&mut p, Some(&wrong), 3, 0.0), Err(Reject::TagInvalid));
        // A recorded genuine command, replayed.
        assert_eq!(send(&mut p, Some(&key), 1, 1.0e-3), Err(Reject::Replay));
        // A truncated tag.
        let mut b = [0u8; MAX_DATAGRAM];
        let c = Command { seq: 4, reply_to: 0, u_cal_cm2_s_k: 0.0, mode: Mode::Normal };
        let n = encode_command(&c, Some(&key), &mut b);
        assert_eq!(p.handle_datagram(&b[..n - 1], CTRL.into(), 5, 0.0), Err(Reject::Length));
        assert_eq!(p.u(), 1.0e-3, "only the genuine command moved U");
        assert_eq!(p.counters().rejected.total(), 4);
    }

    #[test]
    fn no_command_for_the_timeout_goes_fail_safe_once() {
        let mut p = plant();
        cmd(&mut p, 1, 0, 0.0, 0, 0.0).unwrap();
        assert!(!p.poll_timeout(1_000_000_000, 1.0));
        assert!(p.poll_timeout(1_000_000_001, 1.0));
        assert!(!p.poll_timeout(2_000_000_000, 2.0));
        assert_eq!((p.u(), p.mode(), p.counters().timeouts), (1.5e-3, PlantMode::TimedOut, 1));
        // A restarted controller (seq from 1 again) takes over.
        cmd(&mut p, 1, 0, 0.0, 2_000_000_100, 2.0).unwrap();
        assert_eq!(p.mode(), PlantMode::Commanded);
    }

    /// Version 2's read-back: the U at the previous sample, the U now and since when, the
    /// command applied and the mode; a command's deadline shortens the timeout, never
    /// lengthens it.
    #[test]
    fn the_read_back_says_what_was_applied_over_the_interval() {
        let mut p = plant();
        p.s.version = VersionSetting::Auto;
        p.negotiation = Negotiation::looking(VersionSetting::Auto);
        p.make_sample(0, 0);
        let rb = p.readback();
        assert_eq!(
            (rb.plant_state, rb.applied_seq, rb.u_cal_cm2_s_k),
            (PlantState::Initial, 0, 5e-4)
        );
        p.advance_to(0.1);
        p.make_sample(1, 0);
        // A command part-way through the next interval.
        let mut b = [0u8; MAX_DATAGRAM];
        let c = Command { seq: 1, reply_to: 1, u_cal_cm2_s_k: 1e-3, mode: Mode::Normal };
        let n = protocol::encode_command_v2(&c, 50_000_000, None, &mut b);
        p.handle_datagram(&b[..n], CTRL.into(), 10, 0.13).unwrap();
        assert_eq!(p.negotiation().peer(), Some(2), "heard: version 2 (reported after 3)");
        p.advance_to(0.2);
        p.make_sample(20, 0);
        let rb = p.readback();
        assert_eq!(rb.u_start_cal_cm2_s_k, 5e-4);
        assert_eq!((rb.u_since_s, rb.u_cal_cm2_s_k), (0.13, 1e-3));
        assert_eq!((rb.plant_state, rb.applied_seq), (PlantState::Commanded, 1));
        // The next interval: no change.
        p.advance_to(0.3);
        p.make_sample(30, 0);
        assert_eq!(p.readback().u_start_cal_cm2_s_k, 1e-3);
        assert_eq!(p.readback().u_since_s, 0.13);
        // 50 ms without a command (not the plant's 1 s): its fail-safe, from then on.
        assert!(!p.poll_timeout(50_000_010, 0.35));
        assert!(p.poll_timeout(50_000_011, 0.35));
        p.advance_to(0.4);
        p.make_sample(40, 0);
        let rb = p.readback();
        assert_eq!(
            (rb.plant_state, rb.u_since_s, rb.u_cal_cm2_s_k),
            (PlantState::FailSafe, 0.35, 1.5e-3)
        );
        assert_eq!(p.counters().deadlines_set, 1);
        // In auto it speaks what the controller spoke: version 2 here.
        let mut out = [0u8; MAX_DATAGRAM];
        let s = Sample { seq: 4, plant_time_s: 0.4, temperature_k: 450.0, sent_unix_ns: 0 };
        assert_eq!(p.encode_sample(&s, None, &mut out), protocol::V2_LEN);
    }

    /// A stuck actuator holds its U from its time on, whatever is commanded, and its
    /// read-back says so; a lying read-back changes what is reported, never what is applied.
    #[test]
    fn a_stuck_actuator_is_reported_truthfully_and_a_lie_changes_only_the_read_back() {
        let stuck = ActuatorFault::Stuck { from_s: 0.2, u_cal_cm2_s_k: 1.5e-3 };
        let mut p = plant().with_actuator_fault(Some(stuck));
        cmd(&mut p, 1, 0, 1e-3, 10, 0.1).unwrap();
        assert_eq!(p.u(), 1e-3, "not yet stuck");
        p.advance_to(0.3);
        assert_eq!(p.u(), 1.5e-3, "stuck from 0.2 s");
        cmd(&mut p, 2, 0, 0.0, 20, 0.35).unwrap();
        assert_eq!(
            (p.u(), p.last_command_seq()),
            (1.5e-3, Some(2)),
            "the command is taken, not applied"
        );
        p.make_sample(30, 0);
        let rb = p.readback();
        assert_eq!(
            (rb.u_cal_cm2_s_k, rb.applied_seq, rb.plant_state),
            (1.5e-3, 2, PlantState::Commanded)
        );
        assert_eq!(rb.u_since_s, 0.2);
        for (lie, want) in [
            (
                ActuatorFault::ReportConstant { from_s: 0.0, u_cal_cm2_s_k: 7e-4 },
                (7e-4, 1, PlantState::Commanded),
            ),
            (
                ActuatorFault::ReportFailSafe { from_s: 0.0, u_cal_cm2_s_k: 0.0 },
                (0.0, 0, PlantState::FailSafe),
            ),
            (
                ActuatorFault::ReportScaled { from_s: 0.0, factor: 20.0 },
                (2e-2, 1, PlantState::Commanded),
            ),
        ] {
            let mut p = plant().with_actuator_fault(Some(lie));
            cmd(&mut p, 1, 0, 1e-3, 10, 0.0).unwrap();
            p.make_sample(20, 0);
            let rb = p.readback();
            assert_eq!((rb.u_cal_cm2_s_k, rb.applied_seq, rb.plant_state), want, "{lie:?}");
            assert_eq!(p.u(), 1e-3, "{lie:?}: the plant applies the command");
        }
    }

    #[test]
    fn a_plant_set_to_version_2_refuses_version_1_commands_and_one_set_to_1_version_2() {
        let mut p = plant();
        p.negotiation = Negotiation::new(VersionSetting::V2);
        assert_eq!(cmd(&mut p, 1, 0, 1e-3, 10, 0.0), Err(Reject::OldVersion));
        assert_eq!(p.counters().rejected.get(Reject::OldVersion), 1);
        let mut p = plant();
        let mut b = [0u8; MAX_DATAGRAM];
        let c = Command { seq: 1, reply_to: 0, u_cal_cm2_s_k: 1e-3, mode: Mode::Normal };
        let n = protocol::encode_command_v2(&c, 0, None, &mut b);
        assert_eq!(p.handle_datagram(&b[..n], CTRL.into(), 10, 0.0), Err(Reject::Version));
        assert_eq!(p.u(), 5e-4);
    }

    /// Issue 22, point 2, the plant's side: a captured first command of an earlier controller
    /// session, sent again, opened a new session and was applied. Its `reply_to` names an old
    /// sample: refused as `old_session`, U unchanged. A restarted controller answering a fresh
    /// sample takes over; one that has no sample yet (reply_to 0) waits until it has.
    #[test]
    fn a_replayed_first_command_is_refused_and_a_restarted_controller_takes_over() {
        let mut p = plant();
        for k in 0..10 {
            p.make_sample(k, 0);
        }
        assert!(cmd(&mut p, 1, 0, 1.5e-3, 10, 0.0).is_ok(), "the first session needs no anchor");
        for seq in 2..100 {
            let reply_to = (seq / 10).min(9);
            cmd(&mut p, seq, reply_to, 1.0e-3, 10 + seq, 0.0).unwrap();
        }
        assert_eq!(cmd(&mut p, 1, 0, 1.5e-3, 200, 0.0), Err(Reject::OldSession));
        assert_eq!(cmd(&mut p, 5, 2, 0.0, 201, 0.0), Err(Reject::OldSession), "an old answer");
        assert_eq!((p.u(), p.counters().sessions), (1.0e-3, 1));
        assert_eq!(p.counters().rejected.get(Reject::OldSession), 2);
        // A restarted controller: its first commands have no sample to answer yet.
        p.make_sample(300, 0);
        assert_eq!(cmd(&mut p, 1, 0, 1.5e-3, 300, 0.0), Err(Reject::OldSession));
        assert_eq!(cmd(&mut p, 2, 10, 5e-4, 301, 0.0), Ok(Some(1)));
        assert_eq!((p.u(), p.counters().sessions), (5e-4, 2));
    }
}
