//! The actuator-friendly law: the paper's mode unchanged bit-for-bit, the
//! actuator limits honoured in a closed-loop run, and the shipped default's goal figure.

use cstrctl::offline::scenario::Scenario;
use cstrctl::offline::sim::{Record, run_case};

/// FNV-1a over the bits of every field of every record that the law and the filter decide.
fn digest(records: &[Record]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: f64| {
        for b in v.to_bits().to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for r in records {
        for v in [r.t_s, r.x[0], r.x[1], r.y_k, r.beta, r.u, r.estimate.x[0], r.estimate.x[1]] {
            eat(v);
        }
        for p in r.estimate.params.iter().chain(r.estimate.p_diag.iter()) {
            eat(*p);
        }
    }
    format!("{h:016x}")
}

const DIGESTS: &str = "tests/data/paper-mode-digests.json";

/// Every case of the paper scenarios, at seeds 1 and 2: the same records, bit for bit, as
/// before the actuator limits existed (the digests in the data file were written by the
/// commit it names, with `PAPER_MODE_DIGESTS=write`).
#[test]
fn the_paper_mode_is_unchanged_bit_for_bit() {
    let mut got = serde_json::Map::new();
    for name in ["paper-control", "paper-estimation", "paper-parameter"] {
        let s = Scenario::load(name).unwrap();
        for seed in [1, 2] {
            for c in &s.cases {
                let mut c = c.clone();
                c.seed = seed;
                let run = run_case(&c).unwrap();
                got.insert(format!("{name}/{}/seed{seed}", c.name), digest(&run.records).into());
            }
        }
    }
    if std::env::var("PAPER_MODE_DIGESTS").as_deref() == Ok("write") {
        let doc = serde_json::json!({
            "source": "written by `PAPER_MODE_DIGESTS=write cargo test --release --test law the_paper_mode` at commit 6631a6d (before the actuator limits); FNV-1a over the bits of every sim record",
            "digests": got,
        });
        std::fs::write(
            crate::support::repo_file(DIGESTS),
            serde_json::to_string_pretty(&doc).unwrap() + "\n",
        )
        .unwrap();
        return;
    }
    let want: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(crate::support::repo_file(DIGESTS)).expect("digest file"),
    )
    .unwrap();
    let want = want["digests"].as_object().expect("digests");
    assert_eq!(want.len(), got.len(), "cases: {:?} vs {:?}", want.keys(), got.keys());
    for (k, v) in want {
        assert_eq!(got.get(k), Some(v), "{k} changed");
    }
}

fn paper_control_filtered(noise_model_ii: bool) -> cstrctl::offline::scenario::CaseSpec {
    let s = Scenario::load("law-tradeoff").unwrap();
    let name = if noise_model_ii { "II-eps0-dwell0" } else { "I-eps0-dwell0" };
    s.cases.into_iter().find(|c| c.name == name).expect("the paper-law case")
}

fn changes_of_u(records: &[Record]) -> Vec<(f64, f64)> {
    records.windows(2).filter(|w| w[0].u != w[1].u).map(|w| (w[1].t_s, w[1].u)).collect()
}

/// The minimum dwell on the whole closed loop (the daemon's core, through the wire format):
/// where the paper's law changes U at almost every sample, no two changes of U come closer
/// than the dwell, in plant time.
#[test]
fn a_closed_loop_run_honours_the_dwell() {
    let mut c = paper_control_filtered(false);
    let paper = run_case(&c).unwrap();
    c.control.min_dwell_s = 2.0;
    let run = run_case(&c).unwrap();
    let at = changes_of_u(&run.records);
    assert!(changes_of_u(&paper.records).len() > 1000, "the paper's law chatters");
    assert!(at.len() > 20, "the dwell binds: {} changes", at.len());
    for w in at.windows(2) {
        assert!(w[1].0 - w[0].0 >= 2.0 - 1e-9, "changes of U at {} s and {} s", w[0].0, w[1].0);
    }
    assert!(run.summary.actuator.dwell_holds > 0);
    // Every change of U between samples is a move the law started (no rate limit here).
    assert!(run.summary.actuator.moves >= run.summary.control.switches, "{:?}", run.summary);
}

/// The rate limit on the whole closed loop: between consecutive samples U moves by at most
/// the limit times their spacing.
#[test]
fn a_closed_loop_run_honours_the_rate_limit() {
    let mut c = paper_control_filtered(false);
    let rate = 2e-4;
    c.control.rate_limit_cal_cm2_s_k_per_s = Some(rate);
    let run = run_case(&c).unwrap();
    let mut ramps = 0;
    for w in run.records.windows(2) {
        let du = (w[1].u - w[0].u).abs();
        assert!(
            du <= rate * (w[1].t_s - w[0].t_s) * (1.0 + 1e-9),
            "U from {} to {} in {} s",
            w[0].u,
            w[1].u,
            w[1].t_s - w[0].t_s
        );
        ramps += usize::from(du > 0.0 && du < 1e-4);
    }
    assert!(ramps > 100, "U ramps ({ramps} partial steps)");
    assert!(run.summary.actuator.rate_limited > 0);
}

