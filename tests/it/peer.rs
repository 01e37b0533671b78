//! Independent peers, written from docs/PROTOCOL.md alone (Python's standard library):
//! tests/peer/plant.py, a plant that speaks version 2 with the controller daemon,
//! authenticated; tests/peer/controller_v1.py, a version-1 controller that only replies, with
//! the shipped plant on `auto`. Outcomes only: the waits are bounds for a hang, no timing is
//! asserted.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::{Value, json};

use crate::support::{EXE, KEY_HEX, beside, cannot_run, repo_file, serial};
use cstrctl::hil::terminate;
use cstrctl::runtime::net::bind_loopback_inheritable;

fn python3() -> Option<&'static str> {
    let ok = Command::new("python3").arg("--version").output().is_ok_and(|o| o.status.success());
    ok.then_some("python3")
}

#[test]
fn a_plant_written_from_the_protocol_document_speaks_version_2_with_the_controller() {
    let test =
        "peer::a_plant_written_from_the_protocol_document_speaks_version_2_with_the_controller";
    let Some(py) = python3() else {
        if cannot_run(test, "python3 is not installed") {
            return;
        }
        unreachable!()
    };
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The plant's port: bound here to find a free one, then handed to Python by number.
    let plant_addr = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    let key = d.join("k.key");
    std::fs::write(&key, KEY_HEX).unwrap();
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
    }
    let stats = d.join("stats.json");
    let cfg = d.join("controller.json");
    let c = json!({
        "listen": "fd:3", "plant": plant_addr.to_string(), "key_file": key,
        "protocol": { "version": 2 }, "plant_fail_safe_after_ms": 150,
        "plant_command_timeout_ms": 200, "sample_timeout_ms": 500,
        "stats_path": stats, "log": { "target": "stderr" },
    });
    std::fs::write(&cfg, c.to_string()).unwrap();
    let log = d.join("controller.log");
    let args = ["controller", "--config", cfg.to_str().unwrap()];
    let mut ctrl = cstrctl::hil::spawn_with_fd(Path::new(EXE), &args, &ctrl_fd, &log).unwrap();
    // 300 samples, one every 10 ms of wall time (×10).
    let out = Command::new(py)
        .arg(repo_file("tests/peer/plant.py"))
        .args(["--listen", &plant_addr.to_string(), "--controller", &ctrl_addr.to_string()])
        .args(["--key-hex", KEY_HEX, "--samples", "300", "--period-ms", "10"])
        .stderr(Stdio::inherit())
        .output()
        .unwrap();
    terminate(&mut ctrl, Duration::from_secs(10)).unwrap();
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(out.status.success(), "the Python plant failed; controller log:\n{text}");
    let peer: Value = serde_json::from_slice(&out.stdout).unwrap();
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    // The controller took the peer's samples: all of them but what came before it was up.
    // (Its temperature is not the reactor's: the filter's innovation gate may refuse some;
    // nothing is refused on the wire.)
    let ok = report["samples_ok"].as_u64().unwrap();
    let by_reason = report["rejected_by_reason"].as_object().unwrap();
    let gated = by_reason.get("innovation").and_then(Value::as_u64).unwrap_or(0);
    assert!(ok + gated >= 250, "{ok} of 300 samples accepted: {report}\n{text}");
    for (reason, n) in by_reason {
        assert!(reason == "innovation" || n == 0, "{n} refused as {reason}: {report}");
    }
    assert!(text.contains("the plant speaks protocol version 2"), "{text}");
    assert!(text.contains("the plant reports mode commanded"), "{text}");
    assert!(!text.contains("actuator fault"), "{text}");
    // And the peer took the controller's version-2 commands, authenticated, none refused.
    assert!(peer["commands"].as_u64().unwrap() >= 200, "{peer}");
    assert_eq!(peer["rejected"], json!({}), "{peer}");
    assert!(peer["modes_seen"].as_array().unwrap().contains(&json!(1)), "{peer}");
}

