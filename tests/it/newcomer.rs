//! What a new user meets: the daemons say in words what is wrong — a key on one
//! side only, no plant, a sample timeout shorter than the samples' period — invent no
//! estimate before the first sample, print no NaN, and check-config refuses contradictions
//! with the fields named. Outcomes only: every wait below is a bound for something to have
//! happened at all, never a timing asserted.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use cstrctl::runtime::controller::ControllerSetup;
use cstrctl::runtime::net::bind_loopback_inheritable;
use serde_json::{Value, json};

use crate::support::{Daemon, EXE, KEY_HEX, beside, serial, write_json};

fn write_key(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join("cstrctl.key");
    std::fs::write(&p, format!("{KEY_HEX}\n")).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
    p
}

/// Wait (at most `limit`, a bound for a hang, not a timing) until `log` has a line with
/// `what`; the log's text.
fn wait_for(log: &Path, what: &str, limit: Duration) -> String {
    let t0 = Instant::now();
    loop {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        if text.contains(what) || t0.elapsed() > limit {
            return text;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn lines_with<'a>(text: &'a str, what: &str) -> Vec<&'a str> {
    text.lines().filter(|l| l.contains(what)).collect()
}

#[test]
#[ignore = "full tier: two daemons' warnings over a few stats intervals"]
fn a_key_on_one_side_only_is_said_once_at_warning_on_both_sides() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    let plant_cfg = write_json(
        &d.join("plant.json"),
        &json!({ "listen": "fd:3", "controller": ctrl_addr.to_string(), "time_scale": 10,
                 "key_file": write_key(d) }),
    );
    let ctrl_cfg = write_json(
        &d.join("controller.json"),
        &json!({ "listen": "fd:3", "plant": plant_addr.to_string(), "stats_interval_s": 0.3 }),
    );
    let (plant_log, ctrl_log) = (d.join("plant.log"), d.join("controller.log"));
    let ctrl = Daemon::start("controller", &ctrl_cfg, &ctrl_fd, &ctrl_log);
    let plant = Daemon::start("plant", &plant_cfg, &plant_fd, &plant_log);
    let says_ctrl = "the plant sends authenticated samples but no key is configured here \
                     (key_file / credential cstrctl.key)";
    let says_plant = "commands arrive without a tag but a key is configured here";
    wait_for(&ctrl_log, says_ctrl, Duration::from_secs(20));
    wait_for(&plant_log, says_plant, Duration::from_secs(20));
    // Several more stats intervals: still said once.
    std::thread::sleep(Duration::from_secs(1));
    plant.stop();
    ctrl.stop();
    for (log, says) in [(&ctrl_log, says_ctrl), (&plant_log, says_plant)] {
        let text = std::fs::read_to_string(log).unwrap();
        let l = lines_with(&text, says);
        assert_eq!(l.len(), 1, "{}: said once:\n{text}", log.display());
        assert!(l[0].contains("WARN"), "{}: at warning: {}", log.display(), l[0]);
    }
}

