//! The controller's tick, written once and without I/O: the core, the grid of starts, the
//! deadline bookkeeping and the phase aligner in one object that takes every reading as an
//! argument. The daemon's real-time loop (`runtime::controller::rt_loop`) and the in-memory
//! closed loop (`runtime::closed_loop`) drive the same object, each with its own clock and
//! datagrams, so every tick-level rule (deadline misses and missed cycles, waiting for and
//! aligning to the samples) is tested once, here, on simulated time.
//!
//! One tick, as a driver runs it (quinn-proto's shape: the driver does the I/O, the object
//! decides):
//!
//! 1. sleep until [`Tick::next_wakeup`], then [`Tick::begin`] with the wakeup's reading;
//! 2. the inputs of the non-real-time side, in this order: a reload
//!    ([`Tick::handle_reconfig`]), then every operator command waiting
//!    ([`Tick::handle_operator`]);
//! 3. hand every datagram waiting to [`Tick::handle_datagram`];
//! 4. while [`Tick::alignment_wait`] answers a deadline, wait for the socket until then and, if
//!    a datagram came, go back to 3 (with alignment off it never answers one);
//! 5. [`Tick::poll_command`] into the send buffer, send it, and [`Tick::finish_tick`] with the
//!    instant it left: the tick's [`TickDone`] (its [`TickRecord`], and what the flight
//!    recorder's poll event needs).
//!
//! At the end, [`Tick::shutdown`] encodes the final fail-safe command. Which ticks push a
//! snapshot of the counters is [`SnapshotPolicy`]'s answer, also pure.

use std::net::SocketAddr;

use crate::core::controller::{ControllerCore, LastSample, Reconfig};
use crate::core::deadline::{DeadlineTracker, Schedule, TickOutcome, TickTiming};
use crate::core::estimator::Estimate;
use crate::core::operator::OperatorCommand;
use crate::core::protocol::{Command, Key, MAX_DATAGRAM, Mode, Reject};
use crate::core::time::{MonoNs, UnixNs};

/// One tick, as recorded for histograms and telemetry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    /// Tick number from 0.
    pub tick: u64,
    /// Timing of the tick.
    pub timing: TickTiming,
    /// Its deadline outcome.
    pub outcome: TickOutcome,
    /// Grid starts skipped after it (missed cycles).
    pub skipped: u64,
    /// Samples accepted during this tick.
    pub new_samples: u32,
    /// Datagrams rejected during this tick.
    pub rejected: u32,
    /// The newest accepted sample (if any so far).
    pub sample: Option<LastSample>,
    /// The filter's estimate.
    pub estimate: Estimate,
    /// β at the last sample.
    pub beta: f64,
    /// U commanded, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// Mode commanded.
    pub mode: Mode,
    /// Fail-safe reasons (bits of `FailSafeReasons`).
    pub reasons: u8,
}

impl TickRecord {
    /// The record of tick `tick`, which sent `cmd`: its deadline figures, the (accepted,
    /// rejected) counts of its drain, and the rest read from the core after the command.
    #[inline]
    pub fn after_command(
        core: &ControllerCore,
        cmd: &Command,
        tick: u64,
        timing: TickTiming,
        outcome: TickOutcome,
        skipped: u64,
        (new_samples, rejected): (u32, u32),
    ) -> Self {
        TickRecord {
            tick,
            timing,
            outcome,
            skipped,
            new_samples,
            rejected,
            sample: core.last_sample(),
            estimate: core.estimate(),
            beta: core.law_output().0,
            u_cal_cm2_s_k: cmd.u_cal_cm2_s_k,
            mode: cmd.mode,
            reasons: core.reasons().bits(),
        }
    }
}

/// The readings of a tick's [`Tick::poll_command`]: what the flight recorder's poll event
/// holds beside the tick's record, so that a replay polls the core as the loop did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Polled {
    /// The monotonic time of the poll.
    pub now: MonoNs,
    /// The wall clock then.
    pub unix: UnixNs,
    /// The run of deadline misses the command was decided with, read before the poll (the
    /// tick's own outcome is not known until [`Tick::finish_tick`]).
    pub misses_before: u64,
}

/// A finished tick ([`Tick::finish_tick`]): its record, its poll's readings, and whether
/// operator commands were applied in it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickDone {
    /// The tick's record.
    pub record: TickRecord,
    /// What its poll read.
    pub poll: Polled,
    /// Operator commands were applied at its start ([`Tick::handle_operator`]).
    pub operated: bool,
}

/// Phase alignment of the ticks to the sample stream (config `align`).
///
/// Most of a round trip is otherwise the wait for the next tick (half a period on average).
/// With alignment the grid is shifted so a tick starts `lead_ns` before a sample is expected,
/// and a tick that finds no sample waits on the socket (ppoll) for at most `max_wait_ns`:
/// the command then leaves right after the sample arrives. The wait counts in the tick's
/// execution time; the deadline still applies to the send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Align {
    /// Start ticks this long before the expected arrival.
    pub lead_ns: u64,
    /// Longest wait for a sample within a tick.
    pub max_wait_ns: u64,
}

impl Align {
    /// The alignment of config `align` (`lead_us`, `max_wait_us`).
    pub fn from_micros(lead_us: u64, max_wait_us: u64) -> Align {
        Align { lead_ns: lead_us * 1000, max_wait_ns: max_wait_us * 1000 }
    }
}

