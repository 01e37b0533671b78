//! Running as a service (issue #4): systemd notifications and the watchdog, SIGHUP reloads,
//! clean shutdown, and native journald logging read back with journalctl.

use std::net::UdpSocket;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{EXE, beside, serial};
use cstrctl::core::protocol::{self, Mode};
use serde_json::{Value, json};

fn write_config(path: &Path, plant: &str, extra: Value) {
    let mut cfg = json!({ "listen": "127.0.0.1:0", "plant": plant, "log": { "target": "stderr" } });
    for (k, v) in extra.as_object().unwrap() {
        cfg[k] = v.clone();
    }
    std::fs::write(path, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(child.id() as i32, sig) };
}

fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        assert!(t0.elapsed() < limit, "the daemon did not exit");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
#[ignore = "full tier: 5 s of a daemon's notifications, nearest to timing: alone"]
fn ready_status_watchdog_and_stopping_arrive_and_a_stalled_loop_stops_the_pings() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let sock_path = dir.path().join("notify.sock");
    let notify = UnixDatagram::bind(&sock_path).unwrap();
    notify.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    let cfg = dir.path().join("c.json");
    // The loop stalls once, for 1.5 s, at tick 1500 (1.5 s in at 1 kHz).
    write_config(&cfg, "127.0.0.1:9", json!({ "stats_interval_s": 0.5 }));
    let mut child = Command::new(EXE)
        .args(["controller", "--config", cfg.to_str().unwrap()])
        .env("XDG_RUNTIME_DIR", dir.path())
        .env("CSTRCTL_TEST_HOOKS", r#"{ "stall_at_tick": 1500, "stall_ms": 1500 }"#)
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "200000")
        .env_remove("WATCHDOG_PID")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let mut msgs: Vec<(f64, String)> = Vec::new();
    let mut buf = [0u8; 4096];
    while t0.elapsed() < Duration::from_secs(5) {
        if let Ok(n) = notify.recv(&mut buf) {
            msgs.push((
                t0.elapsed().as_secs_f64(),
                String::from_utf8_lossy(&buf[..n]).into_owned(),
            ));
        }
    }
    signal(&child, libc::SIGTERM);
    let st = wait_exit(&mut child, Duration::from_secs(10));
    while let Ok(n) = notify.recv(&mut buf) {
        msgs.push((t0.elapsed().as_secs_f64(), String::from_utf8_lossy(&buf[..n]).into_owned()));
    }
    assert!(st.success(), "exit {st}");
    let has = |m: &str| msgs.iter().any(|(_, s)| s.lines().any(|l| l == m));
    assert!(has("READY=1"), "{msgs:?}");
    assert!(
        msgs.iter().any(|(_, s)| s.starts_with("STATUS=") || s.contains("\nSTATUS=")),
        "{msgs:?}"
    );
    assert!(has("STOPPING=1"), "{msgs:?}");
    let ready_at = msgs.iter().find(|(_, s)| s.contains("READY=1")).unwrap().0;
    let pings: Vec<f64> =
        msgs.iter().filter(|(_, s)| s.lines().any(|l| l == "WATCHDOG=1")).map(|m| m.0).collect();
    assert!(pings.len() >= 10, "{pings:?}");
    assert!(pings[0] >= ready_at, "a ping before READY");
    // One long silence (the stall), and pings on both sides of it.
    let gaps: Vec<(f64, f64)> = pings.windows(2).map(|w| (w[0], w[1] - w[0])).collect();
    let (at, longest) = gaps.iter().cloned().fold((0.0, 0.0), |a, g| if g.1 > a.1 { g } else { a });
    assert!(longest >= 1.0, "no pause in the pings while the loop stalled: {pings:?}");
    assert!(pings.iter().any(|&p| p < at) && pings.iter().any(|&p| p > at + longest), "{pings:?}");
    // Only the stall silenced them for a second or more (the pings are every 100 ms; what a
    // loaded host delays them by is far less).
    let others = gaps.iter().filter(|g| g.0 != at).map(|g| g.1).fold(0.0, f64::max);
    assert!(others < 1.0, "pings also paused without a stall: {gaps:?}");
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(
        err.contains("real-time loop stalled") && err.contains("watchdog pings resumed"),
        "{err}"
    );
}

