//! The per-sample path allocates nothing: filter step, control law, codec and deadline
//! bookkeeping, and the daemon's whole real-time loop on a virtual clock and socket, counted
//! by the allocator the binary installs (per thread: the harness allocates on its own threads
//! meanwhile).

use cstrctl::core::config::FilterSpec;
use cstrctl::core::estimator::Estimator;
use cstrctl::core::faults::{ExecDelay, TimingFaults};
use cstrctl::core::filter::FilterForm;
use cstrctl::core::integrate::IntegratorConfig;
use cstrctl::core::model::cstr::CstrPhysical;
use cstrctl::runtime::clock::FaultySocket;
use cstrctl::runtime::controller::virtual_rt::VirtualClock;
use cstrctl::runtime::controller::{AlignSpec, ControllerConfig, ControllerSetup, build_loop};
use nalgebra::Vector2;

fn allocs() -> u64 {
    cstrctl::runtime::alloc_count::thread_allocations()
        .expect("the counting allocator is installed")
}

#[test]
fn filter_and_control_steps_do_not_allocate() {
    let model = CstrPhysical::default().groups();
    let law = cstrctl::core::config::ControlSpec::default().law(&model);
    let merson = IntegratorConfig::Merson { atol: 1e-8, rtol: 1e-6, max_steps: 1000 };
    let mut specs: Vec<FilterSpec> = [
        (vec![], FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }),
        (vec!["k".to_string()], FilterForm::Continuous, merson),
        (vec!["k".into(), "theta".into(), "e0".into()], FilterForm::ContinuousDiscrete, merson),
    ]
    .into_iter()
    .map(|(estimate, form, integrator)| FilterSpec {
        estimate,
        form,
        integrator,
        ..FilterSpec::default()
    })
    .collect();
    // And the shipped filter: the discrete update with R estimated from the residuals,
    // process noise (a re-factorisation per sample) and the consistency monitor.
    let shipped = crate::support::repo_file("config/controller.json");
    specs.push(ControllerSetup::load(&shipped).unwrap().into_config().filter);
    for spec in specs {
        let mut est = Estimator::new(&spec, model, Vector2::zeros(), 0.1).unwrap();
        let mut u = 1.0;
        let mut step = |k: u64, est: &mut Estimator| {
            let t = k as f64 * 0.1;
            let y = -0.05 * (-t / 50.0).exp() + 0.01 * ((k * 7919 % 101) as f64 / 50.0 - 1.0);
            if est.handle_sample(t, u, y).is_err() {
                est.reset_keep_estimate(t);
            }
            let e = est.estimate();
            let (_, uu) = law.compute(&est.control_model(), &Vector2::new(e.x[0], e.x[1]));
            u = uu[0];
        };
        for k in 0..10 {
            step(k, &mut est);
        }
        let before = allocs();
        for k in 10..2000 {
            step(k, &mut est);
        }
        let n = allocs() - before;
        assert_eq!(n, 0, "{} allocations in 1990 steps (n = {})", n, est.dimension());
    }
}

/// The law's caution (the shipped `control.caution`) at its most work: an estimate in doubt
/// of its side at every call (8 rollouts of the law and their adjoints), and at rest.
#[test]
fn the_laws_caution_does_not_allocate() {
    let model = CstrPhysical::default().groups();
    let shipped = crate::support::repo_file("config/controller.json");
    let control = ControllerSetup::load(&shipped).unwrap().into_config().control;
    let law = control.law(&model);
    let spec = control.caution.expect("the shipped law has the caution");
    let mut c = cstrctl::core::caution::Caution::new(spec.settings(100.0));
    let p = nalgebra::Matrix2::new(1e-3, 0.0, 0.0, (29.0f64 / 350.0).powi(2));
    c.start(0.0);
    let decide = |k: u64, c: &mut cstrctl::core::caution::Caution| {
        let x = Vector2::new(0.0, (k % 41) as f64 / 350.0 - 20.0 / 350.0);
        let (_, u) = law.compute(&model, &x);
        c.decide(&model, &law, 0.1, &x, &p, u[0])
    };
    decide(0, &mut c);
    let before = allocs();
    for k in 1..500 {
        decide(k, &mut c);
    }
    assert_eq!(allocs() - before, 0);
    assert!(c.counts.evaluated > 400, "{:?}", c.counts);
}

