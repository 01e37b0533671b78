//! Configuration shared by `sim`, the plant and the controller: raw serde structs with
//! `deny_unknown_fields` and units in the field names, validated once into runtime objects,
//! with errors that name the file, the field, the value and what is allowed.
//!
//! This module holds the error machinery (`ConfigError`, `Validator`, `parse_json`); one file
//! per schema the core consumes: [`plant`] (the true plant), [`control`] (the law) and
//! [`filter`] (the estimator). Their types are re-exported here.

mod control;
mod filter;
mod plant;

use std::fmt;

use serde::de::DeserializeOwned;

pub use self::control::{
    CautionSpec, ControlSpec, MAX_DWELL_S, MAX_RATE_CAL_CM2_S_K_PER_S, U_MAX_CAL_CM2_S_K,
};
pub use self::filter::{
    AdaptiveNoiseSpec, ConsistencySpec, FailureSpec, FilterSpec, InitialEstimate, InitialState,
    MeasurementNoiseSpec, P0Sd, P0Spec, ProcessNoiseGateSpec, RelativeTo,
};
pub use self::plant::{ParameterStep, PlantSpec};

/// One invalid field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// Dotted path of the field, e.g. `filter.m`.
    pub field: String,
    /// The value found.
    pub value: String,
    /// What is allowed.
    pub allowed: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "field `{}` = {}: allowed: {}", self.field, self.value, self.allowed)
    }
}

/// A configuration file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read. (The cause is part of the message and deliberately not
    /// also a `source()`, so that a chain printed with `{:#}` says it once.)
    #[error("{file}: cannot read: {cause}")]
    Io {
        /// The file.
        file: String,
        /// Why.
        cause: std::io::Error,
    },
    /// The file is not JSON (a syntax error, with its line and column), or not JSON of the
    /// expected shape (a wrong type, an unknown field: with the path of the field).
    #[error("{file}: {}{message}", .path.as_ref().map(|p| format!("{p}: ")).unwrap_or_default())]
    Parse {
        /// The file.
        file: String,
        /// Path of the offending field (`.` for the top level); `None` for a syntax error,
        /// which is not about any field.
        path: Option<String>,
        /// serde's message (names the unknown field and the expected ones; a syntax error's
        /// line and column).
        message: String,
    },
    /// Fields with values outside their allowed range.
    #[error("{file}: {}", .errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; "))]
    Invalid {
        /// The file.
        file: String,
        /// Every invalid field.
        errors: Vec<FieldError>,
    },
}

/// The most characters of a value (or of a parser's message quoting one) an error echoes.
pub const MAX_ECHO_CHARS: usize = 120;

/// `text` as an error may quote it: at most [`MAX_ECHO_CHARS`] characters, and when cut, how
/// long it was (a 50 MB value must not become a 50 MB log line).
pub fn echo(text: &str) -> String {
    match text.char_indices().nth(MAX_ECHO_CHARS) {
        None => text.to_string(),
        Some((cut, _)) => format!("{}… ({} bytes in all)", &text[..cut], text.len()),
    }
}

/// Collects field errors during validation.
#[derive(Debug, Default)]
pub struct Validator {
    prefix: String,
    /// Errors found so far.
    pub errors: Vec<FieldError>,
}

impl Validator {
    /// Whether `field` (without the prefix) already has an error: a check that derives from
    /// it would only repeat the same fault in other words.
    pub fn failed(&self, field: &str) -> bool {
        let full = format!("{}{}", self.prefix, field);
        self.errors.iter().any(|e| e.field == full)
    }

    /// Record an error (the value quoted at most [`MAX_ECHO_CHARS`] long).
    pub fn fail(&mut self, field: &str, value: impl fmt::Display, allowed: impl Into<String>) {
        self.errors.push(FieldError {
            field: format!("{}{}", self.prefix, field),
            value: echo(&value.to_string()),
            allowed: allowed.into(),
        });
    }