/// Whether a sample sent at `sent_ns` is the one the tick starting at `scheduled_ns` waits
/// for (expected `lead` after the start): sent no earlier than half a period before that.
/// An older one belongs to the tick before.
fn is_this_ticks_sample(sent_ns: u64, scheduled_ns: u64, align: Align, period_ns: u64) -> bool {
    sent_ns >= (scheduled_ns + align.lead_ns).saturating_sub(period_ns / 2)
}

/// Whether the grid's phase is off, `err_ns` being how much later than wanted (`lead` before
/// the expected arrival) the starts come, modulo the period. Late: off as soon as a start
/// would come after the arrival (`err` > `lead`, at least 1 % of a period): the tick then
/// finds its sample instead of waiting for it, and the round trip grows by `err` − `lead`.
/// (A looser band on this side let the grid settle after the arrivals for good; see
/// docs/PERFORMANCE.md.) Early: off beyond a tenth of a period, which the tick spends waiting.
fn phase_is_off(err_ns: u64, align: Align, period_ns: u64) -> bool {
    if err_ns <= period_ns / 2 {
        err_ns > align.lead_ns.max(period_ns / 100)
    } else {
        period_ns - err_ns > period_ns / 10
    }
}

/// The phase aligner (config `align`): which sample is a tick's own, and when and where to
/// shift the grid so the starts stay `lead` before the arrivals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PhaseAligner {
    align: Align,
    period_ns: u64,
    /// When this tick's newest sample left the plant (monotonic), once it has one.
    arrival: Option<u64>,
    /// Samples running on which the phase was off.
    off_phase: u32,
}

impl PhaseAligner {
    /// Off-phase samples running that shift the grid: one late sample of the plant's is
    /// noise, not a phase change.
    pub const OFF_PHASE_RUN: u32 = 3;

    /// An aligner for a grid of `period_ns`.
    pub fn new(align: Align, period_ns: u64) -> Self {
        PhaseAligner { align, period_ns, arrival: None, off_phase: 0 }
    }

    /// Until when a tick that woke at `woke_ns` may wait for its sample.
    pub fn wait_until_ns(&self, woke_ns: u64) -> u64 {
        woke_ns.saturating_add(self.align.max_wait_ns)
    }

    /// Whether the tick starting at `scheduled_ns`, having accepted `accepted` samples so far,
    /// the newest sent at `last_sent_ns` (monotonic), has its own sample and stops waiting.
    /// A sample found at the start may be the previous tick's, one that came after that tick
    /// stopped waiting: answering it without waiting left the loop one sample behind for good,
    /// every tick finding its predecessor's sample.
    pub fn has_its_sample(&self, accepted: u32, last_sent_ns: u64, scheduled_ns: u64) -> bool {
        accepted > 0 && is_this_ticks_sample(last_sent_ns, scheduled_ns, self.align, self.period_ns)
    }

    /// The tick's newest sample left the plant at `sent_ns` (monotonic). From its send stamp:
    /// the same estimate whether the tick waited for it or found it (a ppoll return is late by
    /// our own wakeup latency, and mixing the two made the grid oscillate).
    pub fn on_sample(&mut self, sent_ns: u64) {
        self.arrival = Some(sent_ns);
    }

    /// After a tick, the grid's next start being `next_start_ns`: the start to shift it to, when
    /// the phase was off (`phase_is_off`) on [`Self::OFF_PHASE_RUN`] samples running. A tick
    /// without a sample neither counts nor breaks the run.
    pub fn after_tick(&mut self, next_start_ns: u64) -> Option<u64> {
        let at = self.arrival.take()?;
        let period = self.period_ns;
        let want = at.saturating_sub(self.align.lead_ns) % period;
        let err = (next_start_ns % period + period - want) % period;
        if !phase_is_off(err, self.align, period) {
            self.off_phase = 0;
            return None;
        }
        self.off_phase += 1;
        if self.off_phase < Self::OFF_PHASE_RUN {
            return None;
        }
        self.off_phase = 0;
        Some(next_start_ns - err + if err > period / 2 { period } else { 0 })
    }
}

/// Counters of the tick itself, beside the core's.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickCounters {
    /// Ticks with no new accepted sample.
    pub stale_ticks: u64,
    /// Times the grid was shifted to follow the samples' phase (`align`).
    pub realignments: u64,
    /// Ticks that waited on the socket for a sample (`align`).
    pub waited_for_sample: u64,
}

/// The tick in progress.
#[derive(Debug, Clone, Copy, Default)]
struct Current {
    scheduled_ns: u64,
    woke_ns: u64,
    accepted: u32,
    rejected: u32,
    /// Calls of `alignment_wait` in this tick: a second one follows a wait that ended on a
    /// datagram.
    asked: u32,
    operated: bool,
    /// The command of `poll_command` and its readings, for `finish_tick`.
    polled: Option<(Command, Polled)>,
}

/// The controller's tick: core, schedule, deadlines and alignment (see the module docs).
#[derive(Debug, Clone)]
pub struct Tick {
    core: ControllerCore,
    schedule: Schedule,
    tracker: DeadlineTracker,
    aligner: Option<PhaseAligner>,
    /// Signs the commands; None: unauthenticated.
    key: Option<Key>,
    ticks: u64,
    current: Current,
    counters: TickCounters,
}

