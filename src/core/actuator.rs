//! The plant's read-back checked against the commands, not trusted (protocol version 2).
//!
//! A version-2 plant says with each sample what U it applied ([`ReadBack`]). A plant whose
//! actuator is stuck says so truthfully; a plant with a bug (U in other units) or a holder of
//! the key may say what it does not do. This module judges each read-back against what the
//! controller itself knows, the commands it sent and when, and gives
//!
//! - a [`Verdict`] per sample: the read-back agrees, is excused (the plant applies its own U
//!   and has cause to), is refused (a value no plant applies: non-finite, negative, outside
//!   the bounds of U), or disagrees, and how ([`Discrepancy`]);
//! - the *discrepancy time* D, in plant seconds: a disagreeing sample adds its interval, an
//!   agreeing one pays back a tenth of its interval ([`PAYBACK`]), and D is capped at the
//!   tolerance. The actuator alarm stands while D has reached the tolerance and clears once D
//!   is back at 0 (`core::alarms`, `alarms.actuator.tolerance_s`); the bank of two filters
//!   (`core::bank`) runs while D > 0.
//!
//! Why a leaky sum and not an on-delay on the raw verdict: a read-back that lies by a
//! constant agrees, by chance, whenever the law happens to command that constant, which
//! would restart an on-delay at every such sample; a read-back that disagrees on more than
//! one sample in eleven is a fault, and an honest plant disagrees on none (the comparison is
//! exact: the plant applies the commanded f64 bit for bit, and says which command).
//!
//! Pure and fixed-size: the commands are a ring of the last [`SENT_RING`]; nothing allocates.

use crate::core::protocol::{PlantState, ReadBack, Reject};

/// Commands remembered (a read-back names a recent one): a second of commands at the
/// shipped 1 ms period, the plant's default command timeout.
pub const SENT_RING: usize = 1024;

/// What an agreeing sample pays back of the discrepancy time, per second of its interval.
pub const PAYBACK: f64 = 0.1;

/// How a read-back disagrees with the commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Discrepancy {
    /// It names a command sent, but applies another U.
    Value,
    /// It names a command this controller never sent, or one so old it is no longer known.
    UnknownCommand,
    /// It names a command superseded longer than the plant's timeout ago: the plant should
    /// have applied a later one, or gone to its own fail-safe.
    Stale,
    /// It says the plant applies its own U (initial, fail-safe) while commands reach it.
    OwnMode,
    /// Its U at the start of the interval is not the U it said at the previous sample.
    Start,
}

impl Discrepancy {
    /// How many kinds.
    pub const COUNT: usize = 5;

    /// Every kind, in the order of the counters.
    pub const ALL: [Discrepancy; Discrepancy::COUNT] = [
        Discrepancy::Value,
        Discrepancy::UnknownCommand,
        Discrepancy::Stale,
        Discrepancy::OwnMode,
        Discrepancy::Start,
    ];

    /// Its name in logs, stats and metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            Discrepancy::Value => "value",
            Discrepancy::UnknownCommand => "unknown_command",
            Discrepancy::Stale => "stale",
            Discrepancy::OwnMode => "own_mode",
            Discrepancy::Start => "start",
        }
    }

    /// In words.
    pub fn describe(self) -> &'static str {
        match self {
            Discrepancy::Value => "applies a U other than that of the command it names",
            Discrepancy::UnknownCommand => "names a command this controller did not send",
            Discrepancy::Stale => "names a command superseded longer than its timeout ago",
            Discrepancy::OwnMode => "says it applies its own U while commands reach it",
            Discrepancy::Start => "its U at the interval's start is not the U it last reported",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// The reasons a read-back is refused, in the order of the counters: the decoder's
/// ([`Reject::NonFinite`], [`Reject::OutOfRange`]) and the bounds of U
/// ([`Reject::Implausible`]).
pub const REFUSALS: [Reject; 3] = [Reject::NonFinite, Reject::OutOfRange, Reject::Implausible];

/// What a sample's read-back says against the commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It names a command sent, applies its U, and that command is current.
    Agrees,
    /// The plant applies its own U (initial, fail-safe) and has cause to: its session has
    /// just started, or the commands stopped for longer than its timeout. The commands say
    /// nothing about U then; the read-back is all there is.
    Excused,
    /// Refused, by reason (one of [`REFUSALS`]): it says nothing about U.
    Refused(Reject),
    /// It disagrees.
    Disagrees(Discrepancy),
}

