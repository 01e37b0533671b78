//! Protocol version 2 on the in-memory loop (`Pair`, the real codec both ways): the versions
//! interoperate as `protocol.version` says, and the filter integrates each interval with the
//! U the plant reports it applied. Each event below is run under both versions against the
//! same run without it (same seed): under version 2 the estimate's error after it is no
//! larger than without it; under version 1 (the U inferred) it is.

use cstrctl::core::control::ControlMode;
use cstrctl::core::faults::Faults;
use cstrctl::core::protocol::{PlantState, Reject, VersionSetting};
use cstrctl::offline::scenario::{CaseSpec, HilSpec, configs_for};
use cstrctl::runtime::closed_loop::{Pair, PairSpec, Stall};
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup};
use cstrctl::runtime::plant::PlantConfig;

const MS: u64 = 1_000_000;

use VersionSetting::{Auto, V1, V2};

/// The configs `cstrctl hil` runs a filtered case of `duration_s` with (×100, a sample and a
/// tick every 1 ms of wall time, the plant's command timeout 200 ms), the plant speaking
/// `plant` and the controller `ctl`.
fn configs(
    duration_s: f64,
    faults: Faults,
    plant: VersionSetting,
    ctl: VersionSetting,
) -> (PlantConfig, ControllerConfig) {
    let case = CaseSpec {
        name: "case".into(),
        mode: ControlMode::Filtered,
        duration_s,
        hil: HilSpec { faults, ..HilSpec::default() },
        ..CaseSpec::default()
    };
    let mut c = configs_for(&case, std::path::Path::new(".")).unwrap();
    c.plant.protocol.version = plant;
    c.controller.protocol.version = ctl;
    (c.plant, c.controller)
}

fn pair(p: &PlantConfig, c: &ControllerConfig, spec: PairSpec) -> Pair {
    let core = ControllerSetup::new("c.json", c.clone()).unwrap().core(None, 0);
    Pair::new(p.core(None, 0), core, spec).unwrap()
}

fn run(
    duration_s: f64,
    faults: Faults,
    (pv, cv): (VersionSetting, VersionSetting),
    edit: impl FnOnce(&mut PairSpec),
) -> Pair {
    let (p, c) = configs(duration_s, faults, pv, cv);
    let mut spec = PairSpec::from_configs(&p, &c, None);
    edit(&mut spec);
    let mut pair = pair(&p, &c, spec);
    pair.run_to_end();
    pair
}

/// Mean |T − T^d| over the plant's last 100 s, K.
fn final_error_k(pair: &Pair) -> f64 {
    let m = pair.plant().model();
    let t_end = pair.samples().last().unwrap().t_s;
    let e: Vec<f64> = pair
        .samples()
        .iter()
        .filter(|s| s.t_s >= t_end - 100.0)
        .map(|s| (m.temperature(s.x[1]) - m.scales.t_d).abs())
        .collect();
    e.iter().sum::<f64>() / e.len() as f64
}

/// Mean |T̂ − T| over the accepted samples with plant time in `[from, to)`, K (T the plant's
/// true temperature at the sample).
fn estimate_error_k(pair: &Pair, from: f64, to: f64) -> f64 {
    let m = pair.plant().model();
    let e: Vec<f64> = pair
        .accepted()
        .iter()
        .filter(|a| a.t_s >= from && a.t_s < to)
        .map(|a| {
            let s = pair.samples().iter().find(|s| s.seq == a.seq).unwrap();
            (m.temperature(a.estimate.x[1]) - m.temperature(s.x[1])).abs()
        })
        .collect();
    assert!(!e.is_empty(), "no sample in [{from}, {to})");
    e.iter().sum::<f64>() / e.len() as f64
}