impl Tick {
    /// A tick running `core` on `schedule`, its deadlines kept by `tracker`, aligned to the
    /// samples if `align` says so, its commands signed with `key`.
    pub fn new(
        core: ControllerCore,
        schedule: Schedule,
        tracker: DeadlineTracker,
        align: Option<Align>,
        key: Option<Key>,
    ) -> Tick {
        let aligner = align.map(|a| PhaseAligner::new(a, schedule.period_ns()));
        Tick {
            core,
            schedule,
            tracker,
            aligner,
            key,
            ticks: 0,
            current: Current::default(),
            counters: TickCounters::default(),
        }
    }

    /// The grid laid anew, its next start at `first_start` (the period unchanged).
    pub fn lay_grid(&mut self, first_start: MonoNs) {
        self.schedule = Schedule::new(first_start.0, self.schedule.period_ns());
    }

    /// When the next tick is due: sleep until then.
    pub fn next_wakeup(&self) -> MonoNs {
        MonoNs(self.schedule.next_deadline())
    }

    /// The tick due at [`Self::next_wakeup`] starts; the thread woke at `woke`.
    pub fn begin(&mut self, woke: MonoNs) {
        self.current = Current {
            scheduled_ns: self.schedule.next_deadline(),
            woke_ns: woke.0,
            ..Current::default()
        };
    }

    /// A reload (SIGHUP) at the start of the tick, before its operator commands: to the core.
    /// The new ticks between periodic snapshots, for the driver's [`SnapshotPolicy`].
    pub fn handle_reconfig(&mut self, r: &Reconfig) -> u64 {
        self.core.reconfigure(r);
        r.snapshot_every
    }

    /// An operator's command (validated: `core::operator::validate`) at `now`, at the start of
    /// the tick, before its datagrams: to the core ([`ControllerCore::operate`]).
    pub fn handle_operator(&mut self, cmd: &OperatorCommand, now: MonoNs) {
        self.core.operate(cmd, now);
        self.current.operated = true;
    }

    /// One datagram received at `now`, from `src`: to the core, and counted in the tick.
    pub fn handle_datagram(
        &mut self,
        buf: &[u8],
        src: SocketAddr,
        now: MonoNs,
    ) -> Result<(), Reject> {
        let r = self.core.handle_datagram(buf, src, now.0);
        match r {
            Ok(()) => self.current.accepted += 1,
            Err(_) => self.current.rejected += 1,
        }
        r
    }

    /// When the newest accepted sample left the plant, on the monotonic clock (None: its stamp
    /// disagrees with its receipt; [`ControllerCore::last_sample_sent_mono_ns`]).
    fn sample_sent_mono_ns(&self, now: MonoNs, unix: UnixNs) -> Option<u64> {
        self.core.last_sample_sent_mono_ns(now.0, unix.0)
    }

    /// Whether the grid is aligned to the samples (config `align`): only then can
    /// [`Self::alignment_wait`] answer a wait, so a driver without it need not read its
    /// clocks for the question.
    pub fn is_aligned(&self) -> bool {
        self.aligner.is_some()
    }

    /// With alignment on, and this tick's own sample not in yet: the instant until which to
    /// wait for a datagram (then hand it to [`Self::handle_datagram`] and ask again; a wait
    /// that ends with none ends the asking). None: go on to [`Self::poll_command`].
    pub fn alignment_wait(&mut self, now: MonoNs, unix: UnixNs) -> Option<MonoNs> {
        let al = self.aligner.as_ref()?;
        self.current.asked += 1;
        if self.current.asked == 2 {
            self.counters.waited_for_sample += 1;
        }
        let c = &self.current;
        let until = al.wait_until_ns(c.woke_ns);
        // A stamp that disagrees with its receipt cannot place the sample: the aligner stands
        // aside (no wait, no shift) rather than follow it.
        let has = match self.sample_sent_mono_ns(now, unix) {
            Some(sent) => al.has_its_sample(c.accepted, sent, c.scheduled_ns),
            None => true,
        };
        (!has && now.0 < until).then_some(MonoNs(until))
    }

    /// The tick's command, decided at `now` (`unix` on the wall clock) with the consecutive
    /// deadline misses so far, and encoded (signed with the tick's key) into `out`: the command
    /// and the datagram's length.
    pub fn poll_command(
        &mut self,
        now: MonoNs,
        unix: UnixNs,
        out: &mut [u8; MAX_DATAGRAM],
    ) -> (Command, usize) {
        if self.current.accepted > 0 {
            let sent = self.sample_sent_mono_ns(now, unix);
            if let (Some(al), Some(sent)) = (self.aligner.as_mut(), sent) {
                al.on_sample(sent);
            }
        } else {
            self.counters.stale_ticks += 1;
        }
        let misses_before = self.consecutive_misses();
        let cmd = self.core.poll_command(now, unix, misses_before);
        let n = self.core.encode_command(&cmd, self.key.as_ref(), out);
        self.current.polled = Some((cmd, Polled { now, unix, misses_before }));
        (cmd, n)
    }

