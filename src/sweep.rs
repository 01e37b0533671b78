//! A scenario over many noise seeds: the distribution of each case's figures, and of each
//! case's ISE against the deterministic (noise-free β) case of the same seed. The paper shows
//! one run per figure; a filter that fails one run in seven, or a law whose cost depends on
//! the draw, shows only here.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::config::ConfigError;
use crate::control::ControlMode;
use crate::scenario::Scenario;
use crate::sim::{self, CaseSummary};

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
    /// Mean |T − T^d| over the last 100 s, K.
    pub final_abs_temperature_error_k: Spread,
    /// Mean |T̂ − T| over the last 100 s, K.
    pub final_estimation_error_k: Spread,
    /// Changes of U.
    pub switches: Spread,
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
                final_abs_temperature_error_k: Spread::of(&col(&|r| {
                    r.control.final_mean_abs_temperature_error_k
                })),
                final_estimation_error_k: Spread::of(&col(&|r| {
                    r.estimation.final_temperature_error_k
                })),
                switches: Spread::of(&col(&|r| r.control.switches as f64)),
            }
        })
        .collect();
    Ok(Sweep { scenario: s.name.clone(), seeds: (*seeds.start(), *seeds.end()), cases })
}

/// The sweep as a table.
pub fn table(w: &Sweep) -> String {
    let mut out = format!(
        "{} over seeds {}..={} (median / p90 / max)\n{:<22} {:>5} {:>9} {:>11} {:>26} {:>22} {:>20} {:>20}\n",
        w.scenario,
        w.seeds.0,
        w.seeds.1,
        "case",
        "runs",
        "failures",
        "inflations",
        "ISE",
        "ISE / deterministic",
        "final |ΔT| K",
        "final |T̂−T| K"
    );
    let s3 = |s: &Spread, p: usize| format!("{:.p$} {:.p$} {:.p$}", s.median, s.p90, s.max);
    for c in &w.cases {
        out += &format!(
            "{:<22} {:>5} {:>9} {:>11} {:>26} {:>22} {:>20} {:>20}\n",
            c.name,
            c.runs,
            c.filter_failures,
            c.consistency_inflations,
            s3(&c.ise, 6),
            c.ise_ratio_to_deterministic.as_ref().map_or("-".into(), |s| s3(s, 3)),
            s3(&c.final_abs_temperature_error_k, 2),
            s3(&c.final_estimation_error_k, 2),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spread_is_by_nearest_rank() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(Spread::of(&v), Spread { median: 5.0, p90: 9.0, max: 10.0 });
        assert_eq!(Spread::of(&[3.0]), Spread { median: 3.0, p90: 3.0, max: 3.0 });
        assert!(Spread::of(&[]).median.is_nan());
    }
}
