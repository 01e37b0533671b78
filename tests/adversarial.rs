//! Adversarial inputs, in process and fast (issue #5, "Bad input" and "Faults"): the config
//! parsers, the controller core's rejection accounting, and the filter and the control law
//! under inputs no plant would send. Nothing here opens a socket or reads a clock.

use std::net::SocketAddr;

use cstrctl::config::{ConfigError, ControlSpec, FilterSpec, P0Spec, parse_json};
use cstrctl::control::ControlMode;
use cstrctl::controller::ControllerConfig;
use cstrctl::controller::core::ControllerCore;
use cstrctl::estimator::Estimator;
use cstrctl::filter::FilterForm;
use cstrctl::model::cstr::{Cstr, CstrPhysical};
use cstrctl::plant::PlantConfig;
use cstrctl::plant::core::{PlantCore, PlantSettings};
use cstrctl::protocol::{self, Command, CommandLimits, Key, MAX_DATAGRAM, Mode, Reject, Sample};
use cstrctl::scenario::{CaseSpec, Scenario};
use nalgebra::Vector2;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use serde_json::{Map, Value};

// ---------------------------------------------------------------------------------------------
// Config parsers
// ---------------------------------------------------------------------------------------------

const CTRL_FILE: &str = "/etc/cstrctl/fuzz-controller.json";
const PLANT_FILE: &str = "/etc/cstrctl/fuzz-plant.json";
const SCEN_FILE: &str = "/etc/cstrctl/fuzz-scenario.json";

/// Every error names its file first; a parse error names the path where it stopped, and a
/// validation error names each invalid field (`field `x.y` = value: allowed: …`).
fn check_error(file: &str, e: &ConfigError) -> Result<(), TestCaseError> {
    let s = e.to_string();
    prop_assert!(s.starts_with(&format!("{file}: ")), "error does not start with the file: {s}");
    if let ConfigError::Parse { file: f, path, message } = e {
        prop_assert_eq!(f, file);
        match path {
            // (The path is empty only for a key that is itself empty: `{"": 0}`.)
            Some(path) => {
                prop_assert!(s.starts_with(&format!("{file}: {path}: ")), "path missing: {}", s)
            }
            // Not JSON: where, by line and column, and no field path.
            None => prop_assert!(
                s == format!("{file}: {message}") && message.contains(" line "),
                "a syntax error without its line: {}",
                s
            ),
        }
        prop_assert!(!message.is_empty(), "{}", s);
    } else if let ConfigError::Invalid { file: f, errors } = e {
        prop_assert_eq!(f, file);
        prop_assert!(!errors.is_empty(), "{}", s);
        for fe in errors {
            prop_assert!(
                !fe.field.is_empty()
                    && fe.field.bytes().all(|b| b.is_ascii_alphanumeric() || b"._[]".contains(&b)),
                "not a field path: {:?} in {}",
                fe.field,
                s
            );
            prop_assert!(s.contains(&format!("field `{}`", fe.field)), "{}", s);
            prop_assert!(!fe.value.is_empty() && !fe.allowed.is_empty(), "{}", s);
        }
    } else {
        prop_assert!(false, "parsing text cannot be an I/O error: {}", s);
    }
    Ok(())
}

/// Feeds `text` to all three parsers (and validates what parses); never panics, and every
/// error is well-formed.
fn parse_everything(text: &str) -> Result<(), TestCaseError> {
    match parse_json::<ControllerConfig>(CTRL_FILE, text) {
        Ok(c) => {
            if let Err(e) = c.validate(CTRL_FILE) {
                check_error(CTRL_FILE, &e)?;
            }
        }
        Err(e) => check_error(CTRL_FILE, &e)?,
    }
    match parse_json::<PlantConfig>(PLANT_FILE, text) {
        Ok(c) => {
            if let Err(e) = c.validate(PLANT_FILE) {
                check_error(PLANT_FILE, &e)?;
            }
        }
        Err(e) => check_error(PLANT_FILE, &e)?,
    }
    match Scenario::parse(SCEN_FILE, text) {
        Ok(s) => prop_assert!(!s.cases.is_empty()),
        Err(e) => check_error(SCEN_FILE, &e)?,
    }
    Ok(())
}

fn collect_keys(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                out.push(k.clone());
                collect_keys(x, out);
            }
        }
        Value::Array(a) => a.iter().for_each(|x| collect_keys(x, out)),
        _ => {}
    }
}

/// Every key the three file formats know (from their defaults), plus the names of variants, so
/// that random documents get past the top level.
fn known_names() -> Vec<String> {
    let mut v = Vec::new();
    collect_keys(&serde_json::to_value(ControllerConfig::default()).unwrap(), &mut v);
    collect_keys(&serde_json::to_value(PlantConfig::default()).unwrap(), &mut v);
    collect_keys(&serde_json::to_value(CaseSpec::default()).unwrap(), &mut v);
    for s in [
        "name",
        "description",
        "defaults",
        "cases",
        "model",
        "method",
        "sigma",
        "sigma_k",
        "concentration_mol_cm3",
        "temperature_k",
        "I",
        "II",
        "none",
        "gaussian",
        "rk4",
        "merson",
        "atol",
        "rtol",
        "max_steps",
        "filtered",
        "unfiltered",
        "open-loop",
        "deterministic",
        "desired",
        "true",
        "continuous",
        "continuous-discrete",
        "k",
        "theta",
        "e0",
        "l",
        "fd:3",
        "127.0.0.1:9100",
    ] {
        v.push(s.to_string());
    }
    v.sort();
    v.dedup();
    v
}

fn name() -> impl Strategy<Value = String> {
    let names = known_names();
    prop_oneof![4 => proptest::sample::select(names), 1 => "[a-z_]{0,12}", 1 => any::<String>()]
}

/// Numbers as JSON text: ordinary, huge, tiny, beyond f64 and u64, and the NaN-ish tokens JSON
/// does not have.
fn number_text() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|n| n.to_string()),
        any::<u64>().prop_map(|n| n.to_string()),
        any::<i128>().prop_map(|n| n.to_string()),
        any::<f64>().prop_map(|x| format!("{x:e}")),
        (-999i32..999, -400i32..400).prop_map(|(m, e)| format!("{m}e{e}")),
        proptest::sample::select(vec![
            "0",
            "-0",
            "1",
            "-1",
            "0.1",
            "1e308",
            "-1e308",
            "1e999",
            "-1e999",
            "5e-324",
            "18446744073709551615",
            "18446744073709551616",
            "-9223372036854775809",
            "NaN",
            "Infinity",
            "-Infinity",
            "inf",
            "1.",
            ".5",
            "01",
            "1e",
            "0x10",
            "+1",
        ])
        .prop_map(str::to_string),
    ]
}

/// JSON-ish text built from the grammar (objects of mostly known keys, arrays, scalars), with
/// the occasional token JSON does not allow.
fn json_text() -> impl Strategy<Value = String> {
    let leaf = prop_oneof![
        number_text(),
        name().prop_map(|s| serde_json::to_string(&s).unwrap()),
        proptest::sample::select(vec!["null", "true", "false", "\"\"", "{}", "[]", "\"\\u0000\""])
            .prop_map(str::to_string),
    ];
    leaf.prop_recursive(8, 256, 8, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..6)
                .prop_map(|v| format!("[{}]", v.join(","))),
            proptest::collection::vec((name(), inner), 0..8).prop_map(|v| {
                let pairs: Vec<String> = v
                    .into_iter()
                    .map(|(k, x)| format!("{}:{x}", serde_json::to_string(&k).unwrap()))
                    .collect();
                format!("{{{}}}", pairs.join(","))
            }),
        ]
    })
}

