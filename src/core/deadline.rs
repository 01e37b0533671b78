//! Pure deadline bookkeeping for the fixed-period control loop.
//!
//! The control thread runs one *tick* per period on a fixed grid of absolute start times
//! `start_k = origin + k·period`. Each next start is computed from the previous *scheduled*
//! start, never from "now", so neither the time spent computing nor the wakeup latency ever
//! accumulates: the period does not drift, over any number of ticks. When the loop falls behind
//! (a tick overran, or the thread was not scheduled), the grid starts that have already passed
//! are skipped rather than run back to back; they are counted as *missed cycles*.
//!
//! This module only does arithmetic: no clock reads, no OS calls, no allocation, no logging.
//! All times are `u64` nanoseconds on one monotonic clock, passed in by the caller (the real
//! loop reads them with `rt::monotonic_now_ns`), so everything here is tested in simulated time.
//! All arithmetic saturates: odd inputs (a wakeup before its start, timestamps near `u64::MAX`)
//! give clamped numbers, never a panic.
//!
//! # How the loop uses it
//!
//! ```text
//! let mut schedule = Schedule::new(first_start, period);
//! let mut tracker = DeadlineTracker::new(period, None);
//! loop {
//!     let scheduled = schedule.next_deadline();
//!     sleep_until_ns(scheduled);
//!     let woke = monotonic_now_ns();
//!     // read samples, compute, send the command …
//!     let sent = monotonic_now_ns();
//!     // log, housekeeping …
//!     let finished = monotonic_now_ns();
//!     tracker.record(&TickTiming { scheduled_ns: scheduled, woke_ns: woke, sent_ns: sent, finished_ns: finished });
//!     tracker.record_skipped(schedule.advance(finished));
//! }
//! ```
//!
//! # Definitions
//!
//! For one tick with scheduled start `s`, wakeup `w`, command sent at `c`, work finished at `f`,
//! and a deadline `D` relative to the start (by default one period `P`):
//!
//! - **wakeup latency** = `w − s`, clamped at 0 (a wakeup before the start counts as 0);
//! - **execution time** = `f − w`, clamped at 0;
//! - **deadline miss**: the command went out too late, `c > s + D` (sent exactly at `s + D` is
//!   on time);
//! - **missed cycle**: a grid start that got no tick because the loop was late. When a tick that
//!   started at `s` finishes at `f`, the missed cycles are the grid starts lying strictly between
//!   `s` and `f` (a start exactly at `f` can still run on time), i.e.
//!   `ceil((f − s) / P) − 1` when `f > s`, else 0; equivalently the starts in `[s + P, f)`.
//!   The loop then runs the first start at or after `f`. Every grid start therefore either gets
//!   exactly one tick or is counted exactly once as a missed cycle.
//!
//!   If the thread is stopped for a time `T` right after a tick (after [`Schedule::advance`],
//!   while it sleeps towards start `s'`), it wakes late and runs the tick for `s'` (a late tick,
//!   usually a deadline miss); when that tick finishes, the other starts that passed during the
//!   stop are counted as missed cycles: missed cycles = (starts passed during the stop) − 1.
//!   With `T` = 5.5 periods, 5 starts pass: 1 late tick plus 4 missed cycles.
//! - **consecutive misses**: the number of ticks in the current run of deadline misses. A run
//!   ends with a tick that meets its deadline; missed cycles are not ticks, so they neither
//!   extend nor end a run.

/// The grid of absolute tick start times: `next_start + k·period` for `k = 0, 1, 2, …`.
///
/// Starts are always derived from the previous scheduled start, so the grid is exact
/// (`start_k = first_start + k·period`, no accumulated drift) until [`Schedule::realign`]
/// moves it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    /// Distance between two grid starts, > 0.
    period_ns: u64,
    /// The scheduled start of the next tick (a grid point).
    next_start_ns: u64,
}

impl Schedule {
    /// A grid whose first tick starts at `first_start_ns` and repeats every `period_ns`.
    ///
    /// # Panics
    ///
    /// If `period_ns` is 0 (the configuration layer must reject a zero period).
    pub const fn new(first_start_ns: u64, period_ns: u64) -> Self {
        assert!(period_ns > 0, "the tick period must be > 0 ns");
        Self { period_ns, next_start_ns: first_start_ns }
    }

    /// The period of the grid.
    pub const fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The scheduled start of the next tick: sleep until this instant, then run the tick.
    pub const fn next_deadline(&self) -> u64 {
        self.next_start_ns
    }