    /// The tick's command (of [`Self::poll_command`]) left at `sent`: its deadline outcome,
    /// the grid moved past it (and shifted, if the aligner says so), and its record.
    ///
    /// # Panics
    /// Without a [`Self::poll_command`] since [`Self::begin`]: a driver's error.
    pub fn finish_tick(&mut self, sent: MonoNs) -> TickDone {
        let Current { scheduled_ns, woke_ns, accepted, rejected, operated, polled, .. } =
            self.current;
        let (cmd, poll) = polled.expect("Tick::finish_tick follows Tick::poll_command");
        let timing = TickTiming {
            scheduled_ns,
            woke_ns,
            sent_ns: sent.0,
            // The command is the tick's last work: sent and finished are one reading.
            finished_ns: sent.0,
        };
        let outcome = self.tracker.record(&timing);
        let skipped = self.schedule.advance(sent.0);
        self.tracker.record_skipped(skipped);
        if let Some(next) =
            self.aligner.as_mut().and_then(|a| a.after_tick(self.schedule.next_deadline()))
        {
            // A shift is a phase change, not lateness: its skipped starts are not missed
            // cycles.
            self.schedule.realign(next, 0);
            self.schedule.catch_up(sent.0);
            self.counters.realignments += 1;
        }
        let tick = self.ticks;
        self.ticks += 1;
        // Built in the caller's slot: a record made apart and moved in cost a memcpy a tick.
        TickDone {
            record: TickRecord::after_command(
                &self.core,
                &cmd,
                tick,
                timing,
                outcome,
                skipped,
                (accepted, rejected),
            ),
            poll,
            operated,
        }
    }

    /// The final command, on shutdown: fail-safe, so the plant goes safe at once
    /// ([`ControllerCore::shutdown_command`]), encoded into `out` as [`Self::poll_command`]
    /// does. The command and the datagram's length.
    pub fn shutdown(&mut self, out: &mut [u8; MAX_DATAGRAM]) -> (Command, usize) {
        let cmd = self.core.shutdown_command();
        let n = self.core.encode_command(&cmd, self.key.as_ref(), out);
        (cmd, n)
    }

    /// The run of deadline misses up to the last finished tick.
    pub fn consecutive_misses(&self) -> u64 {
        self.tracker.lifetime().consecutive_misses
    }

    /// Ticks finished.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// (accepted, rejected) datagrams of the tick in progress so far.
    pub fn drained(&self) -> (u32, u32) {
        (self.current.accepted, self.current.rejected)
    }

    /// The tick's own counters.
    pub fn counters(&self) -> TickCounters {
        self.counters
    }

    /// The core.
    pub fn core(&self) -> &ControllerCore {
        &self.core
    }

    /// The deadline bookkeeping.
    pub fn deadlines(&self) -> &DeadlineTracker {
        &self.tracker
    }

    /// The deadline bookkeeping, to take its interval snapshot.
    pub fn deadlines_mut(&mut self) -> &mut DeadlineTracker {
        &mut self.tracker
    }

    /// The core replaced by `core` (a restarted daemon) at `now`: the grid starts over at the
    /// next start not yet passed, the deadline counters from nothing.
    pub fn restart_core(&mut self, core: ControllerCore, now: MonoNs) {
        self.core = core;
        let p = self.schedule.period_ns();
        self.schedule.catch_up(now.0);
        self.tracker = DeadlineTracker::new(p, Some(self.tracker.deadline_ns()));
    }

    /// The core, once the ticks are over.
    pub fn into_core(self) -> ControllerCore {
        self.core
    }
}

/// When the real-time loop pushes a snapshot of every counter after a tick, and why: the five
/// triggers, pure. A trigger's "last seen" values move only once its snapshot is pushed
/// ([`Self::pushed`]): a snapshot dropped to a full queue is pushed again at the next tick, so
/// a change of mode, an alarm or an event a peer drove is not lost, only late.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SnapshotPolicy {
    /// Ticks between periodic snapshots (0: none).
    every: u64,
    /// Ticks between status snapshots (0: none).
    status_every: u64,
    /// What the last snapshot pushed showed.
    shown: Shown,
}

/// The values whose change triggers a snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Shown {
    reasons: u8,
    filter_events: u64,
    alarm_changes: u64,
}

/// Why a snapshot is due ([`SnapshotPolicy::due`]); at least one is true.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Triggers {
    /// The periodic report (the interval counters reset with it).
    pub periodic: bool,
    /// The fail-safe reasons changed.
    pub mode_changed: bool,
    /// The filter failed or its consistency monitor fired, or a peer drove a wire event.
    pub filter_event: bool,
    /// A status snapshot: every `status_every` ticks, and after operator commands.
    pub status: bool,
    /// An alarm was raised, cleared or acknowledged.
    pub alarm_event: bool,
    seen: Shown,
}

impl SnapshotPolicy {
    /// Periodic snapshots every `every` ticks and status ones every `status_every` (0: none),
    /// starting from `core` as it is before the first tick.
    pub fn new(core: &ControllerCore, every: u64, status_every: u64) -> Self {
        let shown = Shown { reasons: core.reasons().bits(), filter_events: 0, alarm_changes: 0 };
        SnapshotPolicy { every, status_every, shown }
    }

    /// Periodic snapshots every `every` ticks from now on (a reload).
    pub fn set_every(&mut self, every: u64) {
        self.every = every;
    }

