//! Running as a service: logging to the journal or stderr, systemd notifications (READY,
//! STATUS, STOPPING, WATCHDOG) and the watchdog gated on the real-time loop's heartbeat.
//! Nothing here runs on the real-time thread: each journald event and each notification is
//! a socket write.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use anyhow::{Result, anyhow};
use sd_notify::NotifyState;
use serde::{Deserialize, Serialize};
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Registry, reload};

/// Where logs go (config `log.target`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LogTarget {
    /// The journal when started by systemd (`JOURNAL_STREAM` names our stderr), else stderr.
    #[default]
    Auto,
    /// Human-readable lines on stderr.
    Stderr,
    /// The systemd journal, natively, with structured fields.
    Journald,
}

/// Logging settings (config `log`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogSpec {
    /// A tracing filter: `info`, `debug`, `cstrctl=debug,info`, … (changeable by SIGHUP).
    pub level: String,
    /// Where logs go (fixed at start).
    pub target: LogTarget,
}

impl Default for LogSpec {
    fn default() -> Self {
        LogSpec { level: "info".into(), target: LogTarget::Auto }
    }
}

impl LogSpec {
    /// Check the level parses.
    pub fn validate(&self, v: &mut crate::core::config::Validator) {
        // The form first, before the filter parser sees text of any length.
        let form_ok = !self.level.is_empty()
            && self.level.len() <= MAX_LEVEL_LEN
            && self.level.bytes().all(|b| b.is_ascii_alphanumeric() || b"_:=,.-[]{}".contains(&b));
        if !form_ok {
            v.fail(
                "log.level",
                format!("{:?}", self.level),
                format!(
                    "a tracing filter such as \"info\" or \"cstrctl=debug,warn\": 1 to \
                     {MAX_LEVEL_LEN} characters, letters, digits and _:=,.-[]{{}}"
                ),
            );
        } else if EnvFilter::try_new(&self.level).is_err() {
            v.fail(
                "log.level",
                format!("{:?}", self.level),
                "a tracing filter such as \"info\" or \"cstrctl=debug,warn\"",
            );
        }
    }
}

/// The longest `log.level`: a filter with a directive per module of this crate fits.
pub const MAX_LEVEL_LEN: usize = 256;

/// Changes the log filter at run time (SIGHUP).
#[derive(Debug, Clone)]
pub struct LogHandle(Option<reload::Handle<EnvFilter, Registry>>);

impl LogHandle {
    /// Replace the filter.
    pub fn set_level(&self, level: &str) -> Result<()> {
        let f = EnvFilter::try_new(level).map_err(|e| anyhow!("log level {level:?}: {e}"))?;
        match &self.0 {
            Some(h) => h.reload(f).map_err(|e| anyhow!("reloading the log filter: {e}")),
            None => Ok(()),
        }
    }
}

/// Is stderr the journal stream systemd gave us? (`JOURNAL_STREAM` = "device:inode" of it.)
fn stderr_is_journal() -> bool {
    let Ok(v) = std::env::var("JOURNAL_STREAM") else { return false };
    let Some((dev, ino)) = v.split_once(':') else { return false };
    let mut st = std::mem::MaybeUninit::<libc::stat>::uninit();
    // SAFETY: fstat on fd 2 into a valid stat buffer.
    if unsafe { libc::fstat(2, st.as_mut_ptr()) } != 0 {
        return false;
    }
    // SAFETY: fstat succeeded.
    let st = unsafe { st.assume_init() };
    dev.parse::<u64>().ok() == Some(st.st_dev) && ino.parse::<u64>().ok() == Some(st.st_ino)
}

/// The target of the structured stats events, left out of the stderr view.
pub const STATS_TARGET: &str = "cstrctl::stats";

static TO_JOURNAL: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// True once logs go to the journal (then errors must be logged, not only printed).
pub fn logging_to_journal() -> bool {
    TO_JOURNAL.load(Ordering::Relaxed)
}

