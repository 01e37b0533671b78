//! The control socket: an operator's requests to the running controller and its replies, one
//! JSON object per line each way, on a Unix stream socket (docs/OPERATING.md).
//!
//! Served on the tokio side, never on the real-time thread: a command is validated here
//! (`core::operator::validate`) and goes to the loop through a wait-free queue
//! (`rtrb::Producer<OperatorCommand>`), and `status` is answered from the newest snapshot and
//! tick record the tokio side has already drained ([`Board`]). So a client that floods, or
//! connects and never reads, costs this side's time only; the loop never waits for it.
//!
//! Access: the socket file's mode (0660 with `control_socket.group`, else 0600) is the first
//! gate, the peer's credentials (SO_PEERCRED) checked by [`authorize`] the second. Every
//! accepted command is logged once with the peer's uid and pid and the values before and
//! after; every refusal at warning with its reason.
//!
//! The client ([`call`]) is blocking std code: `cstrctl ctl` and `cstrctl hil`'s operator
//! schedule use it.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt};

use crate::core::config::Validator;
use crate::core::controller::FailSafeReasons;
use crate::core::model::cstr::Cstr;
use crate::core::operator::{
    self, Authority, OperatorCommand, OperatorLimits, OperatorView, Request, SetpointView,
};

use super::ControllerSetup;
use super::rt_loop::{Snapshot, TickRecord};
use super::state::SaveStatus;

/// The longest request line accepted, bytes (its newline not counted).
pub const MAX_REQUEST_BYTES: usize = 4096;

/// How long a command's reply waits for the loop to show it in force.
pub const APPLY_WAIT: Duration = Duration::from_secs(2);

/// The socket's file name in the runtime directory.
pub const SOCKET_NAME: &str = "control.sock";

/// The runtime directory of the shipped units (`RuntimeDirectory=`): the plain unit's, and a
/// template instance's with its name.
pub fn unit_runtime_dir(instance: Option<&str>) -> PathBuf {
    match instance {
        None => PathBuf::from("/run/cstrctl-controller"),
        Some(name) => PathBuf::from(format!("/run/cstrctl-controller@{name}")),
    }
}

/// Where a controller run by hand (no `control_socket.path`, no systemd runtime directory)
/// serves its socket, and where `cstrctl ctl` looks for one: `$XDG_RUNTIME_DIR/cstrctl` when
/// that is set (the user's own runtime directory, mode 0700, emptied at logout), else `out`
/// in the working directory, where the daemons write their other outputs.
pub fn hand_run_dir() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").filter(|d| !d.is_empty()) {
        Some(d) => PathBuf::from(d).join("cstrctl"),
        None => PathBuf::from("out"),
    }
}

/// The socket a controller run by hand on UDP port `port` serves in `dir`
/// (`control-PORT.sock`): two controllers cannot share a port, so never the same file, and
/// never a unit's (those are under /run/cstrctl-controller*).
pub fn hand_run_socket(dir: &Path, port: u16) -> PathBuf {
    dir.join(format!("control-{port}.sock"))
}

/// The hand-run sockets in `dir` (`control-PORT.sock`), sorted.
fn hand_run_sockets(dir: &Path) -> Vec<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| {
            let n = e.file_name();
            let n = n.to_string_lossy();
            n.starts_with("control-") && n.ends_with(".sock")
        })
        .filter(|e| e.file_type().is_ok_and(|t| t.is_socket()))
        .map(|e| e.path())
        .collect();
    found.sort();
    found
}

/// Whether a controller answers at `path` (a socket whose server is gone refuses the
/// connection; one the caller may not open counts as there, for its message to say so).
fn answers(path: &Path) -> bool {
    match std::os::unix::net::UnixStream::connect(path) {
        Ok(_) => true,
        Err(e) => e.kind() == std::io::ErrorKind::PermissionDenied,
    }
}

/// The socket `cstrctl ctl` talks to without `--socket` or `--instance`: the shipped unit's
/// (/run/cstrctl-controller/control.sock) if it is there, and any hand-run controller's in
/// [`hand_run_dir`]. One: that one; several that answer: an error naming them (an operator
/// picks with `--socket`, rather than `ctl` guessing between a service and a test run); none:
/// the unit's path, whose error then says where else was looked.
pub fn default_socket() -> Result<PathBuf, String> {
    let unit = unit_runtime_dir(None).join(SOCKET_NAME);
    let mut found: Vec<PathBuf> = Vec::new();
    if std::fs::symlink_metadata(&unit).is_ok() {
        found.push(unit.clone());
    }
    found.extend(hand_run_sockets(&hand_run_dir()));
    if found.len() > 1 {
        found.retain(|p| answers(p));
    }
    match found.len() {
        0 => Ok(unit),
        1 => Ok(found.remove(0)),
        _ => Err(format!(
            "several controllers answer: {}; pick one with --socket PATH (or --instance NAME)",
            found.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        )),
    }
}

/// Config `control_socket`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlSocketSpec {
    /// Serve the control socket.
    pub enabled: bool,
    /// Its path; null: `$RUNTIME_DIRECTORY/control.sock` when systemd sets
    /// `RuntimeDirectory=`, else a hand-run controller's ([`hand_run_socket`]).
    pub path: Option<PathBuf>,
    /// A group whose members may use it besides root and the service's user (mode 0660 and
    /// this group; without it 0600).
    pub group: Option<String>,
    /// Connections served at once; more are refused with a reply.
    pub max_connections: usize,
    /// A connection that sends no request for this long, or does not take its reply within
    /// it, is closed, s.
    pub idle_timeout_s: f64,
}

impl Default for ControlSocketSpec {
    fn default() -> Self {
        ControlSocketSpec {
            enabled: true,
            path: None,
            group: None,
            max_connections: 16,
            idle_timeout_s: 30.0,
        }
    }
}

impl ControlSocketSpec {
    /// Check the fields.
    pub fn validate(&self, v: &mut Validator) {
        v.int_range("control_socket.max_connections", self.max_connections as u64, 1, 1024);
        v.range("control_socket.idle_timeout_s", self.idle_timeout_s, 0.1, 86_400.0);
        if let Some(p) = &self.path {
            // sockaddr_un's sun_path: 108 bytes with its NUL.
            let n = p.as_os_str().len();
            if n == 0 || n > 107 {
                v.fail(
                    "control_socket.path",
                    p.display(),
                    "a path of 1 to 107 bytes (the limit of a Unix socket's address)",
                );
            }
        }
        if let Some(g) = &self.group
            && (g.is_empty() || g.contains(['\0', ':', '\n']))
        {
            v.fail("control_socket.group", g, "a group name");
        }
    }

