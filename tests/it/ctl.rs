//! The control socket (issue 21): `cstrctl ctl status` as the socket's owner; refused,
//! malformed and oversize requests answered with the reason and nothing changed; a peer of
//! another uid refused; set points, ramps and manual/auto through the socket; `cstrctl hil`'s
//! schedule sent through it at the plant's time. Outcomes only: every wait is a bound for
//! something to happen at all, and deadline misses are printed, never asserted.
//!
//! Twice: in-process (the fast tier: the server, `ctl::serve`, on a socket of this test's
//! tempdir, in front of the daemon's own loop, `build_loop` on the OS clock, fed by a thread
//! of this test playing the plant, its board drained as the daemon drains it), and against
//! real daemons (the full tier: what only the process shows as well, its journal lines, the
//! socket file removed at exit, a flood of clients beside its loop, a plant that follows).

use std::io::{Read, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use cstrctl::runtime::controller::ctl::{self, ErrorKind, Reply, StatusReport, WireRequest};
use cstrctl::runtime::controller::{ControllerSetup, LoopEnds, build_loop};
use cstrctl::runtime::net::bind_loopback_inheritable;
use serde_json::{Value, json};

use crate::support::{
    Daemon, EXE, HIL_TIME_SCALE, T_DESIRED_K, beside, cannot_run, serial, write_json,
};

/// The control socket served in this process at `dir/control.sock`, in front of the daemon's
/// loop, until dropped.
struct InProcess {
    socket: PathBuf,
    /// A real-time loop at 1 kHz and its plant, as a pair of daemons would be: a turn.
    _turn: crate::support::Turn,
    stop: Arc<AtomicBool>,
    loop_stop: Arc<AtomicBool>,
    server_stop: Option<tokio::sync::oneshot::Sender<()>>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl InProcess {
    /// The controller of config fields `extra` (its `plant` this test's, its control socket
    /// in `dir`): its loop on the OS clock and a socket of its own, a plant played by a thread
    /// here (a sample every millisecond, 0.1 s of plant time each, near T^d), the records and
    /// snapshots drained into the socket's board every 20 ms as the daemon does
    /// (`ctl::Feed`), and `ctl::serve` on a tokio runtime of its own; once the board shows a
    /// sample taken.
    fn start(dir: &Path, extra: Value) -> InProcess {
        use cstrctl::core::protocol::{self, Sample};
        use cstrctl::runtime::os;
        let turn = beside();
        let plant = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let socket = dir.join("control.sock");
        let mut c = json!({ "listen": "127.0.0.1:0", "plant": plant.local_addr().unwrap().to_string(),
                            "control_socket": { "path": socket } });
        for (k, v) in extra.as_object().unwrap() {
            c[k] = v.clone();
        }
        let setup = ControllerSetup::parse("c.json", &c.to_string()).unwrap();
        let cfg = setup.config().clone();
        let udp = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        udp.set_nonblocking(true).unwrap();
        let to = udp.local_addr().unwrap();
        let core = setup.core(None, os::monotonic_now_ns());
        let (rt_loop, ends) = build_loop(&setup, cstrctl::runtime::clock::OsClock, udp, None, core);
        let LoopEnds { mut records, mut snapshots, operator, stop: loop_stop, .. } = ends;
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = vec![std::thread::spawn(move || {
            rt_loop.run();
        })];
        let plays = stop.clone();
        threads.push(std::thread::spawn(move || {
            let mut buf = [0u8; protocol::MAX_DATAGRAM];
            let t0 = std::time::Instant::now();
            let mut k = 0u64;
            while !plays.load(Ordering::Relaxed) {
                let s = Sample {
                    seq: k,
                    plant_time_s: k as f64 * 0.1,
                    temperature_k: T_DESIRED_K + 0.3 * (k as f64 * 0.7).sin(),
                    sent_unix_ns: os::realtime_now_unix_ns(),
                };
                let n = protocol::encode_sample(&s, None, &mut buf);
                let _ = plant.send_to(&buf[..n], to);
                k += 1;
                // On the millisecond grid (a late thread catches up rather than drifts).
                let due = Duration::from_millis(k);
                if let Some(w) = due.checked_sub(t0.elapsed()) {
                    std::thread::sleep(w);
                }
            }
        }));
        let (mut feed, board) = ctl::Feed::new();
        let drains = stop.clone();
        threads.push(std::thread::spawn(move || {
            while !drains.load(Ordering::Relaxed) {
                let now = os::monotonic_now_ns();
                while let Ok(r) = records.pop() {
                    feed.on_record(&r);
                }
                while let Ok(s) = snapshots.pop() {
                    feed.on_snapshot(&s, now);
                }
                feed.publish(now);
                std::thread::sleep(Duration::from_millis(20));
            }
        }));
        let access = ctl::Access::of_this_process(None).unwrap();
        let shared = Arc::new(ctl::Shared::new(
            &setup,
            ctl::RestartInfo::default(),
            operator,
            board,
            access,
        ));
        let bound = ctl::bind(&cfg.control_socket, &socket).unwrap();
        let max = cfg.control_socket.max_connections;
        let (server_stop, stopped) = tokio::sync::oneshot::channel::<()>();
        threads.push(std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            rt.block_on(async move {
                tokio::select! {
                    _ = ctl::serve(bound, shared, max) => {}
                    _ = stopped => {}
                }
            });
        }));
        let s = InProcess {
            socket,
            _turn: turn,
            stop,
            loop_stop,
            server_stop: Some(server_stop),
            threads,
        };
        s.wait_status("the first sample", |s| s.samples_ok > 0);
        s
    }

    fn status(&self) -> StatusReport {
        let r = call(&self.socket, &WireRequest::Status);
        assert!(r.ok, "{r:?}");
        *r.status.unwrap()
    }

    /// Wait (at most 30 s, a bound for a hang) until a status satisfies `ok`.
    fn wait_status(&self, what: &str, ok: impl Fn(&StatusReport) -> bool) -> StatusReport {
        let t0 = Instant::now();
        loop {
            if let Ok(r) = ctl::call(&self.socket, &WireRequest::Status, Duration::from_secs(5))
                && let Some(s) = r.status
                && ok(&s)
            {
                return *s;
            }
            assert!(t0.elapsed() < Duration::from_secs(30), "{what}: not within 30 s");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        let _ = self.server_stop.take().map(|s| s.send(()));
        self.stop.store(true, Ordering::Relaxed);
        self.loop_stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Operator limits wider than the reactor can hold (the shipped 430..490 K lie inside what
/// it can): the refusal of 600 K is the reactor's, with the range it can hold.
fn wide_limits() -> Value {
    json!({ "operator": { "setpoint_min_k": 351.0, "setpoint_max_k": 700.0 } })
}

/// `cstrctl ctl status` (the human screen and `--json`) as the socket's owner, on a socket of
/// mode 0600 (no group configured).
fn check_status(socket: &Path) {
    let mode = std::fs::metadata(socket).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "no group configured: the owner only");
    let o = ctl_cli(socket, &["status"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    for field in [
        "mode ",
        "T measured",
        "T̂ ",
        "ĉ ",
        "U in force",
        "β ",
        "set point",
        "T^d 460.91 K",
        "filter ",
        "deadlines ",
        "samples ",
        "alarms       none standing",
        "recorder ",
        " up ",
    ] {
        assert!(out.contains(field), "no {field:?} in:\n{out}");
    }
    assert!(!out.contains("NaN"), "{out}");
    let o = ctl_cli(socket, &["--json", "status"]);
    let r: Reply = serde_json::from_slice(&o.stdout).unwrap();
    let s = r.status.unwrap();
    assert!(r.ok && s.samples_ok > 0 && s.temperature_hat_k.is_some(), "{s:?}");
    assert_eq!(s.setpoint.target_k, T_DESIRED_K);
    assert_eq!((s.mode.as_str(), s.operator_commands_applied), ("auto", 0));
    assert!(!s.tripped && s.alarms.is_empty(), "{s:?}");
}

/// A set point the reactor cannot hold, a manual U out of bounds, malformed lines and an
/// oversize one: each answered with the reason, nothing changed.
fn check_refusals(socket: &Path) {
    let o = ctl_cli(socket, &["setpoint", "600"]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(ctl::EXIT_REFUSED as i32), "{err}");
    assert!(err.contains("no steady state at 600 K") && err.contains("can be held"), "{err}");
    assert!(err.contains("set points from 4") && err.contains(" to 5"), "the range: {err}");
    let o = ctl_cli(socket, &["manual", "0.01"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).1.contains("outside the bounds of U"), "{}", text(&o).1);

    // Malformed: one reply naming what is wrong, and the connection stays usable.
    let mut c = UnixStream::connect(socket).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut lines = std::io::BufReader::new(c.try_clone().unwrap());
    let mut reply = |c: &mut UnixStream, line: &[u8]| -> Reply {
        c.write_all(line).unwrap();
        let mut t = String::new();
        std::io::BufRead::read_line(&mut lines, &mut t).unwrap();
        serde_json::from_str(&t).unwrap_or_else(|e| panic!("{e}: {t:?}"))
    };
    for bad in [
        &b"status\n"[..],
        b"{\"cmd\":\"setpoint\"}\n",
        b"{\"cmd\":\"setpoint\",\"temperature_k\":\"hot\"}\n",
        b"{\"cmd\":\"manual\",\"u_cal_cm2_s_k\":1e-4,\"also\":1}\n",
        b"\xff\n",
    ] {
        let r = reply(&mut c, bad);
        assert_eq!(r.error, Some(ErrorKind::Malformed), "{r:?}");
        assert!(r.message.unwrap().contains("nothing changed"));
    }
    assert!(reply(&mut c, b"{\"cmd\":\"status\"}\n").ok);
    // Oversize: refused and the connection closed.
    let mut big = vec![b' '; ctl::MAX_REQUEST_BYTES + 10];
    big.push(b'\n');
    let r = reply(&mut c, &big);
    assert_eq!(r.error, Some(ErrorKind::Oversize), "{r:?}");
    let mut rest = Vec::new();
    let _ = c.read_to_end(&mut rest);
    assert!(rest.is_empty(), "closed after an oversize request");
}

#[test]
fn in_process_status_works_for_the_owner_and_bad_requests_are_answered_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let served = InProcess::start(dir.path(), wide_limits());
    check_status(&served.socket);
    check_refusals(&served.socket);
    let s = served.status();
    assert_eq!((s.operator_commands_applied, s.setpoint.target_k), (0, T_DESIRED_K), "{s:?}");
    assert_eq!(s.mode, "auto");
}

#[test]
fn in_process_a_set_point_and_manual_then_auto_are_applied_and_confirmed() {
    let dir = tempfile::tempdir().unwrap();
    let served = InProcess::start(dir.path(), json!({}));
    let r =
        call(&served.socket, &WireRequest::Setpoint { temperature_k: 450.0, ramp_k_per_min: None });
    assert!(r.ok, "{r:?}");
    assert!(
        r.before.as_deref().unwrap().contains("460.91")
            && r.after.as_deref().unwrap().contains("450"),
        "{r:?}"
    );
    assert!(r.id == Some(1) && r.message.as_deref().unwrap().contains(" → "), "{r:?}");
    let s = served.status();
    assert_eq!((s.setpoint.target_k, s.setpoint.current_k), (450.0, 450.0), "{s:?}");
    assert_eq!(s.operator_commands_applied, 1);
    // A ramp (in plant time: 0.06 K/min is 0.1 K per second of wall at ×100): the target
    // at once, the set point on its way.
    let ramp = WireRequest::Setpoint { temperature_k: 455.0, ramp_k_per_min: Some(0.06) };
    let r = call(&served.socket, &ramp);
    assert!(r.ok && r.after.as_deref().unwrap().contains("ramping to 455 K"), "{r:?}");
    let s = served.status();
    assert_eq!(s.setpoint.target_k, 455.0, "{s:?}");
    assert!(s.setpoint.current_k >= 450.0 && s.setpoint.current_k < 455.0, "{s:?}");
    // Manual, then auto, each confirmed by the loop, before and after in words.
    let u_manual = 7e-4;
    let r = call(&served.socket, &WireRequest::Manual { u_cal_cm2_s_k: u_manual });
    assert!(r.ok, "{r:?}");
    let s = served.wait_status("manual U in force", |s| s.mode == "manual");
    assert_eq!(s.u_cal_cm2_s_k, Some(u_manual), "{s:?}");
    let r = call(&served.socket, &WireRequest::Auto);
    assert!(r.ok, "{r:?}");
    assert!(
        r.before.as_deref().unwrap().contains("manual")
            && r.after.as_deref().unwrap().contains("auto"),
        "{r:?}"
    );
    let s = served.status();
    assert_eq!((s.mode.as_str(), s.operator_commands_applied, s.last_applied_id), ("auto", 4, 4));
}

#[test]
fn in_process_hil_sends_a_schedule_through_the_socket_at_the_plant_time() {
    use cstrctl::core::operator::Request;
    let dir = tempfile::tempdir().unwrap();
    let served = InProcess::start(dir.path(), json!({}));
    let now = served.status().plant_time_s.unwrap();
    let schedule = [
        (now + 10.0, Request::Setpoint { temperature_k: 455.0, ramp_k_per_min: Some(30.0) }),
        (now + 20.0, Request::Manual { u_cal_cm2_s_k: 2e-3 }),
    ];
    let stop = std::sync::atomic::AtomicBool::new(false);
    let sent = cstrctl::hil::send_schedule(&served.socket, &schedule, &stop);
    check_schedule(&sent, &schedule);
}

/// What `hil::send_schedule` sent for `schedule`: each request once the plant's time had
/// reached it (polled every 20 ms of wall time; a loaded host may add more, never less); the
/// set point passed validation, the manual U outside the bounds was refused with the reason.
fn check_schedule(
    sent: &[cstrctl::hil::SentCommand],
    schedule: &[(f64, cstrctl::core::operator::Request)],
) {
    assert_eq!(sent.len(), 2, "{sent:?}");
    for (s, (at, req)) in sent.iter().zip(schedule) {
        assert_eq!(s.request, WireRequest::from(*req));
        assert!(s.at_s == *at && s.sent_at_plant_s >= *at, "{s:?}");
    }
    // Applied, or queued for a loop that does not apply it yet.
    let r = &sent[0].reply;
    assert!(r.ok || r.error == Some(ErrorKind::NotConfirmed), "{r:?}");
    let r = &sent[1].reply;
    assert_eq!(r.error, Some(ErrorKind::Refused), "{r:?}");
    assert!(r.message.as_deref().unwrap().contains("outside the bounds of U"), "{r:?}");
}

/// A client run as nobody against `socket` (in `dir`, whose binary it can reach): refused
/// first by the socket's mode (0600), then, with the file opened to all by hand, by the peer
/// check. None when not root (said, or a failure on CI).
fn check_a_peer_of_another_uid_is_refused(dir: &Path, socket: &Path) -> Option<()> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0
        && cannot_run(
            "ctl::a_peer_of_another_uid_is_refused",
            "needs root (to run a client as nobody)",
        )
    {
        return None;
    }
    let exe = dir.join("cstrctl");
    std::fs::copy(EXE, &exe).unwrap();
    let as_nobody = || {
        Command::new("setpriv")
            .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
            .arg(&exe)
            .args(["ctl", "--socket", socket.to_str().unwrap(), "status"])
            .output()
            .unwrap()
    };
    let o = as_nobody();
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(ctl::EXIT_UNREACHABLE as i32), "{out}{err}");
    assert!(err.contains("permission denied") && err.contains("control_socket.group"), "{err}");
    std::fs::set_permissions(socket, std::fs::Permissions::from_mode(0o666)).unwrap();
    let o = as_nobody();
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(ctl::EXIT_REFUSED as i32), "{out}{err}");
    assert!(err.contains("uid 65534") && err.contains("may not use the control socket"), "{err}");
    assert!(out.is_empty(), "no status for a refused peer: {out}");
    Some(())
}

#[test]
fn in_process_a_peer_of_another_uid_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o755)).unwrap();
    let served = InProcess::start(d, json!({}));
    let _ = check_a_peer_of_another_uid_is_refused(d, &served.socket);
}