impl Verdict {
    /// It counts against the read-back.
    pub fn is_discrepant(self) -> bool {
        matches!(self, Verdict::Refused(_) | Verdict::Disagrees(_))
    }

    /// Its name in `status` and the journal: `agrees`, `excused`, a refusal's reason
    /// (`non_finite`, `out_of_range`, `implausible`) or a [`Discrepancy`]'s name.
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Agrees => "agrees",
            Verdict::Excused => "excused",
            Verdict::Refused(r) => r.as_str(),
            Verdict::Disagrees(d) => d.as_str(),
        }
    }
}

/// The check's counters (in `CoreCounters`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReadbackCounts {
    /// Read-backs refused, by reason, in the order of [`REFUSALS`].
    pub refused: [u64; REFUSALS.len()],
    /// Read-backs that disagreed, by kind, in the order of [`Discrepancy::ALL`].
    pub discrepant: [u64; Discrepancy::COUNT],
    /// Read-backs excused (the plant's own U with cause).
    pub excused: u64,
    /// The discrepancy time now, plant s (0: agreeing; the tolerance: the alarm's level).
    pub discrepancy_s: f64,
    /// The last verdict that was not "agrees" (None: none yet).
    pub last: Option<Verdict>,
}

impl ReadbackCounts {
    /// Refusals, all reasons.
    pub fn refused_total(&self) -> u64 {
        self.refused.iter().sum()
    }

    /// Disagreements, all kinds.
    pub fn discrepant_total(&self) -> u64 {
        self.discrepant.iter().sum()
    }

    /// `(name, count)` of each refusal reason.
    pub fn refused_iter(&self) -> impl Iterator<Item = (&'static str, u64)> + use<> {
        let c = self.refused;
        REFUSALS.into_iter().zip(c).map(|(r, n)| (r.as_str(), n))
    }

    /// `(name, count)` of each kind of disagreement.
    pub fn discrepant_iter(&self) -> impl Iterator<Item = (&'static str, u64)> + use<> {
        let c = self.discrepant;
        Discrepancy::ALL.into_iter().zip(c).map(|(d, n)| (d.as_str(), n))
    }
}

/// One command sent: its sequence number, U (cal/(cm² s K), exactly as sent) and the
/// monotonic time it left.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sent {
    seq: u64,
    u: f64,
    at_ns: u64,
}

/// The read-back check's state: the commands sent, the gaps between them, the previous
/// read-back, the discrepancy time.
#[derive(Debug, Clone)]
pub struct ReadbackCheck {
    sent: [Sent; SENT_RING],
    /// When the last command left (None: none yet).
    last_command_ns: Option<u64>,
    /// The plant's session started and no command has left since.
    awaiting_command: bool,
    /// The plant time until which the plant's own U is excused: when the first command after
    /// a session's start or after a gap reached the plant (−∞: none).
    excused_until_s: f64,
    /// The last checked sample's (seq, U reported) when its read-back was not refused.
    prev: Option<(u64, f64)>,
    /// The last checked sample's plant time (None: none in this session).
    last_t_s: Option<f64>,
    counts: ReadbackCounts,
}

impl Default for ReadbackCheck {
    fn default() -> Self {
        ReadbackCheck::new()
    }
}

impl ReadbackCheck {
    /// No command sent, no sample seen.
    pub fn new() -> Self {
        ReadbackCheck {
            sent: [Sent { seq: u64::MAX, u: f64::NAN, at_ns: 0 }; SENT_RING],
            last_command_ns: None,
            awaiting_command: false,
            excused_until_s: f64::NEG_INFINITY,
            prev: None,
            last_t_s: None,
            counts: ReadbackCounts::default(),
        }
    }

    /// Command `seq` with U `u` left at `now_ns`, to reach the plant at plant time
    /// `arrival_s` (as the input timeline estimates it; else the last sample's); `grace_ns`
    /// is the plant's command timeout (a gap longer than it sent the plant to its own
    /// fail-safe).
    pub fn sent(&mut self, seq: u64, u: f64, now_ns: u64, arrival_s: Option<f64>, grace_ns: u64) {
        let gap = self.last_command_ns.is_none_or(|l| now_ns.saturating_sub(l) > grace_ns);
        if gap || self.awaiting_command {
            // Until this command reaches it, the plant applies its own U with cause.
            self.excused_until_s = arrival_s.unwrap_or(f64::INFINITY);
            self.awaiting_command = false;
        }
        self.last_command_ns = Some(now_ns);
        self.sent[(seq % SENT_RING as u64) as usize] = Sent { seq, u, at_ns: now_ns };
    }