    /// Where the socket goes: `path`, else under `runtime_dir` (`$RUNTIME_DIRECTORY`), else,
    /// for a controller run by hand on UDP port `port`, [`hand_run_socket`] in `hand_dir`;
    /// None: not served.
    pub fn resolve(
        &self,
        runtime_dir: Option<&Path>,
        hand_dir: &Path,
        port: u16,
    ) -> Option<PathBuf> {
        if !self.enabled {
            return None;
        }
        let path = self.path.clone().or_else(|| runtime_dir.map(|d| d.join(SOCKET_NAME)));
        Some(path.unwrap_or_else(|| hand_run_socket(hand_dir, port)))
    }
}

/// The limits a request is validated against (config `operator` and `control`).
pub fn operator_limits(setup: &ControllerSetup) -> OperatorLimits {
    setup.operator_limits()
}

/// The operator view a snapshot carries.
pub fn operator_view(s: &Snapshot) -> Option<OperatorView> {
    Some(s.operator)
}

// ---------------------------------------------------------------------------------------
// The wire format.

/// A request line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "kebab-case", deny_unknown_fields)]
pub enum WireRequest {
    /// The state of the loop.
    Status,
    /// A new set point, K, optionally ramped, K/min.
    Setpoint {
        /// T^d, K.
        temperature_k: f64,
        /// Ramp rate, K/min (absent: a step).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        ramp_k_per_min: Option<f64>,
    },
    /// The operator's U.
    Manual {
        /// U, cal/(cm² s K).
        u_cal_cm2_s_k: f64,
    },
    /// Back to the law.
    Auto,
    /// Restart the estimator from P(0) around the current estimate.
    ResetFilter,
    /// Acknowledge the alarms.
    Ack,
}

impl WireRequest {
    /// The command's name as on the wire and in the journal (`OPERATOR_COMMAND=`).
    pub fn name(&self) -> &'static str {
        match self {
            WireRequest::Status => "status",
            WireRequest::Setpoint { .. } => "setpoint",
            WireRequest::Manual { .. } => "manual",
            WireRequest::Auto => "auto",
            WireRequest::ResetFilter => "reset-filter",
            WireRequest::Ack => "ack",
        }
    }

    /// The core's request (None: `status`, which changes nothing).
    pub fn to_request(self) -> Option<Request> {
        Some(match self {
            WireRequest::Status => return None,
            WireRequest::Setpoint { temperature_k, ramp_k_per_min } => {
                Request::Setpoint { temperature_k, ramp_k_per_min }
            }
            WireRequest::Manual { u_cal_cm2_s_k } => Request::Manual { u_cal_cm2_s_k },
            WireRequest::Auto => Request::Auto,
            WireRequest::ResetFilter => Request::ResetFilter,
            WireRequest::Ack => Request::Ack,
        })
    }
}

impl From<Request> for WireRequest {
    fn from(r: Request) -> Self {
        match r {
            Request::Setpoint { temperature_k, ramp_k_per_min } => {
                WireRequest::Setpoint { temperature_k, ramp_k_per_min }
            }
            Request::Manual { u_cal_cm2_s_k } => WireRequest::Manual { u_cal_cm2_s_k },
            Request::Auto => WireRequest::Auto,
            Request::ResetFilter => WireRequest::ResetFilter,
            Request::Ack => WireRequest::Ack,
        }
    }
}

/// Why a request failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// Not one JSON request.
    Malformed,
    /// Longer than [`MAX_REQUEST_BYTES`]; the connection is closed.
    Oversize,
    /// Valid, but refused by the model or the limits (the reason says which).
    Refused,
    /// The peer may not use the socket.
    Access,
    /// Too many connections at once.
    Busy,
    /// Queued, but the loop did not show it applied within [`APPLY_WAIT`].
    NotConfirmed,
    /// Applied, but the state file could not be written: a restart would not restore it.
    NotSaved,
}

/// A reply line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reply {
    /// The request succeeded.
    pub ok: bool,
    /// The command replied to (None: the request was not understood).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
    /// Why not, when not ok.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorKind>,
    /// In words: the change made, or the reason it was not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// The command's number (`last_applied_id` in the loop's view).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<u64>,
    /// The values the command changes, before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub before: Option<String>,
    /// And after it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub after: Option<String>,
    /// For `status`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub status: Option<Box<StatusReport>>,
}

impl Reply {
    fn error(command: Option<&str>, kind: ErrorKind, message: impl Into<String>) -> Reply {
        Reply {
            ok: false,
            command: command.map(str::to_string),
            error: Some(kind),
            message: Some(message.into()),
            id: None,
            before: None,
            after: None,
            status: None,
        }
    }

    fn line(&self) -> String {
        let mut s = serde_json::to_string(self).unwrap_or_else(|_| {
            r#"{"ok":false,"error":"malformed","message":"reply not encodable"}"#.into()
        });
        s.push('\n');
        s
    }
}

/// The set point in a status.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SetpointStatus {
    /// Where it is going, K.
    pub target_k: f64,
    /// Where the law's set point is now, K.
    pub current_k: f64,
    /// The ramp's rate, K/min (0: no ramp in progress).
    pub ramp_k_per_min: f64,
    /// c^d, mol/cm³.
    pub c_d_mol_cm3: f64,
    /// U^d, cal/(cm² s K).
    pub u_d_cal_cm2_s_k: f64,
}

impl From<SetpointView> for SetpointStatus {
    fn from(v: SetpointView) -> Self {
        SetpointStatus {
            target_k: v.target_k,
            current_k: v.current_k,
            ramp_k_per_min: v.ramp_k_per_min,
            c_d_mol_cm3: v.c_d_mol_cm3,
            u_d_cal_cm2_s_k: v.u_d_cal_cm2_s_k,
        }
    }
}

