//! Issue 22 at the level of the processes: hostile configuration files (a FIFO and a device on
//! SIGHUP, oversized files and values), the flight recorder on a full disk, and the daemons'
//! output files (checked at start, a previous run's kept, rows whole, the plant's fail-safe
//! left in words). The in-process part (replayed session starts, the codec and session fuzz,
//! plant times) is `adversarial_core.rs`. Outcomes are asserted, never timings: every wait
//! is for an event, bounded only to turn a hang into a failure.

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{EXE, beside, cannot_run};
use cstrctl::core::protocol::{self, Mode};
use serde_json::{Value, json};

/// A child that is killed if the test fails before it has ended.
struct Daemon(Child);

impl Drop for Daemon {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

impl Daemon {
    fn signal(&self, sig: i32) {
        // SAFETY: a signal to our own child.
        unsafe { libc::kill(self.0.id() as i32, sig) };
    }

    /// Wait (up to `limit`: a hang, not a slow host) for the exit.
    fn wait_exit(&mut self, limit: Duration, what: &str) -> std::process::ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.0.try_wait().unwrap() {
                return s;
            }
            assert!(t0.elapsed() < limit, "{what}: the daemon did not exit within {limit:?}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

fn spawn(args: &[&str], log: &Path) -> Daemon {
    Daemon(
        Command::new(EXE)
            .args(args)
            // A controller without control_socket.path serves its socket in the test's dir.
            .env("XDG_RUNTIME_DIR", log.parent().unwrap())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap(),
    )
}

fn controller_config(path: &Path, plant: &str, extra: Value) {
    let mut cfg = json!({ "listen": "127.0.0.1:0", "plant": plant, "log": { "target": "stderr" } });
    for (k, v) in extra.as_object().unwrap() {
        cfg[k] = v.clone();
    }
    std::fs::write(path, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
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

/// The commands that arrive at `sock` within `d`.
fn commands(sock: &UdpSocket, d: Duration) -> Vec<protocol::Command> {
    sock.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let t0 = Instant::now();
    let mut out = Vec::new();
    let mut buf = [0u8; 128];
    while t0.elapsed() < d {
        if let Ok((n, _)) = sock.recv_from(&mut buf) {
            if let Ok(c) = protocol::decode_command(&buf[..n], None) {
                out.push(c);
            }
        }
    }
    out
}

/// `cstrctl check-config` on `path`: (success, stderr).
fn check_config(path: &Path) -> (bool, String) {
    let out = Command::new(EXE)
        .args(["check-config", path.to_str().unwrap(), "--kind", "controller"])
        .output()
        .unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// Point 4: the configuration was re-read on the signal thread with no check: a FIFO at the
/// path blocked it, and SIGTERM and SIGINT were ignored (under systemd: SIGKILL, without the
/// final fail-safe command); `/dev/zero` grew the daemon to 2 GB. Now both are refused in
/// words, and a SIGTERM after them stops the daemon with its fail-safe command.
#[test]
#[ignore = "full tier: a daemon reloading a FIFO and a device"]
fn a_fifo_or_a_device_at_the_config_path_is_refused_and_never_holds_up_shutdown() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let plant = UdpSocket::bind("127.0.0.1:0").unwrap();
    let cfg = dir.path().join("c.json");
    controller_config(&cfg, &plant.local_addr().unwrap().to_string(), json!({}));
    let log = dir.path().join("log");
    let mut d = spawn(&["controller", "--config", cfg.to_str().unwrap()], &log);
    wait_for_log(&log, "controller loop running");
    // A FIFO nobody writes to.
    std::fs::remove_file(&cfg).unwrap();
    let c = std::ffi::CString::new(cfg.to_str().unwrap()).unwrap();
    // SAFETY: a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    d.signal(libc::SIGHUP);
    wait_for_log(&log, "a FIFO: only a regular file is read as a configuration");
    // A device that never ends.
    std::fs::remove_file(&cfg).unwrap();
    std::os::unix::fs::symlink("/dev/zero", &cfg).unwrap();
    d.signal(libc::SIGHUP);
    wait_for_log(&log, "a device: only a regular file is read as a configuration");
    let before = commands(&plant, Duration::from_millis(100));
    assert!(before.iter().all(|c| c.mode == Mode::FailSafe), "no samples: fail-safe");
    d.signal(libc::SIGTERM);
    let st = d.wait_exit(Duration::from_secs(20), "SIGTERM after a FIFO and /dev/zero");
    assert!(st.success(), "{st}");
    let rest = commands(&plant, Duration::from_millis(200));
    let last = rest.last().or(before.last()).expect("commands arrived");
    assert_eq!(last.mode, Mode::FailSafe, "the final command is the fail-safe one");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(
        text.contains("keeping the running one") && text.contains("controller stopped"),
        "{text}"
    );
}

/// Point 4's other half and point 5: what a file may be, and how much of a bad value an error
/// quotes. A 50 MB `listen` became a 52 MB log line; `/dev/zero` was read until memory ran
/// out; `stats_interval_s` 1e-9 was valid; a 25M-entry `cpu_affinity` took 9 s to refuse.
#[test]
fn oversized_files_devices_and_unbounded_values_are_refused_early_and_quoted_short() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, err) = check_config(Path::new("/dev/zero"));
    assert!(!ok && err.contains("a device: only a regular file"), "{err}");
    let big = dir.path().join("big.json");
    let pad = " ".repeat(2 << 20);
    std::fs::write(
        &big,
        format!("{{\"listen\": \"127.0.0.1:0\", \"plant\": \"127.0.0.1:9\"{pad}}}"),
    )
    .unwrap();
    let (ok, err) = check_config(&big);
    assert!(!ok && err.contains("a configuration may have at most 1048576 bytes"), "{err}");
    // Values: each refused by name, none quoted whole.
    let cases: Vec<(&str, Value)> = vec![
        ("listen", json!({ "listen": "9".repeat(900_000) })),
        ("log.level", json!({ "log": { "level": "d".repeat(900_000) } })),
        ("log.level", json!({ "log": { "level": "info; rm -rf /" } })),
        ("stats_interval_s", json!({ "stats_interval_s": 1e-9 })),
        ("rt.cpu_affinity", json!({ "rt": { "cpu_affinity": vec![0; 60_000] } })),
        ("rt.cpu_affinity", json!({ "rt": { "cpu_affinity": [0, 5000] } })),
        ("stats_path", json!({ "stats_path": "s".repeat(5000) })),
    ];
    for (field, extra) in cases {
        let p = dir.path().join("c.json");
        controller_config(&p, "127.0.0.1:9", extra.clone());
        let (ok, err) = check_config(&p);
        assert!(!ok, "{field}: accepted");
        assert!(err.contains(field), "{field}: {}", &err[..err.len().min(500)]);
        assert!(err.len() < 2000, "{field}: {} bytes of error", err.len());
    }
}

/// Point 3: the recorder stopped silently when the disk filled (no log line until shutdown),
/// every stats line said `recorder_events_lost=0` while the final JSON had
/// `"recorder": {"events_lost": 34910}`, and it never recorded again. Now the stop is logged
/// at once, the periodic stats and the final JSON give one figure, and recording goes on in a
/// new file when space returns. On a small tmpfs of its own (root only; skipped loudly
/// elsewhere, never on CI).
#[test]
#[ignore = "full tier: a daemon recording onto a tmpfs it fills, 3 s"]
fn the_recorder_on_a_full_disk_says_so_counts_one_figure_and_resumes_in_a_new_file() {
    const TEST: &str = "the_recorder_on_a_full_disk";
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 && cannot_run(TEST, "needs root to mount a small tmpfs") {
        return;
    }
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("small");
    std::fs::create_dir(&mnt).unwrap();
    let mount = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=4m", "tmpfs", mnt.to_str().unwrap()])
        .status()
        .unwrap();
    if !mount.success() && cannot_run(TEST, "mount -t tmpfs failed (a container without it?)") {
        return;
    }
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(&self.0).status();
        }
    }
    let _unmount = Unmount(mnt.clone());
    // All but 96 KiB taken: the recording (a poll a tick, ~1 kHz) fills it in about a second.
    let filler = mnt.join("filler");
    let free = || {
        let c = std::ffi::CString::new(mnt.to_str().unwrap()).unwrap();
        let mut st = std::mem::MaybeUninit::<libc::statvfs>::uninit();
        // SAFETY: a NUL-terminated path and a buffer for the result.
        assert_eq!(unsafe { libc::statvfs(c.as_ptr(), st.as_mut_ptr()) }, 0);
        // SAFETY: initialised by the successful call.
        let st = unsafe { st.assume_init() };
        st.f_bavail * st.f_frsize
    };
    std::fs::write(&filler, vec![1u8; (free() - (96 << 10)) as usize]).unwrap();
    let plant = UdpSocket::bind("127.0.0.1:0").unwrap();
    let cfg = dir.path().join("c.json");
    let stats = dir.path().join("stats.json");
    controller_config(
        &cfg,
        &plant.local_addr().unwrap().to_string(),
        json!({
            "stats_interval_s": 0.2,
            "stats_path": stats,
            "recorder": { "enabled": true, "dir": mnt.join("rec"), "max_file_bytes": 65536 }
        }),
    );
    let log = dir.path().join("log");
    let mut d = spawn(&["controller", "--config", cfg.to_str().unwrap()], &log);
    wait_for_log(&log, "controller loop running");
    let text = wait_for_log(&log, "recording stopped");
    assert!(text.contains("No space left on device"), "{text}");
    // A stats line after the stop shows the loss (the line for a person on stderr; the
    // journal's event has it as `recorder_events_lost`).
    let t0 = Instant::now();
    let lost_in_stats = loop {
        let text = std::fs::read_to_string(&log).unwrap();
        let after = &text[text.find("recording stopped").unwrap()..];
        let n = after
            .lines()
            .filter_map(|l| l.split("recording: ").nth(1))
            .filter_map(|v| v.strip_suffix(" events lost")?.parse::<u64>().ok())
            .next_back();
        if let Some(n) = n.filter(|&n| n > 0) {
            break n;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "no stats line counts the loss: {text}");
        std::thread::sleep(Duration::from_millis(50));
    };
    // Space again: recording goes on in a new file.
    std::fs::remove_file(&filler).unwrap();
    wait_for_log(&log, "recording resumed in a new file");
    d.signal(libc::SIGTERM);
    assert!(d.wait_exit(Duration::from_secs(20), "SIGTERM").success());
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let top = s["recorder_events_lost"].as_u64().unwrap();
    assert_eq!(s["recorder"]["events_lost"].as_u64(), Some(top), "one figure: {s}");
    assert!(top >= lost_in_stats, "{top} in the end, {lost_in_stats} in a stats line before");
    let files = cstrctl::runtime::recorder::list_files(&mnt.join("rec")).unwrap();
    assert!(files.len() >= 2, "a new file after the stop: {files:?}");
    // The resumed file reads back, from a header on.
    let last = cstrctl::runtime::recorder::read_file(files.last().unwrap()).unwrap();
    assert!(last.error.is_none() && !last.records.is_empty(), "{:?}", last.error);
}

/// Point 8, the controller: an unwritable `stats_path` was found only at exit (after the
/// whole run: exit 1, a 0-byte file, no "controller stopped"), an unwritable telemetry path
/// was accepted at start. Both now stop the start, naming the field.
#[test]
fn an_unwritable_stats_or_telemetry_path_stops_the_start_naming_the_field() {
    // (No turn: the daemon stops at its start, before its loop.)
    let dir = tempfile::tempdir().unwrap();
    // A path under a regular file: unwritable for root too.
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    for field in ["stats_path", "telemetry_path"] {
        let cfg = dir.path().join("c.json");
        controller_config(&cfg, "127.0.0.1:9", json!({ field: file.join("out.json") }));
        let log = dir.path().join(format!("{field}.log"));
        let mut d = spawn(&["controller", "--config", cfg.to_str().unwrap()], &log);
        let st = d.wait_exit(Duration::from_secs(20), field);
        let text = std::fs::read_to_string(&log).unwrap();
        assert!(!st.success(), "{field}: {text}");
        assert!(text.contains(field) && !text.contains("controller loop running"), "{text}");
    }
}

fn plant_config(dir: &Path, controller: &str, extra: Value) -> PathBuf {
    let mut cfg = json!({
        "listen": "127.0.0.1:0", "controller": controller, "time_scale": 100.0,
        "record_path": dir.join("plant.csv"), "summary_path": dir.join("plant.json"),
        "log": { "target": "stderr" },
    });
    for (k, v) in extra.as_object().unwrap() {
        cfg[k] = v.clone();
    }
    let p = dir.join("plant-config.json");
    std::fs::write(&p, cfg.to_string()).unwrap();
    p
}

/// Point 8, the plant: a restarted plant overwrote the previous run's record, and a killed
/// one left a half-written last row. The previous run's files are kept as NAME.1, and every
/// row is written whole (and a reader leaves out a torn one).
#[test]
#[ignore = "full tier: three plants run and one killed"]
fn a_restarted_plant_keeps_the_previous_record_and_a_killed_one_leaves_whole_rows() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = plant_config(d, "127.0.0.1:9", json!({ "duration_s": 20.0 }));
    for run in 0..2 {
        let mut p = spawn(&["plant", "--config", cfg.to_str().unwrap()], &d.join("plant.log"));
        assert!(
            p.wait_exit(Duration::from_secs(30), "a 20 s plant at ×100").success(),
            "run {run}"
        );
    }
    let now = cstrctl::runtime::plant::read_record(&d.join("plant.csv")).unwrap();
    let before = cstrctl::runtime::plant::read_record(&d.join("plant.csv.1")).unwrap();
    assert!(
        !now.is_empty() && now.len() == before.len(),
        "{} and {} rows",
        now.len(),
        before.len()
    );
    assert!(d.join("plant.json.1").exists());
    // Killed while running: every row whole.
    let cfg = plant_config(d, "127.0.0.1:9", json!({}));
    let mut p = spawn(&["plant", "--config", cfg.to_str().unwrap()], &d.join("plant.log"));
    wait_for_log(&d.join("plant.log"), "plant running");
    let t0 = Instant::now();
    while std::fs::metadata(d.join("plant.csv")).map_or(0, |m| m.len()) < 40_000 {
        assert!(t0.elapsed() < Duration::from_secs(20), "the record does not grow");
        std::thread::sleep(Duration::from_millis(5));
    }
    p.0.kill().unwrap();
    p.0.wait().unwrap();
    let bytes = std::fs::read(d.join("plant.csv")).unwrap();
    assert_eq!(bytes.last(), Some(&b'\n'), "the last row is whole");
    let rows = cstrctl::runtime::plant::read_record(&d.join("plant.csv")).unwrap();
    assert_eq!(rows.len() + 1, bytes.iter().filter(|&&b| b == b'\n').count(), "header + rows");
    // A torn row (a kill of an older build, a full disk) is left out by the reader.
    let torn = d.join("torn.csv");
    std::fs::write(&torn, [&bytes[..], b"12.3,4.5e-7,46"].concat()).unwrap();
    assert_eq!(cstrctl::runtime::plant::read_record(&torn).unwrap().len(), rows.len());
}

