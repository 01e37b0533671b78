//! The real-time thread: a fixed-period loop on absolute deadlines. Per tick: drain the socket
//! (non-blocking), feed the core, send one command, account the deadline, and hand a record
//! to the non-real-time side through a wait-free queue. No allocation, lock, log call or
//! blocking I/O happens in the loop; a full queue drops the record and counts it.
//!
//! The loop is generic over its clock ([`Clock`]) and its socket ([`Datagrams`]) so that the
//! daemon's own loop code, deadline accounting and phase alignment included, can be run on a
//! virtual clock with scripted datagrams and delays (`controller::virtual_rt`): exactly, in
//! simulated time, on the test's thread. The daemon hands it the OS's clock and its UDP socket.
//! The phase aligner's rules are a plain type ([`PhaseAligner`]) for the same reason.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crate::core::consistency::{Inconsistency, WindowStats};
pub use crate::core::controller::Reconfig;
use crate::core::controller::{ControllerCore, CoreCounters, LastSample};
use crate::core::deadline::{DeadlineStats, DeadlineTracker, Schedule, TickOutcome, TickTiming};
use crate::core::estimator::Estimate;
use crate::core::protocol::{self, Command, Key, MAX_DATAGRAM, Mode};
pub use crate::runtime::net::Datagrams;
pub use crate::runtime::os::Clock;
use crate::runtime::recorder::{EventKind, RecEvent};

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
            reasons: core.reasons().0,
        }
    }
}

/// Counters of the loop itself, beside the core's.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoopCounters {
    /// Ticks with no new accepted sample.
    pub stale_ticks: u64,
    /// recv errors other than "would block".
    pub recv_errors: u64,
    /// send errors (the command of that tick was lost).
    pub send_errors: u64,
    /// Tick records dropped because the queue was full.
    pub records_dropped: u64,
    /// Snapshots dropped because their queue was full.
    pub snapshots_dropped: u64,
    /// Flight-recorder events lost because its queue was full (`recorder`).
    pub recorder_events_lost: u64,
    /// Times the grid was shifted to follow the samples' phase (`align`).
    pub realignments: u64,
    /// Ticks that waited on the socket for a sample (`align`).
    pub waited_for_sample: u64,
    /// Ticks whose early wakeup came at or after their start (`rt.spin_us`): the OS's
    /// wakeup latency was longer than the spin window.
    pub spin_overruns: u64,
    /// CPU time of this thread since the loop started, ns (as of the snapshot).
    pub cpu_ns: u64,
    /// Wall time since the loop started, ns (as of the snapshot).
    pub running_ns: u64,
    /// Heap allocations by this thread after its first tick (None: not counted; see
    /// `alloc_count`). Must stay 0.
    pub allocations_after_first_tick: Option<u64>,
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

/// A periodic or event snapshot of every counter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// Ticks so far.
    pub ticks: u64,
    /// Deadline counters over the lifetime.
    pub lifetime: DeadlineStats,
    /// Deadline counters since the previous periodic snapshot.
    pub interval: DeadlineStats,
    /// The core's counters.
    pub core: CoreCounters,
    /// The loop's counters.
    pub looped: LoopCounters,
    /// Fail-safe reasons now.
    pub reasons: u8,
    /// The periodic report (interval counters reset with it).
    pub periodic: bool,
    /// The mode changed at this tick.
    pub mode_changed: bool,
    /// The filter failed or its consistency monitor fired since the previous snapshot.
    pub filter_event: bool,
    /// The consistency monitor's last window and detection (None: no monitor).
    pub consistency: Option<(WindowStats, Option<Inconsistency>)>,
    /// The newest accepted sample.
    pub sample: Option<LastSample>,
    /// The estimate now.
    pub estimate: Estimate,
}

