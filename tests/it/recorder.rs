//! The flight recorder and replay: the daemon's own loop on a virtual clock, with loss,
//! duplication and reordering of its samples, a delayed tick now and then and a run-time
//! change, recorded through the real writer and replayed bit for bit; rotation; corrupted and
//! truncated files; lost events; the open-loop comparison with other settings.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use cstrctl::core::faults::{ExecDelay, TimingFaults};
use cstrctl::core::operator::{self, Request};
use cstrctl::core::protocol::{self, Key, Sample};
use cstrctl::offline::replay::{self, Options};
use cstrctl::runtime::clock::FaultySocket;
use cstrctl::runtime::controller::virtual_rt::VirtualClock;
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup, build_loop};
use cstrctl::runtime::recorder::{self, RecorderSpec, WriterReport, WriterSetup};

use crate::support::{svg_has_vertical_set_point_dash, svg_rects};

const KEY: &[u8] = b"a 32-byte key for the tests here";

/// The plant's temperature as a slow swing with a deterministic wiggle.
fn temperature(k: u64) -> f64 {
    460.0 + 8.0 * (k as f64 * 0.01).sin() + ((k * 7919 % 101) as f64 / 50.0 - 1.0) * 3.0
}

struct Run {
    dir: tempfile::TempDir,
    writer: WriterReport,
    lost: u64,
    cfg: ControllerConfig,
    /// Changes of U the loop counted (its stats' `u_changes`).
    u_changes: u64,
}

/// The loop of `cfg` for `ticks` ticks on a virtual clock, fed samples every ms (every 7th
/// dropped, every 11th duplicated, every 13th swapped with the next), signed with `KEY`, every
/// 97th command 3 ms late, a stranger's datagram every 50 ms, the control law changed at run
/// time if `reload`; recorded with `spec` (its dir replaced by a temporary one) through the
/// real writer, which runs beside the loop if `drain`, else only after it; the operator's
/// requests `ops` (at monotonic ns) validated and handed to the loop at their times.
fn record(
    ticks: u64,
    spec: RecorderSpec,
    reload: bool,
    drain: bool,
    ops: &[(u64, Request)],
) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let key = Key::new(KEY).unwrap();
    let cfg = ControllerConfig {
        recorder: RecorderSpec { enabled: true, dir: dir.path().join("rec"), ..spec },
        stats_interval_s: 0.1,
        ..ControllerConfig::default()
    };
    let (clock, mut socket) = VirtualClock::with_socket(0);
    let mut buf = [0u8; protocol::MAX_DATAGRAM];
    let mut arrivals: Vec<(u64, Vec<u8>)> = Vec::new();
    for k in 0..ticks + 100 {
        let at = k * 1_000_000 + 300_000;
        let s = Sample {
            seq: k,
            plant_time_s: k as f64 * 0.1,
            temperature_k: temperature(k),
            sent_unix_ns: clock.unix_at(at),
        };
        let n = protocol::encode_sample(&s, Some(&key), &mut buf);
        if k % 7 == 3 {
            continue;
        }
        arrivals.push((at, buf[..n].to_vec()));
        if k % 11 == 5 {
            arrivals.push((at + 10_000, buf[..n].to_vec()));
        }
    }
    let stranger: std::net::SocketAddr = ([127, 0, 0, 9], 9101).into();
    // Reordering: swap the bytes of every 13th arrival with the next one's.
    for i in (0..arrivals.len() - 1).filter(|i| i % 13 == 6) {
        let b = arrivals[i].1.clone();
        arrivals[i].1 = arrivals[i + 1].1.clone();
        arrivals[i + 1].1 = b;
    }
    for (i, (at, b)) in arrivals.iter().enumerate() {
        socket.deliver(*at, if i % 50 == 25 { stranger } else { cfg.plant }, b);
    }
    // Every 97th command late by 3 ms, through the wrapper the daemon's test hooks use.
    let delays =
        vec![ExecDelay { first_tick: 0, last_tick: u64::MAX, every_n: 97, delay_ns: 3_000_000 }];
    let socket = FaultySocket::new(socket, clock.clone(), TimingFaults { delays, stalls: vec![] });
    let controller = ControllerSetup::new("c.json", cfg.clone()).unwrap();
    let core = controller.core(Some(key.clone()), 0);
    let (mut rt_loop, mut ends) = build_loop(&controller, clock, socket, Some(key.clone()), core);
    rt_loop.socket.stop_after(ticks, rt_loop.stop.clone());
    let (model, limits) = (controller.model(), controller.operator_limits());
    let cmds = ops.iter().enumerate().map(|(i, &(at, req))| {
        (at, operator::validate(req, &model, &limits, i as u64 + 1).unwrap())
    });
    rt_loop.socket.script_operator(ends.operator, cmds.collect::<Vec<_>>());
    let (tx, rx) = recorder::queue(cfg.recorder.queue_capacity);
    rt_loop.recorder = Some(tx);
    let (reconf_json_tx, reconf_json_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let setup = WriterSetup {
        spec: cfg.recorder.clone(),
        run_id: "00000000000000000001".into(),
        core_start_ns: 0,
        key_fingerprint: Some(recorder::key_fingerprint(&key)),
        config: serde_json::to_value(&cfg).unwrap(),
        restored: None,
    };
    // Without `drain` the writer starts after the loop: a small queue overflows.
    let mut pending = Some((setup, rx, reconf_json_rx));
    let mut writer = None;
    if drain {
        let (s, r, j) = pending.take().unwrap();
        writer = Some(recorder::spawn_writer(s, r, j, stop.clone()).unwrap());
    }
    if reload {
        // Hand the loop a change before it starts: it applies it at its first tick, as it
        // would at any other (the tick is what is recorded).
        let new = ControllerConfig {
            control: cstrctl::core::config::ControlSpec {
                singular_epsilon: 0.002,
                min_dwell_s: 1.0,
                ..cfg.control.clone()
            },
            ..cfg.clone()
        };
        ends.reconfig
            .push(ControllerSetup::new("c.json", new.clone()).unwrap().reconfig())
            .unwrap();
        reconf_json_tx.send(serde_json::to_value(&new).unwrap()).unwrap();
    }
    let exit = rt_loop.run();
    if let Some((s, r, j)) = pending.take() {
        writer = Some(recorder::spawn_writer(s, r, j, stop.clone()).unwrap());
    }
    stop.store(true, Ordering::Release);
    let writer = writer.unwrap().join().unwrap();
    assert_eq!(exit.snapshot.ticks, ticks);
    let c = exit.snapshot.core;
    assert!(c.rejected.total() > 0 && c.samples_ok > ticks / 2, "{c:?}");
    let u_changes = c.u_changes;
    Run { dir, writer, lost: exit.snapshot.looped.recorder_events_lost, cfg, u_changes }
}

