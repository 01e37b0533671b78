//! Faults and fail-safes of the whole loop, in simulated time: the plant's and the
//! controller's cores on the in-memory closed loop (`cstrctl::runtime::closed_loop`), configured as
//! `cstrctl hil` configures the two processes. The real-process smoke tests in tests/it/hil.rs
//! (everything wired in one run, one SIGSTOP) assert what wall-clock timing allows (bounds,
//! "at least"); here every count is exact, derived from the spec, and a run takes
//! milliseconds. (These tests had real-process twins in hil.rs until issue 31, each of whose
//! checks is here.)

use crate::support::key;
use cstrctl::core::control::ControlMode;
use cstrctl::core::controller::FailSafeReason::{DeadlineMisses, NoSamples};
use cstrctl::core::controller::FailSafeReasons;
use cstrctl::core::faults::{Fate, Faults};
use cstrctl::core::plant::PlantMode;
use cstrctl::core::protocol::{Mode, Reject};
use cstrctl::offline::scenario::{CaseSpec, HilSpec, configs_for};
use cstrctl::runtime::closed_loop::{ExecDelay, Pair, PairSpec, Stall};
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup, TestHooks};
use cstrctl::runtime::plant::PlantConfig;

const MS: u64 = 1_000_000;

/// The configs `cstrctl hil` runs a filtered case of `duration_s` with: ×100, a sample and a
/// tick every 1 ms of wall time.
fn hil_configs(duration_s: f64, faults: Faults) -> (PlantConfig, ControllerConfig) {
    let case = CaseSpec {
        name: "case".into(),
        mode: ControlMode::Filtered,
        duration_s,
        hil: HilSpec { faults, ..HilSpec::default() },
        ..CaseSpec::default()
    };
    let c = configs_for(&case, std::path::Path::new(".")).unwrap();
    (c.plant, c.controller)
}

/// Mean |T − T^d| over the plant's last 100 s, K.
fn final_error_k(pair: &Pair) -> f64 {
    let m = pair.plant().model();
    let t_end = pair.samples().last().unwrap().t_s;
    let errs: Vec<f64> = pair
        .samples()
        .iter()
        .filter(|s| s.t_s >= t_end - 100.0)
        .map(|s| (m.temperature(s.x[1]) - m.scales.t_d).abs())
        .collect();
    errs.iter().sum::<f64>() / errs.len() as f64
}

#[test]
fn every_n_loss_duplicates_and_reordering_are_counted_exactly_and_the_loop_converges() {
    let faults =
        Faults { drop_every_n: 7, duplicate_every_n: 11, reorder_every_n: 13, ..Faults::default() };
    let (p, c) = hil_configs(400.0, faults);
    let mut pair = Pair::from_configs(&p, &c, Some(key())).unwrap();
    pair.run_to_end();
    // Samples 0..=4000; the decisions in their order of precedence (drop, reorder, duplicate).
    let ks = 1..=4000u64;
    let dropped = ks.clone().filter(|k| k % 7 == 0).count() as u64;
    let reordered = ks.clone().filter(|k| k % 7 != 0 && k % 13 == 0).count() as u64;
    let duplicated = ks.filter(|k| k % 7 != 0 && k % 13 != 0 && k % 11 == 0).count() as u64;
    let f = pair.uplink().faults;
    assert_eq!(
        (f.offered, f.dropped, f.reordered, f.duplicated),
        (4001, dropped, reordered, duplicated)
    );
    assert_eq!(f.sent, 4001 - dropped + duplicated);
    let ctl = pair.controller().counters();
    // Signed both ways: nothing refused for its tag.
    assert_eq!(ctl.rejected.get(Reject::TagInvalid) + ctl.rejected.get(Reject::TagMissing), 0);
    assert_eq!(pair.plant().counters().rejected.total(), 0);
    // Every duplicate refused as a replay, every overtaken sample as late, every datagram
    // sent accounted for exactly once.
    assert_eq!(ctl.rejected.get(Reject::Replay), duplicated);
    assert_eq!(ctl.rejected.get(Reject::Stale), reordered);
    assert_eq!(ctl.samples_ok, 4001 - dropped - reordered);
    assert_eq!(ctl.samples_ok + ctl.rejected.total(), f.sent);
    assert_eq!(pair.uplink().delivered, f.sent);
    let err = final_error_k(&pair);
    assert!(err <= 1.0, "final error {err} K");
}