/// The law the shipped controller configs use.
fn shipped_law() -> cstrctl::core::config::ControlSpec {
    let path = crate::support::repo_file("config/controller.json");
    cstrctl::runtime::controller::ControllerSetup::load(&path).unwrap().into_config().control
}

/// The shipped configs, the units' configs and `cstrctl hil`'s default scenario run one law.
#[test]
fn the_shipped_configs_and_hil_agree_on_the_law() {
    let law = |c: &cstrctl::core::config::ControlSpec| {
        (
            c.singular_epsilon,
            c.min_dwell_s,
            c.dwell_yield_beta,
            c.rate_limit_cal_cm2_s_k_per_s,
            c.caution,
        )
    };
    let want = law(&shipped_law());
    assert!(want.0 > 0.0 && want.1 > 0.0, "the shipped law is not the paper's: {want:?}");
    assert!(want.4.is_some(), "the shipped law has the caution (docs/CONTROL.md, The start)");
    let path = crate::support::repo_file("config/reactor2.json");
    let r2 = cstrctl::runtime::controller::ControllerSetup::load(&path).unwrap().into_config();
    assert_eq!(law(&r2.control), want, "config/reactor2.json");
    for c in Scenario::load("shipped-law").unwrap().cases {
        assert_eq!(law(&c.control), want, "shipped-law case {}", c.name);
    }
    // The trade-off's check of the shipped law with the shipped filter runs the shipped filter.
    let shipped = cstrctl::runtime::controller::ControllerSetup::load(&crate::support::repo_file(
        "config/controller.json",
    ))
    .unwrap()
    .into_config();
    let t = Scenario::load("law-tradeoff").unwrap();
    let with_filter: Vec<_> =
        t.cases.iter().filter(|c| c.name.contains("shipped-filter")).collect();
    assert_eq!(with_filter.len(), 6);
    for c in with_filter {
        assert_eq!(c.filter, shipped.filter, "{}", c.name);
        if c.name.ends_with("shipped-law") {
            assert_eq!(law(&c.control), want, "{}", c.name);
        }
    }
    for name in ["paper-control", "paper-estimation", "paper-parameter"] {
        for c in Scenario::load(name).unwrap().cases {
            assert_eq!(
                law(&c.control),
                (0.0, 0.0, None, None, None),
                "{name} keeps the paper's law"
            );
        }
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len().div_ceil(2) - 1]
}

/// Issue 13's goal for the shipped law on paper-control's filtered loop: at least 100×
/// fewer changes of U than the paper's law at no more than 5 % more ISE, median over seeds
/// (docs/CONTROL.md has the 20-seed sweep; here 8 seeds, both error models).
#[test]
fn the_shipped_law_meets_the_goal() {
    for model_ii in [false, true] {
        let (mut ise, mut fewer) = (Vec::new(), Vec::new());
        for seed in 1..=8 {
            let mut c = paper_control_filtered(model_ii);
            c.seed = seed;
            let paper = run_case(&c).unwrap().summary;
            // (Without its caution: that needs a filter whose P is a covariance, not the
            // paper's M; the law's actuator limits are what this goal is about.)
            c.control = cstrctl::core::config::ControlSpec {
                u_lower_cal_cm2_s_k: c.control.u_lower_cal_cm2_s_k,
                u_upper_cal_cm2_s_k: c.control.u_upper_cal_cm2_s_k,
                caution: None,
                ..shipped_law()
            };
            let shipped = run_case(&c).unwrap().summary;
            ise.push(shipped.control.ise / paper.control.ise);
            fewer.push(paper.control.switches as f64 / shipped.control.switches.max(1) as f64);
        }
        let (ise, fewer) = (median(ise), median(fewer));
        eprintln!("model II: {model_ii}: ISE × {ise:.4}, {fewer:.0}× fewer switches");
        assert!(ise <= 1.05, "ISE × {ise}");
        assert!(fewer >= 100.0, "only {fewer}× fewer switches");
    }
}