/// The filter's health in a status.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FilterStatus {
    /// The filter has a consistency monitor (`filter.consistency`).
    #[serde(default)]
    pub consistency_monitor: bool,
    /// The monitor's last full window: mean NIS (1 for a consistent filter); None: no
    /// monitor, or no window has filled yet.
    pub nis_window_mean: Option<f64>,
    /// Its mean normalised innovation.
    pub z_window_mean: Option<f64>,
    /// Covariance inflations by the monitor.
    pub inflations: u64,
    /// Refused filter steps (each a restart from the last good estimate).
    pub failures: u64,
    /// Times the failure budget sent the loop fail-safe.
    pub failure_fail_safes: u64,
    /// Restarts after a run of innovation-gate rejections.
    pub gate_restarts: u64,
    /// Restarts an operator asked for.
    pub operator_resets: u64,
}

/// An estimated parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamStatus {
    /// Its name in `filter.estimate`.
    pub name: String,
    /// Its estimate.
    pub value: f64,
}

/// An alarm not in `NORM`, in a status (docs/ALARMS.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlarmStatus {
    /// Its name (`ALARM=` in the journal).
    pub name: String,
    /// Its ISA-18.2 state: `UNACK`, `ACKED`, `RTNUN` or `LATCHED`.
    pub state: String,
    /// Its priority.
    pub priority: String,
}

/// The plant's read-back against the commands in a status (protocol version 2;
/// docs/ALARMS.md, "actuator").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActuatorStatus {
    /// The read-back agrees with the commands (the discrepancy time is 0 and one filter runs).
    pub agrees: bool,
    /// The discrepancy time, plant s (the alarm at `alarms.actuator.tolerance_s`).
    pub discrepancy_s: f64,
    /// The last verdict other than "agrees": a refusal's reason or a disagreement's kind.
    pub last: Option<String>,
    /// The U the estimate integrates: `reported` (the read-back's) or `commanded`.
    pub estimate_integrates: String,
    /// Two filters run, one per hypothesis (`core::bank`).
    pub two_filters: bool,
    /// The other hypothesis's T̂, K (while two run).
    pub other_temperature_hat_k: Option<f64>,
    /// The evidence for the other hypothesis (a log-likelihood ratio; it takes over at
    /// `evidence_needed`).
    pub evidence: f64,
    /// The evidence at which the other takes over.
    pub evidence_needed: f64,
    /// Read-backs refused so far.
    pub refused: u64,
    /// Read-backs that disagreed so far.
    pub discrepant: u64,
    /// Times the other hypothesis took over.
    pub switches: u64,
}

/// The flight recorder in a status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecorderStatus {
    /// Recording.
    pub enabled: bool,
    /// Its directory (relative: to the daemon's working directory).
    pub dir: String,
    /// Events lost to a full queue.
    pub events_lost: u64,
}

/// What survives a restart, in a status (docs/OPERATING.md, "Restarts").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateStatus {
    /// The state file.
    pub path: String,
    /// What this run restored from it at its start, in words (None: nothing: a first start).
    pub restored: Option<String>,
    /// Why the saved state could not be (wholly) restored: the run started with the
    /// `state_unknown` trip.
    pub unknown: Option<String>,
    /// The last write failed (its error): a restart now would not restore the state in force.
    pub save_error: Option<String>,
}

/// What `status` answers: one screen for a person, or `--json` for a script.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    /// Where U comes from: `tripped` (the trip's maximum cooling over everything),
    /// `fail-safe`, `manual` or `auto`.
    pub mode: String,
    /// Why fail-safe (empty otherwise).
    pub fail_safe_reasons: Vec<String>,
    /// The high-high trip holds U at its upper bound (over every mode).
    #[serde(default)]
    pub tripped: bool,
    /// The alarms not in `NORM` (none configured, or all normal: empty).
    #[serde(default)]
    pub alarms: Vec<AlarmStatus>,
    /// The plant's read-back against the commands (None: no version-2 read-back yet).
    #[serde(default)]
    pub actuator: Option<ActuatorStatus>,
    /// While tripped: plant seconds until the model, held at the trip's U from the estimate,
    /// passes the point of no return (0: past it; None: not tripped, or not within an hour):
    /// the operator's time to act (`model::ignition`, docs/ALARMS.md).
    #[serde(default)]
    pub time_to_extinction_s: Option<f64>,
    /// The state file (None: none kept: a restart forgets the trips and the mode).
    #[serde(default)]
    pub state: Option<StateStatus>,
    /// The configured law's input: `filtered`, `unfiltered` or `open-loop`.
    pub control_mode: String,
    /// The newest accepted sample's temperature, K (None: no sample yet).
    pub temperature_measured_k: Option<f64>,
    /// Its plant time, s.
    pub plant_time_s: Option<f64>,
    /// T̂, K (None before the first sample: the filter's prior is no estimate).
    pub temperature_hat_k: Option<f64>,
    /// ĉ, mol/cm³.
    pub c_hat_mol_cm3: Option<f64>,
    /// Estimated parameters (k̂ when `filter.estimate` has k).
    pub params: Vec<ParamStatus>,
    /// U in force, cal/(cm² s K) (None before the first tick record).
    pub u_cal_cm2_s_k: Option<f64>,
    /// β at the last sample.
    pub beta: Option<f64>,
    /// The set point.
    pub setpoint: SetpointStatus,
    /// The operator's U in manual (None in auto).
    pub manual_u_cal_cm2_s_k: Option<f64>,
    /// The filter's health.
    pub filter: FilterStatus,
    /// Ticks so far.
    pub ticks: u64,
    /// Deadline misses since start.
    pub deadline_misses: u64,
    /// Deadline misses in the last 60 s of wall time.
    pub deadline_misses_last_minute: u64,
    /// Samples accepted.
    pub samples_ok: u64,
    /// Datagrams rejected.
    pub samples_rejected: u64,
    /// Since the loop started, s.
    pub uptime_s: f64,
    /// The flight recorder.
    pub recorder: RecorderStatus,
    /// Heap allocations on the real-time thread after its first tick (None: not counted).
    pub allocations_after_first_tick: Option<u64>,
    /// Operator commands the loop has applied.
    pub operator_commands_applied: u64,
    /// The id of the last one (0: none).
    pub last_applied_id: u64,
    /// Age of the snapshot the counters come from, s.
    pub snapshot_age_s: Option<f64>,
    /// The controller's process id.
    pub pid: u32,
}

// ---------------------------------------------------------------------------------------
// The tokio side's newest state.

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

// ---------------------------------------------------------------------------------------
// Access.