fn files_of(run: &Run) -> Vec<PathBuf> {
    recorder::list_files(&run.dir.path().join("rec")).unwrap()
}

fn replay_files(files: &[PathBuf], other: Option<ControllerConfig>) -> replay::Outcome {
    let l = replay::load(files).unwrap();
    replay::replay(&l, Options { key: Some(Key::new(KEY).unwrap()), other, keep_ticks: false })
        .unwrap()
}

#[test]
fn a_faulty_run_with_a_reload_replays_bit_for_bit() {
    let run = record(3000, RecorderSpec::default(), true, true, &[]);
    assert_eq!((run.lost, run.writer.events_lost, &run.writer.error), (0, 0, &None));
    let files = files_of(&run);
    assert_eq!(files.len(), 1);
    let o = replay_files(&files, None);
    assert!(o.exact(), "{}", replay::text(&o, None));
    // Every tick's command and the final fail-safe one.
    assert_eq!((o.commands, o.identical, o.reconfigs), (3001, 3001, 1));
    assert!(!o.no_end);
    // The datagrams: every arrival, duplicates included, was fed.
    assert!(o.datagrams > 2700, "{}", o.datagrams);
}

/// Operator commands are inputs: a run with a set-point step, a ramp, a manual period, the
/// return to auto, a filter reset and an ack replays bit for bit, each applied at its
/// recorded tick; without them the replay parts from the recording where the first one
/// applied.
#[test]
fn a_run_with_set_points_a_ramp_and_a_manual_period_replays_bit_for_bit() {
    const MS: u64 = 1_000_000;
    let ops = [
        (400 * MS, Request::Setpoint { temperature_k: 455.0, ramp_k_per_min: None }),
        // 60 K/min of plant time: 10 K in 10 s of plant time, 100 ms of these ticks.
        (1000 * MS, Request::Setpoint { temperature_k: 465.0, ramp_k_per_min: Some(60.0) }),
        (1500 * MS, Request::Manual { u_cal_cm2_s_k: 3e-4 }),
        (1900 * MS, Request::Auto),
        (2300 * MS, Request::ResetFilter),
        (2400 * MS, Request::Ack),
    ];
    let run = record(3000, RecorderSpec::default(), true, true, &ops);
    assert_eq!((run.lost, run.writer.events_lost, &run.writer.error), (0, 0, &None));
    let files = files_of(&run);
    let o = replay_files(&files, None);
    assert!(o.exact(), "{}", replay::text(&o, None));
    assert_eq!((o.commands, o.identical, o.reconfigs, o.operator_commands), (3001, 3001, 1, 6));
    // The same recording without its operator records: the commands part from the recorded
    // ones right after the first set point.
    let mut l = replay::load(&files).unwrap();
    let first_op = l.files[0]
        .records
        .iter()
        .find_map(|(_, r)| match r {
            recorder::Record::Event(e) if e.kind == recorder::EventKind::Operator => Some(e.tick),
            _ => None,
        })
        .unwrap();
    for f in &mut l.files {
        f.records.retain(|(_, r)| {
            !matches!(r, recorder::Record::Event(e) if e.kind == recorder::EventKind::Operator)
        });
    }
    let o = replay::replay(&l, Options { key: Some(Key::new(KEY).unwrap()), ..Default::default() })
        .unwrap();
    let m = o.mismatch.expect("the operator's commands changed the commands");
    // At the first sample after it (the law's output changes per sample), or the next.
    assert!((first_op..first_op + 3).contains(&m.tick), "at tick {}, op at {first_op}", m.tick);
}

