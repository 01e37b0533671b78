//! Issue 32, the safe state: trips and the operator's mode survive a restart, a reload cannot
//! weaken the safe state, the mode line says TRIPPED first, and what a restart restores is in
//! the recording so a replay is bit for bit. On the virtual clock (`Pair`, the daemon's loop on
//! `VirtualClock`) where the assertion is exact, and one real-process case per mechanism
//! (a controller and plant on loopback, SIGKILL and a restart, SIGHUP, `check-config`).

use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cstrctl::core::alarms::{AlarmId, AlarmState};
use cstrctl::core::operator::{Request, validate};
use cstrctl::core::persisted::Persisted;
use cstrctl::core::protocol::{self, Mode, Sample};
use cstrctl::offline::replay::{self, Options};
use cstrctl::runtime::closed_loop::Pair;
use cstrctl::runtime::controller::ctl::{self, StatusReport, WireRequest};
use cstrctl::runtime::controller::state;
use cstrctl::runtime::controller::virtual_rt::VirtualClock;
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup, build_loop};
use cstrctl::runtime::net::bind_loopback_inheritable;
use cstrctl::runtime::plant::PlantConfig;
use cstrctl::runtime::recorder::{self, RecorderSpec, WriterSetup};
use serde_json::{Value, json};

use crate::support::{Daemon, EXE, HIL_TIME_SCALE, repo_file, serial, write_json};

/// Wall ns per sample at ×100 (0.1 s of plant time per sample).
const SAMPLE_NS: u64 = 1_000_000;

fn shipped(duration_s: f64) -> (PlantConfig, ControllerConfig) {
    let mut p = PlantConfig::load(&repo_file("config/plant.json")).unwrap();
    (p.time_scale, p.duration_s, p.seed) = (100.0, Some(duration_s), 1);
    let c = ControllerSetup::load(&repo_file("config/controller.json")).unwrap().into_config();
    (p, c)
}

/// The shipped loop with an operator's mistake: U = 0 (no cooling) by hand at 100 s; run until
/// the trip holds. The attack run: the reactor runs away and the trip on T̂ fires.
fn tripped_pair() -> (Pair, ControllerSetup) {
    let (p, c) = shipped(1200.0);
    let setup = ControllerSetup::new("the shipped controller", c.clone()).unwrap();
    let mut pair = Pair::from_configs(&p, &c, None).unwrap();
    let zero = Request::Manual { u_cal_cm2_s_k: 0.0 };
    let cmd = validate(zero, &setup.model(), &setup.operator_limits(), 1).unwrap();
    pair.schedule_operator([(100.0, cmd)]);
    while !pair.controller().tripped() {
        assert!(pair.now_ns() < 400 * 10 * SAMPLE_NS, "no trip by 400 s");
        pair.run_to(pair.now_ns() + SAMPLE_NS);
    }
    (pair, setup)
}

/// The operator's acknowledgement, validated as the control socket validates it.
fn ack(setup: &ControllerSetup) -> cstrctl::core::operator::OperatorCommand {
    validate(Request::Ack, &setup.model(), &setup.operator_limits(), 2).unwrap()
}

/// The core a restarted daemon builds: the configuration's, started from `file` as
/// `state::plan` reads it (None: no state file).
fn restarted_core(
    setup: &ControllerSetup,
    now_ns: u64,
    file: Option<cstrctl::core::persisted::StateFile>,
) -> cstrctl::core::controller::ControllerCore {
    let mut core = setup.core(None, now_ns);
    let plan = state::plan(setup, Path::new("state.json"), Ok(file)).unwrap();
    state::apply(&mut core, &plan);
    core
}