/// Issue 34, point 1: a controller written from the version-1 protocol that only replies to
/// samples (tests/peer/controller_v1.py, standard library only) against the shipped plant on
/// `auto`. The plant sent version 2 until it heard its peer, which never spoke: no command
/// reached it, it went to its fail-safe U and the reactor quenched (110.7 K off). Now the
/// plant sends version 1 as well after `PROBE_AFTER` unanswered samples, hears the answer,
/// settles version 1 and says so; the controller's own law takes the reactor to the set point.
#[test]
#[ignore = "full tier: a Python controller against the plant until the set point"]
fn a_version_1_controller_that_only_replies_reaches_the_set_point_through_an_auto_plant() {
    let test = "peer::a_version_1_controller_that_only_replies_reaches_the_set_point_through_an_auto_plant";
    let Some(py) = python3() else {
        if cannot_run(test, "python3 is not installed") {
            return;
        }
        unreachable!()
    };
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ctl_addr = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    // The shipped plant's settings (protocol "auto", noise model I, command timeout 1 s), at
    // ×25 (the loop tests' scale) for 200 s of plant time, its outputs here and its HTTP endpoint off.
    let mut p = crate::support::repo_json("config/plant.json");
    assert_eq!(p["protocol"]["version"], "auto", "the shipped plant is on auto");
    for (k, v) in [
        ("listen", json!("fd:3")),
        ("controller", json!(ctl_addr.to_string())),
        ("time_scale", json!(crate::support::HIL_TIME_SCALE)),
        ("duration_s", json!(200)),
        ("record_path", json!(d.join("plant.csv"))),
        ("summary_path", json!(d.join("plant-summary.json"))),
        ("http", json!({ "listen": null })),
        ("log", json!({ "target": "stderr" })),
    ] {
        p[k] = v;
    }
    let cfg = crate::support::write_json(&d.join("plant.json"), &p);
    // The controller first: it waits, silent, for a sample.
    let mut ctl = Command::new(py)
        .arg(repo_file("tests/peer/controller_v1.py"))
        .args(["--listen", &ctl_addr.to_string(), "--plant", &plant_addr.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The plant once the controller listens (a loaded host starts Python slowly).
    let mut err = std::io::BufReader::new(ctl.stderr.take().unwrap());
    let mut line = String::new();
    std::io::BufRead::read_line(&mut err, &mut line).unwrap();
    assert!(line.starts_with("listening on"), "{line}");
    let log = d.join("plant.log");
    let plant = crate::support::Daemon::start("plant", &cfg, &plant_fd, &log);
    let out = ctl.wait_with_output().unwrap();
    let mut plant = plant;
    // The plant stops at its duration; the controller after 3 s without a sample.
    for _ in 0..100 {
        if !plant.running() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    plant.stop();
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(out.status.success(), "the Python controller failed; plant log:\n{text}");
    let peer: Value = serde_json::from_slice(&out.stdout).unwrap();
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("plant-summary.json")).unwrap())
            .unwrap();
    // The plant found its peer and said which version it speaks, and how it found it.
    assert!(
        text.contains("the controller speaks protocol version 1 (it answered none of the first"),
        "{text}"
    );
    // Every command was the controller's answer to a sample, and the plant took them all.
    let commands = peer["commands"].as_u64().unwrap();
    assert!(commands >= 1500, "{commands} commands: {peer}\n{text}");
    assert_eq!(summary["commands_rejected_by_reason"], json!({}), "{summary}");
    assert!(summary["commands_ok"].as_u64().unwrap() >= commands - 5, "{summary} {peer}");
    // The controller refused only the plant's version-2 samples (80 bytes: `length` to a
    // version-1 receiver), those sent before the version was settled.
    let refused = peer["rejected"]["length"].as_u64().unwrap_or(0);
    let before = summary["samples_before_peer"].as_u64().unwrap();
    eprintln!("{refused} samples refused as `length`, {before} sent before the peer was known");
    assert!(refused <= before, "{refused} refused, {before} before the peer was known: {peer}");
    assert_eq!(peer["rejected"].as_object().unwrap().len(), usize::from(refused > 0), "{peer}");
    // And the reactor is at the set point: its true temperature, over the last 50 s.
    let points = crate::support::plant_temperatures(&d.join("plant.csv"));
    let (err, n) = crate::support::median_error_k(&points, 150.0, 200.0);
    assert!(n > 400 && err < 3.0, "median |T − T^d| {err} K over {n} samples: {:?}", {
        crate::support::window_means(&points, 10.0)
    });
}