#[test]
fn twenty_percent_loss_with_duplicates_reordering_and_delay_converges_and_is_reproducible() {
    let faults = Faults {
        drop_rate: 0.2,
        duplicate_rate: 0.05,
        reorder_rate: 0.05,
        delay_rate: 0.02,
        delay_ms: 2.5,
        seed: 3,
        ..Faults::default()
    };
    let (p, c) = hil_configs(400.0, faults.clone());
    let run = |p: &PlantConfig| {
        let mut pair = Pair::from_configs(p, &c, None).unwrap();
        pair.run_to_end();
        pair
    };
    let pair = run(&p);
    let f = pair.uplink().faults;
    let lost = f.dropped as f64 / f.offered as f64;
    assert!((0.18..0.22).contains(&lost), "drop fraction {lost}");
    assert!(f.delayed > 0 && f.reordered > 0 && f.duplicated > 0, "{f:?}");
    // The ones still held or delayed at the end never went.
    let ctl = pair.controller().counters();
    assert_eq!(ctl.samples_ok + ctl.rejected.total(), pair.uplink().delivered);
    assert_eq!(pair.uplink().delivered, f.sent);
    assert!(ctl.rejected.get(Reject::Replay) >= f.duplicated, "{ctl:?}");
    // A 2.5 ms delay is 2.5 samples: delayed and held-back samples come in behind newer
    // ones, and the filter never goes back in time: what it accepted is in sequence order.
    let delayed = pair.samples().iter().filter(|s| matches!(s.fate, Some(Fate::Delayed { .. })));
    assert_eq!(delayed.count() as u64, f.delayed);
    assert!(ctl.rejected.get(Reject::Stale) > 0);
    assert!(pair.accepted().windows(2).all(|w| w[0].seq < w[1].seq));
    let err = final_error_k(&pair);
    assert!(err <= 1.0, "final error {err} K");
    // Seeded: the same run again is the same to the bit; another seed is another run.
    let again = run(&p);
    assert!(same(again.ticks(), pair.ticks()) && same(again.samples(), pair.samples()));
    let other = PlantConfig { faults: Faults { seed: 4, ..faults }, ..p };
    assert!(!same(run(&other).ticks(), pair.ticks()));
}

/// The pair of `p` and `c`'s cores (unkeyed, started at 0) on `spec`.
fn pair_of(p: &PlantConfig, c: &ControllerConfig, spec: PairSpec) -> Pair {
    let core = ControllerSetup::new("c.json", c.clone()).unwrap().core(None, 0);
    Pair::new(p.core(None, 0), core, spec).unwrap()
}

/// A controller with a 20 ms period and a 15 ms deadline, and a ×100 plant for `duration_s`.
fn slow_controller(duration_s: f64) -> (PlantConfig, ControllerConfig) {
    let plant =
        PlantConfig { time_scale: 100.0, duration_s: Some(duration_s), ..PlantConfig::default() };
    let ctl = ControllerConfig {
        period_us: 20_000,
        deadline_us: Some(15_000),
        ..ControllerConfig::default()
    };
    (plant, ctl)
}

#[test]
fn injected_compute_delays_give_exact_miss_and_missed_cycle_counts() {
    // Every 10th tick takes 50 ms more: it misses its 15 ms deadline, and the starts at +20
    // and +40 ms pass while it runs.
    let (p, c) = slow_controller(300.0);
    let hooks = TestHooks {
        inject_delay_every_n_ticks: 10,
        inject_delay_us: 50_000,
        ..TestHooks::default()
    };
    let spec = PairSpec::from_configs(&p, &c, None).with_hooks(&hooks);
    let mut pair = pair_of(&p, &c, spec);
    pair.run_to(3000 * MS);
    let d = pair.deadlines();
    let injected = (d.ticks - 1) / 10 + 1;
    // 3 s of 20 ms starts, of which 2 per injected tick were skipped.
    assert_eq!(d.ticks + d.missed_cycles, 151);
    assert_eq!(
        (d.deadline_misses, d.missed_cycles, d.longest_miss_run),
        (injected, 2 * injected, 1)
    );
    for t in pair.ticks() {
        assert_eq!(t.record.outcome.missed, t.record.tick % 10 == 0, "tick {}", t.record.tick);
    }
}

