//! The daemon's run: start the loop and its outputs, serve the events (signals, the drain, the
//! watchdog) until a stop, and finish with the report.

use std::net::UdpSocket;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, anyhow};

use crate::core::alarms::AlarmView;
use crate::core::config::ConfigError;
use crate::core::controller::{ControllerCore, CoreCounters};
use crate::core::faults::TestHooks;
use crate::core::model::cstr::Cstr;
use crate::core::protocol::Key;
use crate::runtime::os;
use crate::runtime::service::LogHandle;

use super::config::{ControllerConfig, ControllerSetup, ReloadError};
use super::drain::Drain;
use super::journal::{log_held, log_restart, log_running};
use super::published::Publisher;
use super::recording::{Recording, close_recorder, start_recorder};
use super::rt_loop::LoopExit;
use super::spawn::{LoopEnds, start_loop};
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
    events: tokio::sync::mpsc::Receiver<Event>,
    log: crate::runtime::service::LogHandle,
    hooks: Option<TestHooks>,
    publisher: Publisher,
) -> Result<Report> {
    let mut running = start(setup, socket, hooks, publisher)?;
    serve(&mut running, events, &log).await;
    finish(running).await
}

/// A started run: the loop's thread and the other ends of its queues, and what serves it.
struct Running {
    /// The setup in force (a reload replaces it).
    setup: ControllerSetup,
    thread: std::thread::JoinHandle<Option<LoopExit>>,
    drain: Drain,
    reconfig: rtrb::Producer<rt_loop::Reconfig>,
    stop: Arc<AtomicBool>,
    heartbeat: Arc<AtomicU64>,
    recording: Option<Recording>,
    /// The control socket's path, what its connections share, and its server's task.
    ctl: Option<(PathBuf, Arc<ctl::Shared>, tokio::task::JoinHandle<()>)>,
    /// `stats_path`, opened at the start.
    stats_file: Option<std::fs::File>,
    /// Held until the run is finished, after the loop has stopped.
    _pm_qos: Option<std::fs::File>,
}

/// Start the run: the core restored from the state file, every output opened (a path that
/// cannot be written stops the start, not the end), the recorder, the control socket bound,
/// the loop's thread running and its first snapshot on the board, then the socket served.
fn start(
    setup: ControllerSetup,
    socket: UdpSocket,
    hooks: Option<TestHooks>,
    mut publisher: Publisher,
) -> Result<Running> {
    let cfg = setup.config();
    let key = crate::runtime::files::resolve_key(cfg.key_file.as_deref(), "samples and commands")?;
    let now = os::monotonic_now_ns();
    let (core, state_path, plan, seen_alarms) = restore(&setup, key.clone(), now)?;
    let restart = log_restart(state_path.as_deref(), &plan);
    publisher.set_restart(restart.clone());
    let saver = state_path.clone().map(state::Saver::new);
    let operator = operator::Operator::new(cfg, now);
    let (stats_file, stats) = open_outputs(cfg, setup.model())?;
    let local = socket.local_addr().ok();
    let pm_qos =
        cfg.rt.hold_cpu_dma_latency().map_err(|e| anyhow!("rt.cpu_dma_latency_us: {e}"))?;
    let mut recording = start_recorder(
        cfg,
        key.as_ref(),
        now,
        state_path.is_some().then(|| plan.restored.clone()),
        publisher.recorder_bytes.clone(),
    )?;
    let port = local.map_or(0, |a| a.port());
    let ctl_bound = bind_control_socket(cfg, port)?;
    let prefill = hooks.as_ref().map_or(0, |h| h.trend_prefill_points);
    let recorder = recording.as_mut().and_then(|r| r.tx.take());
    let (thread, ends, ready_rx) = start_loop(&setup, socket, key, core, hooks, recorder)?;
    let LoopEnds { records, snapshots, reconfig, operator: operator_tx, stop, heartbeat } = ends;
    match ready_rx.recv() {
        Ok(Ok(applied)) => log_running(setup.config(), local, &applied),
        Ok(Err(e)) => {
            let _ = thread.join();
            return Err(anyhow!("real-time setup of the loop thread failed: {e}"));
        }
        Err(_) => return Err(anyhow!("the real-time thread died during setup")),
    }
    let (model, seen, peer) = (setup.model(), CoreCounters::default(), peer_log::PeerLog::new());
    let mut drain = Drain {
        records,
        snapshots,
        stats,
        model,
        seen,
        seen_alarms,
        peer,
        operator,
        publisher,
        saver,
    };
    drain.until_first_snapshot(Duration::from_secs(1));
    let publisher = &mut drain.publisher;
    let board = publisher.board.clone();
    if cfg.http.listen.is_some() {
        publisher.start_trend(&setup);
        if prefill > 0 {
            let now_ms = (os::realtime_now_unix_ns() / 1_000_000) as i64;
            crate::runtime::trend::prefill(&publisher.trend, prefill, now_ms);
        }
    }
    let ctl =
        ctl_bound.map(|(b, how)| serve_control_socket(b, how, &setup, restart, operator_tx, board));
    Ok(Running {
        setup,
        thread,
        drain,
        reconfig,
        stop,
        heartbeat,
        recording,
        ctl,
        stats_file,
        _pm_qos: pm_qos,
    })
}