    /// Moves past the tick that just finished at `now_ns` (the tick scheduled at
    /// [`next_deadline`](Self::next_deadline)) to the next grid start that has not passed yet,
    /// and returns how many grid starts were skipped on the way (the missed cycles).
    ///
    /// With `s` the start of the finished tick, the new start is the first of
    /// `s + P, s + 2P, …` that is `≥ now_ns`; the starts before it (those strictly before
    /// `now_ns`) are skipped. The count is `ceil((now_ns − s) / P) − 1` for `now_ns > s`, else 0:
    /// 0 for a tick that finished within its period, 1 for one that overran into the next period
    /// by any amount, and so on.
    pub fn advance(&mut self, now_ns: u64) -> u64 {
        self.next_start_ns = self.next_start_ns.saturating_add(self.period_ns);
        self.catch_up(now_ns)
    }

    /// Skips the grid starts that lie strictly before `now_ns` without first stepping one period,
    /// and returns how many were skipped. A start equal to `now_ns` is kept (it can still run on
    /// time). [`advance`](Self::advance) is "step one period, then `catch_up`"; call this directly
    /// after [`realign`](Self::realign) if the new phase may put the next start in the past.
    pub fn catch_up(&mut self, now_ns: u64) -> u64 {
        if now_ns <= self.next_start_ns {
            return 0;
        }
        let late_ns = now_ns - self.next_start_ns;
        // ceil(late / P) without overflow: late ≥ 1 here.
        let skipped = (late_ns - 1) / self.period_ns + 1;
        self.next_start_ns =
            self.next_start_ns.saturating_add(skipped.saturating_mul(self.period_ns));
        skipped
    }

    /// Shifts the grid's phase: the next starts become `anchor_ns + offset_ns + k·period` for
    /// `k = 0, 1, 2, …` (the period is unchanged). Used to align ticks to the arrival of samples:
    /// `anchor_ns` is typically the (expected) arrival time of a sample and `offset_ns` the margin
    /// left for it to arrive. If `anchor_ns + offset_ns` may already be in the past, follow with
    /// [`catch_up`](Self::catch_up) (those skipped starts are a phase change, not lateness, so the
    /// caller decides whether they count as missed cycles).
    pub fn realign(&mut self, anchor_ns: u64, offset_ns: u64) {
        self.next_start_ns = anchor_ns.saturating_add(offset_ns);
    }
}

/// The timestamps of one tick, all on the same monotonic clock (ns).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickTiming {
    /// The scheduled start of the tick (the grid point it slept until).
    pub scheduled_ns: u64,
    /// When the thread actually woke up for this tick.
    pub woke_ns: u64,
    /// When the command was sent; the deadline applies to this instant.
    pub sent_ns: u64,
    /// When the tick's work (including post-send housekeeping) ended.
    pub finished_ns: u64,
}

/// What [`DeadlineTracker::record`] concluded about one tick.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickOutcome {
    /// `woke − scheduled`, clamped at 0.
    pub wakeup_latency_ns: u64,
    /// `finished − woke`, clamped at 0.
    pub exec_ns: u64,
    /// Whether the command was sent after the deadline: `sent > scheduled + deadline`.
    pub missed: bool,
    /// Length of the current run of deadline misses including this tick (lifetime count: a run
    /// that straddles an interval snapshot is not cut); 0 when this tick met its deadline.
    pub consecutive_misses: u64,
}

/// Counters over a span of ticks (the lifetime, or one reporting interval).
///
/// All counters saturate instead of wrapping.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeadlineStats {
    /// Ticks recorded (ticks that ran; missed cycles are not ticks).
    pub ticks: u64,
    /// Ticks whose command was sent after the deadline (`sent > scheduled + deadline`).
    pub deadline_misses: u64,
    /// Grid starts skipped because the loop was late (see the module docs), as reported by
    /// [`Schedule::advance`] through [`DeadlineTracker::record_skipped`].
    pub missed_cycles: u64,
    /// Ticks in the run of deadline misses still going on at the end of the span (0 if the last
    /// tick met its deadline).
    pub consecutive_misses: u64,
    /// The longest run of consecutive deadline misses in the span.
    pub longest_miss_run: u64,
    /// The largest wakeup latency (`woke − scheduled`, clamped at 0) in the span.
    pub max_wakeup_latency_ns: u64,
    /// The largest execution time (`finished − woke`, clamped at 0) in the span.
    pub max_exec_ns: u64,
    /// The sum of execution times in the span, for the mean.
    pub exec_sum_ns: u64,
}