#[test]
#[ignore = "full tier: a controller without a plant for 5 s"]
fn a_controller_without_a_plant_says_so_and_invents_no_estimate() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The plant's address is bound (so nothing else answers there) and silent.
    let (_plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, _) = bind_loopback_inheritable().unwrap();
    let stats = d.join("stats.json");
    let ctrl_cfg = write_json(
        &d.join("controller.json"),
        &json!({ "listen": "fd:3", "plant": plant_addr.to_string(), "stats_interval_s": 0.5,
                 "stats_path": stats }),
    );
    let log = d.join("controller.log");
    // systemd's notification socket, played by the test: the STATUS= lines.
    let notify_path = d.join("notify");
    let notify = std::os::unix::net::UnixDatagram::bind(&notify_path).unwrap();
    notify.set_nonblocking(true).unwrap();
    let args = ["controller", "--config", ctrl_cfg.to_str().unwrap()];
    let env = [("NOTIFY_SOCKET", notify_path.to_str().unwrap())];
    let ctrl = Daemon(
        cstrctl::hil::spawn_with_fd_env(Path::new(EXE), &args, &ctrl_fd, &log, &env).unwrap(),
    );
    let says = format!("no sample from {plant_addr} for 5 s (none since start)");
    wait_for(&log, &says, Duration::from_secs(30));
    ctrl.stop();
    let mut status = Vec::new();
    let mut buf = [0u8; 4096];
    while let Ok(n) = notify.recv(&mut buf) {
        let m = String::from_utf8_lossy(&buf[..n]).into_owned();
        status.extend(m.lines().filter_map(|l| l.strip_prefix("STATUS=")).map(String::from));
    }
    let no_sample = format!("T̂ none yet: no sample from {plant_addr} for ");
    assert!(status.iter().any(|l| l.contains(&no_sample)), "STATUS= lines: {status:?}");
    assert!(status.iter().all(|l| !l.contains("460.9") && !l.contains("NaN")), "{status:?}");
    let text = std::fs::read_to_string(&log).unwrap();
    let l = lines_with(&text, &says);
    assert_eq!(l.len(), 1, "rate-limited: once in the first minute:\n{text}");
    assert!(l[0].contains("WARN"), "{}", l[0]);
    // The periodic line shows the estimate as unknown, not the filter's prior (T^d).
    let stats_lines = lines_with(&text, "changes of U ");
    assert!(!stats_lines.is_empty(), "no periodic line:\n{text}");
    for l in &stats_lines {
        assert!(l.contains(&format!("T̂ — (no sample yet from {plant_addr})")), "{l}");
        assert!(l.contains("rate: none yet"), "{l}");
    }
    assert!(!text.contains("NaN"), "NaN in the log:\n{text}");
    assert!(!text.contains("temperature_hat_k"), "an estimate logged:\n{text}");
    // The structured stats event (every counter, 14-digit floats) is the journal's; not here.
    assert!(!text.contains("loop stats") && !text.contains("wakeup_p999_us"), "{text}");
    let r = std::fs::read_to_string(&stats)
        .unwrap_or_else(|e| panic!("{}: {e}; the log:\n{text}", stats.display()));
    let r: Value = serde_json::from_str(&r).unwrap();
    assert_eq!(r["samples_ok"], 0, "{r}");
    assert_eq!(r["law"]["u_changes_per_minute"], Value::Null, "{r}");
}

#[test]
#[ignore = "full tier: two daemons' warnings"]
fn a_sample_timeout_under_the_samples_period_is_said_and_the_plant_reports_periodically() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    // Real time: a sample every 100 ms, against a 50 ms timeout.
    let plant_cfg = write_json(
        &d.join("plant.json"),
        &json!({ "listen": "fd:3", "controller": ctrl_addr.to_string(), "stats_interval_s": 0.3 }),
    );
    let ctrl_cfg = write_json(
        &d.join("controller.json"),
        &json!({ "listen": "fd:3", "plant": plant_addr.to_string(), "sample_timeout_ms": 50 }),
    );
    let (plant_log, ctrl_log) = (d.join("plant.log"), d.join("controller.log"));
    let ctrl = Daemon::start("controller", &ctrl_cfg, &ctrl_fd, &ctrl_log);
    let plant = Daemon::start("plant", &plant_cfg, &plant_fd, &plant_log);
    let says = "longer than sample_timeout_ms = 50: the loop goes fail-safe between samples";
    wait_for(&ctrl_log, says, Duration::from_secs(20));
    let plant_text = wait_for(&plant_log, "plant t ", Duration::from_secs(20));
    plant.stop();
    ctrl.stop();
    let text = std::fs::read_to_string(&ctrl_log).unwrap();
    assert_eq!(lines_with(&text, says).len(), 1, "{text}");
    let l = lines_with(&plant_text, "plant t ");
    assert!(!l.is_empty() && l[0].contains("K, c ") && l[0].contains("commands "), "{plant_text}");
    // Rounded: no float noise such as 41.900000000000006.
    for l in l {
        assert!(!l.contains("0000000"), "{l}");
    }
}