    /// The U of command `seq`, if it is still remembered.
    pub fn sent_u(&self, seq: u64) -> Option<f64> {
        let s = self.sent[(seq % SENT_RING as u64) as usize];
        (s.seq == seq).then_some(s.u)
    }

    /// A new plant session, its first sample received at `now_ns`: the old plant's
    /// read-backs say nothing of this one (the discrepancy time starts over; the alarm's
    /// state is the alarm's).
    pub fn start_session(&mut self) {
        self.awaiting_command = true;
        self.excused_until_s = f64::NEG_INFINITY;
        self.prev = None;
        self.last_t_s = None;
        self.counts.discrepancy_s = 0.0;
    }

    /// The plant applies its own U with cause in a sample at plant time `t_s` received at
    /// `now_ns`: no command has reached it in its session yet; or none has left for longer
    /// than its timeout `grace_ns` (a gap: it timed out); or the sample is from before the
    /// first command after that reached it (`slack_s` for the error of that estimate).
    fn own_mode_excused(&self, t_s: f64, slack_s: f64, now_ns: u64, grace_ns: u64) -> bool {
        self.awaiting_command
            || self.last_command_ns.is_none_or(|l| now_ns.saturating_sub(l) > grace_ns)
            || t_s <= self.excused_until_s + slack_s
    }

    /// Judge the read-back of sample `seq` at plant time `t_s`, received at `now_ns` (`rb`
    /// None with `refused`: the decoder refused it). `bounds` are the bounds of U
    /// (cal/(cm² s K)); `grace_ns` the plant's command timeout; `slack_s` how far past a
    /// command's estimated arrival the plant's own U is still excused (plant s: two sample
    /// intervals, the estimate's error).
    pub fn verdict(
        &self,
        rb: Option<&ReadBack>,
        refused: Option<Reject>,
        (seq, t_s, slack_s): (u64, f64, f64),
        now_ns: u64,
        (lo, hi): (f64, f64),
        grace_ns: u64,
    ) -> Verdict {
        let Some(r) = rb else {
            return Verdict::Refused(refused.unwrap_or(Reject::NonFinite));
        };
        let in_bounds = |u: f64| u >= lo && u <= hi;
        if !(in_bounds(r.u_cal_cm2_s_k) && in_bounds(r.u_start_cal_cm2_s_k)) {
            return Verdict::Refused(Reject::Implausible);
        }
        if let Some((p_seq, p_u)) = self.prev
            && p_seq.wrapping_add(1) == seq
            && p_u.to_bits() != r.u_start_cal_cm2_s_k.to_bits()
        {
            return Verdict::Disagrees(Discrepancy::Start);
        }
        match r.plant_state {
            PlantState::Initial | PlantState::FailSafe => {
                if self.own_mode_excused(t_s, slack_s, now_ns, grace_ns) {
                    Verdict::Excused
                } else {
                    Verdict::Disagrees(Discrepancy::OwnMode)
                }
            }
            PlantState::Commanded | PlantState::Held => {
                let q = r.applied_seq;
                let Some(u) = self.sent_u(q) else {
                    return Verdict::Disagrees(Discrepancy::UnknownCommand);
                };
                // The plant applies the commanded f64 exactly: any other bits are another U.
                if u.to_bits() != r.u_cal_cm2_s_k.to_bits() {
                    return Verdict::Disagrees(Discrepancy::Value);
                }
                let next = self.sent[(q.wrapping_add(1) % SENT_RING as u64) as usize];
                if next.seq == q.wrapping_add(1) && now_ns.saturating_sub(next.at_ns) > grace_ns {
                    return Verdict::Disagrees(Discrepancy::Stale);
                }
                Verdict::Agrees
            }
        }
    }

