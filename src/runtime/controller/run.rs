//! The daemon's run: start the loop and its outputs, serve the events (signals, the drain, the
//! watchdog) until a stop, and finish with the report.

use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};

use crate::core::config::ConfigError;
use crate::core::controller::CoreCounters;
use crate::core::faults::TestHooks;
use crate::runtime::clock::{Faulty, FaultySocket, OsClock};
use crate::runtime::os;

use super::config::{ControllerConfig, ControllerSetup, ReloadError};
use super::drain::drain;
use super::journal::{log_held, log_restart, log_running};
use super::published::Publisher;
use super::recording::{Recording, close_recorder, start_recorder};
use super::spawn::{LoopEnds, build_loop, spawn_loop};
use super::stats::{Report, Stats};
use super::{ctl, operator, peer_log, rt_loop, state};

/// An event for the running daemon.
#[derive(Debug)]
pub enum Event {
    /// Stop (SIGTERM, SIGINT).
    Shutdown,
    /// Re-read configuration (SIGHUP): the file's setup, or why it does not load.
    Reload(Box<Result<ControllerSetup, ConfigError>>),
}
/// Run the daemon on a bound socket until `shutdown` resolves; returns the final report
/// (also written to `stats_path`). `hooks`: the timing faults a real-process test injects
/// into the loop (None in production: the bare OS clock and socket).
pub async fn run(
    setup: ControllerSetup,
    socket: UdpSocket,
    mut events: tokio::sync::mpsc::Receiver<Event>,
    log: crate::runtime::service::LogHandle,
    hooks: Option<TestHooks>,
    mut publisher: Publisher,
) -> Result<Report> {
    let mut setup = setup;
    let cfg = setup.config();
    let model = setup.model();
    let key = crate::runtime::files::resolve_key(cfg.key_file.as_deref(), "samples and commands")?;
    let now = os::monotonic_now_ns();
    let mut core = setup.core(key.clone(), now);
    // The state saved before a restart (trips, the operator's mode): a restart is not a reset.
    let state_path = state::resolve(cfg.state_path.as_deref(), state::state_directory().as_deref());
    let plan = match &state_path {
        Some(p) => state::plan(&setup, p, state::read(p)).map_err(|e| anyhow!("{e}"))?,
        None => state::Plan::default(),
    };
    if let Some(s) = &plan.state {
        core.restore(s);
    }
    // The restored states are not this run's changes: the journal says them once, below; a
    // state_unknown trip raised now is a change, logged as any alarm's.
    let mut seen_alarms = core.alarms().0;
    if plan.restored.unknown.is_some() {
        core.raise_state_unknown();
    }
    let restart = log_restart(state_path.as_deref(), &plan);
    publisher.set_restart(restart.clone());
    let mut saver = state_path.clone().map(state::Saver::new);
    let mut seen = CoreCounters::default();
    let mut peer = peer_log::PeerLog::new();
    let mut operator = operator::Operator::new(cfg, now);
    // Every output is opened now: a path that cannot be written stops the start, not the end.
    let stats_file = match &cfg.stats_path {
        Some(p) => Some(
            crate::runtime::files::create_run_output(p)
                .with_context(|| format!("stats_path {}: cannot create", p.display()))?,
        ),
        None => None,
    };
    let mut stats = Stats::new(
        model,
        &cfg.filter.estimate,
        cfg.telemetry_path.as_deref().map(|p| (p, cfg.telemetry_decimation)),
        cfg.period_us as f64,
        cfg.deadline_us() as f64,
    )?;
    let local = socket.local_addr().ok();
    let opts = setup.rt_options().clone();
    // Held until this function returns, after the loop has stopped.
    let _pm_qos =
        cfg.rt.hold_cpu_dma_latency().map_err(|e| anyhow!("rt.cpu_dma_latency_us: {e}"))?;
    let prefault = cfg.rt.prefault_stack_kib * 1024;
    let mut recording = start_recorder(
        cfg,
        key.as_ref(),
        now,
        state_path.is_some().then(|| plan.restored.clone()),
        publisher.recorder_bytes.clone(),
    )?;
    let runtime_dir = std::env::var_os("RUNTIME_DIRECTORY").map(std::path::PathBuf::from);
    // systemd may list several directories, colon-separated: the first is the unit's own.
    let runtime_dir = runtime_dir
        .as_deref()
        .and_then(|d| d.to_str().and_then(|s| s.split(':').next()).map(std::path::PathBuf::from));
    let hand_dir = ctl::hand_run_dir();
    let port = local.map_or(0, |a| a.port());
    let hand_run = cfg.control_socket.path.is_none() && runtime_dir.is_none();
    let ctl_bound = match cfg.control_socket.resolve(runtime_dir.as_deref(), &hand_dir, port) {
        Some(path) => {
            if hand_run {
                // A controller run by hand: beside its other outputs (or in the user's runtime
                // directory), where `cstrctl ctl` looks by default.
                crate::runtime::files::create_private_dir(&hand_dir).with_context(|| {
                    format!("control socket: cannot create {}", hand_dir.display())
                })?;
            }
            Some(ctl::bind(&cfg.control_socket, &path)?)
        }
        None => {
            tracing::info!("control socket off: control_socket.enabled is false");
            None
        }
    };
    let prefill = hooks.as_ref().map_or(0, |h| h.trend_prefill_points);
    let (thread, ends, ready_rx) = match hooks {
        None => {
            let (mut rt_loop, ends) = build_loop(&setup, OsClock, socket, key, core);
            rt_loop.recorder = recording.as_mut().and_then(|r| r.tx.take());
            let (thread, ready) = spawn_loop(rt_loop, opts, prefault)?;
            (thread, ends, ready)
        }
        Some(h) => {
            tracing::warn!(hooks = ?h, "{} is set: timing faults injected into the loop (tests only)", TestHooks::ENV);
            let faults = h.timing(cfg.period_us * 1000);
            let clock = Faulty::new(OsClock, faults.clone());
            let socket = FaultySocket::new(socket, OsClock, faults);
            let (mut rt_loop, ends) = build_loop(&setup, clock, socket, key, core);
            rt_loop.recorder = recording.as_mut().and_then(|r| r.tx.take());
            let (thread, ready) = spawn_loop(rt_loop, opts, prefault)?;
            (thread, ends, ready)
        }
    };
    let LoopEnds {
        records: mut rec_rx,
        snapshots: mut snap_rx,
        reconfig: mut reconf_tx,
        operator: operator_tx,
        stop,
        heartbeat,
    } = ends;
    match ready_rx.recv() {
        Ok(Ok(applied)) => log_running(setup.config(), local, &applied),
        Ok(Err(e)) => {
            let _ = thread.join();
            return Err(anyhow!("real-time setup of the loop thread failed: {e}"));
        }
        Err(_) => return Err(anyhow!("the real-time thread died during setup")),
    }
    // The loop's first snapshot (before its first tick) on the board before anyone can ask:
    // a restarted controller's first status already shows the state it restored.
    let t0 = std::time::Instant::now();
    while publisher.board.borrow().snapshot.is_none() && t0.elapsed() < Duration::from_secs(1) {
        drain(
            &mut rec_rx,
            &mut snap_rx,
            &mut stats,
            &model,
            (&mut seen, &mut seen_alarms, &mut peer),
            &mut operator,
            &mut publisher,
            &mut saver,
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let board = publisher.board.clone();
    if cfg.http.listen.is_some() {
        publisher.start_trend(&setup);
        if prefill > 0 {
            let now_ms = (os::realtime_now_unix_ns() / 1_000_000) as i64;
            crate::runtime::trend::prefill(&publisher.trend, prefill, now_ms);
        }
    }
    let ctl_server = ctl_bound.map(|b| {
        let path = b.path.clone();
        let how = match (hand_run, hand_dir.is_absolute()) {
            (true, true) => {
                " (no control_socket.path: a hand-run controller's, in $XDG_RUNTIME_DIR, which \
                 `cstrctl ctl` finds without --socket)"
            }
            (true, false) => {
                " (no control_socket.path: a hand-run controller's, beside its other outputs, \
                 which `cstrctl ctl` run from this working directory finds without --socket)"
            }
            _ => "",
        };
        tracing::info!(
            path = %path.display(),
            mode = format!("{:04o}", b.mode),
            group = cfg.control_socket.group.as_deref().unwrap_or(""),
            "control socket listening at {}{how}",
            path.display()
        );
        let shared = Arc::new(ctl::Shared::new(
            &setup,
            restart.clone(),
            operator_tx,
            board,
            b.access.clone(),
        ));
        let task = tokio::spawn(ctl::serve(b, shared.clone(), cfg.control_socket.max_connections));
        (path, shared, task)
    });
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let wd_interval = crate::runtime::service::watchdog_interval();
    let mut watchdog = crate::runtime::service::Watchdog::new(heartbeat.clone());
    let mut wd_tick =
        crate::runtime::service::watchdog_polls(wd_interval.unwrap_or(Duration::from_secs(3600)));
    if let Some(d) = wd_interval {
        tracing::info!(watchdog_usec = d.as_micros() as u64, "systemd watchdog enabled");
    }
    loop {
        tokio::select! {
            ev = events.recv() => match ev {
                None | Some(Event::Shutdown) => break,
                Some(Event::Reload(r)) => {
                    let in_force = publisher.board.borrow().snapshot.map(|s| s.operator);
                    match reload(&setup, *r, in_force.as_ref(), &mut reconf_tx, recording.as_ref(), &log) {
                        Ok(new) => {
                            if let Some((_, shared, _)) = &ctl_server {
                                shared.set_limits(&new);
                            }
                            if let Some(t) = &publisher.trend_feed {
                                t.status.reloaded(&new);
                            }
                            setup = new;
                        }
                        Err(e) => tracing::error!(error = %e, "SIGHUP: configuration not reloaded, keeping the running one"),
                    }
                }
            },
            _ = wd_tick.tick(), if wd_interval.is_some() => watchdog.poll(),
            _ = tick.tick() => {
                drain(&mut rec_rx, &mut snap_rx, &mut stats, &model, (&mut seen, &mut seen_alarms, &mut peer), &mut operator, &mut publisher, &mut saver);
                if thread.is_finished() {
                    break;
                }
            }
        }
    }
    crate::runtime::service::notify(&[
        sd_notify::NotifyState::Stopping,
        sd_notify::NotifyState::Status("stopping"),
    ]);
    if let Some((path, _, task)) = ctl_server {
        task.abort();
        let _ = std::fs::remove_file(&path);
    }
    stop.store(true, Ordering::Relaxed);
    let exit = tokio::task::spawn_blocking(move || thread.join())
        .await
        .map_err(|e| anyhow!("joining the real-time thread: {e}"))?
        .map_err(|_| anyhow!("the real-time thread panicked"))?
        .ok_or_else(|| anyhow!("the real-time thread stopped during setup"))?;
    drain(
        &mut rec_rx,
        &mut snap_rx,
        &mut stats,
        &model,
        (&mut seen, &mut seen_alarms, &mut peer),
        &mut operator,
        &mut publisher,
        &mut saver,
    );
    log_held(&mut peer, os::monotonic_now_ns(), true);
    if let Some(e) = stats.close_telemetry() {
        tracing::error!(error = %e, "telemetry incomplete");
    }
    let mut report = stats.report(&exit.snapshot);
    if let Some(rec) = recording {
        let w = close_recorder(rec).await?;
        // The writer's count includes what it drained after the loop's last snapshot.
        report.recorder_events_lost = w.events_lost;
        report.recorder = Some(w);
    }
    finish(setup.config(), stats_file, &report)?;
    Ok(report)
}
/// Apply a SIGHUP's configuration `new` to the running loop (its run-time part, through
/// `reconf_tx`) and to the logging; returns the setup now running. On an error nothing has
/// changed, but for a log level that did not apply after the loop took the rest.
fn reload(
    running: &ControllerSetup,
    new: Result<ControllerSetup, ConfigError>,
    in_force: Option<&crate::core::operator::OperatorView>,
    reconf_tx: &mut rtrb::Producer<rt_loop::Reconfig>,
    recording: Option<&Recording>,
    log: &crate::runtime::service::LogHandle,
) -> Result<ControllerSetup, ReloadError> {
    let new = new?;
    running.check_reload(&new)?;
    if let Some(op) = in_force {
        new.check_in_force(op)?;
    }
    reconf_tx.push(new.reconfig()).map_err(|_| ReloadError::Busy)?;
    if let Some(rec) = recording {
        // The writer pairs it with the loop's event of the change.
        let _ = rec.reconfigs.send(serde_json::to_value(new.config()).unwrap_or_default());
    }
    let cfg = new.config();
    log.set_level(&cfg.log.level).map_err(ReloadError::LogLevel)?;
    // What an operator changed in the alarms, before → after, so the journal says it once.
    let alarms: Vec<String> = running
        .config()
        .alarms
        .differences(&cfg.alarms)
        .into_iter()
        .map(|c| format!("alarms.{} {} → {}", c.field, c.before, c.after))
        .collect();
    tracing::info!(
        log_level = cfg.log.level.as_str(),
        stats_interval_s = cfg.stats_interval_s,
        u_lower_cal_cm2_s_k = cfg.control.u_lower_cal_cm2_s_k,
        u_upper_cal_cm2_s_k = cfg.control.u_upper_cal_cm2_s_k,
        alarms_changed = (!alarms.is_empty()).then(|| alarms.join(", ")),
        "SIGHUP: configuration reloaded"
    );
    Ok(new)
}
/// Write the final report to `stats_path` (opened at start as `file`) and log its summary,
/// also when the write fails.
fn finish(cfg: &ControllerConfig, file: Option<std::fs::File>, report: &Report) -> Result<()> {
    use std::io::Write as _;
    let written = match (&cfg.stats_path, file) {
        (Some(path), Some(mut f)) => {
            let text = serde_json::to_string_pretty(report)? + "\n";
            f.write_all(text.as_bytes())
                .and_then(|()| f.sync_data())
                .with_context(|| format!("cannot write stats to {}", path.display()))
        }
        _ => Ok(()),
    };
    tracing::info!(
        ticks = report.ticks,
        deadline_misses = report.deadline_misses,
        missed_cycles = report.missed_cycles,
        ticks_without_new_sample = report.ticks_without_new_sample,
        samples_ok = report.samples_ok,
        samples_rejected = report.samples_rejected,
        wakeup_p99_us = report.wakeup_latency_us.p99,
        exec_p99_us = report.exec_time_us.p99,
        telemetry_rows = report.telemetry_rows,
        "controller stopped"
    );
    written
}
