//! Hardware-in-the-loop tests with real processes on 127.0.0.1 (issue #3, "What must hold").
//! None asserts a wall-clock latency or an exact count that a host stall can change (those are
//! checked on the virtual clock, tests/it/closed_loop.rs): counts that every stall can only
//! add to, and control outcomes at a time scale where a stall is a small upset
//! (`support::HIL_TIME_SCALE`), judged by medians that one upset does not move.

use std::os::fd::OwnedFd;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use crate::support::{
    EXE, HIL_TIME_SCALE, fail_keeping, held_k, median_error_k, plant_temperatures, serial,
    shipped_filter, window_means,
};
use cstrctl::core::plant::PlantMode;
use cstrctl::hil::{spawn_with_fd, spawn_with_fd_env, terminate};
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
    let o = Command::new(EXE).arg("hil").args(args).arg("--out").arg(out).output().unwrap();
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

#[test]
fn filtered_and_deterministic_loops_reach_the_set_point_and_unfiltered_does_not() {
    let _serial = serial();
    let r = reference();
    let dir = tempfile::tempdir().unwrap();
    // paper-control, its filtered case with the shipped filter (see `run_converged`: the
    // paper's filter, P faded, cannot come back from a host stall that upset the plant; the
    // paper's own figures are checked in simulated time, tests/it/paper.rs), 300 s at
    // HIL_TIME_SCALE. How close the real loop's ISE comes to
    // sim's is a figure of the run (summary.json), not asserted: a stall in the first
    // seconds' transient moves it.
    let path = crate::support::repo_file("config/scenarios/paper-control.json");
    let mut sc: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    sc["defaults"]["duration_s"] = json!(300);
    for c in sc["cases"].as_array_mut().unwrap() {
        c["hil"] = json!({ "time_scale": HIL_TIME_SCALE });
        if c["name"] == "filtered" {
            c["filter"] = shipped_filter();
        }
    }
    let file = dir.path().join("paper-control-shipped-filter.json");
    std::fs::write(&file, sc.to_string()).unwrap();
    let s = hil(&["--scenario", file.to_str().unwrap()], dir.path());
    for name in ["deterministic", "filtered"] {
        let c = case(&s, name);
        let rec = plant_temperatures(&dir.path().join(name).join("plant.csv"));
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
        assert_eq!(
            (f(&ctl["records_dropped"]), f(&ctl["telemetry_rows_lost"])),
            (0.0, 0.0),
            "{name}"
        );
        let rows = std::fs::read_to_string(dir.path().join(name).join("telemetry.csv"))
            .unwrap()
            .lines()
            .count()
            - 1;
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
    let u = case(&s, "unfiltered");
    let err = f(&u["final_mean_abs_temperature_error_k"]);
    assert!(
        err >= bound(&r, "unfiltered_final_error_min_k"),
        "unfiltered final error only {err} K"
    );
    assert!(dir.path().join("filtered/filtered.svg").exists());
}

/// Run one case (its JSON, `hil` section included) through `cstrctl hil` in `dir/out`; its
/// summary.
fn run_one(dir: &Path, spec: Value) -> Value {
    let name = spec["name"].as_str().unwrap().to_string();
    let file = dir.join("scenario.json");
    let s = json!({ "name": "test", "cases": [spec] });
    std::fs::write(&file, serde_json::to_string_pretty(&s).unwrap()).unwrap();
    let s = hil(&["--scenario", file.to_str().unwrap()], &dir.join("out"));
    case(&s, &name).clone()
}

/// Run a 250 s filtered case named `name` with this `hil` section at HIL_TIME_SCALE, in `dir`,
/// and check that it reached and holds the set point (median error over the last 100 s within
/// the reference bound); its summary.
///
/// These tests are about the loop (faults, alignment, spinning), so they run the filter a
/// service runs, the shipped one: the paper's filter (no process noise, no monitor, P faded
/// after a few minutes) cannot come back from a host stall that put its input off, which
/// any loaded host can cause (docs/ESTIMATOR.md).
fn run_converged(dir: &Path, name: &str, mut hil: Value) -> Value {
    hil["time_scale"] = json!(HIL_TIME_SCALE);
    let c = run_one(
        dir,
        json!({
            "name": name, "mode": "filtered", "duration_s": 250, "hil": hil,
            "filter": shipped_filter(),
        }),
    );
    let rec = plant_temperatures(&dir.join("out").join(name).join("plant.csv"));
    let (err, n) = median_error_k(&rec, 150.0, 250.0);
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

#[test]
fn loss_duplicates_and_reordering_are_counted_and_the_loop_converges() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let c = &run_converged(
        dir.path(),
        "faults",
        json!({ "key": true, "faults": { "drop_every_n": 7, "duplicate_every_n": 11, "reorder_every_n": 13 } }),
    );
    let (p, ctl) = (&c["plant"], &c["controller"]);
    // Authenticated both ways (hil.key): every genuine datagram verified.
    assert!(dir.path().join("out/faults/hmac.key").exists());
    assert_eq!(ctl["rejected_by_reason"].get("tag_invalid"), None, "{ctl}");
    assert_eq!(p["commands_rejected_by_reason"], json!({}), "{p}");
    // Of 2500 samples: every 7th dropped, every 11th duplicated, every 13th reordered.
    assert!(
        f(&p["faults_dropped"]) > 300.0
            && f(&p["faults_duplicated"]) > 150.0
            && f(&p["faults_reordered"]) > 120.0,
        "{p}"
    );
    // Every duplicate is refused as a replay, every overtaken sample as late, and every
    // datagram the plant sent is accounted for exactly once.
    assert_eq!(ctl["samples_duplicate"], p["faults_duplicated"]);
    assert_eq!(ctl["samples_late"], p["faults_reordered"]);
    assert_eq!(
        f(&ctl["samples_ok"]) + f(&ctl["samples_duplicate"]) + f(&ctl["samples_late"]),
        f(&p["datagrams_sent"])
    );
    assert_eq!(
        f(&p["samples"]) - f(&p["faults_dropped"]) + f(&p["faults_duplicated"]),
        f(&p["datagrams_sent"])
    );
}

/// A controller config with the shipped filter (see `run_converged`) and `extra`.
fn controller_config(dir: &Path, plant: std::net::SocketAddr, extra: Value) -> PathBuf {
    let mut cfg = json!({
        "listen": "fd:3",
        "plant": plant.to_string(),
        "stats_path": dir.join("stats.json"),
        "stats_interval_s": 0.5,
        "filter": shipped_filter(),
    });
    for (k, v) in extra.as_object().unwrap() {
        cfg[k] = v.clone();
    }
    let p = dir.join("controller.json");
    std::fs::write(&p, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    p
}

/// Run a controller with config fields `extra` (and `hooks` in its environment, unless null)
/// for `run`, calling `during` with its pid half-way; its final stats.
fn run_controller_for(
    dir: &Path,
    extra: Value,
    hooks: Value,
    run: Duration,
    during: impl FnOnce(u32),
) -> Value {
    let (_plant_fd, plant_addr): (OwnedFd, _) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, _) = bind_loopback_inheritable().unwrap();
    let cfg = controller_config(dir, plant_addr, extra);
    let hooks = hooks.to_string();
    let env: &[(&str, &str)] =
        if hooks == "null" { &[] } else { &[(TestHooks::ENV, hooks.as_str())] };
    let mut child = spawn_with_fd_env(
        Path::new(EXE),
        &["controller", "--config", cfg.to_str().unwrap()],
        &ctrl_fd,
        &dir.join("controller.log"),
        env,
    )
    .unwrap();
    std::thread::sleep(run / 2);
    during(child.id());
    std::thread::sleep(run / 2);
    let st = terminate(&mut child, Duration::from_secs(10)).unwrap();
    let log = std::fs::read_to_string(dir.join("controller.log")).unwrap_or_default();
    assert!(st.success(), "controller failed: {log}");
    serde_json::from_str(&std::fs::read_to_string(dir.join("stats.json")).unwrap()).unwrap()
}

#[test]
fn injected_compute_delays_give_exact_miss_and_missed_cycle_counts() {
    let _serial = serial();
    // Period 20 ms, deadline 15 ms; every 10th tick takes 50 ms more: that tick misses its
    // deadline and the two starts at +20 and +40 ms pass while it runs (missed cycles). The
    // exact counts are checked on the virtual clock (tests/it/closed_loop.rs, the test of the
    // same name); with real processes a loaded host adds misses of its own (as many as it
    // likes), so here every injected delay must show: lower bounds only.
    let dir = tempfile::tempdir().unwrap();
    let s = run_controller_for(
        dir.path(),
        json!({ "period_us": 20000, "deadline_us": 15000 }),
        json!({ "inject_delay_every_n_ticks": 10, "inject_delay_us": 50000 }),
        Duration::from_secs(3),
        |_| {},
    );
    let ticks = f(&s["ticks"]) as u64;
    let injected = (ticks - 1) / 10 + 1;
    assert!(ticks > 10, "{s}");
    let (misses, missed) = (f(&s["deadline_misses"]) as u64, f(&s["missed_cycles"]) as u64);
    assert!(misses >= injected && misses <= ticks, "{injected} injected: {s}");
    assert!(missed >= 2 * injected, "{injected} injected: {s}");
    assert!(f(&s["longest_miss_run"]) >= 1.0, "{s}");
}

#[test]
fn a_stopped_controller_counts_the_cycles_it_missed() {
    let _serial = serial();
    // SIGSTOP for at least 1 s at a 20 ms period: at least 1000/20 − 1 = 49 grid starts pass
    // unserved, less 2 for signal-delivery jitter. The exact count is checked on the virtual
    // clock (tests/it/closed_loop.rs, the test of the same name); here the stop may last
    // longer than asked (the test's own thread is late to send SIGCONT on a loaded host) and
    // host stalls add missed cycles of their own: a lower bound.
    let dir = tempfile::tempdir().unwrap();
    let mut stopped_for = Duration::ZERO;
    let s = run_controller_for(
        dir.path(),
        json!({ "period_us": 20000, "deadline_us": 15000 }),
        Value::Null,
        Duration::from_secs(3),
        |pid| {
            let t0 = std::time::Instant::now();
            // SAFETY: signals to our own child.
            unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
            std::thread::sleep(Duration::from_secs(1));
            unsafe { libc::kill(pid as i32, libc::SIGCONT) };
            stopped_for = t0.elapsed();
        },
    );
    assert!(stopped_for >= Duration::from_secs(1));
    let missed = f(&s["missed_cycles"]);
    assert!(missed >= 49.0 - 2.0, "missed cycles {missed} in a stop of {stopped_for:?}: {s}");
    assert!(f(&s["deadline_misses"]) >= 1.0);
}

/// Maximum cooling (the default fail-safe U) quenches this exothermic reactor: from T^d it
/// crosses the unstable 414 K steady state after about 40 s of plant time, and then no U ≥ 0
/// with a 350 K coolant can re-ignite it. The outage here is kept well inside that (a 50 ms
/// timeout and a restart 100 ms after the kill: a few seconds of plant time at
/// HIL_TIME_SCALE, and a slow start of the new process on a loaded host adds little), so the
/// restarted controller has a reactor to bring back.
#[test]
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
    let cfg = controller_config(
        d,
        plant_addr,
        json!({ "sample_timeout_ms": 200, "plant_command_timeout_ms": 50, "period_us": period_us }),
    );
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

/// `rt.spin_us`: the loop wakes early and busy-waits to each start. It still converges,
/// allocates nothing on its real-time thread, and reports the thread's CPU and its overruns.
#[test]
fn a_loop_that_spins_to_its_starts_converges_without_allocating() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let c =
        &run_converged(dir.path(), "spin", json!({ "controller": { "rt": { "spin_us": 200 } } }));
    let ctl = &c["controller"];
    assert_eq!(ctl["rt_thread_allocations"], 0, "{ctl}");
    let cpu = f(&ctl["rt_thread_cpu_percent"]);
    assert!(cpu > 0.0 && cpu <= 100.0, "rt_thread_cpu_percent {cpu}");
    // An overrun is a tick whose early wakeup came too late to spin: at most every tick.
    let (overruns, ticks) = (f(&ctl["spin_overruns"]), f(&ctl["ticks"]));
    // The grid covered the run: ticks served plus the cycles a stall skipped (a count that
    // depends on the host's load; two runs at load 15 served fewer than 2000 of 2500).
    assert!(ticks > 0.0 && ticks + f(&ctl["missed_cycles"]) > 2400.0, "{ctl}");
    assert!(overruns <= ticks, "{ctl}");
}

