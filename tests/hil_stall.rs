//! A real controller process stopped (SIGSTOP) for 50 ms in the middle of a HIL run, with
//! the shipped filter settings: it wakes to ~50 queued samples, takes them in order with the
//! U the plant really had, answers the newest, and the estimate and the loop recover. The
//! same in simulated time, exactly: tests/closed_loop.rs and tests/robust.rs.

use std::path::Path;
use std::time::Duration;

use cstrctl::hil::{spawn_with_fd, terminate};
use cstrctl::net::bind_loopback_inheritable;
use serde_json::{Value, json};

const EXE: &str = env!("CARGO_BIN_EXE_cstrctl");

fn shipped_filter() -> Value {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/config/controller.json");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
    v["filter"].clone()
}

/// (t_s, temperature_k) of the plant's record.
fn temperatures(path: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap();
    let (t, temp) = (col("t_s"), col("temperature_k"));
    lines
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            (v[t].parse().unwrap(), v[temp].parse().unwrap())
        })
        .collect()
}

#[test]
fn a_controller_stopped_for_50_ms_catches_up_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    let plant_cfg = json!({
        "listen": "fd:3", "controller": ctrl_addr.to_string(), "time_scale": 100,
        "duration_s": 600, "command_timeout_ms": 200,
        "record_path": d.join("plant.csv"), "summary_path": d.join("plant.json"),
    });
    std::fs::write(d.join("plant.json.cfg"), plant_cfg.to_string()).unwrap();
    let ctrl_cfg = json!({
        "listen": "fd:3", "plant": plant_addr.to_string(), "period_us": 1000,
        "sample_timeout_ms": 200, "filter": shipped_filter(),
        "stats_path": d.join("stats.json"), "stats_interval_s": 1,
        "telemetry_path": d.join("telemetry.csv"),
    });
    std::fs::write(d.join("controller.json"), ctrl_cfg.to_string()).unwrap();
    let mut ctrl = spawn_with_fd(
        Path::new(EXE),
        &["controller", "--config", d.join("controller.json").to_str().unwrap()],
        &ctrl_fd,
        &d.join("controller.log"),
    )
    .unwrap();
    let mut plant = spawn_with_fd(
        Path::new(EXE),
        &["plant", "--config", d.join("plant.json.cfg").to_str().unwrap()],
        &plant_fd,
        &d.join("plant.log"),
    )
    .unwrap();
    // About 300 s of plant time in: stop the controller for 50 ms (5 s of plant time).
    std::thread::sleep(Duration::from_secs(3));
    // SAFETY: signals to our own child.
    unsafe { libc::kill(ctrl.id() as i32, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(50));
    unsafe { libc::kill(ctrl.id() as i32, libc::SIGCONT) };
    let st = plant.wait().unwrap();
    assert!(st.success(), "{}", std::fs::read_to_string(d.join("plant.log")).unwrap());
    let st = terminate(&mut ctrl, Duration::from_secs(10)).unwrap();
    let log = std::fs::read_to_string(d.join("controller.log")).unwrap_or_default();
    assert!(st.success(), "controller failed: {log}");
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("stats.json")).unwrap()).unwrap();
    let n = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k}: {s}"));
    // The stop is seen: ≥ 30 starts missed and one tick that took ≥ 30 samples (50 of them at
    // 1 per ms, less what signal delivery and this loaded machine take off the 50 ms).
    assert!(n("missed_cycles") >= 30.0, "{s}");
    assert!(n("max_samples_per_tick") >= 30.0, "{s}");
    assert!(n("catch_up_ticks") >= 1.0, "{s}");
    assert_eq!(n("filter_failures"), 0.0, "{s}");
    // And the loop recovers: the last 100 s of plant time within 1 K of T^d.
    let rec = temperatures(&d.join("plant.csv"));
    let tail: Vec<f64> = rec.iter().filter(|r| r.0 > 500.0).map(|r| (r.1 - 460.91).abs()).collect();
    assert!(tail.len() > 900, "{} samples after 500 s", tail.len());
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    assert!(mean < 1.0, "final mean |T − T^d| {mean} K; controller log: {log}");
}
