//! The controller daemon: configuration, and the runtime that wires the pure core to a socket,
//! a real-time thread and the tokio side (signals, logging, stats, telemetry).
//!
//! The pure core it wires is [`crate::core::controller`]: datagrams and ticks in, commands
//! out; tested in simulated time.
//!
//! - [`config`]: the configuration file and the setup validated from it, once.
//! - [`ctl`]: the operator's control socket (server and client) and its wire format.
//! - [`rt_loop`]: the periodic thread (absolute deadlines, no allocation, lock or log).
//! - [`operator`]: the lines for a person: the rounded stats line, STATUS=, warnings in words.
//! - [`peer_log`]: the rate of the lines a peer drives, and what was held back.
//! - [`stats`]: histograms, telemetry CSV and the report, on the non-real-time side.
//! - [`virtual_rt`]: a virtual socket, to run the loop on scripted time in tests (with the
//!   virtual clock of `runtime::clock`).

pub mod config;
pub mod ctl;
pub mod operator;
pub mod peer_log;
pub mod rt_loop;
pub mod state;
pub mod stats;
pub mod virtual_rt;

pub use self::config::{
    AlignSpec, ControllerConfig, ControllerSetup, GateSpec, PlausibilitySpec, RELOADABLE,
    ReloadError,
};

use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, anyhow};

use crate::core::alarms::{AlarmEntry, AlarmId, AlarmState, AlarmView, Priority};
use crate::core::config::ConfigError;
use crate::core::deadline::{DeadlineTracker, Schedule};
pub use crate::core::faults::TestHooks;
use crate::core::model::cstr::Cstr;
use crate::core::protocol::{Key, PlantState};
use crate::core::tick::Tick;
use crate::runtime::clock::{Faulty, FaultySocket, OsClock};
pub use crate::runtime::os::RtSpec;
use crate::runtime::os::{self, RtOptions};

use self::rt_loop::{Clock, Datagrams, LoopExit, RtLoop, Snapshot, TickRecord};
use self::stats::{Report, Stats};
use crate::core::controller::{ControllerCore, CoreCounters, FailSafeReason, FailSafeReasons};

/// An event for the running daemon.
#[derive(Debug)]
pub enum Event {
    /// Stop (SIGTERM, SIGINT).
    Shutdown,
    /// Re-read configuration (SIGHUP): the file's setup, or why it does not load.
    Reload(Box<Result<ControllerSetup, ConfigError>>),
}

fn log_snapshot(s: &Snapshot, stats: &mut Stats, operator: &operator::Operator) {
    let (wake, exec) = stats.take_interval();
    let i = &s.interval;
    // None (the field left out) where a figure is not defined yet: no NaN in the journal.
    let law = stats::LawReport::from(s.core.law_figures());
    let est = operator.estimate(s);
    tracing::info!(
        target: "cstrctl::stats",
        ticks = s.ticks,
        deadline_misses = s.lifetime.deadline_misses,
        missed_cycles = s.lifetime.missed_cycles,
        interval_deadline_misses = i.deadline_misses,
        interval_missed_cycles = i.missed_cycles,
        longest_miss_run = s.lifetime.longest_miss_run,
        ticks_without_new_sample = s.looped.stale_ticks,
        samples_ok = s.core.samples_ok,
        samples_rejected = s.core.rejected.total(),
        filter_failures = s.core.filter_failures,
        command_gaps = s.core.command_gaps,
        implausible_stamps = s.core.implausible_stamps,
        peer_version = s.core.peer_version,
        readback_samples = s.core.readback_samples,
        plant_mode_changes = s.core.plant_mode_changes,
        actuator_mismatches = s.core.actuator_mismatches,
        readback_refused = s.core.readback.refused_total(),
        readback_discrepant = s.core.readback.discrepant_total(),
        readback_discrepancy_s = crate::runtime::human::round_to(s.core.readback.discrepancy_s, 3),
        estimate_integrates = s.core.bank.driver.as_str(),
        hypothesis_switches = s.core.bank.switches,
        records_dropped = s.looped.records_dropped,
        recorder_events_lost = s.looped.recorder_events_lost,
        wakeup_p50_us = wake.p50,
        wakeup_p99_us = wake.p99,
        wakeup_p999_us = wake.p999,
        wakeup_max_us = wake.max,
        exec_p50_us = exec.p50,
        exec_p99_us = exec.p99,
        exec_max_us = exec.max,
        temperature_hat_k = est.map(|e| e.0),
        c_hat_mol_cm3 = est.map(|e| e.1),
        last_sample_temperature_k = s.sample.map(|l| l.temperature_k),
        last_sample_plant_time_s = s.sample.map(|l| crate::runtime::human::round_to(l.plant_time_s, 6)),
        mode = if s.alarms.tripped() {
            "tripped"
        } else if s.reasons == 0 {
            "normal"
        } else {
            "fail-safe"
        },
        u_changes = s.core.u_changes,
        u_changes_per_minute = law.u_changes_per_minute,
        mean_u_cal_cm2_s_k = law.mean_u_cal_cm2_s_k,
        singular_time_fraction = law.singular_time_fraction,
        dwell_holds = s.core.actuator.dwell_holds,
        rate_limited = s.core.actuator.rate_limited,
        alarms_standing = s.alarms.standing(),
        tripped = s.alarms.tripped(),
        "loop stats"
    );
    // The line a person reads; the event above is for `journalctl -o json` and filters.
    tracing::info!(target: "cstrctl::human", "{}", operator.stats_line(s, wake.p99));
    for (reason, n) in s.core.rejected.iter().filter(|(_, n)| *n > 0) {
        tracing::info!(target: "cstrctl::stats", reason, count = n, "samples rejected");
    }
}