/// The connecting process, from SO_PEERCRED (in this process's user namespace).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Peer {
    /// Its effective uid.
    pub uid: u32,
    /// Its effective gid.
    pub gid: u32,
    /// Its pid (0: not known).
    pub pid: u32,
}

/// Who may use the socket besides root.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Access {
    /// The service's own uid.
    pub own_uid: u32,
    /// `control_socket.group` and its gid.
    pub group: Option<(String, u32)>,
    /// This process runs in a user namespace that maps only some ids (systemd's
    /// `PrivateUsers=`): a peer whose uid it does not map shows as `overflow_uid`.
    pub namespaced: bool,
    /// The kernel's overflow uid (`/proc/sys/kernel/overflowuid`, 65534).
    pub overflow_uid: u32,
}

impl Access {
    /// The access of this process for `group`; an error names the field when the group does
    /// not exist.
    pub fn of_this_process(group: Option<&str>) -> Result<Access> {
        let group = match group {
            None => None,
            Some(g) => Some((
                g.to_string(),
                gid_of(g)?.ok_or_else(|| {
                    anyhow!("control_socket.group: no group {g:?} on this system")
                })?,
            )),
        };
        let uid_map = std::fs::read_to_string("/proc/self/uid_map").unwrap_or_default();
        let namespaced = !uid_map
            .lines()
            .any(|l| l.split_whitespace().collect::<Vec<_>>() == ["0", "0", "4294967295"]);
        let overflow_uid = std::fs::read_to_string("/proc/sys/kernel/overflowuid")
            .ok()
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(65534);
        // SAFETY: geteuid has no preconditions.
        let own_uid = unsafe { libc::geteuid() };
        Ok(Access { own_uid, group, namespaced, overflow_uid })
    }
}

/// May `peer` use the socket? The role it has (for the journal), or the reason it may not.
/// `groups_of` gives a uid's supplementary groups (getgrouplist).
pub fn authorize(
    peer: &Peer,
    a: &Access,
    groups_of: impl Fn(u32, u32) -> Vec<u32>,
) -> Result<String, String> {
    if peer.uid == 0 {
        return Ok("root".into());
    }
    if peer.uid == a.own_uid {
        return Ok("the service's user".into());
    }
    if let Some((name, gid)) = &a.group {
        if peer.gid == *gid || groups_of(peer.uid, peer.gid).contains(gid) {
            return Ok(format!("group {name}"));
        }
        // Under PrivateUsers= the sandbox hides every uid but root's and the service's: the
        // socket file's group (checked by the kernel at connect, outside the namespace) is
        // then the only test of the peer there is.
        if a.namespaced && peer.uid == a.overflow_uid {
            return Ok(format!(
                "group {name} (checked by the socket's permissions; uid not visible in the \
                 service's user namespace)"
            ));
        }
    }
    let allowed = match &a.group {
        Some((name, _)) => format!("root, the service's user and the group {name}"),
        None => "root and the service's user (control_socket.group not set)".into(),
    };
    Err(format!(
        "uid {} (pid {}) may not use the control socket: only {allowed} may",
        peer.uid, peer.pid
    ))
}

fn gid_of(name: &str) -> Result<Option<u32>> {
    let c = std::ffi::CString::new(name).map_err(|_| anyhow!("group name {name:?}"))?;
    let mut buf = vec![0 as libc::c_char; 16 * 1024];
    // SAFETY: all-zero is a valid `group` (pointers null), filled in by getgrnam_r.
    let mut grp: libc::group = unsafe { std::mem::zeroed() };
    let mut out: *mut libc::group = std::ptr::null_mut();
    // SAFETY: every pointer is valid for the call; buf's length is passed.
    let rc =
        unsafe { libc::getgrnam_r(c.as_ptr(), &mut grp, buf.as_mut_ptr(), buf.len(), &mut out) };
    if rc != 0 {
        bail!("control_socket.group {name:?}: {}", std::io::Error::from_raw_os_error(rc));
    }
    Ok((!out.is_null()).then_some(grp.gr_gid))
}

/// The supplementary groups of `uid` (primary `gid`) in the group database; empty when the
/// uid has no name.
pub fn groups_of(uid: u32, gid: u32) -> Vec<u32> {
    let mut buf = vec![0 as libc::c_char; 16 * 1024];
    // SAFETY: all-zero is a valid `passwd`, filled in by getpwuid_r.
    let mut pw: libc::passwd = unsafe { std::mem::zeroed() };
    let mut out: *mut libc::passwd = std::ptr::null_mut();
    // SAFETY: every pointer is valid for the call; buf's length is passed.
    let rc = unsafe { libc::getpwuid_r(uid, &mut pw, buf.as_mut_ptr(), buf.len(), &mut out) };
    if rc != 0 || out.is_null() {
        return Vec::new();
    }
    let mut n: libc::c_int = 64;
    loop {
        let mut groups = vec![0 as libc::gid_t; n as usize];
        let want = n;
        // SAFETY: pw_name is the NUL-terminated name getpwuid_r wrote into buf; groups has
        // room for n entries.
        let rc = unsafe { libc::getgrouplist(pw.pw_name, gid, groups.as_mut_ptr(), &mut n) };
        if rc >= 0 {
            groups.truncate(n as usize);
            return groups;
        }
        if n <= want || n > 65536 {
            return Vec::new();
        }
    }
}

// ---------------------------------------------------------------------------------------
// The server.

/// A bound control socket, not yet served.
#[derive(Debug)]
pub struct Bound {
    listener: std::os::unix::net::UnixListener,
    /// Its path.
    pub path: PathBuf,
    /// Who may use it.
    pub access: Access,
    /// Its file mode.
    pub mode: u32,
}

