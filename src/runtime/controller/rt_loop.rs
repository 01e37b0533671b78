//! The real-time thread: a fixed-period loop on absolute deadlines. Per tick: sleep, hand the
//! reload and the operator's commands, then the datagrams received (non-blocking) to the tick
//! ([`Tick`], `core::tick`), send its command, and push its record (and, when
//! [`SnapshotPolicy`] says so, a snapshot) to the non-real-time side through wait-free queues.
//! Every decision of the tick (deadlines, missed cycles, phase alignment, the command and its
//! encoding, when to snapshot) is the core's; this file does the I/O, in the order the tick's
//! module docs give.
//! No allocation, lock, log call or blocking I/O happens in the loop; a full queue drops the
//! record and counts it.
//!
//! The loop is generic over its clock ([`Clock`]) and its socket ([`Datagrams`]) so that the
//! daemon's own loop code can be run on a virtual clock with scripted datagrams
//! (`runtime::clock`, `controller::virtual_rt`): exactly, in simulated time, on the test's
//! thread. The daemon hands it the OS's clock and its UDP socket.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crate::core::alarms::AlarmView;
use crate::core::consistency::{Inconsistency, WindowStats};
pub use crate::core::controller::Reconfig;
use crate::core::controller::{ControllerCore, CoreCounters, LastSample};
use crate::core::deadline::DeadlineStats;
use crate::core::estimator::Estimate;
pub use crate::core::operator::{OperatorCommand, OperatorView};
use crate::core::protocol::MAX_DATAGRAM;
use crate::core::tick::SnapshotPolicy;
pub use crate::core::tick::{Tick, TickRecord};
use crate::core::time::{MonoNs, UnixNs};
pub use crate::runtime::clock::Clock;
pub use crate::runtime::net::Datagrams;
use crate::runtime::recorder::{EventKind, RecEvent};

/// Counters of the loop itself, beside the core's. `stale_ticks`, `realignments` and
/// `waited_for_sample` are the tick's (`core::tick::TickCounters`), copied at each snapshot.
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
    /// A status snapshot: at least every `status_interval_ms`, and after operator commands
    /// were applied; for the operator's `status`, not logged as stats.
    pub status: bool,
    /// The mode changed at this tick.
    pub mode_changed: bool,
    /// The filter failed or its consistency monitor fired since the previous snapshot.
    pub filter_event: bool,
    /// An alarm changed state since the previous snapshot.
    pub alarm_event: bool,
    /// The alarms and the trip.
    pub alarms: AlarmView,
    /// The consistency monitor's last window and detection (None: no monitor).
    pub consistency: Option<(WindowStats, Option<Inconsistency>)>,
    /// The newest accepted sample.
    pub sample: Option<LastSample>,
    /// The estimate now.
    pub estimate: Estimate,
    /// What the operator has set (authority, set point, the last command applied).
    pub operator: OperatorView,
    /// U of the last command sent, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// β of the law at the last sample (NaN before one, and in open loop).
    pub beta: f64,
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
    /// The tick: the core, its grid of starts, deadlines, phase alignment and the key that
    /// signs the commands.
    pub tick: Tick,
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
    /// Operator commands (validated) from the non-real-time side.
    pub operator: rtrb::Consumer<OperatorCommand>,
    /// Ticks between status snapshots (config `status_interval_ms`; 0: none).
    pub status_every: u64,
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

