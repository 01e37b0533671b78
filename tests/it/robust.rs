//! The robust estimator (issue: the filter never fails, never diverges silently, recovers):
//! in simulated time, seeded, exact.

use cstrctl::offline::scenario::Scenario;
use cstrctl::offline::sim;
use cstrctl::offline::sweep;

/// The paper's own settings (singular P(0), no process noise) over many noise seeds: not a
/// single refused step. Before the factored filter, 6 of seeds 1..40 of paper-control failed
/// once each (a diagonal of P a hair below zero). The full 1..200 sweep is
/// `cstrctl sweep --seeds 1..200`; docs/ESTIMATOR.md has its figures.
#[test]
fn the_paper_scenarios_never_refuse_a_step() {
    for name in ["paper-control", "paper-estimation", "paper-parameter"] {
        let s = Scenario::load(name).unwrap();
        let w = sweep::run(&s, 1..=30, 2).unwrap();
        for c in &w.cases {
            assert_eq!(c.runs, 30);
            assert_eq!(c.filter_failures, 0, "{name}/{}: {c:?}", c.name);
        }
        if name == "paper-control" {
            let f = w.cases.iter().find(|c| c.name == "filtered").unwrap();
            let r = f.ise_ratio_to_deterministic.unwrap();
            // The filtered loop follows the deterministic one (README; paper Figs. 6–7).
            assert!(r.median < 1.1, "{r:?}");
        }
    }
}

fn case(s: &Scenario, name: &str, seed: u64) -> sim::CaseRun {
    let mut c = s.cases.iter().find(|c| c.name == name).unwrap().clone();
    c.seed = seed;
    sim::run_case(&c).unwrap()
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (n, s) = v.fold((0usize, 0.0), |(n, s), x| (n + 1, s + x));
    s / n as f64
}

/// The drift scenario: k steps 0.5 → 0.6 at 250 s; the filter with k augmented and process
/// noise on k tracks it. k̂ (mean over 330–350 s, 80–100 s after the step) within 3 % of
/// 0.6 and the temperature (mean |T − T^d| over 300–350 s) within 1 K, at seeds 1–4.
#[test]
fn a_drifting_plant_parameter_is_tracked() {
    let s = Scenario::load("drift").unwrap();
    for seed in 1..=4 {
        let run = case(&s, "filtered", seed);
        let m = run.model;
        let win = |a: f64, b: f64| run.records.iter().filter(move |r| (a..=b).contains(&r.t_s));
        let k_before = mean(win(230.0, 250.0).map(|r| r.estimate.params[0]));
        let k_after = mean(win(330.0, 350.0).map(|r| r.estimate.params[0]));
        assert!((k_before - 0.5).abs() < 0.05, "seed {seed}: k̂ {k_before} before the step");
        assert!((k_after - 0.6).abs() <= 0.03 * 0.6, "seed {seed}: k̂ {k_after} after the step");
        let dt = mean(win(300.0, 350.0).map(|r| (m.temperature(r.x[1]) - m.scales.t_d).abs()));
        assert!(dt < 1.0, "seed {seed}: |T − T^d| {dt} K");
        assert_eq!(run.summary.filter_failures, 0);
    }
}

fn biased(consistency: bool) -> Scenario {
    let mut filter = serde_json::json!({
        "initial_state": { "concentration_mol_cm3": 1.531e-7, "temperature_k": 475.91 },
        "p0": [[1e-6, 0], [0, 1e-6]],
        "m": 20,
        "process_noise": [1e-4, 1e-4]
    });
    if consistency {
        filter["consistency"] = serde_json::json!({
            "measurement_sd_k": 46, "window_samples": 300, "significance": 1e-5, "persist_samples": 30,
            "bias_allowance": 0.15, "bias_threshold": 40,
            "inflate_p": [[0.001, 0], [0, 1]]
        });
    }
    let text = serde_json::json!({
        "name": "biased-start",
        "description": "T̂(0) 15 K above the truth, P(0) small",
        "defaults": {
            "duration_s": 200, "sample_period_s": 0.1, "seed": 1, "noise": { "model": "I" },
            "plant": { "initial_concentration_mol_cm3": 1.531e-7, "initial_temperature_k": 460.91 },
            "filter": filter
        },
        "cases": [{ "name": "open-loop", "mode": "open-loop" }, { "name": "filtered", "mode": "filtered" }]
    });
    Scenario::parse("biased-start", &text.to_string()).unwrap()
}

/// A filter started 15 K off with a P(0) that claims ±0.35 K: its gain is too small to
/// come back (the paper's remark on P → 0). The consistency monitor sees the innovations'
/// mean, inflates P, and the estimate converges: mean |T̂ − T| over 40–50 s below 5 K
/// (σ of error model I: 46 K per sample), where without the monitor it is still > 7 K (the process noise brings it down only slowly).
#[test]
fn a_biased_start_is_detected_and_the_estimate_converges() {
    for name in ["open-loop", "filtered"] {
        for seed in 1..=3 {
            let with = case(&biased(true), name, seed);
            let without = case(&biased(false), name, seed);
            let err = |run: &sim::CaseRun| {
                let m = run.model;
                mean(
                    run.records
                        .iter()
                        .filter(|r| (40.0..=50.0).contains(&r.t_s))
                        .map(|r| (m.temperature(r.estimate.x[1]) - m.temperature(r.x[1])).abs()),
                )
            };
            let s = &with.summary;
            assert!(s.consistency_inflations >= 1, "{name} seed {seed}: {s:?}");
            assert!(s.first_inflation_s.is_some_and(|t| t <= 35.0), "{name} seed {seed}: {s:?}");
            assert!(err(&with) < 5.0, "{name} seed {seed}: {} K", err(&with));
            assert!(err(&without) > 7.0, "{name} seed {seed}: {} K", err(&without));
            eprintln!(
                "{name} seed {seed}: first inflation {:?} s, {:.2} K with, {:.2} K without",
                s.first_inflation_s,
                err(&with),
                err(&without)
            );
            assert_eq!(without.summary.consistency_inflations, 0);
        }
    }
}

