//! Writing a run's outputs: `summary.json`, one `trajectory-CASE.csv` per case, SVG figures in
//! the style of the paper's, and the terminal table.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::offline::plot::{
    Band, BandKind, Panel, Role, Series, bands, input_panels, write_svg, write_svg_with_bands,
};
use crate::offline::sim::{CaseRun, CaseSummary};

#[derive(Serialize)]
struct Summary<'a> {
    scenario: &'a str,
    description: &'a str,
    cases: Vec<&'a CaseSummary>,
}

/// Write every output of a simulated scenario into `dir` (created if needed).
pub fn write_sim_outputs(
    dir: &Path,
    scenario: &str,
    description: &str,
    runs: &[CaseRun],
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let summary =
        Summary { scenario, description, cases: runs.iter().map(|r| &r.summary).collect() };
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    for run in runs {
        write_csv(&dir.join(format!("trajectory-{}.csv", run.spec.name)), run)?;
        write_svg_with_bands(
            &dir.join(format!("{}.svg", run.spec.name)),
            "plant time (s)",
            &case_panels(run),
            &case_bands(run),
        )?;
    }
    if runs.len() > 1 {
        write_svg(&dir.join("comparison.svg"), "plant time (s)", &comparison_panels(runs))?;
    }
    Ok(())
}

/// One row of `trajectory-CASE.csv`: one per sample. The columns of the estimated parameters
/// (`NAME_hat`) and of P's diagonal (`pII`) depend on the case's filter; by name, the rest read
/// back as this type.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryRow<'a> {
    /// Plant time, s.
    pub t_s: f64,
    /// True concentration, mol/cm³.
    pub c_mol_cm3: f64,
    /// True temperature, K.
    pub temperature_k: f64,
    /// The measured temperature, K.
    pub measured_temperature_k: f64,
    /// Estimated concentration, mol/cm³.
    pub c_hat_mol_cm3: f64,
    /// Estimated temperature, K.
    pub temperature_hat_k: f64,
    /// Estimated parameters, in the filter's order.
    #[serde(skip_deserializing)]
    pub params: &'a [f64],
    /// P's diagonal.
    #[serde(skip_deserializing)]
    pub p_diag: &'a [f64],
    /// β of the law (NaN in open loop).
    pub beta: f64,
    /// U applied, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// 1: the filter refused this sample.
    pub filter_failed: u8,
}

impl TrajectoryRow<'_> {
    /// The header of a case whose filter estimates `params`.
    pub fn header(params: &[String]) -> Vec<String> {
        let fixed =
            "t_s,c_mol_cm3,temperature_k,measured_temperature_k,c_hat_mol_cm3,temperature_hat_k";
        let mut h: Vec<String> = fixed.split(',').map(String::from).collect();
        h.extend(params.iter().map(|p| format!("{p}_hat")));
        h.extend((0..2 + params.len()).map(|i| format!("p{i}{i}")));
        h.extend(["beta", "u_cal_cm2_s_k", "filter_failed"].map(String::from));
        h
    }
}

