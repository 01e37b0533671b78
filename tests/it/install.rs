//! The install sections of docs/INSTALL.md and systemd/README.md, run as written as far as a machine
//! without systemd as PID 1 allows.
//!
//! Each block marked `<!-- install: … tests/it/install.rs -->` is taken line by line:
//!
//! * `install …` runs as written (through `sh`, from the repository root), except that each
//!   absolute path under `/etc/` or `/usr/` is moved into a fresh temporary root, and
//!   `target/release/cstrctl` is the binary this test was built with (it is the same file when
//!   `CARGO_TARGET_DIR` is not set).
//! * `cargo build --release` is what built this test (`cargo test --release`).
//! * `systemctl enable --now UNIT…` becomes `systemctl --root=ROOT enable UNIT…`, which checks
//!   that the units and their templates are installed and enables them; `--now` (starting
//!   them) and `systemctl daemon-reload` need a running systemd and are left out.
//! * Any other command in a marked block fails the test: it would go unchecked.
//!
//! Then, for every enabled unit: the installed unit is the repository's, the binary and the
//! config its `ExecStart=` names (with `%i` expanded) exist in the root, `cstrctl check-config`
//! accepts the config, `systemd-analyze security --offline=true` rates the installed unit at
//! most 2.0, and the reactors do not collide: every daemon binds its own address, each
//! controller's plant is its own plant simulator (and the other way round), and no two units
//! share a state directory.
//!
//! Needs `systemctl` and `systemd-analyze` (Debian/Ubuntu package `systemd`; systemd need not
//! be running). Without them the test fails and says so: it never skips.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::os::unix::fs::PermissionsExt as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::support::{EXE, repo};
use serde_json::Value;

const MARKER: &str = "<!-- install:";

/// The lines of the marked ```sh blocks of `doc`, comments and blank lines dropped.
fn install_lines(doc: &str) -> Vec<String> {
    let text = fs::read_to_string(repo().join(doc)).unwrap();
    let mut lines = Vec::new();
    let mut blocks = 0;
    let mut it = text.lines();
    while let Some(line) = it.next() {
        if !line.trim_start().starts_with(MARKER) {
            continue;
        }
        let fence = it.next().unwrap_or_default();
        assert_eq!(fence.trim(), "```sh", "{doc}: the marker must be followed by a ```sh block");
        blocks += 1;
        for l in it.by_ref() {
            if l.trim() == "```" {
                break;
            }
            let cmd = l.split(" #").next().unwrap().trim();
            if !cmd.is_empty() && !cmd.starts_with('#') {
                lines.push(cmd.to_owned());
            }
        }
    }
    assert!(blocks > 0, "{doc}: no install block marked with {MARKER}");
    lines
}

