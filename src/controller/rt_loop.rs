//! The real-time thread: a fixed-period loop on absolute deadlines. Per tick: drain the socket
//! (non-blocking), feed the core, send one command, account the deadline, and hand a record
//! to the non-real-time side through a wait-free queue. No allocation, lock, log call or
//! blocking I/O happens in the loop; a full queue drops the record and counts it.

use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crate::consistency::{Inconsistency, WindowStats};
use crate::controller::core::{ControllerCore, CoreCounters, LastSample};
use crate::deadline::{DeadlineStats, DeadlineTracker, Schedule, TickOutcome, TickTiming};
use crate::estimator::Estimate;
use crate::protocol::{self, Key, MAX_DATAGRAM, Mode};
use crate::rt;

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

/// A compute delay injected for tests of the deadline accounting (never in production).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InjectDelay {
    /// Every n-th tick (0: off), counted from tick 0.
    pub every_n_ticks: u64,
    /// Added before the command is sent, ns.
    pub delay_ns: u64,
    /// From this tick on, the loop stops ticking (sleeps) for `stall_ns` once: a stalled loop.
    pub stall_at_tick: Option<u64>,
    /// How long the stall lasts, ns.
    pub stall_ns: u64,
}

/// Settings changed at run time (SIGHUP), handed to the loop through a wait-free queue.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reconfig {
    /// The control law (bounds, Q, ε).
    pub law: crate::control::BangBang<2, 1>,
    /// Ticks between periodic snapshots.
    pub snapshot_every: u64,
    /// U in open-loop mode.
    pub open_loop_u_cal_cm2_s_k: f64,
    /// U in fail-safe mode.
    pub fail_safe_u_cal_cm2_s_k: f64,
    /// Bounds of U.
    pub u_bounds_cal_cm2_s_k: (f64, f64),
}

