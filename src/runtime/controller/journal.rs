//! The journal's lines of the running controller: the periodic stats, the filter's events,
//! the alarms' changes, the mode, what the start restored, and what a peer's burst held back.
//! Their field names are what an operator filters on (`journalctl -o json`): keep them.

use std::net::SocketAddr;

use crate::core::alarms::{AlarmEntry, AlarmId, AlarmState, AlarmView, Priority};
use crate::core::controller::{CoreCounters, FailSafeReason, FailSafeReasons};
use crate::core::model::cstr::Cstr;
use crate::core::protocol::PlantState;

use super::config::ControllerConfig;
use super::published::RestartInfo;
use super::rt_loop::Snapshot;
use super::stats::{self, Stats};
use super::{operator, peer_log, state};

pub(super) fn log_snapshot(s: &Snapshot, stats: &mut Stats, operator: &operator::Operator) {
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
pub(super) fn log_filter_events(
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
pub(super) fn log_alarm_changes(s: &Snapshot, seen: &mut AlarmView) {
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

pub(super) fn log_mode_change(s: &Snapshot) {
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

/// Say what the start restored (`state`): the journal line, and the words `status` shows.
pub(super) fn log_restart(path: Option<&std::path::Path>, plan: &state::Plan) -> RestartInfo {
    let Some(path) = path else {
        tracing::warn!(
            "no state file (no state_path, no $STATE_DIRECTORY): a restart of this controller \
             forgets its trips and the operator's mode (docs/OPERATING.md, \"Restarts\")"
        );
        return RestartInfo::default();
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
    RestartInfo { path: Some(shown), restored, unknown: plan.restored.unknown.clone() }
}

/// The loop thread is running, its real-time set-up `applied`: say so, and that it is
/// fail-safe until the first sample; tell systemd it is ready.
pub(super) fn log_running(cfg: &ControllerConfig, local: Option<SocketAddr>, applied: &str) {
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
/// The lines `peer` held back that are due at `now` (`all`: every one, the daemon stops),
/// each kind in one line with the count.
pub(super) fn log_held(peer: &mut peer_log::PeerLog, now: u64, all: bool) {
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