/// Issue 32's point 5: a controller killed while tripped came back without the trip, and with
/// its T̂ from the prior near T^d it did not trip again. Restarted from the saved state it is
/// tripped from its first command: maximum cooling in every command after the restart until
/// the acknowledgement once the trip is latched; manual mode comes back too.
#[test]
fn a_controller_restarted_while_tripped_is_still_tripped_until_acknowledged() {
    let (mut pair, setup) = tripped_pair();
    let u_max = setup.config().control.u_upper_cal_cm2_s_k;
    let trip_s = pair.controller().last_sample().unwrap().plant_time_s;
    let (view, _) = pair.controller().alarms();
    assert_eq!(view.get(AlarmId::EstimateHighHigh).state, AlarmState::Unacknowledged);
    // What the daemon's drain writes at the trip.
    let saved = Persisted::of(&view, &pair.controller().operator_view()).to_file(1);
    // The same run again (it is deterministic), restarted without the saved state.
    let (mut without, _) = tripped_pair();
    // Killed 1 s after the trip and restarted (a new core; its sequence numbers start over).
    pair.run_to(pair.now_ns() + 10 * SAMPLE_NS);
    let now = pair.now_ns();
    pair.restart_controller(restarted_core(&setup, now, Some(saved)));
    without.run_to(now);
    without.restart_controller(restarted_core(&setup, now, None));
    let first = pair.ticks().len();
    pair.run_to(now + 600 * SAMPLE_NS);
    without.run_to(now + 600 * SAMPLE_NS);
    assert!(pair.controller().tripped());
    assert_eq!(
        pair.controller().operator_view().authority,
        cstrctl::core::operator::Authority::Manual
    );
    let after = &pair.ticks()[first..];
    assert!(
        after.iter().all(|t| t.command.u_cal_cm2_s_k == u_max && t.command.mode == Mode::FailSafe),
        "maximum cooling in every command after the restart"
    );
    // Without the saved state (the defect): the fresh core knows no trip, runs the
    // law in auto from its prior, and does not hold the most cooling.
    assert!(!without.controller().tripped(), "a fresh core does not know the trip");
    assert!(without.ticks()[first..].iter().any(|t| t.command.u_cal_cm2_s_k < u_max));
    // The operator's way out: auto, then the acknowledgement once the trip is latched.
    let mut restarted = pair;
    let auto = validate(Request::Auto, &setup.model(), &setup.operator_limits(), 1).unwrap();
    restarted.operate(&auto);
    let (view, _) = restarted.controller().alarms();
    let st = view.get(AlarmId::EstimateHighHigh).state;
    assert_eq!(st, AlarmState::Latched, "cooled below 475 K for 5 s after the trip at {trip_s} s");
    restarted.operate(&ack(&setup));
    assert_eq!(restarted.controller().alarms().1, Some(restarted.now_ns()), "it changed an alarm");
    assert!(!restarted.controller().tripped());
}

/// A start whose saved state cannot be read trips (`state_unknown`), whatever the reactor
/// does, until an acknowledgement once latched (at the first sample).
#[test]
fn a_start_from_an_unreadable_state_file_trips_until_acknowledged() {
    let (p, c) = shipped(60.0);
    let setup = ControllerSetup::new("the shipped controller", c.clone()).unwrap();
    let mut pair = Pair::from_configs(&p, &c, None).unwrap();
    let mut core = setup.core(None, 0);
    let plan =
        state::plan(&setup, Path::new("s.json"), Err("not a state file: EOF".into())).unwrap();
    state::apply(&mut core, &plan);
    pair.restart_controller(core);
    pair.run_to(30 * 10 * SAMPLE_NS);
    let (view, _) = pair.controller().alarms();
    assert_eq!(view.get(AlarmId::StateUnknown).state, AlarmState::Latched);
    let u_max = c.control.u_upper_cal_cm2_s_k;
    assert!(pair.ticks().iter().all(|t| t.command.u_cal_cm2_s_k == u_max));
    pair.operate(&ack(&setup));
    assert!(!pair.controller().tripped());
}