/// Bind the socket at `path` for `spec`: a stale socket file (nothing listening) is
/// replaced, a live one is an error; mode 0660 with the group, else 0600.
pub fn bind(spec: &ControlSocketSpec, path: &Path) -> Result<Bound> {
    let access = Access::of_this_process(spec.group.as_deref())?;
    let shown = path.display();
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        if !meta.file_type().is_socket() {
            bail!("control_socket.path {shown}: exists and is not a socket");
        }
        match std::os::unix::net::UnixStream::connect(path) {
            Ok(_) => bail!("control_socket.path {shown}: another process serves it already"),
            Err(_) => std::fs::remove_file(path)
                .with_context(|| format!("control_socket.path {shown}: cannot remove"))?,
        }
    }
    let listener = std::os::unix::net::UnixListener::bind(path)
        .with_context(|| format!("control_socket.path {shown}: cannot bind"))?;
    listener.set_nonblocking(true)?;
    let mode = if access.group.is_some() { 0o660 } else { 0o600 };
    if let Some((name, gid)) = &access.group {
        // The file takes the daemon's group: under the shipped units (`Group=` in a drop-in)
        // that is the one, and chown(2) is refused there anyway (SystemCallFilter=~@privileged).
        use std::os::unix::fs::MetadataExt;
        let has = std::fs::metadata(path).map(|m| m.gid()).ok();
        if has != Some(*gid) {
            std::os::unix::fs::chown(path, None, Some(*gid)).with_context(|| {
                format!(
                    "control_socket.group {name}: cannot give {shown} to the group: the daemon \
                     must run with it as its group (Group={name} in its unit; \
                     docs/OPERATING.md)"
                )
            })?;
        }
    }
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("control_socket.path {shown}: cannot set its mode"))?;
    Ok(Bound { listener, path: path.to_path_buf(), access, mode })
}

/// What every connection shares.
#[derive(Debug)]
pub struct Shared {
    model: Cstr,
    limits: Mutex<OperatorLimits>,
    /// The loop's queue of operator commands, and the last id given (ids follow the queue's
    /// order, so both sit under one lock).
    commands: Mutex<(rtrb::Producer<OperatorCommand>, u64)>,
    board: tokio::sync::watch::Receiver<Board>,
    access: Access,
    idle: Duration,
    info: Info,
    refused: AtomicU64,
    /// At most one `reset-filter` a minute (`core::operator::ResetGate`).
    resets: Mutex<operator::ResetGate>,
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
        let StatusSource { model, info } = StatusSource::new(setup, restart);
        Shared {
            model,
            limits: Mutex::new(operator_limits(setup)),
            commands: Mutex::new((commands, 0)),
            board,
            access,
            idle: Duration::from_secs_f64(cfg.control_socket.idle_timeout_s),
            info,
            refused: AtomicU64::new(0),
            resets: Mutex::new(operator::ResetGate::default()),
        }
    }

    /// The limits after a reload (SIGHUP may change the bounds of U), and the point of no
    /// return of its lower bound.
    pub fn set_limits(&self, setup: &ControllerSetup) {
        *self.limits.lock().unwrap_or_else(|e| e.into_inner()) = operator_limits(setup);
        *self.info.separatrix.lock().unwrap_or_else(|e| e.into_inner()) =
            setup.core_settings(None).separatrix;
    }

    fn status(&self, b: &Board) -> StatusReport {
        status_report(b, &self.model, &self.info)
    }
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

    /// The configured set point, K (until the loop reports one).
    pub(crate) fn setpoint_k(&self) -> f64 {
        self.info.setpoint.current_k
    }
}

/// Refused peers are said at warning at most once per this long, the line counting those
/// refused since the last.
pub const REFUSAL_LOG_EVERY: Duration = Duration::from_secs(10);

/// Refused peers whose request is taken (briefly) before the reason goes back, at once; the
/// rest get the reason without it.
const REFUSAL_TASKS: usize = 4;

