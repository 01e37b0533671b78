//! Helpers shared by the integration tests (`mod support;`).

#![allow(dead_code)]

use std::path::PathBuf;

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
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/support/with-journald")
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