fn check_config(path: &Path) -> (bool, String) {
    let out = Command::new(EXE).args(["check-config", path.to_str().unwrap()]).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn a_missing_file_is_worded_alike_by_check_config_and_the_daemons() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.json");
    let (ok, cc) = check_config(&missing);
    assert!(!ok);
    let out = Command::new(EXE)
        .args(["controller", "--config", missing.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let ctrl = String::from_utf8_lossy(&out.stderr).into_owned();
    let want = format!("{}: cannot read: No such file or directory", missing.display());
    assert!(cc.contains(&want), "check-config: {cc}");
    assert!(ctrl.contains(&want), "controller: {ctrl}");
}

#[test]
fn a_doubled_comma_is_named_by_check_config() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.json");
    std::fs::write(
        &p,
        "{\n  \"listen\": \"127.0.0.1:9100\",\n  \"plant\": \"127.0.0.1:9101\",\n  \"period_us\": 1000,,\n  \"mode\": \"filtered\"\n}\n",
    )
    .unwrap();
    let (ok, err) = check_config(&p);
    assert!(!ok);
    assert!(err.contains("unexpected ',' at line 4 column 21"), "{err}");
}

/// Issue 34, point 4: an unknown key in the shipped config (a unit left off a name) printed
/// every top-level field, cut at 613 bytes mid-name, and lost its line and column. Now: the
/// line and column, the name meant, and where the fields are documented (a section of
/// docs/CONFIG.md that exists).
#[test]
fn an_unknown_key_is_named_with_its_line_the_name_meant_and_where_the_fields_are() {
    let dir = tempfile::tempdir().unwrap();
    let shipped =
        std::fs::read_to_string(crate::support::repo_file("config/controller.json")).unwrap();
    assert!(shipped.contains("\"sample_timeout_ms\""), "the shipped config sets it");
    let line = shipped.lines().position(|l| l.contains("\"sample_timeout_ms\"")).unwrap() + 1;
    let p = dir.path().join("controller.json");
    std::fs::write(&p, shipped.replace("\"sample_timeout_ms\"", "\"sample_timeout\"")).unwrap();
    let (ok, err) = check_config(&p);
    assert!(!ok);
    let err = err.trim();
    assert!(
        err.contains(&format!("unknown field `sample_timeout` at line {line} column ")),
        "{err}"
    );
    assert!(err.contains("did you mean `sample_timeout_ms`?"), "{err}");
    assert!(err.contains("docs/CONFIG.md, \"Controller config\""), "{err}");
    assert!(!err.contains('…') && err.len() < 300, "{} bytes: {err}", err.len());
    // In a section: its own heading in docs/CONFIG.md.
    let doc = std::fs::read_to_string(crate::support::repo_file("docs/CONFIG.md")).unwrap();
    assert!(doc.contains("\n## Controller config\n"));
    std::fs::write(
        &p,
        shipped.replacen("{", "{\n  \"control_socket\": { \"max_conections\": 4 },", 1),
    )
    .unwrap();
    let (_, err) = check_config(&p);
    assert!(err.contains("unknown field `max_conections` at line 2 column "), "{err}");
    assert!(err.contains("did you mean `max_connections`?"), "{err}");
    assert!(err.contains("docs/CONFIG.md, section `control_socket`"), "{err}");
    assert!(doc.contains("\n### `control_socket`\n"));
}

fn controller_errors(extra: Value) -> String {
    let mut v = json!({ "listen": "127.0.0.1:9100", "plant": "127.0.0.1:9101" });
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    ControllerSetup::parse("c.json", &v.to_string())
        .map_or_else(|e| e.to_string(), |_| String::new())
}

#[test]
fn check_config_refuses_contradictions_naming_the_fields() {
    // listen is the plant's own address.
    let e = controller_errors(json!({ "listen": "127.0.0.1:9101" }));
    assert!(
        e.contains("field `listen` = 127.0.0.1:9101: allowed: an address other than `plant`'s"),
        "{e}"
    );
    // A timeout under one tick of a 100 ms loop.
    let e = controller_errors(json!({ "period_us": 100_000, "sample_timeout_ms": 50 }));
    assert!(
        e.contains(
            "field `sample_timeout_ms` = 50: allowed: at least one tick, period_us = 100000 µs"
        ),
        "{e}"
    );
    // The shipped and the default timing pass.
    assert_eq!(controller_errors(json!({ "period_us": 100_000, "sample_timeout_ms": 100 })), "");
    assert_eq!(controller_errors(json!({})), "");
    // The plant alike: listen is the controller's address.
    let p = cstrctl::runtime::plant::PlantConfig::parse(
        "p.json",
        r#"{"listen": "127.0.0.1:9100", "controller": "127.0.0.1:9100"}"#,
    )
    .unwrap();
    let e = p.validate("p.json").unwrap_err().to_string();
    assert!(
        e.contains(
            "field `listen` = 127.0.0.1:9100: allowed: an address other than `controller`'s"
        ),
        "{e}"
    );
}

/// The shipped configs, their ports our own (`fd:3` and the peer's), their outputs under `d`,
/// their HTTP endpoints off: (plant config, controller config, plant socket, controller
/// socket).
fn shipped_pair(d: &Path) -> (PathBuf, PathBuf, std::os::fd::OwnedFd, std::os::fd::OwnedFd) {
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    let mut p = crate::support::repo_json("config/plant.json");
    let mut c = crate::support::shipped_controller();
    for (k, v) in [
        ("listen", json!("fd:3")),
        ("controller", json!(ctrl_addr.to_string())),
        ("record_path", json!(d.join("plant.csv"))),
        ("summary_path", json!(d.join("plant-summary.json"))),
        ("http", json!({ "listen": null })),
        ("log", json!({ "target": "stderr" })),
    ] {
        p[k] = v;
    }
    for (k, v) in [
        ("listen", json!("fd:3")),
        ("plant", json!(plant_addr.to_string())),
        ("stats_path", json!(d.join("stats.json"))),
        ("http", json!({ "listen": null })),
        ("log", json!({ "target": "stderr" })),
        ("control_socket", json!({ "path": d.join("control.sock") })),
    ] {
        c[k] = v;
    }
    c["recorder"]["dir"] = json!(d.join("recordings"));
    let pc = write_json(&d.join("plant.json"), &p);
    let cc = write_json(&d.join("controller.json"), &c);
    (pc, cc, plant_fd, ctrl_fd)
}

/// Issue 34, point 4: started as README says — the plant first, the controller after it (here
/// 1.5 s: past the plant's 1 s command timeout) — each daemon warned at every start: the plant
/// `no command within the timeout`, the controller `fail-safe until the first valid sample`
/// and `the plant reports it applies its own U (fail-safe)`. A warning seen at every start is
/// one an operator learns to ignore: the start-up is a normal state now, said at info. The
/// warnings left are choices of the config, not states: the link has no key, and a controller
/// run by hand keeps no state file.
#[test]
#[ignore = "full tier: two daemons started one after the other, their first stats"]
fn a_normal_start_plant_first_warns_of_nothing_but_the_missing_key() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (pc, cc, plant_fd, ctrl_fd) = shipped_pair(d);
    let (plant_log, ctrl_log) = (d.join("plant.log"), d.join("controller.log"));
    let plant = Daemon::start("plant", &pc, &plant_fd, &plant_log);
    wait_for(&plant_log, "no command yet from the controller", Duration::from_secs(20));
    std::thread::sleep(Duration::from_millis(500));
    let ctrl = Daemon::start("controller", &cc, &ctrl_fd, &ctrl_log);
    let text = wait_for(&plant_log, "the controller's first command", Duration::from_secs(20));
    assert!(text.contains("the controller's first command"), "{text}");
    wait_for(&ctrl_log, "the plant reports mode commanded", Duration::from_secs(20));
    ctrl.stop();
    plant.stop();
    for log in [&plant_log, &ctrl_log] {
        let text = std::fs::read_to_string(log).unwrap();
        let warned: Vec<&str> = text
            .lines()
            .filter(|l| l.contains(" WARN ") || l.contains(" ERROR "))
            .filter(|l| !l.contains("no key configured"))
            // Issue 32's: a controller run by hand without state_path forgets its trips at a
            // restart. A choice of the config, as the key is, not a state of the start.
            .filter(|l| !l.contains("no state file (no state_path"))
            .collect();
        assert!(warned.is_empty(), "{}: warned at a normal start: {warned:#?}", log.display());
        assert_eq!(lines_with(&text, "no key configured").len(), 1, "{text}");
    }
    assert_eq!(lines_with(&std::fs::read_to_string(&ctrl_log).unwrap(), "no state file").len(), 1);
    let ctl_text = std::fs::read_to_string(&ctrl_log).unwrap();
    for says in [
        "waiting for the first sample from",
        "the plant applies its own U (fail-safe) until this controller's commands reach it",
    ] {
        assert_eq!(lines_with(&ctl_text, says).len(), 1, "{says}:\n{ctl_text}");
    }
}

/// And the fault a start can have: the controller does not come. The plant says so at
/// warning after 5 s, as the controller says of a plant that does not come.
#[test]
#[ignore = "full tier: a plant alone for more than 5 s"]
fn a_plant_whose_controller_does_not_come_says_so_at_warning() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (pc, _, plant_fd, _ctrl_fd) = shipped_pair(d);
    let log = d.join("plant.log");
    let plant = Daemon::start("plant", &pc, &plant_fd, &log);
    let text = wait_for(&log, "(none since start)", Duration::from_secs(30));
    plant.stop();
    let l = lines_with(&text, "for 5 s (none since start)");
    assert_eq!(l.len(), 1, "{text}");
    assert!(l[0].contains(" WARN ") && l[0].contains("no command from 127.0.0.1:"), "{}", l[0]);
}