/// Install the global subscriber. `RUST_LOG`, when set, overrides `spec.level`.
pub fn init_logging(spec: &LogSpec) -> Result<LogHandle> {
    let level = std::env::var("RUST_LOG").unwrap_or_else(|_| spec.level.clone());
    let filter = EnvFilter::try_new(&level).map_err(|e| anyhow!("log level {level:?}: {e}"))?;
    let (filter, handle) = reload::Layer::new(filter);
    let journald = match spec.target {
        LogTarget::Stderr => None,
        LogTarget::Journald => {
            Some(journald_layer().map_err(|e| anyhow!("cannot log to the journal: {e}"))?)
        }
        LogTarget::Auto if stderr_is_journal() => journald_layer().ok(),
        LogTarget::Auto => None,
    };
    TO_JOURNAL.store(journald.is_some(), Ordering::Relaxed);
    let fmt = journald.is_none().then(|| {
        use tracing_subscriber::Layer as _;
        let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
        tracing_subscriber::fmt::layer()
            .with_writer(move || OneLine { to: std::io::stderr(), ansi })
            .with_ansi(ansi)
            // The structured stats events (every counter, exact) are for the journal's
            // fields; a person on stderr reads their rounded line (`cstrctl::human`).
            .with_filter(tracing_subscriber::filter::filter_fn(|m| m.target() != STATS_TARGET))
    });
    tracing_subscriber::registry()
        .with(filter)
        .with(journald)
        .with(fmt)
        .try_init()
        .map_err(|e| anyhow!("cannot install the logger: {e}"))?;
    Ok(LogHandle(Some(handle)))
}

/// stderr as the log's lines reach it: each event one line, whatever text it carries. The
/// peer-supplied text the daemons log is escaped where it is logged (`human::escape`); this is
/// the second line of defence, for any text that was not: a newline or carriage return inside
/// an event is written `\n` / `\r`, any other control character (ESC too, unless the log
/// colours a terminal itself) as `\u{…}`, so that no event can start a line of its own and
/// forge an entry (issue 34). The fmt layer writes an event with one `write`.
#[derive(Debug)]
pub struct OneLine<W> {
    /// Where the lines go.
    pub to: W,
    /// The log colours a terminal (its own ESC sequences pass).
    pub ansi: bool,
}

impl<W: std::io::Write> std::io::Write for OneLine<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let (body, end) = match buf.strip_suffix(b"\n") {
            Some(b) => (b, &b"\n"[..]),
            None => (buf, &b""[..]),
        };
        let text = String::from_utf8_lossy(body);
        let bad = |c: char| c.is_control() && c != '\t' && !(self.ansi && c == '\u{1b}');
        if !text.chars().any(bad) {
            self.to.write_all(buf)?;
            return Ok(buf.len());
        }
        let mut out = String::with_capacity(body.len() + 16);
        for c in text.chars() {
            match c {
                '\n' => out.push_str("\\n"),
                '\r' => out.push_str("\\r"),
                c if bad(c) => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
                c => out.push(c),
            }
        }
        out.push_str(std::str::from_utf8(end).unwrap_or(""));
        self.to.write_all(out.as_bytes())?;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.to.flush()
    }
}

/// The environment variable that names the journal's `SYSLOG_IDENTIFIER` of every entry. The
/// units set it to their `SyslogIdentifier=` (systemd applies that only to stdout/stderr lines,
/// not to native journal entries, and passes it to no process), so that `journalctl -t
/// cstrctl-controller@NAME` finds the daemon's entries. Unset or empty: the program's name.
pub const SYSLOG_IDENTIFIER_ENV: &str = "CSTRCTL_SYSLOG_IDENTIFIER";

/// The identifier from `$CSTRCTL_SYSLOG_IDENTIFIER`, if it names one.
fn syslog_identifier(value: Option<std::ffi::OsString>) -> Option<String> {
    let v = value?.into_string().ok()?;
    let v = v.trim();
    (!v.is_empty()).then(|| v.to_owned())
}