/// The configs `cstrctl hil` runs a filtered case of `duration_s` with (×100, a sample and a
/// tick every 1 ms of wall time), the controller's filter as shipped in
/// config/controller.json.
fn hil_with_shipped_filter(
    duration_s: f64,
) -> (cstrctl::runtime::plant::PlantConfig, cstrctl::runtime::controller::ControllerConfig) {
    let p = crate::support::repo_file("config/controller.json");
    let shipped = cstrctl::runtime::controller::ControllerSetup::load(&p).unwrap().into_config();
    let case = cstrctl::offline::scenario::CaseSpec {
        name: "case".into(),
        mode: cstrctl::core::control::ControlMode::Filtered,
        duration_s,
        filter: shipped.filter,
        ..Default::default()
    };
    let c = cstrctl::offline::scenario::configs_for(&case, std::path::Path::new(".")).unwrap();
    (c.plant, c.controller)
}

/// A stall of the controller (no ticks; samples queue in the link) of 50 and of 100 ms at
/// plant t = 300 s, in the seeded closed loop: the stall is counted (49 / 99 starts missed),
/// the catch-up too (one tick took the 51 / 101 samples from 300.0 s on, in order, with the U
/// the plant had), and the loop is back at the set point: mean |T − T^d| over the last 100 s
/// ≤ 1 K, no filter failure.
#[test]
fn a_stall_is_counted_caught_up_and_the_loop_recovers() {
    use cstrctl::runtime::closed_loop::{Pair, PairSpec, Stall};
    const MS: u64 = 1_000_000;
    for (stall_ms, seed) in [(50, 1), (50, 2), (50, 3), (100, 1), (100, 2), (100, 3)] {
        let (mut p, c) = hil_with_shipped_filter(500.0);
        p.seed = seed;
        let mut spec = PairSpec::from_configs(&p, &c, None);
        spec.stalls.push(Stall { from_ns: 3000 * MS, until_ns: (3000 + stall_ms) * MS });
        let mut pair = Pair::new(
            p.core(None, 0),
            cstrctl::runtime::controller::ControllerSetup::new("c.json", c.clone())
                .unwrap()
                .core(None, 0),
            spec,
        )
        .unwrap();
        pair.run_to_end();
        let k = pair.controller().counters();
        let seed = format!("{stall_ms} ms, seed {seed}");
        assert_eq!((k.catch_up_ticks, k.max_samples_per_tick), (1, stall_ms + 1), "{seed}");
        assert_eq!(pair.deadlines().missed_cycles, stall_ms - 1, "{seed}");
        assert_eq!(k.filter_failures, 0, "{seed}");
        let m = pair.plant().model();
        let t_end = pair.samples().last().unwrap().t_s;
        let err = mean(
            pair.samples()
                .iter()
                .filter(|s| s.t_s >= t_end - 100.0)
                .map(|s| (m.temperature(s.x[1]) - m.scales.t_d).abs()),
        );
        assert!(err <= 1.0, "{seed}: final error {err} K");
        // The estimate after the catch-up follows the plant: mean |T̂ − T| over 310–400 s.
        let est =
            mean(pair.accepted().iter().filter(|a| (310.0..=400.0).contains(&a.t_s)).map(|a| {
                let s = &pair.samples()[a.seq as usize];
                (m.temperature(a.estimate.x[1]) - m.temperature(s.x[1])).abs()
            }));
        assert!(est < 1.0, "{seed}: estimation error {est} K after the stall");
    }
}

/// What `cstrctl hil` runs with no arguments (the shipped-law scenario) is the filter the
/// shipped controller configs run, not a copy that drifts from it.
#[test]
fn the_main_job_and_the_shipped_configs_run_one_filter() {
    let dir = crate::support::repo_file("config");
    let shipped = |f: &str| {
        cstrctl::runtime::controller::ControllerSetup::load(&dir.join(f))
            .unwrap()
            .into_config()
            .filter
    };
    let want = shipped("controller.json");
    assert_eq!(shipped("reactor2.json"), want);
    assert!(want.consistency.is_some() && !want.process_noise.is_empty(), "{want:?}");
    for c in Scenario::load("shipped-law").unwrap().cases {
        assert_eq!(c.filter, want, "shipped-law case {}", c.name);
    }
    for c in Scenario::load("estimation-benchmark").unwrap().cases {
        assert_eq!(c.filter, want, "estimation-benchmark case {}", c.name);
    }
    let tuned: Vec<_> = Scenario::load("tuned-control")
        .unwrap()
        .cases
        .into_iter()
        .filter(|c| c.name.ends_with("-tuned"))
        .collect();
    assert_eq!(tuned.len(), 2, "a tuned case per error model");
    for c in tuned {
        assert_eq!(c.filter, want, "tuned-control case {}", c.name);
    }
}