/// " (and N more since S s ago)" for a line that says what its kind held back (`peer_log`).
fn held_words(held: u64, since_ns: u64, now_ns: u64, what: &str) -> String {
    if held == 0 {
        return String::new();
    }
    let ago = now_ns.saturating_sub(since_ns) as f64 * 1e-9;
    format!(" (and {held} more {what} in the last {} s, not logged one by one)", ago.round())
}

/// Filter failures and consistency detections since the last call, once each, at warning:
/// an operator filters on `FILTER_EVENT` (`restart`, `inflation`). The lines a peer drives
/// (refused filter steps, the plant's mode, refused and disagreeing read-backs) go through
/// `peer` at `now_ns` (`peer_log`): a burst, then one per 10 s, each with what was held back.
fn log_filter_events(
    s: &Snapshot,
    seen: &mut CoreCounters,
    model: &Cstr,
    peer: &mut peer_log::PeerLog,
    now_ns: u64,
) {
    use peer_log::{Admit, PeerLine};
    let c = &s.core;
    let mut admit = |kind: PeerLine, n: u64| match peer.admit(kind, n, now_ns) {
        Admit::Write { held, since_ns } => Some(held_words(held, since_ns, now_ns, kind.what())),
        Admit::Hold => None,
    };
    if c.filter_failures > seen.filter_failures
        && let Some(more) = admit(PeerLine::FilterRestart, c.filter_failures - seen.filter_failures)
    {
        tracing::warn!(
            filter_event = "restart",
            filter_failures = c.filter_failures,
            new_failures = c.filter_failures - seen.filter_failures,
            filter_fail_safes = c.filter_fail_safes,
            temperature_hat_k = model.temperature(s.estimate.x[1]),
            "filter step refused: restarted from the last good estimate{more}"
        );
    }
    if c.consistency_inflations > seen.consistency_inflations {
        let (w, kind) = s.consistency.unwrap_or_default();
        tracing::warn!(
            filter_event = "inflation",
            inconsistency = kind.map_or("unknown", |k| k.as_str()),
            consistency_inflations = c.consistency_inflations,
            window_mean_nis = w.mean_nis,
            window_mean_z = w.mean_z,
            "filter inconsistent with its innovations: covariance inflated"
        );
    }
    if c.command_gaps > seen.command_gaps {
        tracing::warn!(
            filter_event = "command_gap",
            command_gaps = c.command_gaps,
            temperature_hat_k = model.temperature(s.estimate.x[1]),
            "no command for longer than the plant's command timeout: the plant applied its \
             own fail-safe U meanwhile; the filter's covariance restarted"
        );
    }
    if c.peer_version != seen.peer_version {
        tracing::info!(
            peer_version = c.peer_version.unwrap_or(0),
            "the plant speaks protocol version {}",
            c.peer_version.unwrap_or(0)
        );
    }
    if c.plant_state != seen.plant_state
        && let Some(m) = c.plant_state
        && let Some(more) =
            admit(PeerLine::PlantMode, c.plant_mode_changes - seen.plant_mode_changes)
    {
        let own = matches!(m, PlantState::FailSafe | PlantState::Held);
        // The plant's own U before this controller's commands reach it (a plant started
        // first, or one that restarted) is the start-up; a plant that stops following them
        // is a fault.
        let was_following = seen.plant_state == Some(PlantState::Commanded);
        if own && !was_following {
            tracing::info!(
                plant_mode = m.as_str(),
                plant_mode_changes = c.plant_mode_changes,
                "the plant applies its own U ({}) until this controller's commands reach it",
                m.as_str()
            );
        } else if own {
            tracing::warn!(
                plant_mode = m.as_str(),
                plant_mode_changes = c.plant_mode_changes,
                "the plant reports it applies its own U ({}), not this controller's commands{more}",
                m.as_str()
            );
        } else {
            tracing::info!(
                plant_mode = m.as_str(),
                plant_mode_changes = c.plant_mode_changes,
                "the plant reports mode {}{more}",
                m.as_str()
            );
        }
    }
    let (rb, was) = (&c.readback, &seen.readback);
    let refused = rb.refused_total() - was.refused_total();
    if refused > 0
        && let Some(more) = admit(PeerLine::ReadbackRefused, refused)
    {
        let by: Vec<String> = rb
            .refused_iter()
            .zip(was.refused_iter())
            .filter(|((_, n), (_, m))| n > m)
            .map(|((name, n), (_, m))| format!("{} {name}", n - m))
            .collect();
        tracing::warn!(
            readback_event = "refused",
            readback_refused = rb.refused_total(),
            reasons = by.join(", "),
            "read-back refused ({}): a U no plant applies (non-finite, negative, or outside the \
             bounds of U); the sample's temperature is used, with the commanded U{more}",
            by.join(", ")
        );
    }
    let (bank, was_bank) = (&c.bank, &seen.bank);
    if bank.episodes > was_bank.episodes
        && let Some(more) = admit(PeerLine::Readback, bank.episodes - was_bank.episodes)
    {
        let why = match rb.last {
            Some(crate::core::actuator::Verdict::Disagrees(d)) => d.describe(),
            Some(crate::core::actuator::Verdict::Refused(_)) => "is refused",
            _ => "disagrees",
        };
        tracing::warn!(
            readback_event = "disagrees",
            readback_discrepant = rb.discrepant_total(),
            estimate_integrates = bank.driver.as_str(),
            "the plant's read-back disagrees with the commands (it {why}): two filters run, one \
             with the commanded U, one with the reported U; the estimate integrates the {} U \
             until the temperatures say which is right{more}",
            bank.driver.as_str()
        );
    }
    if bank.switches > was_bank.switches
        && let Some(more) = admit(PeerLine::Readback, bank.switches - was_bank.switches)
    {
        let what = match bank.driver {
            crate::core::bank::Hypothesis::Reported => {
                "the temperatures bear out the U the plant reports: its actuator does not \
                 follow the commands; the estimate integrates the reported U"
            }
            crate::core::bank::Hypothesis::Commanded => {
                "the temperatures bear out the commanded U: the plant's read-back is wrong; the \
                 estimate integrates the commanded U"
            }
        };
        tracing::warn!(
            readback_event = "switch",
            estimate_integrates = bank.driver.as_str(),
            hypothesis_switches = bank.switches,
            temperature_hat_k = model.temperature(s.estimate.x[1]),
            "{what}{more}"
        );
    }
    if c.implausible_stamps > 0 && seen.implausible_stamps == 0 {
        tracing::warn!(
            clock_event = "implausible_stamps",
            implausible_stamps = c.implausible_stamps,
            "the plant's send stamps (sent_unix_ns) disagree with when its samples arrive (not \
             a Unix clock, or a wrong one): when a change of U reaches the plant is taken from \
             this controller's own receipts instead, and the stamps only while they agree \
             (logged once)"
        );
    }
    *seen = *c;
}