fn journald_layer() -> std::io::Result<tracing_journald::Layer> {
    use tracing_journald::{Priority, PriorityMappings};
    let mut layer = tracing_journald::layer()?;
    if let Some(id) = syslog_identifier(std::env::var_os(SYSLOG_IDENTIFIER_ENV)) {
        layer = layer.with_syslog_identifier(id);
    }
    Ok(layer
        // Fields as `DEADLINE_MISSES=…`, filterable with `journalctl DEADLINE_MISSES=0`.
        .with_field_prefix(None)
        .with_priority_mappings(PriorityMappings {
            error: Priority::Error,
            warn: Priority::Warning,
            info: Priority::Informational,
            debug: Priority::Debug,
            trace: Priority::Debug,
        }))
}

/// Send notifications to systemd (a no-op without `NOTIFY_SOCKET`); failures are logged.
/// Never blocks: `sd_notify::notify` sends on a blocking socket, and a manager that does not
/// read (its queue full) would hold the daemon's main task, shutdown included. A notification
/// that does not fit is dropped and said once.
pub fn notify(states: &[NotifyState]) {
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else { return };
    let mut msg = String::new();
    for s in states {
        use std::fmt::Write as _;
        let _ = writeln!(msg, "{s}");
    }
    match send_notification(&path, msg.as_bytes()) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
            static SAID: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
            if !SAID.swap(true, Ordering::Relaxed) {
                tracing::warn!(
                    "sd_notify: the service manager's queue is full; notifications are dropped \
                     until it reads again"
                );
            }
        }
        Err(e) => tracing::warn!(error = %e, "sd_notify failed"),
    }
}

/// One datagram to the notification socket `path` (a file, or `@name` in the abstract
/// namespace), without waiting for room.
fn send_notification(path: &std::ffi::OsStr, msg: &[u8]) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::net::UnixDatagram;
    let sock = UnixDatagram::unbound()?;
    sock.set_nonblocking(true)?;
    let n = match path.as_bytes().strip_prefix(b"@") {
        Some(name) => {
            use std::os::linux::net::SocketAddrExt;
            let addr = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
            sock.send_to_addr(msg, &addr)?
        }
        None => sock.send_to(msg, path)?,
    };
    if n == msg.len() {
        Ok(())
    } else {
        Err(std::io::Error::new(std::io::ErrorKind::WriteZero, "incomplete notification"))
    }
}

/// The watchdog interval systemd asked for (`WATCHDOG_USEC`, honouring `WATCHDOG_PID` when
/// set, as sd_watchdog_enabled(3) does).
pub fn watchdog_interval() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
    if let Ok(pid) = std::env::var("WATCHDOG_PID") {
        if pid.parse::<u32>().ok() != Some(std::process::id()) {
            return None;
        }
    }
    (usec > 0).then(|| Duration::from_micros(usec))
}

/// When [`Watchdog::poll`] runs: every `interval / 2`, the first one half an interval after
/// start. Not at once, as `tokio::time::interval` would: the loop's heartbeat has had no time
/// to move then, and the poll would take the running loop for a stalled one (a false `err`).
pub fn watchdog_polls(interval: Duration) -> tokio::time::Interval {
    let every = interval / 2;
    let mut polls = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    polls.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    polls
}

/// Pings the watchdog only while the loop's heartbeat advances.
#[derive(Debug)]
pub struct Watchdog {
    heartbeat: Arc<AtomicU64>,
    last: u64,
    stalled: bool,
}

impl Watchdog {
    /// Watch `heartbeat` (ticks completed by the loop).
    pub fn new(heartbeat: Arc<AtomicU64>) -> Self {
        let last = heartbeat.load(Ordering::Acquire);
        Watchdog { heartbeat, last, stalled: false }
    }