#[test]
fn a_stopped_controller_counts_the_cycles_it_missed() {
    // Stopped for 1 s from the start at 1 s, at a 20 ms period: the tick due at 1 s runs at
    // 2 s (a deadline miss) and the 49 starts between are missed cycles; the start at 2 s
    // itself still runs on time.
    let (p, c) = slow_controller(300.0);
    let mut spec = PairSpec::from_configs(&p, &c, None);
    spec.stalls.push(Stall { from_ns: 1000 * MS, until_ns: 2000 * MS });
    let mut pair = pair_of(&p, &c, spec);
    pair.run_to(3000 * MS);
    let d = pair.deadlines();
    assert_eq!((d.missed_cycles, d.deadline_misses), (49, 1));
    let late = pair.ticks().iter().find(|t| t.record.outcome.missed).unwrap();
    assert_eq!(
        (late.record.timing.scheduled_ns, late.record.timing.woke_ns),
        (1000 * MS, 2000 * MS)
    );
    assert_eq!(late.record.skipped, 49);
    // The samples made during the stop waited in the link: the late tick takes the 1020
    // made since the tick before it (at 0.98 s); each is used or refused by the innovation
    // gate (a noise outlier), none lost.
    let r = &pair.controller().counters().rejected;
    assert_eq!(late.record.new_samples + late.record.rejected, 1020);
    assert_eq!(r.total(), r.get(Reject::Innovation));
}

#[test]
fn a_50_ms_stall_at_300_s_delivers_its_samples_in_one_tick_and_control_goes_on() {
    let (p, c) = hil_configs(500.0, Faults::default());
    let mut spec = PairSpec::from_configs(&p, &c, None);
    spec.stalls.push(Stall { from_ns: 3000 * MS, until_ns: 3050 * MS });
    let mut pair = pair_of(&p, &c, spec);
    pair.run_to_end();
    let late: Vec<_> = pair.ticks().iter().filter(|t| t.record.outcome.missed).collect();
    assert_eq!(late.len(), 1);
    let t = &late[0].record;
    // Samples 3000..=3050 (300.0 to 305.0 s of plant time), all in the tick at 3.05 s, which
    // answers the newest.
    assert_eq!((t.new_samples, t.skipped, late[0].command.reply_to), (51, 49, 3050));
    // One miss is not ten in a row, and 50 ms is within both timeouts: no fail-safe.
    assert!(pair.ticks().iter().skip(1).all(|t| t.command.mode == Mode::Normal));
    assert_eq!(pair.plant().counters().timeouts, 0);
    assert_eq!(pair.controller().counters().samples_ok, 5001);
    let err = final_error_k(&pair);
    assert!(err <= 1.0, "final error {err} K");
}

#[test]
fn ten_deadline_misses_in_a_row_go_fail_safe_until_a_tick_is_on_time() {
    // Ticks 1000..1020 each take 1.5 periods: each misses its deadline (and skips a start).
    let (p, mut c) = hil_configs(300.0, Faults::default());
    c.max_consecutive_misses = 10;
    let mut spec = PairSpec::from_configs(&p, &c, None);
    spec.exec_delays.push(ExecDelay {
        first_tick: 1000,
        last_tick: 1020,
        every_n: 1,
        delay_ns: 1_500_000,
    });
    let mut pair = pair_of(&p, &c, spec);
    pair.run_to_end();
    let fail_safe: Vec<u64> = pair
        .ticks()
        .iter()
        .filter(|t| t.command.mode == Mode::FailSafe)
        .map(|t| t.record.tick)
        .collect();
    // The command of a tick goes out with the misses before it: the 11th late tick (1010) is
    // the first fail-safe one, and the first on-time tick (1020) still sees the run of 20.
    assert_eq!(fail_safe, (1010..=1020).collect::<Vec<_>>());
    for t in pair.ticks().iter().filter(|t| t.command.mode == Mode::FailSafe) {
        assert_eq!(FailSafeReasons::from_bits(t.record.reasons), DeadlineMisses.into());
        assert_eq!(t.command.u_cal_cm2_s_k, c.fail_safe_u());
    }
    let d = pair.deadlines();
    assert_eq!((d.deadline_misses, d.longest_miss_run, d.missed_cycles), (20, 20, 20));
    assert_eq!(pair.plant().counters().commands_fail_safe, 11);
    assert_eq!(
        pair.controller().counters().mode_changes,
        1 + 2,
        "leaving the start's, entering, leaving"
    );
}

