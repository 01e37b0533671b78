//! A scenario over many noise seeds: the distribution of each case's figures, and of each
//! case's ISE against the deterministic (noise-free β) case of the same seed. The paper shows
//! one run per figure; a filter that fails one run in seven, or a law whose cost depends on
//! the draw, shows only here.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;

use serde::Serialize;

use crate::core::config::ConfigError;
use crate::core::control::ControlMode;
use crate::offline::scenario::Scenario;
use crate::offline::sim::{self, CaseSummary};

/// Median, 90th percentile and largest of a sample (nearest rank).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    /// Median.
    pub median: f64,
    /// 90th percentile.
    pub p90: f64,
    /// Largest.
    pub max: f64,
}

impl Spread {
    /// The spread of `v` (NaN for an empty one; NaNs sort last).
    pub fn of(v: &[f64]) -> Spread {
        if v.is_empty() {
            return Spread { median: f64::NAN, p90: f64::NAN, max: f64::NAN };
        }
        let mut v = v.to_vec();
        v.sort_by(|a, b| a.total_cmp(b));
        let rank = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Spread { median: rank(0.5), p90: rank(0.9), max: v[v.len() - 1] }
    }
}

/// One case over all seeds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CaseSweep {
    /// Case name.
    pub name: String,
    /// Its mode.
    pub mode: &'static str,
    /// Its noise model.
    pub noise: &'static str,
    /// Seeds run.
    pub runs: usize,
    /// Refused filter steps, summed over the seeds.
    pub filter_failures: u64,
    /// Seeds with at least one refused step.
    pub runs_with_failures: usize,
    /// Covariance inflations by the consistency monitor, summed over the seeds.
    pub consistency_inflations: u64,
    /// Seeds with at least one inflation.
    pub runs_with_inflations: usize,
    /// ISE.
    pub ise: Spread,
    /// ISE over the deterministic case's ISE of the same seed (None: no deterministic case).
    pub ise_ratio_to_deterministic: Option<Spread>,
    /// ISE over the case's J* (`optimal_ise`; None: the case carries none).
    pub ise_ratio_to_optimum: Option<Spread>,
    /// Mean |T − T^d| over the last 100 s, K.
    pub final_abs_temperature_error_k: Spread,
    /// Mean |T̂ − T| over the last 100 s, K.
    pub final_estimation_error_k: Spread,
    /// RMS of T̂ − T from 50 s of plant time to the end, K.
    pub rms_estimation_error_k: Spread,
    /// Changes of U.
    pub switches: Spread,
    /// Moves of U started (without a rate limit, the same as `switches` less fail-safe ones;
    /// with one, a ramp is one move of several changes).
    pub moves: Spread,
    /// Changes of U per minute of plant time.
    pub switches_per_minute: Spread,
    /// Plant time after which |T − T^d| stays below 1 K, s (∞, written null: never).
    pub settling_time_s: Spread,
    /// Time-averaged U, cal/(cm² s K).
    pub mean_u_cal_cm2_s_k: Spread,
    /// Fraction of plant time in the singular interval.
    pub singular_time_fraction: Spread,
    /// The case's settings of the law: ε, the minimum dwell (s), the rate limit.
    pub law: LawSettings,
    /// The case that runs the paper's law (ε = 0, no actuator limit) with otherwise the same
    /// mode, noise, plant and filter (None: the scenario has none).
    pub paper_law_case: Option<String>,
    /// ISE over that case's ISE of the same seed.
    pub ise_ratio_to_paper_law: Option<Spread>,
    /// That case's changes of U over this case's, per seed (∞: this case made none).
    pub fewer_switches_than_paper_law: Option<Spread>,
}

/// The settings of a case's law that trade ISE for switching.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LawSettings {
    /// `control.singular_epsilon`.
    pub singular_epsilon: f64,
    /// `control.min_dwell_s`.
    pub min_dwell_s: f64,
    /// `control.dwell_yield_beta`.
    pub dwell_yield_beta: Option<f64>,
    /// `control.rate_limit_cal_cm2_s_k_per_s`.
    pub rate_limit_cal_cm2_s_k_per_s: Option<f64>,
}

