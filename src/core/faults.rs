//! Seeded fault injection on a datagram stream: loss, duplication, reordering and delay.
//!
//! One pure implementation for the plant daemon's sample stream (config `faults`) and the
//! in-memory links of the runtime's closed loop (`runtime::closed_loop`), so a fault test in
//! simulated time exercises the same decisions a HIL run makes. The scripted timing faults of
//! that loop and of the controller's loop on a virtual clock ([`Stall`], [`ExecDelay`]) are
//! here too ([`TimingFaults`], and the daemon's [`TestHooks`] that become them). Nothing here reads a clock or touches a socket: the caller
//! passes the send time and receives the datagrams that go out now, in order, through a
//! callback; delayed ones are released by [`FaultQueue::release_due`] when their time comes.
//!
//! For datagram `k` (counted from 0 by the caller) the decision is taken in this order, the
//! first that applies winning: drop (every n-th, or at `drop_rate`); hold back (every n-th,
//! or at `reorder_rate`) until the next datagram that goes out, which it then follows (if one
//! is already held, this one goes at once instead); delay by `delay_ms` (at `delay_rate`);
//! else send, a second time too if duplicated (every n-th, or at `duplicate_rate`). "Every
//! n-th" never picks datagram 0. A random draw is made only for a rate above 0, so the draws
//! of one fault do not shift those of another.

use std::collections::VecDeque;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Faults injected into a datagram stream (config `faults`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Faults {
    /// Drop every n-th sample (0: off).
    pub drop_every_n: u64,
    /// Send every n-th sample twice (0: off).
    pub duplicate_every_n: u64,
    /// Hold every n-th sample back and send it after the next one (0: off).
    pub reorder_every_n: u64,
    /// Probability of dropping a sample, 0..1.
    pub drop_rate: f64,
    /// Probability of sending a sample twice.
    pub duplicate_rate: f64,
    /// Probability of swapping a sample with the next.
    pub reorder_rate: f64,
    /// Probability of delaying a sample by `delay_ms`.
    pub delay_rate: f64,
    /// Delay of a delayed sample, wall ms.
    pub delay_ms: f64,
    /// Seed of the fault draws.
    pub seed: u64,
}

impl Default for Faults {
    fn default() -> Self {
        Faults {
            drop_every_n: 0,
            duplicate_every_n: 0,
            reorder_every_n: 0,
            drop_rate: 0.0,
            duplicate_rate: 0.0,
            reorder_rate: 0.0,
            delay_rate: 0.0,
            delay_ms: 0.0,
            seed: 7,
        }
    }
}

impl Faults {
    /// Check every field; `prefix` names them (`faults.`).
    pub fn validate(&self, v: &mut crate::core::config::Validator, prefix: &str) {
        for (name, p) in [
            ("drop_rate", self.drop_rate),
            ("duplicate_rate", self.duplicate_rate),
            ("reorder_rate", self.reorder_rate),
            ("delay_rate", self.delay_rate),
        ] {
            v.range(&format!("{prefix}{name}"), p, 0.0, 1.0);
        }
        v.range(&format!("{prefix}delay_ms"), self.delay_ms, 0.0, 60_000.0);
    }

    /// Whether any fault is configured.
    pub fn any(&self) -> bool {
        self.drop_every_n > 0
            || self.duplicate_every_n > 0
            || self.reorder_every_n > 0
            || self.drop_rate > 0.0
            || self.duplicate_rate > 0.0
            || self.reorder_rate > 0.0
            || self.delay_rate > 0.0
    }
}

/// What happened to one datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Sent now (`duplicated`: twice).
    Sent {
        /// Sent a second time right after.
        duplicated: bool,
    },
    /// Dropped.
    Dropped,
    /// Held back, to follow the next datagram that goes out.
    Held,
    /// Delayed; released by [`FaultQueue::release_due`] at `due_ns`.
    Delayed {
        /// When it goes out, on the caller's clock.
        due_ns: u64,
    },
}