    /// Count `v`, the verdict on sample `seq` at plant time `t_s` with read-back `rb`, into
    /// the discrepancy time (capped at `tolerance_s`); the discrepancy time after it.
    pub fn account(
        &mut self,
        v: Verdict,
        rb: Option<&ReadBack>,
        seq: u64,
        t_s: f64,
        tolerance_s: f64,
    ) -> f64 {
        let dt = self.last_t_s.map_or(0.0, |t0| (t_s - t0).max(0.0));
        self.last_t_s = Some(t_s);
        let c = &mut self.counts;
        match v {
            Verdict::Agrees => {}
            Verdict::Excused => c.excused += 1,
            Verdict::Refused(r) => {
                if let Some(i) = REFUSALS.iter().position(|x| *x == r) {
                    c.refused[i] += 1;
                }
            }
            Verdict::Disagrees(d) => c.discrepant[d.index()] += 1,
        }
        if v != Verdict::Agrees {
            c.last = Some(v);
        }
        c.discrepancy_s = if v.is_discrepant() {
            (c.discrepancy_s + dt).min(tolerance_s)
        } else {
            (c.discrepancy_s - PAYBACK * dt).max(0.0)
        };
        self.prev = match (v, rb) {
            (Verdict::Refused(_), _) | (_, None) => None,
            (_, Some(r)) => Some((seq, r.u_cal_cm2_s_k)),
        };
        c.discrepancy_s
    }

    /// The counters.
    pub fn counts(&self) -> ReadbackCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const GRACE: u64 = 200 * MS;
    const BOUNDS: (f64, f64) = (0.0, 1.5e-3);

    fn rb(applied_seq: u64, u: f64, u_start: f64, state: PlantState) -> ReadBack {
        ReadBack {
            applied_seq,
            u_cal_cm2_s_k: u,
            u_since_s: 0.0,
            u_start_cal_cm2_s_k: u_start,
            plant_state: state,
        }
    }

    /// A check that sent commands 1..=n at 1 ms, U 5e-4, the session started at 0; command k
    /// reached the plant at plant time 0.1 k.
    fn sent(n: u64) -> ReadbackCheck {
        let mut c = ReadbackCheck::new();
        c.start_session();
        for k in 1..=n {
            c.sent(k, 5e-4, k * MS, Some(k as f64 * 0.1), GRACE);
        }
        c
    }

    /// A verdict on sample 7 at plant time 50 s (slack 0.2 s).
    fn judge(c: &ReadbackCheck, r: &ReadBack, now: u64) -> Verdict {
        c.verdict(Some(r), None, (7, 50.0, 0.2), now, BOUNDS, GRACE)
    }

    #[test]
    fn a_read_back_agrees_only_with_the_current_commands_exact_u() {
        let c = sent(500);
        let v = |r: &ReadBack, now| judge(&c, r, now);
        let cm = PlantState::Commanded;
        assert_eq!(v(&rb(500, 5e-4, 5e-4, cm), 501 * MS), Verdict::Agrees);
        // One ulp off is another U: the plant applies the f64 it was sent.
        let ulp = f64::from_bits(5e-4f64.to_bits() + 1);
        assert_eq!(v(&rb(500, ulp, 5e-4, cm), 501 * MS), Verdict::Disagrees(Discrepancy::Value));
        assert_eq!(
            v(&rb(501, 5e-4, 5e-4, cm), 501 * MS),
            Verdict::Disagrees(Discrepancy::UnknownCommand),
            "a command not sent"
        );
        assert_eq!(
            v(&rb(0, 5e-4, 5e-4, cm), 501 * MS),
            Verdict::Disagrees(Discrepancy::UnknownCommand)
        );
        // Command 300 was superseded by 301 at 301 ms: stale 200 ms later.
        assert_eq!(v(&rb(300, 5e-4, 5e-4, cm), 501 * MS), Verdict::Agrees);
        assert_eq!(v(&rb(300, 5e-4, 5e-4, cm), 502 * MS), Verdict::Disagrees(Discrepancy::Stale));
        // Held names the last command it received, and is judged the same way.
        assert_eq!(v(&rb(500, 5e-4, 5e-4, PlantState::Held), 501 * MS), Verdict::Agrees);
        // Out of the bounds of U, in either field: refused, whatever else it says.
        for (u, u0) in [(0.01, 5e-4), (1e300, 5e-4), (5e-4, 0.01)] {
            assert_eq!(v(&rb(500, u, u0, cm), 501 * MS), Verdict::Refused(Reject::Implausible));
        }
        assert_eq!(
            c.verdict(None, Some(Reject::NonFinite), (7, 50.0, 0.2), 501 * MS, BOUNDS, GRACE),
            Verdict::Refused(Reject::NonFinite)
        );
    }