#[test]
fn codec_and_deadline_bookkeeping_do_not_allocate() {
    use cstrctl::core::deadline::{DeadlineTracker, Schedule, TickTiming};
    use cstrctl::core::protocol::{self, Command, Mode, Sample};
    let key = protocol::Key::new(b"0123456789abcdef0123456789abcdef").unwrap();
    let mut buf = [0u8; protocol::MAX_DATAGRAM];
    let mut sched = Schedule::new(1_000_000, 1_000_000);
    let mut tracker = DeadlineTracker::new(1_000_000, None);
    let before = allocs();
    for k in 0..1000u64 {
        let s =
            Sample { seq: k, plant_time_s: k as f64 * 0.1, temperature_k: 460.0, sent_unix_ns: k };
        let n = protocol::encode_sample(&s, Some(&key), &mut buf);
        assert_eq!(protocol::decode_sample(&buf[..n], Some(&key)), Ok(s));
        let c = Command { seq: k, reply_to: k, u_cal_cm2_s_k: 5e-4, mode: Mode::Normal };
        let n = protocol::encode_command(&c, None, &mut buf);
        assert_eq!(protocol::decode_command(&buf[..n], None), Ok(c));
        let start = sched.next_deadline();
        tracker.record(&TickTiming {
            scheduled_ns: start,
            woke_ns: start + 10_000,
            sent_ns: start + 20_000,
            finished_ns: start + 30_000,
        });
        let skipped = sched.advance(start + 30_000);
        tracker.record_skipped(skipped);
    }
    assert_eq!(allocs() - before, 0);
}

/// `RtLoop::run` itself, as the daemon builds it (aligned, signed both ways, a delayed tick
/// now and then): receive, `handle_datagram`, `poll_command`, encode, send, deadline
/// accounting, records, snapshots, operator commands and the flight recorder's events. The loop counts its own thread's allocations after its
/// first tick, the figure the daemon reports as `rt_thread_allocations`.
#[test]
fn the_real_time_loop_allocates_nothing_after_its_first_tick() {
    let key = crate::support::key();
    let cfg = ControllerConfig {
        align: AlignSpec { enabled: true, ..AlignSpec::default() },
        stats_interval_s: 0.1,
        // The shipped law's caution on the same thread (with the shipped filter: it reads P).
        filter: ControllerSetup::load(&crate::support::repo_file("config/controller.json"))
            .unwrap()
            .into_config()
            .filter,
        control: cstrctl::core::config::ControlSpec {
            singular_epsilon: 0.002,
            caution: Some(cstrctl::core::config::CautionSpec::default()),
            ..Default::default()
        },
        ..ControllerConfig::default()
    };
    let (clock, mut socket) = VirtualClock::with_socket(0);
    socket.deliver_sample_stream(&clock, cfg.plant, Some(&key), 2100);
    // Every 97th command late by 3 ms, through the wrapper the daemon's test hooks use.
    let delays =
        vec![ExecDelay { first_tick: 0, last_tick: u64::MAX, every_n: 97, delay_ns: 3_000_000 }];
    let socket = FaultySocket::new(socket, clock.clone(), TimingFaults { delays, stalls: vec![] });
    let controller = ControllerSetup::new("c.json", cfg.clone()).unwrap();
    let core = controller.core(Some(key.clone()), 0);
    let (mut rt_loop, ends) = build_loop(&controller, clock, socket, Some(key), core);
    rt_loop.socket.stop_after(2000, rt_loop.stop.clone());
    // And an operator's commands through their queue: a ramp of the set point (a steady
    // state per sample), a manual period, auto, a filter reset.
    use cstrctl::core::operator::{Request, validate};
    let (model, limits) = (controller.model(), controller.operator_limits());
    let ms = 1_000_000;
    let ops = [
        (300 * ms, Request::Setpoint { temperature_k: 450.0, ramp_k_per_min: Some(60.0) }),
        (900 * ms, Request::Manual { u_cal_cm2_s_k: 3e-4 }),
        (1200 * ms, Request::Auto),
        (1500 * ms, Request::ResetFilter),
    ];
    let cmds: Vec<_> = ops
        .iter()
        .enumerate()
        .map(|(i, &(at, r))| (at, validate(r, &model, &limits, i as u64 + 1).unwrap()))
        .collect();
    rt_loop.socket.script_operator(ends.operator, cmds);
    // With the flight recorder's real-time end: every datagram, poll and the final command
    // pushed (the queue, preallocated, holds them all; no writer drains it here).
    let (tx, rx) = cstrctl::runtime::recorder::queue(8192);
    rt_loop.recorder = Some(tx);
    let before = allocs();
    let exit = rt_loop.run();
    let s = exit.snapshot;
    assert_eq!(s.ticks, 2000);
    assert!(s.core.samples_ok > 1900 && s.lifetime.deadline_misses > 0, "{s:?}");
    assert_eq!(s.looped.allocations_after_first_tick, Some(0), "{s:?}");
    assert_eq!(s.looped.recorder_events_lost, 0);
    assert_eq!(s.operator.applied, 4);
    assert!(rx.len() > 4000, "{} events recorded", rx.len());
    // Nor did its first tick, nor the final fail-safe command.
    assert_eq!(allocs() - before, 0);
    // The caution's start ran on the loop's thread (and ended, the estimate sure of its side:
    // the samples are at T^d + 0..6 K; its evaluations are the test above).
    assert_eq!((s.core.caution.starts, s.core.caution.sure), (1, 1), "{:?}", s.core.caution);
}