impl Fate {
    /// Whether the datagram itself went out at once.
    pub fn went(self) -> bool {
        matches!(self, Fate::Sent { .. })
    }
}

/// Counts of the faults injected.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultCounts {
    /// Datagrams offered.
    pub offered: u64,
    /// Datagrams that went out (duplicates and released ones included).
    pub sent: u64,
    /// Dropped.
    pub dropped: u64,
    /// Sent twice.
    pub duplicated: u64,
    /// Held back behind the next one.
    pub reordered: u64,
    /// Delayed.
    pub delayed: u64,
}

/// The fault decisions and the datagrams they hold back, for items of type `T` (a datagram
/// buffer: `Copy`, so holding one allocates nothing; only the delay queue grows, with the
/// number of datagrams delayed at once).
#[derive(Debug, Clone)]
pub struct FaultQueue<T> {
    f: Faults,
    rng: ChaCha8Rng,
    held: Option<T>,
    pending: VecDeque<(u64, T)>,
    counts: FaultCounts,
}

impl<T: Copy> FaultQueue<T> {
    /// A queue injecting `faults`, its draws seeded by `faults.seed`.
    pub fn new(faults: &Faults) -> Self {
        FaultQueue {
            f: faults.clone(),
            rng: ChaCha8Rng::seed_from_u64(faults.seed),
            held: None,
            pending: VecDeque::new(),
            counts: FaultCounts::default(),
        }
    }

    /// Offer datagram number `k`, sent at `now_ns`; `out` receives every datagram that goes
    /// out now, in order (a duplicate twice, a held-back one after the one that overtook it).
    pub fn offer(&mut self, k: u64, now_ns: u64, item: T, mut out: impl FnMut(T)) -> Fate {
        let f = &self.f;
        let every = |n: u64| n > 0 && k > 0 && k % n == 0;
        let rng = &mut self.rng;
        let mut draw = |p: f64| p > 0.0 && rng.random::<f64>() < p;
        self.counts.offered += 1;
        let fate = if every(f.drop_every_n) || draw(f.drop_rate) {
            self.counts.dropped += 1;
            Fate::Dropped
        } else if every(f.reorder_every_n) || draw(f.reorder_rate) {
            if self.held.is_none() {
                self.held = Some(item);
                self.counts.reordered += 1;
                Fate::Held
            } else {
                Fate::Sent { duplicated: false }
            }
        } else if draw(f.delay_rate) {
            let due_ns = now_ns.saturating_add((f.delay_ms * 1e6) as u64);
            let at = self.pending.partition_point(|(d, _)| *d <= due_ns);
            self.pending.insert(at, (due_ns, item));
            self.counts.delayed += 1;
            Fate::Delayed { due_ns }
        } else {
            let duplicated = every(f.duplicate_every_n) || draw(f.duplicate_rate);
            Fate::Sent { duplicated }
        };
        if let Fate::Sent { duplicated } = fate {
            out(item);
            self.counts.sent += 1;
            if duplicated {
                out(item);
                self.counts.sent += 1;
                self.counts.duplicated += 1;
            }
            if let Some(h) = self.held.take() {
                out(h);
                self.counts.sent += 1;
            }
        }
        fate
    }

    /// When the next delayed datagram is due, if any.
    pub fn next_due(&self) -> Option<u64> {
        self.pending.front().map(|(d, _)| *d)
    }

    /// Send (through `out`, in order of their due times) the delayed datagrams due by `now_ns`.
    pub fn release_due(&mut self, now_ns: u64, mut out: impl FnMut(T)) {
        while let Some(&(due, item)) = self.pending.front() {
            if due > now_ns {
                break;
            }
            self.pending.pop_front();
            self.counts.sent += 1;
            out(item);
        }
    }

    /// The counts so far.
    pub fn counts(&self) -> FaultCounts {
        self.counts
    }
}

