//! What a user reads when something is wrong: each cause once, syntax errors by line and
//! column, no knock-on errors, and no config made of defaults alone. Through the binary, as a
//! user meets them.

use crate::support::EXE;
use std::net::UdpSocket;
use std::path::Path;
use std::process::Command;

/// Runs `cstrctl ARGS`, which must fail; returns its stderr.
fn fails(args: &[&str]) -> String {
    let out = Command::new(EXE).args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "cstrctl {args:?} succeeded; stderr: {err}");
    assert!(err.contains("cstrctl: error: "), "{err}");
    err
}

fn check_config(dir: &Path, name: &str, text: &str, kind: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    fails(&["check-config", "--kind", kind, path.to_str().unwrap()])
}

#[test]
fn a_missing_file_is_reported_once_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no-such.json");
    let p = path.to_str().unwrap();
    for args in [
        vec!["controller", "--config", p],
        vec!["plant", "--config", p],
        vec!["check-config", p],
        vec!["sim", "--scenario", p],
    ] {
        let err = fails(&args);
        let cause = if args[0] == "sim" { "not a built-in scenario" } else { "No such file" };
        assert_eq!(err.matches(cause).count(), 1, "{args:?}: the cause not exactly once: {err}");
        assert!(err.contains(p), "{args:?}: the file is not named: {err}");
    }
}

#[test]
fn a_port_in_use_is_reported_once() {
    let dir = tempfile::tempdir().unwrap();
    let taken = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let ctl = dir.path().join("c.json");
    let text =
        format!(r#"{{"listen": "{addr}", "plant": "127.0.0.1:9", "log": {{"target": "stderr"}}}}"#);
    std::fs::write(&ctl, text).unwrap();
    let plant = dir.path().join("p.json");
    let text = format!(
        r#"{{"listen": "{addr}", "controller": "127.0.0.1:9", "log": {{"target": "stderr"}}}}"#
    );
    std::fs::write(&plant, text).unwrap();
    for (what, cfg) in [("controller", &ctl), ("plant", &plant)] {
        let err = fails(&[what, "--config", cfg.to_str().unwrap()]);
        let n = err.matches("Address already in use").count();
        assert_eq!(n, 1, "{what}: the cause not exactly once: {err}");
        assert!(err.contains(&format!("cannot bind UDP {addr}")), "{what}: {err}");
    }
    drop(taken);
}

#[test]
fn a_syntax_error_gives_line_and_column_and_no_field_path() {
    let dir = tempfile::tempdir().unwrap();
    // Each truncated in the middle of a section.
    for (kind, text) in [
        (
            "controller",
            "{\n  \"listen\": \"127.0.0.1:9100\",\n  \"plant\": \"127.0.0.1:9101\",\n  \"control\": { \"q\": [1,",
        ),
        ("plant", "{\n  \"listen\": \"127.0.0.1:9101\",\n\n  \"noise\": { \"model\": "),
        ("scenario", "{\n  \"name\": \"x\",\n  \"cases\": [\n    { \"name\": \"a\", \"plant\": {"),
    ] {
        let err = check_config(dir.path(), "truncated.json", text, kind);
        assert!(
            err.contains("EOF while parsing") && err.contains("line 4 column"),
            "{kind}: {err}"
        );
        for path in ["control.", "noise.", "cases", "?"] {
            assert!(!err.contains(path), "{kind}: a field path: {err}");
        }
    }
    let err =
        check_config(dir.path(), "comma.json", "{\"listen\": \"127.0.0.1:1\",,}", "controller");
    assert!(err.contains("line 1 column 26") && !err.contains('?'), "{err}");
    // A bad token in a field's value is in that field: it is named, with line and column.
    let text =
        "{\"listen\": \"127.0.0.1:1\", \"plant\": \"127.0.0.1:2\",\n \"filter\": {\"m\": NaN}}";
    let err = check_config(dir.path(), "nan.json", text, "controller");
    assert!(err.contains("filter.m: expected value at line 2 column 18"), "{err}");
    // A wrong type inside valid JSON is about a field: that one is named.
    let text = r#"{"listen": "127.0.0.1:1", "plant": "127.0.0.1:2", "control": {"q": "x"}}"#;
    let err = check_config(dir.path(), "type.json", text, "controller");
    assert!(err.contains("control.q: invalid type"), "{err}");
}

#[test]
fn a_bad_value_is_not_reported_again_through_a_value_derived_from_it() {
    let dir = tempfile::tempdir().unwrap();
    let text = r#"{"listen": "127.0.0.1:1", "controller": "127.0.0.1:2", "sample_period_s": -1}"#;
    let err = check_config(dir.path(), "plant.json", text, "plant");
    assert!(
        err.contains("field `sample_period_s` = -1: allowed: a number in [0.0001, 100]"),
        "{err}"
    );
    assert!(!err.contains("time_scale"), "a knock-on error: {err}");
    // time_scale's own bound, from valid values, is still checked.
    let text = r#"{"listen": "127.0.0.1:1", "controller": "127.0.0.1:2", "sample_period_s": 0.0001, "time_scale": 10}"#;
    let err = check_config(dir.path(), "plant.json", text, "plant");
    assert!(err.contains("field `time_scale` = 10: allowed: at most"), "{err}");
    // The same for bounds that depend on each other.
    let text = r#"{"listen": "127.0.0.1:1", "controller": "127.0.0.1:2", "u_min_cal_cm2_s_k": -1}"#;
    let err = check_config(dir.path(), "plant.json", text, "plant");
    assert!(err.contains("u_min_cal_cm2_s_k") && !err.contains("u_max_cal_cm2_s_k"), "{err}");
    let text = r#"{"listen": "127.0.0.1:1", "plant": "127.0.0.1:2", "control": {"u_lower_cal_cm2_s_k": -1}}"#;
    let err = check_config(dir.path(), "c.json", text, "controller");
    assert!(err.contains("control.u_lower") && !err.contains("control.u_upper"), "{err}");
}

#[test]
fn an_empty_object_or_array_is_not_a_daemon_config() {
    let dir = tempfile::tempdir().unwrap();
    for (kind, required) in
        [("controller", ["listen", "plant"]), ("plant", ["listen", "controller"])]
    {
        let err = check_config(dir.path(), "empty.json", "{}", kind);
        for field in required {
            assert!(err.contains(&format!("field `{field}` = (missing)")), "{kind}: {err}");
        }
        let err = check_config(dir.path(), "array.json", "[]", kind);
        assert!(err.contains("is an array; it must be a JSON object"), "{kind}: {err}");
        // The daemon itself refuses it too (not only check-config).
        let path = dir.path().join("empty.json");
        let err = fails(&[kind, "--config", path.to_str().unwrap()]);
        assert!(err.contains(&format!("field `{}` = (missing)", required[1])), "{kind}: {err}");
    }
    // Without --kind, `{}` is taken for a controller config, and refused as one.
    let path = dir.path().join("empty.json");
    let err = fails(&["check-config", path.to_str().unwrap()]);
    assert!(err.contains("field `plant` = (missing)"), "{err}");
}