/// The per-tick path with both actuator limits on (the dwell binding, U ramping), through
/// the closed loop, allocates nothing once the loop runs.
#[test]
fn the_limited_law_allocates_nothing_per_tick() {
    let mut c = paper_control_filtered(false);
    c.control.min_dwell_s = 2.0;
    c.control.rate_limit_cal_cm2_s_k_per_s = Some(2e-4);
    let mut pair = cstrctl::offline::sim::pair_for(&c).unwrap();
    pair.run_to(100 * pair.spec().sample_period_ns);
    let before = cstrctl::runtime::alloc_count::thread_allocations().unwrap();
    pair.run_to_end();
    let after = cstrctl::runtime::alloc_count::thread_allocations().unwrap();
    let a = pair.controller().counters().actuator;
    assert!(a.dwell_holds > 0 && a.rate_limited > 0, "{a:?}");
    assert!(pair.ticks().len() > 4000);
    assert_eq!(after - before, 0, "allocations over {} ticks", pair.ticks().len() - 100);
}

/// Issue 25's bound for the shipped law with the shipped filter (law-tradeoff's
/// `*-shipped-filter-*` cases), against the paper's law with that filter on the same seeds:
/// median ISE ratio ≤ 1.02, p90 ≤ 1.05, ≥ 100× fewer changes of U (median), no filter
/// failure. Seeds 1..60 here to stay within CI time; docs/CONTROL.md has the 200-seed run
/// (I: 1.002 / 1.040, 1043×; II: 1.001 / 1.001, 3174×). Without the dwell's yield (the
/// `*-eps2e-3-dwell1` cases, the law shipped before) the p90 under error model I is 1.25.
#[test]
fn the_shipped_law_has_no_tail_with_the_shipped_filter() {
    let mut s = Scenario::load("law-tradeoff").unwrap();
    s.cases.retain(|c| c.name.contains("shipped-filter"));
    let w = cstrctl::offline::sweep::run(&s, 1..=60, 2).unwrap();
    let case = |n: &str| w.cases.iter().find(|c| c.name == n).expect(n);
    for m in ["I", "II"] {
        let c = case(&format!("{m}-shipped-filter-shipped-law"));
        assert_eq!(
            c.paper_law_case.as_deref(),
            Some(format!("{m}-shipped-filter-paper-law").as_str())
        );
        let r = c.ise_ratio_to_paper_law.unwrap();
        let fewer = c.fewer_switches_than_paper_law.unwrap().median;
        eprintln!(
            "model {m}: ISE / paper law {:.4} (p90 {:.4}), {fewer:.0}× fewer",
            r.median, r.p90
        );
        assert!(r.median <= 1.02 && r.p90 <= 1.05, "model {m}: {r:?}");
        assert!(fewer >= 100.0, "model {m}: only {fewer}× fewer changes of U");
        assert_eq!(c.runs_with_failures, 0, "model {m}");
    }
    // The tail that the yield removes is there without it (the check can fail).
    let old = case("I-shipped-filter-eps2e-3-dwell1").ise_ratio_to_paper_law.unwrap();
    assert!(old.p90 > 1.1, "{old:?}");
}

/// Issue 36's must-hold for the shipped law and filter (shipped-law, `cstrctl sweep --seeds
/// 1..200`): under error model I the ISE over J* (the scenario's `optimal_ise`, from
/// bench/jstar.py) at most 1.02 median, 1.10 at p90 and 1.5 at worst (1.033 / 1.237 / 2.17
/// before the caution), under model II at most 1.002 median and p90; no filter failure; the
/// changes of U of the same order as before (3 / 5 / 10 median / p90 / max).
fn shipped_law_against_j_star(seeds: std::ops::RangeInclusive<u64>, worst: f64) {
    let s = Scenario::load("shipped-law").unwrap();
    let w = cstrctl::offline::sweep::run(&s, seeds, 2).unwrap();
    for c in &w.cases {
        let r = c.ise_ratio_to_optimum.expect("shipped-law carries its J*");
        eprintln!(
            "{}: ISE / J* {:.4} / {:.4} / {:.4}, changes of U {} / {} / {}",
            c.name, r.median, r.p90, r.max, c.switches.median, c.switches.p90, c.switches.max
        );
        assert_eq!(c.filter_failures, 0, "{}", c.name);
        assert!(c.switches.median <= 4.0 && c.switches.max <= 20.0, "{}: {:?}", c.name, c.switches);
        if c.noise == "II" {
            assert!(r.median <= 1.002 && r.p90 <= 1.002, "{}: {r:?}", c.name);
        } else {
            assert!(r.median <= 1.02 && r.p90 <= 1.10 && r.max <= worst, "{}: {r:?}", c.name);
        }
    }
}

/// The must-hold on seeds 1..40 (what CI's time allows in the fast tier).
#[test]
fn the_shipped_start_is_near_the_optimum() {
    shipped_law_against_j_star(1..=40, 1.5);
}

/// The must-hold on the seeds 1..200.
#[test]
#[ignore = "full tier: 400 closed-loop runs of 500 s (about 10 s of CPU)"]
fn the_shipped_start_is_near_the_optimum_over_200_seeds() {
    shipped_law_against_j_star(1..=200, 1.5);
}