/// The controller gets no tick starting in `[from_ns, until_ns)`: the tick due first in it
/// wakes at `until_ns` (a thread not scheduled, or stopped); samples wait in the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stall {
    /// First instant of the stall, ns.
    pub from_ns: u64,
    /// The instant the thread runs again, ns.
    pub until_ns: u64,
}

/// Extra execution time of ticks `first_tick..last_tick` (every `every_n`-th of them counted
/// from tick 0; 1: each), added before the command is sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExecDelay {
    /// First tick affected.
    pub first_tick: u64,
    /// First tick no longer affected.
    pub last_tick: u64,
    /// Every n-th tick in the range (by tick number; ≥ 1).
    pub every_n: u64,
    /// Added time, ns.
    pub delay_ns: u64,
}

impl ExecDelay {
    /// Whether tick `tick` gets the delay.
    pub fn applies(&self, tick: u64) -> bool {
        (self.first_tick..self.last_tick).contains(&tick) && tick % self.every_n.max(1) == 0
    }
}

/// The scripted timing faults of the controller's loop: stalls of its wakeups and delays of
/// its commands. Times are on the loop's grid: 0 is tick 0's scheduled start. Every injected
/// stall and delay is decided here, whoever applies it (the closed loop on its virtual clock,
/// `runtime::clock::Faulty` on the daemon's or the virtual clock).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TimingFaults {
    /// Wakeups inside one of these come at its end.
    pub stalls: Vec<Stall>,
    /// Extra execution time of some ticks, before their command leaves.
    pub delays: Vec<ExecDelay>,
}

impl TimingFaults {
    /// When a wakeup due at `t_ns` comes: at once, or at the end of the stall covering it
    /// (stalls may chain, one ending inside another).
    pub fn wake_ns(&self, t_ns: u64) -> u64 {
        let mut t = t_ns;
        while let Some(st) = self.stalls.iter().find(|st| (st.from_ns..st.until_ns).contains(&t)) {
            t = st.until_ns;
        }
        t
    }

    /// The extra execution time of tick `tick`, ns.
    pub fn delay_ns(&self, tick: u64) -> u64 {
        self.delays.iter().filter(|d| d.applies(tick)).map(|d| d.delay_ns).sum()
    }

    /// Whether there is no fault at all.
    pub fn is_empty(&self) -> bool {
        self.stalls.is_empty() && self.delays.is_empty()
    }
}

/// The timing faults a real-process test asks of the controller daemon (the environment
/// variable [`TestHooks::ENV`], JSON of these fields, which `main` reads and hands to the
/// daemon): plain data, turned into [`TimingFaults`] by [`TestHooks::timing`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TestHooks {
    /// Add `inject_delay_us` before the command of every n-th tick (0: off).
    pub inject_delay_every_n_ticks: u64,
    /// The injected delay, µs.
    pub inject_delay_us: u64,
    /// Stall the loop once, as it wakes for this tick, for `stall_ms`.
    pub stall_at_tick: Option<u64>,
    /// Length of the stall, ms.
    pub stall_ms: u64,
    /// Fill the trend page's ring with this many points at the start, as ten minutes of
    /// running would (tests of the HTTP endpoint's memory with a full ring; 0: none).
    pub trend_prefill_points: usize,
}

impl TestHooks {
    /// The environment variable `main` reads them from.
    pub const ENV: &'static str = "CSTRCTL_TEST_HOOKS";

    /// The faults of a loop of period `period_ns`: the delay an [`ExecDelay`] of every n-th
    /// tick; the stall a [`Stall`] from that tick's start on the unbroken grid.
    pub fn timing(&self, period_ns: u64) -> TimingFaults {
        let mut f = TimingFaults::default();
        if self.inject_delay_every_n_ticks > 0 {
            f.delays.push(ExecDelay {
                first_tick: 0,
                last_tick: u64::MAX,
                every_n: self.inject_delay_every_n_ticks,
                delay_ns: self.inject_delay_us * 1000,
            });
        }
        if let Some(t) = self.stall_at_tick {
            let from_ns = t.saturating_mul(period_ns);
            f.stalls.push(Stall {
                from_ns,
                until_ns: from_ns.saturating_add(self.stall_ms * 1_000_000),
            });
        }
        f
    }
}

