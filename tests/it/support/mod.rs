//! What the integration tests share: the binary under test, the repository's root and its
//! shipped files, the turns of the real-process tests, the test key, and skipping.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex};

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

/// How the tests that start daemons (or other real-time processes: Prometheus, Chromium, a
/// peer) share the machine. All the tests are one binary whose test threads run side by side,
/// and two real-time loops at once load the 2-core machine for each other; so every such test
/// takes one of two turns, and nothing else:
///
/// - [`serial`]: alone among them. For the tests that load the machine themselves (floods,
///   Prometheus, a browser, the 1 kHz loops of `cstrctl hil` at ×100) or whose checks are
///   nearest to timing (the watchdog's pings).
/// - [`beside`]: beside at most one other `beside` test, never beside a `serial` one. For a
///   pair of daemons at `HIL_TIME_SCALE` (a tick every 4 ms, a few per cent of a core) or
///   idle ones, whose assertions are outcomes with bounds a host stall cannot break (counts
///   that a stall can only add to, medians of the plant's temperature). Such a test sees no
///   more load beside another than beside an in-process test on the other test thread, which
///   takes a whole core and needs no turn, or beside `stress-ng --cpu 2` on CI.
///
/// A new test that starts a daemon takes one of them; `serial` when in doubt.
pub fn serial() -> Turn {
    Turn::take(true)
}

/// See [`serial`].
pub fn beside() -> Turn {
    Turn::take(false)
}

/// At most this many `beside` tests at once.
const BESIDE: usize = 2;

#[derive(Debug)]
struct Turns {
    serial: bool,
    beside: usize,
    /// `serial` tests waiting: no new `beside` turn starts before them.
    waiting: usize,
}

static TURNS: Mutex<Turns> = Mutex::new(Turns { serial: false, beside: 0, waiting: 0 });
static TURN_FREED: Condvar = Condvar::new();

/// A test's turn among the real-process tests ([`serial`], [`beside`]), until dropped.
#[derive(Debug)]
#[must_use = "the turn ends when this is dropped"]
pub struct Turn {
    serial: bool,
}

impl Turn {
    fn take(serial: bool) -> Turn {
        // A controller started without `control_socket.path` serves its control socket in
        // $RUNTIME_DIRECTORY, as under its unit: run from a unit's environment, a test's
        // controller would take the installation's path.
        assert!(
            std::env::var_os("RUNTIME_DIRECTORY").is_none(),
            "RUNTIME_DIRECTORY is set: the daemons these tests start would serve their control \
             sockets there (a running installation's path); run the tests without it"
        );
        let mut t = TURNS.lock().unwrap_or_else(|e| e.into_inner());
        if serial {
            t.waiting += 1;
            while t.serial || t.beside > 0 {
                t = TURN_FREED.wait(t).unwrap_or_else(|e| e.into_inner());
            }
            t.waiting -= 1;
            t.serial = true;
        } else {
            while t.serial || t.waiting > 0 || t.beside >= BESIDE {
                t = TURN_FREED.wait(t).unwrap_or_else(|e| e.into_inner());
            }
            t.beside += 1;
        }
        Turn { serial }
    }
}

impl Drop for Turn {
    fn drop(&mut self) {
        let mut t = TURNS.lock().unwrap_or_else(|e| e.into_inner());
        if self.serial {
            t.serial = false;
        } else {
            t.beside -= 1;
        }
        TURN_FREED.notify_all();
    }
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
         see tests/README.md, \"What the tests need and take\")\n"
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

/// T^d of the paper's CSTR, K (docs/MODEL.md, "Steady states").
pub const T_DESIRED_K: f64 = 460.91;

/// Plant seconds per wall second of the real-process loop tests. What a loaded host does to a
/// loop is in wall time (late wakeups, stalls) and the plant sees it times the scale: at ×100
/// (`cstrctl hil`'s default) a 100 ms stall holds the last U for 10 s of plant time, an upset
/// the loop is right to be slow to correct. At ×25 it is 2.5 s, near the law's own 1 s dwell,
/// so what these tests assert — the loop reaches and holds T^d, recovers after a fault —
/// holds on a busy machine too (docs/PERFORMANCE.md, "The tests under load"). How well a loop
/// controls at ×100 on a busy host is a run's summary (`cstrctl hil`), not a test.
pub const HIL_TIME_SCALE: f64 = 25.0;

/// A bound of tests/data/hil-reference.json (its `value`; the file says where each comes from).
pub fn hil_bound(name: &str) -> f64 {
    repo_json("tests/data/hil-reference.json")[name]["value"]
        .as_f64()
        .unwrap_or_else(|| panic!("hil-reference.json: no {name}"))
}

/// The largest median |T − T^d| of a loop that holds the set point, K (hil-reference.json).
pub fn held_k() -> f64 {
    hil_bound("controlled_final_error_max_k")
}

/// (plant time s, true temperature K) of a plant record (`record_path`).
pub fn plant_temperatures(path: &Path) -> Vec<(f64, f64)> {
    cstrctl::runtime::plant::read_record(path)
        .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()))
        .iter()
        .map(|r| (r.t_s, r.temperature_k))
        .collect()
}