    /// Require lo ≤ v ≤ hi (and finite).
    pub fn range(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v >= lo && v <= hi) {
            self.fail(field, v, format!("a number in [{lo}, {hi}]"));
        }
    }

    /// Require lo < v ≤ hi (and finite).
    pub fn range_open_low(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v > lo && v <= hi) {
            self.fail(field, v, format!("a number in ({lo}, {hi}]"));
        }
    }

    /// Require an integer in lo..=hi.
    pub fn int_range(&mut self, field: &str, v: u64, lo: u64, hi: u64) {
        if !(lo..=hi).contains(&v) {
            self.fail(field, v, format!("an integer in [{lo}, {hi}]"));
        }
    }

    /// Require a usable file path, if one is given: not empty, at most `PATH_MAX` (4096)
    /// bytes, without a NUL.
    pub fn path(&mut self, field: &str, p: Option<&std::path::Path>) {
        let Some(p) = p else { return };
        let bytes = p.as_os_str().as_encoded_bytes();
        if bytes.is_empty() || bytes.len() > 4096 || bytes.contains(&0) {
            self.fail(
                field,
                format!("{:?}", p.display().to_string()),
                "a file path of 1 to 4096 bytes without NUL",
            );
        }
    }

    /// Finish: Ok, or every error at once.
    pub fn finish(self, file: &str) -> Result<(), ConfigError> {
        if self.errors.is_empty() {
            Ok(())
        } else {
            Err(ConfigError::Invalid { file: file.to_string(), errors: self.errors })
        }
    }
}

/// Parse JSON text into `T`, naming the field path of a type error, and the line and column
/// (only) of a syntax error.
pub fn parse_json<T: DeserializeOwned>(file: &str, text: &str) -> Result<T, ConfigError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    let v = serde_path_to_error::deserialize(&mut *de).map_err(|e| {
        let path = e.path().to_string();
        // Where the text stops being JSON between fields, or ends early, serde_path_to_error's
        // path is only how far the parser had got (`control.?` in a truncated file), not a
        // field at fault: then the line and column alone say where. A bad token in a field's
        // value (`"m": NaN`) keeps the field's path.
        let between_fields =
            e.path().iter().any(|s| matches!(s, serde_path_to_error::Segment::Unknown));
        let inner = e.into_inner();
        let no_field = inner.is_eof() || (inner.is_syntax() && between_fields);
        let at = (inner.line() > 0).then(|| (inner.line(), inner.column()));
        let bare = match at {
            Some((l, c)) => {
                let s = inner.to_string();
                s.strip_suffix(&format!(" at line {l} column {c}")).map(str::to_string).unwrap_or(s)
            }
            None => inner.to_string(),
        };
        if let Some(message) = unknown_field(&bare, &path, at, std::any::type_name::<T>()) {
            return ConfigError::Parse { file: file.to_string(), path: Some(echo(&path)), message };
        }
        ConfigError::Parse {
            file: file.to_string(),
            path: (!no_field).then_some(echo(&path)),
            message: echo(&syntax_message(&inner, text)),
        }
    })?;
    // Anything after the first JSON value (a second object, a stray brace) is an error too.
    de.end().map_err(|e| ConfigError::Parse {
        file: file.to_string(),
        path: None,
        message: echo(&format!("after the configuration: {e}")),
    })?;
    Ok(v)
}

/// serde_json's message, with the character it stopped at named when its own words describe
/// what it expected rather than what it found: a doubled comma is "key must be a string".
fn syntax_message(e: &serde_json::Error, text: &str) -> String {
    // The one message that names what serde_json expected where a person needs to see what
    // it found (`"a": 1,,`; `{,`); its other messages say what was there ("expected value").
    let expected_only = e.to_string().starts_with("key must be a string");
    if !e.is_syntax() || e.line() == 0 || !expected_only {
        return e.to_string();
    }
    // serde_json counts columns in bytes, 1-based, and points at the offending character.
    let found = text
        .lines()
        .nth(e.line() - 1)
        .and_then(|l| l.get(e.column().saturating_sub(1)..))
        .and_then(|rest| rest.chars().next());
    match found {
        Some(c) if !c.is_whitespace() => {
            format!("unexpected '{c}' at line {} column {} ({e})", e.line(), e.column())
        }
        _ => e.to_string(),
    }
}

/// The top level of `text` as a JSON object, checking that every field in `required` is
/// there: for the daemons' files, where an empty object would otherwise load as all defaults.
pub fn require_fields(
    file: &str,
    text: &str,
    required: &[(&str, &str)],
) -> Result<(), ConfigError> {
    let v: serde_json::Value = parse_json(file, text)?;
    let Some(obj) = v.as_object() else {
        let kind = match v {
            serde_json::Value::Array(_) => "an array",
            serde_json::Value::String(_) => "a string",
            serde_json::Value::Number(_) => "a number",
            serde_json::Value::Bool(_) => "a boolean",
            _ => "null",
        };
        return Err(ConfigError::Parse {
            file: file.to_string(),
            path: None,
            message: format!("the configuration is {kind}; it must be a JSON object {{...}}"),
        });
    };
    let mut v = Validator::default();
    for (field, allowed) in required {
        if !obj.contains_key(*field) {
            v.fail(field, "(missing)", format!("{allowed} (required: there is no safe default)"));
        }
    }
    v.finish(file)
}

