//! What the tokio side publishes to the observers off the loop: the board (the newest snapshot
//! and tick record), the tallies of the tick records, the trend page's feed, and what a status
//! is made of besides the board.

use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};

use crate::core::controller::FailSafeReasons;
use crate::core::model::cstr::Cstr;
use crate::core::operator::{Authority, OperatorView};
use crate::runtime::os;

use super::config::ControllerSetup;
use super::ctl::wire::{
    ActuatorStatus, AlarmStatus, FilterStatus, ParamStatus, RecorderStatus, SetpointStatus,
    StateStatus, StatusReport,
};
use super::rt_loop::{Snapshot, TickRecord};
use super::state::SaveStatus;

/// The operator view a snapshot carries.
pub fn operator_view(s: &Snapshot) -> Option<OperatorView> {
    Some(s.operator)
}

/// The newest snapshot and tick record the tokio side drained, for `status` and for a
/// command's confirmation. `Copy`: published whole through a `watch` channel.
#[derive(Debug, Clone, Copy, Default)]
pub struct Board {
    /// The newest snapshot.
    pub snapshot: Option<Snapshot>,
    /// The newest tick record.
    pub record: Option<TickRecord>,
    /// Monotonic time of the newest snapshot's drain, ns.
    pub snapshot_at_ns: u64,
    /// Monotonic time of the publication, ns.
    pub now_ns: u64,
    /// Deadline misses in the last minute of tick records.
    pub misses_last_minute: u64,
    /// Deadline misses in all the tick records drained.
    pub misses_total: u64,
    /// How saving the state stands, as of the newest snapshot.
    pub save: SaveStatus,
}

/// Feeds the [`Board`] from the drain of the queues, and counts the last minute's misses.
#[derive(Debug)]
pub struct Feed {
    tx: tokio::sync::watch::Sender<Board>,
    board: Board,
    misses: u64,
    /// (woke ns, misses so far) once a second: the last minute's window.
    window: std::collections::VecDeque<(u64, u64)>,
}

impl Feed {
    /// A feed and the receiver the server reads.
    pub fn new() -> (Feed, tokio::sync::watch::Receiver<Board>) {
        let (tx, rx) = tokio::sync::watch::channel(Board::default());
        (Feed { tx, board: Board::default(), misses: 0, window: Default::default() }, rx)
    }

    /// Take a tick record.
    pub fn on_record(&mut self, r: &TickRecord) {
        self.count(r.timing.woke_ns, r.outcome.missed);
        self.board.record = Some(*r);
    }

    /// Count a tick that woke at `t` ns.
    fn count(&mut self, t: u64, missed: bool) {
        if missed {
            self.misses += 1;
        }
        if self.window.back().is_none_or(|&(w, _)| t >= w + 1_000_000_000) {
            self.window.push_back((t, self.misses));
        }
        while self.window.len() > 1 && self.window[1].0 + 60_000_000_000 <= t {
            self.window.pop_front();
        }
    }

    /// How saving the state stands after the write for the next snapshot (if one was due).
    pub fn set_save(&mut self, save: SaveStatus) {
        self.board.save = save;
    }

    /// Take a snapshot drained at monotonic `now_ns`.
    pub fn on_snapshot(&mut self, s: &Snapshot, now_ns: u64) {
        self.board.snapshot = Some(*s);
        self.board.snapshot_at_ns = now_ns;
    }

    /// Publish what was taken, at monotonic `now_ns`.
    pub fn publish(&mut self, now_ns: u64) {
        self.board.now_ns = now_ns;
        let first = self.window.front().map_or(self.misses, |w| w.1);
        self.board.misses_last_minute = self.misses - first;
        self.board.misses_total = self.misses;
        self.tx.send_replace(self.board);
    }
}
/// What a run's start restored, for its status (`super::state`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RestartInfo {
    /// The state file (None: none kept).
    pub path: Option<String>,
    /// What was restored, in words.
    pub restored: Option<String>,
    /// Why not (wholly): the run started with the `state_unknown` trip.
    pub unknown: Option<String>,
}