/// Every alarm whose state changed since `seen`, once, at its priority's level (an
/// acknowledgement at info): `ALARM=`, `ALARM_STATE=` (ISA-18.2), `ALARM_PRIORITY=`, the value
/// and the limit. An operator filters on `ALARM` or `-p warning`.
fn log_alarm_changes(s: &Snapshot, seen: &mut AlarmView) {
    for e in s.alarms.entries() {
        let before = seen.get(e.id).state;
        if e.state == before {
            continue;
        }
        let acked = e.state == AlarmState::Acknowledged
            || (e.state == AlarmState::Normal
                && matches!(before, AlarmState::ReturnedUnacknowledged | AlarmState::Latched));
        let mut text = alarm_words(e, before, acked);
        if e.id == crate::core::alarms::AlarmId::Actuator && e.state.is_active() && !acked {
            text.push_str(&actuator_words(&s.core));
        }
        let finite = |v: f64| v.is_finite().then_some(v);
        macro_rules! alarm_line {
            ($level:ident) => {
                tracing::$level!(
                    alarm = e.id.name(),
                    alarm_state = e.state.as_str(),
                    alarm_previous_state = before.as_str(),
                    alarm_priority = e.priority.as_str(),
                    alarm_value_k =
                        finite(e.value_k).map(|v| crate::runtime::human::round_to(v, 2)),
                    alarm_limit_k = finite(e.limit_k),
                    alarm_plant_time_s =
                        finite(e.changed_at_s).map(|t| crate::runtime::human::round_to(t, 3)),
                    tripped = s.alarms.tripped(),
                    filter_failures = s.core.filter_failures,
                    consistency_inflations = s.core.consistency_inflations,
                    gate_restarts = s.core.gate_restarts,
                    "{text}"
                )
            };
        }
        match alarm_level(acked, e.priority) {
            tracing::Level::ERROR => alarm_line!(error),
            tracing::Level::WARN => alarm_line!(warn),
            _ => alarm_line!(info),
        }
    }
    *seen = s.alarms;
}