#[test]
fn the_versions_interoperate_as_configured() {
    // (plant, controller) → the version the controller hears, and whether it had read-backs.
    for (pv, cv, want) in [
        (V1, V1, 1),
        (V2, V2, 2),
        (Auto, Auto, 2),
        (V1, Auto, 1),
        (Auto, V1, 1),
        (V2, Auto, 2),
        (Auto, V2, 2),
    ] {
        let pair = run(300.0, Faults::default(), (pv, cv), |_| {});
        let k = pair.controller().counters();
        let name = format!("plant {pv:?}, controller {cv:?}");
        assert_eq!(k.peer_version, Some(want), "{name}");
        assert_eq!(pair.plant().peer_version(), Some(want), "{name}");
        assert_eq!(k.readback_samples > 0, want == 2, "{name}");
        let err = final_error_k(&pair);
        assert!(err <= 1.0, "{name}: final error {err} K");
        // An auto side's first datagram may be the version the other does not speak: at
        // most the first is refused, as `version`.
        let refused = k.rejected.total() + pair.plant().counters().rejected.total();
        assert!(refused <= 1, "{name}: {refused} refused");
        assert_eq!(k.rejected.get(Reject::OldVersion), 0, "{name}");
        if want == 2 {
            assert_eq!(k.plant_state, Some(PlantState::Commanded), "{name}");
            assert_eq!(k.actuator_mismatches, 0, "{name}");
        }
    }
}

/// Issue 34, point 1, both sides of the rule: the controller comes up 150 ms (15 s of plant
/// time, within the plant's 200 ms command timeout) after the plant, which by then looks for
/// its peer in both versions (docs/PROTOCOL.md, "Versions and how peers agree", step 2). An `auto` controller hears version 1 and 2 from
/// it and answers 2, so both settle version 2 (the read-back in use, the plant followed); a
/// version-1 plant is heard in 1 at once by the `auto` controller, which never looks; an
/// `auto` plant and a version-1 controller that sends every tick settle 1.
#[test]
fn a_controller_that_comes_up_after_a_looking_plant_settles_the_version_the_plant_reads() {
    let late = |s: &mut PairSpec| s.stalls.push(Stall { from_ns: 0, until_ns: 150 * MS });
    for (pv, cv, want) in [(Auto, Auto, 2), (V1, Auto, 1), (Auto, V1, 1), (Auto, V2, 2)] {
        let pair = run(300.0, Faults::default(), (pv, cv), late);
        let k = pair.controller().counters();
        let name = format!("plant {pv:?}, controller {cv:?}");
        assert_eq!(k.peer_version, Some(want), "{name}");
        assert_eq!(pair.plant().peer_version(), Some(want), "{name}");
        assert!(pair.plant().negotiation().knows_peer(), "{name}");
        if want == 2 {
            assert!(k.readback_samples > 0, "{name}");
            assert_eq!(k.plant_state, Some(PlantState::Commanded), "{name}");
        }
        // The plant was looking when the controller came up: the version-1 samples among the
        // queued ones reached it (used, without a read-back; refused by a version-2 one).
        match (pv, cv) {
            (Auto, Auto) => assert!(k.samples_ok > k.readback_samples, "{name}: {k:?}"),
            (Auto, V2) => assert!(k.rejected.get(Reject::OldVersion) > 0, "{name}"),
            _ => {}
        }
        let err = final_error_k(&pair);
        assert!(err <= 1.0, "{name}: final error {err} K");
    }
}

#[test]
fn with_version_2_configured_a_version_1_peer_is_refused_never_followed() {
    let pair = run(20.0, Faults::default(), (V1, V2), |_| {});
    let k = pair.controller().counters();
    assert_eq!(k.samples_ok, 0);
    assert_eq!(k.rejected.get(Reject::OldVersion), 201, "every sample, as old_version");
    // And the v1 plant refuses the v2 commands as an unknown version: it cools on its own.
    let pc = pair.plant().counters();
    assert_eq!(pc.commands_ok, 0);
    assert_eq!(pc.rejected.get(Reject::Version), pair.ticks().len() as u64);
    let pair = run(20.0, Faults::default(), (V2, V1), |_| {});
    assert_eq!(pair.controller().counters().rejected.get(Reject::Version), 201);
    assert_eq!(pair.plant().counters().rejected.get(Reject::OldVersion), pair.ticks().len() as u64);
}