/// Issue 32's point 4: `control.u_upper_cal_cm2_s_k: 0` (or any other value) reloaded while
/// tripped sent the trip to no cooling. Refused by the reload's check; and a reconfiguration
/// that got through would leave the trip's U as it was.
#[test]
fn sighup_cannot_remove_cooling_while_tripped() {
    let (mut pair, setup) = tripped_pair();
    let u_max = setup.config().control.u_upper_cal_cm2_s_k;
    for u in [0.0, 5e-4] {
        let mut c = setup.config().clone();
        c.control.u_upper_cal_cm2_s_k = u;
        match ControllerSetup::new("c.json", c) {
            Err(e) => assert!(u == 0.0 && e.to_string().contains("outside the bounds"), "{e}"),
            Ok(new) => {
                let e = setup.check_reload(&new).unwrap_err().to_string();
                assert!(
                    e.contains("control.u_upper_cal_cm2_s_k (0.0015 → 0.0005: the trip's U"),
                    "{e}"
                );
                pair.reconfigure(&new.reconfig());
            }
        }
    }
    let from = pair.ticks().len();
    pair.run_to(pair.now_ns() + 100 * SAMPLE_NS);
    assert!(pair.controller().tripped());
    assert!(pair.ticks()[from..].iter().all(|t| t.command.u_cal_cm2_s_k == u_max));
}

/// The daemon's own loop on the virtual clock, started from a saved trip and recorded through
/// the real writer with the restored state in the header: the replay starts from the same
/// state and is bit for bit; a replay that ignores the header differs at the first command.
#[test]
fn a_restored_start_is_recorded_and_replayed_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ControllerConfig {
        recorder: RecorderSpec { enabled: true, dir: dir.path().join("rec"), ..Default::default() },
        alarms: cstrctl::core::alarms::AlarmsSpec { enabled: true, ..Default::default() },
        ..ControllerConfig::default()
    };
    let setup = ControllerSetup::new("c.json", cfg.clone()).unwrap();
    let mut saved =
        Persisted::of(&setup.core(None, 0).alarms().0, &setup.core(None, 0).operator_view());
    saved.alarms[0] = AlarmState::Latched;
    let plan = state::plan(&setup, Path::new("s.json"), Ok(Some(saved.to_file(7)))).unwrap();
    let (clock, mut socket) = VirtualClock::with_socket(0);
    let mut buf = [0u8; protocol::MAX_DATAGRAM];
    for k in 0..600u64 {
        let at = k * 1_000_000 + 300_000;
        let s = Sample {
            seq: k,
            plant_time_s: k as f64 * 0.1,
            temperature_k: 461.0,
            sent_unix_ns: clock.unix_at(at),
        };
        let n = protocol::encode_sample(&s, None, &mut buf);
        socket.deliver(at, cfg.plant, &buf[..n]);
    }
    let mut core = setup.core(None, 0);
    state::apply(&mut core, &plan);
    let (mut rt_loop, _ends) = build_loop(&setup, clock, socket, None, core);
    rt_loop.socket.stop_after(500, rt_loop.stop.clone());
    let (tx, rx) = recorder::queue(cfg.recorder.queue_capacity);
    rt_loop.recorder = Some(tx);
    let (_json_tx, json_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let ws = WriterSetup {
        spec: cfg.recorder.clone(),
        run_id: "00000000000000000032".into(),
        core_start_ns: 0,
        key_fingerprint: None,
        config: serde_json::to_value(&cfg).unwrap(),
        restored: Some(plan.restored.clone()),
    };
    let writer = recorder::spawn_writer(ws, rx, json_rx, stop.clone()).unwrap();
    let exit = rt_loop.run();
    stop.store(true, Ordering::Release);
    writer.join().unwrap();
    assert!(exit.core.tripped(), "the latched trip holds through the run");
    let files = recorder::list_files(&dir.path().join("rec")).unwrap();
    let l = replay::load(&files).unwrap();
    let o = replay::replay(&l, Options::default()).unwrap();
    assert!(o.exact(), "{}", replay::text(&o, None));
    assert!(
        o.restored
            .as_deref()
            .unwrap()
            .starts_with("restored: TRIPPED (estimate_high_high LATCHED)")
    );
    assert!(replay::text(&o, None).contains("start: restored: TRIPPED"));
    let mut bare = l;
    bare.header.restored = None;
    let o = replay::replay(&bare, Options::default()).unwrap();
    assert_eq!(o.mismatch.map(|m| m.tick), Some(0), "without the restored state");
}