/// What the actuator alarm's raise adds: how the read-back disagrees, and which U the
/// estimate integrates.
fn actuator_words(c: &CoreCounters) -> String {
    use crate::core::actuator::Verdict;
    let how = match c.readback.last {
        Some(Verdict::Disagrees(d)) => format!("the plant {}", d.describe()),
        Some(Verdict::Refused(r)) => format!("its read-back is refused ({})", r.as_str()),
        _ => "its read-back disagrees".into(),
    };
    format!(
        " ({how}; the estimate integrates the {} U, decided by the temperatures)",
        c.bank.driver.as_str()
    )
}

/// The journal's level of an alarm's change: its priority's for a raise or a clear (so that
/// `-p warning` shows both ends of every alarm that matters), info for an acknowledgement.
fn alarm_level(acked: bool, p: Priority) -> tracing::Level {
    match (acked, p) {
        (false, Priority::Critical) => tracing::Level::ERROR,
        (false, Priority::High | Priority::Medium) => tracing::Level::WARN,
        _ => tracing::Level::INFO,
    }
}

/// What an alarm's change means, for the operator reading the journal.
fn alarm_words(e: &AlarmEntry, before: AlarmState, acked: bool) -> String {
    let what = e.id.describe();
    let (v, l) = (e.value_k, e.limit_k);
    let value = if v.is_finite() { format!(" ({v:.1} K, limit {l} K)") } else { String::new() };
    let symbol = if e.id.is_measured() { "T measured (median)" } else { "T̂" };
    match (e.state, e.id.is_trip()) {
        (AlarmState::Unacknowledged, true) if e.id == AlarmId::StateUnknown => format!(
            "TRIP: {what}: maximum cooling forced over the law, manual and fail-safe from the \
             start, until acknowledged (docs/OPERATING.md, \"Restarts\")"
        ),
        (AlarmState::Unacknowledged, _) if e.id == AlarmId::Extinguished => format!(
            "ALARM: {what} (T̂ {v:.1} K): the reactor has to be restarted from cold \
             (docs/ALARMS.md, \"Extinguished\")"
        ),
        (AlarmState::Unacknowledged, true) => format!(
            "TRIP: {what}: {symbol} {v:.1} K above the trip limit {l} K; maximum cooling forced \
             over the law, manual and fail-safe, until acknowledged with the temperature back \
             below the limit less the deadband"
        ),
        (AlarmState::Unacknowledged, false) => format!("alarm: {what}{value}"),
        (AlarmState::Latched, _) => format!(
            "trip cause cleared: {what}{value}; the trip still holds maximum cooling until \
             acknowledged"
        ),
        (AlarmState::Normal, true) if before == AlarmState::Latched => {
            format!("trip released by acknowledgement: {what}; the controller is back in control")
        }
        (AlarmState::Acknowledged, true) => format!(
            "trip acknowledged: {what}; it holds maximum cooling until the temperature is back \
             below the limit less the deadband and it is acknowledged again"
        ),
        (AlarmState::Acknowledged, false) => format!("alarm acknowledged: {what}"),
        _ if acked => format!("alarm acknowledged: {what}, back to normal"),
        _ => format!("alarm cleared: {what}{value}"),
    }
}

