//! The client: `cstrctl ctl`'s end of the socket, and the socket it looks for.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::FileTypeExt;
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::commands::APPLY_WAIT;
use super::spec::{SOCKET_NAME, hand_run_dir, unit_runtime_dir};
use super::wire::{Reply, WireRequest};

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
                    print!("{}", super::screen::status_screen(s));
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
