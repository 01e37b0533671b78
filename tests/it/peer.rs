//! An independent peer: tests/peer/plant.py, a plant written from docs/PROTOCOL.md alone
//! (Python's standard library), speaks version 2 with the controller daemon, authenticated.
//! Outcomes only: the wait is a bound for a hang, no timing is asserted.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::{Value, json};

use crate::support::{EXE, KEY_HEX, beside, cannot_run, repo_file};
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