    #[test]
    fn the_plants_own_u_is_excused_until_a_command_reaches_it_only() {
        let fs = |u| rb(0, u, u, PlantState::FailSafe);
        let initial = rb(0, 5e-4, 5e-4, PlantState::Initial);
        let at = |c: &ReadbackCheck, r: &ReadBack, t_s, now| {
            c.verdict(Some(r), None, (7, t_s, 0.2), now, BOUNDS, GRACE)
        };
        // A session's start: its own U until the first command reaches it (here at 0.1 s).
        let mut c = ReadbackCheck::new();
        c.start_session();
        assert_eq!(at(&c, &initial, 0.0, 0), Verdict::Excused, "no command yet");
        c.sent(1, 5e-4, MS, Some(0.1), GRACE);
        assert_eq!(at(&c, &initial, 0.3, 2 * MS), Verdict::Excused, "within the slack");
        assert_eq!(at(&c, &initial, 0.4, 3 * MS), Verdict::Disagrees(Discrepancy::OwnMode));
        // Commands flow: its fail-safe is no cause (a lie, or commands that do not reach it).
        let mut c = sent(500);
        assert_eq!(at(&c, &fs(1.5e-3), 50.0, 501 * MS), Verdict::Disagrees(Discrepancy::OwnMode));
        assert_eq!(at(&c, &initial, 50.0, 501 * MS), Verdict::Disagrees(Discrepancy::OwnMode));
        // No command for longer than the timeout: excused during the gap, and for the samples
        // before the first command after it reached the plant (at 60 s).
        assert_eq!(at(&c, &fs(1.5e-3), 50.0, 701 * MS), Verdict::Excused);
        c.sent(501, 5e-4, 900 * MS, Some(60.0), GRACE);
        assert_eq!(at(&c, &fs(1.5e-3), 60.1, 900 * MS), Verdict::Excused);
        assert_eq!(at(&c, &fs(1.5e-3), 60.3, 901 * MS), Verdict::Disagrees(Discrepancy::OwnMode));
        c.sent(502, 5e-4, 901 * MS, Some(60.2), GRACE);
        assert_eq!(at(&c, &fs(1.5e-3), 60.1, 902 * MS), Verdict::Excused, "a late one, still");
    }

    #[test]
    fn the_start_of_the_interval_is_the_u_reported_at_the_sample_before() {
        let mut c = sent(500);
        let cm = PlantState::Commanded;
        let first = rb(500, 5e-4, 5e-4, cm);
        let on = |c: &ReadbackCheck, r: &ReadBack, seq| {
            c.verdict(Some(r), None, (seq, 1.0, 0.2), 501 * MS, BOUNDS, GRACE)
        };
        let v = on(&c, &first, 10);
        c.account(v, Some(&first), 10, 1.0, 1.0);
        let next = rb(500, 5e-4, 1e-3, cm);
        assert_eq!(on(&c, &next, 11), Verdict::Disagrees(Discrepancy::Start));
        // After a lost sample the start is not known: not checked.
        assert_eq!(on(&c, &next, 12), Verdict::Agrees);
    }

    /// The discrepancy time: a disagreeing interval adds itself, an agreeing one pays back a
    /// tenth of itself, capped at the tolerance and floored at 0; a new session starts it over.
    #[test]
    fn the_discrepancy_time_is_a_leaky_sum_capped_at_the_tolerance() {
        let mut c = sent(10);
        let bad = Verdict::Disagrees(Discrepancy::Value);
        let mut t = 0.0;
        let mut step = |c: &mut ReadbackCheck, v| {
            t += 0.1;
            c.account(v, None, 0, t, 1.0)
        };
        assert_eq!(step(&mut c, bad), 0.0, "the session's first sample has no interval");
        for _ in 0..5 {
            step(&mut c, bad);
        }
        assert!((c.counts().discrepancy_s - 0.5).abs() < 1e-12);
        // One bad sample in three still reaches the tolerance; the cap holds it there.
        for _ in 0..30 {
            step(&mut c, Verdict::Agrees);
            step(&mut c, Verdict::Agrees);
            step(&mut c, bad);
        }
        assert_eq!(c.counts().discrepancy_s, 1.0);
        // 10 s of agreement pay back the tolerance.
        for _ in 0..95 {
            step(&mut c, Verdict::Excused);
        }
        assert!(c.counts().discrepancy_s > 0.04);
        for _ in 0..6 {
            step(&mut c, Verdict::Agrees);
        }
        assert_eq!(c.counts().discrepancy_s, 0.0);
        assert_eq!(c.counts().discrepant[0], 36);
        assert_eq!(c.counts().excused, 95);
        c.account(bad, None, 0, t + 0.1, 1.0);
        c.start_session();
        assert_eq!(c.counts().discrepancy_s, 0.0);
    }
}