#[test]
fn a_different_core_is_caught_at_the_first_tick_that_differs() {
    let run = record(2000, RecorderSpec::default(), false, true, &[]);
    let mut l = replay::load(&files_of(&run)).unwrap();
    // The same recording replayed as if the core had another ε: named where it first tells.
    l.header.config["control"]["singular_epsilon"] = serde_json::json!(0.002);
    let o = replay::replay(&l, Options { key: Some(Key::new(KEY).unwrap()), ..Default::default() })
        .unwrap();
    let m = o.mismatch.clone().expect("a mismatch");
    assert!(!o.exact());
    assert_eq!(o.identical, o.commands - 1);
    assert_eq!(m.tick, o.last_tick.unwrap());
    assert_ne!(m.recorded, m.replayed);
    let text = replay::text(&o, Some(&Key::new(KEY).unwrap()));
    assert!(text.contains(&format!("MISMATCH at tick {}", m.tick)), "{text}");
}

#[test]
fn the_wrong_key_or_none_is_refused_by_its_fingerprint() {
    let run = record(200, RecorderSpec::default(), false, true, &[]);
    let l = replay::load(&files_of(&run)).unwrap();
    let e = replay::replay(&l, Options::default()).unwrap_err().to_string();
    assert!(e.contains("give it with --key"), "{e}");
    let wrong = Key::new(b"another key entirely, 32 bytes!!").unwrap();
    let e = replay::replay(&l, Options { key: Some(wrong), ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("fingerprint"), "{e}");
}

#[test]
fn a_rotated_recording_replays_across_its_files_and_a_mid_run_file_is_refused() {
    let spec = RecorderSpec { max_file_bytes: 1 << 16, max_files: 100, ..Default::default() };
    let run = record(4000, spec, false, true, &[]);
    let files = files_of(&run);
    assert!(files.len() >= 3, "{files:?}");
    // Each file within its limit.
    for f in &files {
        assert!(std::fs::metadata(f).unwrap().len() <= 1 << 16, "{}", f.display());
    }
    // The first file brings the rest of its run.
    let o = replay_files(&replay::resolve(&files[..1]).unwrap(), None);
    assert!(o.exact(), "{}", replay::text(&o, None));
    assert_eq!(o.files.len(), files.len());
    assert_eq!(o.commands, 4001);
    // From the second file on, the core's state is not known.
    let l = replay::load(&files[1..]).unwrap();
    let e = replay::replay(&l, Options { key: Some(Key::new(KEY).unwrap()), ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("starts mid-run") && e.contains("file 1 of run"), "{e}");
    // A missing file in the middle stops the replay where it is missing.
    let gap: Vec<PathBuf> =
        files.iter().enumerate().filter(|(i, _)| *i != 1).map(|(_, f)| f.clone()).collect();
    let o = replay_files(&gap, None);
    let stop = o.stopped.clone().expect("stopped");
    assert!(stop.contains("a file of the run is missing"), "{stop}");
    assert_eq!(o.commands, o.identical);
}

#[test]
fn rotation_keeps_at_most_max_files_and_a_recording_without_its_start_is_refused() {
    let spec = RecorderSpec { max_file_bytes: 1 << 16, max_files: 2, ..Default::default() };
    let run = record(4000, spec, false, true, &[]);
    let files = files_of(&run);
    assert_eq!(files.len(), 2, "{files:?}");
    assert!(run.writer.files_deleted >= 1);
    let l = replay::load(&replay::resolve(&[run.dir.path().join("rec")]).unwrap()).unwrap();
    let e = replay::replay(&l, Options { key: Some(Key::new(KEY).unwrap()), ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("starts mid-run"), "{e}");
}

fn copy_with(src: &Path, f: impl FnOnce(&mut Vec<u8>)) -> PathBuf {
    let mut b = std::fs::read(src).unwrap();
    f(&mut b);
    let dst = src.with_file_name("cstrctl-damaged-00000.cstrrec");
    std::fs::write(&dst, b).unwrap();
    dst
}

#[test]
fn a_flipped_byte_is_named_by_its_record_offset_and_the_replay_goes_up_to_it() {
    let run = record(2000, RecorderSpec::default(), false, true, &[]);
    let good = &files_of(&run)[0];
    let len = std::fs::metadata(good).unwrap().len() as usize;
    let flip_at = len / 2;
    let damaged = copy_with(good, |b| b[flip_at] ^= 0x40);
    let l = replay::load(std::slice::from_ref(&damaged)).unwrap();
    let err = l.files[0].error.clone().expect("a read error");
    // The bad record starts at or before the flipped byte, after the good ones.
    let last_good = l.files[0].records.last().unwrap().0;
    assert!(err.offset <= flip_at as u64 && err.offset > last_good, "{err:?}");
    assert!(err.message.contains("bad CRC") || err.message.contains("length"), "{err}");
    assert!(err.to_string().contains(&format!("at byte {}", err.offset)));
    assert!(err.to_string().contains(&damaged.display().to_string()));
    let o = replay::replay(&l, Options { key: Some(Key::new(KEY).unwrap()), ..Default::default() })
        .unwrap();
    assert!(!o.exact());
    assert!(o.mismatch.is_none() && o.commands > 500 && o.commands == o.identical, "{o:?}");
    assert!(o.stopped.as_deref().unwrap().contains(&format!("at byte {}", err.offset)));
}

#[test]
fn a_truncated_file_is_named_at_its_last_record_and_the_replay_goes_up_to_it() {
    let run = record(2000, RecorderSpec::default(), false, true, &[]);
    let good = &files_of(&run)[0];
    let full = replay::load(std::slice::from_ref(good)).unwrap();
    // Cut inside the 100th record from the end.
    let records = &full.files[0].records;
    let (cut_record, _) = records[records.len() - 100];
    let damaged = copy_with(good, |b| b.truncate(cut_record as usize + 11));
    let l = replay::load(std::slice::from_ref(&damaged)).unwrap();
    let err = l.files[0].error.clone().expect("a read error");
    assert_eq!(err.offset, cut_record);
    assert!(err.message.contains("truncated"), "{err}");
    assert_eq!(l.files[0].records.len(), records.len() - 100);
    let o = replay::replay(&l, Options { key: Some(Key::new(KEY).unwrap()), ..Default::default() })
        .unwrap();
    assert!(!o.exact() && o.mismatch.is_none() && o.identical > 1500, "{o:?}");
    // Not a recording at all.
    let junk = copy_with(good, |b| b[0] = b'X');
    let e = replay::load(std::slice::from_ref(&junk)).unwrap_err().to_string();
    assert!(e.contains("at byte 0") && e.contains("not a cstrctl recording"), "{e}");
}

#[test]
fn a_full_queue_loses_events_counts_them_and_the_replay_stops_there() {
    let spec = RecorderSpec { queue_capacity: 1000, ..Default::default() };
    let run = record(2000, spec, false, false, &[]);
    assert!(run.lost > 0);
    assert_eq!(run.writer.events_lost, run.lost);
    let o = replay_files(&files_of(&run), None);
    assert!(!o.exact() && o.mismatch.is_none(), "{o:?}");
    assert!(o.stopped.as_deref().unwrap().contains("events lost"), "{o:?}");
    assert!(o.identical > 100);
}

#[test]
fn other_settings_give_a_labelled_open_loop_difference() {
    let run = record(3000, RecorderSpec::default(), false, true, &[]);
    let other = ControllerConfig {
        control: cstrctl::core::config::ControlSpec {
            singular_epsilon: 0.002,
            min_dwell_s: 1.0,
            ..run.cfg.control.clone()
        },
        // Another plant address in the file does not matter: the recorded plant is the source.
        plant: ([127, 0, 0, 1], 1).into(),
        ..run.cfg.clone()
    };
    let o = replay_files(&files_of(&run), Some(other));
    assert!(o.exact(), "the recorded configuration is still checked");
    let ol = o.open_loop.clone().unwrap();
    assert_eq!(ol.ticks, 3000);
    assert_eq!(ol.samples_ok.0, ol.samples_ok.1);
    assert!(ol.ticks_u_differs > 0 && ol.u_changes.1 < ol.u_changes.0, "{ol:?}");
    // Issue 34, point 2: the recorded configuration's changes of U as the loop's stats count
    // them (the first, from U^d, included: one fewer before).
    assert_eq!(ol.u_changes.0, run.u_changes, "{ol:?}");
    // Only the law changed: its filter, fed the U the plant was really sent, estimates
    // exactly what the recorded one did, and refuses the same samples.
    assert_eq!((ol.max_abs_dt_hat_k, ol.rms_dt_hat_k), (0.0, 0.0), "{ol:?}");
    assert_eq!(ol.samples_rejected.0, ol.samples_rejected.1, "{ol:?}");
    let text = replay::text(&o, None);
    assert!(text.contains("OPEN LOOP") && text.contains("never sent"), "{text}");
    // The same settings: no difference at all.
    let o = replay_files(&files_of(&run), Some(run.cfg.clone()));
    let ol = o.open_loop.unwrap();
    assert_eq!((ol.ticks_u_differs, ol.max_abs_dt_hat_k, ol.max_abs_dbeta), (0, 0.0, 0.0));
}

#[test]
fn plot_draws_a_recording_and_a_telemetry_file() {
    let run = record(1500, RecorderSpec::default(), false, true, &[]);
    let out = run.dir.path().join("plot");
    let key = run.dir.path().join("key");
    std::fs::write(&key, KEY).unwrap();
    let (files, note) =
        cstrctl::offline::run_plot::run(&run.dir.path().join("rec"), &out, None, Some(&key))
            .unwrap();
    assert!(note.starts_with("1500 ticks"), "{note}");
    for f in &files {
        let svg = std::fs::read_to_string(f).unwrap();
        assert!(svg.contains("<svg") && svg.len() > 2000, "{}", f.display());
    }
    let control = std::fs::read_to_string(out.join("control.svg")).unwrap();
    assert!(control.contains("T̂ (estimate)") && control.contains("β"));
    let est = std::fs::read_to_string(out.join("estimator.svg")).unwrap();
    assert!(est.contains("gate") && est.contains("P"));
    // A CSV that is not telemetry is refused with the column it lacks.
    let csv = run.dir.path().join("x.csv");
    std::fs::write(&csv, "a,b\n1,2\n").unwrap();
    let e = cstrctl::offline::run_plot::run(&csv, &out, None, None).unwrap_err().to_string();
    assert!(e.contains("no column \"scheduled_ns\""), "{e}");
}

/// Issue 21 point 4: a recording with a set-point change and a manual period is drawn with the
/// set point in force as a step and the manual period shaded in every panel of control.svg.
#[test]
fn plot_draws_the_set_point_in_force_and_shades_the_manual_period() {
    const MS: u64 = 1_000_000;
    let ops = [
        (400 * MS, Request::Setpoint { temperature_k: 455.0, ramp_k_per_min: None }),
        (1000 * MS, Request::Manual { u_cal_cm2_s_k: 3e-4 }),
        (1400 * MS, Request::Auto),
    ];
    let run = record(2000, RecorderSpec::default(), false, true, &ops);
    let out = run.dir.path().join("plot");
    let key = run.dir.path().join("key");
    std::fs::write(&key, KEY).unwrap();
    cstrctl::offline::run_plot::run(&run.dir.path().join("rec"), &out, None, Some(&key)).unwrap();
    let svg = std::fs::read_to_string(out.join("control.svg")).unwrap();
    assert!(svg.contains("T^d (set point in force)") && svg.contains("manual U (operator)"));
    assert!(svg_has_vertical_set_point_dash(&svg), "the set point is not drawn as a step");
    // One band per panel (T, its close-up if any, c, U (one or two panels), β, fail-safe) and
    // the legend's swatch; each band 0.4 s of the 2 s run wide, at 1.0 s.
    // A band in every panel (T and its close-up if any, c, U, β, fail-safe) and the legend's
    // swatch (twice as opaque); each band at 1.0–1.4 s of the 2 s run, in the 673 px of the
    // plot area (78 to 751 px), the same in every panel.
    let all = svg_rects(&svg, "#56B4E9");
    let bands: Vec<(f64, f64)> =
        all.iter().copied().filter(|b| b.1 > 0.15 * 673.0 && b.1 < 0.25 * 673.0).collect();
    assert!(bands.len() >= 5 && bands.len() + 1 == all.len(), "{all:?}");
    assert!(bands.iter().all(|b| *b == bands[0]), "{bands:?}");
    assert!((bands[0].0 - (78.0 + 0.5 * 673.0)).abs() < 0.02 * 673.0, "{bands:?}");
}

/// Issue 34, point 4: a trip was shaded as "fail-safe U". A trip, the controller's fail-safe
/// and an operator's manual U are shaded each in its own colour, with its own legend entry,
/// each tick in one band at most (a trip over a manual U is a trip). Rows drawn as
/// `cstrctl plot` draws a replayed run's (`run_plot::draw`): 3 s at 1 kHz, manual 0.3–0.9 s
/// with a trip from 0.6 s to 1.2 s, fail-safe 1.8–2.1 s.
#[test]
fn plot_shades_a_trip_a_fail_safe_and_manual_apart_with_a_legend() {
    use cstrctl::offline::run_plot::{Row, draw};
    let ms = |i: u64| i as f64 / 1000.0;
    let rows: Vec<Row> = (0..3000u64)
        .map(|i| {
            let t = ms(i);
            let tripped = (0.6..1.2).contains(&t);
            let fail_safe = tripped || (1.8..2.1).contains(&t);
            Row {
                scheduled_ns: 1_000_000_000 + i * 1_000_000,
                wakeup_latency_us: 50.0,
                missed: false,
                skipped: 0,
                new_samples: u32::from(i % 100 == 0),
                sample_seq: Some(i / 100),
                y_k: 460.0,
                innovation_k: 0.1,
                c_hat_mol_cm3: 1.53e-7,
                temperature_hat_k: 460.9,
                p_diag: vec![1e-4, 1e-4],
                beta: 0.01,
                u_cal_cm2_s_k: if tripped { 2e-3 } else { 5e-4 },
                fail_safe,
                tripped,
                setpoint_k: f64::NAN,
                c_d_mol_cm3: f64::NAN,
                manual: (0.3..0.9).contains(&t),
            }
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    draw(&rows, &ControllerConfig::default(), "t", None, dir.path()).unwrap();
    let svg = std::fs::read_to_string(dir.path().join("control.svg")).unwrap();
    for name in ["tripped (most cooling)", "fail-safe U (controller)", "manual U (operator)"] {
        assert!(svg.contains(name), "no legend entry {name:?}");
    }
    // The plot area is 673 px wide for the 3 s (78 to 751 px); per colour, every panel's band
    // and one legend swatch.
    let px = |s: f64| s / 2.999 * 673.0;
    for (fill, from, width) in [("#CC79A7", 0.6, 0.6), ("#E69F00", 1.8, 0.3), ("#56B4E9", 0.3, 0.3)]
    {
        let all = svg_rects(&svg, fill);
        let bands: Vec<&(f64, f64)> =
            all.iter().filter(|b| (b.1 - px(width)).abs() < 3.0).collect();
        assert!(bands.len() >= 4 && bands.len() + 1 == all.len(), "{fill}: {all:?}");
        assert!(bands.iter().all(|b| (b.0 - (78.0 + px(from))).abs() < 3.0), "{fill}: {bands:?}");
    }
}

#[test]
fn recorder_settings_out_of_range_are_refused_by_name() {
    let text = r#"{ "listen": "127.0.0.1:0", "plant": "127.0.0.1:9",
        "recorder": { "enabled": true, "dir": "", "max_file_bytes": 1000, "max_files": 0, "queue_capacity": 8 } }"#;
    let e = ControllerSetup::parse("c.json", text).unwrap_err().to_string();
    for (field, allowed) in [
        ("recorder.dir", "a directory path"),
        ("recorder.max_file_bytes", "[65536, 1099511627776]"),
        ("recorder.max_files", "[1, 100000]"),
        ("recorder.queue_capacity", "[64, 4194304]"),
    ] {
        assert!(e.contains(field) && e.contains(allowed), "{field}: {e}");
    }
    let bad = r#"{ "listen": "127.0.0.1:0", "plant": "127.0.0.1:9", "recorder": { "size": 1 } }"#;
    let e = ControllerSetup::parse("c.json", bad).unwrap_err().to_string();
    assert!(e.contains("size"), "{e}");
}

/// A recording made by `cstrctl hil` (a 35 s case at ×20 with a key and dropped, duplicated and
/// reordered samples) by an earlier build of the recorder (docs/CONFIG.md, "`cstrctl replay`
/// and `cstrctl plot`"): every later build must still read it and replay it bit for bit, so
/// a change of the format or the core that breaks old recordings fails here. Its key is
/// beside it.
const OLD_RECORDING: &str = "tests/data/recording-before-split.cstrrec";

fn old_recording(other: Option<ControllerConfig>) -> replay::Outcome {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let key =
        cstrctl::runtime::files::load_key(&root.join("tests/data/recording-before-split.key"))
            .unwrap();
    let l = replay::load(&[root.join(OLD_RECORDING)]).unwrap();
    replay::replay(&l, Options { key: Some(key), other, keep_ticks: false }).unwrap()
}

#[test]
fn a_recording_made_before_the_split_still_replays_exactly() {
    let o = old_recording(None);
    assert!(o.exact() && !o.no_end, "{}", replay::text(&o, None));
    // The counts `cstrctl replay` reported when the file was made.
    assert_eq!((o.datagrams, o.commands, o.identical, o.last_tick), (326, 352, 352, Some(350)));
}

#[test]
fn a_law_only_change_estimates_exactly_what_the_recording_did() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let l = replay::load(&[root.join(OLD_RECORDING)]).unwrap();
    let cfg = replay::recorded_config(&l).unwrap();
    let other = ControllerConfig {
        control: cstrctl::core::config::ControlSpec {
            singular_epsilon: 0.05,
            min_dwell_s: 2.0,
            ..cfg.control.clone()
        },
        ..cfg
    };
    let o = old_recording(Some(other));
    assert!(o.exact());
    let ol = o.open_loop.unwrap();
    assert!(ol.ticks_u_differs > 0 && ol.u_changes.1 != ol.u_changes.0, "{ol:?}");
    assert_eq!((ol.max_abs_dt_hat_k, ol.rms_dt_hat_k), (0.0, 0.0), "{ol:?}");
    assert_eq!((ol.samples_ok.0, ol.samples_rejected.0), (ol.samples_ok.1, ol.samples_rejected.1));
}

#[test]
fn the_recording_made_before_the_split_encodes_again_to_the_same_bytes() {
    use cstrctl::core::recording::{self, Encoder};
    let bytes = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join(OLD_RECORDING)).unwrap();
    let (records, error) = recording::decode_file(&bytes);
    assert_eq!(error, None);
    let mut out = recording::preamble().to_vec();
    let (mut enc, mut p) = (Encoder::default(), Vec::new());
    for (offset, r) in &records {
        assert_eq!(*offset, out.len() as u64);
        p.clear();
        enc.record(r, &mut p).unwrap();
        recording::frame(&p, &mut out);
    }
    assert!(out == bytes, "the format written today differs from the one of the recording");
}
