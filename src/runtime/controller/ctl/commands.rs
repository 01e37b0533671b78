//! A request's way to the loop: validated, numbered and queued, then confirmed from the board
//! (or not within [`APPLY_WAIT`]), and logged once with its values before and after.

use std::sync::Mutex;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use crate::core::operator::{self, OperatorCommand, OperatorLimits};

use super::access::{Access, Peer};
use super::wire::{ErrorKind, Reply, StatusReport, WireRequest};
use crate::runtime::controller::config::ControllerSetup;
use crate::runtime::controller::published::{Board, RestartInfo, StatusSource, operator_view};

/// How long a command's reply waits for the loop to show it in force.
pub const APPLY_WAIT: Duration = Duration::from_secs(2);
/// The limits a request is validated against (config `operator` and `control`).
pub fn operator_limits(setup: &ControllerSetup) -> OperatorLimits {
    setup.operator_limits()
}
/// What every connection shares.
#[derive(Debug)]
pub struct Shared {
    /// The model and the run's facts a status shows (as the trend page's).
    status: StatusSource,
    limits: Mutex<OperatorLimits>,
    /// The loop's queue of operator commands, and the last id given (ids follow the queue's
    /// order, so both sit under one lock).
    commands: Mutex<(rtrb::Producer<OperatorCommand>, u64)>,
    board: tokio::sync::watch::Receiver<Board>,
    pub(super) access: Access,
    pub(super) idle: Duration,
    pub(super) refused: AtomicU64,
    /// At most one `reset-filter` a minute (`core::operator::ResetGate`).
    resets: Mutex<operator::ResetGate>,
}

impl Shared {
    /// For the loop `setup` runs, started from `restart`, its command queue's end `commands`,
    /// the board `board`.
    pub fn new(
        setup: &ControllerSetup,
        restart: RestartInfo,
        commands: rtrb::Producer<OperatorCommand>,
        board: tokio::sync::watch::Receiver<Board>,
        access: Access,
    ) -> Shared {
        let cfg = setup.config();
        Shared {
            status: StatusSource::new(setup, restart),
            limits: Mutex::new(operator_limits(setup)),
            commands: Mutex::new((commands, 0)),
            board,
            access,
            idle: Duration::from_secs_f64(cfg.control_socket.idle_timeout_s),
            refused: AtomicU64::new(0),
            resets: Mutex::new(operator::ResetGate::default()),
        }
    }

    /// The limits after a reload (SIGHUP may change the bounds of U), and the point of no
    /// return of its lower bound.
    pub fn set_limits(&self, setup: &ControllerSetup) {
        *self.limits.lock().unwrap_or_else(|e| e.into_inner()) = operator_limits(setup);
        self.status.reloaded(setup);
    }

    fn status(&self, b: &Board) -> StatusReport {
        self.status.report(b)
    }
}

/// Who sent a request, for its audit line in the journal. The control socket's peer for now;
/// another way in (an OPC UA session) is another variant with its own fields.
#[derive(Debug, Clone, Copy)]
pub enum Who<'a> {
    /// A peer of the control socket, and the role [`super::authorize`] gave it.
    Socket {
        /// Its credentials.
        peer: &'a Peer,
        /// Its role.
        role: &'a str,
    },
}

impl Who<'_> {
    /// Its uid, gid, pid (where it has them) and role, as the journal's `PEER_*` fields.
    fn peer(&self) -> (Option<u32>, Option<u32>, Option<u32>, &str) {
        match self {
            Who::Socket { peer, role } => (Some(peer.uid), Some(peer.gid), Some(peer.pid), role),
        }
    }
}