    /// Call every half watchdog interval: pings if the loop ticked since the last call.
    pub fn poll(&mut self) {
        let now = self.heartbeat.load(Ordering::Acquire);
        if now != self.last {
            self.last = now;
            if self.stalled {
                self.stalled = false;
                tracing::warn!(ticks = now, "real-time loop running again; watchdog pings resumed");
            }
            notify(&[NotifyState::Watchdog]);
        } else if !self.stalled {
            self.stalled = true;
            tracing::error!(ticks = now, "real-time loop stalled: watchdog pings withheld");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 34, point 2: an event carrying a newline (a peer's text not escaped at its
    /// source) stays one line as the daemons' stderr log formats it, and ESC and NUL are not
    /// written raw.
    #[test]
    fn an_event_with_an_injected_newline_is_one_line_of_the_log() {
        #[derive(Clone, Default)]
        struct Buf(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);
        impl std::io::Write for Buf {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                self.0.lock().unwrap().extend_from_slice(b);
                Ok(b.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let buf = Buf::default();
        let to = buf.clone();
        let sub = tracing_subscriber::fmt()
            .with_writer(move || OneLine { to: to.clone(), ansi: false })
            .with_ansi(false)
            .finish();
        let forged = "x\u{1b}[2K\0\n2026-12-25T00:00:00.000000Z  INFO cstrctl: operator command \
                      setpoint peer_uid=1234\r";
        tracing::subscriber::with_default(sub, || {
            tracing::warn!(error = forged, "control socket: malformed request {forged}");
            tracing::info!("an ordinary line, T̂ 460.9 K\tand a tab");
        });
        let out = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = out.lines().collect();
        assert_eq!(lines.len(), 2, "{out}");
        // (tracing's own formatter writes ESC in a message as `\x1b`; the rest is ours.)
        assert!(lines[0].contains(r"[2K\u{0}\n2026-12-25T00:00:00.000000Z"), "{out}");
        assert!(!out.contains('\u{1b}') && !out.contains('\0') && !out.contains('\r'), "{out}");
        assert!(lines[1].ends_with("T̂ 460.9 K\tand a tab"), "{out}");
        // A terminal's colours pass.
        let mut o = OneLine { to: Vec::new(), ansi: true };
        std::io::Write::write_all(&mut o, b"\x1b[33mWARN\x1b[0m a\nb\n").unwrap();
        assert_eq!(o.to, b"\x1b[33mWARN\x1b[0m a\\nb\n");
    }

    #[test]
    fn a_notification_socket_nobody_reads_never_blocks_the_sender() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let manager = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
        // Far more than a unix datagram queue holds (net.unix.max_dgram_qlen, 10 by default):
        // a blocking send would hang here.
        let mut full = false;
        for _ in 0..1000 {
            match send_notification(path.as_os_str(), b"STATUS=test\n") {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => full = true,
                Err(e) => panic!("{e}"),
            }
        }
        assert!(full, "the queue never filled");
        let mut buf = [0u8; 64];
        let n = manager.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"STATUS=test\n");
    }

    #[test]
    fn the_syslog_identifier_comes_from_the_environment_when_set() {
        let id = |v: Option<&str>| syslog_identifier(v.map(Into::into));
        assert_eq!(
            id(Some("cstrctl-controller@reactor2")).as_deref(),
            Some("cstrctl-controller@reactor2")
        );
        assert_eq!(id(Some(" cstrctl-plant\n")).as_deref(), Some("cstrctl-plant"));
        assert_eq!(id(Some("")), None);
        assert_eq!(id(None), None);
    }

    // A poll at once would come before the loop's first deadline and raise a false stall alarm
    // at start. An hour's interval: no host stall can make the first poll due here.
    #[tokio::test]
    async fn the_first_watchdog_poll_waits_half_an_interval() {
        let mut polls = watchdog_polls(Duration::from_secs(7200));
        let first = tokio::time::timeout(Duration::ZERO, polls.tick()).await;
        assert!(first.is_err(), "the first watchdog poll came at once");
    }
}
