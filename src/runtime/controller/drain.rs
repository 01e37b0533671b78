//! The drain of the loop's queues on the tokio side, every 20 ms: the tick records and
//! snapshots to the stats, the journal, systemd's STATUS=, the state file and the board.

use std::sync::atomic::{AtomicBool, Ordering};

use crate::core::alarms::AlarmView;
use crate::core::controller::CoreCounters;
use crate::core::model::cstr::Cstr;
use crate::runtime::os;

use super::journal::{
    log_alarm_changes, log_filter_events, log_held, log_mode_change, log_snapshot,
};
use super::published::Publisher;
use super::rt_loop::{Snapshot, TickRecord};
use super::stats::Stats;
use super::{operator, peer_log, state};

/// The first `old_session` refusal has been put in words (once per process).
static SAID_OLD_SESSION: AtomicBool = AtomicBool::new(false);

/// The tokio side's ends of the loop's queues, and everything their drain feeds.
#[derive(Debug)]
pub(super) struct Drain {
    /// Tick records in.
    pub(super) records: rtrb::Consumer<TickRecord>,
    /// Snapshots in.
    pub(super) snapshots: rtrb::Consumer<Snapshot>,
    pub(super) stats: Stats,
    pub(super) model: Cstr,
    /// The counters and alarms the journal has said, and what a peer's burst held back.
    pub(super) seen: CoreCounters,
    pub(super) seen_alarms: AlarmView,
    pub(super) peer: peer_log::PeerLog,
    pub(super) operator: operator::Operator,
    pub(super) publisher: Publisher,
    pub(super) saver: Option<state::Saver>,
}

impl Drain {
    /// Drain until the loop's first snapshot (before its first tick) is on the board, for at
    /// most `limit`: a restarted controller's first status, before anyone can ask, already
    /// shows the state it restored.
    pub(super) fn until_first_snapshot(&mut self, limit: std::time::Duration) {
        let t0 = std::time::Instant::now();
        while self.publisher.board.borrow().snapshot.is_none() && t0.elapsed() < limit {
            self.drain();
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }

    /// Take what the queues hold now.
    pub(super) fn drain(&mut self) {
        let Drain {
            records: rec,
            snapshots: snaps,
            stats,
            model,
            seen,
            seen_alarms,
            peer,
            operator,
            publisher,
            saver,
        } = self;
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
                let w = crate::runtime::human::old_session_notice(
                    crate::runtime::human::Side::Controller,
                );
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
}