/// `align`: the ticks follow the samples' phase and wait in the tick for their own sample.
/// The loop converges, allocates nothing, and reports its waits and grid shifts. (How often
/// it waits depends on the machine's timing, so it is not asserted here; the rule for which
/// sample is a tick's own is unit-tested in `rt_loop`, and bench/roundtrip.sh measures it.)
#[test]
fn an_aligned_loop_converges_without_allocating() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let c = &run_converged(
        dir.path(),
        "align",
        json!({ "controller": { "align": { "enabled": true } } }),
    );
    let ctl = &c["controller"];
    assert_eq!(ctl["rt_thread_allocations"], 0, "{ctl}");
    // Some of the 2500 ticks waited (the rule is tested exactly in `rt_loop`); waits are
    // per tick, and a shift takes three samples running off phase.
    let (waited, shifts, ticks) =
        (f(&ctl["waited_for_sample"]), f(&ctl["realignments"]), f(&ctl["ticks"]));
    let grid = ticks + f(&ctl["missed_cycles"]);
    assert!(ticks > 0.0 && grid > 2400.0 && waited > 0.0 && waited <= ticks, "{ctl}");
    assert!(shifts <= ticks / 3.0, "{ctl}");
}

#[test]
fn twenty_percent_loss_with_duplicates_reordering_and_delay_still_converges() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let c = &run_converged(
        dir.path(),
        "lossy",
        json!({ "faults": { "drop_rate": 0.2, "duplicate_rate": 0.05, "reorder_rate": 0.05,
                            "delay_rate": 0.02, "delay_ms": 2.5, "seed": 3 } }),
    );
    let (p, ctl) = (&c["plant"], &c["controller"]);
    let lost = f(&p["faults_dropped"]) / f(&p["samples"]);
    assert!((0.17..0.23).contains(&lost), "drop fraction {lost}");
    assert!(f(&p["faults_delayed"]) > 0.0 && f(&p["faults_reordered"]) > 0.0, "{p}");
    // Every datagram is either used or refused with a reason, never applied twice.
    assert_eq!(
        f(&ctl["samples_ok"]) + f(&ctl["samples_rejected"]),
        f(&p["datagrams_sent"]),
        "{ctl}"
    );
    assert!(f(&ctl["samples_duplicate"]) >= f(&p["faults_duplicated"]), "{ctl}");
}