/// Serve `bound` until the task is dropped: each connection on a task of its own, at most
/// `max_connections` at once. A peer that may not use the socket is refused before it takes
/// one of them (issue 34: a flood of refused peers, each held about 1 s, left root 0 of 101
/// requests), and said at warning at most once per [`REFUSAL_LOG_EVERY`].
pub async fn serve(bound: Bound, shared: Arc<Shared>, max_connections: usize) {
    let listener = match tokio::net::UnixListener::from_std(bound.listener) {
        Ok(l) => l,
        Err(e) => {
            tracing::error!(error = %e, "control socket: cannot serve");
            return;
        }
    };
    let slots = Arc::new(tokio::sync::Semaphore::new(max_connections));
    let refusing = Arc::new(tokio::sync::Semaphore::new(REFUSAL_TASKS));
    let mut said = RefusalLog::default();
    loop {
        let stream = match listener.accept().await {
            Ok((s, _)) => s,
            Err(e) => {
                // EMFILE and the like: wait instead of spinning on the error.
                tracing::warn!(error = %e, "control socket: accept failed");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let peer = match stream.peer_cred() {
            Ok(c) => Peer { uid: c.uid(), gid: c.gid(), pid: c.pid().map_or(0, |p| p as u32) },
            Err(e) => {
                tracing::warn!(error = %e, "control socket: no peer credentials; connection closed");
                continue;
            }
        };
        let role = match authorize(&peer, &shared.access, groups_of) {
            Ok(role) => role,
            Err(reason) => {
                shared.refused.fetch_add(1, Ordering::Relaxed);
                said.refused(&peer, &reason, crate::runtime::os::monotonic_now_ns());
                let reply = Reply::error(None, ErrorKind::Access, reason).line();
                match refusing.clone().try_acquire_owned() {
                    Ok(permit) => {
                        let idle = shared.idle;
                        tokio::spawn(async move {
                            refuse(stream, reply, idle).await;
                            drop(permit);
                        });
                    }
                    // A flood: the reason without taking the request first (never a wait).
                    Err(_) => drop(stream.try_write(reply.as_bytes())),
                }
                continue;
            }
        };
        match slots.clone().try_acquire_owned() {
            Ok(permit) => {
                let shared = shared.clone();
                tokio::spawn(async move {
                    connection(stream, peer, role, &shared).await;
                    drop(permit);
                });
            }
            Err(_) => {
                let r = Reply::error(
                    None,
                    ErrorKind::Busy,
                    format!(
                        "too many connections ({max_connections}, \
                         control_socket.max_connections); try again"
                    ),
                );
                // Said without waiting (a fresh socket's buffer has room for a line): a
                // client that does not read it loses it, and nothing is held for it.
                let _ = stream.try_write(r.line().as_bytes());
            }
        }
    }
}

/// The rate limit of the refused peers' warning: the first at once, then at most one line per
/// [`REFUSAL_LOG_EVERY`], counting the refusals since the line before.
#[derive(Debug, Default)]
struct RefusalLog {
    /// Monotonic time of the last line, ns.
    last_ns: Option<u64>,
    /// Refused since it, not said.
    unsaid: u64,
}

impl RefusalLog {
    fn refused(&mut self, peer: &Peer, reason: &str, now_ns: u64) {
        let every = REFUSAL_LOG_EVERY.as_nanos() as u64;
        if self.last_ns.is_some_and(|t| now_ns.saturating_sub(t) < every) {
            self.unsaid += 1;
            return;
        }
        let more = std::mem::take(&mut self.unsaid);
        self.last_ns = Some(now_ns);
        let since = if more > 0 {
            format!(" ({more} more refused since the last line, not each said)")
        } else {
            String::new()
        };
        tracing::warn!(
            operator_refused = "access",
            peer_uid = peer.uid,
            peer_gid = peer.gid,
            peer_pid = peer.pid,
            refused_unsaid = more,
            "control socket: {reason}{since}"
        );
    }
}

/// Take a refused peer's request (briefly, without a slot) before the reason goes back, so
/// that a client still writing it reads the reason instead of a broken pipe.
async fn refuse(stream: tokio::net::UnixStream, reply: String, idle: Duration) {
    let (r, mut w) = stream.into_split();
    let mut reader = tokio::io::BufReader::with_capacity(MAX_REQUEST_BYTES + 1, r);
    let _ = tokio::time::timeout(
        Duration::from_millis(200),
        read_line_capped(&mut reader, MAX_REQUEST_BYTES),
    )
    .await;
    let _ = tokio::time::timeout(idle, w.write_all(reply.as_bytes())).await;
}

enum Line {
    Text(Vec<u8>),
    TooLong,
}

/// One line of at most `max` bytes (without its newline); None at the end of the stream.
async fn read_line_capped<R: tokio::io::AsyncBufRead + Unpin>(
    r: &mut R,
    max: usize,
) -> std::io::Result<Option<Line>> {
    let mut acc = Vec::new();
    loop {
        let buf = r.fill_buf().await?;
        if buf.is_empty() {
            return Ok((!acc.is_empty()).then_some(Line::Text(acc)));
        }
        if let Some(i) = buf.iter().position(|&b| b == b'\n') {
            if acc.len() + i > max {
                return Ok(Some(Line::TooLong));
            }
            acc.extend_from_slice(&buf[..i]);
            r.consume(i + 1);
            return Ok(Some(Line::Text(acc)));
        }
        let n = buf.len();
        if acc.len() + n > max {
            return Ok(Some(Line::TooLong));
        }
        acc.extend_from_slice(buf);
        r.consume(n);
    }
}

async fn connection(stream: tokio::net::UnixStream, peer: Peer, role: String, shared: &Shared) {
    let (r, mut w) = stream.into_split();
    let idle = shared.idle;
    let mut reader = tokio::io::BufReader::with_capacity(MAX_REQUEST_BYTES + 1, r);
    loop {
        let line = match tokio::time::timeout(
            idle,
            read_line_capped(&mut reader, MAX_REQUEST_BYTES),
        )
        .await
        {
            Err(_) | Ok(Err(_)) | Ok(Ok(None)) => return,
            Ok(Ok(Some(Line::TooLong))) => {
                tracing::warn!(
                    operator_refused = "oversize",
                    peer_uid = peer.uid,
                    peer_pid = peer.pid,
                    "control socket: a request longer than {MAX_REQUEST_BYTES} bytes; \
                     connection closed"
                );
                let msg = format!(
                    "request longer than {MAX_REQUEST_BYTES} bytes: nothing changed, \
                     connection closed"
                );
                let _ = send(&mut w, Reply::error(None, ErrorKind::Oversize, msg), idle).await;
                return;
            }
            Ok(Ok(Some(Line::Text(t)))) => t,
        };
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        let reply = handle(&line, &peer, &role, shared).await;
        if !send(&mut w, reply, idle).await {
            return;
        }
    }
}

/// Write `reply`; false when it could not be written within `limit` (the connection is then
/// closed: a client that does not read is not waited for).
async fn send(w: &mut tokio::net::unix::OwnedWriteHalf, reply: Reply, limit: Duration) -> bool {
    let line = reply.line();
    matches!(tokio::time::timeout(limit, w.write_all(line.as_bytes())).await, Ok(Ok(())))
}

fn parse(line: &[u8]) -> Result<WireRequest, String> {
    let text = std::str::from_utf8(line).map_err(|_| "not UTF-8".to_string())?;
    let req: WireRequest = serde_json::from_str(text.trim()).map_err(|e| e.to_string())?;
    // serde's `deny_unknown_fields` does not reach the variants without fields of an
    // internally tagged enum: `{"cmd":"auto","x":1}` parsed as `auto`. Any other field is an
    // error (docs/OPERATING.md), for them as for `setpoint`.
    if matches!(
        req,
        WireRequest::Status | WireRequest::Auto | WireRequest::ResetFilter | WireRequest::Ack
    ) && let Ok(serde_json::Value::Object(o)) = serde_json::from_str(text.trim())
        && let Some(k) = o.keys().find(|k| *k != "cmd")
    {
        return Err(format!("unknown field `{k}`: `{}` takes no fields", req.name()));
    }
    Ok(req)
}

async fn handle(line: &[u8], peer: &Peer, role: &str, shared: &Shared) -> Reply {
    let wire = match parse(line) {
        Ok(w) => w,
        Err(e) => {
            // serde's message quotes the request: the peer's text, escaped and cut.
            let quoted = crate::core::config::echo(&e);
            tracing::warn!(
                operator_refused = "malformed",
                peer_uid = peer.uid,
                peer_pid = peer.pid,
                error = %crate::runtime::human::escape(&quoted),
                "control socket: malformed request"
            );
            return Reply::error(
                None,
                ErrorKind::Malformed,
                format!(
                    "malformed request ({e}): nothing changed; one JSON object per line, e.g. \
                     {{\"cmd\":\"setpoint\",\"temperature_k\":450}}"
                ),
            );
        }
    };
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
    let limits = *shared.limits.lock().unwrap_or_else(|e| e.into_inner());
    let before_board = *shared.board.borrow();
    let before = shared.status(&before_board);
    // Numbered and queued under one lock, so ids follow the queue's order.
    let queued = {
        let mut q = shared.commands.lock().unwrap_or_else(|e| e.into_inner());
        let id = q.1 + 1;
        let now_ns = crate::runtime::os::monotonic_now_ns();
        let mut resets = shared.resets.lock().unwrap_or_else(|e| e.into_inner());
        let checked =
            operator::validate(req, &shared.model, &limits, id).and_then(|cmd| match cmd.action {
                operator::Action::ResetFilter => resets.check(now_ns).map(|()| cmd),
                _ => Ok(cmd),
            });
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
                peer_uid = peer.uid,
                peer_gid = peer.gid,
                peer_pid = peer.pid,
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
            if b.snapshot.and_then(|s| operator_view(&s)).is_some_and(|v| v.last_applied_id >= id) {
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
                peer_uid = peer.uid,
                peer_pid = peer.pid,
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
                peer_uid = peer.uid,
                peer_gid = peer.gid,
                peer_pid = peer.pid,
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
                peer_uid = peer.uid,
                peer_gid = peer.gid,
                peer_pid = peer.pid,
                peer_role = role,
                before = before_text.as_str(),
                "operator command {name}: queued, not confirmed by the loop within {} s",
                APPLY_WAIT.as_secs()
            );
            Reply { id: Some(id), ..Reply::error(Some(name), ErrorKind::NotConfirmed, msg) }
        }
    }
}

impl Reply {
    fn clean(mut self) -> Reply {
        if self.ok {
            self.error = None;
            self.message = None;
        }
        self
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

// ---------------------------------------------------------------------------------------
// The client.

/// Why a call did not get a reply.
#[derive(Debug, thiserror::Error)]
pub enum CallError {
    /// The socket cannot be reached; the sentence says what to check.
    #[error("{0}")]
    Connect(String),
    /// The exchange failed.
    #[error("{path}: {what}")]
    Io {
        /// The socket.
        path: String,
        /// What failed.
        what: String,
    },
}

/// Send `req` to the socket at `path` and read its reply, each way within `timeout`.
pub fn call(path: &Path, req: &WireRequest, timeout: Duration) -> Result<Reply, CallError> {
    let mut line = serde_json::to_string(req).map_err(|e| io_err(path, e))?;
    line.push('\n');
    call_raw(path, line.as_bytes(), timeout)
}

/// Send the bytes `line` as they are (a test's malformed request) and read one reply.
pub fn call_raw(path: &Path, line: &[u8], timeout: Duration) -> Result<Reply, CallError> {
    let shown = path.display();
    let s = std::os::unix::net::UnixStream::connect(path).map_err(|e| {
        // What is there instead of a socket, if anything: said before what connect(2) says.
        let kind = std::fs::metadata(path).ok().map(|m| m.file_type());
        if let Some(t) = kind.filter(|t| !t.is_socket()) {
            let what = if t.is_dir() {
                format!("a directory, not a socket (the socket in it: {shown}/{SOCKET_NAME}?)")
            } else if t.is_file() {
                "a regular file, not a socket".to_string()
            } else {
                "not a socket".to_string()
            };
            return CallError::Connect(format!("{shown}: {what}"));
        }
        CallError::Connect(match e.kind() {
            std::io::ErrorKind::NotFound => format!(
                "{shown}: no such socket: is the controller running? A service's is under \
                 /run/cstrctl-controller (--instance NAME for cstrctl-controller@NAME); one run \
                 by hand serves {}/control-PORT.sock (PORT its UDP port), or \
                 control_socket.path (--socket PATH)",
                hand_run_dir().display()
            ),
            std::io::ErrorKind::PermissionDenied => format!(
                "{shown}: permission denied: only root, the service's user and the members of \
                 the operator group (control_socket.group) may use the control socket"
            ),
            std::io::ErrorKind::ConnectionRefused => {
                format!("{shown}: a socket nothing listens on (the controller has stopped?)")
            }
            _ => format!("{shown}: cannot connect: {e}"),
        })
    })?;
    s.set_read_timeout(Some(timeout)).map_err(|e| io_err(path, e))?;
    s.set_write_timeout(Some(timeout)).map_err(|e| io_err(path, e))?;
    let mut w = &s;
    // A refused request may be answered and closed before all of it is written: the reply
    // is read all the same.
    let written = w.write_all(line);
    let mut text = String::new();
    let read = BufReader::new(&s).read_line(&mut text);
    if text.is_empty() {
        return Err(match (written, read) {
            (Err(e), _) | (_, Err(e)) => io_err(path, e),
            _ => io_err(path, "the controller closed the connection without a reply"),
        });
    }
    serde_json::from_str(&text).map_err(|e| io_err(path, format!("not a reply ({e}): {text}")))
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> CallError {
    CallError::Io { path: path.display().to_string(), what: e.to_string() }
}

/// The exit code of `cstrctl ctl` when the controller refused or failed the request.
pub const EXIT_REFUSED: u8 = 1;
/// The exit code when the controller could not be reached.
pub const EXIT_UNREACHABLE: u8 = 3;

/// `cstrctl ctl`: send `req` to `path`, print the reply for a person (or as JSON), and give
/// the exit code: 0, [`EXIT_REFUSED`] with the server's reason, [`EXIT_UNREACHABLE`].
/// `watch`: repeat a `status` every that many seconds until interrupted.
pub fn run_client(path: &Path, req: WireRequest, json: bool, watch: Option<f64>) -> u8 {
    loop {
        let code = match call(path, &req, APPLY_WAIT + Duration::from_secs(3)) {
            Err(e) => {
                eprintln!("cstrctl ctl: {e}");
                EXIT_UNREACHABLE
            }
            Ok(r) => {
                if watch.is_some() && !json {
                    // Clear the screen and go home: the next screen over the last.
                    print!("\x1b[2J\x1b[H");
                }
                if json {
                    println!("{}", serde_json::to_string(&r).unwrap_or_default());
                } else if let Some(s) = &r.status {
                    print!("{}", super::operator::status_screen(s));
                } else if r.ok {
                    println!("{}", r.message.as_deref().unwrap_or("ok"));
                }
                if r.ok {
                    0
                } else {
                    if !json {
                        eprintln!(
                            "cstrctl ctl: {}: {}",
                            r.command.as_deref().unwrap_or("request"),
                            r.message.as_deref().unwrap_or("refused")
                        );
                    }
                    EXIT_REFUSED
                }
            }
        };
        match watch {
            Some(secs) if code == 0 => {
                let _ = std::io::stdout().flush();
                std::thread::sleep(Duration::from_secs_f64(secs.clamp(0.1, 3600.0)));
            }
            _ => return code,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn access(group: Option<u32>, namespaced: bool) -> Access {
        Access {
            own_uid: 900,
            group: group.map(|g| ("ops".to_string(), g)),
            namespaced,
            overflow_uid: 65534,
        }
    }

    fn peer(uid: u32, gid: u32) -> Peer {
        Peer { uid, gid, pid: 42 }
    }

    #[test]
    fn root_the_service_user_and_the_group_may_use_the_socket_and_no_one_else() {
        let none = |_, _| Vec::new();
        let a = access(Some(50), false);
        assert_eq!(authorize(&peer(0, 0), &a, none).unwrap(), "root");
        assert_eq!(authorize(&peer(900, 900), &a, none).unwrap(), "the service's user");
        assert_eq!(authorize(&peer(1000, 50), &a, none).unwrap(), "group ops");
        // A supplementary group counts.
        assert_eq!(authorize(&peer(1000, 1000), &a, |_, _| vec![1000, 50]).unwrap(), "group ops");
        let e = authorize(&peer(1001, 1001), &a, none).unwrap_err();
        assert!(e.contains("uid 1001 (pid 42) may not use") && e.contains("group ops"), "{e}");
        // Without a group, only root and the service's user; the overflow uid is nobody then.
        let solo = access(None, true);
        assert!(authorize(&peer(1000, 50), &solo, none).is_err());
        let e = authorize(&peer(65534, 65534), &solo, none).unwrap_err();
        assert!(e.contains("control_socket.group not set"), "{e}");
        // In a user namespace that hides uids, the group's members show as the overflow uid.
        assert!(authorize(&peer(65534, 65534), &a, none).is_err());
        let ns = access(Some(50), true);
        assert!(authorize(&peer(65534, 65534), &ns, none).unwrap().contains("permissions"));
    }

    #[test]
    fn requests_parse_from_one_json_object_and_anything_else_is_malformed() {
        assert_eq!(parse(br#"{"cmd":"status"}"#), Ok(WireRequest::Status));
        assert_eq!(
            parse(br#" {"cmd":"setpoint","temperature_k":450,"ramp_k_per_min":5} "#),
            Ok(WireRequest::Setpoint { temperature_k: 450.0, ramp_k_per_min: Some(5.0) })
        );
        assert_eq!(
            parse(br#"{"cmd":"manual","u_cal_cm2_s_k":0.001}"#),
            Ok(WireRequest::Manual { u_cal_cm2_s_k: 1e-3 })
        );
        assert_eq!(parse(br#"{"cmd":"reset-filter"}"#), Ok(WireRequest::ResetFilter));
        assert_eq!(
            parse(br#"{"cmd":"auto","extra":1}"#),
            Err("unknown field `extra`: `auto` takes no fields".into())
        );
        for bad in [
            &b"status"[..],
            br#"{"cmd":"setpoint"}"#,
            br#"{"cmd":"setpoint","temperature_k":"hot"}"#,
            br#"{"cmd":"setpoint","temperature_k":450,"extra":1}"#,
            // Issue 34, point 2: the commands without fields took any.
            br#"{"cmd":"auto","extra":1}"#,
            br#"{"cmd":"ack","temperature_k":450}"#,
            br#"{"cmd":"reset-filter","force":true}"#,
            br#"{"cmd":"status","x":null}"#,
            br#"{"cmd":"explode"}"#,
            b"\xff\xfe",
        ] {
            assert!(parse(bad).is_err(), "{}", String::from_utf8_lossy(bad));
        }
        // Every request goes back to the wire as it came.
        for w in [
            WireRequest::Setpoint { temperature_k: 450.0, ramp_k_per_min: None },
            WireRequest::Manual { u_cal_cm2_s_k: 2e-4 },
            WireRequest::Auto,
            WireRequest::Ack,
        ] {
            let text = serde_json::to_string(&w).unwrap();
            assert_eq!(parse(text.as_bytes()), Ok(w), "{text}");
            assert_eq!(WireRequest::from(w.to_request().unwrap()), w);
        }
    }

    #[test]
    fn a_line_is_capped_and_an_oversize_one_is_told_apart() {
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        rt.block_on(async {
            let mut ok = tokio::io::BufReader::new(&b"abc\n{\"x\":1}\nlast"[..]);
            let mut lines = Vec::new();
            while let Some(l) = read_line_capped(&mut ok, 8).await.unwrap() {
                match l {
                    Line::Text(t) => lines.push(String::from_utf8(t).unwrap()),
                    Line::TooLong => panic!("too long"),
                }
            }
            assert_eq!(lines, ["abc", "{\"x\":1}", "last"]);
            let long = [b'a'; 100];
            let mut r = tokio::io::BufReader::with_capacity(16, &long[..]);
            assert!(matches!(read_line_capped(&mut r, 64).await.unwrap(), Some(Line::TooLong)));
            let mut exact = [b'b'; 65];
            exact[64] = b'\n';
            let mut r = tokio::io::BufReader::with_capacity(16, &exact[..]);
            assert!(matches!(read_line_capped(&mut r, 64).await.unwrap(), Some(Line::Text(t)) if t.len() == 64));
        });
    }

    #[test]
    fn the_socket_goes_where_the_config_or_systemd_says_or_beside_a_hand_run_controller() {
        let s = ControlSocketSpec::default();
        let run = Path::new("/run/cstrctl-controller");
        let hand = Path::new("/run/user/1000/cstrctl");
        assert_eq!(s.resolve(Some(run), hand, 9100), Some(run.join("control.sock")));
        // Issue 34, point 2: by hand there was none, and `cstrctl ctl status` found nothing.
        assert_eq!(s.resolve(None, hand, 9100), Some(hand.join("control-9100.sock")));
        assert_eq!(
            s.resolve(None, Path::new("out"), 9102).unwrap(),
            Path::new("out/control-9102.sock")
        );
        let p = ControlSocketSpec { path: Some("/tmp/c.sock".into()), ..s.clone() };
        assert_eq!(p.resolve(Some(run), hand, 9100), Some(PathBuf::from("/tmp/c.sock")));
        assert_eq!(p.resolve(None, hand, 9100), Some(PathBuf::from("/tmp/c.sock")));
        let off = ControlSocketSpec { enabled: false, ..p };
        assert_eq!(off.resolve(Some(run), hand, 9100), None);
        assert_eq!(off.resolve(None, hand, 9100), None);
        assert_eq!(
            unit_runtime_dir(Some("reactor2")),
            Path::new("/run/cstrctl-controller@reactor2")
        );
    }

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
