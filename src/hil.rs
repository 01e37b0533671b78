//! Hardware-in-the-loop: the plant simulator and the controller as two processes on
//! 127.0.0.1, driven by a scenario case, with the same figures as `sim` plus the loop's timing.
//!
//! Ports are chosen without races: this process binds both sockets on port 0 and hands each
//! child its socket as descriptor 3 (`listen: "fd:3"`), so every address is known before
//! either child starts. Each case leaves in `DIR/CASE/` the two generated configs, the plant's
//! record and summary, the controller's stats and telemetry, both logs, and a figure.

use std::os::fd::{AsRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use serde::Serialize;

use crate::core::operator::Request;
use crate::offline::metrics::{self, ControlFigures, Point};
use crate::offline::plot::{Panel, Role, Series, input_panels, write_svg};
use crate::offline::scenario::{CaseConfigs, CaseSpec, Scenario, configs_for};
use crate::runtime::controller::ctl::{self, Reply, WireRequest};
use crate::runtime::controller::stats::Report;
use crate::runtime::net;
use crate::runtime::plant::PlantSummary;
use crate::runtime::stats::Percentiles;

/// Timing figures of a HIL case.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    /// Controller ticks.
    pub ticks: u64,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Missed cycles.
    pub missed_cycles: u64,
    /// Ticks that found no new sample (the controller's `ticks_without_new_sample`).
    pub stale_ticks: u64,
    /// Samples the controller rejected.
    pub samples_rejected: u64,
    /// Duplicate samples seen by the controller.
    pub samples_duplicate: u64,
    /// Late (out-of-order) samples seen by the controller.
    pub samples_late: u64,
    /// Samples the controller accepted.
    pub samples_ok: u64,
    /// Wakeup latency.
    pub wakeup_latency_us: Percentiles,
    /// Execution time.
    pub exec_time_us: Percentiles,
    /// Sample sent → command received, at the plant.
    pub round_trip_us: Percentiles,
    /// The controller's period.
    pub period_us: f64,
}

/// The summary of one HIL case.
#[derive(Debug, Clone, Serialize)]
pub struct HilCase {
    /// Case name.
    pub name: String,
    /// Control mode of the case.
    pub mode: &'static str,
    /// Noise model.
    pub noise: &'static str,
    /// Control figures, from the plant's record.
    #[serde(flatten)]
    pub control: ControlFigures,
    /// The loop's timing.
    pub timing: Timing,
    /// The plant's own summary.
    pub plant: PlantSummary,
    /// The controller's final report.
    pub controller: Report,
    /// The replay of the controller's flight recording (None: not recording).
    pub replay: Option<crate::offline::replay::Check>,
    /// Per accepted set-point change of the operator schedule: the settling time after it, as
    /// `sim` reports it (`metrics::settling_after`), s; None: it never settled before the next.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub setpoint_settling_s: Vec<Option<f64>>,
    /// The scenario's operator commands, as sent through the control socket.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub operator: Vec<SentCommand>,
}

/// An operator command of a case's schedule, sent through the controller's control socket.
#[derive(Debug, Clone, Serialize)]
pub struct SentCommand {
    /// When the schedule says, plant time s.
    pub at_s: f64,
    /// The plant time of the newest sample when it was sent, s.
    pub sent_at_plant_s: f64,
    /// The request, as on the wire.
    pub request: WireRequest,
    /// The controller's reply.
    pub reply: Reply,
}

/// A case's operator schedule: (plant time s, request), in time order, validated
/// (`scenario::schedule`); an error names the bad step.
pub fn operator_schedule(case: &CaseSpec) -> Result<Vec<(f64, Request)>> {
    let steps = crate::offline::scenario::schedule(case).map_err(|errs| {
        let words: Vec<String> = errs.iter().map(|e| e.to_string()).collect();
        anyhow!("case {}: operator schedule: {}", case.name, words.join("; "))
    })?;
    Ok(steps.into_iter().map(|s| (s.at_s, s.request)).collect())
}