/// Everything the loop needs, moved into its thread.
#[derive(Debug)]
pub struct RtLoop<C: Clock, E: Datagrams> {
    /// The clocks and the sleep.
    pub clock: C,
    /// The socket (non-blocking), bound to `listen`.
    pub socket: E,
    /// Where commands go.
    pub plant: SocketAddr,
    /// Key for outgoing commands.
    pub key: Option<Key>,
    /// The core.
    pub core: ControllerCore,
    /// Grid of starts.
    pub schedule: Schedule,
    /// Deadline bookkeeping.
    pub tracker: DeadlineTracker,
    /// Ticks between periodic snapshots.
    pub snapshot_every: u64,
    /// Tick records out.
    pub records: rtrb::Producer<TickRecord>,
    /// Snapshots out.
    pub snapshots: rtrb::Producer<Snapshot>,
    /// Set to stop the loop.
    pub stop: Arc<AtomicBool>,
    /// Ticks completed: the heartbeat the watchdog watches.
    pub heartbeat: Arc<AtomicU64>,
    /// Send a final fail-safe command on exit.
    pub final_fail_safe: bool,
    /// Run-time changes from the non-real-time side.
    pub reconfig: rtrb::Consumer<Reconfig>,
    /// Phase alignment to the samples; None: a free-running grid.
    pub align: Option<Align>,
    /// Wake this long before each start and spin to it (0: sleep to the start).
    pub spin_ns: u64,
    /// Monotonic time when the loop started (set by `run`).
    pub started_ns: u64,
    /// The thread's CPU time when the loop started (set by `run`).
    pub cpu_at_start_ns: u64,
    /// The flight recorder's real-time end (`crate::runtime::recorder`); None: not recording.
    pub recorder: Option<crate::runtime::recorder::RecorderTx>,
}

/// What the loop leaves behind.
#[derive(Debug, Clone)]
pub struct LoopExit {
    /// The last snapshot.
    pub snapshot: Snapshot,
    /// The core (for its final state).
    pub core: ControllerCore,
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
/// (A tenth of a period on this side too let the grid settle up to 50 µs after the arrivals
/// at 1 kHz, for good: bench/roundtrip.sh, same-CPU layout, round trip 5.6× the floor.)
/// Early: off beyond a tenth of a period, which the tick spends waiting.
fn phase_is_off(err_ns: u64, align: Align, period_ns: u64) -> bool {
    if err_ns <= period_ns / 2 {
        err_ns > align.lead_ns.max(period_ns / 100)
    } else {
        period_ns - err_ns > period_ns / 10
    }
}

/// The phase aligner (config `align`): which sample is a tick's own, and when and where to
/// shift the grid so the starts stay `lead` before the arrivals. Pure: it sees the loop's
/// readings as arguments, so its rules are tested apart from any clock or socket.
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
    /// every tick finding its predecessor's sample (the same-CPU layout of
    /// bench/roundtrip.sh: a round trip of one period).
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

impl<C: Clock, E: Datagrams> RtLoop<C, E> {
    fn snapshot(
        &mut self,
        tick: u64,
        periodic: bool,
        mode_changed: bool,
        counters: &mut LoopCounters,
    ) -> Snapshot {
        counters.cpu_ns = self.clock.thread_cpu_ns().saturating_sub(self.cpu_at_start_ns);
        counters.running_ns = self.clock.monotonic_ns().saturating_sub(self.started_ns);
        counters.recorder_events_lost = self.recorder.as_ref().map_or(0, |r| r.lost());
        let (lifetime, interval) = if periodic {
            self.tracker.snapshot_and_reset_interval()
        } else {
            (self.tracker.lifetime(), self.tracker.interval())
        };
        Snapshot {
            ticks: tick,
            lifetime,
            interval,
            core: *self.core.counters(),
            looped: *counters,
            reasons: self.core.reasons().0,
            periodic,
            mode_changed,
            filter_event: false,
            consistency: self.core.consistency(),
            sample: self.core.last_sample(),
            estimate: self.core.estimate(),
        }
    }