#[test]
fn no_samples_for_the_timeout_goes_fail_safe_and_the_plant_cools_until_they_return() {
    // The uplink is down for 300 ms from 3 s: samples 3000..3299 are lost. The last one in
    // (2999) came at 2.999 s; 200 ms later (sample_timeout_ms) the ticks go fail-safe, until
    // sample 3300.
    let (p, c) = hil_configs(500.0, Faults::default());
    let mut spec = PairSpec::from_configs(&p, &c, None);
    spec.uplink.outages.push((3000 * MS, 3300 * MS));
    let mut pair = pair_of(&p, &c, spec);
    pair.run_to_end();
    assert_eq!(pair.uplink().lost_to_outages, 300);
    let fail_safe: Vec<u64> = pair
        .ticks()
        .iter()
        .filter(|t| t.command.mode == Mode::FailSafe)
        .map(|t| t.record.tick)
        .collect();
    assert_eq!(fail_safe, (3200..3300).collect::<Vec<_>>());
    assert!(
        pair.ticks()[3200..3300]
            .iter()
            .all(|t| FailSafeReasons::from_bits(t.record.reasons) == NoSamples.into())
    );
    // The plant, still commanded, applied the fail-safe U from tick 3200's command on.
    for s in &pair.samples()[3201..=3300] {
        assert_eq!(
            (s.u_cal_cm2_s_k, s.plant_mode),
            (c.fail_safe_u(), PlantMode::Commanded),
            "{}",
            s.seq
        );
    }
    assert_eq!(pair.plant().counters().timeouts, 0);
    let err = final_error_k(&pair);
    assert!(err <= 1.0, "final error {err} K");
}

/// A controller killed and restarted (the real-process test of hil.rs until issue 31, with the
/// outage exact): the controller is gone from 3.0 to 3.1 s of wall time (300 to 310 s of
/// plant time), the plant's timeout is 50 ms.
#[test]
fn a_killed_controller_sends_the_plant_fail_safe_and_a_restarted_one_resumes_control() {
    let (mut p, c) = hil_configs(700.0, Faults::default());
    p.command_timeout_ms = 50;
    let mut spec = PairSpec::from_configs(&p, &c, None);
    spec.stalls.push(Stall { from_ns: 3000 * MS, until_ns: 3100 * MS });
    let mut pair = pair_of(&p, &c, spec);
    pair.run_to(3100 * MS - 1);
    // The set point held before the kill: over the 100 s of plant time before it.
    let m = *pair.plant().model();
    let before: Vec<f64> = pair
        .samples()
        .iter()
        .filter(|s| (200.0..300.0).contains(&s.t_s))
        .map(|s| (m.temperature(s.x[1]) - m.scales.t_d).abs())
        .collect();
    let err = before.iter().sum::<f64>() / before.len() as f64;
    assert!(before.len() == 1000 && err <= 1.0, "{err} K over 200–300 s, before the kill");
    pair.restart_controller(
        ControllerSetup::new("c.json", c.clone()).unwrap().core(None, 3100 * MS),
    );
    pair.run_to_end();
    let plant = pair.plant().counters();
    assert_eq!((plant.timeouts, plant.sessions), (1, 2));
    // The last command (tick 2999) came at 2.999 s: the slot at 3.050 s is the first more
    // than 50 ms later; the restarted controller's first command comes at 3.1 s.
    let timed_out: Vec<u64> = pair
        .samples()
        .iter()
        .filter(|s| s.plant_mode == PlantMode::TimedOut)
        .map(|s| s.seq)
        .collect();
    assert_eq!(timed_out, (3050..=3100).collect::<Vec<_>>());
    assert!(pair.samples()[3050..=3100].iter().all(|s| s.u_cal_cm2_s_k == p.u_max_cal_cm2_s_k));
    assert!(pair.samples()[3101..].iter().all(|s| s.plant_mode == PlantMode::Commanded));
    // The new controller took the 101 samples queued while it was away as one new session.
    let first = pair.ticks().iter().find(|t| t.record.timing.woke_ns == 3100 * MS).unwrap();
    assert_eq!((first.record.new_samples, first.counters.sessions), (101, 1));
    assert_eq!(first.command.seq, 1);
    let err = final_error_k(&pair);
    assert!(err <= 1.0, "final error {err} K after the restart");
}