#[test]
fn an_auto_controller_with_a_version_1_plant_is_bit_identical_to_a_version_1_controller() {
    let a = run(300.0, Faults::default(), (V1, Auto), |s| s.first_tick_ns = 700_000);
    let b = run(300.0, Faults::default(), (V1, V1), |s| s.first_tick_ns = 700_000);
    let cmds = |p: &Pair| p.ticks().iter().map(|t| t.command).collect::<Vec<_>>();
    assert!(cmds(&a) == cmds(&b), "the same commands");
    assert_eq!(a.controller().estimate(), b.controller().estimate());
}

/// The event's runs: (no event, v1, v2) estimate errors over `[from, to)` and the pairs.
fn compare(
    name: &str,
    faults: Faults,
    event: impl Fn(&mut PairSpec),
    (from, to): (f64, f64),
) -> (f64, f64, f64, f64, Pair, Pair) {
    let base1 = run(500.0, Faults::default(), (V1, V1), |_| {});
    let base2 = run(500.0, Faults::default(), (V2, V2), |_| {});
    let v1 = run(500.0, faults.clone(), (V1, V1), &event);
    let v2 = run(500.0, faults, (V2, V2), &event);
    let e = |p: &Pair| estimate_error_k(p, from, to);
    let (b1, b2, e1, e2) = (e(&base1), e(&base2), e(&v1), e(&v2));
    eprintln!("{name}: no event v1 {b1:.4} K, v2 {b2:.4} K; with it v1 {e1:.4} K, v2 {e2:.4} K");
    (b1, b2, e1, e2, v1, v2)
}

#[test]
fn a_stall_past_the_plants_command_timeout_is_seen_in_the_read_back() {
    // 1 s of the controller stopped at 300 s of plant time: the plant goes to its own
    // fail-safe U after 200 ms and says so.
    let stall = |s: &mut PairSpec| s.stalls.push(Stall { from_ns: 3000 * MS, until_ns: 4000 * MS });
    let (_b1, b2, e1, e2, v1, v2) = compare("stall", Faults::default(), stall, (400.0, 450.0));
    assert!(e2 <= b2 + 0.05, "v2 {e2} K after the stall, {b2} K without");
    assert!(e1 > e2, "v1 {e1} K, v2 {e2} K");
    assert_eq!(v2.controller().counters().command_gaps, 0, "no covariance restart under v2");
    assert_eq!(v1.controller().counters().command_gaps, 1);
    assert!(v2.controller().counters().plant_mode_changes >= 3, "commanded → fail-safe → back");
    assert!(v2.plant().counters().timeouts >= 1);
}

#[test]
fn a_switch_within_a_burst_of_queued_samples_is_integrated_where_it_happened() {
    // 50 ms stalls (within the timeouts) every 10 s from 300 s: queued samples, and the
    // commands after them.
    let stalls = |s: &mut PairSpec| {
        for k in 0..10u64 {
            let at = (3000 + 100 * k) * MS;
            s.stalls.push(Stall { from_ns: at, until_ns: at + 50 * MS });
        }
    };
    let (_b1, b2, e1, e2, _, _) = compare("bursts", Faults::default(), stalls, (300.0, 450.0));
    assert!(e2 <= b2 + 0.05, "v2 {e2} K, {b2} K without");
    assert!(e1 >= e2, "v1 {e1} K, v2 {e2} K");
}

#[test]
fn duplicated_and_reordered_samples_leave_the_estimate_as_without() {
    let faults = Faults { duplicate_every_n: 7, reorder_every_n: 11, ..Faults::default() };
    let (_b1, b2, _e1, e2, _, v2) = compare("dup+reorder", faults, |_| {}, (300.0, 450.0));
    assert!(e2 <= b2 + 0.05, "v2 {e2} K, {b2} K without");
    let r = &v2.controller().counters().rejected;
    assert!(r.get(Reject::Replay) > 0 && r.get(Reject::Stale) > 0);
}