fn log_mode_change(s: &Snapshot) {
    let r = FailSafeReasons::from_bits(s.reasons);
    if r.is_empty() {
        tracing::info!(
            mode = "normal",
            mode_changes = s.core.mode_changes,
            "normal operation resumed"
        );
    } else {
        tracing::warn!(
            mode = "fail-safe",
            fail_safe_reasons = r.describe(),
            mode_changes = s.core.mode_changes,
            "entering fail-safe mode"
        );
    }
}

/// The non-real-time side of a recording: the writer thread and its inputs.
struct Recording {
    /// The real-time end, until the loop takes it.
    tx: Option<crate::runtime::recorder::RecorderTx>,
    reconfigs: std::sync::mpsc::Sender<serde_json::Value>,
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<crate::runtime::recorder::WriterReport>,
}

/// Start the recorder's writer if `cfg.recorder` is enabled, its first file written (so that
/// a directory it cannot write is an error at start-up). The core was built at `core_start_ns`.
fn start_recorder(
    cfg: &ControllerConfig,
    key: Option<&Key>,
    core_start_ns: u64,
    restored: Option<crate::core::persisted::Restored>,
    bytes: Arc<AtomicU64>,
) -> Result<Option<Recording>> {
    if !cfg.recorder.enabled {
        return Ok(None);
    }
    let config = serde_json::to_value(cfg)?;
    // Replay rebuilds the core from this JSON: it must give back this very configuration.
    let back: ControllerConfig = serde_json::from_value(config.clone())?;
    if &back != cfg {
        return Err(anyhow!("recorder: the configuration does not read back from JSON unchanged"));
    }
    let (tx, rx) = crate::runtime::recorder::queue(cfg.recorder.queue_capacity);
    let (reconf_tx, reconf_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let setup = crate::runtime::recorder::WriterSetup {
        spec: cfg.recorder.clone(),
        run_id: crate::runtime::recorder::new_run_id(),
        core_start_ns,
        key_fingerprint: key.map(crate::runtime::recorder::key_fingerprint),
        config,
        restored,
    };
    let dir = cfg.recorder.dir.display().to_string();
    let thread =
        crate::runtime::recorder::spawn_writer_counted(setup, rx, reconf_rx, stop.clone(), bytes)
            .with_context(|| format!("recorder.dir {dir}: cannot start recording"))?;
    tracing::info!(
        dir,
        max_file_bytes = cfg.recorder.max_file_bytes,
        max_files = cfg.recorder.max_files,
        "recording"
    );
    Ok(Some(Recording { tx: Some(tx), reconfigs: reconf_tx, stop, thread }))
}

/// What the tokio side counts from every tick record it drained (those the loop's queue had
/// room for: the records the stats file's percentiles come from).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Tallies {
    /// Wakeup latency: how late the loop woke after its scheduled start.
    pub wakeup: crate::runtime::stats::Buckets,
    /// Execution time of a tick.
    pub exec: crate::runtime::stats::Buckets,
}

/// What the tokio side shows to observers off the loop (the HTTP endpoint, `runtime::http`):
/// only what the drain of the queues already took, so an observer never reaches the loop.
#[derive(Debug, Clone)]
pub struct Published {
    /// The control socket's board: the newest snapshot and tick record.
    pub board: tokio::sync::watch::Receiver<ctl::Board>,
    /// Counts from the tick records since the start.
    pub tallies: tokio::sync::watch::Receiver<Tallies>,
    /// Bytes the flight recorder has written (0 without one).
    pub recorder_bytes: Arc<AtomicU64>,
    /// The trend page's last ten minutes (fed when the endpoint is on).
    pub trend: crate::runtime::trend::Trend,
}

/// The drain's end of [`Published`]; [`run`] takes it.
#[derive(Debug)]
pub struct Publisher {
    feed: ctl::Feed,
    board: tokio::sync::watch::Receiver<ctl::Board>,
    tallies_tx: tokio::sync::watch::Sender<Tallies>,
    tallies: Tallies,
    recorder_bytes: Arc<AtomicU64>,
    trend: crate::runtime::trend::Trend,
    /// None until [`Publisher::start_trend`]: nobody can see the page without the endpoint.
    trend_feed: Option<TrendFeed>,
    /// What the start restored (`state`), for the status the page shows.
    restart: ctl::RestartInfo,
}