/// The run's fixed facts a status shows.
#[derive(Debug, Clone)]
struct Info {
    control_mode: &'static str,
    params: Vec<String>,
    recorder_enabled: bool,
    recorder_dir: String,
    /// The configured set point (until the loop reports one).
    setpoint: SetpointStatus,
    /// The point of no return (a reload of the lower bound of U moves it), and the trip's U
    /// (dimensionless, fixed for the run): the time to act.
    separatrix: Arc<Mutex<Option<crate::core::model::ignition::Separatrix>>>,
    trip_u: f64,
    /// What the start restored.
    restart: RestartInfo,
}

/// What a status is made of besides the board: the model and the run's fixed facts. The
/// control socket's `status` and the trend page (`runtime::http::trend`) both make theirs
/// with it, so the two cannot differ.
#[derive(Debug, Clone)]
pub(crate) struct StatusSource {
    model: Cstr,
    info: Info,
}

impl StatusSource {
    /// For the loop `setup` runs, started from `restart`.
    pub(crate) fn new(setup: &ControllerSetup, restart: RestartInfo) -> StatusSource {
        let cfg = setup.config();
        let model = setup.model();
        let law = setup.law();
        let t_d = model.temperature(law.x_desired[1]);
        let setpoint = SetpointStatus {
            target_k: t_d,
            current_k: t_d,
            ramp_k_per_min: 0.0,
            c_d_mol_cm3: model.concentration(law.x_desired[0]),
            u_d_cal_cm2_s_k: model.u_physical(law.u_desired[0]),
        };
        let info = Info {
            control_mode: cfg.mode.as_str(),
            params: cfg.filter.estimate.clone(),
            recorder_enabled: cfg.recorder.enabled,
            recorder_dir: cfg.recorder.dir.display().to_string(),
            setpoint,
            separatrix: Arc::new(Mutex::new(setup.core_settings(None).separatrix)),
            trip_u: model.u_of(cfg.control.u_upper_cal_cm2_s_k),
            restart,
        };
        StatusSource { model, info }
    }

    /// The status of board `b`.
    pub(crate) fn report(&self, b: &Board) -> StatusReport {
        status_report(b, &self.model, &self.info)
    }

    /// The point of no return after a reload of the lower bound of U (`setup`'s).
    pub(crate) fn reloaded(&self, setup: &ControllerSetup) {
        *self.info.separatrix.lock().unwrap_or_else(|e| e.into_inner()) =
            setup.core_settings(None).separatrix;
    }

    /// The model a status's figures are in (and a command is validated against).
    pub(crate) fn model(&self) -> &Cstr {
        &self.model
    }

    /// The configured set point, K (until the loop reports one).
    pub(crate) fn setpoint_k(&self) -> f64 {
        self.info.setpoint.current_k
    }
}

