//! The robust estimator with real processes (the same in simulated time, exactly:
//! tests/it/robust.rs): a controller stopped by SIGSTOP mid-run catches up and recovers; a
//! biased estimate is found by the consistency monitor, which logs it once at warning with the
//! fields an operator filters on. At `support::HIL_TIME_SCALE`, judged by medians (see
//! tests/it/hil.rs).

use std::path::Path;
use std::time::Duration;

use crate::support::{
    EXE, HIL_TIME_SCALE, fail_keeping, held_k, median_error_k, plant_temperatures, shipped_filter,
    window_means,
};
use cstrctl::hil::{spawn_with_fd, terminate};
use cstrctl::runtime::net::bind_loopback_inheritable;
use serde_json::{Value, json};

/// Plant and controller as processes at HIL_TIME_SCALE for `duration_s` of plant time;
/// `during` runs 150 s of plant time in, with the controller's pid. The controller's stats,
/// its log and the plant's record.
fn run_pair(
    d: &Path,
    duration_s: f64,
    plant_extra: Value,
    ctrl_extra: Value,
    during: impl FnOnce(u32),
) -> (Value, String, Vec<(f64, f64)>) {
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    let mut plant_cfg = json!({
        "listen": "fd:3", "controller": ctrl_addr.to_string(), "time_scale": HIL_TIME_SCALE,
        "duration_s": duration_s, "command_timeout_ms": 200,
        "record_path": d.join("plant.csv"), "summary_path": d.join("plant.json"),
    });
    for (k, v) in plant_extra.as_object().unwrap() {
        plant_cfg[k] = v.clone();
    }
    std::fs::write(d.join("plant.json.cfg"), plant_cfg.to_string()).unwrap();
    let mut ctrl_cfg = json!({
        "listen": "fd:3", "plant": plant_addr.to_string(), "period_us": (0.1 / HIL_TIME_SCALE * 1e6) as u64,
        "sample_timeout_ms": 200, "filter": shipped_filter(),
        "stats_path": d.join("stats.json"), "stats_interval_s": 1,
        "telemetry_path": d.join("telemetry.csv"),
    });
    for (k, v) in ctrl_extra.as_object().unwrap() {
        ctrl_cfg[k] = v.clone();
    }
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
    std::thread::sleep(Duration::from_secs_f64(150.0 / HIL_TIME_SCALE));
    during(ctrl.id());
    let st = plant.wait().unwrap();
    assert!(st.success(), "{}", std::fs::read_to_string(d.join("plant.log")).unwrap());
    let st = terminate(&mut ctrl, Duration::from_secs(10)).unwrap();
    let log = std::fs::read_to_string(d.join("controller.log")).unwrap_or_default();
    assert!(st.success(), "controller failed: {log}");
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("stats.json")).unwrap()).unwrap();
    (s, log, plant_temperatures(&d.join("plant.csv")))
}

#[test]
#[ignore = "full tier: 400 s of plant time as two processes, 16 s"]
fn a_stopped_controller_catches_up_and_recovers() {
    let _turn = crate::support::beside();
    let dir = tempfile::tempdir().unwrap();
    // 150 s of plant time in: stop the controller for 150 ms (3.75 s of plant time, 37
    // samples of 4 ms each; under the plant's 200 ms command timeout).
    let (s, log, rec) = run_pair(dir.path(), 400.0, json!({}), json!({}), |pid| {
        // SAFETY: signals to our own child.
        unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
        std::thread::sleep(Duration::from_millis(150));
        unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    });
    let n = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k}: {s}"));
    // The stop is seen: ≥ 25 starts missed and one tick that took ≥ 25 samples (150 ms is
    // 37 samples of 4 ms, less what signal delivery takes off it; a loaded host only adds).
    assert!(n("missed_cycles") >= 25.0, "{s}");
    assert!(n("max_samples_per_tick") >= 25.0, "{s}");
    assert!(n("catch_up_ticks") >= 1.0, "{s}");
    assert_eq!(n("filter_failures"), 0.0, "{s}");
    // And the loop recovers: the median error over the last 100 s within the bound.
    let (err, len) = median_error_k(&rec, 300.0, 400.0);
    if len < 900 || err >= held_k() {
        let w = window_means(&rec, 50.0);
        fail_keeping(
            dir,
            &format!(
                "median |T − T^d| {err} K over 300–400 s ({len} samples); mean T per 50 s {w:?}; controller log: {log}"
            ),
        );
    }
}