/// Receive commands for `dur`; returns the U values seen, in order.
fn commands(sock: &UdpSocket, dur: Duration) -> Vec<(f64, Mode)> {
    let mut out = Vec::new();
    let mut buf = [0u8; 128];
    let t0 = Instant::now();
    while t0.elapsed() < dur {
        if let Ok(n) = sock.recv(&mut buf) {
            if let Ok(c) = protocol::decode_command(&buf[..n], None) {
                out.push((c.u_cal_cm2_s_k, c.mode));
            }
        }
    }
    out
}

fn last_u(sock: &UdpSocket) -> f64 {
    let c = commands(sock, Duration::from_millis(300));
    assert!(!c.is_empty(), "no commands");
    c.last().unwrap().0
}

/// Wait (up to 20 s: a hang, not a slow host) until `ok` holds of the newest command's U.
fn wait_for_u(sock: &UdpSocket, what: &str, ok: impl Fn(f64) -> bool) {
    let t0 = Instant::now();
    loop {
        let u = last_u(sock);
        if ok(u) {
            return;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "{what}: U is still {u}");
    }
}

/// Wait (up to 20 s) until the file at `log` contains `text`.
fn wait_for_log(log: &Path, text: &str) -> String {
    let t0 = Instant::now();
    loop {
        let s = std::fs::read_to_string(log).unwrap_or_default();
        if s.contains(text) {
            return s;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "no {text:?} in the log: {s}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn sighup_applies_a_good_file_and_keeps_the_old_one_on_a_bad_file() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    // The test is the plant: it receives the commands. With no samples the controller is
    // fail-safe and commands its fail-safe U, which defaults to the control's upper bound:
    // the safe state, fixed for the run, so a reload of that bound is refused and the
    // commands show it kept (issue 32: a null fail-safe U followed it down before).
    let plant = UdpSocket::bind("127.0.0.1:0").unwrap();
    plant.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let addr = plant.local_addr().unwrap().to_string();
    let cfg = dir.path().join("c.json");
    let bounds = |lower: f64, upper: f64| {
        json!({
            "control": { "u_lower_cal_cm2_s_k": lower, "u_upper_cal_cm2_s_k": upper },
            "alarms": { "enabled": true },
        })
    };
    write_config(&cfg, &addr, bounds(0.0, 1.5e-3));
    let mut child = Command::new(EXE)
        .args(["controller", "--config", cfg.to_str().unwrap()])
        .env("XDG_RUNTIME_DIR", dir.path())
        .stderr(std::fs::File::create(dir.path().join("log")).unwrap())
        .spawn()
        .unwrap();
    // Each step waits for its outcome (the log line, the commanded U), not for a fixed time.
    let log = dir.path().join("log");
    wait_for_log(&log, "controller loop running");
    wait_for_u(&plant, "at start", |u| u == 1.5e-3);
    // A good file: applied (a new lower bound), the fail-safe U as it was.
    write_config(&cfg, &addr, bounds(1.0e-4, 1.5e-3));
    signal(&child, libc::SIGHUP);
    wait_for_log(&log, "u_lower_cal_cm2_s_k=0.0001");
    assert_eq!(last_u(&plant), 1.5e-3);
    // Less cooling in the safe state: refused by name, the commands keep the most cooling.
    write_config(&cfg, &addr, bounds(1.0e-4, 1.0e-3));
    signal(&child, libc::SIGHUP);
    wait_for_log(
        &log,
        "control.u_upper_cal_cm2_s_k (0.0015 → 0.001: the trip's U and, with \
         fail_safe_u_cal_cm2_s_k null, the fail-safe U, fixed for the run)",
    );
    assert_eq!(last_u(&plant), 1.5e-3);
    // A bad file (out of range): logged, the running configuration kept.
    std::fs::write(
        &cfg,
        r#"{"listen": "127.0.0.1:0", "plant": "127.0.0.1:9", "filter": {"m": -1}}"#,
    )
    .unwrap();
    signal(&child, libc::SIGHUP);
    wait_for_log(&log, "filter.m");
    assert_eq!(last_u(&plant), 1.5e-3);
    // A change that cannot be made at run time: refused, named.
    let mut v = bounds(1.0e-4, 1.5e-3);
    v["period_us"] = json!(2000);
    write_config(&cfg, &addr, v);
    signal(&child, libc::SIGHUP);
    wait_for_log(&log, "cannot change at run time: period_us");
    assert_eq!(last_u(&plant), 1.5e-3);
    // An alarm's limit moves, and the reload line says from what to what; turning the trip
    // off is refused by name.
    let mut v = bounds(1.0e-4, 1.5e-3);
    v["alarms"]["estimate_high"] = json!({ "limit_k": 472 });
    write_config(&cfg, &addr, v.clone());
    signal(&child, libc::SIGHUP);
    wait_for_log(&log, "alarms.estimate_high.limit_k 470 → 472");
    v["alarms"]["estimate_high_high"] = json!({ "enabled": false });
    write_config(&cfg, &addr, v);
    signal(&child, libc::SIGHUP);
    wait_for_log(&log, "cannot change at run time: alarms.estimate_high_high.enabled");
    signal(&child, libc::SIGTERM);
    let st = wait_exit(&mut child, Duration::from_secs(10));
    assert!(st.success());
    // The final command is fail-safe.
    let log = std::fs::read_to_string(dir.path().join("log")).unwrap();
    assert!(log.contains("SIGHUP: configuration reloaded"), "{log}");
    assert!(log.contains("filter.m") && log.contains("keeping the running one"), "{log}");
    assert!(log.contains("cannot change at run time: period_us"), "{log}");
    assert!(log.contains("controller stopped"), "{log}");
}

/// Why the journald harness cannot run here, if it cannot: the checks of
/// `tests/it/support/with-journald`, made first so that the reason is the test's own message.
fn journald_harness_missing() -> Option<String> {
    // SAFETY: geteuid has no preconditions.
    let uid = unsafe { libc::geteuid() };
    if uid != 0 {
        return Some(format!("needs root for a private mount namespace (running as uid {uid})"));
    }
    let journald = std::env::var("JOURNALD").unwrap_or("/lib/systemd/systemd-journald".into());
    if !Path::new(&journald).exists() {
        return Some(format!("{journald} not found (Debian/Ubuntu: apt-get install systemd)"));
    }
    for tool in ["unshare", "journalctl"] {
        let found = Command::new(tool).arg("--version").stdout(Stdio::null()).status();
        if found.is_err() {
            return Some(format!("`{tool}` not found (apt-get install util-linux systemd)"));
        }
    }
    None
}

#[test]
fn the_daemon_logs_natively_to_journald_with_fields_and_meaningful_priorities() {
    const TEST: &str = "the_daemon_logs_natively_to_journald";
    let _s = beside();
    if let Some(reason) = journald_harness_missing() {
        if crate::support::cannot_run(TEST, &reason) {
            return;
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let jdir = dir.path().join("journal-root");
    let cfg = dir.path().join("c.json");
    write_config(
        &cfg,
        "127.0.0.1:9",
        json!({ "stats_interval_s": 0.3, "log": { "target": "journald", "level": "info" } }),
    );
    let script = format!(
        "CSTRCTL_SYSLOG_IDENTIFIER=cstrctl-controller@reactor9 {EXE} controller --config {} & pid=$!; \
         sleep 1.5; kill -TERM $pid; wait $pid",
        cfg.display()
    );
    let out = Command::new(crate::support::with_journald())
        .arg(&jdir)
        .args(["sh", "-c", &script])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if out.status.code() == Some(77) {
        // The harness found something missing that the checks above did not (e.g. a
        // container that refuses unshare).
        if crate::support::cannot_run(TEST, stderr.trim()) {
            return;
        }
    }
    assert!(out.status.success(), "with-journald: {}: {stderr}", out.status);
    let j = Command::new("journalctl")
        .args([
            "-D",
            jdir.join("journal").to_str().unwrap(),
            "-o",
            "json",
            // The units' identifier, as `journalctl -t` finds it (not `cstrctl`, the
            // program's name, which native entries carry unless the unit's is passed on).
            "-t",
            "cstrctl-controller@reactor9",
        ])
        .output()
        .unwrap();
    let entries: Vec<Value> = String::from_utf8_lossy(&j.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let find =
        |msg: &str| entries.iter().find(|e| e["MESSAGE"].as_str().is_some_and(|m| m.contains(msg)));
    let stats = find("loop stats")
        .unwrap_or_else(|| panic!("no stats entry among {} entries", entries.len()));
    assert_eq!(stats["PRIORITY"], "6", "periodic stats are info");
    // The version-2 counters too (PEER_VERSION is left out until a sample is heard).
    for field in [
        "TICKS",
        "DEADLINE_MISSES",
        "MISSED_CYCLES",
        "WAKEUP_P99_US",
        "MODE",
        "COMMAND_GAPS",
        "IMPLAUSIBLE_STAMPS",
        "READBACK_SAMPLES",
        "PLANT_MODE_CHANGES",
        "ACTUATOR_MISMATCHES",
    ] {
        assert!(stats.get(field).is_some(), "stats entry without {field}: {stats}");
    }
    // The daemon is fail-safe from its start until the first sample: the start-up, a normal
    // state, at info with its reason (issue 34: a warning at every start is one an operator
    // learns to ignore; a plant that does not come is warned of after 5 s, tests/it/newcomer.rs).
    let start = entries
        .iter()
        .find(|e| e.get("FAIL_SAFE_REASONS").is_some())
        .unwrap_or_else(|| panic!("no fail-safe entry among {} entries", entries.len()));
    assert_eq!(start["PRIORITY"], "6", "{start}");
    assert!(start["MESSAGE"].as_str().unwrap().contains("waiting for the first sample"), "{start}");
    assert!(find("controller stopped").is_some());
}

#[test]
#[ignore = "full tier: a daemon writing its telemetry to /dev/full"]
fn a_full_disk_under_the_telemetry_loses_rows_not_control() {
    let _s = beside();
    // (A path that cannot be created at all stops the start since issue 22:
    // tests/it/hardening.rs.)
    for path in ["/dev/full"] {
        let dir = tempfile::tempdir().unwrap();
        let plant = UdpSocket::bind("127.0.0.1:0").unwrap();
        plant.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        let cfg = dir.path().join("c.json");
        let stats = dir.path().join("stats.json");
        write_config(
            &cfg,
            &plant.local_addr().unwrap().to_string(),
            json!({ "telemetry_path": path, "stats_path": stats, "stats_interval_s": 0.2 }),
        );
        let mut child = Command::new(EXE)
            .args(["controller", "--config", cfg.to_str().unwrap()])
            .env("XDG_RUNTIME_DIR", dir.path())
            .stderr(std::fs::File::create(dir.path().join("log")).unwrap())
            .spawn()
            .unwrap();
        // Commands keep coming after telemetry failed (once its 64 KiB buffer filled: after
        // some hundreds of ticks, however long a loaded host takes to run them).
        wait_for_log(&dir.path().join("log"), "telemetry write failed; control continues");
        let t0 = Instant::now();
        let mut n = 0;
        while n < 100 && t0.elapsed() < Duration::from_secs(20) {
            n += commands(&plant, Duration::from_millis(100)).len();
        }
        assert!(n >= 100, "{path}: only {n} commands in 20 s after the failure");
        signal(&child, libc::SIGTERM);
        assert!(wait_exit(&mut child, Duration::from_secs(10)).success(), "{path}");
        let r: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
        assert!(r["telemetry_rows_lost"].as_u64().unwrap() > 0, "{path}: {r}");
        assert!(r["telemetry_error"].as_str().unwrap().contains(path), "{path}: {r}");
        let log = std::fs::read_to_string(dir.path().join("log")).unwrap();
        assert!(log.contains("telemetry write failed; control continues"), "{path}: {log}");
    }
}