fn write_csv(path: &Path, run: &CaseRun) -> Result<()> {
    let m = &run.model;
    let file =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut w = csv::WriterBuilder::new().has_headers(false).from_writer(file);
    let estimate = &run.spec.filter.estimate;
    let n = 2 + estimate.len();
    w.write_record(TrajectoryRow::header(estimate))?;
    for r in &run.records {
        let e = &r.estimate;
        w.serialize(TrajectoryRow {
            t_s: r.t_s,
            c_mol_cm3: m.concentration(r.x[0]),
            temperature_k: m.temperature(r.x[1]),
            measured_temperature_k: r.y_k,
            c_hat_mol_cm3: m.concentration(e.x[0]),
            temperature_hat_k: m.temperature(e.x[1]),
            params: &e.params[..e.n_params],
            p_diag: &e.p_diag[..n],
            beta: r.beta,
            u_cal_cm2_s_k: r.u,
            filter_failed: u8::from(r.filter_failed),
        })?;
    }
    w.flush().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

fn series(
    name: &str,
    role: Role,
    run: &CaseRun,
    f: impl Fn(&crate::offline::sim::Record) -> f64,
) -> Series {
    Series::new(name, role, run.records.iter().map(|r| (r.t_s, f(r))).collect())
}

/// The manual and fail-safe periods of a case, shaded across its figure (who sent U).
fn case_bands(run: &CaseRun) -> Vec<Band> {
    let flag = |f: fn(&crate::offline::sim::Record) -> bool| {
        run.records.iter().map(|r| (r.t_s, f(r))).collect::<Vec<_>>()
    };
    let mut b = bands(BandKind::Manual, &flag(|r| r.manual));
    b.extend(bands(BandKind::FailSafe, &flag(|r| r.fail_safe)));
    b
}

fn case_panels(run: &CaseRun) -> Vec<Panel> {
    let m = run.model;
    let s = &m.scales;
    let true_t = series("true T", Role::True, run, |r| m.temperature(r.x[1]));
    let true_c = series("true c", Role::True, run, |r| m.concentration(r.x[0]));
    // With an operator schedule the set point in force, a step at each change (a ramp as
    // the slope it is); else the design point's level.
    let (t_d, c_d) = if run.spec.operator.is_empty() {
        (
            Series::level(format!("T^d = {} K", s.t_d), Role::SetPoint, s.t_d, &true_t.points),
            Series::level(format!("c^d = {:.3e}", s.c_d), Role::SetPoint, s.c_d, &true_c.points),
        )
    } else {
        (
            series("T^d (set point in force)", Role::SetPoint, run, |r| r.setpoint_k),
            series("c^d (its steady state)", Role::SetPoint, run, |r| {
                m.concentration(r.x_desired[0])
            }),
        )
    };
    let mut panels = crate::offline::plot::with_close_up(Panel::new(
        format!(
            "{}: temperature ({} mode, noise {})",
            run.spec.name, run.summary.mode, run.summary.noise
        ),
        "T (K)",
        vec![
            series("measured y", Role::Measured, run, |r| r.y_k),
            t_d,
            true_t,
            series("estimated T", Role::Estimate, run, |r| m.temperature(r.estimate.x[1])),
        ],
    ));
    panels.extend([Panel::new(
        "concentration",
        "c (mol/cm³)",
        vec![
            c_d,
            true_c,
            series("estimated c", Role::Estimate, run, |r| m.concentration(r.estimate.x[0])),
        ],
    )]);
    let u: Vec<(f64, f64)> = run.records.iter().map(|r| (r.t_s, r.u)).collect();
    let ctl = &run.spec.control;
    panels.extend(input_panels(
        "heat-transfer coefficient",
        &u,
        crate::offline::plot::InputRefs {
            lower: ctl.u_lower_cal_cm2_s_k,
            upper: ctl.u_upper_cal_cm2_s_k,
            design: m.u_physical(1.0),
            // The records start at t = 0 with the U then in force: `switches` in summary.json
            // counts from there too.
            initial: None,
        },
    ));
    for (j, name) in run.spec.filter.estimate.iter().enumerate() {
        let truth = run.summary.estimation.parameters.get(name).map_or(f64::NAN, |p| p.true_value);
        let est =
            series(&format!("{name} estimated"), Role::Estimate, run, |r| r.estimate.params[j]);
        let truth =
            Series::level(format!("{name} true = {truth}"), Role::TrueConstant, truth, &est.points);
        panels.push(Panel::new(format!("parameter {name}"), name.clone(), vec![truth, est]));
    }
    panels
}

fn comparison_panels(runs: &[CaseRun]) -> Vec<Panel> {
    let m = runs[0].model;
    let s = &m.scales;
    let mut t = Vec::new();
    let mut c = Vec::new();
    for (index, run) in runs.iter().enumerate() {
        let truth = Role::Case { index, estimate: false };
        let estimate = Role::Case { index, estimate: true };
        t.push(series(&format!("{} true", run.spec.name), truth, run, |r| m.temperature(r.x[1])));
        c.push(series(&format!("{} true", run.spec.name), truth, run, |r| m.concentration(r.x[0])));
        if run.spec.mode != crate::core::control::ControlMode::Deterministic {
            t.push(series(&format!("{} estimated", run.spec.name), estimate, run, |r| {
                m.temperature(r.estimate.x[1])
            }));
            c.push(series(&format!("{} estimated", run.spec.name), estimate, run, |r| {
                m.concentration(r.estimate.x[0])
            }));
        }
    }
    let span: Vec<(f64, f64)> =
        runs.iter().flat_map(|r| r.records.iter().map(|x| (x.t_s, 0.0))).collect();
    t.insert(0, Series::level(format!("T^d = {} K", s.t_d), Role::SetPoint, s.t_d, &span));
    c.insert(0, Series::level(format!("c^d = {:.3e}", s.c_d), Role::SetPoint, s.c_d, &span));
    let mut panels = vec![
        Panel::new("temperature (cf. paper Figs. 4, 7)", "T (K)", t),
        Panel::new("concentration (cf. paper Figs. 3, 6)", "c (mol/cm³)", c),
    ];
    let mut k = Vec::new();
    let mut truths = std::collections::BTreeMap::new();
    for (index, run) in runs.iter().enumerate() {
        if run.records.iter().any(|r| r.manual || r.fail_safe) {
            // Who sent U: the periods an operator held it, and the fail-safe ones.
            let mode = series("0 law, 1 manual, 2 fail-safe", Role::Input, run, |r| {
                if r.fail_safe {
                    2.0
                } else if r.manual {
                    1.0
                } else {
                    0.0
                }
            });
            let mut p = Panel::new("who sent U", "mode", vec![mode]);
            (p.y_range, p.height) = (Some((-0.2, 2.2)), 120);
            panels.push(p);
        }
        for (j, name) in run.spec.filter.estimate.iter().enumerate() {
            let role = Role::Case { index, estimate: true };
            k.push(series(&format!("{} {name}", run.spec.name), role, run, |r| {
                r.estimate.params[j]
            }));
            if let Some(p) = run.summary.estimation.parameters.get(name) {
                truths.insert(name.clone(), p.true_value);
            }
        }
    }
    if !k.is_empty() {
        for (name, v) in truths {
            k.insert(0, Series::level(format!("true {name} = {v}"), Role::SetPoint, v, &span));
        }
        panels.push(Panel::new("parameter estimates (cf. paper Fig. 5)", "estimate", k));
    }
    panels
}

/// The terminal table of a run's summaries.
pub fn table(summaries: &[&CaseSummary]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<22} {:<13} {:>5} {:>10} {:>12} {:>11} {:>8} {:>10} {:>10}",
        "case", "mode", "noise", "ISE", "final |ΔT| K", "settle s", "switches", "|T̂−T| K", "params"
    );
    for c in summaries {
        let settle = c.control.settling_time_s.map_or("never".to_string(), |t| format!("{t:.1}"));
        let params: Vec<String> = c
            .estimation
            .parameters
            .iter()
            .map(|(n, p)| format!("{n}={:.3}", p.final_estimate))
            .collect();
        let _ = writeln!(
            s,
            "{:<22} {:<13} {:>5} {:>10.6} {:>12.3} {:>11} {:>8} {:>10.3} {:>10}",
            c.name,
            c.mode,
            c.noise,
            c.control.ise,
            c.control.final_mean_abs_temperature_error_k,
            settle,
            c.control.switches,
            c.estimation.final_temperature_error_k,
            if params.is_empty() { "-".to_string() } else { params.join(" ") }
        );
    }
    s
}