impl DeadlineStats {
    /// All counters zero.
    pub const fn new() -> Self {
        Self {
            ticks: 0,
            deadline_misses: 0,
            missed_cycles: 0,
            consecutive_misses: 0,
            longest_miss_run: 0,
            max_wakeup_latency_ns: 0,
            max_exec_ns: 0,
            exec_sum_ns: 0,
        }
    }

    /// The mean execution time (`exec_sum_ns / ticks`, rounded down), or `None` without ticks.
    pub const fn mean_exec_ns(&self) -> Option<u64> {
        match self.ticks {
            0 => None,
            n => Some(self.exec_sum_ns / n),
        }
    }

    fn add_tick(&mut self, latency_ns: u64, exec_ns: u64, missed: bool) {
        self.ticks = self.ticks.saturating_add(1);
        if missed {
            self.deadline_misses = self.deadline_misses.saturating_add(1);
            self.consecutive_misses = self.consecutive_misses.saturating_add(1);
            self.longest_miss_run = self.longest_miss_run.max(self.consecutive_misses);
        } else {
            self.consecutive_misses = 0;
        }
        self.max_wakeup_latency_ns = self.max_wakeup_latency_ns.max(latency_ns);
        self.max_exec_ns = self.max_exec_ns.max(exec_ns);
        self.exec_sum_ns = self.exec_sum_ns.saturating_add(exec_ns);
    }
}

/// Classifies ticks against their deadline and keeps [`DeadlineStats`] over the lifetime and over
/// the interval since the last [`snapshot_and_reset_interval`](Self::snapshot_and_reset_interval).
///
/// The interval counters are exactly what a fresh tracker would have counted for the ticks and
/// missed cycles recorded since the last snapshot (so a run of misses straddling a snapshot is
/// counted in the interval from its first tick after the snapshot, while the lifetime run and
/// [`TickOutcome::consecutive_misses`] go on).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeadlineTracker {
    period_ns: u64,
    deadline_ns: u64,
    lifetime: DeadlineStats,
    interval: DeadlineStats,
}

impl DeadlineTracker {
    /// A tracker for ticks of `period_ns` whose command must be sent within `deadline_ns` of the
    /// scheduled start; `None` means the deadline is one period.
    pub const fn new(period_ns: u64, deadline_ns: Option<u64>) -> Self {
        let deadline_ns = match deadline_ns {
            Some(d) => d,
            None => period_ns,
        };
        Self {
            period_ns,
            deadline_ns,
            lifetime: DeadlineStats::new(),
            interval: DeadlineStats::new(),
        }
    }

    /// The tick period this tracker was made for.
    pub const fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The deadline, relative to each tick's scheduled start.
    pub const fn deadline_ns(&self) -> u64 {
        self.deadline_ns
    }

    /// Records one tick that ran and classifies it (see the module docs for the definitions).
    pub fn record(&mut self, t: &TickTiming) -> TickOutcome {
        let wakeup_latency_ns = t.woke_ns.saturating_sub(t.scheduled_ns);
        let exec_ns = t.finished_ns.saturating_sub(t.woke_ns);
        let missed = t.sent_ns > t.scheduled_ns.saturating_add(self.deadline_ns);
        self.lifetime.add_tick(wakeup_latency_ns, exec_ns, missed);
        self.interval.add_tick(wakeup_latency_ns, exec_ns, missed);
        TickOutcome {
            wakeup_latency_ns,
            exec_ns,
            missed,
            consecutive_misses: self.lifetime.consecutive_misses,
        }
    }

    /// Records `n` missed cycles (the return value of [`Schedule::advance`]). They are not ticks
    /// and do not touch the run of consecutive deadline misses.
    pub fn record_skipped(&mut self, n: u64) {
        self.lifetime.missed_cycles = self.lifetime.missed_cycles.saturating_add(n);
        self.interval.missed_cycles = self.interval.missed_cycles.saturating_add(n);
    }

    /// The counters over the tracker's whole life.
    pub const fn lifetime(&self) -> DeadlineStats {
        self.lifetime
    }

    /// The counters since the last snapshot (or since creation).
    pub const fn interval(&self) -> DeadlineStats {
        self.interval
    }