fn status_report(b: &Board, model: &Cstr, info: &Info) -> StatusReport {
    let snap = b.snapshot;
    let view = snap.and_then(|s| operator_view(&s));
    // The record is newer than the snapshot (one per tick, drained every 20 ms).
    let (reasons, estimate, sample) = match (b.record, snap) {
        (Some(r), _) => (r.reasons, Some(r.estimate), r.sample),
        (None, Some(s)) => (s.reasons, Some(s.estimate), s.sample),
        (None, None) => (0, None, None),
    };
    let r = FailSafeReasons::from_bits(reasons);
    let alarms = snap.map(|s| s.alarms).unwrap_or_default();
    let mode = if alarms.tripped() {
        "tripped"
    } else if !r.is_empty() {
        "fail-safe"
    } else {
        view.map_or(Authority::Auto, |v| v.authority).as_str()
    };
    let core = snap.map(|s| s.core).unwrap_or_default();
    let est = estimate.filter(|_| sample.is_some());
    // The operator's time to act: how long the trip's cooling takes the model, from the
    // estimate, to the point of no return (a few ms of integration, on this side).
    let sep = *info.separatrix.lock().unwrap_or_else(|e| e.into_inner());
    let time_to_extinction_s = match (alarms.tripped(), est, sep.as_ref()) {
        (true, Some(e), Some(sep)) => crate::core::model::ignition::time_to_extinction(
            model,
            sep,
            nalgebra::Vector2::new(e.x[0], e.x[1]),
            info.trip_u,
            3600.0,
        ),
        _ => None,
    };
    let rs = &info.restart;
    let state = rs.path.as_ref().map(|path| StateStatus {
        path: path.clone(),
        restored: rs.restored.clone(),
        unknown: rs.unknown.clone(),
        save_error: b.save.error.map(|k| format!("{path}: cannot write: {k}")),
    });
    let window = snap.and_then(|s| s.consistency).map(|c| c.0).filter(|w| w.filled);
    StatusReport {
        mode: mode.into(),
        fail_safe_reasons: r.iter().map(|x| x.as_str().to_string()).collect(),
        tripped: alarms.tripped(),
        alarms: alarms
            .iter()
            .filter(|(_, state, _)| *state != crate::core::alarms::AlarmState::Normal)
            .map(|(name, state, priority)| AlarmStatus {
                name: name.into(),
                state: state.as_str().into(),
                priority: priority.as_str().into(),
            })
            .collect(),
        actuator: (core.readback_samples > 0).then(|| {
            let (rb, bank) = (&core.readback, &core.bank);
            ActuatorStatus {
                agrees: rb.discrepancy_s == 0.0 && !bank.active,
                discrepancy_s: rb.discrepancy_s,
                last: rb.last.map(|v| v.as_str().to_string()),
                estimate_integrates: bank.driver.as_str().into(),
                two_filters: bank.active,
                other_temperature_hat_k: bank
                    .active
                    .then(|| model.temperature(bank.other_x2))
                    .filter(|t| t.is_finite()),
                evidence: bank.evidence,
                evidence_needed: crate::core::bank::EVIDENCE,
                refused: rb.refused_total(),
                discrepant: rb.discrepant_total(),
                switches: bank.switches,
            }
        }),
        time_to_extinction_s,
        state,
        control_mode: info.control_mode.into(),
        temperature_measured_k: sample.map(|l| l.temperature_k),
        plant_time_s: sample.map(|l| l.plant_time_s),
        temperature_hat_k: est.map(|e| model.temperature(e.x[1])),
        c_hat_mol_cm3: est.map(|e| model.concentration(e.x[0])),
        params: est
            .map(|e| {
                info.params
                    .iter()
                    .zip(e.params.iter().take(e.n_params))
                    .map(|(n, v)| ParamStatus { name: n.clone(), value: *v })
                    .collect()
            })
            .unwrap_or_default(),
        u_cal_cm2_s_k: b.record.map(|r| r.u_cal_cm2_s_k),
        beta: b.record.map(|r| r.beta).filter(|x| x.is_finite()),
        setpoint: view.map_or(info.setpoint, |v| v.setpoint.into()),
        manual_u_cal_cm2_s_k: view
            .filter(|v| v.authority == Authority::Manual)
            .map(|v| v.manual_u_cal_cm2_s_k),
        filter: FilterStatus {
            consistency_monitor: snap.is_some_and(|s| s.consistency.is_some()),
            nis_window_mean: window.map(|w| w.mean_nis),
            z_window_mean: window.map(|w| w.mean_z),
            inflations: core.consistency_inflations,
            failures: core.filter_failures,
            failure_fail_safes: core.filter_fail_safes,
            gate_restarts: core.gate_restarts,
            operator_resets: view.map_or(0, |v| v.filter_resets),
        },
        ticks: b.record.map_or(0, |r| r.tick + 1),
        // The records are newer than the snapshot; the snapshot counts the records a full
        // queue dropped.
        deadline_misses: snap.map_or(0, |s| s.lifetime.deadline_misses).max(b.misses_total),
        deadline_misses_last_minute: b.misses_last_minute,
        samples_ok: core.samples_ok,
        samples_rejected: core.rejected.total(),
        uptime_s: snap.map_or(0.0, |s| {
            (s.looped.running_ns + b.now_ns.saturating_sub(b.snapshot_at_ns)) as f64 * 1e-9
        }),
        recorder: RecorderStatus {
            enabled: info.recorder_enabled,
            dir: info.recorder_dir.clone(),
            events_lost: snap.map_or(0, |s| s.looped.recorder_events_lost),
        },
        allocations_after_first_tick: snap.and_then(|s| s.looped.allocations_after_first_tick),
        operator_commands_applied: view.map_or(0, |v| v.applied),
        last_applied_id: view.map_or(0, |v| v.last_applied_id),
        snapshot_age_s: snap.map(|_| b.now_ns.saturating_sub(b.snapshot_at_ns) as f64 * 1e-9),
        pid: std::process::id(),
    }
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
    pub board: tokio::sync::watch::Receiver<Board>,
    /// Counts from the tick records since the start.
    pub tallies: tokio::sync::watch::Receiver<Tallies>,
    /// Bytes the flight recorder has written (0 without one).
    pub recorder_bytes: Arc<AtomicU64>,
    /// The trend page's last ten minutes (fed when the endpoint is on).
    pub trend: crate::runtime::trend::Trend,
}