impl Publisher {
    /// A publisher, and the view an observer reads.
    pub fn new() -> (Publisher, Published) {
        let (feed, board) = ctl::Feed::new();
        let (tallies_tx, tallies) = tokio::sync::watch::channel(Tallies::default());
        let recorder_bytes = Arc::new(AtomicU64::new(0));
        let trend = crate::runtime::trend::Trend::new();
        let p = Publisher {
            feed,
            board: board.clone(),
            tallies_tx,
            tallies: Tallies::default(),
            recorder_bytes: recorder_bytes.clone(),
            trend: trend.clone(),
            trend_feed: None,
            restart: ctl::RestartInfo::default(),
        };
        (p, Published { board, tallies, recorder_bytes, trend })
    }

    /// Feed the trend page from here on, for the loop `setup` runs.
    pub fn start_trend(&mut self, setup: &ControllerSetup) {
        let restart = self.restart.clone();
        self.trend_feed =
            Some(TrendFeed::new(setup, restart, self.trend.clone(), self.board.clone()));
    }

    /// What the run's start restored, for the statuses it serves.
    pub fn set_restart(&mut self, restart: ctl::RestartInfo) {
        self.restart = restart;
    }

    fn on_snapshot(&mut self, s: &Snapshot, now_ns: u64) {
        self.feed.on_snapshot(s, now_ns);
        if let Some(t) = &mut self.trend_feed {
            t.feeder.handle_setpoint(s.operator.setpoint.current_k);
        }
    }

    fn on_record(&mut self, r: &TickRecord) {
        if let Some(t) = &mut self.trend_feed {
            t.feeder.handle_record(r);
        }
        self.feed.on_record(r);
        let t = &mut self.tallies;
        t.wakeup.record(r.outcome.wakeup_latency_ns.max(1));
        t.exec.record(r.outcome.exec_ns.max(1));
    }

    fn publish(&mut self, now_ns: u64) {
        self.feed.publish(now_ns);
        self.tallies_tx.send_replace(self.tallies);
        if let Some(t) = &mut self.trend_feed {
            t.publish(now_ns);
        }
    }
}

/// The trend page's end of the drain (`runtime::trend`): its downsampler, and what its status
/// is made of (the control socket's board and `status_report`, so that the page and `cstrctl
/// ctl status` show the same fields).
#[derive(Debug)]
struct TrendFeed {
    feeder: crate::runtime::trend::Feeder,
    status: ctl::StatusSource,
    board: tokio::sync::watch::Receiver<ctl::Board>,
}

impl TrendFeed {
    /// A feed of `trend` for the loop `setup` runs, its status read from `board`.
    fn new(
        setup: &ControllerSetup,
        restart: ctl::RestartInfo,
        trend: crate::runtime::trend::Trend,
        board: tokio::sync::watch::Receiver<ctl::Board>,
    ) -> TrendFeed {
        use crate::runtime::trend::{Buckets, Feeder};
        let status = ctl::StatusSource::new(setup, restart);
        let offset = os::realtime_now_unix_ns() as i128 - os::monotonic_now_ns() as i128;
        let buckets = Buckets::new(setup.model(), status.setpoint_k(), offset);
        TrendFeed { feeder: Feeder::new(trend, buckets), status, board }
    }

    /// After the board was published at monotonic `now_ns`.
    fn publish(&mut self, now_ns: u64) {
        let (status, board) = (&self.status, &self.board);
        self.feeder.publish(now_ns, || {
            serde_json::to_string(&status.report(&board.borrow())).unwrap_or_default()
        });
    }
}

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

type ReadyRx = std::sync::mpsc::Receiver<Result<String, String>>;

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

/// Say what the start restored (`state`): the journal line, and the words `status` shows.
fn log_restart(path: Option<&std::path::Path>, plan: &state::Plan) -> ctl::RestartInfo {
    let Some(path) = path else {
        tracing::warn!(
            "no state file (no state_path, no $STATE_DIRECTORY): a restart of this controller \
             forgets its trips and the operator's mode (docs/OPERATING.md, \"Restarts\")"
        );
        return ctl::RestartInfo::default();
    };
    let shown = path.display().to_string();
    let restored = plan.state.map(|s| s.describe());
    match (&plan.restored.unknown, &restored) {
        (Some(why), _) => tracing::error!(
            state_path = shown.as_str(),
            restored = restored.as_deref(),
            state_unknown = true,
            tripped = true,
            "state at start unknown: {why}; started TRIPPED (state_unknown: maximum cooling until \
             acknowledged){}",
            restored.as_deref().map_or(String::new(), |r| format!("; restored: {r}"))
        ),
        (None, Some(r)) => {
            let tripped = plan.state.is_some_and(|s| s.tripped());
            if tripped {
                tracing::warn!(
                    state_path = shown.as_str(),
                    restored = r.as_str(),
                    tripped,
                    "restarted from the saved state: {r} (the trip holds maximum cooling until \
                     acknowledged, as before the restart)"
                );
            } else {
                tracing::info!(
                    state_path = shown.as_str(),
                    restored = r.as_str(),
                    tripped,
                    "restarted from the saved state: {r}"
                );
            }
        }
        (None, None) => tracing::info!(
            state_path = shown.as_str(),
            "no saved state at {shown}: a first start; trips and the operator's mode are saved \
             there from now on"
        ),
    }
    ctl::RestartInfo { path: Some(shown), restored, unknown: plan.restored.unknown.clone() }
}