/// The case of `cases` that runs the paper's law with the same everything else as `c`.
fn paper_law_case(
    cases: &[crate::offline::scenario::CaseSpec],
    c: &crate::offline::scenario::CaseSpec,
) -> Option<usize> {
    let paper = crate::core::config::ControlSpec {
        singular_epsilon: 0.0,
        min_dwell_s: 0.0,
        dwell_yield_beta: None,
        rate_limit_cal_cm2_s_k_per_s: None,
        caution: None,
        ..c.control.clone()
    };
    cases.iter().position(|b| {
        b.mode == c.mode
            && b.noise == c.noise
            && b.plant == c.plant
            && b.filter == c.filter
            && b.duration_s == c.duration_s
            && b.sample_period_s == c.sample_period_s
            && b.actuation_delay_s == c.actuation_delay_s
            && b.control == paper
    })
}

/// The sweep of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sweep {
    /// Scenario name.
    pub scenario: String,
    /// First and last seed.
    pub seeds: (u64, u64),
    /// Per case.
    pub cases: Vec<CaseSweep>,
}

/// Run every case of `s` for each seed in `seeds`, on `threads` threads.
pub fn run(
    s: &Scenario,
    seeds: std::ops::RangeInclusive<u64>,
    threads: usize,
) -> Result<Sweep, ConfigError> {
    let list: Vec<u64> = seeds.clone().collect();
    let per_seed = |seed: u64| -> Result<Vec<CaseSummary>, ConfigError> {
        s.cases
            .iter()
            .map(|c| {
                let mut c = c.clone();
                c.seed = seed;
                sim::run_case(&c).map(|r| r.summary)
            })
            .collect()
    };
    let threads = threads.clamp(1, list.len().max(1));
    let chunk = list.len().div_ceil(threads).max(1);
    let mut results: BTreeMap<u64, Vec<CaseSummary>> = BTreeMap::new();
    std::thread::scope(|scope| {
        let handles: Vec<_> = list
            .chunks(chunk)
            .map(|part| {
                scope.spawn(move || {
                    part.iter().map(|&seed| per_seed(seed).map(|v| (seed, v))).collect::<Vec<_>>()
                })
            })
            .collect();
        for h in handles {
            for r in h.join().expect("a sweep thread panicked") {
                let (seed, v) = r?;
                results.insert(seed, v);
            }
        }
        Ok::<(), ConfigError>(())
    })?;
    let det = s.cases.iter().position(|c| c.mode == ControlMode::Deterministic);
    let cases = s
        .cases
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let runs: Vec<&CaseSummary> = results.values().map(|v| &v[i]).collect();
            let col =
                |f: &dyn Fn(&CaseSummary) -> f64| runs.iter().map(|r| f(r)).collect::<Vec<_>>();
            CaseSweep {
                name: c.name.clone(),
                mode: c.mode.as_str(),
                noise: c.noise.label(),
                runs: runs.len(),
                filter_failures: runs.iter().map(|r| r.filter_failures).sum(),
                runs_with_failures: runs.iter().filter(|r| r.filter_failures > 0).count(),
                consistency_inflations: runs.iter().map(|r| r.consistency_inflations).sum(),
                runs_with_inflations: runs.iter().filter(|r| r.consistency_inflations > 0).count(),
                ise: Spread::of(&col(&|r| r.control.ise)),
                ise_ratio_to_deterministic: det.map(|d| {
                    Spread::of(
                        &results
                            .values()
                            .map(|v| v[i].control.ise / v[d].control.ise)
                            .collect::<Vec<_>>(),
                    )
                }),
                ise_ratio_to_optimum: c
                    .optimal_ise
                    .as_ref()
                    .map(|o| Spread::of(&col(&|r| r.control.ise / o.value))),
                final_abs_temperature_error_k: Spread::of(&col(&|r| {
                    r.control.final_mean_abs_temperature_error_k
                })),
                final_estimation_error_k: Spread::of(&col(&|r| {
                    r.estimation.final_temperature_error_k
                })),
                rms_estimation_error_k: Spread::of(&col(&|r| r.estimation.rms_temperature_error_k)),
                switches: Spread::of(&col(&|r| r.control.switches as f64)),
                moves: Spread::of(&col(&|r| r.actuator.moves as f64)),
                switches_per_minute: Spread::of(&col(&|r| r.control.switches_per_minute)),
                settling_time_s: Spread::of(&col(&|r| {
                    r.control.settling_time_s.unwrap_or(f64::INFINITY)
                })),
                mean_u_cal_cm2_s_k: Spread::of(&col(&|r| r.control.mean_u_cal_cm2_s_k)),
                singular_time_fraction: Spread::of(&col(&|r| r.singular_time_fraction)),
                law: LawSettings {
                    singular_epsilon: c.control.singular_epsilon,
                    min_dwell_s: c.control.min_dwell_s,
                    dwell_yield_beta: c.control.dwell_yield_beta,
                    rate_limit_cal_cm2_s_k_per_s: c.control.rate_limit_cal_cm2_s_k_per_s,
                },
                paper_law_case: paper_law_case(&s.cases, c).map(|b| s.cases[b].name.clone()),
                ise_ratio_to_paper_law: paper_law_case(&s.cases, c).map(|b| {
                    Spread::of(
                        &results
                            .values()
                            .map(|v| v[i].control.ise / v[b].control.ise)
                            .collect::<Vec<_>>(),
                    )
                }),
                fewer_switches_than_paper_law: paper_law_case(&s.cases, c).map(|b| {
                    Spread::of(
                        &results
                            .values()
                            .map(|v| v[b].control.switches as f64 / v[i].control.switches as f64)
                            .collect::<Vec<_>>(),
                    )
                }),
            }
        })
        .collect();
    Ok(Sweep { scenario: s.name.clone(), seeds: (*seeds.start(), *seeds.end()), cases })
}