    /// After `ticks` ticks, the core being `core` and operator commands applied in the last
    /// tick if `operated`: the triggers of a snapshot, if one is due.
    pub fn due(&self, ticks: u64, core: &ControllerCore, operated: bool) -> Option<Triggers> {
        let c = core.counters();
        let seen = Shown {
            reasons: core.reasons().bits(),
            // Each of these is logged at once (FILTER_EVENT=restart, inflation, command_gap;
            // the first implausible send stamp, the peer's wire events: `wire_events`).
            filter_events: c.filter_failures
                + c.consistency_inflations
                + c.command_gaps
                + c.wire_events(),
            // Each raise, clear and acknowledgement is logged at once (ALARM=).
            alarm_changes: core.alarms().0.changes(),
        };
        let t = Triggers {
            periodic: self.every > 0 && ticks % self.every == 0,
            mode_changed: seen.reasons != self.shown.reasons,
            filter_event: seen.filter_events != self.shown.filter_events,
            status: operated || (self.status_every > 0 && ticks % self.status_every == 0),
            alarm_event: seen.alarm_changes != self.shown.alarm_changes,
            seen,
        };
        (t.periodic || t.mode_changed || t.filter_event || t.status || t.alarm_event).then_some(t)
    }

    /// The snapshot of `t` was pushed: what it showed is the new "last seen".
    pub fn pushed(&mut self, t: &Triggers) {
        self.shown = t.seen;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::protocol::{self, MAX_DATAGRAM, Sample};
    use crate::runtime::controller::{ControllerConfig, ControllerSetup};

    const US: u64 = 1_000;
    const MS: u64 = 1_000_000;
    const UNIX0: u64 = 1_700_000_000_000_000_000;

    fn aligner() -> PhaseAligner {
        // 1 ms period, starts wanted 50 µs before the arrivals.
        PhaseAligner::new(Align { lead_ns: 50 * US, max_wait_ns: 300 * US }, MS)
    }

    #[test]
    fn the_aligner_waits_for_its_ticks_own_sample() {
        let a = aligner();
        assert_eq!(a.wait_until_ns(10 * MS), 10 * MS + 300 * US);
        // The tick at 10 ms: nothing yet, the previous tick's sample, then its own.
        assert!(!a.has_its_sample(0, 10 * MS + 50 * US, 10 * MS));
        assert!(!a.has_its_sample(1, 9 * MS + 50 * US, 10 * MS));
        assert!(a.has_its_sample(2, 10 * MS + 50 * US, 10 * MS));
    }

    #[test]
    fn three_off_phase_samples_running_shift_the_grid_to_lead_the_arrivals() {
        // Samples leave at k ms + 300 µs; the starts come on the whole ms, 250 µs early.
        let mut a = aligner();
        for k in 10..12 {
            a.on_sample(k * MS + 300 * US);
            assert_eq!(a.after_tick((k + 1) * MS), None, "sample {k}");
        }
        a.on_sample(12 * MS + 300 * US);
        // The next start moves 250 µs on: 50 µs before the next arrival.
        assert_eq!(a.after_tick(13 * MS), Some(13 * MS + 250 * US));
        // The run starts over after a shift.
        a.on_sample(13 * MS + 300 * US);
        assert_eq!(a.after_tick(14 * MS), None);
    }

    #[test]
    fn an_on_phase_sample_breaks_the_run_and_a_tick_without_one_does_not() {
        let mut a = aligner();
        let tick = |a: &mut PhaseAligner, k: u64, next_phase_ns: u64| {
            a.on_sample(k * MS + 300 * US);
            a.after_tick((k + 1) * MS + next_phase_ns)
        };
        assert_eq!(tick(&mut a, 1, 0), None);
        assert_eq!(tick(&mut a, 2, 0), None);
        // On phase: 50 µs before the arrival.
        assert_eq!(tick(&mut a, 3, 250 * US), None);
        assert_eq!(tick(&mut a, 4, 0), None);
        assert_eq!(tick(&mut a, 5, 0), None);
        // A tick without a sample: no arrival to judge.
        assert_eq!(a.after_tick(7 * MS), None);
        assert_eq!(tick(&mut a, 7, 0), Some(8 * MS + 250 * US));
        // Within the tolerances: 40 µs late, or 10 µs early.
        for phase in [290 * US, 240 * US] {
            for k in 10..14 {
                assert_eq!(tick(&mut a, k, phase), None, "phase {phase} ns, sample {k}");
            }
        }
    }

    #[test]
    fn a_start_after_the_arrival_is_off_phase() {
        let mut a = aligner();
        // Starts 100 µs after the arrivals (150 µs later than wanted): the ticks find their
        // samples instead of waiting, and the grid moves back to 50 µs before them.
        for k in 1..3 {
            a.on_sample(k * MS + 300 * US);
            assert_eq!(a.after_tick((k + 1) * MS + 400 * US), None);
        }
        a.on_sample(3 * MS + 300 * US);
        assert_eq!(a.after_tick(4 * MS + 400 * US), Some(4 * MS + 250 * US));
        // A start at the arrival itself is not off.
        for k in 5..9 {
            a.on_sample(k * MS + 300 * US);
            assert_eq!(a.after_tick((k + 1) * MS + 300 * US), None);
        }
    }

    #[test]
    fn the_phase_is_off_once_the_starts_would_follow_the_arrivals() {
        // 1 ms period, starts wanted 50 µs before the arrivals.
        let align = Align { lead_ns: 50_000, max_wait_ns: 300_000 };
        let period = 1_000_000;
        for (err, off) in [
            (0, false),       // on phase
            (50_000, false),  // starts at the arrival
            (50_001, true),   // starts after it: the tick would find its sample
            (90_000, true),   // inside the old tenth-of-a-period band, once let stand
            (500_000, true),  // half a period late
            (500_001, true),  // half a period early
            (899_999, true),  // early by just over a tenth
            (900_000, false), // early by a tenth: waits 150 µs, tolerated
            (999_000, false), // 1 µs early
        ] {
            assert_eq!(phase_is_off(err, align, period), off, "err {err} ns");
        }
        // With no lead the late side still tolerates 1 % of a period of jitter.
        let no_lead = Align { lead_ns: 0, ..align };
        assert!(!phase_is_off(10_000, no_lead, period) && phase_is_off(10_001, no_lead, period));
    }

    #[test]
    fn a_sample_from_the_previous_period_is_not_this_ticks() {
        // 1 ms period, ticks start 50 µs before the expected arrival: the tick at t = 10 ms
        // expects its sample at 10.05 ms and takes anything sent from 9.55 ms on.
        let align = Align { lead_ns: 50_000, max_wait_ns: 300_000 };
        let (start, period) = (10_000_000, 1_000_000);
        for (sent, ours) in [
            (10_050_000, true), // on time
            (9_990_000, true),  // just before the start: already waiting in the socket
            (9_550_000, true),  // the earliest this tick takes
            (9_549_999, false), // the previous tick's
            (9_050_000, false), // the previous tick's, on time for it
            (10_400_000, true), // late, but still this period's
        ] {
            assert_eq!(is_this_ticks_sample(sent, start, align, period), ours, "sent at {sent} ns");
        }
        // Near the clock's origin the window saturates at 0 instead of wrapping.
        assert!(is_this_ticks_sample(0, 0, align, period));
    }

    /// The tick of `cfg`'s core on a grid of `period_ns` from `first_ns`, deadline `deadline_ns`.
    fn tick(period_ns: u64, deadline_ns: u64, first_ns: u64, align: Option<Align>) -> Tick {
        let core =
            ControllerSetup::new("c.json", ControllerConfig::default()).unwrap().core(None, 0);
        let s = Schedule::new(first_ns, period_ns);
        Tick::new(core, s, DeadlineTracker::new(period_ns, Some(deadline_ns)), align, None)
    }

    /// One tick without datagrams: woken at `woke`, its command sent at `sent`.
    fn run_one(t: &mut Tick, woke: u64, sent: u64) -> TickRecord {
        t.begin(MonoNs(woke));
        assert_eq!(t.alignment_wait(MonoNs(woke), UnixNs(UNIX0 + woke)), None);
        let mut out = [0u8; MAX_DATAGRAM];
        t.poll_command(MonoNs(sent), UnixNs(UNIX0 + sent), &mut out);
        t.finish_tick(MonoNs(sent)).record
    }

    #[test]
    fn late_commands_give_exact_miss_and_missed_cycle_counts() {
        // 20 ms period, 15 ms deadline; every 10th tick's command leaves 50 ms late: it misses
        // and the starts at +20 and +40 ms pass meanwhile; the next tick is on time.
        let mut t = tick(20 * MS, 15 * MS, 20 * MS, None);
        let mut start = 20 * MS;
        for k in 0..100u64 {
            let woke = t.next_wakeup().0;
            assert_eq!(woke, start, "tick {k}");
            let late = k % 10 == 0;
            let r = run_one(&mut t, woke, woke + if late { 50 * MS } else { 0 });
            assert_eq!((r.tick, r.outcome.missed, r.skipped), (k, late, if late { 2 } else { 0 }));
            start += (1 + r.skipped) * 20 * MS;
        }
        let d = t.deadlines().lifetime();
        assert_eq!(
            (d.ticks, d.deadline_misses, d.missed_cycles, d.longest_miss_run),
            (100, 10, 20, 1)
        );
        assert_eq!(t.counters().stale_ticks, 100);
    }

    #[test]
    fn a_late_wakeup_misses_once_and_the_starts_slept_through_are_missed_cycles() {
        // The tick due at 1 s wakes at 2 s: a miss, and the 49 starts between pass unserved.
        let mut t = tick(20 * MS, 15 * MS, 1000 * MS, None);
        let r = run_one(&mut t, 2000 * MS, 2000 * MS);
        assert!(r.outcome.missed);
        assert_eq!(
            (r.timing.scheduled_ns, r.skipped, t.next_wakeup()),
            (1000 * MS, 49, MonoNs(2000 * MS))
        );
        assert_eq!(t.consecutive_misses(), 1);
        assert!(!run_one(&mut t, 2000 * MS, 2000 * MS).outcome.missed);
        assert_eq!(t.consecutive_misses(), 0);
    }

    #[test]
    fn an_aligned_tick_waits_for_its_own_sample_and_three_early_starts_shift_the_grid() {
        // Samples leave (and arrive) at k ms + 300 µs; the grid starts on the whole ms.
        let align = Align { lead_ns: 50 * US, max_wait_ns: 300 * US };
        let mut t = tick(MS, MS, MS, Some(align));
        let plant = ControllerConfig::default().plant;
        let mut buf = [0u8; MAX_DATAGRAM];
        let mut sample = |k: u64| {
            let at = k * MS + 300 * US;
            let s = Sample {
                seq: k,
                plant_time_s: k as f64 * 0.1,
                temperature_k: 460.0,
                sent_unix_ns: UNIX0 + at,
            };
            let n = protocol::encode_sample(&s, None, &mut buf);
            (at, buf[..n].to_vec())
        };
        let mut out = [0u8; MAX_DATAGRAM];
        // Sample 0 waits in the socket at tick 0's start (1 ms): the previous period's.
        let (at0, d0) = sample(0);
        let woke = t.next_wakeup().0;
        t.begin(MonoNs(woke));
        t.handle_datagram(&d0, plant, MonoNs(woke)).unwrap();
        let until = t.alignment_wait(MonoNs(woke), UnixNs(UNIX0 + woke));
        assert!(at0 < woke);
        assert_eq!(until, Some(MonoNs(woke + 300 * US)));
        for k in 1..40u64 {
            // The tick's own sample arrives within its wait.
            let (at, d) = sample(k);
            if k > 1 {
                let woke = t.next_wakeup().0;
                t.begin(MonoNs(woke));
                assert!(t.alignment_wait(MonoNs(woke), UnixNs(UNIX0 + woke)).is_some());
            }
            t.handle_datagram(&d, plant, MonoNs(at)).unwrap();
            assert_eq!(t.alignment_wait(MonoNs(at), UnixNs(UNIX0 + at)), None, "sample {k}");
            t.poll_command(MonoNs(at), UnixNs(UNIX0 + at), &mut out);
            let r = t.finish_tick(MonoNs(at)).record;
            assert_eq!(r.sample.unwrap().seq, k);
            // After three samples 250 µs after the starts the grid moved to 50 µs before them.
            let phase = if k < 3 { 0 } else { 250 * US };
            assert_eq!(t.next_wakeup().0 % MS, phase, "after sample {k}");
        }
        let c = t.counters();
        assert_eq!((c.realignments, c.waited_for_sample, c.stale_ticks), (1, 39, 0));
    }

    fn sample_datagram(seq: u64, at: u64, key: Option<&Key>) -> Vec<u8> {
        let s = Sample {
            seq,
            plant_time_s: seq as f64 * 0.1,
            temperature_k: 460.0,
            sent_unix_ns: UNIX0 + at,
        };
        let mut buf = [0u8; MAX_DATAGRAM];
        let n = protocol::encode_sample(&s, key, &mut buf);
        buf[..n].to_vec()
    }

    /// The command leaves encoded and signed with the tick's key, and the tick's end reports
    /// what its poll read: the misses *before* it (here 1, of the late tick before), not the
    /// run after the tick's own outcome (0).
    #[test]
    fn the_poll_encodes_the_command_with_the_ticks_key_and_reports_its_readings() {
        let key = Key::new(b"a 32-byte key for the tests here").unwrap();
        let setup = ControllerSetup::new("c.json", ControllerConfig::default()).unwrap();
        let core = setup.core(Some(key.clone()), 0);
        let tracker = DeadlineTracker::new(20 * MS, Some(15 * MS));
        let mut t =
            Tick::new(core, Schedule::new(20 * MS, 20 * MS), tracker, None, Some(key.clone()));
        let mut out = [0u8; MAX_DATAGRAM];
        t.begin(MonoNs(20 * MS));
        let (_, _) = t.poll_command(MonoNs(70 * MS), UnixNs(UNIX0 + 70 * MS), &mut out);
        assert!(t.finish_tick(MonoNs(70 * MS)).record.outcome.missed);
        let woke = t.next_wakeup();
        t.begin(woke);
        let plant = ControllerConfig::default().plant;
        t.handle_datagram(&sample_datagram(0, woke.0, Some(&key)), plant, woke).unwrap();
        let (cmd, n) = t.poll_command(woke, UnixNs(UNIX0 + woke.0), &mut out);
        assert_eq!(protocol::decode_command(&out[..n], Some(&key)), Ok(cmd));
        assert_eq!(protocol::decode_command(&out[..n], None), Err(Reject::TagUnexpected), "signed");
        let done = t.finish_tick(woke);
        assert_eq!(done.poll, Polled { now: woke, unix: UnixNs(UNIX0 + woke.0), misses_before: 1 });
        assert_eq!((done.record.tick, done.record.new_samples, done.operated), (1, 1, false));
        assert_eq!((done.record.u_cal_cm2_s_k, done.record.mode), (cmd.u_cal_cm2_s_k, cmd.mode));
        assert_eq!(t.consecutive_misses(), 0);
        // The final command: fail-safe, the next in sequence, encoded alike.
        let (last, n) = t.shutdown(&mut out);
        assert_eq!((last.mode, last.seq, last.reply_to), (Mode::FailSafe, cmd.seq + 1, 0));
        assert_eq!(protocol::decode_command(&out[..n], Some(&key)), Ok(last));
    }

    /// The inputs of the non-real-time side go to the core, and the tick they came in is
    /// marked as operated (a status snapshot follows it); the next one is not.
    #[test]
    fn operator_commands_and_a_reload_reach_the_core_at_the_start_of_a_tick() {
        use crate::core::operator::{Action, Authority};
        let setup = ControllerSetup::new("c.json", ControllerConfig::default()).unwrap();
        let mut t = tick(MS, MS, MS, None);
        let mut r = setup.reconfig();
        r.snapshot_every = 7;
        t.begin(t.next_wakeup());
        assert_eq!(t.handle_reconfig(&r), 7);
        let manual = OperatorCommand { id: 3, action: Action::Manual { u_cal_cm2_s_k: 3e-4 } };
        t.handle_operator(&manual, MonoNs(MS));
        let mut out = [0u8; MAX_DATAGRAM];
        let (cmd, _) = t.poll_command(MonoNs(MS), UnixNs(UNIX0 + MS), &mut out);
        assert!(t.finish_tick(MonoNs(MS)).operated);
        let v = t.core().operator_view();
        assert_eq!((v.authority, v.last_applied_id, v.applied), (Authority::Manual, 3, 1));
        // Fail-safe (no sample yet) overrides the manual U.
        assert_eq!(cmd.mode, Mode::FailSafe);
        t.begin(t.next_wakeup());
        t.poll_command(MonoNs(2 * MS), UnixNs(UNIX0 + 2 * MS), &mut out);
        assert!(!t.finish_tick(MonoNs(2 * MS)).operated);
    }

    #[test]
    fn a_snapshot_is_due_on_each_trigger_and_one_not_pushed_is_due_again() {
        let mut t = tick(MS, MS, MS, None);
        let mut p = SnapshotPolicy::new(t.core(), 10, 4);
        let due = |p: &SnapshotPolicy, t: &Tick, ticks, operated| {
            p.due(ticks, t.core(), operated)
                .map(|g| (g.periodic, g.mode_changed, g.filter_event, g.status, g.alarm_event))
        };
        assert_eq!(due(&p, &t, 1, false), None);
        assert_eq!(due(&p, &t, 4, false), Some((false, false, false, true, false)));
        assert_eq!(due(&p, &t, 3, true), Some((false, false, false, true, false)));
        assert_eq!(due(&p, &t, 10, false), Some((true, false, false, false, false)));
        assert_eq!(due(&p, &t, 20, false), Some((true, false, false, true, false)));
        p.set_every(0);
        assert_eq!(due(&p, &t, 10, false), None);
        // The first sample clears `no_samples`: the mode changed.
        let woke = t.next_wakeup();
        t.begin(woke);
        let plant = ControllerConfig::default().plant;
        t.handle_datagram(&sample_datagram(0, woke.0, None), plant, woke).unwrap();
        let mut out = [0u8; MAX_DATAGRAM];
        t.poll_command(woke, UnixNs(UNIX0 + woke.0), &mut out);
        t.finish_tick(woke);
        let g = p.due(1, t.core(), false).unwrap();
        assert!(g.mode_changed && !g.periodic && !g.status);
        // Not pushed (a full queue): due again at the next tick, until it is.
        assert_eq!(p.due(2, t.core(), false), Some(g));
        p.pushed(&g);
        assert_eq!(p.due(2, t.core(), false), None);
    }

    /// Issue 22, point 1: the aligner read the send stamp unchecked, so a plant stamping its
    /// monotonic clock, or a wall clock an hour off, set the grid's phase from garbage (here:
    /// stamps that put every sample 250 µs after the starts, as in the test above, while each
    /// arrived before its tick's start). A stamp that disagrees with the receipt is not used: the
    /// tick answers the sample it has, without waiting, and the grid stays.
    #[test]
    fn a_send_stamp_that_disagrees_with_the_receipt_does_not_steer_the_grid() {
        let align = Align { lead_ns: 50 * US, max_wait_ns: 300 * US };
        let plant = ControllerConfig::default().plant;
        let mut buf = [0u8; MAX_DATAGRAM];
        for off_ns in [0, UNIX0 - 3_600_000 * MS] {
            let mut t = tick(MS, MS, MS, Some(align));
            for k in 1..40u64 {
                let at = k * MS - 100 * US;
                let s = Sample {
                    seq: k,
                    plant_time_s: k as f64 * 0.1,
                    temperature_k: 460.0,
                    sent_unix_ns: off_ns + k * MS + 250 * US,
                };
                let n = protocol::encode_sample(&s, None, &mut buf);
                let woke = t.next_wakeup().0;
                assert_eq!(woke, k * MS, "sample {k}");
                // It arrived before the start and is drained at it.
                assert!(at < woke);
                t.begin(MonoNs(woke));
                t.handle_datagram(&buf[..n], plant, MonoNs(woke)).unwrap();
                assert_eq!(t.alignment_wait(MonoNs(woke), UnixNs(UNIX0 + woke)), None);
                t.poll_command(MonoNs(woke), UnixNs(UNIX0 + woke), &mut buf);
                let r = t.finish_tick(MonoNs(woke)).record;
                assert_eq!(r.sample.unwrap().seq, k);
            }
            let c = t.counters();
            assert_eq!((c.realignments, c.waited_for_sample, c.stale_ticks), (0, 0, 0));
        }
    }
}