/// The oracle: in `sim`'s deterministic case every β the controller computed is the law's β
/// of the plant's true state at that sample.
#[test]
fn the_deterministic_case_computes_beta_from_the_true_state() {
    let s = cstrctl::offline::scenario::Scenario::load("paper-control").unwrap();
    let case = s.cases.iter().find(|c| c.mode == ControlMode::Deterministic).unwrap();
    let mut pair = cstrctl::offline::sim::pair_for(case).unwrap();
    pair.run_to_end();
    let m = *pair.plant().model();
    let law = case.control.law(&m);
    assert_eq!(pair.accepted().len(), pair.samples().len());
    for (a, s) in pair.accepted().iter().zip(pair.samples()) {
        assert_eq!(a.seq, s.seq);
        let x = nalgebra::Vector2::new(s.x[0], s.x[1]);
        let (beta, u) = law.compute(&m, &x);
        // Up to the rounding of the temperature in the datagram.
        assert!((a.beta - beta[0]).abs() <= 1e-12, "sample {}: {} vs {}", s.seq, a.beta, beta[0]);
        assert_eq!(a.u_law, u[0], "sample {}", s.seq);
    }
}

/// The per-tick path of both daemons (codec, `handle_datagram`, `poll_command`, the plant's
/// integration and command handling, the deadline bookkeeping), through the pair, allocates
/// nothing once the loop runs: the pair's own records are reserved for the whole run.
#[test]
fn the_loop_allocates_nothing_per_tick() {
    let (p, c) = hil_configs(200.0, Faults::default());
    let mut pair = Pair::from_configs(&p, &c, Some(key())).unwrap();
    pair.run_to(100 * MS);
    let before = cstrctl::runtime::alloc_count::thread_allocations().unwrap();
    pair.run_to_end();
    let after = cstrctl::runtime::alloc_count::thread_allocations().unwrap();
    assert_eq!(pair.ticks().len(), 2001);
    assert_eq!(after - before, 0, "allocations over 1900 ticks");
}

fn same<T: std::fmt::Debug>(a: &[T], b: &[T]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| format!("{x:?}") == format!("{y:?}"))
}