/// The read-back's check and the bank of two filters on the loop's own thread (issue 32):
/// the loop at protocol version 2 fed signed version-2 samples whose read-back names a U
/// this controller never sent (two filters run), then U 1e300 and NaN (refused by reason),
/// with the alarms on (the `actuator` alarm raised). Nothing allocates after the first tick.
#[test]
fn the_read_backs_check_and_the_bank_allocate_nothing_on_the_loops_thread() {
    use cstrctl::core::alarms::{AlarmId, AlarmState, AlarmsSpec};
    use cstrctl::core::protocol::{self, PlantState, ProtocolSpec, ReadBack, Sample};
    let key = crate::support::key();
    let cfg = ControllerConfig {
        protocol: ProtocolSpec { version: cstrctl::core::protocol::VersionSetting::V2 },
        alarms: AlarmsSpec { enabled: true, ..Default::default() },
        filter: ControllerSetup::load(&crate::support::repo_file("config/controller.json"))
            .unwrap()
            .into_config()
            .filter,
        ..ControllerConfig::default()
    };
    let (clock, mut socket) = VirtualClock::with_socket(0);
    let mut buf = [0u8; protocol::MAX_DATAGRAM];
    let ms = 1_000_000;
    for k in 0..2100u64 {
        let at = k * ms + 300_000;
        let s = Sample {
            seq: k,
            plant_time_s: k as f64 * 0.1,
            temperature_k: 460.0 + 3.0 * (k as f64 * 0.05).sin(),
            sent_unix_ns: clock.unix_at(at),
        };
        let u = match k {
            1200..1300 => 1e300,
            1300..1400 => f64::NAN,
            _ => 7e-4,
        };
        let rb = ReadBack {
            applied_seq: k.saturating_sub(1),
            u_cal_cm2_s_k: u,
            u_since_s: 0.0,
            u_start_cal_cm2_s_k: u,
            plant_state: PlantState::Commanded,
        };
        let n = protocol::encode_sample_v2(&s, &rb, Some(&key), &mut buf);
        socket.deliver(at, cfg.plant, &buf[..n]);
    }
    let socket = FaultySocket::new(socket, clock.clone(), TimingFaults::default());
    let controller = ControllerSetup::new("c.json", cfg.clone()).unwrap();
    let core = controller.core(Some(key.clone()), 0);
    let (mut rt_loop, _ends) = build_loop(&controller, clock, socket, Some(key), core);
    rt_loop.socket.stop_after(2000, rt_loop.stop.clone());
    let before = allocs();
    let exit = rt_loop.run();
    let s = exit.snapshot;
    let (rb, bank) = (s.core.readback, s.core.bank);
    assert!(bank.episodes >= 1 && bank.samples_two > 1000, "{bank:?}");
    assert!(rb.refused[0] > 50 && rb.refused[2] > 50, "{rb:?}");
    assert_ne!(exit.core.alarms().0.get(AlarmId::Actuator).state, AlarmState::Normal);
    assert_eq!(s.looped.allocations_after_first_tick, Some(0), "{s:?}");
    assert_eq!(allocs() - before, 0);
}