impl Shared {
    /// Answer `wire` from `who`: a status from the board; a command validated, numbered and
    /// queued to the loop, then confirmed from the board (or not within [`APPLY_WAIT`]),
    /// and logged once with its values before and after. Every way in takes this one path.
    pub async fn submit(&self, wire: WireRequest, who: &Who<'_>) -> Reply {
        let shared = self;
        let name = wire.name();
        let Some(req) = wire.to_request() else {
            let b = *shared.board.borrow();
            return Reply {
                ok: true,
                command: Some(name.into()),
                status: Some(Box::new(shared.status(&b))),
                ..Reply::error(None, ErrorKind::Malformed, "")
            }
            .clean();
        };
        let (peer_uid, peer_gid, peer_pid, role) = who.peer();
        let limits = *shared.limits.lock().unwrap_or_else(|e| e.into_inner());
        let before_board = *shared.board.borrow();
        let before = shared.status(&before_board);
        // Numbered and queued under one lock, so ids follow the queue's order.
        let queued = {
            let mut q = shared.commands.lock().unwrap_or_else(|e| e.into_inner());
            let id = q.1 + 1;
            let now_ns = crate::runtime::os::monotonic_now_ns();
            let mut resets = shared.resets.lock().unwrap_or_else(|e| e.into_inner());
            let checked = operator::validate(req, shared.status.model(), &limits, id).and_then(
                |cmd| match cmd.action {
                    operator::Action::ResetFilter => resets.check(now_ns).map(|()| cmd),
                    _ => Ok(cmd),
                },
            );
            match checked {
                Err(refusal) => Err((ErrorKind::Refused, refusal.to_string())),
                Ok(cmd) => match q.0.push(cmd) {
                    Ok(()) => {
                        if cmd.action == operator::Action::ResetFilter {
                            resets.admitted(now_ns);
                        }
                        q.1 = id;
                        Ok(id)
                    }
                    Err(_) => Err((
                        ErrorKind::Busy,
                        "the loop has not taken the previous commands yet: nothing changed; try \
                         again"
                            .to_string(),
                    )),
                },
            }
        };
        let id = match queued {
            Ok(id) => id,
            Err((kind, reason)) => {
                tracing::warn!(
                    operator_command = name,
                    operator_refused = "refused",
                    peer_uid,
                    peer_gid,
                    peer_pid,
                    peer_role = role,
                    "operator command {name} refused: {reason}"
                );
                return Reply::error(Some(name), kind, reason);
            }
        };
        let mut rx = shared.board.clone();
        let applied = tokio::time::timeout(APPLY_WAIT, async {
            loop {
                let b = *rx.borrow_and_update();
                if b.snapshot
                    .and_then(|s| operator_view(&s))
                    .is_some_and(|v| v.last_applied_id >= id)
                {
                    return b;
                }
                if rx.changed().await.is_err() {
                    // The daemon is stopping: wait out the bound.
                    std::future::pending::<()>().await;
                }
            }
        })
        .await;
        let before_text = change_values(&wire, &before);
        match applied {
            Ok(b) if b.save.enabled && b.save.error.is_some() => {
                let after_text = change_values(&wire, &shared.status(&b));
                let why = b.save.error.map_or_else(String::new, |k| k.to_string());
                let msg = format!(
                    "{name} (command {id}) is in force ({before_text} → {after_text}) but the state \
                     file could not be written ({why}): a restart now would not restore it; see the \
                     journal and `cstrctl ctl status`"
                );
                tracing::error!(
                    operator_command = name,
                    command_id = id,
                    peer_uid,
                    peer_pid,
                    peer_role = role,
                    before = before_text.as_str(),
                    after = after_text.as_str(),
                    "operator command {name}: {before_text} → {after_text}, NOT SAVED ({why})"
                );
                Reply { id: Some(id), ..Reply::error(Some(name), ErrorKind::NotSaved, msg) }
            }
            Ok(b) => {
                let after = shared.status(&b);
                let after_text = change_values(&wire, &after);
                tracing::info!(
                    operator_command = name,
                    command_id = id,
                    peer_uid,
                    peer_gid,
                    peer_pid,
                    peer_role = role,
                    before = before_text.as_str(),
                    after = after_text.as_str(),
                    "operator command {name}: {before_text} → {after_text}"
                );
                Reply {
                    ok: true,
                    command: Some(name.into()),
                    error: None,
                    message: Some(format!("{name}: {before_text} → {after_text}")),
                    id: Some(id),
                    before: Some(before_text),
                    after: Some(after_text),
                    status: None,
                }
            }
            Err(_) => {
                let msg = format!(
                    "{name} (command {id}) was queued but the loop did not show it applied within \
                     {} s; see `cstrctl ctl status`",
                    APPLY_WAIT.as_secs()
                );
                tracing::warn!(
                    operator_command = name,
                    command_id = id,
                    peer_uid,
                    peer_gid,
                    peer_pid,
                    peer_role = role,
                    before = before_text.as_str(),
                    "operator command {name}: queued, not confirmed by the loop within {} s",
                    APPLY_WAIT.as_secs()
                );
                Reply { id: Some(id), ..Reply::error(Some(name), ErrorKind::NotConfirmed, msg) }
            }
        }
    }
}

/// The values a command changes, in words (as in the journal's BEFORE= and AFTER=).
fn change_values(req: &WireRequest, s: &StatusReport) -> String {
    use crate::runtime::human::sig;
    match req {
        WireRequest::Setpoint { .. } => {
            let sp = &s.setpoint;
            if sp.ramp_k_per_min > 0.0 && sp.current_k != sp.target_k {
                format!(
                    "set point {} K, ramping to {} K at {} K/min",
                    sig(sp.current_k, 5),
                    sig(sp.target_k, 5),
                    sig(sp.ramp_k_per_min, 3)
                )
            } else {
                format!("set point {} K", sig(sp.current_k, 5))
            }
        }
        WireRequest::Manual { .. } | WireRequest::Auto => match s.manual_u_cal_cm2_s_k {
            Some(u) => format!("manual, U {} cal/(cm² s K)", sig(u, 4)),
            None => format!(
                "{}, U {} cal/(cm² s K)",
                s.mode,
                s.u_cal_cm2_s_k.map_or("—".into(), |u| sig(u, 4))
            ),
        },
        WireRequest::ResetFilter => format!("operator filter resets {}", s.filter.operator_resets),
        WireRequest::Ack | WireRequest::Status => {
            // What an acknowledgement changes: the standing alarms' states and the trip.
            let mut t = if s.alarms.is_empty() {
                "alarms: none standing".to_string()
            } else {
                let each: Vec<String> =
                    s.alarms.iter().map(|a| format!("{} {}", a.name, a.state)).collect();
                format!("alarms: {}", each.join(", "))
            };
            if s.tripped {
                t.push_str("; trip latched");
            }
            t
        }
    }
}