/// Parse an already-read JSON value into `T`, naming the field path on error.
pub fn parse_value<T: DeserializeOwned>(
    file: &str,
    prefix: &str,
    v: serde_json::Value,
) -> Result<T, ConfigError> {
    serde_path_to_error::deserialize(v).map_err(|e| {
        let path = format!("{prefix}{}", e.path());
        let inner = e.into_inner().to_string();
        let message = unknown_field(&inner, &path, None, std::any::type_name::<T>())
            .unwrap_or_else(|| echo(&inner));
        ConfigError::Parse { file: file.to_string(), path: Some(echo(&path)), message }
    })
}

/// serde's "unknown field `x`, expected one of `a`, `b`, …" for a person: the field, its line
/// and column, the closest known name, and where the fields are documented, instead of a list
/// of every field (issue 34: the top level's, cut at 613 bytes mid-name, lost the line and
/// column). `path` is the field's (`control_socket.pth`), `type_name` the file's type (which
/// part of docs/CONFIG.md has the top level's fields). None: not an unknown field.
fn unknown_field(
    message: &str,
    path: &str,
    at: Option<(usize, usize)>,
    type_name: &str,
) -> Option<String> {
    let rest = message.strip_prefix("unknown field `")?;
    let (name, rest) = rest.split_once('`')?;
    // The known names, each between backticks after "expected".
    let known: Vec<&str> = rest.split('`').skip(1).step_by(2).collect();
    let mut out = format!("unknown field `{}`", echo(name));
    if let Some((line, column)) = at {
        out += &format!(" at line {line} column {column}");
    }
    match closest(name, &known) {
        Some(k) => out += &format!(": did you mean `{k}`?"),
        None if known.is_empty() => out += ": this section takes no fields",
        None => out += ": no field of that name here",
    }
    // The section: the path without the field and without a scenario's `cases[i].`.
    let parent = path.rsplit_once('.').map_or("", |(p, _)| p);
    let section: Vec<&str> = parent
        .split('.')
        .filter(|s| !s.is_empty() && !s.starts_with("cases["))
        .map(|s| s.split('[').next().unwrap_or(s))
        .collect();
    let top = match type_name.rsplit("::").next().unwrap_or("") {
        "PlantConfig" => "\"Plant config\"",
        "RawScenario" | "CaseSpec" => "\"Scenario file\"",
        _ => "\"Controller config\"",
    };
    let where_ = if section.is_empty() {
        format!("the fields of the top level: docs/CONFIG.md, {top}")
    } else {
        format!("the fields of `{0}`: docs/CONFIG.md, section `{0}`", section.join("."))
    };
    // A short list is said here too; a long one only in the document.
    let list = known.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", ");
    if !known.is_empty() && known.len() <= 8 && list.len() <= 100 {
        out += &format!(" (known: {list}; {where_})");
    } else {
        out += &format!(" ({where_})");
    }
    Some(out)
}

/// The known name closest to `name`, if one is close enough to be what was meant: the same
/// but for case and `-`/`_`, one that starts with it or it with one (`sample_timeout` for
/// `sample_timeout_ms`), or within an edit distance of a third of its length (at least 1).
fn closest<'a>(name: &str, known: &[&'a str]) -> Option<&'a str> {
    let norm = |s: &str| s.to_lowercase().replace('-', "_");
    let n = norm(name);
    if n.is_empty() {
        return None;
    }
    let score = |k: &str| {
        let k = norm(k);
        if k == n {
            Some(0)
        } else if n.len() >= 3 && (k.starts_with(&n) || n.starts_with(&k)) {
            Some(1)
        } else {
            let d = edit_distance(&n, &k);
            (d <= (n.chars().count() / 3).max(1)).then_some(d + 1)
        }
    };
    known.iter().filter_map(|k| score(k).map(|s| (s, *k))).min_by_key(|(s, _)| *s).map(|(_, k)| k)
}

