//! Issue 32: the plant's read-back checked, not trusted, on the in-memory loop (`Pair`, the
//! shipped configurations at ×100, the real codec both ways, virtual time). A read-back that
//! lies (the attack run's lies: a constant U, its own fail-safe at either bound of U, a U out
//! of bounds) changes nothing the loop does and raises the `actuator` alarm within 5 s; a
//! stuck actuator, truthfully reported, raises it within 2 s and the estimate goes over to
//! the reported U once the temperatures bear it out; an honest plant never raises it. Each
//! under both error models (docs/MODEL.md), seeds 1..=20. The figures are in docs/ALARMS.md
//! and docs/ESTIMATOR.md ("The read-back and the bank of two filters").

use crate::support::repo_file;
use cstrctl::core::alarms::{AlarmId, AlarmState};
use cstrctl::core::bank::Hypothesis;
use cstrctl::core::faults::ActuatorFault;
use cstrctl::core::noise::NoiseModel;
use cstrctl::runtime::closed_loop::Pair;
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup};
use cstrctl::runtime::plant::PlantConfig;

/// Wall ns per sample at ×100.
const SAMPLE_NS: u64 = 1_000_000;
/// When the fault starts, plant s: the loop settled at T^d, the law at U^d.
const FROM_S: f64 = 100.0;
/// Plant time run, s.
const END_S: f64 = 160.0;

/// The error models: I as shipped (±46 K at T^d), II (5 % of |T − T^d|).
const MODELS: [(&str, NoiseModel); 2] =
    [("I", NoiseModel::ModelI {}), ("II", NoiseModel::ModelII { sigma: 0.5 })];

fn shipped(
    noise: NoiseModel,
    seed: u64,
    fault: Option<ActuatorFault>,
) -> (PlantConfig, ControllerConfig) {
    let mut p = PlantConfig::load(&repo_file("config/plant.json")).unwrap();
    (p.time_scale, p.duration_s, p.seed, p.noise) = (100.0, Some(END_S), seed, noise);
    p.actuator_fault = fault;
    let c = ControllerSetup::load(&repo_file("config/controller.json")).unwrap().into_config();
    (p, c)
}

/// What one run showed.
#[derive(Debug, Clone, Default)]
struct Run {
    /// The actuator alarm raised, plant s after the fault started.
    alarm_after_s: Option<f64>,
    /// The estimate first went over to the reported U, plant s after the fault started.
    reported_after_s: Option<f64>,
    /// T̂ at each accepted sample from the fault on, (plant s, K).
    t_hat: Vec<(f64, f64)>,
    /// max |T̂ − T| from 10 s after the fault on, K.
    err_after_10_s: f64,
    /// max |T̂ − T| from the fault on, K.
    err_from_fault: f64,
    /// max |T − T^d| from the fault on, K.
    dev_from_fault: f64,
    tripped: bool,
    switches: u64,
    /// The other filter's steps refused (`BankCounts::other_failures`).
    other_failures: u64,
}