/// The drain's end of [`Published`]; `run` takes it.
#[derive(Debug)]
pub struct Publisher {
    pub(super) feed: Feed,
    pub(super) board: tokio::sync::watch::Receiver<Board>,
    tallies_tx: tokio::sync::watch::Sender<Tallies>,
    tallies: Tallies,
    pub(super) recorder_bytes: Arc<AtomicU64>,
    pub(super) trend: crate::runtime::trend::Trend,
    /// None until [`Publisher::start_trend`]: nobody can see the page without the endpoint.
    pub(super) trend_feed: Option<TrendFeed>,
    /// What the start restored (`state`), for the status the page shows.
    restart: RestartInfo,
}

impl Publisher {
    /// A publisher, and the view an observer reads.
    pub fn new() -> (Publisher, Published) {
        let (feed, board) = Feed::new();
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
            restart: RestartInfo::default(),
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
    pub fn set_restart(&mut self, restart: RestartInfo) {
        self.restart = restart;
    }

    pub(super) fn on_snapshot(&mut self, s: &Snapshot, now_ns: u64) {
        self.feed.on_snapshot(s, now_ns);
        if let Some(t) = &mut self.trend_feed {
            t.feeder.handle_setpoint(s.operator.setpoint.current_k);
        }
    }

    pub(super) fn on_record(&mut self, r: &TickRecord) {
        if let Some(t) = &mut self.trend_feed {
            t.feeder.handle_record(r);
        }
        self.feed.on_record(r);
        let t = &mut self.tallies;
        t.wakeup.record(r.outcome.wakeup_latency_ns.max(1));
        t.exec.record(r.outcome.exec_ns.max(1));
    }

    pub(super) fn publish(&mut self, now_ns: u64) {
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
pub(super) struct TrendFeed {
    pub(super) feeder: crate::runtime::trend::Feeder,
    pub(super) status: StatusSource,
    pub(super) board: tokio::sync::watch::Receiver<Board>,
}

impl TrendFeed {
    /// A feed of `trend` for the loop `setup` runs, its status read from `board`.
    fn new(
        setup: &ControllerSetup,
        restart: RestartInfo,
        trend: crate::runtime::trend::Trend,
        board: tokio::sync::watch::Receiver<Board>,
    ) -> TrendFeed {
        use crate::runtime::trend::{Buckets, Feeder};
        let status = StatusSource::new(setup, restart);
        let offset = os::realtime_now_unix_ns() as i128 - os::monotonic_now_ns() as i128;
        let buckets = Buckets::new(setup.model(), status.setpoint_k(), offset);
        TrendFeed { feeder: Feeder::new(trend, buckets), status, board }
    }

    /// After the board was published at monotonic `now_ns`.
    pub(super) fn publish(&mut self, now_ns: u64) {
        let (status, board) = (&self.status, &self.board);
        self.feeder.publish(now_ns, || {
            serde_json::to_string(&status.report(&board.borrow())).unwrap_or_default()
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_last_minute_counts_only_the_misses_of_the_last_minute() {
        let (mut feed, rx) = Feed::new();
        let s = 1_000_000_000u64;
        // One miss a second for 100 s, between ticks that met their deadline.
        for i in 0..100 {
            feed.count(i * s, true);
            feed.count(i * s + s / 2, false);
        }
        feed.publish(100 * s);
        let m = rx.borrow().misses_last_minute;
        assert!((59..=61).contains(&m), "{m}");
    }
}
