//! The server: bind the socket, accept, check each peer, and read a connection's lines.

use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use futures_util::StreamExt;
use tokio::io::AsyncWriteExt;
use tokio_util::codec::{AnyDelimiterCodec, AnyDelimiterCodecError, FramedRead};

use super::access::{Access, Peer, authorize, groups_of};
use super::commands::{Shared, Who};
use super::spec::ControlSocketSpec;
use super::wire::{ErrorKind, MAX_REQUEST_BYTES, Reply, parse};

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
    let mut lines = request_lines(r, MAX_REQUEST_BYTES);
    let _ = tokio::time::timeout(Duration::from_millis(200), lines.next()).await;
    let _ = tokio::time::timeout(idle, w.write_all(reply.as_bytes())).await;
}

/// A connection's request lines, each at most `max` bytes without its newline; the last one
/// may lack its newline. Split as bytes, not text (`LinesCodec` would end the stream at a
/// line that is not UTF-8): such a line is a malformed request, answered like any other.
fn request_lines<R: tokio::io::AsyncRead>(r: R, max: usize) -> FramedRead<R, AnyDelimiterCodec> {
    FramedRead::new(r, AnyDelimiterCodec::new_with_max_length(b"\n".to_vec(), b"\n".to_vec(), max))
}

async fn connection(stream: tokio::net::UnixStream, peer: Peer, role: String, shared: &Shared) {
    let (r, mut w) = stream.into_split();
    let idle = shared.idle;
    let mut lines = request_lines(r, MAX_REQUEST_BYTES);
    loop {
        let line = match tokio::time::timeout(idle, lines.next()).await {
            Err(_) | Ok(None) | Ok(Some(Err(AnyDelimiterCodecError::Io(_)))) => return,
            Ok(Some(Err(AnyDelimiterCodecError::MaxChunkLengthExceeded))) => {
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
            Ok(Some(Ok(t))) => t,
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

/// Answer one request line of `peer` (its `role`): a line that is not a request is answered
/// here; a request goes to [`Shared::submit`].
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
    shared.submit(wire, &Who::Socket { peer, role }).await
}

/// Write `reply`; false when it could not be written within `limit` (the connection is then
/// closed: a client that does not read is not waited for).
async fn send(w: &mut tokio::net::unix::OwnedWriteHalf, reply: Reply, limit: Duration) -> bool {
    let line = reply.line();
    matches!(tokio::time::timeout(limit, w.write_all(line.as_bytes())).await, Ok(Ok(())))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every line up to `max` bytes, the last without its newline; bytes that are not UTF-8
    /// pass as they are (the request's parse says they are malformed); one byte more is an
    /// error, also before its newline arrives.
    #[test]
    fn a_line_is_capped_and_an_oversize_one_is_told_apart() {
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        rt.block_on(async {
            let mut ok = request_lines(&b"abc\n\xff\n{\"x\":1}\nlast"[..], 8);
            let mut lines = Vec::new();
            while let Some(l) = ok.next().await {
                lines.push(l.expect("not too long").to_vec());
            }
            assert_eq!(lines, [&b"abc"[..], b"\xff", b"{\"x\":1}", b"last"]);
            let too_long = |r: Option<Result<bytes::Bytes, AnyDelimiterCodecError>>| {
                matches!(r, Some(Err(AnyDelimiterCodecError::MaxChunkLengthExceeded)))
            };
            let long = [b'a'; 100];
            assert!(too_long(request_lines(&long[..], 64).next().await));
            let mut exact = [b'b'; 66];
            exact[64] = b'\n';
            let mut r = request_lines(&exact[..], 64);
            assert!(matches!(r.next().await, Some(Ok(t)) if t.len() == 64));
            let mut over = [b'c'; 66];
            over[65] = b'\n';
            assert!(too_long(request_lines(&over[..], 64).next().await));
        });
    }
}