/// Issue 34, point 4: OPERATING.md's `ctl setpoint 600` example ("no steady state at 600 K …")
/// could not be had with the shipped config, whose operator limits answer first. Both of its
/// examples are what `cstrctl ctl` prints: the shipped config's, and with the limits wider
/// than the reactor's that the document names.
#[test]
fn operating_md_setpoint_600_examples_are_what_ctl_prints() {
    let doc = std::fs::read_to_string(crate::support::repo_file("docs/OPERATING.md")).unwrap();
    let said: Vec<&str> = doc
        .lines()
        .skip_while(|l| *l != "$ cstrctl ctl setpoint 600")
        .collect::<Vec<_>>()
        .windows(2)
        .filter(|w| w[0] == "$ cstrctl ctl setpoint 600")
        .map(|w| w[1])
        .collect();
    assert_eq!(said.len(), 2, "two examples of `ctl setpoint 600` in OPERATING.md");
    assert!(doc.contains(r#""operator": { "setpoint_min_k": 351, "setpoint_max_k": 700 }"#));
    let mut shipped = crate::support::shipped_controller();
    let o = shipped.as_object_mut().unwrap();
    for k in ["listen", "plant"] {
        o.remove(k);
    }
    for (extra, want) in [(shipped, said[0]), (wide_limits(), said[1])] {
        let dir = tempfile::tempdir().unwrap();
        let served = InProcess::start(dir.path(), extra);
        let out = ctl_cli(&served.socket, &["setpoint", "600"]);
        assert_eq!(out.status.code(), Some(ctl::EXIT_REFUSED as i32));
        assert_eq!(text(&out).1.trim_end(), want);
    }
}

// ---------------------------------------------------------------------------------------
// Against real daemons (the full tier).

/// A plant and its controller in `dir`, the controller serving `dir/control.sock`.
struct Pair {
    ctrl: Daemon,
    plant: Daemon,
    socket: PathBuf,
    dir: PathBuf,
}

impl Pair {
    fn start(dir: &Path, controller_extra: Value) -> Pair {
        let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
        let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
        let socket = dir.join("control.sock");
        let plant_cfg = write_json(
            &dir.join("plant.json"),
            &json!({ "listen": "fd:3", "controller": ctrl_addr.to_string(),
                     "time_scale": HIL_TIME_SCALE, "record_path": dir.join("plant.csv") }),
        );
        let mut c = json!({ "listen": "fd:3", "plant": plant_addr.to_string(),
                            "stats_interval_s": 1, "stats_path": dir.join("stats.json"),
                            "control_socket": { "path": socket } });
        for (k, v) in controller_extra.as_object().unwrap() {
            c[k] = v.clone();
        }
        let ctrl_cfg = write_json(&dir.join("controller.json"), &c);
        let ctrl = Daemon::start("controller", &ctrl_cfg, &ctrl_fd, &dir.join("controller.log"));
        let plant = Daemon::start("plant", &plant_cfg, &plant_fd, &dir.join("plant.log"));
        let pair = Pair { ctrl, plant, socket, dir: dir.to_path_buf() };
        pair.wait_status("the first sample", Duration::from_secs(30), |s| s.samples_ok > 0);
        pair
    }

    fn status(&self) -> StatusReport {
        let r = call(&self.socket, &WireRequest::Status);
        assert!(r.ok, "{r:?}");
        *r.status.unwrap()
    }

    /// Wait (at most `limit`, a bound for a hang) until a status satisfies `ok`.
    fn wait_status(
        &self,
        what: &str,
        limit: Duration,
        ok: impl Fn(&StatusReport) -> bool,
    ) -> StatusReport {
        let t0 = Instant::now();
        loop {
            if let Ok(r) = ctl::call(&self.socket, &WireRequest::Status, Duration::from_secs(5))
                && let Some(s) = r.status
                && ok(&s)
            {
                return *s;
            }
            assert!(t0.elapsed() < limit, "{what}: not within {limit:?}; {}", self.log());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("controller.log")).unwrap_or_default()
    }

    fn stop(self) -> String {
        self.plant.stop();
        self.ctrl.stop();
        std::fs::read_to_string(self.dir.join("controller.log")).unwrap()
    }
}

fn call(socket: &Path, req: &WireRequest) -> Reply {
    ctl::call(socket, req, Duration::from_secs(10)).unwrap()
}

fn ctl_cli(socket: &Path, args: &[&str]) -> Output {
    Command::new(EXE)
        .args(["ctl", "--socket", socket.to_str().unwrap()])
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
#[ignore = "full tier: the in-process test's requests against real daemons, with their journal"]
fn status_works_for_the_owner_and_bad_requests_are_answered_and_change_nothing() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let pair = Pair::start(dir.path(), wide_limits());
    check_status(&pair.socket);
    check_refusals(&pair.socket);
    let s = pair.status();
    assert_eq!((s.operator_commands_applied, s.setpoint.target_k), (0, T_DESIRED_K), "{s:?}");
    assert_eq!(s.mode, "auto");
    let log = pair.stop();
    for says in [
        "operator command setpoint refused: the reactor has no steady state at 600 K",
        "control socket: malformed request",
        "longer than 4096 bytes",
    ] {
        assert!(log.lines().any(|l| l.contains(says) && l.contains("WARN")), "{says}:\n{log}");
    }
    assert!(!dir.path().join("control.sock").exists(), "the socket file is removed at exit");
}

#[test]
#[ignore = "full tier: the in-process test's peer against a real daemon, with its journal"]
fn a_peer_of_another_uid_is_refused() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o755)).unwrap();
    let pair = Pair::start(d, json!({}));
    if check_a_peer_of_another_uid_is_refused(d, &pair.socket).is_none() {
        return;
    }
    // Issue 34, point 2: refused peers held a connection slot about 1 s each and were each
    // logged: 340 connections in 8 s left root 0 ok / 101 busy. Now they are refused before
    // a slot is taken, and said at most once per 10 s: 340 of them held open while root asks.
    // The system's Python (a user's, e.g. pyenv's under /root, is not nobody's to run).
    let py =
        ["/usr/bin/python3", "/usr/local/bin/python3"].into_iter().find(|p| Path::new(p).exists());
    let Some(py) = py else {
        assert!(!crate::support::on_ci(), "no python3 for the flood of refused peers");
        eprintln!("*** SKIPPED the flood of refused peers: no /usr/bin/python3");
        pair.stop();
        return;
    };
    let flood = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", py, "-c"])
        .arg(
            "import socket, sys, time\n\
             held = []\n\
             for i in range(340):\n\
             \x20   s = socket.socket(socket.AF_UNIX)\n\
             \x20   s.connect(sys.argv[1]); held.append(s); time.sleep(0.005)\n\
             time.sleep(1)\n",
        )
        .arg(&pair.socket)
        .spawn();
    let Ok(mut flood) = flood else { panic!("setpriv python3: {flood:?}") };
    let (mut ok, mut busy) = (0, 0);
    for _ in 0..100 {
        match ctl::call(&pair.socket, &WireRequest::Status, Duration::from_secs(5)) {
            Ok(r) if r.ok => ok += 1,
            Ok(r) if r.error == Some(ErrorKind::Busy) => busy += 1,
            other => panic!("{other:?}"),
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(flood.wait().unwrap().success());
    eprintln!("340 refused connections held open: root {ok} ok, {busy} busy");
    assert_eq!((ok, busy), (100, 0));
    let log = pair.stop();
    let refused: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("WARN") && l.contains("operator_refused=\"access\""))
        .collect();
    assert!(refused.iter().any(|l| l.contains("peer_uid=65534")), "{log}");
    // The first at once, then at most one line per 10 s (the flood lasts about 3 s).
    assert!(refused.len() <= 2, "{} lines:\n{}", refused.len(), refused.join("\n"));
}

