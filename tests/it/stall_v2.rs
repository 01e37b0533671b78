//! Issue 23's HIL must-hold: the controller stopped (SIGSTOP) for 30, 50, 100, 300 ms and 2 s
//! at about 300 s of plant time, both processes on protocol version 2. In every run the loop
//! is settled again (|T − T^d| below the settling band from then on) by 400 s, and no
//! covariance restart is counted or logged: under version 2 the filter integrates the U the
//! plant reports, its fail-safe included. Bounds are on the plant's temperature, never on
//! wall-clock timing.

use std::path::Path;
use std::time::Duration;

use crate::support::{EXE, T_DESIRED_K, serial, shipped_filter};
use cstrctl::core::plant::PlantMode;
use cstrctl::hil::{spawn_with_fd, terminate};
use cstrctl::offline::metrics::SETTLING_BAND_K;
use cstrctl::runtime::net::bind_loopback_inheritable;
use serde_json::{Value, json};

/// The plant's command timeout (wall), ms: `cstrctl hil`'s default. The 300 ms and 2 s stops
/// pass it, so the plant goes to its own fail-safe U and says so in the read-back; the shorter
/// ones do not.
const COMMAND_TIMEOUT_MS: u64 = 200;

/// Plant seconds per wall second: slower than the other HIL tests' `HIL_TIME_SCALE` (25). At
/// ×25 a scheduling delay of 60 ms of either process on a busy machine holds U at a bound for
/// 1.5 s of plant time, which moves T by 1 K (0.6 K/s at a bound) and reads as not settled
/// long after the stop (CI saw it at 465 s). At ×5 that takes a 300 ms delay, past the
/// plant's command timeout, which would show as a second plant timeout.
const TIME_SCALE: f64 = 5.0;

/// Plant time of the stop and the end of the run, s.
const STOP_AT_S: f64 = 300.0;
const SETTLED_BY_S: f64 = 400.0;
const DURATION_S: f64 = 500.0;

/// What one run gave.
struct Outcome {
    stop_ms: u64,
    /// Mean |T − T^d| over the last 100 s, K.
    final_error_k: f64,
    /// Plant time after which |T − T^d| stays below the band (None: never).
    settled_at_s: Option<f64>,
    stats: Value,
    plant: Value,
    fail_safe_rows: usize,
    command_gap_logged: bool,
    /// T, the U applied and the plant's mode every 5 s of plant time from 5 s before the
    /// stop, and the controller's lines after it: what a failure's message shows.
    trace: String,
    dir: tempfile::TempDir,
}

fn run_case(stop_ms: u64) -> Outcome {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    // The plant's fail-safe U is U^d (the open-loop steady state at T^d), not maximum cooling:
    // maximum cooling held for tens of seconds of plant time quenches this reactor past
    // re-ignition (hil.rs, the killed controller's test), which no controller can undo, and the
    // stop should be tested at any time scale. What is tested is that the filter sees the
    // change of U.
    let plant_cfg = json!({
        "listen": "fd:3", "controller": ctrl_addr.to_string(), "time_scale": TIME_SCALE,
        "duration_s": DURATION_S, "command_timeout_ms": COMMAND_TIMEOUT_MS,
        "fail_safe_u_cal_cm2_s_k": 5e-4, "protocol": { "version": 2 },
        "record_path": d.join("plant.csv"), "summary_path": d.join("plant.json"),
    });
    std::fs::write(d.join("plant-config.json"), plant_cfg.to_string()).unwrap();
    let ctl_cfg = json!({
        "listen": "fd:3", "plant": plant_addr.to_string(),
        "period_us": (0.1 / TIME_SCALE * 1e6) as u64,
        "sample_timeout_ms": 200, "plant_command_timeout_ms": COMMAND_TIMEOUT_MS,
        "protocol": { "version": 2 }, "filter": shipped_filter(),
        "stats_path": d.join("stats.json"), "stats_interval_s": 1.0,
    });
    std::fs::write(d.join("controller.json"), ctl_cfg.to_string()).unwrap();
    let mut ctrl = spawn_with_fd(
        Path::new(EXE),
        &["controller", "--config", d.join("controller.json").to_str().unwrap()],
        &ctrl_fd,
        &d.join("controller.log"),
    )
    .unwrap();
    let mut plant = spawn_with_fd(
        Path::new(EXE),
        &["plant", "--config", d.join("plant-config.json").to_str().unwrap()],
        &plant_fd,
        &d.join("plant.log"),
    )
    .unwrap();
    std::thread::sleep(Duration::from_secs_f64(STOP_AT_S / TIME_SCALE));
    let pid = ctrl.id() as libc::pid_t;
    // SAFETY: signals to our own child.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(stop_ms));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let st = plant.wait().unwrap();
    assert!(st.success(), "{}", std::fs::read_to_string(d.join("plant.log")).unwrap());
    let st = terminate(&mut ctrl, Duration::from_secs(10)).unwrap();
    let log = std::fs::read_to_string(d.join("controller.log")).unwrap_or_default();
    assert!(st.success(), "controller ({stop_ms} ms stop) failed: {log}");
    let read = |name: &str| -> Value {
        serde_json::from_str(&std::fs::read_to_string(d.join(name)).unwrap()).unwrap()
    };
    let (stats, plant) = (read("stats.json"), read("plant.json"));
    let rec = cstrctl::runtime::plant::read_record(&d.join("plant.csv")).unwrap();
    let fail_safe_rows = rec.iter().filter(|r| r.plant_mode == PlantMode::TimedOut).count();
    let err = |r: &cstrctl::runtime::plant::RecordRow| (r.temperature_k - T_DESIRED_K).abs();
    let t_end = rec.last().map_or(0.0, |r| r.t_s);
    let last: Vec<f64> = rec.iter().filter(|r| r.t_s >= t_end - 100.0).map(err).collect();
    let final_error_k = last.iter().sum::<f64>() / last.len().max(1) as f64;
    // The settling time as `cstrctl hil` defines it (offline::metrics), over the run from
    // the stop on: the first sample after the last one outside the band.
    let after: Vec<_> = rec.iter().filter(|r| r.t_s >= STOP_AT_S).collect();
    let settled_at_s = match after.iter().rposition(|r| err(r) >= SETTLING_BAND_K) {
        None => after.first().map(|r| r.t_s),
        Some(i) => after.get(i + 1).map(|r| r.t_s),
    };
    let command_gap_logged =
        log.lines().any(|l| l.contains("filter_event") && l.contains("command_gap"));
    let mut trace: String = rec
        .iter()
        .filter(|r| r.t_s >= STOP_AT_S - 5.0 && (r.t_s * 10.0).round() as u64 % 50 == 0)
        .map(|r| {
            format!(
                "{:.0}s {:.2}K {:.1e} {:?}; ",
                r.t_s, r.temperature_k, r.u_cal_cm2_s_k, r.plant_mode
            )
        })
        .collect();
    let human = log.lines().filter(|l| l.contains("cstrctl::human") || l.contains("WARN"));
    trace.extend(human.skip(10).map(|l| format!("\n{}", l.chars().take(260).collect::<String>())));
    Outcome {
        stop_ms,
        final_error_k,
        settled_at_s,
        stats,
        plant,
        fail_safe_rows,
        command_gap_logged,
        trace,
        dir,
    }
}