/// Levenshtein distance, by characters.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != *cb)).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_doubled_comma_is_named_as_the_character_found() {
        let text = "{\n  \"listen\": \"127.0.0.1:9100\",\n  \"plant\": \"127.0.0.1:9101\",,\n  \"mode\": \"filtered\"\n}";
        let s = parse_json::<serde_json::Value>("c.json", text).unwrap_err().to_string();
        assert!(s.starts_with("c.json: unexpected ',' at line 3 column "), "{s}");
        // A syntax error serde_json already words by what it found keeps its own words.
        let s = parse_json::<serde_json::Value>("c.json", "{\"a\": 1").unwrap_err().to_string();
        assert!(s.contains("EOF while parsing") && !s.contains("unexpected '"), "{s}");
        let s = parse_json::<serde_json::Value>("c.json", "{\"a\": NaN}").unwrap_err().to_string();
        assert!(
            s.contains("expected value at line 1 column 7") && !s.contains("unexpected '"),
            "{s}"
        );
    }

    /// Issue 34, point 4: an unknown key printed every field of its section, cut at 613 bytes
    /// mid-name, without its line and column.
    #[test]
    fn an_unknown_field_says_where_it_is_what_was_meant_and_where_the_fields_are() {
        #[derive(Debug, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct Inner {
            path: Option<String>,
            max_connections: Option<u64>,
        }
        #[derive(Debug, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct ControllerConfig {
            sample_timeout_ms: Option<u64>,
            period_us: Option<u64>,
            control_socket: Option<Inner>,
        }
        let text = "{\n  \"period_us\": 1000,\n  \"sample_timeout\": 500\n}";
        let e = parse_json::<ControllerConfig>("c.json", text).unwrap_err().to_string();
        assert_eq!(
            e,
            "c.json: sample_timeout: unknown field `sample_timeout` at line 3 column 18: did you \
             mean `sample_timeout_ms`? (known: `sample_timeout_ms`, `period_us`, \
             `control_socket`; the fields of the top level: docs/CONFIG.md, \"Controller config\")"
        );
        let text = "{\"control_socket\": {\"max_conections\": 4}}";
        let e = parse_json::<ControllerConfig>("c.json", text).unwrap_err().to_string();
        assert!(e.contains("did you mean `max_connections`?"), "{e}");
        assert!(e.contains("docs/CONFIG.md, section `control_socket`"), "{e}");
        assert!(e.contains("at line 1 column 36"), "{e}");
        // Nothing close: no guess.
        let e = parse_json::<ControllerConfig>("c.json", "{\"zzz\": 1}").unwrap_err().to_string();
        assert!(e.contains("`zzz` at line 1 column 6: no field of that name here"), "{e}");
        assert_eq!(closest("Period-US", &["period_us", "x"]), Some("period_us"));
        assert_eq!(closest("listne", &["listen", "plant"]), Some("listen"));
        assert_eq!(closest("mode", &["listen", "plant"]), None);
        assert_eq!(edit_distance("kitten", "sitting"), 3);
    }

    /// Issue 22, point 5: a 50 MB `listen` made a 52 MB log line. What an error quotes is cut.
    #[test]
    fn an_error_quotes_at_most_a_short_piece_of_a_huge_value() {
        let huge = "9".repeat(5_000_000);
        // serde quotes an unknown variant whole.
        let text = format!("{{\"mode\": \"{huge}\"}}");
        type Modes = std::collections::BTreeMap<String, crate::core::control::ControlMode>;
        let e = parse_json::<Modes>("c.json", &text).unwrap_err().to_string();
        assert!(
            e.len() < 400 && e.contains("bytes in all"),
            "{} bytes: {}",
            e.len(),
            &e[..e.len().min(400)]
        );
        let mut v = Validator::default();
        v.fail("log.level", &huge, "a short filter");
        let e = v.finish("c.json").unwrap_err().to_string();
        assert!(e.len() < 400 && e.contains("(5000000 bytes in all)"), "{e}");
        assert_eq!(echo("ünïcode"), "ünïcode");
        assert_eq!(
            echo(&"é".repeat(200)).chars().take_while(|&c| c == 'é').count(),
            MAX_ECHO_CHARS
        );
    }

    #[test]
    fn the_defaults_are_valid() {
        let mut v = Validator::default();
        FilterSpec::default().validate(&mut v, "", false);
        ControlSpec::default().validate(&mut v, "");
        PlantSpec::default().validate(&mut v, "");
        assert!(v.errors.is_empty(), "{:?}", v.errors);
    }
}