    /// Receive every datagram waiting, feeding the core; (accepted, rejected).
    fn drain(
        &mut self,
        buf: &mut [u8],
        now: u64,
        tick: u64,
        counters: &mut LoopCounters,
    ) -> (u32, u32) {
        let (mut accepted, mut rejected) = (0u32, 0u32);
        loop {
            match self.socket.recv_from(buf) {
                Ok((n, src)) => {
                    if let Some(r) = self.recorder.as_mut() {
                        r.datagram(tick, now, src, &buf[..n]);
                    }
                    match self.core.handle_datagram(&buf[..n], src, now) {
                        Ok(()) => accepted += 1,
                        Err(_) => rejected += 1,
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(_) => {
                    // e.g. ECONNREFUSED from an earlier send while the plant is down.
                    counters.recv_errors += 1;
                    break;
                }
            }
        }
        (accepted, rejected)
    }

    /// When the newest accepted sample left the plant, on our monotonic clock: its send stamp
    /// (the plant's wall clock) less its age on ours. A stamp from the future reads as now.
    fn last_sample_sent_mono_ns(&self) -> u64 {
        let age = self.clock.unix_ns().saturating_sub(self.core.last_sample_sent_unix_ns());
        self.clock.monotonic_ns().saturating_sub(age)
    }

    /// Run until `stop` is set. Call on the thread already set up for real time.
    pub fn run(mut self) -> LoopExit {
        // The grid starts one period from now, after the thread's set-up (mlockall and the
        // stack prefault can take tens of ms): a grid laid before it would make tick 0 late.
        let period = self.schedule.period_ns();
        self.started_ns = self.clock.monotonic_ns();
        self.cpu_at_start_ns = self.clock.thread_cpu_ns();
        self.schedule = Schedule::new(self.started_ns + period, period);
        let mut buf = [0u8; MAX_DATAGRAM + 1];
        let mut out = [0u8; MAX_DATAGRAM];
        let mut counters = LoopCounters::default();
        let mut tick: u64 = 0;
        let mut last_reasons = self.core.reasons().0;
        let mut last_filter_events = 0u64;
        let mut aligner = self.align.map(|a| PhaseAligner::new(a, period));
        let mut allocs_at_first_tick: Option<u64> = None;
        while !self.stop.load(Ordering::Relaxed) {
            let scheduled = self.schedule.next_deadline();
            if !self.clock.sleep_until_ns(scheduled, self.spin_ns) {
                counters.spin_overruns += 1;
            }
            let woke = self.clock.monotonic_ns();
            if let Ok(r) = self.reconfig.pop() {
                self.core.reconfigure(&r);
                self.snapshot_every = r.snapshot_every;
                if let Some(rec) = self.recorder.as_mut() {
                    let mut ev = RecEvent::new(EventKind::Reconfig, tick);
                    ev.now_ns = woke;
                    rec.push(ev);
                }
            }
            let (mut accepted, mut rejected) = self.drain(&mut buf, woke, tick, &mut counters);
            if let Some(al) = aligner.as_mut() {
                // Wait (up to max_wait) until this tick's own sample is in.
                let wait_until = al.wait_until_ns(woke);
                let mut waited = false;
                while !al.has_its_sample(accepted, self.last_sample_sent_mono_ns(), scheduled)
                    && self.clock.monotonic_ns() < wait_until
                    && self.socket.wait_readable_until(wait_until)
                {
                    waited = true;
                    let now = self.clock.monotonic_ns();
                    let (acc, rej) = self.drain(&mut buf, now, tick, &mut counters);
                    (accepted, rejected) = (accepted + acc, rejected + rej);
                }
                if waited {
                    counters.waited_for_sample += 1;
                }
                if accepted > 0 {
                    al.on_sample(self.last_sample_sent_mono_ns());
                }
            }
            if accepted == 0 {
                counters.stale_ticks += 1;
            }
            let (poll_ns, poll_unix_ns) = (self.clock.monotonic_ns(), self.clock.unix_ns());
            let misses = self.tracker.lifetime().consecutive_misses;
            let cmd = self.core.poll_command(poll_ns, poll_unix_ns, misses);
            let n = protocol::encode_command(&cmd, self.key.as_ref(), &mut out);
            if self.socket.send_to(&out[..n], self.plant).is_err() {
                counters.send_errors += 1;
            }
            // The command is the tick's last work: sent and finished are one reading.
            let sent = self.clock.monotonic_ns();
            let timing = TickTiming {
                scheduled_ns: scheduled,
                woke_ns: woke,
                sent_ns: sent,
                finished_ns: sent,
            };
            let outcome = self.tracker.record(&timing);
            let skipped = self.schedule.advance(sent);
            self.tracker.record_skipped(skipped);
            if let Some(next) =
                aligner.as_mut().and_then(|a| a.after_tick(self.schedule.next_deadline()))
            {
                // A shift is a phase change, not lateness: its skipped starts are not missed
                // cycles.
                self.schedule.realign(next, 0);
                self.schedule.catch_up(self.clock.monotonic_ns());
                counters.realignments += 1;
            }
            let record = TickRecord::after_command(
                &self.core,
                &cmd,
                tick,
                timing,
                outcome,
                skipped,
                (accepted, rejected),
            );
            if self.records.push(record).is_err() {
                counters.records_dropped += 1;
            }
            if let Some(rec) = self.recorder.as_mut() {
                let mut ev = RecEvent::new(EventKind::Poll, tick);
                ev.now_ns = poll_ns;
                ev.unix_ns = poll_unix_ns;
                ev.consecutive_misses = misses;
                (ev.scheduled_ns, ev.woke_ns, ev.sent_ns) = (scheduled, woke, sent);
                (ev.missed, ev.skipped) = (outcome.missed, skipped);
                (ev.new_samples, ev.rejected) = (accepted, rejected);
                ev.set_bytes(&out[..n]);
                rec.push(ev);
            }
            tick += 1;
            let reasons = self.core.reasons().0;
            let periodic = self.snapshot_every > 0 && tick % self.snapshot_every == 0;
            let mode_changed = reasons != last_reasons;
            let c = self.core.counters();
            // Each of these is logged at once (FILTER_EVENT=restart, inflation, command_gap).
            let filter_events = c.filter_failures + c.consistency_inflations + c.command_gaps;
            let filter_event = filter_events != last_filter_events;
            if periodic || mode_changed || filter_event {
                last_reasons = reasons;
                last_filter_events = filter_events;
                let mut snap = self.snapshot(tick, periodic, mode_changed, &mut counters);
                snap.filter_event = filter_event;
                if self.snapshots.push(snap).is_err() {
                    counters.snapshots_dropped += 1;
                }
            }
            self.heartbeat.store(tick, Ordering::Release);
            if tick == 1 {
                allocs_at_first_tick = crate::runtime::alloc_count::thread_allocations();
            }
            counters.allocations_after_first_tick = allocs_at_first_tick
                .and_then(|a0| crate::runtime::alloc_count::thread_allocations().map(|a| a - a0));
        }
        if self.final_fail_safe {
            let cmd = self.core.shutdown_command();
            let n = protocol::encode_command(&cmd, self.key.as_ref(), &mut out);
            if let Some(rec) = self.recorder.as_mut() {
                let mut ev = RecEvent::new(EventKind::Shutdown, tick);
                ev.set_bytes(&out[..n]);
                rec.push(ev);
            }
            if self.socket.send_to(&out[..n], self.plant).is_err() {
                counters.send_errors += 1;
            }
        }
        let snapshot = self.snapshot(tick, false, false, &mut counters);
        LoopExit { snapshot, core: self.core }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::faults::{ExecDelay, Stall};
    use crate::core::protocol::Sample;
    use crate::runtime::controller::virtual_rt::{VirtualClock, VirtualSocket};
    use crate::runtime::controller::{ControllerConfig, build_loop};

    const US: u64 = 1_000;
    const MS: u64 = 1_000_000;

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

    /// The daemon's loop, as `cfg` builds it, on a virtual clock from 0 for `ticks` ticks;
    /// `script` sets the socket's arrivals and the timing faults. Its exit and its records.
    fn run_virtual(
        cfg: &ControllerConfig,
        ticks: u64,
        script: impl FnOnce(&mut VirtualClock, &mut VirtualSocket),
    ) -> (LoopExit, Vec<TickRecord>) {
        let (mut clock, mut socket) = VirtualClock::with_socket(0);
        script(&mut clock, &mut socket);
        let core = cfg.core(None, 0).unwrap();
        let (rt_loop, mut ends) = build_loop(cfg, clock, socket, None, core);
        let mut rt_loop = rt_loop;
        rt_loop.socket.stop_after(ticks, ends.stop.clone());
        let exit = rt_loop.run();
        let records = std::iter::from_fn(|| ends.records.pop().ok()).collect();
        (exit, records)
    }

    fn slow_config() -> ControllerConfig {
        ControllerConfig { period_us: 20_000, deadline_us: Some(15_000), ..Default::default() }
    }

    #[test]
    fn injected_compute_delays_give_exact_miss_and_missed_cycle_counts() {
        // Every 10th tick's command leaves 50 ms late: it misses its 15 ms deadline and the
        // starts at +20 and +40 ms pass meanwhile (missed cycles); the next tick is on time.
        let (exit, records) = run_virtual(&slow_config(), 100, |_, socket| {
            socket.delay_sends(ExecDelay {
                first_tick: 0,
                last_tick: u64::MAX,
                every_n: 10,
                delay_ns: 50 * MS,
            });
        });
        let d = exit.snapshot.lifetime;
        assert_eq!(
            (d.ticks, d.deadline_misses, d.missed_cycles, d.longest_miss_run),
            (100, 10, 20, 1)
        );
        assert_eq!(records.len(), 100);
        let mut start = 20 * MS;
        for r in &records {
            let injected = r.tick % 10 == 0;
            assert_eq!(r.timing.scheduled_ns, start, "tick {}", r.tick);
            assert_eq!(r.timing.woke_ns, start, "tick {}", r.tick);
            assert_eq!(r.timing.sent_ns - start, if injected { 50 * MS } else { 0 });
            assert_eq!((r.outcome.missed, r.skipped), (injected, if injected { 2 } else { 0 }));
            start += (1 + r.skipped) * 20 * MS;
        }
        // The last tick's start: the first at 20 ms, then 99 ticks and 20 missed cycles on.
        assert_eq!(records[99].timing.scheduled_ns, (1 + 99 + 20) * 20 * MS);
    }

    #[test]
    fn a_stalled_loop_misses_one_deadline_and_counts_the_starts_it_slept_through() {
        // Stopped from 1 s to 2 s at a 20 ms period: the tick due at 1 s runs at 2 s (a miss)
        // and the 49 starts between pass unserved; the start at 2 s runs on time.
        let (exit, records) = run_virtual(&slow_config(), 100, |clock, _| {
            clock.stalls.push(Stall { from_ns: 1000 * MS, until_ns: 2000 * MS });
        });
        let d = exit.snapshot.lifetime;
        assert_eq!(
            (d.ticks, d.deadline_misses, d.missed_cycles, d.longest_miss_run),
            (100, 1, 49, 1)
        );
        let t = records[49];
        assert_eq!(
            (t.timing.scheduled_ns, t.timing.woke_ns, t.skipped),
            (1000 * MS, 2000 * MS, 49)
        );
        assert!(t.outcome.missed);
        let t = records[50];
        assert_eq!((t.timing.scheduled_ns, t.timing.sent_ns), (2000 * MS, 2000 * MS));
        assert!(!t.outcome.missed);
    }

    #[test]
    fn an_aligned_loop_waits_for_its_samples_and_shifts_its_grid_once() {
        // Samples leave (and arrive) at k ms + 300 µs; the grid starts on the whole ms.
        let cfg = ControllerConfig {
            align: crate::runtime::controller::AlignSpec {
                enabled: true,
                lead_us: 50,
                max_wait_us: 300,
            },
            ..Default::default()
        };
        let (exit, records) = run_virtual(&cfg, 50, |clock, socket| {
            let mut buf = [0u8; MAX_DATAGRAM];
            for k in 0..60u64 {
                let at = k * MS + 300 * US;
                let s = Sample {
                    seq: k,
                    plant_time_s: k as f64 * 0.1,
                    temperature_k: 460.0,
                    sent_unix_ns: clock.unix_at(at),
                };
                let n = protocol::encode_sample(&s, None, &mut buf);
                socket.deliver(at, cfg.plant, &buf[..n]);
            }
        });
        let l = exit.snapshot.looped;
        // Every tick waited for its sample; after three 250 µs-early samples the grid moved
        // to 50 µs before the arrivals, and stayed.
        assert_eq!((l.realignments, l.waited_for_sample, l.stale_ticks), (1, 50, 0));
        for r in &records {
            let (phase, wait) = if r.tick < 3 { (0, 300 * US) } else { (250 * US, 50 * US) };
            assert_eq!(r.timing.scheduled_ns % MS, phase, "tick {}", r.tick);
            assert_eq!(r.timing.sent_ns - r.timing.scheduled_ns, wait, "tick {}", r.tick);
            assert_eq!(r.sample.unwrap().seq, r.tick + 1, "tick {}", r.tick);
        }
        // Tick 0 found sample 0 waiting (sent before its start: not its own) and waited for 1.
        assert_eq!(records[0].new_samples, 2);
        assert!(records[1..].iter().all(|r| r.new_samples == 1));
        assert_eq!(exit.core.counters().samples_ok, 51);
        assert_eq!(exit.snapshot.lifetime.missed_cycles, 0);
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
}