fn run(cmd: &mut Command) -> Output {
    let shown = format!("{cmd:?}");
    let out = cmd.output().unwrap_or_else(|e| {
        panic!(
            "cannot run {shown}: {e}. This test needs systemctl and systemd-analyze (Debian/Ubuntu: \
             apt-get install systemd; systemd need not be running). It fails instead of skipping."
        )
    });
    assert!(
        out.status.success(),
        "{shown}: {}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `word` with an absolute path under /etc or /usr moved into `root`.
fn rooted(word: &str, root: &Path) -> String {
    if word.starts_with("/etc/") || word.starts_with("/usr/") {
        format!("{}{word}", root.display())
    } else if word == "target/release/cstrctl" {
        EXE.to_owned()
    } else {
        word.to_owned()
    }
}

/// Runs the install lines of `doc` into `root`; returns the units enabled.
fn run_install(doc: &str, root: &Path) -> Vec<String> {
    let mut enabled = Vec::new();
    for line in install_lines(doc) {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["cargo", "build", "--release"] => {
                assert!(
                    Path::new(EXE).parent().is_some_and(|d| d.ends_with("release")),
                    "{doc}: `{line}`: this test must run from a release build ({EXE})"
                );
            }
            ["install", ..] => {
                let cmd: Vec<String> = words.iter().map(|w| rooted(w, root)).collect();
                run(Command::new("sh").arg("-c").arg(cmd.join(" ")).current_dir(repo()));
            }
            ["systemctl", "daemon-reload"] => {}
            ["systemctl", "enable", "--now", units @ ..] if !units.is_empty() => {
                run(Command::new("systemctl")
                    .arg(format!("--root={}", root.display()))
                    .arg("enable")
                    .args(units));
                enabled.extend(units.iter().map(|u| u.to_string()));
            }
            _ => panic!("{doc}: `{line}` is not a command this test knows how to check"),
        }
    }
    enabled
}

/// One enabled unit, as installed.
#[derive(Debug)]
struct Installed {
    unit: String,
    subcommand: String,
    instance: String,
    listen: String,
    peer: String,
    state: String,
    /// The HTTP endpoint's address (config `http.listen`; None: off) and its `reactor` label.
    http: Option<String>,
    reactor: String,
}

/// The settings `key=` of the `[Service]` section, `%i` expanded.
fn settings(text: &str, key: &str, instance: &str) -> Vec<String> {
    text.lines()
        .filter_map(|l| l.trim().strip_prefix(key)?.strip_prefix('='))
        .map(|v| v.replace("%i", instance))
        .collect()
}

fn inspect(doc: &str, root: &Path, unit: &str) -> Installed {
    let name = if unit.ends_with(".service") { unit.to_owned() } else { format!("{unit}.service") };
    let (file, instance) = match name.split_once('@') {
        Some((base, rest)) => {
            (format!("{base}@.service"), rest.trim_end_matches(".service").to_owned())
        }
        None => (name.clone(), String::new()),
    };
    let installed = root.join("etc/systemd/system").join(&file);
    let text = fs::read_to_string(&installed)
        .unwrap_or_else(|e| panic!("{doc}: {unit}: {} not installed: {e}", installed.display()));
    let original = fs::read_to_string(repo().join("systemd").join(&file)).unwrap();
    assert_eq!(text, original, "{doc}: {unit}: the installed {file} is not systemd/{file}");
    let exec = settings(&text, "ExecStart", &instance);
    let [exec] = exec.as_slice() else { panic!("{doc}: {unit}: not one ExecStart=: {exec:?}") };
    let words: Vec<&str> = exec.split_whitespace().collect();
    let [binary, subcommand, "--config", config] = words.as_slice() else {
        panic!("{doc}: {unit}: ExecStart= is not `BINARY SUBCOMMAND --config FILE`: {exec}")
    };
    let binary = PathBuf::from(rooted(binary, root));
    let meta = fs::metadata(&binary)
        .unwrap_or_else(|e| panic!("{doc}: {unit}: {} not installed: {e}", binary.display()));
    assert!(meta.permissions().mode() & 0o111 != 0, "{doc}: {unit}: binary not executable");
    let config = rooted(config, root);
    assert!(Path::new(&config).is_file(), "{doc}: {unit}: ExecStart= reads {config}: no such file");
    let out = run(Command::new(EXE).args(["check-config", "--kind", subcommand, &config]));
    let effective: Value = serde_json::from_slice(&out.stdout).unwrap();
    let peer_field = if *subcommand == "controller" { "plant" } else { "controller" };
    let state = settings(&text, "StateDirectory", &instance);
    let [state] = state.as_slice() else { panic!("{doc}: {unit}: not one StateDirectory=") };
    // The installed unit, with its installed template, as systemd would read it.
    let out = run(Command::new("systemd-analyze")
        .env("SYSTEMD_COLORS", "0")
        .args(["security", "--offline=true", "--threshold=20", "--no-pager"])
        .arg(format!("--root={}", root.display()))
        .arg(root.join("etc/systemd/system").join(&name)));
    assert!(String::from_utf8_lossy(&out.stdout).contains("Overall exposure level"), "{doc}");
    Installed {
        unit: name,
        subcommand: subcommand.to_string(),
        instance,
        listen: effective["listen"].as_str().unwrap().to_owned(),
        peer: effective[peer_field].as_str().unwrap().to_owned(),
        state: state.clone(),
        http: effective["http"]["listen"].as_str().map(str::to_owned),
        reactor: effective["http"]["reactor"].as_str().unwrap().to_owned(),
    }
}

/// Runs `doc`'s install section; checks what it installed; returns the number of reactors.
fn check_install_section(doc: &str) -> usize {
    let root = tempfile::tempdir().unwrap();
    // What a Debian 12 machine with systemd already has.
    for d in ["usr/local/bin", "etc/systemd/system"] {
        fs::create_dir_all(root.path().join(d)).unwrap();
    }
    let enabled = run_install(doc, root.path());
    assert!(!enabled.is_empty(), "{doc}: the install section enables no unit");
    let units: Vec<Installed> = enabled.iter().map(|u| inspect(doc, root.path(), u)).collect();
    for u in &units {
        eprintln!(
            "{doc}: {} ({} {:?}) listens on {}, peer {}, state /var/lib/{}",
            u.unit, u.subcommand, u.instance, u.listen, u.peer, u.state
        );
    }
    reactors(&units).unwrap_or_else(|e| panic!("{doc}: {e}\n{units:#?}"))
}

/// The reactors the units make, if they do not collide: every daemon binds its own address,
/// no two units share a state directory, and each instance is a controller and its plant
/// simulator pointing at each other.
fn reactors(units: &[Installed]) -> Result<usize, String> {
    let listens: BTreeSet<&str> = units.iter().map(|u| u.listen.as_str()).collect();
    if listens.len() != units.len() {
        return Err("two daemons bind one address".into());
    }
    let http: Vec<&str> = units.iter().filter_map(|u| u.http.as_deref()).collect();
    if http.iter().collect::<BTreeSet<_>>().len() != http.len() {
        return Err("two daemons serve HTTP on one address".into());
    }
    let states: BTreeSet<&str> = units.iter().map(|u| u.state.as_str()).collect();
    if states.len() != units.len() {
        return Err("two units share a state directory".into());
    }
    let mut pairs: BTreeMap<&str, (Option<&Installed>, Option<&Installed>)> = BTreeMap::new();
    for u in units {
        let r = pairs.entry(u.instance.as_str()).or_default();
        if u.subcommand == "controller" {
            r.0 = Some(u);
        } else {
            r.1 = Some(u);
        }
    }
    for (instance, pair) in &pairs {
        let (Some(c), Some(p)) = pair else {
            return Err(format!("reactor {instance:?} lacks its controller or its plant"));
        };
        if c.peer != p.listen || p.peer != c.listen {
            return Err(format!("{} and {} do not point at each other", c.unit, p.unit));
        }
        if c.reactor != p.reactor {
            return Err(format!("{} and {} label their metrics apart", c.unit, p.unit));
        }
    }
    let labels: BTreeSet<&str> =
        pairs.values().filter_map(|p| p.0).map(|c| c.reactor.as_str()).collect();
    if labels.len() != pairs.len() {
        return Err("two reactors' metrics carry one `reactor` label".into());
    }
    Ok(pairs.len())
}

#[test]
fn the_install_docs_section_installs_a_reactor_that_works_as_written() {
    assert!(check_install_section("docs/INSTALL.md") >= 1);
}

#[test]
fn the_systemd_readme_install_section_installs_two_reactors_that_do_not_collide() {
    let n = check_install_section("systemd/README.md");
    assert!(n >= 2, "systemd/README.md installs {n} reactor(s); it promises a second one");
}

/// The checks above can fail: the old README's second controller, on a copy of the first
/// one's config, and without a plant, is refused.
#[test]
fn a_second_controller_on_a_copy_of_the_first_config_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let r = root.path();
    for d in ["etc/cstrctl", "etc/systemd/system", "usr/local/bin"] {
        fs::create_dir_all(r.join(d)).unwrap();
    }
    fs::copy(EXE, r.join("usr/local/bin/cstrctl")).unwrap();
    for f in ["cstrctl-controller.service", "cstrctl-controller@.service", "cstrctl-plant.service"]
    {
        fs::copy(repo().join("systemd").join(f), r.join("etc/systemd/system").join(f)).unwrap();
    }
    for (from, to) in [("controller", "controller"), ("controller", "reactor1"), ("plant", "plant")]
    {
        fs::copy(
            repo().join(format!("config/{from}.json")),
            r.join(format!("etc/cstrctl/{to}.json")),
        )
        .unwrap();
    }
    let inspect = |u: &str| inspect("test", r, u);
    let one = [inspect("cstrctl-controller"), inspect("cstrctl-plant")];
    assert_eq!(reactors(&one), Ok(1));
    let [c, p] = one;
    let e = reactors(&[c, p, inspect("cstrctl-controller@reactor1")]).unwrap_err();
    assert!(e.contains("bind one address"), "{e}");
    let e = reactors(&[inspect("cstrctl-controller")]).unwrap_err();
    assert!(e.contains("lacks its controller or its plant"), "{e}");
}
