//! The loop and its thread: build the real-time loop a setup describes with the other ends of
//! its queues, and start it on a thread of its own.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64};

use anyhow::{Context, Result};

use crate::core::controller::ControllerCore;
use crate::core::deadline::{DeadlineTracker, Schedule};
use crate::core::faults::TestHooks;
use crate::core::protocol::Key;
use crate::core::tick::Tick;
use crate::runtime::clock::{Faulty, FaultySocket, OsClock};
use crate::runtime::os::{self, RtOptions};

use super::config::ControllerSetup;
use super::rt_loop::{self, Clock, Datagrams, LoopExit, RtLoop, Snapshot, TickRecord};

/// The other ends of a loop's queues and flags.
#[derive(Debug)]
pub struct LoopEnds {
    /// Tick records in.
    pub records: rtrb::Consumer<TickRecord>,
    /// Snapshots in.
    pub snapshots: rtrb::Consumer<Snapshot>,
    /// Run-time changes to the loop.
    pub reconfig: rtrb::Producer<rt_loop::Reconfig>,
    /// Operator commands to the loop (validated: `core::operator::validate`), applied
    /// between ticks; the next snapshot shows the last one applied.
    pub operator: rtrb::Producer<rt_loop::OperatorCommand>,
    /// Set to stop the loop.
    pub stop: Arc<AtomicBool>,
    /// Ticks completed.
    pub heartbeat: Arc<AtomicU64>,
}

/// The loop `setup` describes, on `clock` and `socket`, running `core` and signing with `key`;
/// and the other ends of its queues. The daemon and the tests build it alike.
pub fn build_loop<C: Clock, E: Datagrams>(
    setup: &ControllerSetup,
    clock: C,
    socket: E,
    key: Option<Key>,
    core: ControllerCore,
) -> (RtLoop<C, E>, LoopEnds) {
    let cfg = setup.config();
    let period_ns = cfg.period_us * 1000;
    let now = clock.monotonic().0;
    let (rec_tx, rec_rx) = rtrb::RingBuffer::<TickRecord>::new(cfg.queue_capacity);
    let (snap_tx, snap_rx) = rtrb::RingBuffer::<Snapshot>::new(1024);
    let (reconf_tx, reconf_rx) = rtrb::RingBuffer::<rt_loop::Reconfig>::new(8);
    let (op_tx, op_rx) = rtrb::RingBuffer::<rt_loop::OperatorCommand>::new(64);
    let stop = Arc::new(AtomicBool::new(false));
    let heartbeat = Arc::new(AtomicU64::new(0));
    let rt_loop = RtLoop {
        clock,
        socket,
        plant: cfg.plant,
        // The grid is re-laid by the loop when it starts; absolute from there.
        tick: Tick::new(
            core,
            Schedule::new(now + period_ns, period_ns),
            DeadlineTracker::new(period_ns, Some(cfg.deadline_us() * 1000)),
            setup.align(),
            key,
        ),
        snapshot_every: setup.reconfig().snapshot_every,
        records: rec_tx,
        snapshots: snap_tx,
        stop: stop.clone(),
        heartbeat: heartbeat.clone(),
        final_fail_safe: true,
        reconfig: reconf_rx,
        operator: op_rx,
        status_every: cfg.status_every(),
        spin_ns: cfg.rt.spin_us * 1000,
        started_ns: now,
        cpu_at_start_ns: 0,
        recorder: None,
    };
    let ends = LoopEnds {
        records: rec_rx,
        snapshots: snap_rx,
        reconfig: reconf_tx,
        operator: op_tx,
        stop,
        heartbeat,
    };
    (rt_loop, ends)
}

pub(super) type ReadyRx = std::sync::mpsc::Receiver<Result<String, String>>;

/// Start the real-time thread: set it up as `opts` says, then run the loop on it. The receiver
/// tells how the set-up went.
fn spawn_loop<C, E>(
    rt_loop: RtLoop<C, E>,
    opts: RtOptions,
    prefault: usize,
) -> Result<(std::thread::JoinHandle<Option<LoopExit>>, ReadyRx)>
where
    C: Clock + Send + 'static,
    E: Datagrams + Send + 'static,
{
    let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<String, String>>(1);
    let thread = std::thread::Builder::new()
        .name("cstrctl-rt".into())
        .stack_size(prefault + (1 << 20))
        .spawn(move || -> Option<LoopExit> {
            let applied = opts.apply_to_current_thread().and_then(|a| {
                if prefault > 0 {
                    os::prefault_stack(prefault)?;
                }
                Ok(a)
            });
            match applied {
                Ok(a) => {
                    let _ = ready_tx.send(Ok(a.to_string()));
                    Some(rt_loop.run())
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e.to_string()));
                    None
                }
            }
        })
        .context("cannot start the real-time thread")?;
    Ok((thread, ready_rx))
}

/// Build the loop `setup` describes on the OS clock and `socket`, running `core` and signing
/// with `key`, its recorder's end `recorder`, and start its thread. `hooks`: the timing
/// faults a real-process test injects (None in production: the bare OS clock and socket).
pub(super) fn start_loop(
    setup: &ControllerSetup,
    socket: std::net::UdpSocket,
    key: Option<Key>,
    core: ControllerCore,
    hooks: Option<TestHooks>,
    recorder: Option<crate::runtime::recorder::RecorderTx>,
) -> Result<(std::thread::JoinHandle<Option<LoopExit>>, LoopEnds, ReadyRx)> {
    let opts = setup.rt_options().clone();
    let prefault = setup.config().rt.prefault_stack_kib * 1024;
    match hooks {
        None => {
            let (mut rt_loop, ends) = build_loop(setup, OsClock, socket, key, core);
            rt_loop.recorder = recorder;
            let (thread, ready) = spawn_loop(rt_loop, opts, prefault)?;
            Ok((thread, ends, ready))
        }
        Some(h) => {
            tracing::warn!(hooks = ?h, "{} is set: timing faults injected into the loop (tests only)", TestHooks::ENV);
            let faults = h.timing(setup.config().period_us * 1000);
            let clock = Faulty::new(OsClock, faults.clone());
            let socket = FaultySocket::new(socket, OsClock, faults);
            let (mut rt_loop, ends) = build_loop(setup, clock, socket, key, core);
            rt_loop.recorder = recorder;
            let (thread, ready) = spawn_loop(rt_loop, opts, prefault)?;
            Ok((thread, ends, ready))
        }
    }
}