/// The median of |T − T^d| over the points in plant time [from_s, to_s), and how many there
/// were (infinite for none). A median, not a mean: the claim is that the loop holds the set
/// point, and one host stall in the window (an upset the loop then corrects) does not move it.
pub fn median_error_k(points: &[(f64, f64)], from_s: f64, to_s: f64) -> (f64, usize) {
    let mut e: Vec<f64> = points
        .iter()
        .filter(|(t, _)| (from_s..to_s).contains(t))
        .map(|(_, x)| (x - T_DESIRED_K).abs())
        .collect();
    e.sort_by(f64::total_cmp);
    (e.get(e.len() / 2).copied().unwrap_or(f64::INFINITY), e.len())
}

/// Mean temperature per `width_s` of plant time, for a failure's message.
pub fn window_means(points: &[(f64, f64)], width_s: f64) -> Vec<String> {
    let end = points.last().map_or(0.0, |p| p.0);
    let n = (end / width_s).ceil() as usize;
    (0..n)
        .map(|w| {
            let v: Vec<f64> = points
                .iter()
                .filter(|(t, _)| *t >= w as f64 * width_s && *t < (w + 1) as f64 * width_s)
                .map(|(_, x)| *x)
                .collect();
            format!("{:.2}", v.iter().sum::<f64>() / v.len().max(1) as f64)
        })
        .collect()
}

/// Fail with `msg`, keeping `dir` (logs, records, recordings) to look at.
pub fn fail_keeping(dir: tempfile::TempDir, msg: &str) -> ! {
    let kept = dir.keep();
    panic!("{msg}; outputs kept in {}", kept.display());
}

fn svg_attr(el: &str, name: &str) -> Option<String> {
    let at = el.find(&format!(" {name}=\""))? + name.len() + 3;
    Some(el[at..].split('"').next()?.to_string())
}

/// The (x, width) of each `<rect>` of `fill` in an SVG figure: a shaded band of
/// `cstrctl::offline::plot` (manual "#56B4E9", fail-safe "#E69F00") or its legend swatch.
pub fn svg_rects(svg: &str, fill: &str) -> Vec<(f64, f64)> {
    svg.split("<rect")
        .skip(1)
        .filter(|el| svg_attr(el, "fill").as_deref() == Some(fill))
        .filter_map(|el| {
            Some((svg_attr(el, "x")?.parse().ok()?, svg_attr(el, "width")?.parse().ok()?))
        })
        .collect()
}

/// The figure has a vertical dash of a set point (black, 2 px wide: no other line is): a set
/// point drawn as a step.
pub fn svg_has_vertical_set_point_dash(svg: &str) -> bool {
    svg.split("<polyline").skip(1).any(|el| {
        if svg_attr(el, "stroke").as_deref() != Some("#000000")
            || svg_attr(el, "stroke-width").as_deref() != Some("2")
        {
            return false;
        }
        let pts: Vec<(i64, i64)> = svg_attr(el, "points")
            .unwrap_or_default()
            .split_whitespace()
            .filter_map(|p| {
                let (x, y) = p.split_once(',')?;
                Some((x.parse().ok()?, y.parse().ok()?))
            })
            .collect();
        pts.len() >= 2
            && pts.iter().all(|p| p.0 == pts[0].0)
            && pts.iter().any(|p| (p.1 - pts[0].1).abs() >= 3)
    })
}

/// A daemon (`cstrctl controller` / `cstrctl plant`) started on an inherited socket, killed if
/// the test panics before it stops it.
#[derive(Debug)]
pub struct Daemon(pub std::process::Child);

impl Daemon {
    /// `cstrctl WHAT --config CONFIG` with `fd` as its fd 3, its output into `log`.
    pub fn start(what: &str, config: &Path, fd: &std::os::fd::OwnedFd, log: &Path) -> Daemon {
        let args = [what, "--config", config.to_str().unwrap()];
        Daemon(cstrctl::hil::spawn_with_fd(Path::new(EXE), &args, fd, log).unwrap())
    }

    /// Whether it still runs.
    pub fn running(&mut self) -> bool {
        matches!(self.0.try_wait(), Ok(None))
    }

    /// SIGTERM, and wait for it (10 s at the most).
    pub fn stop(mut self) {
        cstrctl::hil::terminate(&mut self.0, std::time::Duration::from_secs(10)).unwrap();
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if self.running() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Write `v` to `p` as JSON; `p`.
pub fn write_json(p: &Path, v: &serde_json::Value) -> PathBuf {
    std::fs::write(p, serde_json::to_string_pretty(v).unwrap()).unwrap();
    p.to_path_buf()
}