/// Well-formed JSON documents (serde_json values) with random types at known keys.
fn json_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        any::<f64>()
            .prop_map(|x| serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number)),
        proptest::sample::select(vec![0.0, -1.0, 0.1, 1e-300, 1e300, -1e300, 5e-324, f64::MAX])
            .prop_map(Value::from),
        name().prop_map(Value::String),
    ];
    leaf.prop_recursive(8, 256, 8, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            proptest::collection::vec((name(), inner), 0..8)
                .prop_map(|v| Value::Object(v.into_iter().collect::<Map<_, _>>())),
        ]
    })
}

/// Nesting far beyond serde_json's recursion limit, in the places the parsers look.
fn deep_text() -> impl Strategy<Value = String> {
    let shapes = vec![
        ("[", "]"),
        ("{\"filter\":", "}"),
        ("{\"defaults\":{\"filter\":", "}}"),
        ("{\"name\":\"x\",\"cases\":[", "]}"),
        ("{\"noise\":{\"model\":\"II\",\"sigma\":", "}}"),
        ("[{\"a\":", "}]"),
    ];
    (proptest::sample::select(shapes), 1usize..4000, number_text()).prop_map(|((o, c), n, leaf)| {
        let mut s = o.repeat(n);
        s.push_str(&leaf);
        s.push_str(&c.repeat(n));
        s
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn prop_config_parsers_never_panic_on_arbitrary_strings(s in any::<String>()) {
        parse_everything(&s)?;
    }

    #[test]
    fn prop_config_parsers_never_panic_on_arbitrary_bytes(
        b in proptest::collection::vec(any::<u8>(), 0..512),
    ) {
        parse_everything(&String::from_utf8_lossy(&b))?;
    }

    #[test]
    fn prop_config_parsers_on_json_ish_text(s in json_text()) {
        parse_everything(&s)?;
    }

    #[test]
    fn prop_config_parsers_on_well_formed_json_of_random_shape(v in json_value()) {
        parse_everything(&serde_json::to_string(&v).unwrap())?;
        parse_everything(&serde_json::to_string_pretty(&v).unwrap())?;
    }

    #[test]
    fn prop_config_parsers_on_deep_nesting(s in deep_text()) {
        parse_everything(&s)?;
    }
}

/// One step of a path into a JSON document.
#[derive(Debug, Clone, PartialEq)]
enum Seg {
    Key(String),
    Idx(usize),
}

/// The path as serde_path_to_error and the validator print it: `filter.m`, `control.q[1]`.
fn path_str(p: &[Seg]) -> String {
    let mut s = String::new();
    for seg in p {
        match seg {
            Seg::Key(k) => {
                if !s.is_empty() {
                    s.push('.');
                }
                s.push_str(k);
            }
            Seg::Idx(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

fn nodes(v: &Value, at: &mut Vec<Seg>, out: &mut Vec<(Vec<Seg>, Value)>) {
    out.push((at.clone(), v.clone()));
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                at.push(Seg::Key(k.clone()));
                nodes(x, at, out);
                at.pop();
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                at.push(Seg::Idx(i));
                nodes(x, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

fn get<'a>(v: &'a Value, p: &[Seg]) -> Option<&'a Value> {
    p.iter().try_fold(v, |v, seg| match seg {
        Seg::Key(k) => v.get(k),
        Seg::Idx(i) => v.get(i),
    })
}

fn get_mut<'a>(v: &'a mut Value, p: &[Seg]) -> &'a mut Value {
    p.iter().fold(v, |v, seg| match seg {
        Seg::Key(k) => &mut v[k.as_str()],
        Seg::Idx(i) => &mut v[*i],
    })
}

fn remove(v: &mut Value, p: &[Seg]) {
    let (last, parent) = p.split_last().expect("not the root");
    match (get_mut(v, parent), last) {
        (Value::Object(m), Seg::Key(k)) => {
            m.remove(k);
        }
        (Value::Array(a), Seg::Idx(i)) => {
            a.remove(*i);
        }
        _ => unreachable!(),
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Controller,
    Plant,
    Scenario,
}

/// Parse and validate as the daemon or `cstrctl sim` would.
fn load(kind: Kind, file: &str, text: &str) -> Result<Value, ConfigError> {
    match kind {
        Kind::Controller => {
            let c: ControllerConfig = parse_json(file, text)?;
            c.validate(file)?;
            Ok(serde_json::to_value(c).unwrap())
        }
        Kind::Plant => {
            let c: PlantConfig = parse_json(file, text)?;
            c.validate(file)?;
            Ok(serde_json::to_value(c).unwrap())
        }
        Kind::Scenario => Scenario::parse(file, text).map(|_| Value::Null),
    }
}

/// The shipped files, each with its parser.
fn shipped() -> Vec<(String, Kind, Value)> {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config");
    let mut files = vec![
        (format!("{dir}/controller.json"), Kind::Controller),
        (format!("{dir}/plant.json"), Kind::Plant),
    ];
    let mut scen: Vec<_> = std::fs::read_dir(format!("{dir}/scenarios"))
        .unwrap()
        .map(|e| e.unwrap().path().display().to_string())
        .filter(|p| p.ends_with(".json"))
        .collect();
    scen.sort();
    assert!(scen.len() >= 3, "{scen:?}");
    files.extend(scen.into_iter().map(|p| (p, Kind::Scenario)));
    files
        .into_iter()
        .map(|(p, k)| {
            let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            (p, k, v)
        })
        .collect()
}

/// Keys whose values are enums (internally tagged: `noise`, `integrator`; untagged: `p0`,
/// `inflate_p`, `initial_state`): serde reports a bad value inside one at the enum, not deeper.
const ENUM_KEYS: [&str; 5] = ["noise", "integrator", "p0", "inflate_p", "initial_state"];

fn truncate_at_enum(p: &[Seg]) -> Vec<Seg> {
    match p.iter().position(|s| matches!(s, Seg::Key(k) if ENUM_KEYS.contains(&k.as_str()))) {
        Some(i) => p[..=i].to_vec(),
        None => p.to_vec(),
    }
}

/// The path itself, and the path cut at an enclosing enum.
fn variants(p: &[Seg]) -> Vec<String> {
    let mut v = vec![path_str(p), path_str(&truncate_at_enum(p))];
    v.dedup();
    v
}

/// Where an error about the value at `p` (of the document `doc`) must point. In a scenario,
/// `defaults` are merged into each case before the case is read, so a bad default is reported
/// in the first case that does not override it; `None` when every case does (a dead default).
fn reported_paths(kind: Kind, doc: &Value, p: &[Seg]) -> Option<Vec<String>> {
    match (kind, p.first()) {
        (Kind::Scenario, Some(Seg::Key(k))) if k == "defaults" => {
            let rest = &p[1..];
            let cases = doc["cases"].as_array().unwrap();
            let i = cases.iter().position(|c| get(c, rest).is_none())?;
            let mut full = vec![Seg::Key("cases".into()), Seg::Idx(i)];
            full.extend_from_slice(rest);
            Some(variants(&full))
        }
        _ => Some(variants(p)),
    }
}

fn mentions_any(e: &str, paths: &[String]) -> bool {
    paths.iter().any(|p| e.contains(&format!("{p}:")) || e.contains(&format!("field `{p}`")))
}

/// Values the validation accepts although they are odd: initial parameter guesses are only
/// required to be finite (a negative or 1e300 rate constant passes), and the elements of an
/// explicit P(0) matrix have no upper bound (`p0: 1e300` is refused, `p0: [[1e300, …]]` is
/// not). Both are listed in the report; everything else must refuse negative and huge values.
fn accepted_although_odd(p: &[Seg], label: &str) -> bool {
    let s = path_str(p);
    let idx: Vec<usize> =
        p.iter().filter_map(|s| if let Seg::Idx(i) = s { Some(*i) } else { None }).collect();
    let diagonal_of_p0 =
        s.contains("filter.p0[") && idx.len() >= 2 && idx[idx.len() - 1] == idx[idx.len() - 2];
    s.contains("filter.initial_parameters.") || (diagonal_of_p0 && label == "huge")
}

#[test]
fn the_shipped_files_load() {
    for (file, kind, doc) in shipped() {
        load(kind, &file, &doc.to_string()).unwrap_or_else(|e| panic!("{e}"));
    }
}

/// Each number of each shipped file replaced by a string, a NaN-ish token, a negative and a
/// huge value: rejected, with an error that names the file and the field.
#[test]
fn a_mutated_number_in_a_shipped_file_is_rejected_naming_the_field() {
    let (mut checked, mut odd) = (0, 0);
    for (file, kind, doc) in shipped() {
        let mut all = Vec::new();
        nodes(&doc, &mut Vec::new(), &mut all);
        for (p, v) in all.iter().filter(|(_, v)| v.is_number()) {
            let x = v.as_f64().unwrap();
            let is_int = v.is_u64() || v.is_i64();
            // Where a value error must be reported; None for a default no case uses.
            let paths = reported_paths(kind, &doc, p);
            let with = |val: &str| {
                let mut d = doc.clone();
                *get_mut(&mut d, p) = Value::String("@@MUTATION@@".into());
                d.to_string().replace("\"@@MUTATION@@\"", val)
            };
            // (label, text of the mutated file, where the error must point)
            let mut cases: Vec<(&str, String, Option<Vec<String>>)> = Vec::new();
            cases.push(("string", with(&format!("\"{v}\"")), paths.clone()));
            // Not JSON: a syntax error stops the parser at the token, at the raw path.
            for tok in ["NaN", "Infinity", "-Infinity", "1e999", "-1e999"] {
                cases.push((tok, with(tok), Some(variants(p))));
            }
            let negative = match (is_int, x == 0.0) {
                (_, true) => "-1".to_string(),
                (true, false) => (-(v.as_i64().unwrap() as i128)).to_string(),
                (false, false) => format!("{:e}", -x),
            };
            cases.push(("negative", with(&negative), paths.clone()));
            let huge = if is_int { "18446744073709551616" } else { "1e300" };
            cases.push(("huge", with(huge), paths.clone()));
            for (label, text, expect) in cases {
                let Some(expect) = expect else { continue };
                let at = path_str(p);
                match load(kind, &file, &text) {
                    Ok(_) if accepted_although_odd(p, label) => {
                        odd += 1;
                        continue;
                    }
                    Ok(_) => panic!("{file}: {at} = {label} was accepted"),
                    Err(e) => {
                        let s = e.to_string();
                        assert!(s.starts_with(&format!("{file}: ")), "{s}");
                        assert!(
                            mentions_any(&s, &expect),
                            "{file}: {at} = {label}: error does not name {expect:?}: {s}"
                        );
                    }
                }
                checked += 1;
            }
        }
    }
    eprintln!("{checked} mutations refused, {odd} accepted as listed");
    assert!(checked > 150, "only {checked} mutations");
}

/// Each key of each shipped file deleted: either its documented default takes over (every
/// field of the controller's and the plant's configs has one, checked against `Default`), or
/// the error names the file, the object and the missing key.
#[test]
fn a_deleted_key_in_a_shipped_file_takes_its_default_or_is_named() {
    // `filter.consistency` is off (null) by default; a key deleted inside a given one takes
    // the default of its own field.
    let with_consistency = serde_json::to_value(ControllerConfig {
        filter: cstrctl::config::FilterSpec {
            consistency: Some(Default::default()),
            ..Default::default()
        },
        ..ControllerConfig::default()
    })
    .unwrap();
    let defaults = |kind, p: &[Seg]| match kind {
        Kind::Controller if path_str(p).starts_with("filter.consistency.") => {
            with_consistency.clone()
        }
        Kind::Controller => serde_json::to_value(ControllerConfig::default()).unwrap(),
        Kind::Plant => serde_json::to_value(PlantConfig::default()).unwrap(),
        Kind::Scenario => Value::Null,
    };
    let (mut defaulted, mut named, mut invalid) = (0, 0, 0);
    for (file, kind, doc) in shipped() {
        let mut all = Vec::new();
        nodes(&doc, &mut Vec::new(), &mut all);
        for (p, _) in all.iter().filter(|(p, _)| matches!(p.last(), Some(Seg::Key(_)))) {
            let mut d = doc.clone();
            remove(&mut d, p);
            let at = path_str(p);
            let Some(Seg::Key(key)) = p.last() else { unreachable!() };
            match load(kind, &file, &d.to_string()) {
                Ok(parsed) => {
                    if kind != Kind::Scenario {
                        assert_eq!(
                            get(&parsed, p),
                            get(&defaults(kind, p), p),
                            "{file}: without {at} the value is not the default"
                        );
                    }
                    defaulted += 1;
                }
                Err(e @ ConfigError::Invalid { .. }) => {
                    // A default that does not fit the rest of the file (in a scenario: the
                    // `defaults` that the cases rely on), reported field by field.
                    check_error(&file, &e).unwrap();
                    invalid += 1;
                }
                Err(e) => {
                    let s = e.to_string();
                    assert!(s.starts_with(&format!("{file}: ")), "{s}");
                    // Required keys: a scenario's name and cases, and the tag of an enum.
                    assert!(
                        s.contains(&format!("missing field `{key}`")),
                        "{file}: deleting {at}: {s}"
                    );
                    let parent = reported_paths(kind, &doc, &p[..p.len() - 1]).unwrap();
                    let parent_ok = p.len() == 1 || mentions_any(&s, &parent);
                    assert!(parent_ok, "{file}: deleting {at}: {s} does not name {parent:?}");
                    named += 1;
                }
            }
        }
    }
    eprintln!("{defaulted} defaulted, {named} named as missing, {invalid} invalid");
    assert!(defaulted > 40 && named >= 8, "{defaulted} defaulted, {named} named, {invalid}");
}

/// The objects whose unknown keys are silently ignored (see
/// `an_unknown_key_in_a_tagged_or_untagged_enum_is_rejected`, ignored as a bug).
fn ignores_unknown_keys(p: &[Seg]) -> bool {
    matches!(p.last(), Some(Seg::Key(k)) if k == "noise" || k == "initial_state")
}

/// An unknown key added to every object of each shipped file: rejected, naming the object
/// and the key.
#[test]
fn an_unknown_key_in_a_shipped_file_is_rejected_naming_its_path() {
    let mut checked = 0;
    for (file, kind, doc) in shipped() {
        let mut all = Vec::new();
        nodes(&doc, &mut Vec::new(), &mut all);
        for (p, _) in all.iter().filter(|(_, v)| v.is_object()) {
            if ignores_unknown_keys(p) {
                continue;
            }
            let mut d = doc.clone();
            get_mut(&mut d, p)
                .as_object_mut()
                .unwrap()
                .insert("zz_unknown_key".into(), Value::from(1));
            let mut q = p.clone();
            q.push(Seg::Key("zz_unknown_key".into()));
            let Some(paths) = reported_paths(kind, &doc, &q) else { continue };
            let at = path_str(&q);
            match load(kind, &file, &d.to_string()) {
                Ok(_) => panic!("{file}: unknown key {at} accepted"),
                Err(e) => {
                    let s = e.to_string();
                    assert!(s.starts_with(&format!("{file}: ")), "{s}");
                    // serde's "unknown field", or for a map of names (initial_parameters) the
                    // validator's "only the estimated parameters"; either names the path.
                    assert!(mentions_any(&s, &paths), "{file}: {at}: {s} does not name {paths:?}");
                }
            }
            checked += 1;
        }
    }
    assert!(checked >= 20, "only {checked} objects");
}

/// `deny_unknown_fields` does not reach the unit variants of an internally tagged enum
/// (serde-rs/serde#2123) nor an untagged struct variant, so unit variants there must not be
/// used: `{"model": "I", "sigma": 0.5}` (meant: model II with σ = 0.5) silently ran error
/// model I, and a misplaced key inside `filter.initial_state` was dropped (found by this
/// suite, fixed in src/noise.rs and src/config.rs).
#[test]
fn an_unknown_key_in_a_tagged_or_untagged_enum_is_rejected() {
    for text in [
        r#"{"noise": {"model": "I", "sigma": 0.5}}"#,
        r#"{"noise": {"model": "none", "sigma_k": 2}}"#,
    ] {
        match parse_json::<PlantConfig>(PLANT_FILE, text) {
            Ok(c) => panic!("{text} accepted as {:?}", c.noise),
            Err(e) => assert!(e.to_string().contains("noise"), "{e}"),
        }
    }
    let text = r#"{"filter": {"initial_state":
        {"concentration_mol_cm3": 1e-7, "temperature_k": 450, "p0": 5}}}"#;
    match parse_json::<ControllerConfig>(CTRL_FILE, text) {
        Ok(_) => panic!("{text} accepted"),
        Err(e) => assert!(e.to_string().contains("filter.initial_state"), "{e}"),
    }
}

/// A config file must be one JSON value. Without `Deserializer::end`, whatever follows the
/// first value was ignored: two concatenated configs ran with the first, and `{…} garbage`
/// loaded (found by this suite, fixed in `config::parse_json`).
#[test]
fn trailing_input_after_the_config_is_rejected() {
    for text in [r#"{"period_us": 1000} {"period_us": 5}"#, r#"{} garbage"#, "[] ]"] {
        assert!(parse_json::<ControllerConfig>(CTRL_FILE, text).is_err(), "{text} accepted");
    }
}

/// Integer fields at their largest value. The controller's validation computes bounds from
/// `period_us` (`10 * period_us` for `deadline_us`, `period_us * 9 / 10` for
/// `align.max_wait_us`, src/controller/mod.rs `validate`); they overflowed (a debug build
/// panicked) until they saturated. Found by this suite.
#[test]
fn the_largest_integers_are_refused_without_overflow() {
    let max = u64::MAX;
    for text in [
        format!(r#"{{"period_us": {max}, "deadline_us": 5}}"#),
        format!(r#"{{"period_us": {max}, "align": {{"enabled": true, "max_wait_us": 5}}}}"#),
        format!(r#"{{"queue_capacity": {max}, "socket_rcvbuf_bytes": {max}}}"#),
        format!(r#"{{"sample_timeout_ms": {max}, "max_consecutive_misses": {max}}}"#),
        format!(r#"{{"rt": {{"prefault_stack_kib": {max}, "timer_slack_ns": {max}}}}}"#),
        format!(r#"{{"period_us": {max}, "rt": {{"spin_us": {max}}}}}"#),
    ] {
        let c: ControllerConfig = parse_json(CTRL_FILE, &text).unwrap();
        let e = c.validate(CTRL_FILE).unwrap_err();
        check_error(CTRL_FILE, &e).unwrap();
    }
    let text = format!(r#"{{"command_timeout_ms": {max}, "seed": {max}}}"#);
    let c: PlantConfig = parse_json(PLANT_FILE, &text).unwrap();
    let e = c.validate(PLANT_FILE).unwrap_err();
    check_error(PLANT_FILE, &e).unwrap();
}

/// `rt.spin_us` may be at most half the controller's period, and the plant (which does not
/// spin) refuses any non-zero value rather than ignoring it; both errors name the field.
#[test]
fn a_spin_window_beyond_half_the_period_or_in_the_plant_is_refused_by_name() {
    let ok: ControllerConfig =
        parse_json(CTRL_FILE, r#"{"period_us": 1000, "rt": {"spin_us": 500}}"#).unwrap();
    ok.validate(CTRL_FILE).unwrap();
    let c: ControllerConfig =
        parse_json(CTRL_FILE, r#"{"period_us": 1000, "rt": {"spin_us": 501}}"#).unwrap();
    let e = c.validate(CTRL_FILE).unwrap_err().to_string();
    assert!(e.contains("`rt.spin_us` = 501") && e.contains("[0, 500]"), "{e}");
    let p: PlantConfig = parse_json(PLANT_FILE, r#"{"rt": {"spin_us": 10}}"#).unwrap();
    let e = p.validate(PLANT_FILE).unwrap_err().to_string();
    assert!(e.contains("`rt.spin_us` = 10") && e.contains("only the controller"), "{e}");
}

/// `rt.cpu_dma_latency_us` is refused above 1 s (by name) in both daemons, and a value the
/// 32-bit device cannot take is refused when parsed, not wrapped.
#[test]
fn a_cpu_dma_latency_out_of_range_is_refused_by_name() {
    let text = r#"{"rt": {"cpu_dma_latency_us": 1000001}}"#;
    let c: ControllerConfig = parse_json(CTRL_FILE, text).unwrap();
    let e = c.validate(CTRL_FILE).unwrap_err().to_string();
    assert!(e.contains("`rt.cpu_dma_latency_us` = 1000001"), "{e}");
    let p: PlantConfig = parse_json(PLANT_FILE, text).unwrap();
    let e = p.validate(PLANT_FILE).unwrap_err().to_string();
    assert!(e.contains("`rt.cpu_dma_latency_us` = 1000001"), "{e}");
    let e = parse_json::<ControllerConfig>(CTRL_FILE, r#"{"rt": {"cpu_dma_latency_us": -1}}"#)
        .unwrap_err()
        .to_string();
    assert!(e.contains("rt.cpu_dma_latency_us"), "{e}");
}

/// A scenario's `hil.controller` and `hil.plant` overrides, and `hil.faults`, are checked when
/// the scenario is parsed, naming the file and the field. (They were read only when
/// `cstrctl hil` generated the configs, after the earlier cases had run, with an error that
/// named neither; found by this suite, fixed with `hil::check_case`.)
#[test]
fn invalid_hil_overrides_are_rejected_when_the_scenario_is_parsed() {
    for (case, field) in [
        (r#"{"name": "a", "hil": {"controller": {"period_us": "x"}}}"#, "hil.controller"),
        (r#"{"name": "a", "hil": {"plant": {"no_such_key": 1}}}"#, "hil.plant"),
        (r#"{"name": "a", "hil": {"faults": {"drop_rate": 5}}}"#, "hil.faults.drop_rate"),
    ] {
        let text = format!(r#"{{"name": "t", "cases": [{case}]}}"#);
        match Scenario::parse(SCEN_FILE, &text) {
            Ok(_) => panic!("{case} accepted"),
            Err(e) => {
                let e = e.to_string();
                assert!(
                    e.starts_with(SCEN_FILE) && e.contains(&format!("cases[0].{field}")),
                    "{e}"
                );
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The controller core: rejections and commands
// ---------------------------------------------------------------------------------------------

const PLANT: ([u8; 4], u16) = ([127, 0, 0, 1], 9101);
const KEY_HEX: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";

fn key() -> Key {
    Key::from_file_contents(KEY_HEX.as_bytes()).unwrap()
}

fn model() -> Cstr {
    CstrPhysical::default().groups()
}

/// A core built from a controller config the way `controller::run` builds it.
fn core_of(cfg: &ControllerConfig, key: Option<Key>) -> ControllerCore {
    cfg.validate("test").unwrap();
    let model = cfg.physical.groups();
    let est = Estimator::new(&cfg.filter, model, Vector2::zeros(), cfg.sample_period_s).unwrap();
    let cfg = ControllerConfig { plant: PLANT.into(), ..cfg.clone() };
    ControllerCore::new(cfg.core_settings(key, &model), est, cfg.law(&model), model, 0)
}

fn sample_bytes(seq: u64, t: f64, temp: f64, key: Option<&Key>) -> Vec<u8> {
    let mut b = [0u8; MAX_DATAGRAM];
    let n = protocol::encode_sample(
        &Sample {
            seq,
            plant_time_s: t,
            temperature_k: temp,
            sent_unix_ns: seq.wrapping_add(1_000_000_000),
        },
        key,
        &mut b,
    );
    b[..n].to_vec()
}

fn command_bytes(u: f64, key: Option<&Key>) -> Vec<u8> {
    let mut b = [0u8; MAX_DATAGRAM];
    let c = Command { seq: 3, reply_to: 1, u_cal_cm2_s_k: u, mode: Mode::Normal };
    let n = protocol::encode_command(&c, key, &mut b);
    b[..n].to_vec()
}

/// A 40-byte body, flagged and tagged with the test key (HMAC-SHA256 over bytes 0..40,
/// computed here with the hmac crate, independently of `protocol`), so that a field check
/// behind the tag is reached.
fn seal(body: &[u8]) -> Vec<u8> {
    use hmac::{Hmac, Mac};
    let mut b = body[..40].to_vec();
    b[6] |= 1;
    let mut m = <Hmac<sha2::Sha256> as Mac>::new_from_slice(&hex(KEY_HEX)).unwrap();
    m.update(&b);
    b.extend_from_slice(&m.finalize().into_bytes());
    b
}

fn hex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

fn counts(c: &ControllerCore) -> [u64; Reject::COUNT] {
    let mut a = [0; Reject::COUNT];
    for r in Reject::ALL {
        a[r.index()] = c.counters().rejected.get(r);
    }
    a
}

/// Feeds one datagram and checks the accounting: a rejection adds exactly one to its own
/// reason's counter and nothing anywhere else; an acceptance adds one to `samples_ok` only.
fn feed_checked(
    c: &mut ControllerCore,
    buf: &[u8],
    src: SocketAddr,
    now: u64,
) -> Result<Result<(), Reject>, TestCaseError> {
    let before = counts(c);
    let ok_before = c.counters().samples_ok;
    let r = c.handle_datagram(buf, src, now);
    let after = counts(c);
    for reason in Reject::ALL {
        let want = before[reason.index()] + u64::from(r == Err(reason));
        prop_assert_eq!(after[reason.index()], want, "{:?} after {:?}", reason, r);
    }
    prop_assert_eq!(c.counters().samples_ok, ok_before + u64::from(r.is_ok()));
    Ok(r)
}

/// Every reason the core can return, each reached in a fixed sequence with the reason
/// expected, and counted once per rejection. (P(0) is small here so that the innovation gate
/// bites from the second sample on; with the paper's P(0) = 2 it takes a few hundred.)
#[test]
fn every_reason_the_core_returns_is_counted_once_per_rejection() {
    let mut cfg = ControllerConfig::default();
    assert!(cfg.innovation_gate.enabled, "the gate is on by default");
    cfg.filter.p0 = P0Spec::All(1e-4);
    let k = key();
    let other = ([127, 0, 0, 1], 9999).into();
    let mut seen = std::collections::BTreeMap::<&str, u64>::new();
    for keyed in [false, true] {
        let mut c = core_of(&cfg, keyed.then(|| k.clone()));
        let kk = keyed.then_some(&k);
        let good = |seq: u64| sample_bytes(seq, seq as f64 * 0.1, 460.91, kk);
        let with = |seq: u64, f: &dyn Fn(&mut Vec<u8>)| {
            let mut b = good(seq);
            f(&mut b);
            b
        };
        let mut cases: Vec<(Vec<u8>, SocketAddr, Result<(), Reject>)> = vec![
            (good(100), PLANT.into(), Ok(())),
            (good(101), other, Err(Reject::Source)),
            (with(101, &|b| b.truncate(39)), PLANT.into(), Err(Reject::Length)),
            (with(101, &|b| b.resize(73, 0)), PLANT.into(), Err(Reject::Length)),
            (Vec::new(), PLANT.into(), Err(Reject::Length)),
            (with(101, &|b| b[0] = b'X'), PLANT.into(), Err(Reject::Magic)),
            (with(101, &|b| b[4] = 2), PLANT.into(), Err(Reject::Version)),
            (with(101, &|b| b[5] = 3), PLANT.into(), Err(Reject::Kind)),
            (with(101, &|b| b[7] = 0x80), PLANT.into(), Err(Reject::Flags)),
            // The tag flag disagrees with the length: truncated tag, trailing junk.
            (with(101, &|b| b[6] ^= 1), PLANT.into(), Err(Reject::Length)),
            (sample_bytes(101, 10.1, f64::NAN, kk), PLANT.into(), Err(Reject::NonFinite)),
            (sample_bytes(101, f64::INFINITY, 460.0, kk), PLANT.into(), Err(Reject::NonFinite)),
            (command_bytes(f64::NAN, kk), PLANT.into(), Err(Reject::NonFinite)),
            (sample_bytes(101, -1.0, 460.0, kk), PLANT.into(), Err(Reject::OutOfRange)),
            (command_bytes(-1e-3, kk), PLANT.into(), Err(Reject::OutOfRange)),
            (command_bytes(1e-3, kk), PLANT.into(), Err(Reject::WrongKind)),
            (sample_bytes(101, 10.1, 5000.0, kk), PLANT.into(), Err(Reject::Implausible)),
            (sample_bytes(101, 10.1, -3.0, kk), PLANT.into(), Err(Reject::Implausible)),
            (sample_bytes(u64::MAX, 10.1, 1e300, kk), PLANT.into(), Err(Reject::Implausible)),
            (good(100), PLANT.into(), Err(Reject::Replay)),
            (good(102), PLANT.into(), Ok(())),
            (good(101), PLANT.into(), Err(Reject::Stale)),
            (good(101), PLANT.into(), Err(Reject::Replay)),
            (good(20), PLANT.into(), Err(Reject::Replay)),
            (good(103), PLANT.into(), Ok(())),
        ];
        // Reserved and mode are command fields; behind a key they are reached only with a
        // valid tag, so build them with the encoder and patch before sealing.
        let mut cmd = command_bytes(1e-3, None);
        cmd[35] = 1;
        let mut bad_mode = command_bytes(1e-3, None);
        bad_mode[32] = 7;
        if keyed {
            cases.push((
                sample_bytes(104, 10.4, 460.91, None),
                PLANT.into(),
                Err(Reject::TagMissing),
            ));
            let mut forged = good(104);
            forged[71] ^= 0x40;
            cases.push((forged, PLANT.into(), Err(Reject::TagInvalid)));
            let other_key = Key::new(b"not the key").unwrap();
            cases.push((
                sample_bytes(104, 10.4, 460.91, Some(&other_key)),
                PLANT.into(),
                Err(Reject::TagInvalid),
            ));
            // A body changed after tagging (a plausible temperature, a newer seq).
            let mut changed = good(104);
            changed[24..32].copy_from_slice(&450.0f64.to_le_bytes());
            cases.push((changed, PLANT.into(), Err(Reject::TagInvalid)));
            // Tagged like the real thing, but with a reserved byte / bad mode: the tag
            // verifies, then the field check refuses.
            cases.push((seal(&cmd), PLANT.into(), Err(Reject::Reserved)));
            cases.push((seal(&bad_mode), PLANT.into(), Err(Reject::Mode)));
            // The test's own HMAC agrees with the protocol's: a body sealed here is authentic.
            cases.push((seal(&sample_bytes(105, 10.5, 460.91, None)), PLANT.into(), Ok(())));
        } else {
            let mut tagged = good(104);
            tagged[6] = 1;
            tagged.extend_from_slice(&[0xAB; 32]);
            cases.push((tagged, PLANT.into(), Err(Reject::TagUnexpected)));
            cases.push((cmd, PLANT.into(), Err(Reject::Reserved)));
            cases.push((bad_mode, PLANT.into(), Err(Reject::Mode)));
            cases.push((good(105), PLANT.into(), Ok(())));
        }
        // Plausible, well-formed, in sequence, but 300 K off the estimate.
        cases.push((sample_bytes(106, 10.6, 760.0, kk), PLANT.into(), Err(Reject::Innovation)));
        cases.push((good(107), PLANT.into(), Ok(())));
        let mut errors = 0;
        for (i, (buf, src, want)) in cases.iter().enumerate() {
            let got = feed_checked(&mut c, buf, *src, 1_000 + i as u64).unwrap();
            assert_eq!(got, *want, "keyed {keyed}, case {i}");
            if let Err(r) = got {
                *seen.entry(r.as_str()).or_default() += 1;
                errors += 1;
            }
        }
        assert_eq!(c.counters().rejected.total(), errors);
        assert_eq!(c.counters().sessions, 1, "no rejected datagram started a session");
    }
    let mut all: Vec<&str> = Reject::ALL.iter().map(|r| r.as_str()).collect();
    all.sort_unstable();
    let got: Vec<&str> = seen.keys().copied().collect();
    assert_eq!(got, all, "every reason reached");
}

/// One adversarial thing happening to the core.
#[derive(Debug, Clone)]
enum Op {
    /// The next sample (seq + 1), `dt` plant seconds on, at `temp`.
    Next { dt: f64, temp: f64 },
    /// A sample `back` seqs before the next one (duplicate, reordered or replayed).
    Old { back: u64, dt: f64 },
    /// A restarted plant: seq and plant time from 0.
    Restart,
    /// The next sample with one byte overwritten.
    Poke { at: usize, val: u8 },
    /// The next sample cut or padded to `len` bytes.
    Resize { len: usize },
    /// A sample at an arbitrary time, seq and temperature.
    Wild { seq: u64, t: f64, temp: f64, stamp: u64 },
    /// A command (wrong kind, or malformed).
    Cmd { u: f64, mode: u8, reserved: u8 },
    /// The next sample from another address.
    Foreign,
    /// Random bytes.
    Bytes(Vec<u8>),
    /// A tick: the command of this tick.
    Poll { dt_ns: u64, misses: u64, unix: u64 },
}

fn temperature() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => 455.0..467.0,
        2 => any::<f64>(),
        1 => 0.0..6000.0,
        1 => proptest::sample::select(vec![
            f64::NAN, f64::INFINITY, f64::NEG_INFINITY, f64::MAX, f64::MIN, f64::MIN_POSITIVE,
            -0.0, 0.0, 200.0, 800.0, 199.99, 800.01, 5000.0, 1e300, -273.15,
        ]),
    ]
}

fn plant_time() -> impl Strategy<Value = f64> {
    prop_oneof![
        2 => 0.0..1e4,
        1 => any::<f64>(),
        1 => proptest::sample::select(vec![
            0.0, -0.0, 1e-300, 59.9, 60.1, 1e9, 1e16, 1e300, f64::MAX, -1.0, f64::NAN,
            f64::INFINITY,
        ]),
    ]
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        6 => (prop_oneof![4 => Just(0.1), 1 => 0.0..2.0, 1 => 0.0..100.0], temperature())
            .prop_map(|(dt, temp)| Op::Next { dt, temp }),
        2 => (0u64..80, -1.0..1.0).prop_map(|(back, dt)| Op::Old { back, dt }),
        1 => Just(Op::Restart),
        1 => (0usize..40, any::<u8>()).prop_map(|(at, val)| Op::Poke { at, val }),
        1 => (0usize..80).prop_map(|len| Op::Resize { len }),
        2 => (prop_oneof![any::<u64>(), 0u64..200], plant_time(), temperature(), any::<u64>())
            .prop_map(|(seq, t, temp, stamp)| Op::Wild { seq, t, temp, stamp }),
        1 => (prop_oneof![any::<f64>(), 0.0..2e-3], 0u8..4, prop_oneof![Just(0u8), any::<u8>()])
            .prop_map(|(u, mode, reserved)| Op::Cmd { u, mode, reserved }),
        1 => Just(Op::Foreign),
        1 => proptest::collection::vec(any::<u8>(), 0..90).prop_map(Op::Bytes),
        6 => (prop_oneof![0u64..2_000_000, 0u64..2_000_000_000], 0u64..20, any::<u64>())
            .prop_map(|(dt_ns, misses, unix)| Op::Poll { dt_ns, misses, unix }),
    ]
}

fn controller_configs() -> impl Strategy<Value = (ControllerConfig, bool)> {
    let modes = prop_oneof![Just(ControlMode::Filtered), Just(ControlMode::Unfiltered)];
    let plaus = prop_oneof![Just((200.0, 800.0)), Just((0.0, 5000.0))];
    let filter = proptest::sample::select(core_filter_specs());
    (modes, plaus, filter, any::<bool>(), any::<bool>()).prop_map(
        |(mode, (lo, hi), filter, keyed, gated)| {
            let mut c = ControllerConfig { mode, filter, ..ControllerConfig::default() };
            c.innovation_gate.enabled = gated;
            c.plausibility.temperature_min_k = lo;
            c.plausibility.temperature_max_k = hi;
            (c, keyed)
        },
    )
}

fn estimate_is_sane(c: &ControllerCore) -> Result<(), TestCaseError> {
    let e = c.estimate();
    let n = 2 + e.n_params;
    prop_assert!(e.x.iter().all(|v| v.is_finite()), "{:?}", e);
    prop_assert!(e.params[..e.n_params].iter().all(|v| v.is_finite()), "{:?}", e);
    prop_assert!(e.p_diag[..n].iter().all(|v| v.is_finite() && *v > 0.0), "{:?}", e);
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Whatever arrives, every rejection is counted exactly once under its own reason, the
    /// estimate stays finite with a positive diagonal of P, and every command is a finite U
    /// the plant accepts: in normal mode one of the law's three values, in fail-safe mode the
    /// fail-safe U. No NaN is ever sent.
    #[test]
    fn prop_the_core_counts_every_rejection_and_never_commands_a_bad_u(
        (cfg, keyed) in controller_configs(),
        ops in proptest::collection::vec(op(), 1..160),
    ) {
        let k = key();
        let kk = keyed.then_some(&k);
        let mut c = core_of(&cfg, keyed.then(|| k.clone()));
        let (lower, upper) = (cfg.control.u_lower_cal_cm2_s_k, cfg.control.u_upper_cal_cm2_s_k);
        let u_d = cfg.physical.design_u_cal_cm2_s_k;
        let fail_safe = cfg.fail_safe_u();
        let limits = CommandLimits { u_min: lower, u_max: upper };
        let (mut seq, mut t, mut now) = (0u64, 0.0f64, 0u64);
        let mut errors = 0u64;
        for op in ops {
            now += 1000;
            let (buf, src): (Vec<u8>, SocketAddr) = match op {
                Op::Next { dt, temp } => (sample_bytes(seq, t + dt, temp, kk), PLANT.into()),
                Op::Old { back, dt } => {
                    (sample_bytes(seq.saturating_sub(back), (t + dt).max(0.0), 460.0, kk),
                     PLANT.into())
                }
                Op::Restart => (sample_bytes(0, 0.0, 460.0, kk), PLANT.into()),
                Op::Poke { at, val } => {
                    let mut b = sample_bytes(seq, t + 0.1, 460.0, kk);
                    b[at] = val;
                    (b, PLANT.into())
                }
                Op::Resize { len } => {
                    let mut b = sample_bytes(seq, t + 0.1, 460.0, kk);
                    b.resize(len, 0);
                    (b, PLANT.into())
                }
                Op::Wild { seq, t, temp, stamp } => {
                    let mut b = [0u8; MAX_DATAGRAM];
                    let s = Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns: stamp };
                    let n = protocol::encode_sample(&s, kk, &mut b);
                    (b[..n].to_vec(), PLANT.into())
                }
                Op::Cmd { u, mode, reserved } => {
                    let mut b = command_bytes(u, None);
                    b[32] = mode;
                    b[39] = reserved;
                    (if keyed { seal(&b) } else { b }, PLANT.into())
                }
                Op::Foreign => {
                    (sample_bytes(seq, t + 0.1, 460.0, kk), ([127, 0, 0, 1], 4242).into())
                }
                Op::Bytes(b) => (b, PLANT.into()),
                Op::Poll { dt_ns, misses, unix } => {
                    now += dt_ns;
                    let cmd = c.poll_command(now, unix, misses);
                    let u = cmd.u_cal_cm2_s_k;
                    prop_assert!(u.is_finite(), "{:?}", cmd);
                    match cmd.mode {
                        Mode::Normal => prop_assert!(
                            u == lower || u == upper || u == u_d,
                            "normal U {} is none of {}, {}, {}", u, lower, upper, u_d
                        ),
                        Mode::FailSafe => prop_assert_eq!(u, fail_safe),
                    }
                    prop_assert_eq!(protocol::check_command(&cmd, &limits), Ok(()));
                    let mut out = [0u8; MAX_DATAGRAM];
                    let n = protocol::encode_command(&cmd, kk, &mut out);
                    prop_assert_eq!(protocol::decode_command(&out[..n], kk), Ok(cmd));
                    estimate_is_sane(&c)?;
                    continue;
                }
            };
            match feed_checked(&mut c, &buf, src, now)? {
                Ok(()) => {
                    let l = c.last_sample().unwrap();
                    seq = l.seq + 1;
                    t = l.plant_time_s;
                }
                Err(_) => errors += 1,
            }
            estimate_is_sane(&c)?;
        }
        prop_assert_eq!(c.counters().rejected.total(), errors);
        prop_assert_eq!(c.counters().rejected.iter().map(|(_, n)| n).sum::<u64>(), errors);
    }
}

/// One late copy of one of a session's first 16 samples: reordered by the network, or
/// replayed by anyone who saw it (it verifies under the key, which does not change within a
/// session). `SessionWindow::check` (src/session.rs) takes a sequence number below 16 after a
/// highest of at least 64 for a restarted plant and opens a new session, and its straggler
/// rule refuses what is far ahead of the new count: without more, that was every genuine
/// sample from then on, and the controller stayed fail-safe until the plant restarted (found
/// by this suite; fixed by following the old stream after a few stragglers). The genuine
/// stream must go on.
#[test]
fn a_late_copy_of_an_early_sample_does_not_lock_out_the_genuine_stream() {
    let k = key();
    let mut c = core_of(&ControllerConfig::default(), Some(k.clone()));
    let ms = 1_000_000;
    let mut early = None;
    for seq in 0..200u64 {
        let b = sample_bytes(seq, seq as f64 * 0.1, 460.91, Some(&k));
        if seq == 3 {
            early = Some(b.clone());
        }
        c.handle_datagram(&b, PLANT.into(), seq * ms).unwrap();
    }
    let late = c.handle_datagram(&early.unwrap(), PLANT.into(), 200 * ms);
    let mut accepted = 0;
    for seq in 200..300u64 {
        let b = sample_bytes(seq, seq as f64 * 0.1, 460.91, Some(&k));
        accepted += u64::from(c.handle_datagram(&b, PLANT.into(), (seq + 1) * ms).is_ok());
    }
    let cmd = c.poll_command(750 * ms, 0, 0);
    assert!(
        accepted >= 90 && cmd.mode == Mode::Normal,
        "after the late copy ({late:?}, sessions {}), {accepted} of 100 genuine samples \
         accepted, {:?} refused as replay; mode {:?} ({})",
        c.counters().sessions,
        c.counters().rejected.get(Reject::Replay),
        cmd.mode,
        c.reasons().describe()
    );
}

/// The other side of the same rule: the plant really restarted, and then a few datagrams of
/// its old session arrive late (queued in the network or in a stalled controller's socket,
/// or replayed: they verify under a key that outlived the restart). Refusing them is right;
/// taking them for the live stream after a few refusals (an earlier fix of the test above)
/// made the controller follow the dead old session and refuse the restarted plant's samples as
/// `replay` until its count passed the old range, which after a long session is days. Now only
/// a run of `MAX_STRAGGLERS` counting up with nothing of the new session between them is
/// followed (src/session.rs).
#[test]
fn stragglers_of_the_old_session_do_not_lock_out_a_restarted_plant() {
    let k = key();
    let mut c = core_of(&ControllerConfig::default(), Some(k.clone()));
    let ms = 1_000_000;
    let mut now = 0;
    let mut old = Vec::new();
    for seq in 0..1000u64 {
        let b = sample_bytes(seq, seq as f64 * 0.1, 460.91, Some(&k));
        if seq >= 997 {
            old.push(b.clone());
        }
        now += ms;
        c.handle_datagram(&b, PLANT.into(), now).unwrap();
    }
    // The plant restarts: seq and plant time from 0.
    for seq in 0..30u64 {
        now += ms;
        let b = sample_bytes(seq, seq as f64 * 0.1, 460.91, Some(&k));
        c.handle_datagram(&b, PLANT.into(), now).unwrap();
    }
    let late: Vec<_> = old.iter().map(|b| c.handle_datagram(b, PLANT.into(), now)).collect();
    let mut accepted = 0;
    for seq in 30..130u64 {
        now += ms;
        let b = sample_bytes(seq, seq as f64 * 0.1, 460.91, Some(&k));
        accepted += u64::from(c.handle_datagram(&b, PLANT.into(), now).is_ok());
    }
    assert!(
        accepted >= 90,
        "after the old session's stragglers ({late:?}), {accepted} of the restarted plant's \
         next 100 samples accepted; sessions {}",
        c.counters().sessions
    );
}

/// The law works in u = U/U^d, and (U*/U^d)·U^d can be one ulp above U* (U* = 1.125e-3 with
/// U^d = 5e-4 gives 1.1250000000000001e-3). A plant whose `u_max_cal_cm2_s_k` is the
/// controller's U*, as `hil::configs_for` sets it, then refused every maximum-cooling command
/// as `implausible` (found by this suite; fixed by clamping the command to the configured
/// bounds in `poll_command`). Every bound from 5e-6 to 1e-2 in steps of 5e-6: the command is
/// inside it and a plant with that limit applies it.
#[test]
fn the_commanded_u_never_exceeds_the_configured_bounds() {
    let m = model();
    let ctrl: SocketAddr = ([127, 0, 0, 1], 9100).into();
    let mut offenders = Vec::new();
    for i in 1..=2000 {
        // 5e-6 … 1e-2 in steps of 5e-6, as an operator would write them.
        let upper: f64 = format!("{}e-6", 5 * i).parse().unwrap();
        let mut cfg = ControllerConfig::default();
        cfg.innovation_gate.enabled = false;
        cfg.control.u_upper_cal_cm2_s_k = upper;
        cfg.control.open_loop_u_cal_cm2_s_k = upper.min(5e-4);
        let mut c = core_of(&cfg, None);
        // Too hot: β < 0, maximum cooling (U*).
        for k in 0..30u64 {
            let b = sample_bytes(k, k as f64 * 0.1, 480.0, None);
            c.handle_datagram(&b, PLANT.into(), k * 1000).unwrap();
        }
        let cmd = c.poll_command(31_000, 0, 0);
        assert_eq!(cmd.mode, Mode::Normal);
        let limits = CommandLimits { u_min: 0.0, u_max: upper };
        let mut p = PlantCore::new(
            PlantSettings {
                controller: ctrl,
                key: None,
                limits,
                command_timeout_ns: 1_000_000_000,
                fail_safe_u_cal_cm2_s_k: upper,
                initial_u_cal_cm2_s_k: 0.0,
                max_step_s: 0.025,
            },
            m,
            m.to_state(3.531e-7, 460.91),
            cstrctl::noise::Noise::new(cstrctl::noise::NoiseModel::default(), m.psi, 350.0, 1),
            0,
        );
        let mut b = [0u8; MAX_DATAGRAM];
        let n = protocol::encode_command(&cmd, None, &mut b);
        let applied = p.handle_datagram(&b[..n], ctrl, 1, 0.0);
        // Applied, and U* to within round-off (one ulp below is harmless, above is refused).
        let close = (p.u() - upper).abs() <= 1e-12 * upper;
        if protocol::check_command(&cmd, &limits).is_err() || applied.is_err() || !close {
            offenders.push((upper, cmd.u_cal_cm2_s_k, applied));
        }
    }
    assert!(
        offenders.is_empty(),
        "{} of 2000 bounds give a maximum-cooling command the plant does not apply, e.g. {:?}",
        offenders.len(),
        &offenders[..offenders.len().min(5)]
    );
}

// ---------------------------------------------------------------------------------------------
// The filter and the control law under adversarial inputs
// ---------------------------------------------------------------------------------------------

/// How the next sample's plant time relates to the plant's clock.
#[derive(Debug, Clone, Copy)]
enum Step {
    Normal,
    Zero,
    Back(f64),
    Ahead(f64),
    Absolute(f64),
}

fn step() -> impl Strategy<Value = Step> {
    prop_oneof![
        6 => Just(Step::Normal),
        1 => Just(Step::Zero),
        1 => prop_oneof![0.0..10.0, any::<f64>()].prop_map(Step::Back),
        1 => prop_oneof![0.0..120.0, Just(1e9), Just(1e300), Just(f64::MAX)].prop_map(Step::Ahead),
        1 => prop_oneof![any::<f64>(), Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY)]
            .prop_map(Step::Absolute),
    ]
}

fn input() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => proptest::sample::select(vec![0.0, 1.0, 3.0]),
        2 => any::<f64>(),
        1 => -10.0..10.0,
        1 => proptest::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e300]),
    ]
}

fn measurement() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -0.1..0.1,
        2 => any::<f64>(),
        1 => -20.0..20.0,
        1 => proptest::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e300, f64::MAX]),
    ]
}

/// The filter set-ups the core's properties run: both forms, and k estimated with a full P(0).
fn core_filter_specs() -> Vec<FilterSpec> {
    vec![
        FilterSpec::default(),
        FilterSpec { form: FilterForm::ContinuousDiscrete, ..FilterSpec::default() },
        FilterSpec {
            estimate: vec!["k".into()],
            p0: P0Spec::Matrix(vec![
                vec![1.0, -1.0, -1.0],
                vec![-1.0, 12.0, -2.0],
                vec![-1.0, -2.0, 25.0],
            ]),
            m: 5.0,
            ..FilterSpec::default()
        },
    ]
}

/// The filter's own properties also run k and θ estimated, with process noise.
fn filter_specs() -> impl Strategy<Value = FilterSpec> {
    let mut specs = core_filter_specs();
    specs.push(FilterSpec {
        estimate: vec!["k".into(), "theta".into()],
        p0: P0Spec::Matrix(vec![
            vec![1.0, 0.0, 0.0, 0.0],
            vec![0.0, 1.0, 0.0, 0.0],
            vec![0.0, 0.0, 1.0, 0.0],
            vec![0.0, 0.0, 0.0, 1.0],
        ]),
        process_noise: vec![1e-6; 4],
        ..FilterSpec::default()
    });
    proptest::sample::select(specs)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// The estimator driven with arbitrary times, inputs and measurements, re-initialised from
    /// the last good estimate on every error as the daemon does: after every step the estimate
    /// (x̂, the parameters, the diagonal of P) is finite with a positive diagonal, a refused
    /// step leaves the estimate as it was, and the bang-bang law on it gives a finite u inside
    /// [u_*, u*].
    #[test]
    fn prop_the_filter_never_yields_a_non_finite_estimate_or_control(
        spec in filter_specs(),
        steps in proptest::collection::vec((step(), input(), measurement()), 1..120),
    ) {
        let m = model();
        let mut est = Estimator::new(&spec, m, Vector2::zeros(), 0.1).unwrap();
        let law = ControlSpec::default().law(&m);
        let mut clock = 0.0f64;
        for (s, u, y) in steps {
            let t = match s {
                Step::Normal => { clock += 0.1; clock }
                Step::Zero => clock,
                Step::Back(d) => clock - d,
                Step::Ahead(d) => clock + d,
                Step::Absolute(t) => t,
            };
            let before = est.estimate();
            match est.handle_sample(t, u, y) {
                Ok(_) => {}
                Err(_) => {
                    prop_assert_eq!(est.estimate(), before, "a refused step changed the estimate");
                    est.reset_keep_estimate(t);
                }
            }
            let e = est.estimate();
            let n = 2 + e.n_params;
            prop_assert!(e.x.iter().all(|v| v.is_finite()), "x̂ {:?} after ({:?}, {}, {})", e.x, s, u, y);
            prop_assert!(e.params[..e.n_params].iter().all(|v| v.is_finite()), "{:?}", e);
            prop_assert!(e.p_diag[..n].iter().all(|v| v.is_finite() && *v >= 0.0), "P {:?}", e.p_diag);
            let (_, uc) = law.compute(&est.control_model(), &Vector2::new(e.x[0], e.x[1]));
            prop_assert!(
                uc[0].is_finite() && uc[0] >= law.lower[0] && uc[0] <= law.upper[0],
                "u = {} outside [{}, {}]", uc[0], law.lower[0], law.upper[0]
            );
        }
    }
}

/// The property test above would pass trivially if every adversarial step failed before
/// touching the filter. It does not: with ordinary inputs the filter accepts and moves, and a
/// poisoned measurement is refused without moving it.
#[test]
fn the_filter_accepts_ordinary_samples_and_refuses_poisoned_ones() {
    let m = model();
    let mut est = Estimator::new(&FilterSpec::default(), m, Vector2::zeros(), 0.1).unwrap();
    let x0 = est.estimate();
    for k in 1..=20 {
        est.handle_sample(k as f64 * 0.1, 1.0, -0.02).unwrap();
    }
    let x1 = est.estimate();
    assert_ne!(x0.x, x1.x, "the filter moved");
    let mut t = 2.0;
    for (u, y) in [(1.0, f64::NAN), (1.0, f64::INFINITY), (1.0, 1e300), (f64::NAN, 0.0)] {
        t += 0.1;
        let before = est.estimate();
        assert!(est.handle_sample(t, u, y).is_err(), "u {u}, y {y} accepted");
        assert_eq!(est.estimate(), before, "refused, unchanged");
        est.reset_keep_estimate(t);
        assert_eq!(est.estimate().x, x1.x, "the reset keeps the estimate");
    }
    est.handle_sample(t + 0.1, 1.0, -0.02).unwrap();
    assert_ne!(est.estimate().x, x1.x, "and it moves on");
}