/// Write `dir/sweep.json`; returns its path.
pub fn write(dir: &Path, w: &Sweep) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("sweep.json");
    std::fs::write(&path, serde_json::to_string_pretty(w)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// The sweep as a table.
pub fn table(w: &Sweep) -> String {
    let mut out = format!(
        "{} over seeds {}..={} (median / p90 / max)\n{:<22} {:>5} {:>9} {:>11} {:>26} {:>22} {:>20} {:>20} {:>20} {:>23} {:>17}\n",
        w.scenario,
        w.seeds.0,
        w.seeds.1,
        "case",
        "runs",
        "failures",
        "inflations",
        "ISE",
        "ISE / deterministic",
        "ISE / J*",
        "final |ΔT| K",
        "final |T̂−T| K",
        "RMS T̂−T 50 s– K",
        "switches"
    );
    let s3 = |s: &Spread, p: usize| format!("{:.p$} {:.p$} {:.p$}", s.median, s.p90, s.max);
    for c in &w.cases {
        out += &format!(
            "{:<22} {:>5} {:>9} {:>11} {:>26} {:>22} {:>20} {:>20} {:>20} {:>23} {:>17}\n",
            c.name,
            c.runs,
            c.filter_failures,
            c.consistency_inflations,
            s3(&c.ise, 6),
            c.ise_ratio_to_deterministic.as_ref().map_or("-".into(), |s| s3(s, 3)),
            c.ise_ratio_to_optimum.as_ref().map_or("-".into(), |s| s3(s, 3)),
            s3(&c.final_abs_temperature_error_k, 2),
            s3(&c.final_estimation_error_k, 2),
            s3(&c.rms_estimation_error_k, 4),
            s3(&c.switches, 0),
        );
    }
    out
}

/// The sweep as the law's trade-off table (medians over the seeds; p90 of the ISE ratios):
/// one row per case, Markdown.
pub fn law_table(w: &Sweep) -> String {
    let mut out = format!(
        "{} over seeds {}..={}: medians (p90 of the ISE ratios in brackets)\n\n\
         | case | mode | noise | ε | dwell s | rate limit | ISE | ISE / deterministic | ISE / J* | ISE / paper law | switches | moves | switches/min | fewer switches × | settle s | singular % | mean U |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        w.scenario, w.seeds.0, w.seeds.1
    );
    let ratio = |s: &Option<Spread>| {
        s.as_ref().map_or("-".into(), |s| format!("{:.3} ({:.3})", s.median, s.p90))
    };
    for c in &w.cases {
        out += &format!(
            "| {} | {} | {} | {:e} | {} | {} | {:.6} | {} | {} | {} | {} | {} | {:.1} | {} | {} | {:.0} | {:.3e} |\n",
            c.name,
            c.mode,
            c.noise,
            c.law.singular_epsilon,
            match c.law.dwell_yield_beta {
                Some(b) => format!("{} (yields at \\|β\\| ≥ {b:e})", c.law.min_dwell_s),
                None => format!("{}", c.law.min_dwell_s),
            },
            c.law.rate_limit_cal_cm2_s_k_per_s.map_or("-".into(), |r| format!("{r:e}")),
            c.ise.median,
            ratio(&c.ise_ratio_to_deterministic),
            ratio(&c.ise_ratio_to_optimum),
            ratio(&c.ise_ratio_to_paper_law),
            c.switches.median,
            c.moves.median,
            c.switches_per_minute.median,
            c.fewer_switches_than_paper_law
                .as_ref()
                .map_or("-".into(), |s| format!("{:.0}", s.median)),
            if c.settling_time_s.median.is_finite() {
                format!("{:.1}", c.settling_time_s.median)
            } else {
                "never".into()
            },
            100.0 * c.singular_time_fraction.median,
            c.mean_u_cal_cm2_s_k.median,
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_case_is_compared_with_the_paper_law_on_the_same_noise() {
        let s = Scenario::parse(
            "t.json",
            r#"{"name": "t", "defaults": {"duration_s": 60, "mode": "filtered"},
                "cases": [
                  {"name": "I-paper", "noise": {"model": "I"}},
                  {"name": "II-paper", "noise": {"model": "II", "sigma": 0.5}},
                  {"name": "II-eps", "noise": {"model": "II", "sigma": 0.5},
                   "control": {"singular_epsilon": 1e-3, "min_dwell_s": 1}},
                  {"name": "I-unfiltered", "mode": "unfiltered", "noise": {"model": "I"}}]}"#,
        )
        .unwrap();
        let w = run(&s, 1..=2, 1).unwrap();
        let base: Vec<_> = w.cases.iter().map(|c| c.paper_law_case.as_deref()).collect();
        assert_eq!(
            base,
            [Some("I-paper"), Some("II-paper"), Some("II-paper"), Some("I-unfiltered")]
        );
        let paper = &w.cases[1];
        assert_eq!(paper.ise_ratio_to_paper_law.unwrap().max, 1.0);
        assert_eq!(paper.fewer_switches_than_paper_law.unwrap().median, 1.0);
        let eps = &w.cases[2];
        assert!(eps.fewer_switches_than_paper_law.unwrap().median > 10.0, "{eps:?}");
        assert_eq!(eps.law.min_dwell_s, 1.0);
        let t = law_table(&w);
        assert!(
            t.lines().any(|l| l.starts_with("| II-eps | filtered | II | 1e-3 | 1 | - |")),
            "{t}"
        );
    }

    #[test]
    fn the_spread_is_by_nearest_rank() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(Spread::of(&v), Spread { median: 5.0, p90: 9.0, max: 10.0 });
        assert_eq!(Spread::of(&[3.0]), Spread { median: 3.0, p90: 3.0, max: 3.0 });
        assert!(Spread::of(&[]).median.is_nan());
    }
}
