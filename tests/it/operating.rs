//! Issue 21's figures for an operator's set-point changes, in memory (`sim` on `Pair`): the
//! built-in `setpoint-change` scenario over seeds 1..50, and a schedule with a ramp, a manual
//! period and the return to auto.

use cstrctl::offline::scenario::{OperatorStep, Scenario};
use cstrctl::offline::sim::{CaseRun, run_case};

use crate::support::{svg_has_vertical_set_point_dash, svg_rects};

fn percentile(mut v: Vec<f64>, p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    let i = ((v.len() - 1) as f64 * p).round() as usize;
    v[i]
}

/// Seeds 1..=50 of each case of `setpoint-change`, on two threads.
fn runs() -> Vec<(String, Vec<CaseRun>)> {
    let s = Scenario::load("setpoint-change").unwrap();
    s.cases
        .iter()
        .map(|case| {
            let seeds: Vec<u64> = (1..=50).collect();
            let runs = std::thread::scope(|sc| {
                let halves: Vec<_> = seeds
                    .chunks(25)
                    .map(|ch| {
                        sc.spawn(move || {
                            ch.iter()
                                .map(|&seed| {
                                    let mut c = case.clone();
                                    c.seed = seed;
                                    run_case(&c).unwrap()
                                })
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                halves.into_iter().flat_map(|h| h.join().unwrap()).collect::<Vec<_>>()
            });
            (case.name.clone(), runs)
        })
        .collect()
}

/// The bounds: each new set point (450 K at 250 s, 460.91 K at 400 s) within ±1 K,
/// median within 60 s of plant time and p90 within 120 s; no filter failure; the shipped law
/// switching ≥ 100× less than the paper's (median over seeds).
#[test]
fn setpoint_change_settles_on_each_new_set_point_over_50_seeds() {
    let runs = runs();
    let by = |name: &str| &runs.iter().find(|(n, _)| n == name).unwrap().1;
    for (name, runs) in &runs {
        let mut settle = Vec::new();
        for r in runs {
            let s = &r.summary;
            assert_eq!(s.filter_failures, 0, "{name} seed {}", r.spec.seed);
            assert_eq!(s.setpoint_settling_s.len(), 2);
            for (i, t) in s.setpoint_settling_s.iter().enumerate() {
                let t = t.unwrap_or_else(|| {
                    panic!("{name} seed {}: change {i} never settled", r.spec.seed)
                });
                settle.push(t);
            }
            // At the end, on the set point the schedule left (460.91 K).
            assert_eq!(r.records.last().unwrap().setpoint_k, 460.91);
        }
        let (p50, p90, max) = (
            percentile(settle.clone(), 0.5),
            percentile(settle.clone(), 0.9),
            percentile(settle, 1.0),
        );
        eprintln!(
            "{name}: settling after a set-point change: median {p50:.1} s, p90 {p90:.1} s, max {max:.1} s"
        );
        assert!(p50 <= 60.0 && p90 <= 120.0, "{name}: median {p50} s, p90 {p90} s");
    }
    let fewer: Vec<f64> = by("paper-law")
        .iter()
        .zip(by("shipped-law"))
        .map(|(p, s)| p.summary.control.switches as f64 / s.summary.control.switches.max(1) as f64)
        .collect();
    let (med, min) = (percentile(fewer.clone(), 0.5), percentile(fewer, 0.0));
    eprintln!("shipped law: {med:.0}× fewer switches than the paper's (median), {min:.0}× (least)");
    assert!(med >= 100.0, "only {med}× fewer switches");
}

/// A ramp down, a manual period and auto again in one case: the set point in force moves at
/// the ramp's rate, U is the operator's in manual, does not change at the instant of auto nor
/// before the law's dwell, and the loop settles on the ramp's target.
#[test]
fn a_ramp_and_a_manual_period_in_a_scenario() {
    let s = Scenario::load("setpoint-change").unwrap();
    let mut c = s.cases.iter().find(|c| c.name == "shipped-law").unwrap().clone();
    let step = |at_s| OperatorStep {
        at_s,
        setpoint_k: None,
        ramp_k_per_min: None,
        manual_u: None,
        auto: false,
        reset_filter: false,
        ack: false,
    };
    c.operator = vec![
        OperatorStep { setpoint_k: Some(450.0), ramp_k_per_min: Some(6.0), ..step(250.0) },
        OperatorStep { manual_u: Some(6e-4), ..step(420.0) },
        OperatorStep { auto: true, ..step(440.0) },
        OperatorStep { reset_filter: true, ..step(450.0) },
    ];
    let r = run_case(&c).unwrap();
    let at = |t: f64| r.records.iter().position(|x| x.t_s >= t - 1e-9).unwrap();
    // 10.91 K at 6 K/min: from 460.91 K at 250 s to 450 K at 359.1 s.
    let mid = &r.records[at(300.0)];
    assert!((mid.setpoint_k - (460.91 - 5.0)).abs() < 0.02, "{}", mid.setpoint_k);
    assert_eq!(r.records[at(360.0)].setpoint_k, 450.0);
    let manual = &r.records[at(420.0)..at(440.0)];
    assert!(manual.iter().all(|x| x.manual && x.u == 6e-4), "manual U throughout");
    // Bumpless: U at the sample of `auto` is the manual one, and the dwell (1 s) holds it
    // from the instant of auto, which the core knows in plant time as its last sample's
    // (439.9 s): no change before 440.9 s.
    let i = at(440.0);
    assert!(!r.records[i].manual);
    let held: Vec<(f64, f64)> = r.records[i - 1..at(441.5)].iter().map(|x| (x.t_s, x.u)).collect();
    assert!(r.records[i - 1..at(440.9)].iter().all(|x| x.u == 6e-4), "within the dwell: {held:?}");
    assert_eq!(r.summary.filter_failures, 0);
    let last = r.summary.setpoint_settling_s[0].expect("settles on 450 K");
    eprintln!("ramp to 450 K: within 1 K {last:.1} s after the ramp began");
    assert!(last < 300.0);
}

/// Issue 21 points 4–5: a case's figure draws the set point in force as a step and shades the
/// manual period across its panels (in place of a "who sent U" panel).
#[test]
fn a_case_figure_draws_the_set_point_step_and_shades_manual() {
    let s = Scenario::load("setpoint-change").unwrap();
    let mut c = s.cases.iter().find(|c| c.name == "shipped-law").unwrap().clone();
    c.operator = vec![
        OperatorStep { at_s: 250.0, setpoint_k: Some(450.0), ..c_step() },
        OperatorStep { at_s: 420.0, manual_u: Some(6e-4), ..c_step() },
        OperatorStep { at_s: 440.0, auto: true, ..c_step() },
    ];
    let r = run_case(&c).unwrap();
    let dir = tempfile::tempdir().unwrap();
    cstrctl::offline::report::write_sim_outputs(dir.path(), "t", "", std::slice::from_ref(&r))
        .unwrap();
    let svg = std::fs::read_to_string(dir.path().join(format!("{}.svg", c.name))).unwrap();
    assert!(svg.contains("T^d (set point in force)") && svg.contains("manual U (operator)"));
    assert!(!svg.contains("who sent U"), "the bands replace the mode panel");
    assert!(svg_has_vertical_set_point_dash(&svg), "the set point is not drawn as a step");
    // 20 s of manual in the run's plant time, a band of that share of the 673 px plot area in
    // every panel (T, c, U and its rate if chattering), and the legend's swatch.
    let span = r.records.last().unwrap().t_s - r.records[0].t_s;
    let want = 20.0 / span * 673.0;
    let all = svg_rects(&svg, "#56B4E9");
    let bands: Vec<&(f64, f64)> = all.iter().filter(|b| (b.1 - want).abs() < 2.0).collect();
    assert!(bands.len() >= 3 && bands.len() + 1 == all.len(), "want {want}: {all:?}");
}

fn c_step() -> OperatorStep {
    OperatorStep {
        at_s: 0.0,
        setpoint_k: None,
        ramp_k_per_min: None,
        manual_u: None,
        auto: false,
        reset_filter: false,
        ack: false,
    }
}

/// Issue 34, point 2: what one `reset-filter` costs, which is why the control socket takes at
/// most one a minute (`core::operator::MIN_FILTER_RESET_INTERVAL_S`). The shipped law and
/// filter on the `setpoint-change` scenario's case, error model I, held at the design point,
/// a reset at 300 s against the same seed without it, seeds 1..20: the largest |T − T^d| in
/// the 100 s after it, with the reset less without (the figure in docs/OPERATING.md).
#[test]
fn one_filter_reset_costs_a_few_kelvin() {
    let s = Scenario::load("setpoint-change").unwrap();
    let base = s.cases.iter().find(|c| c.name == "shipped-law").unwrap().clone();
    let worst = |reset: bool, seed: u64| {
        let mut c = base.clone();
        c.seed = seed;
        c.duration_s = 400.0;
        c.operator = if reset {
            vec![OperatorStep { reset_filter: true, ..step_at(300.0) }]
        } else {
            vec![]
        };
        let r = run_case(&c).unwrap();
        let m = &r.model;
        r.records
            .iter()
            .filter(|x| (300.0..400.0).contains(&x.t_s))
            .map(|x| (m.temperature(x.x[1]) - m.scales.t_d).abs())
            .fold(0.0, f64::max)
    };
    let costs: Vec<f64> = std::thread::scope(|sc| {
        let h: Vec<_> = (1..=20u64)
            .map(|seed| sc.spawn(move || worst(true, seed) - worst(false, seed)))
            .collect();
        h.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let (p50, max) = (percentile(costs.clone(), 0.5), percentile(costs.clone(), 1.0));
    eprintln!(
        "one filter reset: largest |T − T^d| over the 100 s after it, less without: median {p50:.2} K, max {max:.2} K (seeds 1..20): {costs:.2?}"
    );
    assert!(max < 10.0, "a reset cost {max} K");
}

fn step_at(at_s: f64) -> OperatorStep {
    OperatorStep { at_s, ..c_step() }
}