/// A fault of the plant's actuator or of its read-back (protocol version 2), from plant time
/// `from_s` on (the plant's config `actuator_fault`): what the controller's read-back check
/// and its bank of two filters are measured against (`core::actuator`, docs/ALARMS.md,
/// "actuator"). `stuck` is a real fault, truthfully reported; the others are read-backs that
/// lie about what the plant applies (a bug such as U in other units, or a holder of the key)
/// while the plant goes on applying the commands.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ActuatorFault {
    /// The actuator stays at `u_cal_cm2_s_k` whatever is commanded (commands are still
    /// accepted and named in the read-back, mode 1), and the read-back says so: a stuck valve.
    Stuck {
        /// From this plant time on, s.
        from_s: f64,
        /// The U it is stuck at.
        u_cal_cm2_s_k: f64,
    },
    /// The read-back reports `u_cal_cm2_s_k` throughout, in mode 1 (following commands).
    ReportConstant {
        /// From this plant time on, s.
        from_s: f64,
        /// The U reported.
        u_cal_cm2_s_k: f64,
    },
    /// The read-back reports mode 2 (the plant's own fail-safe) at `u_cal_cm2_s_k`.
    ReportFailSafe {
        /// From this plant time on, s.
        from_s: f64,
        /// The U reported.
        u_cal_cm2_s_k: f64,
    },
    /// The read-back's U is the applied U times `factor` (U in other units; a large factor
    /// reports a U out of any bound).
    ReportScaled {
        /// From this plant time on, s.
        from_s: f64,
        /// The factor.
        factor: f64,
    },
}

impl ActuatorFault {
    /// When it starts, plant s.
    pub fn from_s(&self) -> f64 {
        match *self {
            ActuatorFault::Stuck { from_s, .. }
            | ActuatorFault::ReportConstant { from_s, .. }
            | ActuatorFault::ReportFailSafe { from_s, .. }
            | ActuatorFault::ReportScaled { from_s, .. } => from_s,
        }
    }