// ---------------------------------------------------------------------------------------
// Real processes.

/// `check-config` refuses the issue's `operator.setpoint_max_k: 500` with the trip at 480 K,
/// naming the fields, the values and the margins, exit status 1.
#[test]
fn check_config_refuses_a_set_point_range_that_reaches_the_trip() {
    let dir = tempfile::tempdir().unwrap();
    let mut c: Value = crate::support::shipped_controller();
    c["operator"]["setpoint_max_k"] = json!(500);
    let f = write_json(&dir.path().join("c.json"), &c);
    let o = Command::new(EXE).args(["check-config", f.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    for want in [
        "field `operator.setpoint_max_k` = 500: allowed: at most 465 K",
        "alarms.estimate_high_high.limit_k (480 K) less operator.estimate_margin_k (5 K)",
    ] {
        assert!(err.contains(want), "{want} in {err}");
    }
}

/// A plant and a controller on loopback, the controller with a state file and a recorder in
/// `dir`; the controller can be killed and started again on its own port.
struct Live {
    dir: std::path::PathBuf,
    ctrl_addr: std::net::SocketAddr,
    plant: Daemon,
    ctrl: Option<Daemon>,
    socket: std::path::PathBuf,
}

impl Live {
    fn start(dir: &Path) -> Live {
        let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
        let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
        let socket = dir.join("control.sock");
        let plant_cfg = write_json(
            &dir.join("plant.json"),
            &json!({ "listen": "fd:3", "controller": ctrl_addr.to_string(),
                     "time_scale": HIL_TIME_SCALE, "record_path": null, "summary_path": null }),
        );
        let mut c = crate::support::shipped_controller();
        for (k, v) in [
            ("listen", json!("fd:3")),
            ("plant", json!(plant_addr.to_string())),
            ("stats_path", Value::Null),
            ("control_socket", json!({ "path": socket })),
            ("state_path", json!(dir.join("state.json"))),
            ("recorder", json!({ "enabled": true, "dir": dir.join("rec") })),
        ] {
            c[k] = v;
        }
        // No HTTP endpoint: the shipped one binds a shipped port.
        c.as_object_mut().unwrap().remove("http");
        write_json(&dir.join("controller.json"), &c);
        let plant = Daemon::start("plant", &plant_cfg, &plant_fd, &dir.join("plant.log"));
        let mut live = Live { dir: dir.to_path_buf(), ctrl_addr, plant, ctrl: None, socket };
        live.start_controller(ctrl_fd, "controller-1.log");
        live
    }

    fn start_controller(&mut self, fd: std::os::fd::OwnedFd, log: &str) {
        let cfg = self.dir.join("controller.json");
        self.ctrl = Some(Daemon::start("controller", &cfg, &fd, &self.dir.join(log)));
        self.wait("the control socket", Duration::from_secs(20), |_| true);
    }

    /// Kill the controller (SIGKILL: a crash, nothing cleaned up) and start a new one on the
    /// same address and config.
    fn crash_and_restart(&mut self, log: &str) {
        let mut c = self.ctrl.take().unwrap();
        c.0.kill().unwrap();
        c.0.wait().unwrap();
        let s = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::DGRAM, None).unwrap();
        s.bind(&self.ctrl_addr.into()).unwrap();
        self.start_controller(s.into(), log);
    }

    fn status(&self) -> Option<StatusReport> {
        let r = ctl::call(&self.socket, &WireRequest::Status, Duration::from_secs(5)).ok()?;
        r.status.map(|s| *s)
    }

    fn wait(
        &self,
        what: &str,
        limit: Duration,
        ok: impl Fn(&StatusReport) -> bool,
    ) -> StatusReport {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.status().filter(|s| ok(s)) {
                return s;
            }
            assert!(
                t0.elapsed() < limit,
                "{what}: not within {limit:?}: {}",
                self.log("controller-1.log")
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn ctl(&self, args: &[&str]) -> (bool, String) {
        let o = Command::new(EXE)
            .args(["ctl", "--socket", self.socket.to_str().unwrap()])
            .args(args)
            .output()
            .unwrap();
        let text =
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
        (o.status.success(), text)
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(name)).unwrap_or_default()
    }
}

/// The real thing, at the plant's ×25: manual U = 0 runs the reactor away and the trip fires;
/// the mode line says TRIPPED first (MANUAL still set under it) with the time to act; a SIGHUP
/// moving the upper bound of U is refused by name and the trip keeps the most cooling; the
/// controller killed (SIGKILL) and started again is tripped and manual from its first status,
/// says so in its journal and status; auto, then the acknowledgement once latched, release
/// it; the restarted run's recording replays bit for bit from the restored state.
#[test]
fn a_tripped_controller_killed_and_restarted_is_still_tripped() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let mut live = Live::start(dir.path());
    live.wait("normal operation", Duration::from_secs(30), |s| {
        s.samples_ok > 50 && s.mode == "auto"
    });
    let (ok, text) = live.ctl(&["manual", "0"]);
    assert!(ok, "{text}");
    let s = live.wait("the trip", Duration::from_secs(30), |s| s.tripped);
    assert_eq!(s.mode, "tripped");
    let (_, screen) = live.ctl(&["status"]);
    let mode_line = screen.lines().find(|l| l.starts_with("mode ")).unwrap().to_string();
    assert!(
        mode_line.starts_with("mode         TRIPPED (maximum cooling, U 0.0015, until acknowledged once clear), MANUAL (U 0)"),
        "{mode_line}"
    );
    assert!(screen.contains("time to act  "), "{screen}");
    assert!(
        screen.contains(&format!(
            "state        saved to {}",
            dir.path().join("state.json").display()
        )),
        "{screen}"
    );
    // SIGHUP with less cooling: refused by name; the trip's U stays.
    let cfg = dir.path().join("controller.json");
    let mut c: Value = serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    c["control"]["u_upper_cal_cm2_s_k"] = json!(0.001);
    write_json(&cfg, &c);
    let pid = live.ctrl.as_ref().unwrap().0.id() as i32;
    // SAFETY: kill(2) on the child's pid.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGHUP) }, 0);
    let t0 = Instant::now();
    while !live
        .log("controller-1.log")
        .contains("control.u_upper_cal_cm2_s_k (0.0015 → 0.001: the trip's U")
    {
        assert!(t0.elapsed() < Duration::from_secs(10), "{}", live.log("controller-1.log"));
        std::thread::sleep(Duration::from_millis(50));
    }
    c["control"]["u_upper_cal_cm2_s_k"] = json!(0.0015);
    write_json(&cfg, &c);
    let s = live.status().unwrap();
    assert_eq!((s.tripped, s.u_cal_cm2_s_k), (true, Some(0.0015)));
    // The crash and the restart.
    live.crash_and_restart("controller-2.log");
    let s = live.status().unwrap();
    assert!(s.tripped, "tripped from the start: {s:?}");
    assert_eq!((s.mode.as_str(), s.manual_u_cal_cm2_s_k), ("tripped", Some(0.0)));
    let restored = s.state.as_ref().and_then(|st| st.restored.clone()).unwrap();
    assert!(restored.starts_with("TRIPPED (estimate_high_high"), "{restored}");
    assert!(restored.contains("manual U 0"), "{restored}");
    assert!(live.log("controller-2.log").contains("restarted from the saved state: TRIPPED"));
    let s =
        live.wait("samples to the new controller", Duration::from_secs(20), |s| s.samples_ok > 20);
    assert!(s.tripped && s.u_cal_cm2_s_k == Some(0.0015), "{s:?}");
    // The way out: auto, then the ack once the trip is latched (T̂ below 475 K for 5 s).
    assert!(live.ctl(&["auto"]).0);
    let s = live.wait("the trip latched", Duration::from_secs(60), |s| {
        s.alarms.iter().any(|a| a.name == "estimate_high_high" && a.state == "LATCHED")
    });
    assert!(s.tripped);
    let (ok, text) = live.ctl(&["ack"]);
    assert!(ok, "{text}");
    let s = live.wait("released", Duration::from_secs(5), |s| !s.tripped);
    assert_eq!(s.mode, "auto");
    let saved = state::read(&dir.path().join("state.json")).unwrap().unwrap().state().unwrap();
    assert!(!saved.tripped(), "the release is saved too: {saved:?}");
    live.ctrl.take().unwrap().stop();
    live.plant.stop();
    // The restarted run's recording: from the restored state, bit for bit.
    let files = recorder::list_files(&dir.path().join("rec")).unwrap();
    let newest =
        files.iter().filter_map(|f| recorder::parse_file_name(f)).map(|(r, _)| r).max().unwrap();
    let run: Vec<_> = files
        .iter()
        .filter(|f| recorder::parse_file_name(f).is_some_and(|(r, _)| r == newest))
        .cloned()
        .collect();
    let o = replay::replay(&replay::load(&run).unwrap(), Options::default()).unwrap();
    assert!(o.exact(), "{}", replay::text(&o, None));
    assert!(o.restored.unwrap().starts_with("restored: TRIPPED"));
}

/// A controller started with a state file that is not one trips with `state_unknown` and says
/// why, in the journal and in status.
#[test]
fn a_controller_started_with_a_corrupt_state_file_trips_and_says_why() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("state.json"), b"{ \"format\": 1, \"alarms\": ").unwrap();
    let live = Live::start(dir.path());
    let s = live.status().unwrap();
    assert!(s.tripped && s.mode == "tripped", "{s:?}");
    assert!(s.alarms.iter().any(|a| a.name == "state_unknown"), "{:?}", s.alarms);
    let why = s.state.unwrap().unknown.unwrap();
    assert!(why.contains("state.json: not a state file"), "{why}");
    assert!(live.log("controller-1.log").contains("state at start unknown"));
}