/// The plant at T^d, the controller's estimate started 15 K above it with a P(0) that claims
/// ±0.35 K: the monitor finds the bias, inflates P, and says so once per detection at
/// warning, with `filter_event="inflation"` (FILTER_EVENT in the journal) and the kind.
#[test]
#[ignore = "full tier: 300 s of plant time as two processes, 12 s"]
fn a_biased_estimate_is_found_logged_once_and_corrected() {
    let _turn = crate::support::beside();
    let dir = tempfile::tempdir().unwrap();
    let mut filter = shipped_filter();
    filter["initial_state"] = json!({ "concentration_mol_cm3": 1.531e-7, "temperature_k": 475.91 });
    filter["p0"] = json!([[1e-6, 0], [0, 1e-6]]);
    let (s, log, rec) = run_pair(
        dir.path(),
        300.0,
        json!({ "plant": { "initial_concentration_mol_cm3": 1.531e-7, "initial_temperature_k": 460.91 } }),
        json!({ "filter": filter }),
        |_| {},
    );
    let inflations = s["consistency_inflations"].as_u64().unwrap();
    assert!(inflations >= 1, "{s}");
    let lines: Vec<&str> =
        log.lines().filter(|l| l.contains("filter_event=\"inflation\"")).collect();
    assert_eq!(lines.len() as u64, inflations, "one warning per detection: {log}");
    assert!(lines.iter().all(|l| l.contains("WARN") && l.contains("inconsistency=")), "{lines:?}");
    // Corrected: the loop holds T^d over the second half of the run.
    let (err, len) = median_error_k(&rec, 150.0, 300.0);
    if len < 1000 || err >= held_k() {
        let w = window_means(&rec, 50.0);
        fail_keeping(
            dir,
            &format!(
                "median |T − T^d| {err} K over 150–300 s ({len} samples); mean T per 50 s {w:?}; log: {log}"
            ),
        );
    }
}

/// The drift scenario's filtered case run by `cstrctl hil`: the plant daemon steps its k at
/// 250 s (`plant.parameter_steps`), the controller (k estimated) tracks it.
#[test]
#[ignore = "full tier: 400 s of plant time as two processes, 16 s"]
fn the_drift_scenario_runs_hardware_in_the_loop() {
    let _turn = crate::support::beside();
    let dir = tempfile::tempdir().unwrap();
    // The shipped drift scenario's filtered case, 400 s at HIL_TIME_SCALE.
    let mut sc = crate::support::repo_json("config/scenarios/drift.json");
    sc["defaults"]["duration_s"] = json!(400);
    for c in sc["cases"].as_array_mut().unwrap() {
        c["hil"] = json!({ "time_scale": HIL_TIME_SCALE });
    }
    let file = dir.path().join("drift.json");
    std::fs::write(&file, sc.to_string()).unwrap();
    let o = std::process::Command::new(EXE)
        .args(["hil", "--case", "filtered", "--scenario"])
        .arg(&file)
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap())
            .unwrap();
    let c = s["cases"].as_array().unwrap().iter().find(|c| c["name"] == "filtered").unwrap();
    // k̂ from the controller's telemetry, averaged over 200–250 s (before the step) and
    // 330–350 s of plant time (80–100 s after it).
    let text = std::fs::read_to_string(dir.path().join("filtered/telemetry.csv")).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col =
        |n: &str| head.iter().position(|h| *h == n).unwrap_or_else(|| panic!("{n}: {head:?}"));
    let (t, k) = (col("plant_time_s"), col("k_hat"));
    let rows: Vec<(f64, f64)> = lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter_map(|v| Some((v[t].parse().ok()?, v[k].parse().ok()?)))
        .collect();
    let mean_k = |from: f64, to: f64| {
        let ks: Vec<f64> =
            rows.iter().filter(|(t, _)| (from..=to).contains(t)).map(|r| r.1).collect();
        // 20 s of ticks at 10 a second; a starved host drops rows (the loop never waits for
        // its telemetry writer: 119 of them were left at load 18), and k̂, a slow parameter,
        // has the same mean over a fifth of them.
        assert!(ks.len() > 40, "{} telemetry rows in {from}–{to} s", ks.len());
        ks.iter().sum::<f64>() / ks.len() as f64
    };
    let (before, after) = (mean_k(200.0, 250.0), mean_k(330.0, 350.0));
    // Tracked across processes: k̂ has moved a quarter of the step 0.5 → 0.6 or more, and
    // not past it by half. How closely it tracks (within 3 %) is tests/it/robust.rs's, on the
    // virtual clock: a real loop's timing changes the trajectory from run to run, and on a
    // loaded host (the CI runs the suite beside stress-ng) a stalled controller's command
    // gaps slow the estimate's turn: a bound on how close it comes fails now and then.
    assert!(after - before >= 0.025 && after <= 0.65, "k̂ {before} before, {after} after: {c}");
    let rec = plant_temperatures(&dir.path().join("filtered/plant.csv"));
    let (err, len) = median_error_k(&rec, 300.0, 400.0);
    assert!(len > 900 && err < held_k(), "median |T − T^d| {err} K over 300–400 s ({len}): {c}");
}
