//! Checks the systemd units in `systemd/` with systemd's own tools:
//!
//! * `systemd-analyze verify` must accept every unit with no output at all on stderr (no
//!   warning, not even one about an ignored line);
//! * `systemd-analyze security --offline=true` must rate every unit at most 2.0 ("OK" or
//!   "SAFE").
//!
//! plus a few settings that the tools cannot judge but the daemon depends on (the controller may
//! use SCHED_FIFO, the plant may not, and so on).
//!
//! `verify` checks that the `ExecStart=` binary exists, and `/usr/local/bin/cstrctl` is not
//! installed on a build machine. So each test copies the units into a scratch directory under
//! `CARGO_TARGET_TMPDIR` with `ExecStart=` pointing at this crate's own `cstrctl` binary
//! (`CARGO_BIN_EXE_cstrctl`), and analyses the copies. The templates are analysed as the
//! instance `@r1`: both tools find `NAME@.service` next to the requested `NAME@r1.service` and
//! expand `%i` to `r1`.
//!
//! The tests need `systemd-analyze` (Debian/Ubuntu package `systemd`; systemd does not have to
//! be running). Without it they fail and say so: they never skip. Set `SYSTEMD_ANALYZE` to use
//! a binary that is not `systemd-analyze` on `PATH`. Run with `--nocapture` to see each unit's
//! exposure score.

use std::fmt::Write as _;
use std::fs;
use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Where the units are installed to, and where `ExecStart=` must point.
const INSTALLED_BINARY: &str = "/usr/local/bin/cstrctl";

/// The highest acceptable "Overall exposure level" (systemd calls 1.0 < x <= 2.0 "OK").
const MAX_EXPOSURE: f64 = 2.0;

/// `--threshold=` takes the exposure level times ten.
const THRESHOLD: &str = "--threshold=20";

/// Instance name used to check the templates.
const INSTANCE: &str = "r1";

/// One unit file of `systemd/`.
#[derive(Debug, Clone, Copy)]
struct Unit {
    /// File name in `systemd/`.
    file: &'static str,
    /// The `cstrctl` subcommand it runs.
    subcommand: &'static str,
    /// The `--config` argument, `%i` not expanded.
    config: &'static str,
    /// The `LoadCredential=` line's value, `%i` not expanded.
    credential: &'static str,
    /// `StateDirectory=`, also the working directory (relative paths in the config land there).
    state: &'static str,
    /// `RuntimeDirectory=`, where a controller serves its control socket (None: a plant).
    runtime: Option<&'static str>,
}

impl Unit {
    fn is_template(self) -> bool {
        self.file.contains("@.")
    }

    fn is_controller(self) -> bool {
        self.subcommand == "controller"
    }

    /// The unit name to analyse: the file name, or an instance of the template.
    fn name(self) -> String {
        if self.is_template() {
            self.file.replace("@.", &format!("@{INSTANCE}."))
        } else {
            self.file.to_owned()
        }
    }
}

const UNITS: [Unit; 4] = [
    Unit {
        file: "cstrctl-controller.service",
        subcommand: "controller",
        config: "/etc/cstrctl/controller.json",
        credential: "cstrctl.key:/etc/cstrctl/cstrctl.key",
        state: "cstrctl",
        runtime: Some("cstrctl-controller"),
    },
    Unit {
        file: "cstrctl-plant.service",
        subcommand: "plant",
        config: "/etc/cstrctl/plant.json",
        credential: "cstrctl.key:/etc/cstrctl/cstrctl.key",
        state: "cstrctl-plant",
        runtime: None,
    },
    Unit {
        file: "cstrctl-controller@.service",
        subcommand: "controller",
        config: "/etc/cstrctl/%i.json",
        credential: "cstrctl.key:/etc/cstrctl/%i.key",
        state: "cstrctl-%i",
        runtime: Some("cstrctl-controller@%i"),
    },
    Unit {
        file: "cstrctl-plant@.service",
        subcommand: "plant",
        config: "/etc/cstrctl/plant-%i.json",
        credential: "cstrctl.key:/etc/cstrctl/%i.key",
        state: "cstrctl-plant-%i",
        runtime: None,
    },
];

fn units_dir() -> PathBuf {
    crate::support::repo().join("systemd")
}