/// The daemon's loop on a virtual clock, set to version 2, fed 2000 signed version-2 samples
/// whose read-back changes U mid-interval and goes fail-safe and back; recorded through the real writer: the read-back is in the
/// recording (the datagrams' bytes), and the replay is bit for bit.
#[test]
fn a_version_2_run_is_recorded_with_its_read_back_and_replays_bit_for_bit() {
    use cstrctl::core::faults::TimingFaults;
    use cstrctl::core::protocol::{self, Key, ReadBack, Sample};
    use cstrctl::offline::replay::{self, Options};
    use cstrctl::runtime::clock::FaultySocket;
    use cstrctl::runtime::controller::build_loop;
    use cstrctl::runtime::controller::virtual_rt::VirtualClock;
    use cstrctl::runtime::recorder::{self, RecorderSpec, WriterSetup};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    const KEY: &[u8] = b"a 32-byte key for the tests here";
    let ticks = 2000u64;
    let dir = tempfile::tempdir().unwrap();
    let key = Key::new(KEY).unwrap();
    let cfg = ControllerConfig {
        recorder: RecorderSpec { enabled: true, dir: dir.path().join("rec"), ..Default::default() },
        protocol: cstrctl::core::protocol::ProtocolSpec { version: V2 },
        alarms: cstrctl::core::alarms::AlarmsSpec { enabled: true, ..Default::default() },
        ..ControllerConfig::default()
    };
    let (clock, mut socket) = VirtualClock::with_socket(0);
    let mut buf = [0u8; protocol::MAX_DATAGRAM];
    for k in 0..ticks + 100 {
        let at = k * MS + 300_000;
        let t = k as f64 * 0.1;
        let s = Sample {
            seq: k,
            plant_time_s: t,
            temperature_k: 460.0 + 8.0 * (k as f64 * 0.01).sin(),
            sent_unix_ns: clock.unix_at(at),
        };
        // U changes 40 ms of plant time before every 50th sample.
        let (a, b) = if (k / 50) % 2 == 0 { (5e-4, 1e-3) } else { (1e-3, 5e-4) };
        let (u_start, u_now) = if k % 50 == 0 { (a, b) } else { (b, b) };
        let rb = ReadBack {
            applied_seq: k.saturating_sub(1),
            u_cal_cm2_s_k: u_now,
            u_since_s: if k % 50 == 0 { t - 0.04 } else { t - 4.0 },
            u_start_cal_cm2_s_k: u_start,
            plant_state: if (700..760).contains(&k) {
                protocol::PlantState::FailSafe
            } else {
                protocol::PlantState::Commanded
            },
        };
        // Read-backs refused by each reason: out of the bounds of U, and non-finite.
        let rb = match k {
            1200..1220 => ReadBack { u_cal_cm2_s_k: 1e300, ..rb },
            1300..1310 => ReadBack { u_cal_cm2_s_k: f64::NAN, ..rb },
            _ => rb,
        };
        let n = protocol::encode_sample_v2(&s, &rb, Some(&key), &mut buf);
        socket.deliver(at, cfg.plant, &buf[..n]);
    }
    let socket = FaultySocket::new(socket, clock.clone(), TimingFaults::default());
    let controller = ControllerSetup::new("c.json", cfg.clone()).unwrap();
    let core = controller.core(Some(key.clone()), 0);
    let (mut rt_loop, _ends) = build_loop(&controller, clock, socket, Some(key.clone()), core);
    rt_loop.socket.stop_after(ticks, rt_loop.stop.clone());
    let (tx, rx) = recorder::queue(cfg.recorder.queue_capacity);
    rt_loop.recorder = Some(tx);
    let (_json_tx, json_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let setup = WriterSetup {
        spec: cfg.recorder.clone(),
        run_id: "00000000000000000002".into(),
        core_start_ns: 0,
        key_fingerprint: Some(recorder::key_fingerprint(&key)),
        config: serde_json::to_value(&cfg).unwrap(),
        restored: None,
    };
    let writer = recorder::spawn_writer(setup, rx, json_rx, stop.clone()).unwrap();
    let exit = rt_loop.run();
    stop.store(true, Ordering::Release);
    let w = writer.join().unwrap();
    assert_eq!((w.events_lost, &w.error), (0, &None));
    let c = exit.snapshot.core;
    assert_eq!(c.peer_version, Some(2));
    assert!(c.readback_samples >= ticks - 1, "{c:?}");
    assert!(c.plant_mode_changes >= 3, "commanded, fail-safe, commanded: {c:?}");
    let files = recorder::list_files(&dir.path().join("rec")).unwrap();
    let l = replay::load(&files).unwrap();
    let o = replay::replay(&l, Options { key: Some(key), other: None, keep_ticks: false }).unwrap();
    assert!(o.exact(), "{}", replay::text(&o, None));
    assert_eq!(o.commands, ticks + 1);
    // The recorded datagrams are the version-2 ones, read-back and all.
    assert!(o.datagrams >= ticks, "{}", o.datagrams);
    // These read-backs name commands with U this controller never sent: the actuator alarm
    // stands and two filters ran; the replay's alarms (states and times) and counters of the
    // read-back check and the bank are the daemon's, bit for bit.
    use cstrctl::core::alarms::{AlarmId, AlarmState};
    let live = exit.core.alarms().0;
    assert_eq!(live.get(AlarmId::Actuator).state, AlarmState::Unacknowledged);
    assert!(c.readback.discrepant_total() > 0 && c.bank.samples_two > 0, "{c:?}");
    // Every refused read-back counted by its reason (`core::actuator::REFUSALS`: non-finite,
    // out of range, implausible), its sample's temperature still used.
    assert_eq!(c.readback.refused, [10, 0, 20], "{:?}", c.readback);
    let states = |v: &cstrctl::core::alarms::AlarmView| -> Vec<(AlarmState, u64, u64)> {
        v.entries().map(|e| (e.state, e.changed_at_s.to_bits(), e.value_k.to_bits())).collect()
    };
    assert_eq!(states(&o.final_alarms.unwrap()), states(&live));
    let r = o.final_counters.unwrap();
    let bits = |k: &cstrctl::core::controller::CoreCounters| {
        let (rb, b) = (k.readback, k.bank);
        (
            rb.refused,
            rb.discrepant,
            rb.discrepancy_s.to_bits(),
            b.episodes,
            b.switches,
            b.samples_two,
            b.driver,
            b.evidence.to_bits(),
            b.other_x2.to_bits(),
        )
    };
    assert_eq!(bits(&r), bits(&c));
}

/// Mean |T̂ − T| over the accepted samples of plant `run` (0 the first, 1 the one after the
/// first restart) with plant time in `[from, to)`, K.
fn run_error_k(pair: &Pair, run: usize, from: f64, to: f64) -> f64 {
    let r = pair.restarts();
    let (s0, a0) = match run {
        0 => (0, 0),
        n => (r[n - 1].first_sample, r[n - 1].first_accepted),
    };
    let (s1, a1) = match r.get(run) {
        Some(n) => (n.first_sample, n.first_accepted),
        None => (pair.samples().len(), pair.accepted().len()),
    };
    let m = pair.plant().model();
    let samples = &pair.samples()[s0..s1];
    let e: Vec<f64> = pair.accepted()[a0..a1]
        .iter()
        .filter(|a| a.t_s >= from && a.t_s < to)
        .map(|a| {
            let s = samples.iter().find(|s| s.seq == a.seq).unwrap();
            (m.temperature(a.estimate.x[1]) - m.temperature(s.x[1])).abs()
        })
        .collect();
    assert!(!e.is_empty(), "no sample of run {run} in [{from}, {to})");
    e.iter().sum::<f64>() / e.len() as f64
}

/// A plant restart at 300 s of plant time: `cstrctl plant` stopped and, 1 s later, run again
/// from the same configuration, its core built as `PlantConfig::core` builds it at its start:
/// seq and plant time from 0, the reactor from the initial state, the same seed's noise, U at
/// its start-up 5e-4 (U^d) until the first command of the new session reaches it. The
/// controller ticks on, fail-safe for the missing samples; those commands find no plant.
/// Measured over the new plant's 50 → 500 s against the run without a restart over its own.
///
/// What the restart could cost version 1: it assumes the U in force, and took it to be the one
/// it last sent, to the old plant (the fail-safe U), where the new plant applies its start-up
/// U. In time for the new plant's first sample that never reached the filter: the filter starts
/// from its prior at a session's first sample, and the command answering it replaces that U
/// before the next interval is integrated. Late (the controller stalled 50 ms as the plant came
/// back, 50 samples queued before that command) it integrated them with the old U, and the new
/// session's error differed from the run without it (docs/PROTOCOL.md, "What the read-back
/// changes, measured"). The core now starts a session's input from the start-up U, as at its
/// own start: both versions, late or not, give the run without the restart bit for bit (the
/// same seed's noise, the filter from the same prior), so no tolerance.
#[test]
fn a_plant_restart_starts_a_new_session_as_the_first_one_started() {
    let (restart_ns, down_ns) = (3000 * MS, 1000 * MS);
    let started_ns = restart_ns + down_ns;
    for late_ns in [0, 50 * MS] {
        for v in [V1, V2] {
            let (p, c) = configs(500.0, Faults::default(), v, v);
            let spec = PairSpec::from_configs(&p, &c, None);
            let late = |spec: &PairSpec, at: u64| {
                let mut s = spec.clone();
                if late_ns > 0 {
                    s.stalls.push(Stall { from_ns: at, until_ns: at + late_ns });
                }
                s
            };
            let mut base = pair(&p, &c, late(&spec, 0));
            base.run_to_end();
            let mut r = pair(&p, &c, late(&spec, started_ns));
            r.run_to(restart_ns);
            r.restart_plant(down_ns, |at| p.core(None, at));
            r.run_to_end();
            let name = format!("{v:?}, controller {} ms late", late_ns / MS);
            // The old session's last command is not the new plant's start-up U.
            let before = r.ticks().iter().rev().find(|t| t.record.timing.sent_ns < started_ns);
            let old_u = before.unwrap().command.u_cal_cm2_s_k;
            assert_eq!(old_u, c.fail_safe_u(), "{name}: fail-safe meanwhile");
            assert_ne!(old_u, p.initial_u_cal_cm2_s_k, "{name}");
            let restart = r.restarts()[0];
            // The ticks between the stop and the start: their commands found no plant.
            assert_eq!(restart.commands_lost, down_ns / MS - 1, "{name}");
            let k = r.controller().counters();
            assert_eq!(k.sessions, 2, "{name}");
            if v == V2 {
                assert_eq!(k.command_gaps, 0, "{name}: no covariance restart under v2");
            }
            // The new plant follows the new session: every command sent after its start is
            // applied, none refused.
            let pc = r.plant().counters();
            let sent_after = r.ticks().iter().filter(|t| t.record.timing.sent_ns >= started_ns);
            assert_eq!(pc.commands_ok, sent_after.count() as u64, "{name}");
            assert_eq!((pc.rejected.total(), pc.sessions), (0, 1), "{name}");
            let first = r.ticks().iter().find(|t| t.record.timing.sent_ns >= started_ns).unwrap();
            // It answers the new plant's newest sample (late: the 50 queued meanwhile drained).
            assert_eq!(first.command.reply_to, late_ns / MS, "{name}: anchored by reply_to");
            let (b, e) = (run_error_k(&base, 0, 50.0, 500.0), run_error_k(&r, 1, 50.0, 500.0));
            eprintln!("restart, {name}: no event {b:.4} K, with it {e:.4} K");
            assert_eq!(e, b, "{name}: |T̂ − T| after the restart, without it");
            let seen = |a: &[cstrctl::runtime::closed_loop::AcceptedRecord]| {
                a.iter().map(|a| (a.seq, a.t_s, a.estimate, a.u_law)).collect::<Vec<_>>()
            };
            let new = seen(&r.accepted()[restart.first_accepted..]);
            assert!(new == seen(base.accepted()), "{name}: the new session is the run without it");
        }
    }
}

/// The configs of the real-process stop test this replaces (stall_v2.rs, until issue 31):
/// `cstrctl hil`'s plant and controller at ×5 (a sample and a tick every 20 ms of wall time),
/// both on version 2, the plant's command timeout 200 ms, its fail-safe U = U^d (5e-4: the
/// maximum cooling held for tens of seconds of plant time quenches the reactor past
/// re-ignition: from T^d it crosses the unstable 414 K steady state after about 40 s), the
/// shipped filter.
fn stop_configs() -> (PlantConfig, ControllerConfig) {
    let shipped = crate::support::repo_file("config/controller.json");
    let shipped = ControllerSetup::load(&shipped).unwrap().into_config();
    let case = CaseSpec {
        name: "case".into(),
        mode: ControlMode::Filtered,
        duration_s: 500.0,
        filter: shipped.filter,
        hil: HilSpec { time_scale: 5.0, ..HilSpec::default() },
        ..CaseSpec::default()
    };
    let mut c = configs_for(&case, std::path::Path::new(".")).unwrap();
    c.plant.fail_safe_u_cal_cm2_s_k = Some(5e-4);
    c.plant.protocol.version = V2;
    c.controller.protocol.version = V2;
    (c.plant, c.controller)
}

/// Issue 23's must-hold, exact: the controller stopped for 30, 50, 100, 300 ms and 2 s at
/// 300 s of plant time, both sides on version 2. In every run the loop is settled again
/// (|T − T^d| below the settling band from then on) by 400 s and over the last 100 s, and no
/// covariance restart is counted: the filter integrates the U the plant reports, its
/// fail-safe included. The stops past the plant's 200 ms timeout send it to its fail-safe U
/// once, and the controller hears it (commanded → fail-safe → commanded); the shorter ones
/// do not.
#[test]
fn a_stopped_version_2_controller_settles_again_without_a_covariance_restart() {
    use cstrctl::core::plant::PlantMode;
    use cstrctl::offline::metrics::SETTLING_BAND_K;
    let (p, c) = stop_configs();
    assert_eq!((p.time_scale, c.period_us, p.command_timeout_ms), (5.0, 20_000, 200));
    // 300 s of plant time at ×5: 60 s of wall time.
    let stop_at_ns = 60_000 * MS;
    for stop_ms in [30u64, 50, 100, 300, 2000] {
        let mut spec = PairSpec::from_configs(&p, &c, None);
        spec.stalls.push(Stall { from_ns: stop_at_ns, until_ns: stop_at_ns + stop_ms * MS });
        let mut pair = pair(&p, &c, spec);
        pair.run_to_end();
        let name = format!("stop {stop_ms} ms");
        let m = pair.plant().model();
        let err = |s: &cstrctl::runtime::closed_loop::SampleRecord| {
            (m.temperature(s.x[1]) - m.scales.t_d).abs()
        };
        let final_error = final_error_k(&pair);
        assert!(final_error <= SETTLING_BAND_K, "{name}: final |T − T^d| {final_error} K");
        // The settling time as `cstrctl hil` defines it (offline::metrics), over the run from
        // the stop on: the first sample after the last one outside the band.
        let after: Vec<_> = pair.samples().iter().filter(|s| s.t_s >= 300.0).collect();
        let settled_at = match after.iter().rposition(|s| err(s) >= SETTLING_BAND_K) {
            None => after.first().map(|s| s.t_s),
            Some(i) => after.get(i + 1).map(|s| s.t_s),
        };
        assert!(settled_at.is_some_and(|t| t <= 400.0), "{name}: settled at {settled_at:?} s");
        let k = pair.controller().counters();
        assert_eq!(k.command_gaps, 0, "{name}: a covariance restart");
        assert_eq!(k.peer_version, Some(2), "{name}");
        assert!(k.readback_samples > 0, "{name}: no version-2 read-back");
        let fail_safe = pair.samples().iter().filter(|s| s.plant_mode == PlantMode::TimedOut);
        let (timeouts, fail_safe) = (pair.plant().counters().timeouts, fail_safe.count());
        if stop_ms > 200 {
            assert_eq!(timeouts, 1, "{name}: the plant's timeout");
            assert!(fail_safe > 0, "{name}: no sample made at the plant's fail-safe U");
            assert!(k.plant_mode_changes >= 3, "{name}: plant mode changes {k:?}");
        } else {
            assert_eq!((timeouts, fail_safe), (0, 0), "{name}: within the plant's timeout");
        }
    }
}