/// Point 8, the plant's log: it said when it entered its fail-safe, never when it left it.
#[test]
#[ignore = "full tier: a plant through its fail-safe and back"]
fn the_plant_logs_leaving_its_fail_safe() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ctrl = UdpSocket::bind("127.0.0.1:0").unwrap();
    ctrl.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let cfg = plant_config(
        d,
        &ctrl.local_addr().unwrap().to_string(),
        json!({ "command_timeout_ms": 100, "time_scale": 10.0 }),
    );
    let log = d.join("plant.log");
    let _p = spawn(&["plant", "--config", cfg.to_str().unwrap()], &log);
    let mut buf = [0u8; 128];
    let mut seq = 0;
    // Answer the plant's samples (its `reply_to` anchors a new session after the timeout).
    let mut answer = |n: usize| {
        for _ in 0..n {
            let t0 = Instant::now();
            let (len, from) = loop {
                if let Ok(r) = ctrl.recv_from(&mut buf) {
                    break r;
                }
                assert!(t0.elapsed() < Duration::from_secs(20), "no sample from the plant");
            };
            let s = protocol::decode_sample(&buf[..len], None).unwrap();
            seq += 1;
            let c =
                protocol::Command { seq, reply_to: s.seq, u_cal_cm2_s_k: 5e-4, mode: Mode::Normal };
            let mut out = [0u8; protocol::MAX_DATAGRAM];
            let n = protocol::encode_command(&c, None, &mut out);
            ctrl.send_to(&out[..n], from).unwrap();
        }
    };
    answer(5);
    wait_for_log(&log, "no command within the timeout: plant at its fail-safe U");
    answer(2);
    wait_for_log(&log, "plant leaves its fail-safe U");
}