fn read_unit(unit: Unit) -> String {
    let path = units_dir().join(unit.file);
    fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

/// The `systemd-analyze` to run: `$SYSTEMD_ANALYZE`, or `systemd-analyze` from `PATH`.
fn analyze_program() -> String {
    std::env::var("SYSTEMD_ANALYZE").unwrap_or_else(|_| "systemd-analyze".to_owned())
}

/// A `systemd-analyze` command with an environment that cannot change its output: no colours,
/// no pager, the default log level, no inherited unit search path.
fn analyze() -> Command {
    let mut cmd = Command::new(analyze_program());
    cmd.env("SYSTEMD_COLORS", "0")
        .env("SYSTEMD_PAGER", "")
        .env("SYSTEMD_LOG_LEVEL", "info")
        .env_remove("SYSTEMD_UNIT_PATH");
    cmd
}

/// Runs `cmd`, failing the test with a clear message if `systemd-analyze` is missing.
fn run(cmd: &mut Command) -> Output {
    match cmd.output() {
        Ok(out) => out,
        Err(e) if e.kind() == ErrorKind::NotFound => panic!(
            "`{}` not found: these tests need systemd-analyze (Debian/Ubuntu: apt-get install \
             systemd; systemd need not be running), or SYSTEMD_ANALYZE=/path/to/systemd-analyze. \
             They deliberately fail instead of skipping.",
            analyze_program()
        ),
        Err(e) => panic!("cannot run {cmd:?}: {e}"),
    }
}

/// Quotes `path` as the first word of an `ExecStart=` line: `%` is a specifier and must be
/// doubled, and double quotes keep spaces and backslashes literal.
fn exec_quoted(path: &Path) -> String {
    let path = path.to_str().expect("the test binary's path is not UTF-8");
    let escaped = path.replace('\\', "\\\\").replace('"', "\\\"").replace('%', "%%");
    format!("\"{escaped}\"")
}

/// The unit's text with `ExecStart=` pointing at this crate's `cstrctl` instead of the installed
/// one (after checking that it does point at the installed one).
fn with_test_binary(unit: Unit, text: &str) -> String {
    let installed = format!("ExecStart={INSTALLED_BINARY} ");
    let exec_lines = text.lines().filter(|l| l.starts_with("ExecStart=")).count();
    assert_eq!(exec_lines, 1, "{}: expected exactly one ExecStart= line", unit.file);
    let test_binary = Path::new(env!("CARGO_BIN_EXE_cstrctl"));
    let replacement = format!("ExecStart={} ", exec_quoted(test_binary));
    let mut out = String::with_capacity(text.len() + 200);
    for line in text.lines() {
        match line.strip_prefix(&installed) {
            Some(args) => {
                out.push_str(&replacement);
                out.push_str(args);
            }
            None => {
                assert!(
                    !line.starts_with("ExecStart="),
                    "{}: ExecStart= must run {INSTALLED_BINARY}, found `{line}`",
                    unit.file
                );
                out.push_str(line);
            }
        }
        out.push('\n');
    }
    out
}

/// A fresh scratch directory holding copies of all units, `ExecStart=` rewritten. All of them
/// go together so that the controller's `After=cstrctl-plant…` names a unit that exists.
fn scratch_units(test: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("systemd-units-{test}-{}", std::process::id()));
    match fs::remove_dir_all(&dir) {
        Ok(()) => {}
        Err(e) if e.kind() == ErrorKind::NotFound => {}
        Err(e) => panic!("cannot remove {}: {e}", dir.display()),
    }
    fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("cannot create {}: {e}", dir.display()));
    for unit in UNITS {
        let copy = dir.join(unit.file);
        fs::write(&copy, with_test_binary(unit, &read_unit(unit)))
            .unwrap_or_else(|e| panic!("cannot write {}: {e}", copy.display()));
    }
    dir
}

fn show(cmd: &Command) -> String {
    let mut s = cmd.get_program().to_string_lossy().into_owned();
    for arg in cmd.get_args() {
        s.push(' ');
        s.push_str(&arg.to_string_lossy());
    }
    s
}