/// Send `schedule` through the control socket at `socket` as the plant's time (the newest
/// sample's, from `status`) reaches each entry; until every entry is sent or `stop` is set.
/// A request whose reply is an error is recorded with it; the run goes on.
pub fn send_schedule(
    socket: &Path,
    schedule: &[(f64, Request)],
    stop: &std::sync::atomic::AtomicBool,
) -> Vec<SentCommand> {
    let mut sent = Vec::new();
    let mut next = schedule.iter().peekable();
    let wait = Duration::from_secs(5);
    while next.peek().is_some() && !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let plant_s = ctl::call(socket, &WireRequest::Status, wait)
            .ok()
            .and_then(|r| r.status)
            .and_then(|s| s.plant_time_s);
        while let (Some(t), Some(&&(at_s, req))) = (plant_s, next.peek()) {
            if t < at_s {
                break;
            }
            next.next();
            let request = WireRequest::from(req);
            let reply = ctl::call(socket, &request, wait).unwrap_or_else(|e| Reply {
                ok: false,
                command: Some(request.name().into()),
                error: None,
                message: Some(e.to_string()),
                id: None,
                before: None,
                after: None,
                status: None,
            });
            sent.push(SentCommand { at_s, sent_at_plant_s: t, request, reply });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    sent
}

/// Write 32 random bytes from the OS, hex-encoded (the form an operator pastes from `openssl
/// rand -hex 32`), to a new file readable only by its owner.
pub fn write_random_key(path: &Path) -> Result<()> {
    use rand::TryRngCore;
    use std::fmt::Write as _;
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut key = [0u8; 32];
    rand::rngs::OsRng.try_fill_bytes(&mut key).context("no random bytes from the OS")?;
    let mut hex = String::with_capacity(64);
    for b in key {
        let _ = write!(hex, "{b:02x}");
    }
    key.fill(0);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("cannot create key file {}", path.display()))?;
    f.write_all(hex.as_bytes())?;
    Ok(())
}

/// Spawn `exe ARGS` with `fd` as its descriptor 3 and stderr to `log`.
pub fn spawn_with_fd(exe: &Path, args: &[&str], fd: &OwnedFd, log: &Path) -> Result<Child> {
    spawn_with_fd_env(exe, args, fd, log, &[])
}