/// The real-time loop with the alarms on, started from an unreadable state (the
/// `state_unknown` trip) and fed a reactor past the point of no return (the `extinguished`
/// test at every sample, the alarm raised after its 20 s): no allocation after its first tick
/// (`alloc_count`, the figure the daemon reports as `rt_thread_allocations`).
#[test]
fn the_loop_with_the_trips_and_the_extinguished_test_allocates_nothing() {
    let cfg = ControllerConfig {
        alarms: cstrctl::core::alarms::AlarmsSpec { enabled: true, ..Default::default() },
        stats_interval_s: 0.1,
        ..ControllerConfig::default()
    };
    let setup = ControllerSetup::new("c.json", cfg.clone()).unwrap();
    let (clock, mut socket) = VirtualClock::with_socket(0);
    let mut buf = [0u8; protocol::MAX_DATAGRAM];
    for k in 0..2100u64 {
        let at = k * 1_000_000 + 300_000;
        let s = Sample {
            seq: k,
            plant_time_s: k as f64 * 0.1,
            temperature_k: 390.0,
            sent_unix_ns: clock.unix_at(at),
        };
        let n = protocol::encode_sample(&s, None, &mut buf);
        socket.deliver(at, cfg.plant, &buf[..n]);
    }
    let mut core = setup.core(None, 0);
    let plan = state::plan(&setup, Path::new("s.json"), Err("unreadable".into())).unwrap();
    state::apply(&mut core, &plan);
    let (mut rt_loop, _ends) = build_loop(&setup, clock, socket, None, core);
    rt_loop.socket.stop_after(2000, rt_loop.stop.clone());
    let exit = rt_loop.run();
    let s = exit.snapshot;
    assert_eq!(s.looped.allocations_after_first_tick, Some(0), "{s:?}");
    assert!(s.alarms.tripped());
    assert_eq!(s.alarms.get(AlarmId::StateUnknown).state, AlarmState::Latched);
    assert_eq!(s.alarms.get(AlarmId::Extinguished).state, AlarmState::Unacknowledged);
}
