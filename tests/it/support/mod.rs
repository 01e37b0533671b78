//! What the integration tests share: the binary under test, the repository's root and its
//! shipped files, the serial lock of the real-process tests, the test key, and skipping.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};

use serde_json::Value;

/// The `cstrctl` binary this test build goes with.
pub const EXE: &str = env!("CARGO_BIN_EXE_cstrctl");

/// The repository's root (the checkout or CI's copy of it).
pub fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A file of the repository, by its path from the root (`config/controller.json`).
pub fn repo_file(rel: &str) -> PathBuf {
    repo().join(rel)
}

/// A JSON file of the repository, parsed.
pub fn repo_json(rel: &str) -> Value {
    let p = repo_file(rel);
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The shipped controller config (`config/controller.json`).
pub fn shipped_controller() -> Value {
    repo_json("config/controller.json")
}

/// The `filter` section of the shipped controller config: what a service runs.
pub fn shipped_filter() -> Value {
    shipped_controller()["filter"].clone()
}

/// The one lock of every test that starts daemons or other real-time processes. All the
/// tests are one binary whose test threads run side by side: two real-time loops at once
/// would load the 2-core machine for each other. (Outcomes, not timings, are asserted, and
/// with bounds a host stall cannot break; the lock keeps the machine's load what the tests'
/// figures were made with, and the runs' outputs comparable.)
pub fn serial() -> MutexGuard<'static, ()> {
    static SERIAL: Mutex<()> = Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The HMAC key of the tests, as the 64 hex digits of a key file.
pub const KEY_HEX: &str = "8f1e0c3a5b7d9e2f4a6c8e0b2d4f6a8c1e3b5d7f9a2c4e6b8d0f2a4c6e8b0d2f";

/// The raw 32 bytes of [`KEY_HEX`].
pub fn key_bytes() -> Vec<u8> {
    (0..KEY_HEX.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&KEY_HEX[i..i + 2], 16).unwrap())
        .collect()
}

/// [`KEY_HEX`] as the protocol's key.
pub fn key() -> cstrctl::core::protocol::Key {
    cstrctl::core::protocol::Key::from_file_contents(KEY_HEX.as_bytes()).unwrap()
}

/// True on CI: `CI` is set to anything but an empty string, `0` or `false` (GitHub Actions,
/// GitLab and `.ci/run` set `CI=true`).
pub fn on_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| !matches!(v.trim(), "" | "0" | "false"))
}

/// A test that cannot run here: on CI it fails with `reason`; elsewhere it says so loudly on
/// stderr and the caller returns (the test then passes without having checked anything).
#[must_use = "return from the test when this gives true"]
pub fn cannot_run(test: &str, reason: &str) -> bool {
    assert!(!on_ci(), "{test}: cannot run on CI (CI is set, so this is a failure): {reason}");
    eprintln!(
        "\n*** SKIPPED {test}: {reason}\n*** (this test is never skipped when CI is set; \
         see README, \"What the tests need\")\n"
    );
    true
}

/// The repository's own journald harness (see the script's header).
pub fn with_journald() -> PathBuf {
    repo_file("tests/it/support/with-journald")
}

/// The filter set-ups the adversarial core and filter suites run: both forms, and k estimated with a full P(0).
pub fn core_filter_specs() -> Vec<cstrctl::core::config::FilterSpec> {
    use cstrctl::core::config::{FilterSpec, P0Spec};
    use cstrctl::core::filter::FilterForm;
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

/// The CSTR of the default physical parameters (the paper's).
pub fn model() -> cstrctl::core::model::cstr::Cstr {
    cstrctl::core::model::cstr::CstrPhysical::default().groups()
}