fn faults_strategy() -> impl proptest::strategy::Strategy<Value = Faults> {
    use proptest::prelude::*;
    (
        0u64..6,
        0u64..6,
        0u64..6,
        0.0..0.3f64,
        0.0..0.2f64,
        0.0..0.2f64,
        0.0..0.2f64,
        0.0..5.0f64,
        any::<u64>(),
    )
        .prop_map(|(d, u, r, dr, ur, rr, yr, ms, seed)| Faults {
            drop_every_n: d,
            duplicate_every_n: u,
            reorder_every_n: r,
            drop_rate: dr,
            duplicate_rate: ur,
            reorder_rate: rr,
            delay_rate: yr,
            delay_ms: ms,
            seed,
        })
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]

    /// Whatever both links do (faults, latency) and however late the ticks run, every
    /// datagram delivered is used or refused with a reason exactly once on each side, the
    /// filter never goes back in sequence, and the run is a function of its inputs.
    #[test]
    fn any_faults_on_both_links_are_accounted_for_and_deterministic(
        up in faults_strategy(),
        down in faults_strategy(),
        up_latency_us in 0u64..3000,
        down_latency_us in 0u64..3000,
        first_tick_us in 0u64..1000,
        delay_every in 1u64..20,
        delay_us in 0u64..5000,
    ) {
        let (p, c) = hil_configs(30.0, Faults::default());
        let mut spec = PairSpec::from_configs(&p, &c, Some(key()));
        spec.uplink.faults = up;
        spec.downlink.faults = down;
        spec.uplink.latency_ns = up_latency_us * 1000;
        spec.downlink.latency_ns = down_latency_us * 1000;
        spec.first_tick_ns = first_tick_us * 1000;
        spec.exec_delays.push(ExecDelay { first_tick: 0, last_tick: u64::MAX, every_n: delay_every, delay_ns: delay_us * 1000 });
        let run = || {
            let mut pair =
                Pair::new(p.core(Some(key()), 0), ControllerSetup::new("c.json", c.clone()).unwrap().core(Some(key()), 0), spec.clone()).unwrap();
            pair.run_to_end();
            pair.run_to(pair.now_ns() + 50 * MS);
            pair
        };
        let pair = run();
        let ctl = pair.controller().counters();
        proptest::prop_assert_eq!(ctl.samples_ok + ctl.rejected.total(), pair.uplink().delivered);
        let plant = pair.plant().counters();
        proptest::prop_assert_eq!(plant.commands_ok + plant.rejected.total(), pair.downlink().delivered);
        proptest::prop_assert_eq!(ctl.commands, pair.ticks().len() as u64);
        for l in [pair.uplink(), pair.downlink()] {
            let f = l.faults;
            proptest::prop_assert!(l.delivered <= f.sent);
            proptest::prop_assert!(f.sent <= f.offered - f.dropped + f.duplicated);
        }
        proptest::prop_assert!(pair.accepted().windows(2).all(|w| w[0].seq < w[1].seq));
        // Bit for bit (Debug prints every f64 exactly; a β of NaN before the first sample
        // compares equal this way).
        let again = run();
        proptest::prop_assert!(same(again.ticks(), pair.ticks()), "ticks differ");
        proptest::prop_assert!(same(again.samples(), pair.samples()), "samples differ");
    }
}

/// The telemetry CSV the controller writes from its tick records reads back by column name,
/// row for row, the filter's own columns (here k estimated) included in the header and in
/// every row (the reader refuses a row of another length).
#[test]
fn telemetry_rows_read_back_by_name() {
    let (p, mut c) = hil_configs(20.0, Faults::default());
    c.filter.estimate = vec!["k".into()];
    c.filter.p0 = cstrctl::core::config::P0Spec::All(1.0);
    let mut pair = Pair::from_configs(&p, &c, None).unwrap();
    pair.run_to_end();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("telemetry.csv");
    let model = c.physical.groups();
    let mut stats = cstrctl::runtime::controller::stats::Stats::new(
        model,
        &c.filter.estimate,
        Some((&path, 1)),
        1e3,
        1e3,
    )
    .unwrap();
    for t in pair.ticks() {
        stats.on_record(&t.record);
    }
    assert_eq!(stats.close_telemetry(), None);
    let text = std::fs::read_to_string(&path).unwrap();
    let header = text.lines().next().unwrap();
    assert!(header.contains(",temperature_hat_k,k_hat,p00,p11,p22,beta,"), "{header}");
    let rows = cstrctl::runtime::controller::stats::read_telemetry(&path).unwrap();
    assert_eq!(rows.len(), pair.ticks().len());
    for (row, t) in rows.iter().zip(pair.ticks()) {
        let r = &t.record;
        assert_eq!((row.tick, row.sample_seq), (r.tick, r.sample.map(|s| s.seq)));
        // The estimate is written from the first sample on; before it, the cell is empty.
        let t_hat = r.sample.map(|_| model.temperature(r.estimate.x[1]));
        assert_eq!(row.temperature_hat_k, t_hat);
        assert_eq!(row.u_cal_cm2_s_k, r.u_cal_cm2_s_k);
        let s = r.sample;
        assert_eq!(
            (row.plant_time_s, row.y_k),
            (s.map(|s| s.plant_time_s), s.map(|s| s.temperature_k))
        );
    }
}