/// The loop thread is running, its real-time set-up `applied`: say so, and that it is
/// fail-safe until the first sample; tell systemd it is ready.
fn log_running(cfg: &ControllerConfig, local: Option<SocketAddr>, applied: &str) {
    tracing::info!(
        listen = %local.map_or("?".into(), |a| a.to_string()),
        plant = %cfg.plant,
        period_us = cfg.period_us,
        deadline_us = cfg.deadline_us(),
        mode = cfg.mode.as_str(),
        rt = %applied,
        cpu_dma_latency_us = cfg.rt.cpu_dma_latency_us,
        "controller loop running"
    );
    // The start-up, not a fault (info): a plant that does not come is warned of after 5 s
    // ("no sample from …", `human::Silence`).
    tracing::info!(
        mode = "fail-safe",
        fail_safe_reasons = FailSafeReasons::from(FailSafeReason::NoSamples).describe(),
        fail_safe_u_cal_cm2_s_k = cfg.fail_safe_u(),
        "waiting for the first sample from {}: fail-safe U until then",
        cfg.plant
    );
    crate::runtime::service::notify(&[
        sd_notify::NotifyState::Ready,
        sd_notify::NotifyState::Status("running, awaiting samples"),
    ]);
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

/// Stop the recorder's writer and wait for its report.
async fn close_recorder(rec: Recording) -> Result<crate::runtime::recorder::WriterReport> {
    rec.stop.store(true, Ordering::Release);
    let w = tokio::task::spawn_blocking(move || rec.thread.join())
        .await
        .map_err(|e| anyhow!("joining the recorder: {e}"))?
        .map_err(|_| anyhow!("the recorder thread panicked"))?;
    if let Some(e) = &w.error {
        tracing::error!(error = %e, "recording incomplete");
    }
    tracing::info!(
        records = w.records_written,
        bytes = w.bytes_written,
        files = w.files_started,
        events_lost = w.events_lost,
        first_file = %w.first_file.as_deref().map_or("".into(), |p| p.display().to_string()),
        "recording closed"
    );
    Ok(w)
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

/// The first `old_session` refusal has been put in words (once per process).
static SAID_OLD_SESSION: AtomicBool = AtomicBool::new(false);

/// The lines `peer` held back that are due at `now` (`all`: every one, the daemon stops),
/// each kind in one line with the count.
fn log_held(peer: &mut peer_log::PeerLog, now: u64, all: bool) {
    let held: Vec<_> = if all { peer.flush().collect() } else { peer.due(now).collect() };
    for (kind, n, since) in held {
        tracing::warn!(
            suppressed_kind = kind.as_str(),
            suppressed = n,
            suppressed_total = peer.held_total(kind),
            "{n} {} in the last {} s were not logged one by one (the plant drives them; the \
             counters have them all)",
            kind.what(),
            (now.saturating_sub(since) as f64 * 1e-9).round()
        );
    }
}

#[allow(clippy::too_many_arguments)]
fn drain(
    rec: &mut rtrb::Consumer<TickRecord>,
    snaps: &mut rtrb::Consumer<Snapshot>,
    stats: &mut Stats,
    model: &Cstr,
    (seen, seen_alarms, peer): (&mut CoreCounters, &mut AlarmView, &mut peer_log::PeerLog),
    operator: &mut operator::Operator,
    publisher: &mut Publisher,
    saver: &mut Option<state::Saver>,
) {
    while let Ok(r) = rec.pop() {
        stats.on_record(&r);
        publisher.on_record(&r);
        if let Some(w) = operator.on_record(&r) {
            tracing::warn!(sample_timeout = true, "{w}");
        }
    }
    if let Some(e) = stats.take_telemetry_error() {
        tracing::error!(error = %e, "telemetry write failed; control continues, rows from now on are lost");
    }
    let now = os::monotonic_now_ns();
    let mut newest = None;
    while let Ok(s) = snaps.pop() {
        if let Some((reason, w)) = operator.key_mismatch(&s) {
            tracing::warn!(key_mismatch = reason, "{w}");
        }
        let old_sessions = s.core.rejected.get(crate::core::protocol::Reject::OldSession);
        if old_sessions > 0 && !SAID_OLD_SESSION.swap(true, Ordering::Relaxed) {
            let w =
                crate::runtime::human::old_session_notice(crate::runtime::human::Side::Controller);
            tracing::warn!(old_session = old_sessions, "{w}");
        }
        if s.filter_event {
            log_filter_events(&s, seen, model, peer, now);
        }
        if s.mode_changed {
            log_mode_change(&s);
        }
        // On every snapshot: one whose flag was lost with a snapshot the queue dropped still
        // brings its alarm's change.
        if s.alarm_event || s.alarms.changes() != seen_alarms.changes() {
            log_alarm_changes(&s, seen_alarms);
        }
        if s.periodic {
            log_snapshot(&s, stats, operator);
        }
        if s.periodic || s.mode_changed || s.alarm_event {
            let status = operator.status(&s, now);
            crate::runtime::service::notify(&[sd_notify::NotifyState::Status(&status)]);
        }
        if let Some(sv) = saver.as_mut() {
            // Saved before the board shows the snapshot: an operator's reply waits for both.
            let p = crate::core::persisted::Persisted::of(&s.alarms, &s.operator);
            let failing = sv.status().error.is_some();
            match sv.save(&p, now, os::realtime_now_unix_ns()) {
                Some(Err(e)) if !failing => tracing::error!(
                    state_path = %sv.path().display(),
                    "trips and mode NOT SAVED: {e}; a restart now would not restore them (tried \
                     again every second)"
                ),
                Some(Ok(())) if failing => tracing::warn!(
                    state_path = %sv.path().display(),
                    "trips and mode saved again to {}",
                    sv.path().display()
                ),
                _ => {}
            }
            publisher.feed.set_save(sv.status());
        }
        publisher.on_snapshot(&s, now);
        newest = Some(s);
    }
    log_held(peer, now, false);
    publisher.publish(now);
    if let Some(w) = operator.silence(now) {
        tracing::warn!(no_samples = true, "{w}");
        if let Some(s) = &newest {
            let status = operator.status(s, now);
            crate::runtime::service::notify(&[sd_notify::NotifyState::Status(&status)]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::alarms::{AlarmId, Alarms, AlarmsSpec, FilterHealth};

    #[test]
    fn an_alarms_changes_read_in_an_operators_words_at_its_prioritys_level() {
        let mut a = Alarms::new(&AlarmsSpec { enabled: true, ..AlarmsSpec::default() });
        for k in 0..60 {
            a.handle_estimate(k as f64 * 0.1, 490.0, FilterHealth::default());
        }
        let v = a.view();
        let trip = v.get(AlarmId::EstimateHighHigh);
        let text = alarm_words(trip, AlarmState::Normal, false);
        assert!(
            text.starts_with("TRIP: estimated temperature high-high: T̂ 490.0 K above the trip limit 480 K; maximum cooling forced"),
            "{text}"
        );
        assert_eq!(alarm_level(false, trip.priority), tracing::Level::ERROR);
        let high = v.get(AlarmId::EstimateHigh);
        assert_eq!(
            alarm_words(high, AlarmState::Normal, false),
            "alarm: estimated temperature high (490.0 K, limit 470 K)"
        );
        assert_eq!(alarm_level(false, high.priority), tracing::Level::WARN);
        assert_eq!(alarm_level(true, high.priority), tracing::Level::INFO);
        assert_eq!(alarm_level(false, Priority::Low), tracing::Level::INFO);
        for k in 60..250 {
            a.handle_estimate(k as f64 * 0.1, 460.0, FilterHealth::default());
        }
        let latched = a.view();
        let trip = latched.get(AlarmId::EstimateHighHigh);
        assert_eq!(trip.state, AlarmState::Latched);
        let text = alarm_words(trip, AlarmState::Unacknowledged, false);
        assert!(text.starts_with("trip cause cleared: estimated temperature high-high"), "{text}");
        assert!(text.ends_with("the trip still holds maximum cooling until acknowledged"));
        a.acknowledge(25.0);
        let trip = *a.view().get(AlarmId::EstimateHighHigh);
        assert_eq!(
            alarm_words(&trip, AlarmState::Latched, true),
            "trip released by acknowledgement: estimated temperature high-high; the controller \
             is back in control"
        );
    }
}