#[test]
#[ignore = "full tier: 5000 status requests in 5 s beside the daemons' loop"]
fn a_flood_of_status_and_a_client_that_never_reads_leave_the_loop_running_without_allocating() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let pair = Pair::start(
        dir.path(),
        json!({ "control_socket": {
        "path": dir.path().join("control.sock"), "idle_timeout_s": 2 } }),
    );
    let before = pair.status();
    // One that connects and never sends, one that sends and never reads its replies.
    let _silent = UnixStream::connect(&pair.socket).unwrap();
    let mut deaf = UnixStream::connect(&pair.socket).unwrap();
    deaf.set_write_timeout(Some(Duration::from_secs(5))).unwrap();
    let deaf_thread = std::thread::spawn(move || {
        let req = b"{\"cmd\":\"status\"}\n".repeat(64);
        let mut sent = 0usize;
        while deaf.write_all(&req).is_ok() && sent < 200_000 {
            sent += 64;
        }
        sent
    });
    // 1,000 status requests a second for 5 s, each on a connection of its own.
    let (mut ok, mut failed) = (0u32, 0u32);
    let t0 = Instant::now();
    for i in 0..5000u32 {
        let due = Duration::from_micros(u64::from(i) * 1000);
        if let Some(w) = due.checked_sub(t0.elapsed()) {
            std::thread::sleep(w);
        }
        match ctl::call(&pair.socket, &WireRequest::Status, Duration::from_secs(5)) {
            Ok(r) if r.ok => ok += 1,
            _ => failed += 1,
        }
    }
    let flood_s = t0.elapsed().as_secs_f64();
    let deaf_sent = deaf_thread.join().unwrap();
    let after = pair.wait_status("samples after the flood", Duration::from_secs(20), |s| {
        s.samples_ok > before.samples_ok + 10
    });
    eprintln!(
        "flood: {ok} status replies, {failed} failed, in {flood_s:.1} s; a client that never \
         read sent {deaf_sent} requests before the server closed it; deadline misses {} → {} \
         ({} in the last minute); samples {} → {}",
        before.deadline_misses,
        after.deadline_misses,
        after.deadline_misses_last_minute,
        before.samples_ok,
        after.samples_ok
    );
    // Connections beyond max_connections are refused with a reply, never queued: under a
    // loaded host a few requests may be refused so, never most.
    assert!(ok > 4500, "{ok} of 5000 answered, {failed} not");
    assert_eq!(after.allocations_after_first_tick, Some(0), "{after:?}");
    assert_eq!(after.mode, "auto", "{after:?}");
    let mut pair = pair;
    assert!(pair.ctrl.running(), "the controller is running");
    pair.stop();
}