/// The core for `setup` at monotonic `now`, restored from the state saved before a restart
/// (trips, the operator's mode: a restart is not a reset); the state file, what it planned,
/// and the alarms as restored (the journal says them once; a state_unknown trip raised now is
/// a change, logged as any alarm's).
fn restore(
    setup: &ControllerSetup,
    key: Option<Key>,
    now: u64,
) -> Result<(ControllerCore, Option<PathBuf>, state::Plan, AlarmView)> {
    let cfg = setup.config();
    let mut core = setup.core(key, now);
    let state_path = state::resolve(cfg.state_path.as_deref(), state::state_directory().as_deref());
    let plan = match &state_path {
        Some(p) => state::plan(setup, p, state::read(p)).map_err(|e| anyhow!("{e}"))?,
        None => state::Plan::default(),
    };
    if let Some(s) = &plan.state {
        core.restore(s);
    }
    let seen_alarms = core.alarms().0;
    if plan.restored.unknown.is_some() {
        core.raise_state_unknown();
    }
    Ok((core, state_path, plan, seen_alarms))
}

/// The stats file (`stats_path`, created now) and the stats with their telemetry file.
fn open_outputs(cfg: &ControllerConfig, model: Cstr) -> Result<(Option<std::fs::File>, Stats)> {
    let stats_file = match &cfg.stats_path {
        Some(p) => Some(
            crate::runtime::files::create_run_output(p)
                .with_context(|| format!("stats_path {}: cannot create", p.display()))?,
        ),
        None => None,
    };
    let stats = Stats::new(
        model,
        &cfg.filter.estimate,
        cfg.telemetry_path.as_deref().map(|p| (p, cfg.telemetry_decimation)),
        cfg.period_us as f64,
        cfg.deadline_us() as f64,
    )?;
    Ok((stats_file, stats))
}

/// Bind the control socket where `cfg` and systemd say (a controller run by hand on UDP port
/// `port`: its own beside its other outputs); None: not served. With it, the words the
/// journal's line adds on where it is.
fn bind_control_socket(
    cfg: &ControllerConfig,
    port: u16,
) -> Result<Option<(ctl::Bound, &'static str)>> {
    let runtime_dir = std::env::var_os("RUNTIME_DIRECTORY").map(PathBuf::from);
    // systemd may list several directories, colon-separated: the first is the unit's own.
    let runtime_dir = runtime_dir
        .as_deref()
        .and_then(|d| d.to_str().and_then(|s| s.split(':').next()).map(PathBuf::from));
    let hand_dir = ctl::hand_run_dir();
    let hand_run = cfg.control_socket.path.is_none() && runtime_dir.is_none();
    let Some(path) = cfg.control_socket.resolve(runtime_dir.as_deref(), &hand_dir, port) else {
        tracing::info!("control socket off: control_socket.enabled is false");
        return Ok(None);
    };
    if hand_run {
        // A controller run by hand: beside its other outputs (or in the user's runtime
        // directory), where `cstrctl ctl` looks by default.
        crate::runtime::files::create_private_dir(&hand_dir)
            .with_context(|| format!("control socket: cannot create {}", hand_dir.display()))?;
    }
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
    Ok(Some((ctl::bind(&cfg.control_socket, &path)?, how)))
}