impl<C: Clock, E: Datagrams> RtLoop<C, E> {
    fn snapshot(
        &mut self,
        periodic: bool,
        mode_changed: bool,
        counters: &mut LoopCounters,
    ) -> Snapshot {
        counters.cpu_ns = self.clock.thread_cpu_ns().saturating_sub(self.cpu_at_start_ns);
        counters.running_ns = self.clock.monotonic().0.saturating_sub(self.started_ns);
        counters.recorder_events_lost = self.recorder.as_ref().map_or(0, |r| r.lost());
        let t = self.tick.counters();
        (counters.stale_ticks, counters.realignments, counters.waited_for_sample) =
            (t.stale_ticks, t.realignments, t.waited_for_sample);
        let (lifetime, interval) = if periodic {
            self.tick.deadlines_mut().snapshot_and_reset_interval()
        } else {
            (self.tick.deadlines().lifetime(), self.tick.deadlines().interval())
        };
        let core = self.tick.core();
        Snapshot {
            ticks: self.tick.ticks(),
            lifetime,
            interval,
            core: *core.counters(),
            looped: *counters,
            reasons: core.reasons().bits(),
            periodic,
            status: false,
            mode_changed,
            filter_event: false,
            alarm_event: false,
            alarms: core.alarms().0,
            consistency: core.consistency(),
            sample: core.last_sample(),
            estimate: core.estimate(),
            operator: core.operator_view(),
            u_cal_cm2_s_k: core.u_in_force(),
            beta: core.law_output().0,
        }
    }