#[test]
#[ignore = "full tier: the plant follows a step of the set point, 9 s"]
fn a_set_point_moves_the_plant_and_manual_then_auto_is_bumpless() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let pair = Pair::start(dir.path(), json!({}));
    // Settle at the design point, then step to 450 K: T^d changes and the plant follows.
    let plant_t = |s: &StatusReport| s.plant_time_s.unwrap_or(0.0);
    pair.wait_status("plant time 150 s", Duration::from_secs(60), |s| plant_t(s) > 150.0);
    let r =
        call(&pair.socket, &WireRequest::Setpoint { temperature_k: 450.0, ramp_k_per_min: None });
    assert!(r.ok, "{r:?}");
    assert!(
        r.before.as_deref().unwrap().contains("460.91")
            && r.after.as_deref().unwrap().contains("450"),
        "{r:?}"
    );
    let s = pair.status();
    assert_eq!((s.setpoint.target_k, s.setpoint.current_k), (450.0, 450.0), "{s:?}");
    let t_step = plant_t(&s);
    pair.wait_status("T̂ near 450 K", Duration::from_secs(60), |s| {
        plant_t(s) > t_step + 60.0 && s.temperature_hat_k.is_some_and(|t| (t - 450.0).abs() < 2.0)
    });
    // Manual, then auto: the U in force at the instant of auto is the manual one.
    let u_manual = 7e-4;
    let r = call(&pair.socket, &WireRequest::Manual { u_cal_cm2_s_k: u_manual });
    assert!(r.ok, "{r:?}");
    let s = pair.wait_status("manual U in force", Duration::from_secs(10), |s| s.mode == "manual");
    assert_eq!(s.u_cal_cm2_s_k, Some(u_manual), "{s:?}");
    let r = call(&pair.socket, &WireRequest::Auto);
    assert!(r.ok, "{r:?}");
    assert!(
        r.before.as_deref().unwrap().contains("manual")
            && r.after.as_deref().unwrap().contains("auto"),
        "{r:?}"
    );
    // Bumpless at the instant of auto is the loop's rule, tested on simulated time beside it;
    // here: auto is in force and the journal has every command.
    let s = pair.status();
    assert_eq!(s.mode, "auto");
    let log = pair.stop();
    for cmd in ["setpoint", "manual", "auto"] {
        let l = format!("operator_command=\"{cmd}\"");
        assert!(
            log.lines().any(|x| x.contains(&l) && x.contains("peer_uid=") && x.contains("before=")),
            "{cmd}:\n{log}"
        );
    }
    // The plant's record: near 450 K after the step's settling.
    let t = crate::support::plant_temperatures(&dir.path().join("plant.csv"));
    let late: Vec<f64> = t.iter().filter(|(p, _)| *p > t_step + 60.0).map(|(_, x)| *x).collect();
    assert!(!late.is_empty());
    let mean = late.iter().sum::<f64>() / late.len() as f64;
    assert!((mean - 450.0).abs() < 3.0, "plant mean {mean} K after the step");
}