/// Everything the loop needs, moved into its thread.
#[derive(Debug)]
pub struct RtLoop {
    /// The socket (non-blocking), bound to `listen`.
    pub socket: UdpSocket,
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
    /// Test hook.
    pub inject: InjectDelay,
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

impl RtLoop {
    fn snapshot(
        &mut self,
        tick: u64,
        periodic: bool,
        mode_changed: bool,
        counters: &mut LoopCounters,
    ) -> Snapshot {
        counters.cpu_ns = rt::thread_cpu_time_ns().saturating_sub(self.cpu_at_start_ns);
        counters.running_ns = rt::monotonic_now_ns().saturating_sub(self.started_ns);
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
    fn drain(&mut self, buf: &mut [u8], now: u64, counters: &mut LoopCounters) -> (u32, u32) {
        let (mut accepted, mut rejected) = (0u32, 0u32);
        loop {
            match self.socket.recv_from(buf) {
                Ok((n, src)) => match self.core.handle_datagram(&buf[..n], src, now) {
                    Ok(()) => accepted += 1,
                    Err(_) => rejected += 1,
                },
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
        let age = rt::realtime_now_unix_ns().saturating_sub(self.core.last_sample_sent_unix_ns());
        rt::monotonic_now_ns().saturating_sub(age)
    }

    /// Run until `stop` is set. Call on the thread already set up for real time.
    pub fn run(mut self) -> LoopExit {
        // The grid starts one period from now, after the thread's set-up (mlockall and the
        // stack prefault can take tens of ms): a grid laid before it would make tick 0 late.
        let period = self.schedule.period_ns();
        self.started_ns = rt::monotonic_now_ns();
        self.cpu_at_start_ns = rt::thread_cpu_time_ns();
        self.schedule = Schedule::new(self.started_ns + period, period);
        let mut buf = [0u8; MAX_DATAGRAM + 1];
        let mut out = [0u8; MAX_DATAGRAM];
        let mut counters = LoopCounters::default();
        let mut tick: u64 = 0;
        let mut last_reasons = self.core.reasons().0;
        let mut last_filter_events = 0u64;
        let mut stalled = false;
        let mut arrival: Option<u64> = None;
        let mut off_phase = 0u32;
        let mut allocs_at_first_tick: Option<u64> = None;
        while !self.stop.load(Ordering::Relaxed) {
            let scheduled = self.schedule.next_deadline();
            if !rt::sleep_until_ns_spinning(scheduled, self.spin_ns) {
                counters.spin_overruns += 1;
            }
            let woke = rt::monotonic_now_ns();
            if let Ok(r) = self.reconfig.pop() {
                self.core.reconfigure(&r);
                self.snapshot_every = r.snapshot_every;
            }
            if !stalled && self.inject.stall_at_tick == Some(tick) {
                stalled = true;
                rt::sleep_until_ns(woke + self.inject.stall_ns);
            }
            let (mut accepted, mut rejected) = self.drain(&mut buf, woke, &mut counters);
            if let Some(a) = self.align {
                // Wait (up to max_wait) until this tick's own sample is in. A sample found
                // at the start may be the previous tick's, one that came after that tick
                // stopped waiting: answering it without waiting left the loop one sample
                // behind for good, every tick finding its predecessor's sample (the same-CPU
                // layout of bench/roundtrip.sh: a round trip of one period).
                let wait_until = woke + a.max_wait_ns;
                let mut waited = false;
                while !(accepted > 0
                    && is_this_ticks_sample(self.last_sample_sent_mono_ns(), scheduled, a, period))
                    && rt::monotonic_now_ns() < wait_until
                    && crate::net::wait_readable_until(&self.socket, wait_until)
                {
                    waited = true;
                    let (acc, rej) = self.drain(&mut buf, rt::monotonic_now_ns(), &mut counters);
                    (accepted, rejected) = (accepted + acc, rejected + rej);
                }
                if waited {
                    counters.waited_for_sample += 1;
                }
                if accepted > 0 {
                    // When the sample left the plant, from its send stamp: the same estimate
                    // whether we waited for it or found it (a ppoll return is late by our
                    // own wakeup latency, and mixing the two made the grid oscillate).
                    arrival = Some(self.last_sample_sent_mono_ns());
                }
            }
            if accepted == 0 {
                counters.stale_ticks += 1;
            }
            if self.inject.every_n_ticks > 0 && tick % self.inject.every_n_ticks == 0 {
                rt::sleep_until_ns(rt::monotonic_now_ns() + self.inject.delay_ns);
            }
            let now = rt::monotonic_now_ns();
            let cmd = self.core.poll_command(
                now,
                rt::realtime_now_unix_ns(),
                self.tracker.lifetime().consecutive_misses,
            );
            let n = protocol::encode_command(&cmd, self.key.as_ref(), &mut out);
            if self.socket.send_to(&out[..n], self.plant).is_err() {
                counters.send_errors += 1;
            }
            // The command is the tick's last work: sent and finished are one reading.
            let sent = rt::monotonic_now_ns();
            let (beta, _) = self.core.law_output();
            let timing = TickTiming {
                scheduled_ns: scheduled,
                woke_ns: woke,
                sent_ns: sent,
                finished_ns: sent,
            };
            let outcome = self.tracker.record(&timing);
            let skipped = self.schedule.advance(sent);
            self.tracker.record_skipped(skipped);
            if let (Some(a), Some(at)) = (self.align, arrival.take()) {
                // Keep the starts `lead` before the arrivals: shift the grid when the phase is
                // off (`phase_is_off`) on three samples running (one late sample of the
                // plant's is noise, not a phase change). A shift is a phase change, not
                // lateness: its skipped starts are not missed cycles.
                let period = self.schedule.period_ns();
                let want = at.saturating_sub(a.lead_ns) % period;
                let have = self.schedule.next_deadline() % period;
                let err = (have + period - want) % period;
                if phase_is_off(err, a, period) {
                    off_phase += 1;
                } else {
                    off_phase = 0;
                }
                if off_phase >= 3 {
                    off_phase = 0;
                    let next = self.schedule.next_deadline() - err
                        + if err > period / 2 { period } else { 0 };
                    self.schedule.realign(next, 0);
                    self.schedule.catch_up(rt::monotonic_now_ns());
                    counters.realignments += 1;
                }
            }
            let record = TickRecord {
                tick,
                timing,
                outcome,
                skipped,
                new_samples: accepted,
                rejected,
                sample: self.core.last_sample(),
                estimate: self.core.estimate(),
                beta,
                u_cal_cm2_s_k: cmd.u_cal_cm2_s_k,
                mode: cmd.mode,
                reasons: self.core.reasons().0,
            };
            if self.records.push(record).is_err() {
                counters.records_dropped += 1;
            }
            tick += 1;
            let reasons = self.core.reasons().0;
            let periodic = self.snapshot_every > 0 && tick % self.snapshot_every == 0;
            let mode_changed = reasons != last_reasons;
            let c = self.core.counters();
            let filter_events = c.filter_failures + c.consistency_inflations;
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
                allocs_at_first_tick = crate::alloc_count::thread_allocations();
            }
            counters.allocations_after_first_tick = allocs_at_first_tick
                .and_then(|a0| crate::alloc_count::thread_allocations().map(|a| a - a0));
        }
        if self.final_fail_safe {
            let cmd = self.core.shutdown_command();
            let n = protocol::encode_command(&cmd, self.key.as_ref(), &mut out);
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
