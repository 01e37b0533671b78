//! The input timing of protocol v1 (issue 22, point 1): when a change of U reaches the plant
//! is inferred from what the controller itself observes, and a peer's send stamp
//! (`sent_unix_ns`) is used only while it agrees with those observations. A plant whose
//! stamps are not a Unix clock, or not for a while, must leave the loop as good as one whose
//! stamps are right. On the in-memory loop (`Pair`), the plant's stamps scripted.

use cstrctl::core::control::ControlMode;
use cstrctl::core::faults::Faults;
use cstrctl::offline::scenario::{CaseSpec, HilSpec, configs_for};
use cstrctl::runtime::closed_loop::{Pair, PairSpec, unix_stamp};
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup};
use cstrctl::runtime::plant::PlantConfig;

const MS: u64 = 1_000_000;

/// The configs `cstrctl hil` runs a filtered case of `duration_s` with: ×100, a sample and a
/// tick every 1 ms of wall time.
fn hil_configs(duration_s: f64) -> (PlantConfig, ControllerConfig) {
    let case = CaseSpec {
        name: "case".into(),
        mode: ControlMode::Filtered,
        duration_s,
        hil: HilSpec { faults: Faults::default(), ..HilSpec::default() },
        ..CaseSpec::default()
    };
    let c = configs_for(&case, std::path::Path::new(".")).unwrap();
    (c.plant, c.controller)
}

/// What a run left: (mean |T − T^d| over the last 100 s, K; changes of U; |T̂ − T| at the
/// end, K; samples whose stamp the controller found implausible).
#[derive(Debug, Clone, Copy)]
struct Outcome {
    final_error_k: f64,
    u_changes: u64,
    estimate_error_k: f64,
    implausible_stamps: u64,
}

/// A 400 s run of the shipped loop, its ticks `phase_ns` after the samples, with the plant's
/// stamps from `stamp`.
fn run_at(stamp: fn(u64) -> u64, phase_ns: u64) -> Outcome {
    let (p, c) = hil_configs(400.0);
    let mut spec = PairSpec::from_configs(&p, &c, None);
    spec.first_tick_ns = phase_ns;
    spec.plant_stamp = stamp;
    let core = ControllerSetup::new("c.json", c.clone()).unwrap().core(None, 0);
    let mut pair = Pair::new(p.core(None, 0), core, spec).unwrap();
    pair.run_to_end();
    let m = *pair.plant().model();
    let t_end = pair.samples().last().unwrap().t_s;
    let errs: Vec<f64> = pair
        .samples()
        .iter()
        .filter(|s| s.t_s >= t_end - 100.0)
        .map(|s| (m.temperature(s.x[1]) - m.scales.t_d).abs())
        .collect();
    let k = pair.controller().counters();
    Outcome {
        final_error_k: errs.iter().sum::<f64>() / errs.len() as f64,
        u_changes: k.u_changes,
        estimate_error_k: (m.temperature(pair.controller().estimate().x[1])
            - m.temperature(pair.plant().state()[1]))
        .abs(),
        implausible_stamps: k.implausible_stamps,
    }
}

/// As [`run_at`], the ticks 0.7 ms after the samples: the time from a sample to its command
/// is not 0, and the receipt (at the tick) is 0.7 ms after the send.
fn run(stamp: fn(u64) -> u64) -> Outcome {
    run_at(stamp, 700_000)
}

/// A plant stamping its monotonic clock (ns since its start) instead of Unix time.
fn monotonic(ns: u64) -> u64 {
    ns
}

/// A plant stamping its monotonic clock for its first 100 ms of wall time (10 s of plant
/// time at ×100), Unix time after.
fn monotonic_at_first(ns: u64) -> u64 {
    if ns < 100 * MS { ns } else { unix_stamp(ns) }
}

/// A plant whose clock is 1 h behind.
fn an_hour_behind(ns: u64) -> u64 {
    unix_stamp(ns) - 3_600_000 * MS
}

fn assert_as_good(name: &str, got: Outcome, base: Outcome) {
    assert!(
        got.final_error_k <= 1.0 && got.final_error_k <= base.final_error_k + 0.1,
        "{name}: final |T − T^d| {:.3} K, {:.3} K with a right clock ({got:?})",
        got.final_error_k,
        base.final_error_k
    );
    // The shipped law changes U often near the set point (its singular band); the broken
    // timing multiplied that many times over.
    assert!(
        got.u_changes <= 3 * base.u_changes,
        "{name}: {} changes of U, {} with a right clock",
        got.u_changes,
        base.u_changes
    );
    assert!(
        got.estimate_error_k <= 1.0,
        "{name}: |T̂ − T| {:.3} K at the end",
        got.estimate_error_k
    );
    assert!(got.implausible_stamps > 0, "{name}: the wrong stamps were seen");
}

#[test]
fn a_plant_stamping_a_monotonic_clock_controls_as_well_as_one_stamping_unix_time() {
    let base = run(unix_stamp);
    assert_eq!(base.implausible_stamps, 0, "{base:?}");
    assert!(base.final_error_k <= 1.0, "{base:?}");
    assert_as_good("monotonic stamps", run(monotonic), base);
    assert_as_good("an hour behind", run(an_hour_behind), base);
    // Ticks at the samples' instants: the receipt is the send, so the controller's own
    // observation gives the very timing the right stamps give, to the bit.
    let (base, mono) = (run_at(unix_stamp, 0), run_at(monotonic, 0));
    assert_eq!(
        (mono.final_error_k, mono.u_changes, mono.estimate_error_k),
        (base.final_error_k, base.u_changes, base.estimate_error_k)
    );
}

#[test]
fn a_plant_whose_stamps_are_wrong_for_its_first_10_s_recovers_when_they_are_right() {
    let base = run(unix_stamp);
    let got = run(monotonic_at_first);
    assert_as_good("monotonic for the first 10 s", got, base);
    // Only the first 100 samples' stamps were wrong.
    assert!(got.implausible_stamps <= 101, "{got:?}");
}