#[test]
#[ignore = "full tier: the in-process test's schedule against real daemons"]
fn hil_sends_a_schedule_through_the_socket_at_the_plant_time() {
    use cstrctl::core::operator::Request;
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let pair = Pair::start(dir.path(), json!({}));
    let now = pair.status().plant_time_s.unwrap();
    let schedule = [
        (now + 10.0, Request::Setpoint { temperature_k: 455.0, ramp_k_per_min: Some(30.0) }),
        (now + 20.0, Request::Manual { u_cal_cm2_s_k: 2e-3 }),
    ];
    let stop = std::sync::atomic::AtomicBool::new(false);
    let sent = cstrctl::hil::send_schedule(&pair.socket, &schedule, &stop);
    pair.stop();
    check_schedule(&sent, &schedule);
}

/// Issue 34, point 2: README's "run the daemons yourself", then `cstrctl ctl status`, gave
/// exit 3, "no such socket": a controller run by hand served none unless
/// `control_socket.path` was set, which the shipped config does not. Now it serves
/// `$XDG_RUNTIME_DIR/cstrctl/control-PORT.sock` (here a tempdir of this test's), says so at
/// start-up, and `cstrctl ctl status` with the same environment finds it with no flags.
/// (Beside a running installation whose socket answers too, `ctl` names both rather than
/// guess.) Without `$XDG_RUNTIME_DIR`, `out/control-PORT.sock` in the working directory: the
/// same code with another directory (`ctl::hand_run_dir`), checked by the message below.
#[test]
fn a_controller_run_by_hand_is_found_by_ctl_status_without_flags() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let xdg = d.join("xdg");
    std::fs::create_dir(&xdg).unwrap();
    std::fs::set_permissions(&xdg, std::fs::Permissions::from_mode(0o700)).unwrap();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    // The controller's port: found free here, then named in its config (as by hand).
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let plant_cfg = write_json(
        &d.join("plant.json"),
        &json!({ "listen": "fd:3", "controller": format!("127.0.0.1:{port}"),
                 "time_scale": HIL_TIME_SCALE }),
    );
    let mut c = crate::support::shipped_controller();
    c["listen"] = json!(format!("127.0.0.1:{port}"));
    c["plant"] = json!(plant_addr.to_string());
    c["http"] = json!({ "listen": null });
    c["log"] = json!({ "target": "stderr" });
    assert!(c.get("control_socket").is_none(), "the shipped config names no socket");
    let ctrl_cfg = write_json(&d.join("controller.json"), &c);
    let ctrl = Daemon(
        Command::new(EXE)
            .args(["controller", "--config", ctrl_cfg.to_str().unwrap()])
            .current_dir(d)
            .env("XDG_RUNTIME_DIR", &xdg)
            .env_remove("RUNTIME_DIRECTORY")
            .env_remove("NOTIFY_SOCKET")
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(d.join("controller.err")).unwrap())
            .spawn()
            .unwrap(),
    );
    let _plant = Daemon::start("plant", &plant_cfg, &plant_fd, &d.join("plant.log"));
    let socket = xdg.join(format!("cstrctl/control-{port}.sock"));
    let t0 = Instant::now();
    while !socket.exists() {
        assert!(t0.elapsed() < Duration::from_secs(30), "no {}", socket.display());
        std::thread::sleep(Duration::from_millis(50));
    }
    // The line comes just after the bind: wait for it too.
    let listening = format!("control socket listening at {}", socket.display());
    let said = loop {
        let said = std::fs::read_to_string(d.join("controller.err")).unwrap_or_default();
        if said.contains(&listening) || t0.elapsed() > Duration::from_secs(30) {
            break said;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(
        said.contains(&listening) && said.contains("`cstrctl ctl` finds without --socket"),
        "{said}"
    );
    let mode = std::fs::metadata(xdg.join("cstrctl")).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o700, "the socket's directory is the user's alone");
    let status = || {
        Command::new(EXE)
            .args(["ctl", "status"])
            .current_dir(d)
            .env("XDG_RUNTIME_DIR", &xdg)
            .output()
            .unwrap()
    };
    let unit = Path::new("/run/cstrctl-controller/control.sock");
    let service = UnixStream::connect(unit).is_ok();
    let o = status();
    let (out, err) = text(&o);
    if service {
        assert_eq!(o.status.code(), Some(ctl::EXIT_UNREACHABLE as i32), "{out}{err}");
        assert!(
            err.contains("several controllers answer") && err.contains(&format!("control-{port}")),
            "{err}"
        );
    } else {
        assert!(o.status.success(), "{out}{err}");
        assert!(out.contains("mode ") && out.contains("T^d 460.91 K"), "{out}");
    }
    ctrl.stop();
    assert!(!socket.exists(), "removed at exit");
    // Stopped: the next `ctl status` finds nothing and says where it looked.
    let o = status();
    assert_eq!(o.status.code(), Some(ctl::EXIT_UNREACHABLE as i32));
    let err = text(&o).1;
    if !service {
        let looked = format!("{}/control-PORT.sock", xdg.join("cstrctl").display());
        assert!(err.contains("no such socket") && err.contains(&looked), "{err}");
    }
    let o = Command::new(EXE)
        .args(["ctl", "status"])
        .current_dir(d)
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    if !service {
        assert!(text(&o).1.contains("out/control-PORT.sock"), "{:?}", text(&o));
    }
}

