//! docs/MODEL.md against the code: the tables marked `<!-- checked by tests/it/model_doc.rs: … -->`
//! (the physical parameter set, the dimensionless groups, the steady states with their
//! eigenvalues) must say what `CstrPhysical::default()`, `groups()` and `steady_states()`
//! compute, to the digits printed.

use cstrctl::core::model::Model;
use cstrctl::core::model::cstr::{Cstr, CstrPhysical};
use nalgebra::SVector;

fn model_md() -> String {
    std::fs::read_to_string(crate::support::repo_file("docs/MODEL.md")).unwrap()
}

/// The body rows of the table after the marker `name`, as cells (trimmed).
fn table(doc: &str, name: &str) -> Vec<Vec<String>> {
    let marker = format!("<!-- checked by tests/it/model_doc.rs: {name} -->");
    let start = doc.find(&marker).unwrap_or_else(|| panic!("docs/MODEL.md: no {marker}"));
    let rows: Vec<Vec<String>> = doc[start + marker.len()..]
        .lines()
        .skip_while(|l| l.trim().is_empty())
        .take_while(|l| l.trim_start().starts_with('|'))
        .skip(2) // header and separator
        .map(|l| l.trim().trim_matches('|').split('|').map(|c| c.trim().to_owned()).collect())
        .collect();
    assert!(!rows.is_empty(), "docs/MODEL.md: the {name} table is empty");
    rows
}

/// A number as printed: `−` (U+2212) and `+` allowed.
fn num(s: &str) -> f64 {
    let t = s.replace('−', "-").replace('+', "");
    t.trim().parse().unwrap_or_else(|_| panic!("not a number: {s:?}"))
}

/// Agrees to the printed digits: within half a unit of the last printed decimal place (and
/// a relative 1e-6 for numbers printed with an exponent).
fn agrees(printed: &str, value: f64) -> bool {
    let t = printed.replace('−', "-").replace('+', "");
    let tol = match t.split_once(['e', 'E']) {
        Some((mantissa, exp)) => {
            let decimals = mantissa.split_once('.').map_or(0, |(_, d)| d.len()) as i32;
            0.5 * 10f64.powi(exp.parse::<i32>().unwrap() - decimals)
        }
        None => 0.5 * 10f64.powi(-(t.split_once('.').map_or(0, |(_, d)| d.len()) as i32)),
    };
    (num(printed) - value).abs() <= tol * (1.0 + 1e-9)
}

#[test]
fn the_physical_parameter_table_is_the_default_set() {
    let p = CstrPhysical::default();
    let json = serde_json::to_value(p).unwrap();
    let rows = table(&model_md(), "physical");
    assert_eq!(rows.len(), p.positive_fields().len(), "every field once");
    for row in rows {
        let field = row[0].trim_matches('`');
        let value = json[field].as_f64().unwrap_or_else(|| panic!("no field {field}"));
        assert!(agrees(&row[2], value), "{field}: docs/MODEL.md says {}, the code {value}", row[2]);
    }
}

#[test]
fn the_groups_table_is_what_the_code_computes() {
    let m = CstrPhysical::default().groups();
    let rows = table(&model_md(), "groups");
    assert_eq!(rows.len(), 7);
    for row in rows {
        let code = row[1].trim_matches('`');
        let value = match code {
            "phi" => m.phi,
            "psi" => m.psi,
            "theta" => m.theta,
            "e0" => m.e0,
            "l" => m.l,
            "psi_c" => m.psi_c,
            "k" => m.k,
            other => panic!("unknown group {other}"),
        };
        assert!(agrees(&row[3], value), "{code}: docs/MODEL.md says {}, the code {value}", row[3]);
    }
}

fn eigenvalues(m: &Cstr, x: &SVector<f64, 2>, u: f64) -> [f64; 2] {
    let ev = m.jacobian(x, &SVector::<f64, 1>::new(u)).complex_eigenvalues();
    assert!(ev.iter().all(|e| e.im.abs() < 1e-9), "complex eigenvalues {ev}");
    let mut re = [ev[0].re, ev[1].re];
    re.sort_by(f64::total_cmp);
    re
}

#[test]
fn the_steady_state_table_is_what_the_code_computes() {
    let m = CstrPhysical::default().groups();
    let rows = table(&model_md(), "steady-states");
    let mut us: Vec<f64> = rows.iter().map(|r| num(&r[0])).collect();
    us.dedup();
    for u in us {
        let doc: Vec<&Vec<String>> = rows.iter().filter(|r| num(&r[0]) == u).collect();
        let code = m.steady_states(u);
        assert_eq!(
            doc.len(),
            code.len(),
            "u = {u}: docs/MODEL.md lists {} steady states",
            doc.len()
        );
        for (row, x) in doc.iter().zip(&code) {
            let (t, c) = (m.temperature(x[1]), m.concentration(x[0]));
            assert!(agrees(&row[1], t), "u = {u}: T {} vs {t}", row[1]);
            assert!(agrees(&row[2], c), "u = {u}: c {} vs {c}", row[2]);
            assert!(m.f(x, &SVector::<f64, 1>::new(u)).norm() < 1e-9, "not a steady state");
            let ev = eigenvalues(&m, x, u);
            let mut printed: Vec<&str> = row[3].split(',').map(str::trim).collect();
            printed.sort_by(|a, b| num(a).total_cmp(&num(b)));
            for (p, e) in printed.iter().zip(ev) {
                assert!(agrees(p, e), "u = {u}, T = {t}: eigenvalue {p} vs {e}");
            }
            let kind = if ev.iter().all(|&e| e < 0.0) { "stable" } else { "saddle" };
            assert_eq!(row[4], kind, "u = {u}, T = {t}: eigenvalues {ev:?}");
        }
    }
}

#[test]
fn the_check_itself_sees_a_wrong_digit() {
    assert!(agrees("460.910", 460.9104));
    assert!(!agrees("460.910", 460.9106));
    assert!(agrees("6.50415e-6", 6.504154e-6));
    assert!(!agrees("6.50415e-6", 6.50416e-6));
    assert!(agrees("−0.486756", -0.4867556));
    assert!(!agrees("0.5", 0.56));
}
