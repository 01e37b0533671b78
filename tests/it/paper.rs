//! The paper's results, reproduced offline in simulated time (issue #2, "What must hold").
//! Bounds and regression figures come from `tests/data/paper-reference.json`, which cites
//! where each comes from.

use cstrctl::offline::scenario::Scenario;
use cstrctl::offline::sim::{CaseSummary, run_case};
use serde_json::Value;

fn reference() -> Value {
    let text =
        std::fs::read_to_string(crate::support::repo_file("tests/data/paper-reference.json"))
            .expect("reference data");
    serde_json::from_str(&text).expect("reference JSON")
}

fn claim(r: &Value, name: &str) -> f64 {
    r["claims"][name]["value"].as_f64().unwrap_or_else(|| panic!("claim {name} missing"))
}

fn run(scenario: &str, seed: u64) -> Vec<CaseSummary> {
    let mut s = Scenario::load(scenario).unwrap();
    s.cases
        .iter_mut()
        .map(|c| {
            c.seed = seed;
            run_case(c).unwrap().summary
        })
        .collect()
}

fn case<'a>(cases: &'a [CaseSummary], name: &str) -> &'a CaseSummary {
    cases.iter().find(|c| c.name == name).unwrap_or_else(|| panic!("no case {name}"))
}

#[test]
fn closed_loop_filtered_follows_deterministic_and_unfiltered_fails() {
    let r = reference();
    // Several seeds: the claims are about the scheme, not one lucky noise sequence.
    for seed in [1, 2, 3] {
        let cases = run("paper-control", seed);
        let (d, u, f) =
            (case(&cases, "deterministic"), case(&cases, "unfiltered"), case(&cases, "filtered"));
        let ratio = f.control.ise / d.control.ise;
        assert!(
            ratio <= claim(&r, "filtered_ise_max_ratio_to_deterministic"),
            "seed {seed}: filtered ISE {} vs deterministic {}",
            f.control.ise,
            d.control.ise
        );
        assert!(
            u.control.final_mean_abs_temperature_error_k
                >= claim(&r, "unfiltered_final_error_min_k"),
            "seed {seed}: unfiltered final error {} K",
            u.control.final_mean_abs_temperature_error_k
        );
        assert!(u.control.settling_time_s.is_none(), "seed {seed}: unfiltered settled");
        for c in [d, f] {
            assert!(
                c.control.final_mean_abs_temperature_error_k
                    <= claim(&r, "controlled_final_error_max_k"),
                "seed {seed}: {} final error {}",
                c.name,
                c.control.final_mean_abs_temperature_error_k
            );
            assert!(c.control.settling_time_s.is_some(), "seed {seed}: {} never settled", c.name);
        }
    }
}

#[test]
fn state_estimates_converge_from_temperature_alone_under_error_model_i() {
    let r = reference();
    for seed in [1, 2, 3] {
        let cases = run("paper-estimation", seed);
        let c = case(&cases, "model-I");
        let e = &c.estimation;
        assert!(
            e.measurement_error_sd_k >= claim(&r, "model_i_measurement_sd_min_k"),
            "seed {seed}: noise sd only {} K",
            e.measurement_error_sd_k
        );
        assert!(
            e.temperature_error_40_50s_k <= claim(&r, "estimation_error_40_50s_max_k"),
            "seed {seed}: |T̂ − T| at 40–50 s = {} K",
            e.temperature_error_40_50s_k
        );
        assert!(e.final_temperature_error_k < 1.0, "seed {seed}: {}", e.final_temperature_error_k);
    }
}

#[test]
fn k_is_estimated_under_error_model_ii_from_both_initial_guesses() {
    let r = reference();
    let cases = run("paper-parameter", 1);
    for name in ["k0.3-model-II", "k0.7-model-II"] {
        let k = case(&cases, name).estimation.parameters["k"];
        assert!(
            (k.final_estimate - k.true_value).abs()
                <= claim(&r, "parameter_final_error_max_model_ii"),
            "{name}: k̂ = {} (true {})",
            k.final_estimate,
            k.true_value
        );
        assert!((k.initial_estimate - k.true_value).abs() > 0.15, "{name} started at the truth");
    }
}

#[test]
fn regression_figures_at_seed_1() {
    let r = reference();
    let tol = r["regression"]["relative_tolerance"].as_f64().unwrap();
    let mut runs = std::collections::BTreeMap::new();
    for (key, want) in r["regression"]["cases"].as_object().unwrap() {
        let (scenario, name) = key.split_once('/').unwrap();
        let cases = runs.entry(scenario.to_string()).or_insert_with(|| run(scenario, 1));
        let c = case(cases, name);
        for (field, w) in want.as_object().unwrap() {
            let got = match field.as_str() {
                "ise" => c.control.ise,
                "final_mean_abs_temperature_error_k" => {
                    c.control.final_mean_abs_temperature_error_k
                }
                "k_final" => c.estimation.parameters["k"].final_estimate,
                other => panic!("unknown regression field {other}"),
            };
            let w = w.as_f64().unwrap();
            assert!((got - w).abs() <= tol * w.abs(), "{key} {field}: {got} vs reference {w}");
        }
    }
}