/// Issue 34, point 2, the attack run: an injected newline in a request stays in one log
/// line (and ESC and NUL are escaped); the commands without fields refuse any; one
/// `reset-filter` a minute; the client refuses non-finite numbers (exit 2), takes negative
/// ones as values (the bounds answer), and names what a `--socket` that is no socket is; a
/// ramp too slow to arrive is refused.
#[test]
fn a_hostile_operator_is_answered_and_logged_in_one_line_each() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let pair = Pair::start(dir.path(), json!({}));
    let raw = |line: &str| ctl::call_raw(&pair.socket, line.as_bytes(), Duration::from_secs(10));
    let forged = r#"{"cmd":"x\u001b[2K\u0000\n2026-12-25T00:00:00.000000Z  INFO cstrctl::runtime::controller::ctl: operator command setpoint: set point 460.91 K → set point 500 K operator_command=\"setpoint\" peer_uid=1234"}"#;
    let r = raw(&format!("{forged}\n")).unwrap();
    assert_eq!(r.error, Some(ErrorKind::Malformed), "{r:?}");
    for extra in [
        r#"{"cmd":"auto","extra":1}"#,
        r#"{"cmd":"ack","temperature_k":450}"#,
        r#"{"cmd":"reset-filter","force":true}"#,
        r#"{"cmd":"status","verbose":true}"#,
    ] {
        let r = raw(&format!("{extra}\n")).unwrap();
        assert_eq!(r.error, Some(ErrorKind::Malformed), "{extra}: {r:?}");
        assert!(r.message.unwrap().contains("takes no fields"), "{extra}");
    }
    let first = call(&pair.socket, &WireRequest::ResetFilter);
    assert!(first.ok, "{first:?}");
    let again = call(&pair.socket, &WireRequest::ResetFilter);
    assert_eq!(again.error, Some(ErrorKind::Refused), "{again:?}");
    assert!(again.message.unwrap().contains("the next reset is accepted in"));
    let o = ctl_cli(&pair.socket, &["manual", "-1e-4"]);
    assert_eq!(o.status.code(), Some(ctl::EXIT_REFUSED as i32), "{:?}", text(&o));
    assert!(text(&o).1.contains("outside the bounds of U"), "{}", text(&o).1);
    let o = ctl_cli(&pair.socket, &["setpoint", "450", "--ramp", "5e-324"]);
    assert_eq!(o.status.code(), Some(ctl::EXIT_REFUSED as i32), "{:?}", text(&o));
    assert!(text(&o).1.contains("must be from 0.01 K/min"), "{}", text(&o).1);
    for bad in
        [&["setpoint", "nan"][..], &["manual", "inf"], &["setpoint", "450", "--ramp", "-inf"]]
    {
        let o = ctl_cli(&pair.socket, bad);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {:?}", text(&o));
        assert!(text(&o).1.contains("is not a finite number"), "{}", text(&o).1);
    }
    for (not_socket, says) in [
        (dir.path().to_path_buf(), "a directory, not a socket"),
        (dir.path().join("plant.json"), "a regular file, not a socket"),
    ] {
        let o = ctl_cli(&not_socket, &["status"]);
        assert_eq!(o.status.code(), Some(ctl::EXIT_UNREACHABLE as i32));
        assert!(text(&o).1.contains(says), "{}", text(&o).1);
    }
    let s = pair.status();
    assert_eq!((s.operator_commands_applied, s.filter.operator_resets), (1, 1), "{s:?}");
    let log = pair.stop();
    let malformed: Vec<&str> = log.lines().filter(|l| l.contains("malformed request")).collect();
    assert_eq!(malformed.len(), 5, "one line per malformed request:\n{log}");
    assert!(
        malformed[0].contains(r"x\u{1b}[2K\u{0}\n2026-12-25T00:00:00.000000Z"),
        "{}",
        malformed[0]
    );
    assert!(!log.lines().any(|l| l.starts_with("2026-12-25T00:00:00")), "a forged line:\n{log}");
    assert!(!log.contains('\u{1b}') && !log.contains('\0'), "ESC or NUL written raw");
    assert_eq!(
        log.lines().filter(|l| l.contains("operator command reset-filter refused")).count(),
        1
    );
}
