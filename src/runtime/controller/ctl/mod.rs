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
//!
//! - [`spec`]: config `control_socket`, and where the socket goes.
//! - [`access`]: who may use it (the peer's credentials against the service's user and group).
//! - [`wire`]: the request and reply lines, and what `status` answers.
//! - [`server`]: binding the socket, accepting, and reading the lines of a connection.
//! - [`commands`]: a request's way to the loop and its confirmation.
//! - [`client`]: `cstrctl ctl`'s end.
//! - [`screen`]: `cstrctl ctl status` for a person.

pub mod access;
pub mod client;
pub mod commands;
pub mod screen;
pub mod server;
pub mod spec;
pub mod wire;

pub use self::access::{Access, Peer, authorize, groups_of};
pub use self::client::{
    CallError, EXIT_REFUSED, EXIT_UNREACHABLE, call, call_raw, default_socket, run_client,
};
pub use self::commands::{APPLY_WAIT, Shared, Who, operator_limits};
pub use self::server::{Bound, REFUSAL_LOG_EVERY, bind, serve};
pub use self::spec::{
    ControlSocketSpec, SOCKET_NAME, hand_run_dir, hand_run_socket, unit_runtime_dir,
};
pub use self::wire::{
    ActuatorStatus, AlarmStatus, ErrorKind, FilterStatus, MAX_REQUEST_BYTES, ParamStatus,
    RecorderStatus, Reply, SetpointStatus, StateStatus, StatusReport, WireRequest,
};
pub use super::published::{Board, Feed, RestartInfo, operator_view};