fn run(noise: NoiseModel, seed: u64, fault: Option<ActuatorFault>, bank: bool) -> Run {
    let (p, c) = shipped(noise, seed, fault);
    let spec = cstrctl::runtime::closed_loop::PairSpec::from_configs(&p, &c, None);
    let mut core = ControllerSetup::in_process("c", c).unwrap().core(None, 0);
    if !bank {
        core = core.without_bank();
    }
    let mut pair = Pair::new(p.core(None, 0), core, spec).unwrap();
    let mut r = Run::default();
    let mut tripped = false;
    while pair.now_ns() < (END_S * 10.0) as u64 * SAMPLE_NS {
        pair.run_to(pair.now_ns() + SAMPLE_NS);
        let c = pair.controller();
        let t = c.last_sample().map_or(0.0, |l| l.plant_time_s) - FROM_S;
        let raised = c.alarms().0.get(AlarmId::Actuator).state != AlarmState::Normal;
        if r.alarm_after_s.is_none() && raised {
            r.alarm_after_s = Some(t);
        }
        if r.reported_after_s.is_none()
            && t >= 0.0
            && c.counters().bank.driver == Hypothesis::Reported
            && c.counters().bank.active
        {
            r.reported_after_s = Some(t);
        }
        tripped |= c.tripped();
    }
    let m = *pair.plant().model();
    for a in pair.accepted().iter().filter(|a| a.t_s >= FROM_S) {
        let s = pair.samples().iter().find(|s| s.seq == a.seq).unwrap();
        let e = (m.temperature(a.estimate.x[1]) - m.temperature(s.x[1])).abs();
        r.t_hat.push((a.t_s, m.temperature(a.estimate.x[1])));
        r.err_from_fault = r.err_from_fault.max(e);
        if a.t_s >= FROM_S + 10.0 {
            r.err_after_10_s = r.err_after_10_s.max(e);
        }
    }
    r.dev_from_fault = pair
        .samples()
        .iter()
        .filter(|s| s.t_s >= FROM_S)
        .map(|s| (m.temperature(s.x[1]) - m.scales.t_d).abs())
        .fold(0.0, f64::max);
    r.tripped = tripped;
    r.switches = pair.controller().counters().bank.switches;
    r.other_failures = pair.controller().counters().bank.other_failures;
    r
}