/// Serve the bound socket `b` (`how`: where it is, in words) for the loop `setup` runs,
/// started from `restart`, its commands to `operator_tx`, its statuses from `board`.
fn serve_control_socket(
    b: ctl::Bound,
    how: &str,
    setup: &ControllerSetup,
    restart: ctl::RestartInfo,
    operator_tx: rtrb::Producer<rt_loop::OperatorCommand>,
    board: tokio::sync::watch::Receiver<ctl::Board>,
) -> (PathBuf, Arc<ctl::Shared>, tokio::task::JoinHandle<()>) {
    let cfg = setup.config();
    let path = b.path.clone();
    tracing::info!(
        path = %path.display(),
        mode = format!("{:04o}", b.mode),
        group = cfg.control_socket.group.as_deref().unwrap_or(""),
        "control socket listening at {}{how}",
        path.display()
    );
    let shared = Arc::new(ctl::Shared::new(setup, restart, operator_tx, board, b.access.clone()));
    let task = tokio::spawn(ctl::serve(b, shared.clone(), cfg.control_socket.max_connections));
    (path, shared, task)
}

/// Serve the run until a stop (`events`: SIGTERM, SIGINT; or the loop's thread ended): the
/// drain every 20 ms, the reloads (logging's through `log`), the systemd watchdog.
async fn serve(
    r: &mut Running,
    mut events: tokio::sync::mpsc::Receiver<Event>,
    log: &crate::runtime::service::LogHandle,
) {
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let wd_interval = crate::runtime::service::watchdog_interval();
    let mut watchdog = crate::runtime::service::Watchdog::new(r.heartbeat.clone());
    let mut wd_tick =
        crate::runtime::service::watchdog_polls(wd_interval.unwrap_or(Duration::from_secs(3600)));
    if let Some(d) = wd_interval {
        tracing::info!(watchdog_usec = d.as_micros() as u64, "systemd watchdog enabled");
    }
    loop {
        tokio::select! {
            ev = events.recv() => match ev {
                None | Some(Event::Shutdown) => break,
                Some(Event::Reload(new)) => r.reload(*new, log),
            },
            _ = wd_tick.tick(), if wd_interval.is_some() => watchdog.poll(),
            _ = tick.tick() => {
                r.drain.drain();
                if r.thread.is_finished() {
                    break;
                }
            }
        }
    }
}

impl Running {
    /// A SIGHUP's setup `new` (or why it does not load): in force from here on, or an error
    /// in the journal and the running one kept.
    fn reload(&mut self, new: Result<ControllerSetup, ConfigError>, log: &LogHandle) {
        let in_force = self.drain.publisher.board.borrow().snapshot.map(|s| s.operator);
        let recording = self.recording.as_ref();
        match reload(&self.setup, new, in_force.as_ref(), &mut self.reconfig, recording, log) {
            Ok(new) => {
                if let Some((_, shared, _)) = &self.ctl {
                    shared.set_limits(&new);
                }
                if let Some(t) = &self.drain.publisher.trend_feed {
                    t.status.reloaded(&new);
                }
                self.setup = new;
            }
            Err(e) => tracing::error!(
                error = %e,
                "SIGHUP: configuration not reloaded, keeping the running one"
            ),
        }
    }
}

/// Finish the run: stop serving the socket, stop the loop and join its thread, drain what it
/// left, close the telemetry and the recorder, and write the report.
async fn finish(mut r: Running) -> Result<Report> {
    crate::runtime::service::notify(&[
        sd_notify::NotifyState::Stopping,
        sd_notify::NotifyState::Status("stopping"),
    ]);
    if let Some((path, _, task)) = r.ctl.take() {
        task.abort();
        let _ = std::fs::remove_file(&path);
    }
    r.stop.store(true, Ordering::Relaxed);
    let thread = r.thread;
    let exit = tokio::task::spawn_blocking(move || thread.join())
        .await
        .map_err(|e| anyhow!("joining the real-time thread: {e}"))?
        .map_err(|_| anyhow!("the real-time thread panicked"))?
        .ok_or_else(|| anyhow!("the real-time thread stopped during setup"))?;
    r.drain.drain();
    log_held(&mut r.drain.peer, os::monotonic_now_ns(), true);
    if let Some(e) = r.drain.stats.close_telemetry() {
        tracing::error!(error = %e, "telemetry incomplete");
    }
    let mut report = r.drain.stats.report(&exit.snapshot);
    if let Some(rec) = r.recording {
        let w = close_recorder(rec).await?;
        // The writer's count includes what it drained after the loop's last snapshot.
        report.recorder_events_lost = w.events_lost;
        report.recorder = Some(w);
    }
    write_report(r.setup.config(), r.stats_file, &report)?;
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
    log: &LogHandle,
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
fn write_report(
    cfg: &ControllerConfig,
    file: Option<std::fs::File>,
    report: &Report,
) -> Result<()> {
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
