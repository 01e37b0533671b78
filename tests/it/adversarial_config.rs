//! Adversarial inputs to the config parsers, in process and fast (issue #5, "Bad input"):
//! random and mutated documents never panic a parser, and every refusal names the file and
//! the field, so an operator can fix the file from the message alone.

use cstrctl::core::config::{ConfigError, parse_json};
use cstrctl::offline::scenario::{CaseSpec, Scenario};
use cstrctl::runtime::controller::ControllerConfig;
use cstrctl::runtime::plant::PlantConfig;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use serde_json::{Map, Value};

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
    let dir = crate::support::repo_file("config");
    let dir = dir.display();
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
        filter: cstrctl::core::config::FilterSpec {
            consistency: Some(Default::default()),
            ..Default::default()
        },
        ..ControllerConfig::default()
    })
    .unwrap();
    // Likewise `filter.measurement_noise` (null: the paper's M) and its `adaptive`.
    let with_noise = serde_json::to_value(ControllerConfig {
        filter: cstrctl::core::config::FilterSpec {
            measurement_noise: Some(cstrctl::core::config::MeasurementNoiseSpec {
                adaptive: Some(Default::default()),
                ..Default::default()
            }),
            ..Default::default()
        },
        ..ControllerConfig::default()
    })
    .unwrap();
    // And `control.caution` (null: the paper's certainty-equivalent law).
    let with_caution = serde_json::to_value(ControllerConfig {
        control: cstrctl::core::config::ControlSpec {
            caution: Some(Default::default()),
            ..Default::default()
        },
        ..ControllerConfig::default()
    })
    .unwrap();
    // And `filter.process_noise_gate` (null: Qn always).
    let with_gate = serde_json::to_value(ControllerConfig {
        filter: cstrctl::core::config::FilterSpec {
            process_noise_gate: Some(Default::default()),
            ..Default::default()
        },
        ..ControllerConfig::default()
    })
    .unwrap();
    let defaults = |kind, p: &[Seg]| match kind {
        Kind::Controller if path_str(p).starts_with("filter.consistency.") => {
            with_consistency.clone()
        }
        Kind::Controller if path_str(p).starts_with("filter.process_noise_gate.") => {
            with_gate.clone()
        }
        Kind::Controller if path_str(p).starts_with("filter.measurement_noise.") => {
            with_noise.clone()
        }
        Kind::Controller if path_str(p).starts_with("control.caution.") => with_caution.clone(),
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

/// An unknown key added to every object of each shipped file: rejected, naming the object
/// and the key. Inside the enums `noise` and `filter.initial_state` too, which once ignored
/// them (see `an_unknown_key_in_a_tagged_or_untagged_enum_is_rejected`).
#[test]
fn an_unknown_key_in_a_shipped_file_is_rejected_naming_its_path() {
    let mut checked = 0;
    for (file, kind, doc) in shipped() {
        let mut all = Vec::new();
        nodes(&doc, &mut Vec::new(), &mut all);
        for (p, _) in all.iter().filter(|(_, v)| v.is_object()) {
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
/// used: `{"model": "I", "sigma": 0.5}` (meant: model II with σ = 0.5) would silently run
/// error model I, and a misplaced key inside `filter.initial_state` would be dropped
/// (src/core/noise.rs and src/core/config.rs avoid both).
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

/// A config file must be one JSON value. Without `Deserializer::end` (in `config::parse_json`),
/// whatever follows the first value is ignored: two concatenated configs would run with the
/// first, and `{…} garbage` would load.
#[test]
fn trailing_input_after_the_config_is_rejected() {
    for text in [r#"{"period_us": 1000} {"period_us": 5}"#, r#"{} garbage"#, "[] ]"] {
        assert!(parse_json::<ControllerConfig>(CTRL_FILE, text).is_err(), "{text} accepted");
    }
}

/// Integer fields at their largest value. The controller's validation computes bounds from
/// `period_us` (`10 * period_us` for `deadline_us`, `period_us * 9 / 10` for
/// `align.max_wait_us`, `ControllerConfig::validate` in src/runtime/controller/config.rs); they
/// must saturate, not overflow (a debug build would panic).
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
/// the scenario is parsed (`scenario::check_case`), naming the file and the field: read only
/// when `cstrctl hil` generates the configs, they would fail after the earlier cases had run,
/// with an error that named neither.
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