    /// Returns `(lifetime, interval)` and starts a new, empty interval.
    pub fn snapshot_and_reset_interval(&mut self) -> (DeadlineStats, DeadlineStats) {
        let snapshot = (self.lifetime, self.interval);
        self.interval = DeadlineStats::new();
        snapshot
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const MS: u64 = 1_000_000;
    const US: u64 = 1_000;

    /// The real loop in simulated time: sleep until the start, wake `latency` later, send the
    /// command `to_send` after waking, finish `to_finish` after sending, then `stall` before the
    /// next sleep (the thread is stopped right after the tick). Each closure gets the tick index.
    struct Sim {
        schedule: Schedule,
        tracker: DeadlineTracker,
        now: u64,
        ticks: u64,
    }

    impl Sim {
        fn new(first: u64, period: u64, deadline: Option<u64>) -> Self {
            Self {
                schedule: Schedule::new(first, period),
                tracker: DeadlineTracker::new(period, deadline),
                now: 0,
                ticks: 0,
            }
        }

        /// Runs one tick; returns its outcome and the missed cycles its `advance` reported.
        fn tick(&mut self, latency: u64, to_send: u64, to_finish: u64) -> (TickOutcome, u64) {
            let scheduled = self.schedule.next_deadline();
            let woke = self.now.max(scheduled) + latency; // sleep_until_ns
            let sent = woke + to_send;
            let finished = sent + to_finish;
            self.now = finished;
            let outcome = self.tracker.record(&TickTiming {
                scheduled_ns: scheduled,
                woke_ns: woke,
                sent_ns: sent,
                finished_ns: finished,
            });
            let skipped = self.schedule.advance(self.now);
            self.tracker.record_skipped(skipped);
            self.ticks += 1;
            (outcome, skipped)
        }

        fn stall(&mut self, d: u64) {
            self.now += d;
        }
    }

    #[test]
    fn on_time_ticks_have_no_misses() {
        let mut sim = Sim::new(5 * MS, MS, None);
        for _ in 0..1000 {
            let (o, skipped) = sim.tick(50 * US, 200 * US, 100 * US);
            assert_eq!(
                o,
                TickOutcome {
                    wakeup_latency_ns: 50 * US,
                    exec_ns: 300 * US,
                    missed: false,
                    consecutive_misses: 0
                }
            );
            assert_eq!(skipped, 0);
        }
        let s = sim.tracker.lifetime();
        assert_eq!(
            s,
            DeadlineStats {
                ticks: 1000,
                deadline_misses: 0,
                missed_cycles: 0,
                consecutive_misses: 0,
                longest_miss_run: 0,
                max_wakeup_latency_ns: 50 * US,
                max_exec_ns: 300 * US,
                exec_sum_ns: 1000 * 300 * US,
            }
        );
        assert_eq!(s.mean_exec_ns(), Some(300 * US));
        assert_eq!(sim.schedule.next_deadline(), 5 * MS + 1000 * MS);
    }

    #[test]
    fn default_deadline_is_one_period_and_boundary_is_on_time() {
        let mut t = DeadlineTracker::new(MS, None);
        assert_eq!(t.deadline_ns(), MS);
        assert_eq!(t.period_ns(), MS);
        let on_boundary =
            TickTiming { scheduled_ns: MS, woke_ns: MS, sent_ns: 2 * MS, finished_ns: 2 * MS };
        assert!(!t.record(&on_boundary).missed);
        let one_ns_late = TickTiming { sent_ns: 2 * MS + 1, ..on_boundary };
        assert!(t.record(&one_ns_late).missed);
        assert_eq!(DeadlineTracker::new(MS, Some(300 * US)).deadline_ns(), 300 * US);
        assert_eq!(DeadlineStats::new().mean_exec_ns(), None);
    }

    #[test]
    fn single_late_tick_within_period_is_a_miss_but_no_missed_cycle() {
        // Deadline 0.5 ms in a 1 ms period: tick 3 sends at 0.7 ms, finishes at 0.8 ms.
        let mut sim = Sim::new(0, MS, Some(500 * US));
        for i in 0..10 {
            let to_send = if i == 3 { 700 * US } else { 100 * US };
            let (o, skipped) = sim.tick(0, to_send, 100 * US);
            assert_eq!(o.missed, i == 3);
            assert_eq!(o.consecutive_misses, u64::from(i == 3));
            assert_eq!(skipped, 0);
        }
        let s = sim.tracker.lifetime();
        assert_eq!((s.ticks, s.deadline_misses, s.missed_cycles), (10, 1, 0));
        assert_eq!((s.consecutive_misses, s.longest_miss_run), (0, 1));
        assert_eq!(s.max_exec_ns, 800 * US);
    }

    #[test]
    fn single_overrunning_tick_misses_and_skips_one_cycle() {
        // Default deadline: tick 2 sends at 1.2 ms and finishes at 1.3 ms into its period.
        let mut sim = Sim::new(0, MS, None);
        let mut starts = [0; 6];
        for (i, start) in starts.iter_mut().enumerate() {
            *start = sim.schedule.next_deadline();
            let (o, skipped) = sim.tick(0, if i == 2 { 1200 * US } else { 100 * US }, 100 * US);
            assert_eq!(o.missed, i == 2);
            assert_eq!(skipped, u64::from(i == 2));
        }
        // The start at 3 ms was skipped; the tick after the overrun runs on the grid at 4 ms.
        assert_eq!(starts, [0, MS, 2 * MS, 4 * MS, 5 * MS, 6 * MS]);
        let s = sim.tracker.lifetime();
        assert_eq!((s.ticks, s.deadline_misses, s.missed_cycles), (6, 1, 1));
    }

    #[test]
    fn tick_meeting_its_deadline_can_still_overrun_into_a_missed_cycle() {
        // Sent at 0.9 ms (on time), but housekeeping runs until 1.1 ms: the 1 ms start is missed.
        let mut sim = Sim::new(0, MS, None);
        let (o, skipped) = sim.tick(0, 900 * US, 200 * US);
        assert!(!o.missed);
        assert_eq!(skipped, 1);
        assert_eq!(sim.schedule.next_deadline(), 2 * MS);
        let s = sim.tracker.lifetime();
        assert_eq!((s.deadline_misses, s.missed_cycles), (0, 1));
    }

    #[test]
    fn stall_of_five_and_a_half_periods_after_a_tick() {
        // The thread is stopped for D = 5.5 periods right after tick 0 (after advance, while it
        // sleeps towards the 1 ms start). Starts at 1, 2, 3, 4 and 5 ms pass during the stop:
        // it wakes for the 1 ms start (one late tick), and the other 4 are missed cycles.
        let p = MS;
        let mut sim = Sim::new(0, p, None);
        let (o, skipped) = sim.tick(0, 10 * US, 10 * US);
        assert_eq!((o.missed, skipped), (false, 0));
        let stop_begins = sim.now;
        let stop = 11 * p / 2;
        sim.stall(stop);
        let passed = (1..10).map(|k| k * p).filter(|&t| t > stop_begins && t <= sim.now).count();
        assert_eq!(passed, 5);

        let (late, skipped) = sim.tick(0, 10 * US, 10 * US);
        assert!(late.missed);
        assert_eq!(late.wakeup_latency_ns, stop_begins + stop - p);
        assert_eq!(skipped, passed as u64 - 1);
        assert_eq!(sim.schedule.next_deadline(), 6 * p);

        let (o, skipped) = sim.tick(0, 10 * US, 10 * US);
        assert_eq!((o.missed, o.wakeup_latency_ns, skipped), (false, 0, 0));
        let s = sim.tracker.lifetime();
        assert_eq!((s.ticks, s.deadline_misses, s.missed_cycles), (3, 1, 4));
        assert_eq!(s.longest_miss_run, 1);
        // Every start from 0 to 6 ms is either a tick or a missed cycle.
        assert_eq!(s.ticks + s.missed_cycles, 7);
    }

    #[test]
    fn stall_between_finishing_a_tick_and_advancing_skips_every_passed_start() {
        // Complementary case: stopped before `advance` runs (after the finish stamp). Nothing wakes
        // for a passed start, so all 5 starts that passed are missed cycles and no tick is late.
        let p = MS;
        let mut schedule = Schedule::new(0, p);
        let mut tracker = DeadlineTracker::new(p, None);
        let t = TickTiming { scheduled_ns: 0, woke_ns: 0, sent_ns: 10 * US, finished_ns: 20 * US };
        assert!(!tracker.record(&t).missed);
        let skipped = schedule.advance(20 * US + 11 * p / 2);
        tracker.record_skipped(skipped);
        assert_eq!(skipped, 5);
        assert_eq!(schedule.next_deadline(), 6 * p);
        assert_eq!(tracker.lifetime().missed_cycles, 5);
        assert_eq!(tracker.lifetime().deadline_misses, 0);
    }

    #[test]
    fn compute_delay_every_kth_tick() {
        // Every 7th tick computes for 1.2 ms in a 1 ms period: a miss plus one skipped start each.
        let (k, n) = (7, 700);
        let mut sim = Sim::new(0, MS, None);
        for i in 0..n {
            let delayed = i % k == k - 1;
            let (o, skipped) =
                sim.tick(20 * US, if delayed { 1200 * US } else { 150 * US }, 30 * US);
            assert_eq!(o.missed, delayed, "tick {i}");
            assert_eq!(skipped, u64::from(delayed), "tick {i}");
        }
        let s = sim.tracker.lifetime();
        assert_eq!(s.ticks, n);
        assert_eq!(s.deadline_misses, n / k);
        assert_eq!(s.missed_cycles, n / k);
        assert_eq!(s.longest_miss_run, 1);
        assert_eq!(s.consecutive_misses, 1); // the last tick (i = 699) was a delayed one
        assert_eq!(s.max_exec_ns, 1230 * US);
        assert_eq!(s.ticks + s.missed_cycles, sim.schedule.next_deadline() / MS);
    }

    fn timing(scheduled: u64, sent: u64) -> TickTiming {
        TickTiming { scheduled_ns: scheduled, woke_ns: scheduled, sent_ns: sent, finished_ns: sent }
    }

    /// Feeds a pattern of ticks (`true` = deadline miss) to a tracker, one period apart, and
    /// returns the consecutive-miss count after each.
    fn feed<const N: usize>(t: &mut DeadlineTracker, pattern: [bool; N]) -> [u64; N] {
        let p = t.period_ns();
        pattern.map(|miss| {
            let s = t.lifetime().ticks * p;
            t.record(&timing(s, if miss { s + p + 1 } else { s + p / 2 })).consecutive_misses
        })
    }

    #[test]
    fn consecutive_runs_and_the_longest_run() {
        let mut t = DeadlineTracker::new(MS, None);
        let runs = feed(&mut t, [true, true, false, true, true, true, false, true]);
        assert_eq!(runs, [1, 2, 0, 1, 2, 3, 0, 1]);
        let s = t.lifetime();
        assert_eq!((s.deadline_misses, s.consecutive_misses, s.longest_miss_run), (6, 1, 3));

        // Missed cycles between two misses neither end nor extend the run.
        t.record_skipped(4);
        assert_eq!(feed(&mut t, [true]), [2]);
        t.record_skipped(2);
        assert_eq!(feed(&mut t, [true, true]), [3, 4]);
        let s = t.lifetime();
        assert_eq!((s.consecutive_misses, s.longest_miss_run, s.missed_cycles), (4, 4, 6));
        assert_eq!(s.ticks, 11);

        // Only a tick that meets its deadline ends the run.
        assert_eq!(feed(&mut t, [false]), [0]);
        assert_eq!(t.lifetime().consecutive_misses, 0);
        assert_eq!(t.lifetime().longest_miss_run, 4);
    }

    #[test]
    fn interval_vs_lifetime_after_a_snapshot() {
        let mut t = DeadlineTracker::new(MS, None);
        feed(&mut t, [false, true, true, true, false, true, true]);
        t.record_skipped(3);
        let (life, interval) = t.snapshot_and_reset_interval();
        assert_eq!(life, interval);
        assert_eq!((life.ticks, life.deadline_misses, life.missed_cycles), (7, 5, 3));
        assert_eq!((life.consecutive_misses, life.longest_miss_run), (2, 3));
        assert_eq!(t.interval(), DeadlineStats::new());

        // The run of 2 goes on across the snapshot: lifetime sees 2 + 2, the interval only 2.
        let runs = feed(&mut t, [true, true, false, false]);
        assert_eq!(runs, [3, 4, 0, 0]);
        t.record_skipped(1);
        let (life, interval) = t.snapshot_and_reset_interval();
        assert_eq!((life.ticks, life.deadline_misses, life.missed_cycles), (11, 7, 4));
        assert_eq!((life.consecutive_misses, life.longest_miss_run), (0, 4));
        assert_eq!((interval.ticks, interval.deadline_misses, interval.missed_cycles), (4, 2, 1));
        assert_eq!((interval.consecutive_misses, interval.longest_miss_run), (0, 2));
        assert_eq!(interval.max_exec_ns, MS + 1);
        assert_eq!(interval.exec_sum_ns, 2 * (MS + 1) + 2 * (MS / 2));

        // An empty interval.
        let (life2, interval) = t.snapshot_and_reset_interval();
        assert_eq!(life2, life);
        assert_eq!(interval, DeadlineStats::new());
        assert_eq!(interval.mean_exec_ns(), None);
    }

    #[test]
    fn interval_equals_a_fresh_tracker_over_the_same_ticks() {
        let head = [true, false, true, true];
        let tail = [false, true, true, true, false, true];
        let mut t = DeadlineTracker::new(MS, None);
        feed(&mut t, head);
        t.snapshot_and_reset_interval();
        feed(&mut t, tail);
        // Same durations as the tracker saw after the snapshot (the scheduled times differ by an
        // offset, which none of the counters depend on).
        let mut fresh = DeadlineTracker::new(MS, None);
        feed(&mut fresh, tail);
        assert_eq!(t.interval(), fresh.lifetime());
    }

    #[test]
    fn grid_never_drifts_over_a_million_ticks() {
        let period = 1_000_003; // a prime number of ns, so rounding errors would show
        let first = 123_456_789;
        let mut sim = Sim::new(first, period, None);
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        for i in 0..1_000_000u64 {
            // Jittered latency and compute; every 10_000th tick overruns by 2.5 periods.
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let latency = x % (50 * US);
            let compute = if i % 10_000 == 9_999 { 5 * period / 2 } else { (x >> 20) % (400 * US) };
            let scheduled = sim.schedule.next_deadline();
            assert_eq!((scheduled - first) % period, 0, "tick {i} is off the grid");
            sim.tick(latency, compute, 1);
        }
        let s = sim.tracker.lifetime();
        assert_eq!(s.ticks, 1_000_000);
        assert_eq!(s.missed_cycles, 100 * 2);
        assert_eq!(s.deadline_misses, 100);
        // start_k = first + k·period exactly, k = ticks run + starts skipped.
        assert_eq!(sim.schedule.next_deadline(), first + (s.ticks + s.missed_cycles) * period);
    }

    #[test]
    fn advance_counts_starts_strictly_before_now() {
        let mut s = Schedule::new(1000, 100);
        assert_eq!(s.period_ns(), 100);
        assert_eq!(s.advance(1099), 0); // finished before the next start
        assert_eq!(s.next_deadline(), 1100);
        assert_eq!(s.advance(1200), 0); // finished exactly on the next start: still on time
        assert_eq!(s.next_deadline(), 1200);
        assert_eq!(s.advance(1301), 1); // 1300 passed
        assert_eq!(s.next_deadline(), 1400);
        assert_eq!(s.advance(1800), 3); // 1500, 1600, 1700 passed; 1800 runs on time
        assert_eq!(s.next_deadline(), 1800);
        assert_eq!(s.advance(0), 0); // a clock going backwards just steps one period
        assert_eq!(s.next_deadline(), 1900);
        assert_eq!(s.catch_up(1900), 0);
        assert_eq!(s.catch_up(2150), 3);
        assert_eq!(s.next_deadline(), 2200);
    }

    #[test]
    fn realign_shifts_the_phase_of_the_grid() {
        let mut s = Schedule::new(0, MS);
        s.advance(100 * US);
        s.realign(1_234 * US, 300 * US);
        assert_eq!(s.next_deadline(), 1_534 * US);
        for k in 1..=5 {
            assert_eq!(s.advance(s.next_deadline() + 100 * US), 0);
            assert_eq!(s.next_deadline(), 1_534 * US + k * MS);
        }
        // Realigned into the past: catch_up skips to the first start at or after now.
        s.realign(1_000 * US, 0);
        assert_eq!(s.catch_up(3_500 * US), 3);
        assert_eq!(s.next_deadline(), 4_000 * US);
    }

    #[test]
    fn odd_inputs_saturate() {
        let mut t = DeadlineTracker::new(MS, None);
        // Woke before scheduled, sent before woke, finished before woke.
        let o = t.record(&TickTiming {
            scheduled_ns: 10 * MS,
            woke_ns: 9 * MS,
            sent_ns: 0,
            finished_ns: 0,
        });
        assert_eq!(
            o,
            TickOutcome { wakeup_latency_ns: 0, exec_ns: 0, missed: false, consecutive_misses: 0 }
        );
        // Near u64::MAX: scheduled + deadline saturates, so nothing can be late.
        let max = u64::MAX;
        let o = t.record(&TickTiming {
            scheduled_ns: max - 1,
            woke_ns: max,
            sent_ns: max,
            finished_ns: max,
        });
        assert_eq!((o.wakeup_latency_ns, o.exec_ns, o.missed), (1, 0, false));
        let o =
            t.record(&TickTiming { scheduled_ns: 0, woke_ns: 0, sent_ns: max, finished_ns: max });
        assert_eq!((o.exec_ns, o.missed), (max, true));
        t.record(&TickTiming { scheduled_ns: 0, woke_ns: 0, sent_ns: max, finished_ns: max });
        assert_eq!(t.lifetime().exec_sum_ns, max);
        t.record_skipped(max);
        t.record_skipped(max);
        assert_eq!(t.lifetime().missed_cycles, max);
        assert_eq!(DeadlineTracker::new(0, None).deadline_ns(), 0);

        let mut s = Schedule::new(max - 10, 7);
        assert_eq!(s.advance(0), 0);
        assert_eq!(s.next_deadline(), max - 3);
        assert_eq!(s.advance(0), 0);
        assert_eq!(s.next_deadline(), max);
        assert_eq!(s.advance(max), 0);
        assert_eq!(s.next_deadline(), max);
        let mut s = Schedule::new(0, 1);
        assert_eq!(s.advance(max), max - 1);
        assert_eq!(s.next_deadline(), max);
        let mut s = Schedule::new(0, max);
        assert_eq!(s.advance(max), 0);
        assert_eq!(s.advance(max), 0);
        assert_eq!(s.next_deadline(), max);
    }

    #[test]
    #[should_panic(expected = "period must be > 0")]
    fn zero_period_is_rejected() {
        let _ = Schedule::new(0, 0);
    }

    proptest! {
        #[test]
        fn arbitrary_timings_never_panic_and_stay_consistent(
            period in any::<u64>(),
            deadline in proptest::option::of(any::<u64>()),
            ticks in proptest::array::uniform16(any::<(u64, u64, u64, u64, u64)>()),
            snapshot_at in 0usize..16,
        ) {
            let mut t = DeadlineTracker::new(period, deadline);
            for (i, &(scheduled_ns, woke_ns, sent_ns, finished_ns, skipped)) in ticks.iter().enumerate() {
                if i == snapshot_at {
                    t.snapshot_and_reset_interval();
                }
                let o = t.record(&TickTiming { scheduled_ns, woke_ns, sent_ns, finished_ns });
                prop_assert_eq!(o.missed, o.consecutive_misses > 0);
                t.record_skipped(skipped);
                for s in [t.lifetime(), t.interval()] {
                    prop_assert!(s.deadline_misses <= s.ticks);
                    prop_assert!(s.consecutive_misses <= s.longest_miss_run);
                    prop_assert!(s.longest_miss_run <= s.deadline_misses);
                    prop_assert!(s.max_exec_ns <= s.exec_sum_ns);
                }
                let (life, interval) = (t.lifetime(), t.interval());
                prop_assert!(interval.ticks <= life.ticks);
                prop_assert!(interval.deadline_misses <= life.deadline_misses);
                prop_assert!(interval.missed_cycles <= life.missed_cycles);
                prop_assert!(interval.consecutive_misses <= life.consecutive_misses);
                prop_assert!(interval.longest_miss_run <= life.longest_miss_run);
            }
        }

        #[test]
        fn arbitrary_schedule_inputs_never_panic(
            first in any::<u64>(),
            period in 1..=u64::MAX,
            steps in proptest::array::uniform16(any::<(u64, bool, u64, u64)>()),
        ) {
            let mut s = Schedule::new(first, period);
            for &(now, realign, anchor, offset) in &steps {
                if realign {
                    s.realign(anchor, offset);
                }
                let before = s.next_deadline();
                let skipped = s.advance(now);
                let after = s.next_deadline();
                prop_assert!(after >= before);
                if after < u64::MAX {
                    // Unsaturated: exactly skipped + 1 periods on, and every skipped start < now.
                    prop_assert_eq!(after - before, (skipped + 1) * period);
                    prop_assert!(after >= now);
                    prop_assert!(skipped == 0 || after - period < now);
                }
            }
        }

        #[test]
        fn every_grid_start_is_a_tick_or_a_missed_cycle(
            period in 1_000u64..10_000_000,
            work in proptest::array::uniform32((0u64..30_000_000, 0u64..2_000_000, 0u64..30_000_000)),
        ) {
            let mut sim = Sim::new(period, period, None);
            for &(compute, housekeeping, stall) in &work {
                sim.tick(0, compute, housekeeping);
                sim.stall(stall);
            }
            let s = sim.tracker.lifetime();
            prop_assert_eq!(s.ticks, 32);
            prop_assert_eq!(sim.ticks, 32);
            prop_assert_eq!(sim.schedule.next_deadline(), period + (s.ticks + s.missed_cycles) * period);
        }
    }
}