    /// Check every field; `prefix` names them (`actuator_fault.`).
    pub fn validate(&self, v: &mut crate::core::config::Validator, prefix: &str) {
        v.range(&format!("{prefix}from_s"), self.from_s(), 0.0, 1e9);
        match *self {
            ActuatorFault::Stuck { u_cal_cm2_s_k: u, .. } => {
                v.range(&format!("{prefix}u_cal_cm2_s_k"), u, 0.0, 1.0);
            }
            ActuatorFault::ReportConstant { u_cal_cm2_s_k: u, .. }
            | ActuatorFault::ReportFailSafe { u_cal_cm2_s_k: u, .. } => {
                // A lie may be out of every bound: that is one of the lies.
                v.range(&format!("{prefix}u_cal_cm2_s_k"), u, 0.0, 1e308);
            }
            ActuatorFault::ReportScaled { factor, .. } => {
                v.range(&format!("{prefix}factor"), factor, 0.0, 1e308);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(f: &Faults, n: u64) -> (Vec<u64>, FaultCounts) {
        let mut q = FaultQueue::new(f);
        let mut out = Vec::new();
        for k in 0..n {
            q.release_due(k * 10, |x| out.push(x));
            q.offer(k, k * 10, k, |x| out.push(x));
        }
        q.release_due(u64::MAX, |x| out.push(x));
        (out, q.counts())
    }

    #[test]
    fn every_n_faults_in_their_order_of_precedence() {
        let f = Faults {
            drop_every_n: 3,
            duplicate_every_n: 2,
            reorder_every_n: 5,
            ..Faults::default()
        };
        let (out, c) = run(&f, 11);
        // 3, 6, 9 dropped; 5 held behind 7 (10 is also reorder's: held behind nothing → it is
        // held until the end and never goes); 2, 4, 8 sent twice (6 dropped first).
        assert_eq!(out, vec![0, 1, 2, 2, 4, 4, 7, 5, 8, 8]);
        assert_eq!(
            c,
            FaultCounts {
                offered: 11,
                sent: 10,
                dropped: 3,
                duplicated: 3,
                reordered: 2,
                delayed: 0
            }
        );
    }

    #[test]
    fn a_second_reorder_while_one_is_held_goes_at_once_ahead_of_the_held_one() {
        let f = Faults { reorder_every_n: 1, ..Faults::default() };
        let (out, c) = run(&f, 4);
        // 1 held; 2 would be held too but one already is: 2 goes, then 1; 3 held for good.
        assert_eq!(out, vec![0, 2, 1]);
        assert_eq!((c.reordered, c.sent), (2, 3));
    }

    #[test]
    fn delayed_datagrams_are_released_in_due_order_and_the_draws_are_seeded() {
        let f = Faults { delay_rate: 0.3, delay_ms: 25e-6, seed: 11, ..Faults::default() };
        let (out, c) = run(&f, 1000);
        assert_eq!(out.len(), 1000, "a delay loses nothing");
        assert!((200..400).contains(&c.delayed), "{c:?}");
        // A datagram delayed by 25 ns at 10 ns spacing comes out after the next two.
        let late = out.windows(2).filter(|w| w[1] < w[0]).count() as u64;
        assert!(late > 0 && late <= c.delayed, "{late} {c:?}");
        assert_eq!(run(&f, 1000), (out, c), "same seed, same stream");
        let other = Faults { seed: 12, ..f };
        assert_ne!(run(&other, 1000).0, run(&f, 1000).0);
    }

    #[test]
    fn a_wakeup_in_a_stall_comes_at_its_end_and_chained_stalls_chain() {
        let f = TimingFaults {
            stalls: vec![Stall { from_ns: 10, until_ns: 20 }, Stall { from_ns: 15, until_ns: 30 }],
            delays: vec![ExecDelay { first_tick: 2, last_tick: 10, every_n: 3, delay_ns: 5 }],
        };
        assert_eq!((f.wake_ns(9), f.wake_ns(10), f.wake_ns(19), f.wake_ns(30)), (9, 30, 30, 30));
        let delays: Vec<u64> = (0..12).map(|k| f.delay_ns(k)).collect();
        assert_eq!(delays, vec![0, 0, 0, 5, 0, 0, 5, 0, 0, 5, 0, 0]);
    }

    #[test]
    fn test_hooks_are_a_delay_of_every_nth_tick_and_a_stall_from_a_ticks_start() {
        let h = TestHooks {
            inject_delay_every_n_ticks: 10,
            inject_delay_us: 50,
            stall_at_tick: Some(3),
            stall_ms: 2,
            trend_prefill_points: 0,
        };
        let f = h.timing(1_000_000);
        assert_eq!(f.stalls, vec![Stall { from_ns: 3_000_000, until_ns: 5_000_000 }]);
        assert_eq!((f.delay_ns(0), f.delay_ns(5), f.delay_ns(20)), (50_000, 0, 50_000));
        assert!(TestHooks::default().timing(1_000_000).is_empty());
    }

    #[test]
    fn rates_drop_about_their_fraction() {
        let f = Faults { drop_rate: 0.2, duplicate_rate: 0.05, seed: 3, ..Faults::default() };
        let (out, c) = run(&f, 20_000);
        let lost = c.dropped as f64 / 20_000.0;
        assert!((0.19..0.21).contains(&lost), "{lost}");
        assert_eq!(out.len() as u64, c.offered - c.dropped + c.duplicated);
        assert_eq!(c.sent, out.len() as u64);
    }
}
