//! Hardware-in-the-loop tests with real processes on 127.0.0.1 (issue #3, "What must hold").
//! None asserts a wall-clock latency or an exact count that a host stall can change (those are
//! checked on the virtual clock, tests/it/closed_loop.rs and protocol_v2.rs): counts that every
//! stall can only add to, and control outcomes at a time scale where a stall is a small upset
//! (`support::HIL_TIME_SCALE`), judged by medians that one upset does not move.
//!
//! The fast tier has two of them, the smoke tests of the loop as processes (everything wired
//! in one run; one real SIGSTOP); the full tier runs the paper's cases, the mixed protocol
//! versions and a scenario with set-point changes as processes (tests/README.md).

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use crate::support::{
    EXE, HIL_TIME_SCALE, beside, fail_keeping, held_k, median_error_k, plant_temperatures, serial,
    shipped_filter, window_means,
};
use cstrctl::core::plant::PlantMode;
use cstrctl::hil::{spawn_with_fd, terminate};
use cstrctl::runtime::controller::TestHooks;
use cstrctl::runtime::net::bind_loopback_inheritable;
use cstrctl::runtime::plant::RecordRow;
use serde_json::{Value, json};

fn reference() -> Value {
    let p = crate::support::repo_file("tests/data/hil-reference.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn bound(r: &Value, name: &str) -> f64 {
    r[name]["value"].as_f64().unwrap()
}

fn hil(args: &[&str], out: &Path) -> Value {
    hil_with(args, out, &[])
}

/// `cstrctl hil ARGS --out OUT` with `env` set (the daemons it starts inherit it); its summary.
fn hil_with(args: &[&str], out: &Path, env: &[(&str, &str)]) -> Value {
    let o = Command::new(EXE)
        .arg("hil")
        .args(args)
        .arg("--out")
        .arg(out)
        .envs(env.iter().copied())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "hil failed: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

fn case<'a>(s: &'a Value, name: &str) -> &'a Value {
    s["cases"].as_array().unwrap().iter().find(|c| c["name"] == name).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// paper-control's `name` case at HIL_TIME_SCALE for 300 s, the filtered case with the
/// shipped filter (see `run_converged`: the paper's filter, P faded, cannot come back from a
/// host stall that upset the plant; the paper's own figures are checked in simulated time,
/// tests/it/paper.rs), run by `cstrctl hil` in `dir`; its summary. How close the real loop's
/// ISE comes to sim's is a figure of the run (summary.json), not asserted: a stall in the
/// first seconds' transient moves it. (One case per test, so that the three run side by side.)
fn paper_control_case(dir: &Path, name: &str) -> Value {
    let path = crate::support::repo_file("config/scenarios/paper-control.json");
    let mut sc: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    sc["defaults"]["duration_s"] = json!(300);
    for c in sc["cases"].as_array_mut().unwrap() {
        c["hil"] = json!({ "time_scale": HIL_TIME_SCALE });
        if c["name"] == "filtered" {
            c["filter"] = shipped_filter();
        }
    }
    let file = dir.join("paper-control-shipped-filter.json");
    std::fs::write(&file, sc.to_string()).unwrap();
    let s = hil(&["--scenario", file.to_str().unwrap(), "--case", name], dir);
    case(&s, name).clone()
}

/// A controlled case of paper-control reached the set point and holds it, its real-time
/// thread allocated nothing, its telemetry is whole, and its timing figures are real.
fn check_controlled(dir: &Path, name: &str) {
    let r = reference();
    let c = &paper_control_case(dir, name);
    let rec = plant_temperatures(&dir.join(name).join("plant.csv"));
    let (err, n) = median_error_k(&rec, 200.0, 300.0);
    assert!(n > 900, "{name}: {n} samples in 200–300 s");
    assert!(
        err <= bound(&r, "controlled_final_error_max_k"),
        "{name}: median |T − T^d| {err} K over the last 100 s; mean T per 50 s {:?}: {c}",
        window_means(&rec, 50.0)
    );
    // The real-time thread allocated nothing after its first tick (counted by the
    // binary's allocator).
    assert_eq!(c["controller"]["rt_thread_allocations"], 0, "{name}");
    // A normal run loses no telemetry: one row per tick (decimation 1), none dropped.
    let ctl = &c["controller"];
    assert_eq!(ctl["telemetry_rows"], ctl["ticks"], "{name}");
    assert_eq!((f(&ctl["records_dropped"]), f(&ctl["telemetry_rows_lost"])), (0.0, 0.0), "{name}");
    let rows =
        std::fs::read_to_string(dir.join(name).join("telemetry.csv")).unwrap().lines().count() - 1;
    assert_eq!(rows as f64, f(&ctl["telemetry_rows"]), "{name}: rows in the file");
    let t = &c["timing"];
    // 3000 samples, and the loop's grid covered the run: ticks served plus the cycles a
    // stall skipped (how many are skipped depends on the host's load, not on the loop).
    let grid = f(&t["ticks"]) + f(&t["missed_cycles"]);
    assert!(f(&t["ticks"]) > 0.0 && grid > 2900.0 && f(&t["samples_ok"]) > 2900.0, "{t}");
    // Percentiles of real histograms: ordered, and not all zero (each tick takes time).
    for k in ["wakeup_latency_us", "exec_time_us", "round_trip_us"] {
        let (p50, p99, max) = (f(&t[k]["p50"]), f(&t[k]["p99"]), f(&t[k]["max"]));
        assert!(0.0 <= p50 && p50 <= p99 && p99 <= max && max > 0.0, "{name}: timing.{k}: {t}");
    }
}

#[test]
#[ignore = "full tier: 300 s of plant time as two processes, 12 s"]
fn a_deterministic_loop_reaches_and_holds_the_set_point() {
    let _turn = beside();
    let dir = tempfile::tempdir().unwrap();
    check_controlled(dir.path(), "deterministic");
}

#[test]
#[ignore = "full tier: 300 s of plant time as two processes, 12 s"]
fn a_filtered_loop_reaches_and_holds_the_set_point() {
    let _turn = beside();
    let dir = tempfile::tempdir().unwrap();
    check_controlled(dir.path(), "filtered");
    assert!(dir.path().join("filtered/filtered.svg").exists());
}

#[test]
#[ignore = "full tier: 300 s of plant time as two processes, 12 s"]
fn an_unfiltered_loop_does_not_reach_the_set_point() {
    let _turn = beside();
    let dir = tempfile::tempdir().unwrap();
    let u = paper_control_case(dir.path(), "unfiltered");
    let err = f(&u["final_mean_abs_temperature_error_k"]);
    assert!(
        err >= bound(&reference(), "unfiltered_final_error_min_k"),
        "unfiltered final error only {err} K"
    );
}

/// Run one case (its JSON, `hil` section included) through `cstrctl hil` in `dir/out`, with
/// `env`; its summary.
fn run_one(dir: &Path, spec: Value, env: &[(&str, &str)]) -> Value {
    let name = spec["name"].as_str().unwrap().to_string();
    let file = dir.join("scenario.json");
    let s = json!({ "name": "test", "cases": [spec] });
    std::fs::write(&file, serde_json::to_string_pretty(&s).unwrap()).unwrap();
    let s = hil_with(&["--scenario", file.to_str().unwrap()], &dir.join("out"), env);
    case(&s, &name).clone()
}

/// Run a filtered case named `name` of `duration_s` with this `hil` section at
/// HIL_TIME_SCALE, in `dir`, with `env`, and check that it reached and holds the set point
/// (median error over the last 100 s within the reference bound); its summary.
///
/// These tests are about the loop (faults, alignment, spinning), so they run the filter a
/// service runs, the shipped one: the paper's filter (no process noise, no monitor, P faded
/// after a few minutes) cannot come back from a host stall that put its input off, which
/// any loaded host can cause (docs/ESTIMATOR.md).
fn run_converged(
    dir: &Path,
    name: &str,
    duration_s: f64,
    mut hil: Value,
    env: &[(&str, &str)],
) -> Value {
    hil["time_scale"] = json!(HIL_TIME_SCALE);
    let c = run_one(
        dir,
        json!({
            "name": name, "mode": "filtered", "duration_s": duration_s, "hil": hil,
            "filter": shipped_filter(),
        }),
        env,
    );
    let rec = plant_temperatures(&dir.join("out").join(name).join("plant.csv"));
    let (err, n) = median_error_k(&rec, duration_s - 100.0, duration_s);
    let bound = bound(&reference(), "controlled_final_error_max_k");
    if err > bound || n < 900 {
        // Keep the run's outputs (both logs, telemetry, the recording) to look at.
        let keep = std::env::temp_dir().join(format!("cstrctl-hil-{name}-{}", std::process::id()));
        let _ = std::fs::rename(dir, &keep);
        panic!(
            "{name}: median |T − T^d| {err} K over the last 100 s ({n} samples); mean T per 50 s \
             {:?}; outputs in {}",
            window_means(&rec, 50.0),
            keep.display()
        );
    }
    c
}

/// The fast tier's smoke test of the loop as processes: one `cstrctl hil` run with everything
/// wired that the loop's processes do on their own: HMAC both ways (`hil.key`), the plant's
/// faults (every 7th sample dropped, every 11th duplicated, every 13th reordered, 2 % delayed
/// 2.5 ms), the loop spinning to its starts (`rt.spin_us`) and aligned to the samples
/// (`align`), and every 250th tick made 8 ms late through the controller's test hooks
/// (`CSTRCTL_TEST_HOOKS`, inherited from `hil`). Every datagram is accounted for, the key, the
/// faults and the hooks show in the counts, the real-time thread allocates nothing, and the
/// loop holds the set point.
///
/// The exact counts of each of these are the virtual clock's (tests/it/closed_loop.rs: the
/// every-n and the 20 % faults, the injected delays; tests/it/no_alloc.rs and rt_loop's unit
/// tests: alignment and the allocations); with real processes a loaded host adds misses,
/// skipped cycles and waits of its own, so here they are lower bounds and the accounting.
#[test]
fn the_processes_wired_with_a_key_faults_spin_alignment_and_hooks_hold_the_set_point() {
    let _turn = beside();
    let dir = tempfile::tempdir().unwrap();
    let hooks = json!({ "inject_delay_every_n_ticks": 250, "inject_delay_us": 8000 }).to_string();
    let c = &run_converged(
        dir.path(),
        "wired",
        200.0,
        json!({
            "key": true,
            "faults": { "drop_every_n": 7, "duplicate_every_n": 11, "reorder_every_n": 13,
                        "delay_rate": 0.02, "delay_ms": 2.5, "seed": 3 },
            "controller": { "rt": { "spin_us": 200 }, "align": { "enabled": true } },
        }),
        &[(TestHooks::ENV, hooks.as_str())],
    );
    let (p, ctl) = (&c["plant"], &c["controller"]);
    // Authenticated both ways (hil.key): every genuine datagram verified.
    assert!(dir.path().join("out/wired/hmac.key").exists());
    assert_eq!(ctl["rejected_by_reason"].get("tag_invalid"), None, "{ctl}");
    assert_eq!(ctl["rejected_by_reason"].get("tag_missing"), None, "{ctl}");
    assert_eq!(p["commands_rejected_by_reason"], json!({}), "{p}");
    // Of 2000 samples: every 7th dropped (285), every 13th of the rest reordered (132), every
    // 11th of the rest duplicated (143), and some delayed.
    let samples = f(&p["samples"]);
    assert!(samples > 1990.0, "{p}");
    assert!(
        f(&p["faults_dropped"]) > 280.0
            && f(&p["faults_reordered"]) > 120.0
            && f(&p["faults_duplicated"]) > 130.0
            && f(&p["faults_delayed"]) > 0.0,
        "{p}"
    );
    // Every datagram the plant sent is used or refused with a reason, exactly once; every
    // duplicate is refused as a replay, every overtaken sample as late; a sample still
    // delayed at the plant's end was never sent.
    assert_eq!(
        f(&ctl["samples_ok"]) + f(&ctl["samples_rejected"]),
        f(&p["datagrams_sent"]),
        "{ctl}"
    );
    assert!(f(&ctl["samples_duplicate"]) >= f(&p["faults_duplicated"]), "{ctl}");
    assert!(f(&ctl["samples_late"]) >= f(&p["faults_reordered"]), "{ctl}");
    assert!(
        f(&p["datagrams_sent"]) <= samples - f(&p["faults_dropped"]) + f(&p["faults_duplicated"]),
        "{p}"
    );
    // The real-time thread allocated nothing, spun and reported its CPU; an overrun is a tick
    // whose early wakeup came too late to spin: at most every tick.
    assert_eq!(ctl["rt_thread_allocations"], 0, "{ctl}");
    let cpu = f(&ctl["rt_thread_cpu_percent"]);
    assert!(cpu > 0.0 && cpu <= 100.0, "rt_thread_cpu_percent {cpu}");
    let ticks = f(&ctl["ticks"]);
    assert!(f(&ctl["spin_overruns"]) <= ticks, "{ctl}");
    // The grid covered the run: ticks served plus the cycles a stall (or a hook) skipped. Not
    // all 2000: a controller starved as it starts begins its grid late (a run under load
    // ended at exactly 1950), so a tenth is left to the host.
    assert!(ticks > 0.0 && ticks + f(&ctl["missed_cycles"]) > 1800.0, "{ctl}");
    // Aligned: some ticks waited for their own sample (the rule is tested exactly in
    // `rt_loop`), at most once each; a shift takes three samples running off phase.
    let (waited, shifts) = (f(&ctl["waited_for_sample"]), f(&ctl["realignments"]));
    assert!(waited > 0.0 && waited <= ticks && shifts <= ticks / 3.0, "{ctl}");
    // Each hooked tick (0, 250, 500, …) missed its deadline and skipped the start after it;
    // a loaded host adds misses of its own.
    let injected = (ticks as u64 - 1) / 250 + 1;
    let (misses, missed) = (f(&ctl["deadline_misses"]) as u64, f(&ctl["missed_cycles"]) as u64);
    assert!(misses >= injected && misses <= ticks as u64, "{injected} injected: {ctl}");
    assert!(missed >= injected && f(&ctl["longest_miss_run"]) >= 1.0, "{injected}: {ctl}");
}

/// The fast tier's real SIGSTOP: a plant and a controller as processes, both on protocol
/// version 2, the controller stopped for 500 ms at about 75 s of plant time, past the plant's
/// 200 ms command timeout. The stop is counted (starts missed, a late tick, a catch-up tick
/// that took the queued samples), the plant went to its fail-safe U and said so in its
/// read-back, the controller heard it and restarted no covariance, and the loop holds the set
/// point after it. With real processes the stop lasts at least as long as asked (the test's
/// own thread is late to send SIGCONT on a loaded host) and host stalls add misses of their
/// own: lower bounds. The exact counts are the virtual clock's (closed_loop.rs, the stopped
/// controller; protocol_v2.rs, the stopped version-2 controller; robust.rs, the stall).
#[test]
fn a_controller_stopped_by_sigstop_is_counted_caught_up_and_heard_as_the_plants_fail_safe() {
    let _turn = beside();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    // The plant's fail-safe U is U^d, not maximum cooling (which, held for tens of seconds of
    // plant time, quenches the reactor past re-ignition): the stop is tested, not a quench.
    let plant_cfg = json!({
        "listen": "fd:3", "controller": ctrl_addr.to_string(), "time_scale": HIL_TIME_SCALE,
        "duration_s": 200, "command_timeout_ms": 200, "fail_safe_u_cal_cm2_s_k": 5e-4,
        "protocol": { "version": 2 },
        "record_path": d.join("plant.csv"), "summary_path": d.join("plant.json"),
    });
    std::fs::write(d.join("plant-config.json"), plant_cfg.to_string()).unwrap();
    let period_us = (0.1 / HIL_TIME_SCALE * 1e6) as u64;
    let ctl_cfg = json!({
        "listen": "fd:3", "plant": plant_addr.to_string(), "period_us": period_us,
        "sample_timeout_ms": 200, "plant_command_timeout_ms": 200,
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
    std::thread::sleep(Duration::from_secs_f64(75.0 / HIL_TIME_SCALE));
    let pid = ctrl.id() as libc::pid_t;
    let t0 = std::time::Instant::now();
    // SAFETY: signals to our own child.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(500));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let stopped_for = t0.elapsed();
    let st = plant.wait().unwrap();
    assert!(st.success(), "{}", std::fs::read_to_string(d.join("plant.log")).unwrap());
    let st = terminate(&mut ctrl, Duration::from_secs(10)).unwrap();
    let log = std::fs::read_to_string(d.join("controller.log")).unwrap_or_default();
    assert!(st.success(), "controller failed: {log}");
    let read = |name: &str| -> Value {
        serde_json::from_str(&std::fs::read_to_string(d.join(name)).unwrap()).unwrap()
    };
    let (s, p) = (read("stats.json"), read("plant.json"));
    assert!(stopped_for >= Duration::from_millis(500));
    // 500 ms at a 4 ms period: 124 starts pass unserved (less a few for signal delivery); the
    // tick due at the stop runs late; one tick takes the samples queued meanwhile (125, less
    // what signal delivery takes off, and the socket holds them all).
    assert!(f(&s["missed_cycles"]) >= 120.0, "{s}");
    assert!(f(&s["deadline_misses"]) >= 1.0, "{s}");
    assert!(f(&s["catch_up_ticks"]) >= 1.0 && f(&s["max_samples_per_tick"]) >= 100.0, "{s}");
    assert_eq!(f(&s["filter_failures"]), 0.0, "{s}");
    // Version 2: the plant's fail-safe is in its read-back (commanded → fail-safe →
    // commanded), and no covariance restart is counted or logged.
    assert_eq!((&s["peer_version"], &s["command_gaps"]), (&json!(2), &json!(0)), "{s}");
    assert!(f(&s["readback_samples"]) > 0.0 && f(&s["plant_mode_changes"]) >= 3.0, "{s}");
    assert!(!log.lines().any(|l| l.contains("filter_event") && l.contains("command_gap")), "{log}");
    assert!(f(&p["timeouts"]) >= 1.0, "{p}");
    let rec = cstrctl::runtime::plant::read_record(&d.join("plant.csv")).unwrap();
    let fs: Vec<&RecordRow> = rec.iter().filter(|r| r.plant_mode == PlantMode::TimedOut).collect();
    assert!(!fs.is_empty(), "the plant never went fail-safe");
    assert!(fs.iter().all(|r| r.u_cal_cm2_s_k == 5e-4), "the plant's fail-safe U");
    // And the loop holds the set point after it.
    let temps: Vec<(f64, f64)> = rec.iter().map(|r| (r.t_s, r.temperature_k)).collect();
    let (err, n) = median_error_k(&temps, 120.0, 200.0);
    if err >= held_k() || n < 700 {
        fail_keeping(
            dir,
            &format!(
                "median |T − T^d| {err} K over 120–200 s ({n} samples) after the stop; mean T \
                 per 50 s: {:?}; controller stats {s}",
                window_means(&temps, 50.0)
            ),
        );
    }
}

/// Mixed protocol versions as two real processes: a version-1 plant with a controller on
/// `auto` (which speaks version 2), and the reverse. Each converges like the main job, says
/// which version its peer speaks, and only the `auto` side's datagrams sent before it first
/// heard its peer are refused by the version-1 side (as `version`): each side counts those
/// (`commands_before_peer`, `samples_before_peer`). How many there are depends on how the two
/// start-ups interleave (the controller starts first and its commands queue at the plant's
/// socket until the plant reads: 3 at load 15, 235 in a full run at load 10), so the bound is
/// that count, not a share of the run.
fn mixed_protocol_versions(name: &str, ctl: Value, plant: Value) {
    let dir = tempfile::tempdir().unwrap();
    let c = run_converged(
        dir.path(),
        name,
        250.0,
        json!({ "controller": { "protocol": { "version": ctl } },
                "plant": { "protocol": { "version": plant } } }),
        &[],
    );
    let case_dir = dir.path().join("out").join(name);
    let ctl_log = std::fs::read_to_string(case_dir.join("controller.log")).unwrap();
    let plant_log = std::fs::read_to_string(case_dir.join("plant.log")).unwrap();
    assert!(ctl_log.contains("the plant speaks protocol version 1"), "{name}: {ctl_log}");
    assert!(plant_log.contains("the controller speaks protocol version 1"), "{name}");
    let (p, k) = (&c["plant"], &c["controller"]);
    let n = |v: &Value| v.as_f64().unwrap_or(0.0);
    // The version-1 side refuses as `version`; the `auto` side counts what it sent first.
    let (refused, before) = if name == "v1-plant" {
        (n(&p["commands_rejected_by_reason"]["version"]), n(&k["commands_before_peer"]))
    } else {
        (n(&k["rejected_by_reason"]["version"]), n(&p["samples_before_peer"]))
    };
    eprintln!("{name}: {refused} refused as version, {before} sent before the peer was heard");
    assert!(
        refused <= before,
        "{name}: {refused} refused as version, {before} sent first: {p} {k}"
    );
    // And the `auto` side switched: the version-1 side accepted what came after (how many
    // is the loop's pace on the host, not the protocol's).
    let ok = if name == "v1-plant" { n(&p["commands_ok"]) } else { n(&k["samples_ok"]) };
    assert!(ok > 0.0, "{name}: {ok} accepted: {p} {k}");
}

#[test]
#[ignore = "full tier: 250 s of plant time as two processes, 10 s"]
fn a_version_1_plant_and_an_auto_controller_converge() {
    let _turn = beside();
    mixed_protocol_versions("v1-plant", json!("auto"), json!(1));
}

#[test]
#[ignore = "full tier: 250 s of plant time as two processes, 10 s"]
fn an_auto_plant_and_a_version_1_controller_converge() {
    let _turn = beside();
    mixed_protocol_versions("v1-controller", json!(1), json!("auto"));
}

/// `cstrctl hil --scenario setpoint-change`: the figures are against the set point in force
/// (the schedule's commands as the controller accepted them), as `sim`'s are: one settling
/// time per accepted change, and an ISE below that of the same plant record against the
/// design point alone (which counts the 150 s at 450 K as a 10.9 K error). How well real
/// processes follow the set point depends on the host's load, so no bound is put on it here;
/// on 2026-12-17 hil gave ISE 0.00099 against sim's 0.00093, settled 13.9 s and 16.9 s after
/// the changes.
#[test]
#[ignore = "full tier: the setpoint-change scenario as two processes at ×100, 6 s"]
fn a_hil_run_with_set_point_changes_is_measured_against_the_set_point_in_force() {
    let _turn = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = Command::new(EXE)
        .args(["hil", "--scenario", "setpoint-change", "--case", "shipped-law", "--out"])
        .arg(d)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("summary.json")).unwrap()).unwrap();
    let hil = &s["cases"][0];
    let accepted = hil["operator"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["reply"]["ok"] == true && c["request"]["cmd"] == "setpoint")
        .count();
    assert_eq!(accepted, 2, "{hil}");
    assert_eq!(hil["setpoint_settling_s"].as_array().unwrap().len(), accepted, "{hil}");
    let scenario = cstrctl::offline::scenario::Scenario::load("setpoint-change").unwrap();
    let case = scenario.cases.iter().find(|c| c.name == "shipped-law").unwrap();
    let model = case.plant.physical.groups();
    let record = cstrctl::hil::read_plant_record(&d.join("shipped-law/plant.csv"), &model).unwrap();
    let points: Vec<_> = record.iter().map(|r| r.0).collect();
    let design =
        cstrctl::offline::metrics::control_figures(&points, model.scales.residence_time_s).ise;
    assert!(f(&hil["ise"]) < design, "ISE {} against the design point's {design}", hil["ise"]);
}

/// Maximum cooling (the default fail-safe U) quenches this exothermic reactor: from T^d it
/// crosses the unstable 414 K steady state after about 40 s of plant time, and then no U ≥ 0
/// with a 350 K coolant can re-ignite it. The outage here is kept well inside that (a 50 ms
/// timeout and a restart 100 ms after the kill: a few seconds of plant time at
/// HIL_TIME_SCALE, and a slow start of the new process on a loaded host adds little), so the
/// restarted controller has a reactor to bring back.
#[test]
#[ignore = "full tier: 400 s of plant time at HIL_TIME_SCALE with a real kill and restart (issue 31 kept it as processes; its exact twin is closed_loop.rs)"]
fn a_killed_controller_sends_the_plant_fail_safe_and_a_restarted_one_resumes_control() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    let plant_cfg = json!({
        "listen": "fd:3", "controller": ctrl_addr.to_string(), "time_scale": HIL_TIME_SCALE,
        "duration_s": 400, "command_timeout_ms": 50, "record_path": d.join("plant.csv"),
        "summary_path": d.join("plant.json"),
    });
    std::fs::write(d.join("plant-config.json"), plant_cfg.to_string()).unwrap();
    let period_us = (0.1 / HIL_TIME_SCALE * 1e6) as u64;
    let cfg = d.join("controller.json");
    let c = json!({
        "listen": "fd:3", "plant": plant_addr.to_string(), "stats_path": d.join("stats.json"),
        "stats_interval_s": 0.5, "filter": shipped_filter(), "sample_timeout_ms": 200,
        "plant_command_timeout_ms": 50, "period_us": period_us,
    });
    std::fs::write(&cfg, serde_json::to_string_pretty(&c).unwrap()).unwrap();
    let start_ctrl = |log: &str| {
        spawn_with_fd(
            Path::new(EXE),
            &["controller", "--config", cfg.to_str().unwrap()],
            &ctrl_fd,
            &d.join(log),
        )
        .unwrap()
    };
    let mut ctrl = start_ctrl("controller-1.log");
    let mut plant = spawn_with_fd(
        Path::new(EXE),
        &["plant", "--config", d.join("plant-config.json").to_str().unwrap()],
        &plant_fd,
        &d.join("plant.log"),
    )
    .unwrap();
    // The kill at about 150 s of plant time.
    std::thread::sleep(Duration::from_secs_f64(150.0 / HIL_TIME_SCALE));
    ctrl.kill().unwrap();
    ctrl.wait().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let mut ctrl = start_ctrl("controller-2.log");
    let st = plant.wait().unwrap();
    assert!(st.success(), "{}", std::fs::read_to_string(d.join("plant.log")).unwrap());
    terminate(&mut ctrl, Duration::from_secs(10)).unwrap();
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("plant.json")).unwrap()).unwrap();
    // At least the kill's timeout (a stall of the loaded machine may add more) and the two
    // controller sessions (and one more per such timeout).
    assert!(f(&summary["timeouts"]) >= 1.0, "{summary}");
    assert!(f(&summary["controller_sessions"]) >= 2.0, "{summary}");
    let rec = cstrctl::runtime::plant::read_record(&d.join("plant.csv")).unwrap();
    let fs: Vec<&RecordRow> = rec.iter().filter(|r| r.plant_mode == PlantMode::TimedOut).collect();
    assert!(!fs.is_empty(), "the plant never went fail-safe");
    // While fail-safe, the plant applies its fail-safe U (maximum cooling by default).
    assert!(fs.iter().all(|r| r.u_cal_cm2_s_k == 1.5e-3));
    let last_fs = fs.last().unwrap().t_s;
    assert!(
        last_fs > 140.0,
        "the fail-safe came after the kill at ~150 s, not only at {last_fs} s"
    );
    let after: Vec<_> = rec.iter().filter(|r| r.t_s > last_fs).collect();
    assert!(after.iter().all(|r| r.plant_mode == PlantMode::Commanded), "control resumed");
    // The set point held before the kill, and brought back and held after the restart: the
    // median error over 100–140 s and over the last 100 s.
    let temps: Vec<(f64, f64)> = rec.iter().map(|r| (r.t_s, r.temperature_k)).collect();
    let log2 = std::fs::read_to_string(d.join("controller-2.log")).unwrap_or_default();
    let warnings: Vec<&str> = log2.lines().filter(|l| !l.contains(" INFO ")).collect();
    for (from, to, when) in [(100.0, 140.0, "before the kill"), (300.0, 400.0, "after the restart")]
    {
        let (err, n) = median_error_k(&temps, from, to);
        if err >= held_k() || n < 300 {
            fail_keeping(
                dir,
                &format!(
                    "median |T − T^d| {err} K {when} ({from}–{to} s, {n} samples); mean T per \
                     50 s: {:?}; plant fail-safe until {last_fs} s; controller warnings: \
                     {warnings:#?}",
                    window_means(&temps, 50.0)
                ),
            );
        }
    }
}