    /// Receive every datagram waiting, at `now`, handing each to the tick.
    fn drain(&mut self, buf: &mut [u8], now: MonoNs, counters: &mut LoopCounters) {
        let tick = self.tick.ticks();
        loop {
            match self.socket.recv_from(buf) {
                Ok((n, src)) => {
                    if let Some(r) = self.recorder.as_mut() {
                        r.datagram(tick, now.0, src, &buf[..n]);
                    }
                    let _ = self.tick.handle_datagram(&buf[..n], src, now);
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
    }

    /// Record an input of the tick's start (a reload, an operator's command: `bytes`), when
    /// recording.
    fn record_input(&mut self, kind: EventKind, woke: MonoNs, bytes: &[u8]) {
        if let Some(rec) = self.recorder.as_mut() {
            let mut ev = RecEvent::new(kind, self.tick.ticks());
            ev.now_ns = woke.0;
            ev.set_bytes(bytes);
            rec.push(ev);
        }
    }

    fn now(&self) -> (MonoNs, UnixNs) {
        (self.clock.monotonic(), self.clock.unix())
    }

    /// Run until `stop` is set. Call on the thread already set up for real time.
    pub fn run(mut self) -> LoopExit {
        // The grid starts one period from now, after the thread's set-up (mlockall and the
        // stack prefault can take tens of ms): a grid laid before it would make tick 0 late.
        let period = self.tick.deadlines().period_ns();
        self.started_ns = self.clock.monotonic().0;
        self.cpu_at_start_ns = self.clock.thread_cpu_ns();
        self.tick.lay_grid(MonoNs(self.started_ns + period));
        let mut buf = [0u8; MAX_DATAGRAM + 1];
        let mut out = [0u8; MAX_DATAGRAM];
        let mut counters = LoopCounters::default();
        let mut policy =
            SnapshotPolicy::new(self.tick.core(), self.snapshot_every, self.status_every);
        let mut allocs_at_first_tick: Option<u64> = None;
        // A status snapshot before the first tick: `status` shows the state the core starts
        // in (a trip restored after a restart) from its first answer.
        let mut first = self.snapshot(false, false, &mut counters);
        first.status = true;
        if self.snapshots.push(first).is_err() {
            counters.snapshots_dropped += 1;
        }
        while !self.stop.load(Ordering::Relaxed) {
            if !self.clock.sleep_until(self.tick.next_wakeup(), self.spin_ns) {
                counters.spin_overruns += 1;
            }
            let woke = self.clock.monotonic();
            self.tick.begin(woke);
            if let Ok(r) = self.reconfig.pop() {
                policy.set_every(self.tick.handle_reconfig(&r));
                self.record_input(EventKind::Reconfig, woke, &[]);
            }
            // Every command waiting, in order, before this tick's samples.
            while let Ok(cmd) = self.operator.pop() {
                self.tick.handle_operator(&cmd, woke);
                if self.recorder.is_some() {
                    self.record_input(EventKind::Operator, woke, &cmd.to_bytes());
                }
            }
            self.drain(&mut buf, woke, &mut counters);
            while self.tick.is_aligned() {
                let (now, unix) = self.now();
                let Some(until) = self.tick.alignment_wait(now, unix) else { break };
                if !self.socket.wait_readable_until(until) {
                    break;
                }
                let now = self.clock.monotonic();
                self.drain(&mut buf, now, &mut counters);
            }
            let (poll, poll_unix) = self.now();
            let (_, n) = self.tick.poll_command(poll, poll_unix, &mut out);
            if self.socket.send_to(&out[..n], self.plant).is_err() {
                counters.send_errors += 1;
            }
            let done = self.tick.finish_tick(self.clock.monotonic());
            if self.records.push(done.record).is_err() {
                counters.records_dropped += 1;
            }
            if let Some(rec) = self.recorder.as_mut() {
                rec.push(RecEvent::poll(&done, &out[..n]));
            }
            let tick = self.tick.ticks();
            if let Some(t) = policy.due(tick, self.tick.core(), done.operated) {
                let mut snap = self.snapshot(t.periodic, t.mode_changed, &mut counters);
                (snap.filter_event, snap.status, snap.alarm_event) =
                    (t.filter_event, t.status, t.alarm_event);
                if self.snapshots.push(snap).is_err() {
                    // Due again at the next tick (`SnapshotPolicy`).
                    counters.snapshots_dropped += 1;
                } else {
                    policy.pushed(&t);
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
            let (_, n) = self.tick.shutdown(&mut out);
            if let Some(rec) = self.recorder.as_mut() {
                let mut ev = RecEvent::new(EventKind::Shutdown, self.tick.ticks());
                ev.set_bytes(&out[..n]);
                rec.push(ev);
            }
            if self.socket.send_to(&out[..n], self.plant).is_err() {
                counters.send_errors += 1;
            }
        }
        let snapshot = self.snapshot(false, false, &mut counters);
        LoopExit { snapshot, core: self.tick.into_core() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::faults::{ExecDelay, Stall, TimingFaults};
    use crate::core::protocol::Sample;
    use crate::runtime::clock::{Faulty, FaultySocket};
    use crate::runtime::controller::virtual_rt::{VirtualClock, VirtualSocket};
    use crate::runtime::controller::{ControllerConfig, ControllerSetup, build_loop};

    const US: u64 = 1_000;
    const MS: u64 = 1_000_000;

    /// The daemon's loop, as `cfg` builds it, on a virtual clock from 0 for `ticks` ticks,
    /// with `faults` injected by the wrappers the daemon's test hooks use; `script` sets the
    /// socket's arrivals. Its exit and its records.
    fn run_virtual(
        cfg: &ControllerConfig,
        ticks: u64,
        faults: TimingFaults,
        script: impl FnOnce(&VirtualClock, &mut VirtualSocket),
    ) -> (LoopExit, Vec<TickRecord>) {
        let (clock, mut socket) = VirtualClock::with_socket(0);
        script(&clock, &mut socket);
        let socket = FaultySocket::new(socket, clock.clone(), faults.clone());
        let clock = Faulty::new(clock, faults);
        let setup = ControllerSetup::new("c.json", cfg.clone()).unwrap();
        let core = setup.core(None, 0);
        let (rt_loop, mut ends) = build_loop(&setup, clock, socket, None, core);
        let mut rt_loop = rt_loop;
        rt_loop.socket.stop_after(ticks, ends.stop.clone());
        let exit = rt_loop.run();
        let records = std::iter::from_fn(|| ends.records.pop().ok()).collect();
        (exit, records)
    }

    fn slow_config() -> ControllerConfig {
        ControllerConfig { period_us: 20_000, deadline_us: Some(15_000), ..Default::default() }
    }

    /// Operator commands come through their queue between ticks, each recorded; the snapshot
    /// after the tick shows the last one applied, and status snapshots come every
    /// `status_interval_ms` of ticks without being periodic stats.
    #[test]
    fn operator_commands_are_applied_between_ticks_and_shown_in_a_status_snapshot() {
        use crate::core::operator::{Action, Authority};
        let cfg = ControllerConfig::default();
        let (clock, mut socket) = VirtualClock::with_socket(0);
        socket.deliver_sample_stream(&clock, cfg.plant, None, 400);
        let setup = ControllerSetup::new("c.json", cfg.clone()).unwrap();
        let core = setup.core(None, 0);
        let (mut rt_loop, mut ends) = build_loop(&setup, clock, socket, None, core);
        let manual = |id| OperatorCommand { id, action: Action::Manual { u_cal_cm2_s_k: 3e-4 } };
        // Tick k starts at (k + 1) ms: handed over in tick 49's receive, applied at tick 50.
        let at = 49 * MS + 400 * US;
        rt_loop.socket.script_operator(ends.operator, [(at, manual(1)), (at, manual(2))]);
        rt_loop.socket.stop_after(250, ends.stop.clone());
        let (tx, mut rx) = crate::runtime::recorder::queue(1 << 12);
        rt_loop.recorder = Some(tx);
        let exit = rt_loop.run();
        let snaps: Vec<Snapshot> = std::iter::from_fn(|| ends.snapshots.pop().ok()).collect();
        let status: Vec<u64> = snaps.iter().filter(|s| s.status).map(|s| s.ticks).collect();
        // One before the first tick, then 100 ms of 1 ms ticks, and the tick that applied the
        // commands (the 51st).
        assert_eq!(status, [0, 51, 100, 200]);
        assert!(snaps.iter().all(|s| !s.periodic));
        let after = snaps.iter().find(|s| s.ticks == 51).unwrap();
        assert_eq!((after.operator.last_applied_id, after.operator.applied), (2, 2));
        assert_eq!(after.operator.authority, Authority::Manual);
        assert_eq!(after.u_cal_cm2_s_k, 3e-4);
        let events: Vec<RecEvent> = std::iter::from_fn(|| rx.pop()).collect();
        let ops: Vec<&RecEvent> = events.iter().filter(|e| e.kind == EventKind::Operator).collect();
        assert_eq!(ops.len(), 2);
        assert!(ops.iter().all(|e| e.tick == 50));
        assert_eq!(ops[1].bytes(), manual(2).to_bytes());
        assert_eq!(exit.core.operator_view().last_applied_id, 2);
    }

    #[test]
    fn injected_compute_delays_give_exact_miss_and_missed_cycle_counts() {
        // Every 10th tick's command leaves 50 ms late: it misses its 15 ms deadline and the
        // starts at +20 and +40 ms pass meanwhile (missed cycles); the next tick is on time.
        let delays =
            vec![ExecDelay { first_tick: 0, last_tick: u64::MAX, every_n: 10, delay_ns: 50 * MS }];
        let faults = TimingFaults { delays, ..TimingFaults::default() };
        let (exit, records) = run_virtual(&slow_config(), 100, faults, |_, _| {});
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
        // and the 49 starts between pass unserved; the start at 2 s runs on time. (The stall's
        // times count from tick 0's start, at 20 ms.)
        let stalls = vec![Stall { from_ns: 980 * MS, until_ns: 1980 * MS }];
        let faults = TimingFaults { stalls, ..TimingFaults::default() };
        let (exit, records) = run_virtual(&slow_config(), 100, faults, |_, _| {});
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
        let (exit, records) = run_virtual(&cfg, 50, TimingFaults::default(), |clock, socket| {
            let mut buf = [0u8; MAX_DATAGRAM];
            for k in 0..60u64 {
                let at = k * MS + 300 * US;
                let s = Sample {
                    seq: k,
                    plant_time_s: k as f64 * 0.1,
                    temperature_k: 460.0,
                    sent_unix_ns: clock.unix_at(at),
                };
                let n = crate::core::protocol::encode_sample(&s, None, &mut buf);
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
}
