//! The integration tests, as one test binary (ripgrep's `tests/` is the model): one build and
//! link instead of one per file, and one place (`support`) for what the files share.
//!
//! `cargo test --release --test it hil::` runs one module's tests, `--test it -- --list`
//! names them all. The fast tier is the default; the full tier's tests are
//! `#[ignore = "full tier: …"]` and run with `-- --include-ignored` (tests/README.md: what
//! goes where, and why `#[ignore]` rather than test groups or a second binary).

// Counts allocations per thread (`cstrctl::runtime::alloc_count`), so the tests that count
// their own thread's allocations (no_alloc, closed_loop, law) are not disturbed by the tests
// that run beside them on the harness's other threads.
#[global_allocator]
static ALLOC: cstrctl::runtime::alloc_count::CountingAllocator =
    cstrctl::runtime::alloc_count::CountingAllocator;

mod support;

mod actuator;
mod adversarial_config;
mod adversarial_core;
mod adversarial_filter;
mod alarms;
mod closed_loop;
mod ctl;
mod flood;
mod hardening;
mod hil;
mod hil_estimator;
mod http;
mod input_timing;
mod install;
mod law;
mod layers;
mod limits;
mod messages;
mod metrics;
mod model_doc;
mod newcomer;
mod no_alloc;
mod operating;
mod outputs;
mod paper;
mod peer;
mod protocol_v2;
mod recorder;
mod recorder_hil;
mod robust;
mod safety;
mod service;
mod systemd_units;
mod trend_page;
mod tuned;