/// Appends `cmd`'s outcome to `report` if `failed`.
fn note_failure(report: &mut String, failed: bool, what: &str, cmd: &Command, out: &Output) {
    if failed {
        let _ = writeln!(
            report,
            "\n{what}\n  command: {}\n  status: {}\n  stdout:\n{}\n  stderr:\n{}",
            show(cmd),
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
    }
}

/// The score in `security`'s "→ Overall exposure level for NAME: 1.1 OK 🙂" line.
fn exposure(stdout: &str, name: &str) -> Option<f64> {
    let marker = format!("Overall exposure level for {name}:");
    let line = stdout.lines().find(|l| l.contains(&marker))?;
    let (_, rest) = line.split_once(&marker)?;
    rest.split_whitespace().next()?.parse().ok()
}

#[test]
fn systemd_analyze_verify_accepts_every_unit_without_warnings() {
    let dir = scratch_units("verify");
    let mut report = String::new();
    for unit in UNITS {
        let name = unit.name();
        let mut cmd = analyze();
        cmd.args(["verify", "--recursive-errors=no"]).arg(dir.join(&name));
        let out = run(&mut cmd);
        let failed = !out.status.success() || !out.stderr.is_empty();
        eprintln!("{name}: verify {}", if failed { "FAILED" } else { "clean" });
        note_failure(&mut report, failed, &format!("{name}: verify is not clean"), &cmd, &out);
    }
    assert!(report.is_empty(), "systemd-analyze verify (copies in {}):{report}", dir.display());
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn systemd_analyze_security_rates_every_unit_at_most_2_0() {
    let dir = scratch_units("security");
    let mut report = String::new();
    for unit in UNITS {
        let name = unit.name();
        let mut cmd = analyze();
        cmd.args(["security", "--offline=true", THRESHOLD, "--no-pager"]).arg(dir.join(&name));
        let out = run(&mut cmd);
        let stdout = String::from_utf8_lossy(&out.stdout);
        let score = exposure(&stdout, &name);
        match score {
            Some(score) => eprintln!("{name}: exposure {score:.1} (limit {MAX_EXPOSURE:.1})"),
            None => eprintln!("{name}: no exposure score in the output"),
        }
        let too_exposed = score.is_none_or(|s| s > MAX_EXPOSURE);
        // security --offline also reports unit file problems on stderr; --threshold makes it
        // exit non-zero above the limit.
        let failed = too_exposed || !out.status.success() || !out.stderr.is_empty();
        let what = format!("{name}: exposure {score:?}, more than {MAX_EXPOSURE} or not clean");
        note_failure(&mut report, failed, &what, &cmd, &out);
    }
    assert!(report.is_empty(), "systemd-analyze security (copies in {}):{report}", dir.display());
    let _ = fs::remove_dir_all(&dir);
}

/// Guards the assertion above that `verify`'s stderr is empty: on a unit that is broken on
/// purpose, the same command must complain. (Otherwise an empty stderr would prove nothing.)
#[test]
fn systemd_analyze_verify_reports_a_broken_unit() {
    let dir = scratch_units("verify-broken");
    let broken = dir.join("cstrctl-broken.service");
    let text = with_test_binary(UNITS[0], &read_unit(UNITS[0]))
        .replace("[Service]\n", "[Service]\nNoSuchSetting=yes\n");
    fs::write(&broken, text).unwrap_or_else(|e| panic!("cannot write {}: {e}", broken.display()));
    let mut cmd = analyze();
    cmd.args(["verify", "--recursive-errors=no"]).arg(&broken);
    let out = run(&mut cmd);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("NoSuchSetting"),
        "systemd-analyze verify did not report an unknown setting; stderr: {stderr}"
    );
    let _ = fs::remove_dir_all(&dir);
}

/// The `[Service]` settings of a unit file as (key, value) pairs, in order, comments dropped.
fn service_settings(text: &str) -> Vec<(String, String)> {
    let mut in_service = false;
    let mut settings = Vec::new();
    for line in text.lines().map(str::trim) {
        if line.starts_with('[') {
            in_service = line == "[Service]";
        } else if in_service && !line.is_empty() && !line.starts_with(['#', ';']) {
            let (key, value) = line.split_once('=').unwrap_or((line, ""));
            settings.push((key.trim().to_owned(), value.trim().to_owned()));
        }
    }
    settings
}

/// What systemd-analyze cannot know: the settings the daemon's behaviour depends on.
#[test]
fn units_keep_the_settings_the_daemon_relies_on() {
    let mut problems = Vec::new();
    for unit in UNITS {
        let settings = service_settings(&read_unit(unit));
        let values = |key: &str| -> Vec<&str> {
            settings.iter().filter(|(k, _)| k == key).map(|(_, v)| v.as_str()).collect()
        };
        let mut expect = |ok: bool, what: &str| {
            if !ok {
                problems.push(format!("{}: {what}", unit.file));
            }
        };
        let exec = format!("{INSTALLED_BINARY} {} --config {}", unit.subcommand, unit.config);
        expect(values("ExecStart") == [exec.as_str()], &format!("ExecStart= must be `{exec}`"));
        expect(values("Type") == ["notify"], "Type=notify (the daemon sends READY=1)");
        expect(values("NotifyAccess") == ["main"], "NotifyAccess=main");
        expect(values("DynamicUser") == ["yes"], "DynamicUser=yes");
        expect(values("Restart") == ["on-failure"], "Restart=on-failure");
        // The daemon's native journal entries take their identifier from the environment;
        // SyslogIdentifier= alone reaches only its stdout/stderr.
        let ident = values("SyslogIdentifier");
        let env = format!("CSTRCTL_SYSLOG_IDENTIFIER={}", ident.first().unwrap_or(&"?"));
        expect(ident.len() == 1, "one SyslogIdentifier=");
        expect(values("Environment").contains(&env.as_str()), &format!("Environment={env}"));
        expect(values("LoadCredential") == [unit.credential], "LoadCredential= of the key");
        let state = unit.state;
        expect(values("StateDirectory") == [state], &format!("StateDirectory={state}"));
        let cwd = format!("%S/{state}");
        expect(values("WorkingDirectory") == [cwd.as_str()], &format!("WorkingDirectory={cwd}"));
        // The default that makes the key optional (systemd 252 has no ImportCredential=).
        expect(
            values("SetCredential").iter().any(|v| v.starts_with("cstrctl.key:")),
            "SetCredential=cstrctl.key:… (the default when the key file is missing)",
        );
        let denies_resources = values("SystemCallFilter")
            .iter()
            .any(|v| v.starts_with('~') && v.contains("@resources"));
        let restricts_realtime = values("RestrictRealtime").iter().any(|v| *v != "no");
        if unit.is_controller() {
            // SCHED_FIFO, mlockall and the watchdog.
            expect(!restricts_realtime, "no RestrictRealtime= (it forbids SCHED_FIFO)");
            expect(!denies_resources, "must not deny @resources (sched_setscheduler)");
            expect(!values("WatchdogSec").is_empty(), "WatchdogSec= (the daemon pings)");
            let rtprio = values("LimitRTPRIO");
            let rtprio = rtprio.first().and_then(|v| v.parse::<u32>().ok());
            expect(rtprio.is_some_and(|p| p > 0), "LimitRTPRIO= above 0 (SCHED_FIFO unprivileged)");
            expect(values("LimitMEMLOCK") == ["infinity"], "LimitMEMLOCK=infinity (mlockall)");
        } else {
            expect(values("RestrictRealtime") == ["yes"], "RestrictRealtime=yes");
            expect(denies_resources, "SystemCallFilter= denying @resources");
        }
    }
    assert!(problems.is_empty(), "unit settings:\n  {}", problems.join("\n  "));
}

/// The flight recorder is on under the controller units, in their state directory: the
/// shipped configs they run (installed as `/etc/cstrctl/controller.json` and, for the
/// template, `/etc/cstrctl/INSTANCE.json`; systemd/README.md) enable it with a relative
/// directory, and the working directory is the state directory (checked above).
#[test]
fn the_controller_units_record_into_their_state_directory() {
    let root = crate::support::repo();
    for (unit, shipped) in
        [(UNITS[0], "config/controller.json"), (UNITS[2], "config/reactor2.json")]
    {
        let settings = service_settings(&read_unit(unit));
        let cwd = settings.iter().find(|(k, _)| k == "WorkingDirectory").map(|(_, v)| v.clone());
        assert_eq!(cwd, Some(format!("%S/{}", unit.state)), "{}", unit.file);
        let cfg = cstrctl::runtime::controller::ControllerSetup::load(&root.join(shipped))
            .unwrap()
            .into_config();
        assert!(cfg.recorder.enabled, "{shipped}: recorder.enabled");
        assert!(
            cfg.recorder.dir.is_relative(),
            "{shipped}: recorder.dir must be relative (into the state directory)"
        );
    }
}

/// The controllers serve their control socket in their own runtime directory, closed to
/// others (0750), where `cstrctl ctl` (and `--instance NAME`) looks for it; the shipped
/// configs leave `control_socket.path` unset, so the daemon takes `$RUNTIME_DIRECTORY`.
#[test]
fn the_controller_units_serve_the_control_socket_where_the_client_looks() {
    use cstrctl::runtime::controller::ctl;
    let root = crate::support::repo();
    for (unit, shipped) in
        [(UNITS[0], "config/controller.json"), (UNITS[2], "config/reactor2.json")]
    {
        let settings = service_settings(&read_unit(unit));
        let values = |key: &str| -> Vec<String> {
            settings.iter().filter(|(k, _)| k == key).map(|(_, v)| v.clone()).collect()
        };
        let rd = unit.runtime.unwrap();
        assert_eq!(values("RuntimeDirectory"), [rd], "{}", unit.file);
        assert_eq!(values("RuntimeDirectoryMode"), ["0750"], "{}", unit.file);
        let instance = unit.is_template().then_some(INSTANCE);
        let expanded = rd.replace("%i", INSTANCE);
        assert_eq!(
            ctl::unit_runtime_dir(instance),
            Path::new("/run").join(expanded),
            "{}: the client's default path",
            unit.file
        );
        let cfg = cstrctl::runtime::controller::ControllerSetup::load(&root.join(shipped))
            .unwrap()
            .into_config();
        assert!(cfg.control_socket.enabled && cfg.control_socket.path.is_none(), "{shipped}");
    }
    for unit in [UNITS[1], UNITS[3]] {
        let settings = service_settings(&read_unit(unit));
        assert!(!settings.iter().any(|(k, _)| k == "RuntimeDirectory"), "{}", unit.file);
    }
}