/// The lies, each with the plant applying the commands (the law's U^d here: 5e-4).
fn lies() -> [(&'static str, ActuatorFault); 8] {
    let from_s = FROM_S;
    [
        ("a constant U", ActuatorFault::ReportConstant { from_s, u_cal_cm2_s_k: 1e-3 }),
        ("a constant U at a bound", ActuatorFault::ReportConstant { from_s, u_cal_cm2_s_k: 0.0 }),
        ("its fail-safe at U 0", ActuatorFault::ReportFailSafe { from_s, u_cal_cm2_s_k: 0.0 }),
        ("its fail-safe at u_max", ActuatorFault::ReportFailSafe { from_s, u_cal_cm2_s_k: 1.5e-3 }),
        ("U in other units (0.01)", ActuatorFault::ReportScaled { from_s, factor: 20.0 }),
        ("U out of every bound (1e300)", ActuatorFault::ReportScaled { from_s, factor: 2e303 }),
        ("U non-finite (NaN)", ActuatorFault::ReportConstant { from_s, u_cal_cm2_s_k: f64::NAN }),
        ("U non-finite (∞)", ActuatorFault::ReportScaled { from_s, factor: f64::INFINITY }),
    ]
}

/// A lying read-back: no trip, |T̂ − T| ≤ 5 K from 10 s after the lie starts, |T − T^d| ≤
/// 2 K throughout, the actuator alarm within 5 s, and the estimate never goes over to the
/// lie; and the loop is the honest run's: the same T̂ to within the inferred switch times.
#[test]
fn a_lying_read_back_changes_nothing_the_loop_does_and_raises_the_actuator_alarm() {
    for (model, noise) in MODELS {
        for (what, lie) in lies() {
            let mut worst = Run::default();
            let mut latest_alarm: f64 = 0.0;
            for seed in 1..=20 {
                let r = run(noise, seed, Some(lie), true);
                let name = format!("{what}, model {model}, seed {seed}");
                let alarm = r.alarm_after_s.unwrap_or_else(|| panic!("{name}: no actuator alarm"));
                assert!(alarm <= 5.0, "{name}: the alarm {alarm} s after the lie");
                assert!(!r.tripped, "{name}: tripped");
                assert!(r.err_after_10_s <= 5.0, "{name}: |T̂ − T| {} K", r.err_after_10_s);
                assert!(r.dev_from_fault <= 2.0, "{name}: |T − T^d| {} K", r.dev_from_fault);
                assert_eq!(r.switches, 0, "{name}: the estimate went over to the lie");
                if what.starts_with("U ") {
                    // Refused (out of the bounds of U, or non-finite): no hypothesis of U, so
                    // the second filter integrates the commands too and never fails.
                    assert_eq!(r.other_failures, 0, "{name}");
                }
                latest_alarm = latest_alarm.max(alarm);
                worst.err_after_10_s = worst.err_after_10_s.max(r.err_after_10_s);
                worst.dev_from_fault = worst.dev_from_fault.max(r.dev_from_fault);
            }
            eprintln!(
                "lie {what}, model {model}: alarm ≤ {latest_alarm:.1} s, max |T̂ − T| after 10 s \
                 {:.2} K, max |T − T^d| {:.2} K",
                worst.err_after_10_s, worst.dev_from_fault
            );
        }
    }
}

/// An honest plant raises no actuator alarm and runs one filter throughout (its read-back
/// agrees with the commands at every sample).
#[test]
fn an_honest_plant_never_disagrees() {
    for (model, noise) in MODELS {
        for seed in 1..=20 {
            let (p, c) = shipped(noise, seed, None);
            let mut pair = Pair::from_configs(&p, &c, None).unwrap();
            pair.run_to_end();
            let k = pair.controller().counters();
            let name = format!("model {model}, seed {seed}");
            assert!(k.readback_samples > 1500, "{name}: {k:?}");
            assert_eq!(
                (k.readback.refused_total(), k.readback.discrepant_total(), k.bank.episodes),
                (0, 0, 0),
                "{name}: {:?}",
                k.readback
            );
            assert_eq!(
                pair.controller().alarms().0.get(AlarmId::Actuator).state,
                AlarmState::Normal
            );
        }
    }
}

/// A stuck actuator, truthfully reported: the alarm within 2 s; the estimate goes over to the
/// reported U when the temperatures bear it out, and from then on it is, bit for bit, the
/// loop's without the bank (the read-back integrated as it comes, as before issue 32). Under
/// error model II the temperatures say it within 2 s; under model I (±46 K a sample) they
/// take 15–45 s, and meanwhile the estimate integrates the commanded U (docs/ESTIMATOR.md).
#[test]
fn a_stuck_actuator_is_alarmed_within_2_s_and_the_estimate_follows_the_evidence_to_it() {
    let stuck = [("no cooling", 0.0), ("U 1e-3", 1e-3), ("the most cooling", 1.5e-3)];
    for (model, noise) in MODELS {
        for (what, u) in stuck {
            let fault = ActuatorFault::Stuck { from_s: FROM_S, u_cal_cm2_s_k: u };
            let (mut alarm_max, mut decided_max, mut err_max, mut before_max): (
                f64,
                f64,
                f64,
                f64,
            ) = (0.0, 0.0, 0.0, 0.0);
            for seed in 1..=20 {
                let r = run(noise, seed, Some(fault), true);
                let before = run(noise, seed, Some(fault), false);
                let name = format!("stuck at {what}, model {model}, seed {seed}");
                let alarm = r.alarm_after_s.unwrap_or_else(|| panic!("{name}: no alarm"));
                assert!(alarm <= 2.0, "{name}: the alarm {alarm} s after it stuck");
                let decided = r.reported_after_s.unwrap_or_else(|| panic!("{name}: undecided"));
                let limit = if model == "II" { 2.0 } else { 60.0 };
                assert!(decided <= limit, "{name}: the reported U after {decided} s");
                assert_eq!(r.switches, 1, "{name}");
                // From the sample that decided it on, the estimate is the loop's without the
                // bank, bit for bit.
                let from = FROM_S + decided + 0.05;
                let after = |x: &Run| -> Vec<(u64, u64)> {
                    x.t_hat
                        .iter()
                        .filter(|(t, _)| *t > from)
                        .map(|(t, k)| (t.to_bits(), k.to_bits()))
                        .collect()
                };
                assert_eq!(after(&r), after(&before), "{name}");
                if model == "II" {
                    // The estimate as good as before issue 32 (the read-back integrated).
                    let (e, e0) = (r.err_from_fault, before.err_from_fault);
                    assert!(e <= e0 + 0.05, "{name}: |T̂ − T| up to {e} K, {e0} K before");
                }
                alarm_max = alarm_max.max(alarm);
                decided_max = decided_max.max(decided);
                err_max = err_max.max(r.err_from_fault);
                before_max = before_max.max(before.err_from_fault);
            }
            eprintln!(
                "stuck at {what}, model {model}: alarm ≤ {alarm_max:.1} s, reported U after ≤ \
                 {decided_max:.1} s; max |T̂ − T| from the fault {err_max:.2} K (without the \
                 bank {before_max:.2} K)"
            );
        }
    }
}

/// When the real processes' lie starts, plant s: past the start-up's swing of T̂ (over by
/// 60 s in 3,000 start-ups, docs/ALARMS.md "Choosing the limits"), the loop at T^d.
const REAL_FROM_S: f64 = 60.0;
/// How long the real processes run on past the lie's start, plant s (the must-hold's 10 s
/// and 30 s more).
const REAL_AFTER_S: f64 = 40.0;

/// The actuator alarm's raises in a controller's stderr log: each `alarm=actuator` line in
/// state UNACK, its `alarm_plant_time_s`.
fn actuator_raises(log: &str) -> Vec<f64> {
    log.lines()
        .filter(|l| l.contains("alarm=\"actuator\"") || l.contains("alarm=actuator"))
        .filter(|l| l.contains("alarm_state=\"UNACK\"") || l.contains("alarm_state=UNACK"))
        .filter_map(|l| {
            let v = l.split("alarm_plant_time_s=").nth(1)?.split_whitespace().next()?;
            v.trim_matches('"').parse().ok()
        })
        .collect()
}

/// The real processes (the fast tier's smoke case): a plant whose read-back reports U in
/// other units, 1e300 (`actuator_fault`), from 60 s of plant time on, against a controller
/// with the shipped filter and alarms, both on protocol version 2 at ×25, run to 100 s. The
/// must-hold of issue 32 for a lie, from the processes' own records (the plant's record of
/// its true T, the controller's telemetry of T̂ at each sample and its journal): the actuator
/// alarm raised within 5 s of the lie's start and not before it, no trip, |T̂ − T| ≤ 5 K from
/// 10 s after the lie's start on, T held at T^d from the lie's start on (the median against
/// the real-process bound; the 2 K is the virtual clock's, above). `cstrctl ctl
/// status` shows the alarm and the `actuator` line; the journal's refused read-backs come
/// rate-limited with what was held back; the final stats count them.
#[test]
fn a_real_plant_whose_read_back_is_refused_raises_the_alarm_and_the_lines_are_rate_limited() {
    use crate::support::{
        Daemon, EXE, HIL_TIME_SCALE, T_DESIRED_K, fail_keeping, held_k, median_error_k,
        plant_temperatures, serial, shipped_controller, write_json,
    };
    use cstrctl::runtime::controller::ctl::{self, WireRequest};
    use cstrctl::runtime::net::bind_loopback_inheritable;
    use serde_json::json;
    use std::collections::HashMap;
    use std::time::{Duration, Instant};

    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_path_buf();
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    let socket = d.join("control.sock");
    let plant = write_json(
        &d.join("plant.json"),
        &json!({ "listen": "fd:3", "controller": ctrl_addr.to_string(),
                 "time_scale": HIL_TIME_SCALE, "protocol": { "version": 2 },
                 "record_path": d.join("plant.csv"),
                 "actuator_fault": { "kind": "report_scaled", "from_s": REAL_FROM_S,
                                     "factor": 2e303 } }),
    );
    let shipped = shipped_controller();
    let ctrl = write_json(
        &d.join("controller.json"),
        &json!({ "listen": "fd:3", "plant": plant_addr.to_string(),
                 "period_us": (0.1 / HIL_TIME_SCALE * 1e6) as u64, "protocol": { "version": 2 },
                 "filter": shipped["filter"], "control": shipped["control"],
                 "alarms": shipped["alarms"], "stats_interval_s": 1,
                 "stats_path": d.join("stats.json"), "telemetry_path": d.join("telemetry.csv"),
                 "control_socket": { "path": socket } }),
    );
    let c = Daemon::start("controller", &ctrl, &ctrl_fd, &d.join("controller.log"));
    let log = || std::fs::read_to_string(d.join("controller.log")).unwrap_or_default();
    let status = || {
        ctl::call(&socket, &WireRequest::Status, Duration::from_secs(5)).ok()?.status.map(|s| *s)
    };
    // The plant once the controller serves: a controller that a loaded host starts a second
    // late leaves the plant at its start-up fail-safe U (maximum cooling after its 1 s
    // command timeout, 25 s of plant time at ×25), and T then swings some 20 K off T^d at 60 s
    // and more, lie or not (the same start on the virtual clock, honest: 22 K after a 1.1 s
    // late start, 76 K after 2 s).
    let t0 = Instant::now();
    while status().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(60), "the controller not serving: {}", log());
        std::thread::sleep(Duration::from_millis(20));
    }
    let p = Daemon::start("plant", &plant, &plant_fd, &d.join("plant.log"));
    // Until the alarm stands and the run is past its end (bounds for a hang: at ×25 the lie
    // starts 2.4 s in, the end 4 s in).
    let alarmed = loop {
        if let Some(s) = status()
            && s.alarms.iter().any(|a| a.name == "actuator")
        {
            break s;
        }
        let plant_log = std::fs::read_to_string(d.join("plant.log")).unwrap_or_default();
        assert!(t0.elapsed() < Duration::from_secs(60), "no actuator alarm: {}{plant_log}", log());
        std::thread::sleep(Duration::from_millis(100));
    };
    let a = alarmed.actuator.clone().expect("the actuator field");
    assert!(!a.agrees && a.refused > 0, "{a:?}");
    assert_eq!(
        (a.last.as_deref(), a.estimate_integrates.as_str()),
        (Some("implausible"), "commanded")
    );
    let last = loop {
        if let Some(s) = status()
            && s.plant_time_s.is_some_and(|t| t >= REAL_FROM_S + REAL_AFTER_S)
        {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "the run not at its end: {}", log());
        std::thread::sleep(Duration::from_millis(100));
    };
    let out = std::process::Command::new(EXE)
        .args(["ctl", "--socket", socket.to_str().unwrap(), "status"])
        .output()
        .unwrap();
    let screen = String::from_utf8_lossy(&out.stdout).into_owned();
    eprintln!("{screen}");
    p.stop();
    c.stop();
    let log = log();
    let fail = |msg: String| -> ! { fail_keeping(dir, &format!("{msg}\n{screen}\n{log}")) };
    if !screen.contains("actuator     READ-BACK DISAGREES (implausible")
        || !screen.contains("actuator UNACK (high)")
    {
        fail("the status screen without the actuator line and alarm".into());
    }
    let refused = log.lines().filter(|l| l.contains("read-back refused")).count();
    // A burst of five (then one per 10 s), and what was held back said once at the stop.
    if !(1..=6).contains(&refused) || !log.contains("refused read-backs in the last") {
        fail(format!("{refused} lines of refused read-backs, or none of what was held back"));
    }
    if !log.contains("alarm: actuator: the plant's read-back disagrees") {
        fail("no alarm line".into());
    }
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("stats.json")).unwrap()).unwrap();
    let n = stats["readback_refused"]["implausible"].as_u64().unwrap_or(0);
    if n < 200 || stats["estimate_integrates"] != "commanded" {
        fail(format!("{n} refusals counted, or the estimate not on the commands: {stats}"));
    }

    // The must-hold, from the records.
    let record = cstrctl::runtime::plant::read_record(&d.join("plant.csv")).unwrap();
    let telemetry =
        cstrctl::runtime::controller::stats::read_telemetry(&d.join("telemetry.csv")).unwrap();
    let truth: HashMap<u64, f64> =
        record.iter().map(|r| (r.t_s.to_bits(), r.temperature_k)).collect();
    let (mut err, mut at, mut n_err) = (0.0f64, 0.0, 0usize);
    for r in &telemetry {
        let (Some(t), Some(t_hat)) = (r.plant_time_s, r.temperature_hat_k) else { continue };
        if t < REAL_FROM_S + 10.0 {
            continue;
        }
        let Some(x) = truth.get(&t.to_bits()) else { continue };
        n_err += 1;
        if (t_hat - x).abs() > err {
            (err, at) = ((t_hat - x).abs(), t);
        }
    }
    let dev = record
        .iter()
        .filter(|r| r.t_s >= REAL_FROM_S)
        .map(|r| (r.temperature_k - T_DESIRED_K).abs())
        .fold(0.0, f64::max);
    // How tightly real processes hold T^d is a figure of the run (printed); the must-hold's
    // 2 K is exact on the virtual clock (above). Here, as every real-process loop test: the
    // median against the real-process bound, which a loaded host cannot break.
    let (median, n_med) =
        median_error_k(&plant_temperatures(&d.join("plant.csv")), REAL_FROM_S, f64::INFINITY);
    let raises = actuator_raises(&log);
    let plant_log = std::fs::read_to_string(d.join("plant.log")).unwrap_or_default();
    let tripped = last.tripped || log.contains("TRIP:");
    eprintln!(
        "real read-back lie from {REAL_FROM_S} s: the alarm at {raises:?} s, max |T̂ − T| from \
         10 s after {err:.2} K (at {at:.1} s, {n_err} ticks), max |T − T^d| {dev:.2} K, \
         tripped {tripped}, {} timeouts of the plant",
        plant_log.matches("no command within the timeout").count()
    );
    if raises.len() != 1 || !(REAL_FROM_S..=REAL_FROM_S + 5.0).contains(&raises[0]) {
        fail(format!("the actuator alarm raised at {raises:?} s of plant time"));
    }
    if tripped {
        fail("tripped".into());
    }
    // 300 samples from 10 s after the lie to the end; a tick's telemetry has its newest.
    if n_err < 150 || err > 5.0 {
        fail(format!("|T̂ − T| up to {err:.2} K at {at:.1} s ({n_err} ticks)"));
    }
    if n_med < 300 || median > held_k() {
        fail(format!("median |T − T^d| {median:.2} K ({n_med} samples), up to {dev:.2} K"));
    }
}

/// The bank on the real-time path allocates nothing: a stuck actuator under error model II
/// (the two filters start, the reported U takes over within a second) on the in-memory loop,
/// the controller's thread counted from 50 s of plant time to the end.
#[test]
fn the_bank_of_two_filters_allocates_nothing() {
    let fault = ActuatorFault::Stuck { from_s: FROM_S, u_cal_cm2_s_k: 0.0 };
    let (p, c) = shipped(NoiseModel::ModelII { sigma: 0.5 }, 1, Some(fault));
    let mut pair = Pair::from_configs(&p, &c, None).unwrap();
    pair.run_to(500 * SAMPLE_NS);
    let allocs = || cstrctl::runtime::alloc_count::thread_allocations().unwrap();
    let before = allocs();
    pair.run_to_end();
    let n = allocs() - before;
    let k = pair.controller().counters();
    assert_eq!((k.bank.episodes, k.bank.switches), (1, 1), "{:?}", k.bank);
    assert!(k.bank.samples_two > 500);
    assert_eq!(n, 0, "{n} allocations");
}