#[test]
fn a_stopped_version_2_controller_settles_again_without_a_covariance_restart() {
    let _serial = serial();
    // In parallel: five pairs of processes for 100 s of wall time rather than 500 s.
    let runs: Vec<_> = [30u64, 50, 100, 300, 2000]
        .into_iter()
        .map(|ms| std::thread::spawn(move || run_case(ms)))
        .collect();
    let outcomes: Vec<Outcome> = runs.into_iter().map(|h| h.join().unwrap()).collect();
    for o in &outcomes {
        eprintln!(
            "stop {} ms: final |T − T^d| {:.3} K, settled at {:?} s, plant timeouts {}, \
             fail-safe rows {}, plant mode changes {}, command gaps {}",
            o.stop_ms,
            o.final_error_k,
            o.settled_at_s,
            o.plant["timeouts"],
            o.fail_safe_rows,
            o.stats["plant_mode_changes"],
            o.stats["command_gaps"]
        );
    }
    let mut failures = Vec::new();
    for o in &outcomes {
        let (ms, s) = (o.stop_ms, &o.stats);
        let mut why = Vec::new();
        if o.final_error_k > SETTLING_BAND_K {
            why.push(format!("final |T − T^d| {:.3} K", o.final_error_k));
        }
        if o.settled_at_s.is_none_or(|t| t > SETTLED_BY_S) {
            why.push(format!("settled at {:?} s", o.settled_at_s));
        }
        if s["command_gaps"] != 0 || o.command_gap_logged {
            why.push(format!("a covariance restart: command_gaps {}", s["command_gaps"]));
        }
        if s["peer_version"] != 2 || s["readback_samples"].as_u64().unwrap_or(0) == 0 {
            why.push(format!("no version-2 read-back: {s}"));
        }
        // A stop past the plant's timeout lasts at least that long: the plant went to its
        // fail-safe and the controller heard it (commanded → fail-safe → commanded).
        if ms > COMMAND_TIMEOUT_MS {
            let changes = s["plant_mode_changes"].as_u64().unwrap_or(0);
            if o.plant["timeouts"].as_u64().unwrap_or(0) == 0 || o.fail_safe_rows == 0 {
                why.push(format!("the plant never went fail-safe: {}", o.plant));
            }
            if changes < 3 {
                why.push(format!("plant mode changes {changes}"));
            }
        }
        if !why.is_empty() {
            failures.push((ms, why));
        }
    }
    if let Some((ms, _)) = failures.first() {
        let o = outcomes.into_iter().find(|o| o.stop_ms == *ms).unwrap();
        let msg = format!("{failures:?}\nthe {ms} ms run: {}\n{}", o.stats, o.trace);
        crate::support::fail_keeping(o.dir, &msg);
    }
}