/// Mixed protocol versions as two real processes: a version-1 plant with a controller on
/// `auto` (which speaks version 2), and the reverse. Each converges like the main job, says
/// which version its peer speaks, and only the `auto` side's datagrams sent before it first
/// heard its peer are refused by the version-1 side (as `version`): each side counts those
/// (`commands_before_peer`, `samples_before_peer`). How many there are depends on how the two
/// start-ups interleave (the controller starts first and its commands queue at the plant's
/// socket until the plant reads: 3 at load 15, 235 in a full run at load 10), so the bound is
/// that count, not a share of the run.
#[test]
fn mixed_protocol_versions_converge_with_the_newer_side_on_auto() {
    let _serial = serial();
    for (name, ctl, plant) in
        [("v1-plant", json!("auto"), json!(1)), ("v1-controller", json!(1), json!("auto"))]
    {
        let dir = tempfile::tempdir().unwrap();
        let c = run_converged(
            dir.path(),
            name,
            json!({ "controller": { "protocol": { "version": ctl } },
                    "plant": { "protocol": { "version": plant } } }),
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
}

/// `cstrctl hil --scenario setpoint-change`: the figures are against the set point in force
/// (the schedule's commands as the controller accepted them), as `sim`'s are: one settling
/// time per accepted change, and an ISE below that of the same plant record against the
/// design point alone (which counts the 150 s at 450 K as a 10.9 K error). How well real
/// processes follow the set point depends on the host's load, so no bound is put on it here;
/// on 2026-12-17 hil gave ISE 0.00099 against sim's 0.00093, settled 13.9 s and 16.9 s after
/// the changes.
#[test]
fn a_hil_run_with_set_point_changes_is_measured_against_the_set_point_in_force() {
    let _serial = serial();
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