/// As [`spawn_with_fd`], with these variables added to the child's environment. The child's
/// `$XDG_RUNTIME_DIR` is `log`'s directory unless `env` names one: a controller without
/// `control_socket.path` serves its socket there (`OUT/CASE/cstrctl/control-PORT.sock`), in
/// the run's directory, not in the user's runtime directory or under the working directory.
pub fn spawn_with_fd_env(
    exe: &Path,
    args: &[&str],
    fd: &OwnedFd,
    log: &Path,
    env: &[(&str, &str)],
) -> Result<Child> {
    let run_dir = log.parent().map(Path::to_path_buf);
    let log =
        std::fs::File::create(log).with_context(|| format!("cannot create {}", log.display()))?;
    let raw = fd.as_raw_fd();
    let mut cmd = Command::new(exe);
    cmd.args(args).stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
    cmd.env_remove("NOTIFY_SOCKET").env_remove("JOURNAL_STREAM");
    if let Some(dir) = run_dir.as_deref().filter(|d| !d.as_os_str().is_empty()) {
        cmd.env("XDG_RUNTIME_DIR", std::path::absolute(dir)?);
    }
    cmd.envs(env.iter().copied());
    // SAFETY: between fork and exec only async-signal-safe calls: dup2 (which clears
    // FD_CLOEXEC on the new descriptor 3) or, when the socket already is 3, fcntl to clear it.
    unsafe {
        cmd.pre_exec(move || {
            let rc = if raw == 3 { libc::fcntl(3, libc::F_SETFD, 0) } else { libc::dup2(raw, 3) };
            if rc < 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn().with_context(|| format!("cannot start {}", exe.display()))
}

/// Send SIGTERM, wait up to `grace`, then SIGKILL.
pub fn terminate(child: &mut Child, grace: Duration) -> Result<std::process::ExitStatus> {
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait()? {
            return Ok(s);
        }
        if t0.elapsed() > grace {
            child.kill()?;
            return Ok(child.wait()?);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Run one case in `dir` with the binary `exe`.
pub fn run_case(exe: &Path, case: &CaseSpec, dir: &Path) -> Result<HilCase> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut cfgs = configs_for(case, dir)?;
    let schedule = operator_schedule(case)?;
    if case.hil.key {
        write_random_key(&dir.join(crate::offline::scenario::KEY_FILE))?;
    }
    let (plant_fd, plant_addr) = net::bind_loopback_inheritable()?;
    let (ctrl_fd, ctrl_addr) = net::bind_loopback_inheritable()?;
    cfgs.plant.controller = ctrl_addr;
    cfgs.controller.plant = plant_addr;
    let socket = dir.join(ctl::SOCKET_NAME);
    cfgs.controller.control_socket.path = Some(socket.clone());
    let plant_path = dir.join("plant.json");
    let ctrl_path = dir.join("controller.json");
    std::fs::write(&plant_path, serde_json::to_string_pretty(&cfgs.plant)? + "\n")?;
    std::fs::write(&ctrl_path, serde_json::to_string_pretty(&cfgs.controller)? + "\n")?;
    cfgs.plant.validate(&plant_path.display().to_string())?;
    cfgs.controller.validate(&ctrl_path.display().to_string())?;
    let ctrl_args = ["controller", "--config", ctrl_path.to_str().ok_or_else(|| anyhow!("path"))?];
    let plant_args = ["plant", "--config", plant_path.to_str().ok_or_else(|| anyhow!("path"))?];
    let mut ctrl = spawn_with_fd(exe, &ctrl_args, &ctrl_fd, &dir.join("controller.log"))?;
    let mut plant = match spawn_with_fd(exe, &plant_args, &plant_fd, &dir.join("plant.log")) {
        Ok(p) => p,
        Err(e) => {
            let _ = terminate(&mut ctrl, Duration::from_secs(5));
            return Err(e);
        }
    };
    drop((plant_fd, ctrl_fd));
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = (!schedule.is_empty()).then(|| {
        let (socket, stop) = (socket.clone(), stop.clone());
        std::thread::spawn(move || send_schedule(&socket, &schedule, &stop))
    });
    let finish_sender = |sender: Option<std::thread::JoinHandle<Vec<SentCommand>>>| {
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        sender.map(|t| t.join().unwrap_or_default()).unwrap_or_default()
    };
    let limit = Duration::from_secs_f64(case.duration_s / case.hil.time_scale + 60.0);
    let t0 = Instant::now();
    let plant_status = loop {
        if let Some(s) = plant.try_wait()? {
            break s;
        }
        if let Some(s) = ctrl.try_wait()? {
            let _ = terminate(&mut plant, Duration::from_secs(5));
            finish_sender(sender);
            bail!(
                "the controller exited early ({s}); see {}",
                dir.join("controller.log").display()
            );
        }
        if t0.elapsed() > limit {
            let _ = terminate(&mut plant, Duration::from_secs(5));
            let _ = terminate(&mut ctrl, Duration::from_secs(5));
            finish_sender(sender);
            bail!("case {} did not finish within {limit:?}", case.name);
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let operator = finish_sender(sender);
    let ctrl_status = terminate(&mut ctrl, Duration::from_secs(10))?;
    if !plant_status.success() {
        bail!("the plant failed ({plant_status}); see {}", dir.join("plant.log").display());
    }
    if !ctrl_status.success() {
        bail!(
            "the controller failed ({ctrl_status}); see {}",
            dir.join("controller.log").display()
        );
    }
    summarize_case(case, &cfgs, dir, operator)
}

/// The plant's record as metric points.
pub fn read_plant_record(
    path: &Path,
    model: &crate::core::model::cstr::Cstr,
) -> Result<Vec<(Point, f64, String)>> {
    let rows = crate::runtime::plant::read_record(path)?;
    Ok(rows
        .iter()
        .map(|r| {
            let x = model.to_state(r.c_mol_cm3, r.temperature_k);
            let p = Point {
                t_s: r.t_s,
                x: [x[0], x[1]],
                temperature_k: r.temperature_k,
                u: r.u_cal_cm2_s_k,
                // The plant's record has no set point: the design point's, moved by
                // `apply_setpoints` where a schedule changed it.
                setpoint_k: model.scales.t_d,
                x_desired: [0.0; 2],
            };
            (p, r.measured_temperature_k, r.plant_mode.as_str().to_string())
        })
        .collect())
}

/// The set-point commands the controller accepted: (plant time sent at s, T^d K, ramp K/min).
fn accepted_setpoints(
    commands: &[SentCommand],
) -> impl Iterator<Item = (f64, f64, Option<f64>)> + '_ {
    commands.iter().filter(|c| c.reply.ok).filter_map(|c| match c.request {
        WireRequest::Setpoint { temperature_k, ramp_k_per_min } => {
            Some((c.sent_at_plant_s, temperature_k, ramp_k_per_min))
        }
        _ => None,
    })
}

/// Give each point of the plant's record the set point in force: the design point until the
/// first accepted `setpoint` command, then each from the plant time it was sent at, ramped by
/// the rule the core follows (`SetpointState`, advanced at each sample). The loop applies a
/// command at its next tick, so the set point here leads the controller's by at most a sample.
pub fn apply_setpoints(
    record: &mut [(Point, f64, String)],
    commands: &[SentCommand],
    model: &crate::core::model::cstr::Cstr,
) {
    use crate::core::operator::{SetpointState, steady_state_at};
    let mut steps = accepted_setpoints(commands)
        .filter_map(|(at_s, t_k, ramp)| Some((at_s, steady_state_at(model, t_k)?, ramp)))
        .peekable();
    let mut sp = SetpointState::design(model);
    for (p, _, _) in record.iter_mut() {
        while let Some((_, target, ramp)) = steps.next_if(|s| s.0 <= p.t_s) {
            sp.aim(target, ramp.unwrap_or(0.0), Some(p.t_s));
        }
        sp.advance(model, p.t_s);
        p.setpoint_k = sp.current.temperature_k;
        p.x_desired = [sp.current.x[0], sp.current.x[1]];
    }
}

fn summarize_case(
    case: &CaseSpec,
    cfgs: &CaseConfigs,
    dir: &Path,
    operator: Vec<SentCommand>,
) -> Result<HilCase> {
    let model = case.plant.physical.groups();
    let mut record = read_plant_record(&dir.join("plant.csv"), &model)?;
    apply_setpoints(&mut record, &operator, &model);
    let points: Vec<Point> = record.iter().map(|r| r.0).collect();
    let mut control = metrics::control_figures(&points, model.scales.residence_time_s);
    let changes: Vec<f64> = accepted_setpoints(&operator).map(|c| c.0).collect();
    // The plant's record starts after the controller's first command: changes of U are
    // counted from U^d, where the plant starts, by the one rule the figures and the
    // controller's `u_changes` use.
    let us: Vec<(f64, f64)> = points.iter().map(|p| (p.t_s, p.u)).collect();
    control.switches = crate::offline::plot::u_changes(Some(model.u_physical(1.0)), &us) as u64;
    let span_s = points.last().zip(points.first()).map_or(0.0, |(l, f)| l.t_s - f.t_s);
    if span_s > 0.0 {
        control.switches_per_minute = control.switches as f64 * 60.0 / span_s;
    }
    let plant: PlantSummary = read_json(&dir.join("plant-summary.json"))?;
    let controller: Report = read_json(&dir.join("controller-stats.json"))?;
    let timing = Timing {
        ticks: controller.ticks,
        deadline_misses: controller.deadline_misses,
        missed_cycles: controller.missed_cycles,
        stale_ticks: controller.ticks_without_new_sample,
        samples_rejected: controller.samples_rejected,
        samples_duplicate: controller.samples_duplicate,
        samples_late: controller.samples_late,
        samples_ok: controller.samples_ok,
        wakeup_latency_us: controller.wakeup_latency_us,
        exec_time_us: controller.exec_time_us,
        round_trip_us: plant.round_trip_us,
        period_us: cfgs.controller.period_us as f64,
    };
    let _ = plot_case(case, dir, &record, &model);
    // Every recorded run must replay bit for bit: a difference is a determinism bug.
    let replay = if cfgs.controller.recorder.enabled {
        let c = crate::offline::replay::check_dir(&cfgs.controller.recorder.dir)?;
        if c.note.as_deref().is_some_and(|n| n.contains("MISMATCH")) {
            return Err(anyhow!(
                "the recording in {} does not replay: {}",
                cfgs.controller.recorder.dir.display(),
                c.note.unwrap_or_default()
            ));
        }
        Some(c)
    } else {
        None
    };
    Ok(HilCase {
        name: case.name.clone(),
        mode: case.mode.as_str(),
        noise: case.noise.label(),
        control,
        timing,
        plant,
        controller,
        replay,
        setpoint_settling_s: metrics::settling_after(&points, &changes),
        operator,
    })
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("cannot parse {}", path.display()))
}

fn plot_case(
    case: &CaseSpec,
    dir: &Path,
    record: &[(Point, f64, String)],
    model: &crate::core::model::cstr::Cstr,
) -> Result<()> {
    let (mut est, mut c_est) = (Vec::new(), Vec::new());
    if let Ok(rows) = crate::runtime::controller::stats::read_telemetry(&dir.join("telemetry.csv"))
    {
        est.extend(rows.iter().filter_map(|r| r.plant_time_s.zip(r.temperature_hat_k)));
        c_est.extend(rows.iter().filter_map(|r| r.plant_time_s.zip(r.c_hat_mol_cm3)));
    }
    let truth: Vec<(f64, f64)> = record.iter().map(|r| (r.0.t_s, r.0.temperature_k)).collect();
    let c_truth: Vec<(f64, f64)> =
        record.iter().map(|r| (r.0.t_s, model.concentration(r.0.x[0]))).collect();
    let (t_d, c_d) = (model.scales.t_d, model.scales.c_d);
    let mut panels = crate::offline::plot::with_close_up(Panel::new(
        format!("{} (HIL): temperature", case.name),
        "T (K)",
        vec![
            Series::new(
                "measured y",
                Role::Measured,
                record.iter().map(|r| (r.0.t_s, r.1)).collect(),
            ),
            Series::level(format!("T^d = {t_d} K"), Role::SetPoint, t_d, &truth),
            Series::new("true T (plant)", Role::True, truth),
            Series::new("estimated T (controller)", Role::Estimate, est),
        ],
    ));
    panels.push(Panel::new(
        "concentration",
        "c (mol/cm³)",
        vec![
            Series::level(format!("c^d = {c_d:.3e}"), Role::SetPoint, c_d, &c_truth),
            Series::new("true c (plant)", Role::True, c_truth),
            Series::new("estimated c (controller)", Role::Estimate, c_est),
        ],
    ));
    let u: Vec<(f64, f64)> = record.iter().map(|r| (r.0.t_s, r.0.u)).collect();
    panels.extend(input_panels(
        "heat-transfer coefficient applied by the plant",
        &u,
        crate::offline::plot::InputRefs {
            lower: case.control.u_lower_cal_cm2_s_k,
            upper: case.control.u_upper_cal_cm2_s_k,
            design: model.u_physical(1.0),
            // The controller counts its changes of U from U^d (its core's U before the first
            // command); its first commands reach the plant before the plant's first sample,
            // so the record starts after that change: count it as the controller does.
            initial: Some(model.u_physical(1.0)),
        },
    ));
    write_svg(&dir.join(format!("{}.svg", case.name)), "plant time (s)", &panels)?;
    Ok(())
}

#[derive(Serialize)]
struct HilSummary<'a> {
    scenario: &'a str,
    description: &'a str,
    cases: &'a [HilCase],
}

/// The scenario `cstrctl hil` runs with no arguments (its case `filtered`): the shipped law.
pub const DEFAULT_SCENARIO: &str = "shipped-law";

/// What `cstrctl hil` runs, as its command line gives it.
#[derive(Debug, Clone, Default)]
pub struct Selection {
    /// A built-in scenario or a file; None: [`DEFAULT_SCENARIO`], case `filtered`.
    pub scenario: Option<String>,
    /// Only these cases (default: all, or `filtered` without a scenario).
    pub cases: Vec<String>,
    /// Override every case's time scale.
    pub time_scale: Option<f64>,
    /// Run the controller loop under SCHED_FIFO at this priority.
    pub fifo_priority: Option<i32>,
}

impl Selection {
    /// The scenario with only the selected cases, the overrides applied; a case the scenario
    /// does not have is an error naming it.
    pub fn scenario(&self) -> Result<Scenario> {
        let mut cases = self.cases.clone();
        let name = self.scenario.clone().unwrap_or_else(|| {
            if cases.is_empty() {
                cases.push("filtered".into());
            }
            DEFAULT_SCENARIO.into()
        });
        let mut s = Scenario::load(&name)?;
        for c in &cases {
            if !s.cases.iter().any(|x| &x.name == c) {
                bail!("scenario {} has no case {c:?}", s.name);
            }
        }
        s.cases.retain(|c| cases.is_empty() || cases.contains(&c.name));
        for case in &mut s.cases {
            if let Some(ts) = self.time_scale {
                case.hil.time_scale = ts;
            }
            if let Some(p) = self.fifo_priority {
                case.hil.controller.insert(
                    "rt".into(),
                    serde_json::json!({ "fifo_priority": p, "timer_slack_ns": 1 }),
                );
            }
        }
        Ok(s)
    }
}

/// Run every case of `s` with the daemons of executable `exe`, each in `out/CASE/`, saying
/// on stderr which one runs; then write `out/summary.json` (its path returned).
pub fn run(exe: &Path, s: &Scenario, out: &Path) -> Result<(Vec<HilCase>, PathBuf)> {
    let mut results = Vec::new();
    for case in &s.cases {
        eprintln!(
            "hil: case {} ({} s of plant time at ×{})",
            case.name, case.duration_s, case.hil.time_scale
        );
        let r = run_case(exe, case, &out.join(&case.name))
            .with_context(|| format!("case {}", case.name))?;
        results.push(r);
    }
    let path = write_summary(out, &s.name, &s.description, &results)?;
    Ok((results, path))
}

/// Write `DIR/summary.json` for the cases run.
pub fn write_summary(
    dir: &Path,
    scenario: &str,
    description: &str,
    cases: &[HilCase],
) -> Result<PathBuf> {
    let path = dir.join("summary.json");
    let s = HilSummary { scenario, description, cases };
    std::fs::write(&path, serde_json::to_string_pretty(&s)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path)
}

/// The terminal table of HIL cases.
pub fn table(cases: &[HilCase]) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<16} {:>10} {:>12} {:>9} {:>8} {:>7} {:>7} {:>9} {:>9} {:>9} {:>9}",
        "case",
        "ISE",
        "final |ΔT| K",
        "settle s",
        "switches",
        "ticks",
        "misses",
        "no-sample",
        "wake p99",
        "exec p99",
        "rtt p50"
    );
    for c in cases {
        let t = &c.timing;
        let _ = writeln!(
            s,
            "{:<16} {:>10.6} {:>12.3} {:>9} {:>8} {:>7} {:>7} {:>9} {:>7.1}µs {:>7.1}µs {:>7.1}µs",
            c.name,
            c.control.ise,
            c.control.final_mean_abs_temperature_error_k,
            c.control.settling_time_s.map_or("never".into(), |x| format!("{x:.1}")),
            c.control.switches,
            t.ticks,
            t.deadline_misses,
            t.stale_ticks,
            t.wakeup_latency_us.p99,
            t.exec_time_us.p99,
            t.round_trip_us.p50,
        );
    }
    for c in cases.iter().filter(|c| !c.setpoint_settling_s.is_empty()) {
        let each: Vec<String> = c
            .setpoint_settling_s
            .iter()
            .map(|t| t.map_or("never".into(), |x| format!("{x:.1} s")))
            .collect();
        let _ =
            writeln!(s, "{}: settled after each set-point change in {}", c.name, each.join(", "));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::cstr::Cstr;

    fn sent(at_s: f64, request: WireRequest, ok: bool) -> SentCommand {
        let reply = serde_json::from_value(serde_json::json!({ "ok": ok })).unwrap();
        SentCommand { at_s, sent_at_plant_s: at_s, request, reply }
    }

    fn record(model: &Cstr, until_s: f64) -> Vec<(Point, f64, String)> {
        (0..=(until_s * 10.0) as usize)
            .map(|k| {
                let t_s = k as f64 * 0.1;
                let p = Point {
                    t_s,
                    x: [0.0; 2],
                    temperature_k: model.scales.t_d,
                    u: 0.0,
                    setpoint_k: model.scales.t_d,
                    x_desired: [0.0; 2],
                };
                (p, 0.0, String::new())
            })
            .collect()
    }

    #[test]
    fn the_set_point_in_force_follows_the_accepted_commands_and_their_ramps() {
        let model = crate::core::model::cstr::CstrPhysical::default().groups();
        let t_d = model.scales.t_d;
        let mut rec = record(&model, 100.0);
        let set =
            |t: f64, r: Option<f64>| WireRequest::Setpoint { temperature_k: t, ramp_k_per_min: r };
        let commands = [
            sent(10.0, set(450.0, None), true),
            // Refused: no change.
            sent(20.0, set(480.0, None), false),
            sent(30.0, WireRequest::Auto, true),
            // 6 K/min from 450 K back to T^d (10.91 K): 109.1 s, past the record's end.
            sent(50.0, set(t_d, Some(6.0)), true),
        ];
        apply_setpoints(&mut rec, &commands, &model);
        let at = |t: f64| rec.iter().find(|r| (r.0.t_s - t).abs() < 1e-9).unwrap().0;
        assert_eq!(at(9.9).setpoint_k, t_d);
        assert_eq!(at(9.9).x_desired, [0.0; 2]);
        assert_eq!(at(10.0).setpoint_k, 450.0);
        let x = crate::core::operator::steady_state_at(&model, 450.0).unwrap().x;
        assert_eq!(at(40.0).x_desired, [x[0], x[1]]);
        assert_eq!(at(40.0).setpoint_k, 450.0);
        // 50 s of a 6 K/min ramp: 5 K up, within a sample's step of 0.01 K.
        assert!((at(100.0).setpoint_k - 455.0).abs() < 0.011, "{:?}", at(100.0));
        assert!(at(100.0).setpoint_k > at(75.0).setpoint_k && at(75.0).setpoint_k > 450.0);
    }
}
