//! The controller daemon: configuration, and the runtime that wires the pure core to a socket,
//! a real-time thread and the tokio side (signals, logging, stats, telemetry).
//!
//! The pure core it wires is [`crate::core::controller`]: datagrams and ticks in, commands
//! out; tested in simulated time.
//!
//! - [`rt_loop`]: the periodic thread (absolute deadlines, no allocation, lock or log).
//! - [`operator`]: the lines for a person: the rounded stats line, STATUS=, warnings in words.
//! - [`stats`]: histograms, telemetry CSV and the report, on the non-real-time side.
//! - [`virtual_rt`]: a virtual clock and socket, to run the loop on scripted time in tests.

pub mod operator;
pub mod rt_loop;
pub mod stats;
pub mod virtual_rt;

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::core::config::{
    ConfigError, ControlSpec, FilterSpec, Validator, parse_json, require_fields,
};
use crate::core::control::{BangBang, ControlMode};
use crate::core::deadline::{DeadlineTracker, Schedule};
use crate::core::estimator::Estimator;
use crate::core::model::cstr::{Cstr, CstrPhysical};
use crate::core::protocol::{Key, Plausibility};
use crate::runtime::files::read_file;
use crate::runtime::net::Endpoint;
pub use crate::runtime::os::RtSpec;
use crate::runtime::os::{self, RtOptions};

use self::rt_loop::{Clock, Datagrams, LoopExit, RtLoop, Snapshot, TickRecord};
use self::stats::{Report, Stats};
use crate::core::controller::{ControllerCore, CoreCounters, CoreSettings, FailSafeReasons};

/// Timing faults for the real-process tests, which cannot reach into the loop: from the
/// environment variable [`TestHooks::ENV`] (JSON, these fields), read once at start-up. Unset
/// in production, and then the loop runs on the bare OS clock and socket; in-process tests
/// script the same faults on a virtual clock instead (`virtual_rt`, `closed_loop`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TestHooks {
    /// Add `inject_delay_us` before the command of every n-th tick (0: off).
    pub inject_delay_every_n_ticks: u64,
    /// The injected delay, µs.
    pub inject_delay_us: u64,
    /// Stall the loop once, as it wakes for this tick, for `stall_ms`.
    pub stall_at_tick: Option<u64>,
    /// Length of the stall, ms.
    pub stall_ms: u64,
}

impl TestHooks {
    /// The environment variable the controller daemon reads them from.
    pub const ENV: &'static str = "CSTRCTL_TEST_HOOKS";

    /// The hooks in [`Self::ENV`]; None when it is unset or empty.
    pub fn from_env() -> Result<Option<TestHooks>> {
        match std::env::var(Self::ENV) {
            Ok(v) if !v.trim().is_empty() => serde_json::from_str(&v)
                .map(Some)
                .with_context(|| format!("{}={v}: not a test hooks object", Self::ENV)),
            _ => Ok(None),
        }
    }
}

/// The OS clock with [`TestHooks`]' stall: the wakeup of tick `stall_at_tick` comes late.
#[derive(Debug)]
struct HookedClock {
    stall: Option<(u64, u64)>,
    sleeps: u64,
}

impl os::Clock for HookedClock {
    fn monotonic_ns(&self) -> u64 {
        os::monotonic_now_ns()
    }
    fn unix_ns(&self) -> u64 {
        os::realtime_now_unix_ns()
    }
    fn sleep_until_ns(&mut self, deadline_ns: u64, spin_ns: u64) -> bool {
        let on_time = os::sleep_until_ns_spinning(deadline_ns, spin_ns);
        if let Some((tick, ns)) = self.stall {
            if tick == self.sleeps {
                os::sleep_until_ns(os::monotonic_now_ns() + ns);
            }
        }
        self.sleeps += 1;
        on_time
    }
    fn thread_cpu_ns(&self) -> u64 {
        os::thread_cpu_time_ns()
    }
}

/// The UDP socket with [`TestHooks`]' delay: every n-th command (one per tick) leaves late.
#[derive(Debug)]
struct HookedSocket {
    socket: UdpSocket,
    every_n: u64,
    delay_ns: u64,
    sends: u64,
}

impl crate::runtime::net::Datagrams for HookedSocket {
    fn recv_from(&mut self, buf: &mut [u8]) -> std::io::Result<(usize, SocketAddr)> {
        self.socket.recv_from(buf)
    }
    fn wait_readable_until(&mut self, deadline_ns: u64) -> bool {
        crate::runtime::net::wait_readable_until(&self.socket, deadline_ns)
    }
    fn send_to(&mut self, buf: &[u8], to: SocketAddr) -> std::io::Result<usize> {
        if self.every_n > 0 && self.sends % self.every_n == 0 {
            os::sleep_until_ns(os::monotonic_now_ns() + self.delay_ns);
        }
        self.sends += 1;
        self.socket.send_to(buf, to)
    }
}

/// Phase alignment of the loop to the sample stream (config `align`; see `rt_loop::Align`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignSpec {
    /// Align ticks to sample arrivals.
    pub enabled: bool,
    /// Start a tick this long before a sample is expected, µs.
    pub lead_us: u64,
    /// Wait at most this long in a tick for its sample, µs (< the period).
    pub max_wait_us: u64,
}

impl Default for AlignSpec {
    fn default() -> Self {
        AlignSpec { enabled: false, lead_us: 50, max_wait_us: 300 }
    }
}

/// The innovation gate (config `innovation_gate`; see `crate::core::controller::InnovationGate`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GateSpec {
    /// Gate samples on their normalised innovation squared.
    pub enabled: bool,
    /// Standard deviation of the measurement noise, K (error model I: about 46 K).
    pub noise_sd_k: f64,
    /// χ² threshold on the NIS, one degree of freedom (10.83: 99.9 %).
    pub threshold: f64,
    /// Consecutive rejections after which the filter restarts.
    pub max_consecutive: u32,
}

impl Default for GateSpec {
    fn default() -> Self {
        GateSpec { enabled: true, noise_sd_k: 50.0, threshold: 10.83, max_consecutive: 20 }
    }
}

/// Plausible temperatures (config `plausibility`): samples outside are rejected.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlausibilitySpec {
    /// Lowest plausible temperature, K.
    pub temperature_min_k: f64,
    /// Highest plausible temperature, K.
    pub temperature_max_k: f64,
}

impl Default for PlausibilitySpec {
    fn default() -> Self {
        PlausibilitySpec { temperature_min_k: 200.0, temperature_max_k: 800.0 }
    }
}

/// The controller's configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// The socket to bind: `IP:port` or `fd:N` (inherited).
    pub listen: Endpoint,
    /// The plant's address: the only source accepted, and where commands go.
    pub plant: SocketAddr,
    /// Loop period, µs (100..=1_000_000).
    pub period_us: u64,
    /// Deadline after the scheduled start, µs (default: one period).
    pub deadline_us: Option<u64>,
    /// `filtered`, `unfiltered` or `open-loop`.
    pub mode: ControlMode,
    /// The filter's model of the plant.
    pub physical: CstrPhysical,
    /// The plant's nominal sample period (plant time), s.
    pub sample_period_s: f64,
    /// The filter.
    pub filter: FilterSpec,
    /// The control law.
    pub control: ControlSpec,
    /// No valid sample for this long (wall time): fail-safe, ms.
    pub sample_timeout_ms: u64,
    /// The plant's `command_timeout_ms`: a stall of the controller longer than this has
    /// sent the plant fail-safe on its own, so the filter restarts its covariance at the next
    /// sample (`core::controller::CoreSettings::plant_command_timeout_ns`). 0: not known.
    pub plant_command_timeout_ms: u64,
    /// This many consecutive deadline misses: fail-safe (0: never).
    pub max_consecutive_misses: u64,
    /// Good samples after a filter failure before leaving fail-safe.
    pub filter_recovery_samples: u32,
    /// U in fail-safe mode; default: the upper bound (maximum cooling).
    pub fail_safe_u_cal_cm2_s_k: Option<f64>,
    /// Plausible temperatures.
    pub plausibility: PlausibilitySpec,
    /// Outlier rejection on the innovation.
    pub innovation_gate: GateSpec,
    /// Real-time options of the loop thread.
    pub rt: RtSpec,
    /// Phase alignment of the ticks to the samples.
    pub align: AlignSpec,
    /// Periodic stats report, s.
    pub stats_interval_s: f64,
    /// Final stats as JSON, written on exit.
    pub stats_path: Option<PathBuf>,
    /// Per-tick telemetry CSV.
    pub telemetry_path: Option<PathBuf>,
    /// Every n-th tick goes to the telemetry CSV.
    pub telemetry_decimation: u64,
    /// Capacity of the tick-record queue (ticks).
    pub queue_capacity: usize,
    /// SO_RCVBUF, bytes (0: system default).
    pub socket_rcvbuf_bytes: usize,
    /// HMAC-SHA256 key file (raw bytes or hex); null: the systemd credential `cstrctl.key`
    /// if there is one, else unauthenticated.
    pub key_file: Option<PathBuf>,
    /// Logging.
    pub log: crate::runtime::service::LogSpec,
    /// The flight recorder (`crate::runtime::recorder`): every input of the core and every command,
    /// for `cstrctl replay` and `cstrctl plot`.
    pub recorder: crate::runtime::recorder::RecorderSpec,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            listen: Endpoint::Addr(([127, 0, 0, 1], 9100).into()),
            plant: ([127, 0, 0, 1], 9101).into(),
            period_us: 1000,
            deadline_us: None,
            mode: ControlMode::Filtered,
            physical: CstrPhysical::default(),
            sample_period_s: 0.1,
            filter: FilterSpec::default(),
            control: ControlSpec::default(),
            sample_timeout_ms: 500,
            plant_command_timeout_ms: 1000,
            max_consecutive_misses: 10,
            filter_recovery_samples: 20,
            fail_safe_u_cal_cm2_s_k: None,
            plausibility: PlausibilitySpec::default(),
            innovation_gate: GateSpec::default(),
            rt: RtSpec::default(),
            align: AlignSpec::default(),
            stats_interval_s: 10.0,
            stats_path: None,
            telemetry_path: None,
            telemetry_decimation: 1,
            queue_capacity: 1 << 16,
            socket_rcvbuf_bytes: 1 << 20,
            key_file: None,
            log: crate::runtime::service::LogSpec::default(),
            recorder: crate::runtime::recorder::RecorderSpec::default(),
        }
    }
}

impl ControllerConfig {
    /// Read, parse and validate a file.
    pub fn load(path: &Path) -> Result<ControllerConfig, ConfigError> {
        let file = path.display().to_string();
        let text = read_file(path)?;
        let cfg = ControllerConfig::parse(&file, &text)?;
        cfg.validate(&file)?;
        Ok(cfg)
    }

    /// Parse a file's text (not yet validated). `listen` and `plant` must be given: `{}` is
    /// not a controller config. The defaults of the other fields are safe, but a controller
    /// that binds some default port and commands whatever answers on another is not.
    pub fn parse(file: &str, text: &str) -> Result<ControllerConfig, ConfigError> {
        require_fields(
            file,
            text,
            &[("listen", "\"IP:port\" to bind, or \"fd:N\""), ("plant", "the plant's \"IP:port\"")],
        )?;
        parse_json(file, text)
    }

    /// Check every field.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let mut v = Validator::default();
        v.int_range("period_us", self.period_us, 100, 1_000_000);
        if let Some(d) = self.deadline_us {
            v.int_range("deadline_us", d, 1, self.period_us.max(1).saturating_mul(10));
        }
        if self.mode == ControlMode::Deterministic {
            v.fail("mode", "\"deterministic\"", "\"filtered\", \"unfiltered\" or \"open-loop\" (deterministic needs the true state: simulation only)");
        }
        for (name, value) in self.physical.positive_fields() {
            if !(value.is_finite() && value > 0.0) {
                v.fail(&format!("physical.{name}"), value, "a finite number > 0");
            }
        }
        v.range("sample_period_s", self.sample_period_s, 1e-4, 100.0);
        self.filter.validate(&mut v, "filter.", false);
        self.control.validate(&mut v, "control.");
        v.int_range("sample_timeout_ms", self.sample_timeout_ms, 1, 3_600_000);
        // The samples' wall period is the plant's (its sample_period_s / time_scale), not known
        // here; the loop looks for a sample once a tick, so a timeout under one tick fires
        // between any two samples. (At run time a timeout under the samples' measured wall
        // period is warned about: `human::SampleCadence`.)
        if !v.failed("period_us") && self.sample_timeout_ms.saturating_mul(1000) < self.period_us {
            v.fail(
                "sample_timeout_ms",
                self.sample_timeout_ms,
                format!(
                    "at least one tick, period_us = {} µs (and above the plant's wall sample \
                     period, its sample_period_s / time_scale), or the loop goes fail-safe \
                     between samples",
                    self.period_us
                ),
            );
        }
        if self.listen == Endpoint::Addr(self.plant) {
            v.fail(
                "listen",
                self.plant,
                "an address other than `plant`'s: listen is this controller's socket, plant \
                 the plant's (the controller would command itself)",
            );
        }
        v.int_range("plant_command_timeout_ms", self.plant_command_timeout_ms, 0, 3_600_000);
        v.int_range("max_consecutive_misses", self.max_consecutive_misses, 0, 1_000_000);
        v.int_range("filter_recovery_samples", u64::from(self.filter_recovery_samples), 1, 100_000);
        if let Some(u) = self.fail_safe_u_cal_cm2_s_k {
            v.range("fail_safe_u_cal_cm2_s_k", u, 0.0, crate::core::config::U_MAX_CAL_CM2_S_K);
        }
        let p = &self.plausibility;
        v.range("plausibility.temperature_min_k", p.temperature_min_k, 0.0, 5000.0);
        v.range("plausibility.temperature_max_k", p.temperature_max_k, p.temperature_min_k, 5000.0);
        let g = &self.innovation_gate;
        v.range_open_low("innovation_gate.noise_sd_k", g.noise_sd_k, 0.0, 1000.0);
        v.range_open_low("innovation_gate.threshold", g.threshold, 0.0, 1e6);
        v.int_range("innovation_gate.max_consecutive", u64::from(g.max_consecutive), 1, 1_000_000);
        self.rt.validate(&mut v);
        v.int_range("rt.spin_us", self.rt.spin_us, 0, self.period_us / 2);
        if self.align.enabled {
            v.int_range("align.lead_us", self.align.lead_us, 0, self.period_us / 2);
            v.int_range(
                "align.max_wait_us",
                self.align.max_wait_us,
                0,
                self.period_us.saturating_mul(9) / 10,
            );
        }
        v.range_open_low("stats_interval_s", self.stats_interval_s, 0.0, 86_400.0);
        v.int_range("telemetry_decimation", self.telemetry_decimation, 1, 1_000_000);
        v.int_range("queue_capacity", self.queue_capacity as u64, 16, 1 << 24);
        v.int_range("socket_rcvbuf_bytes", self.socket_rcvbuf_bytes as u64, 0, 1 << 28);
        self.log.validate(&mut v);
        self.recorder.validate(&mut v);
        v.finish(file)
    }

    /// The deadline, µs.
    pub fn deadline_us(&self) -> u64 {
        self.deadline_us.unwrap_or(self.period_us)
    }

    /// The settings of the pure core, with `key` for the samples.
    pub fn core_settings(&self, key: Option<Key>, model: &Cstr) -> CoreSettings {
        CoreSettings {
            mode: self.mode,
            plant: self.plant,
            key,
            plausibility: Plausibility {
                temperature_min_k: self.plausibility.temperature_min_k,
                temperature_max_k: self.plausibility.temperature_max_k,
            },
            sample_timeout_ns: self.sample_timeout_ms * 1_000_000,
            plant_command_timeout_ns: self.plant_command_timeout_ms * 1_000_000,
            max_consecutive_misses: self.max_consecutive_misses,
            filter_recovery_samples: self.filter_recovery_samples,
            filter_max_failures: self.filter.failures.max_failures,
            filter_failure_window_s: self.filter.failures.window_s,
            fail_safe_u_cal_cm2_s_k: self.fail_safe_u(),
            open_loop_u_cal_cm2_s_k: self.control.open_loop_u_cal_cm2_s_k,
            u_bounds_cal_cm2_s_k: (
                self.control.u_lower_cal_cm2_s_k,
                self.control.u_upper_cal_cm2_s_k,
            ),
            gate: self.innovation_gate.enabled.then(|| crate::core::controller::InnovationGate {
                r: (self.innovation_gate.noise_sd_k / model.scales.t0).powi(2),
                threshold: self.innovation_gate.threshold,
                max_consecutive: self.innovation_gate.max_consecutive,
            }),
        }
    }

    /// The run-time change (SIGHUP) to this configuration, for a core of `model`; what the
    /// loop applies, and what a replay applies at the recorded tick.
    pub fn reconfig(&self, model: &Cstr) -> rt_loop::Reconfig {
        rt_loop::Reconfig {
            law: self.law(model),
            snapshot_every: snapshot_every(self),
            open_loop_u_cal_cm2_s_k: self.control.open_loop_u_cal_cm2_s_k,
            fail_safe_u_cal_cm2_s_k: self.fail_safe_u(),
            u_bounds_cal_cm2_s_k: (
                self.control.u_lower_cal_cm2_s_k,
                self.control.u_upper_cal_cm2_s_k,
            ),
        }
    }

    /// U in fail-safe mode.
    pub fn fail_safe_u(&self) -> f64 {
        self.fail_safe_u_cal_cm2_s_k.unwrap_or(self.control.u_upper_cal_cm2_s_k)
    }

    /// The law of Eq. (26) for the CSTR from the control settings.
    pub fn law(&self, model: &Cstr) -> BangBang<2, 1> {
        self.control.law(model)
    }

    /// The core this configuration runs, with `key` for the samples, started at monotonic
    /// `now_ns`; the errors name the filter settings it refuses.
    pub fn core(
        &self,
        key: Option<Key>,
        now_ns: u64,
    ) -> Result<ControllerCore, Vec<crate::core::config::FieldError>> {
        let model = self.physical.groups();
        let est = Estimator::new(&self.filter, model, Vector2::zeros(), self.sample_period_s)?;
        Ok(ControllerCore::new(
            self.core_settings(key, &model),
            est,
            self.law(&model),
            model,
            now_ns,
        ))
    }
}

/// Ticks between periodic snapshots.
fn snapshot_every(cfg: &ControllerConfig) -> u64 {
    ((cfg.stats_interval_s * 1e6) / cfg.period_us as f64).round().max(1.0) as u64
}

/// The fields SIGHUP may change; anything else needs a restart.
pub const RELOADABLE: [&str; 3] = ["log.level", "stats_interval_s", "control"];

/// Check that `new` differs from `old` only in what can change at run time; the error names
/// the fields that cannot.
pub fn check_reload(old: &ControllerConfig, new: &ControllerConfig) -> Result<(), String> {
    let a = serde_json::to_value(old).unwrap_or_default();
    let b = serde_json::to_value(new).unwrap_or_default();
    let mut fixed = Vec::new();
    if let (Some(a), Some(b)) = (a.as_object(), b.as_object()) {
        for (k, va) in a {
            let vb = b.get(k).unwrap_or(&serde_json::Value::Null);
            if va == vb || k == "stats_interval_s" || k == "control" {
                continue;
            }
            if k == "log" && va.get("target") == vb.get("target") {
                continue;
            }
            fixed.push(if k == "log" { "log.target".to_string() } else { k.clone() });
        }
    }
    if fixed.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "cannot change at run time: {} (only {} can; restart to apply the rest)",
            fixed.join(", "),
            RELOADABLE.join(", ")
        ))
    }
}

/// An event for the running daemon.
#[derive(Debug)]
pub enum Event {
    /// Stop (SIGTERM, SIGINT).
    Shutdown,
    /// Re-read configuration (SIGHUP): the parsed and validated file, or why it is not.
    Reload(Box<Result<ControllerConfig, String>>),
}

fn log_snapshot(s: &Snapshot, stats: &mut Stats, operator: &operator::Operator) {
    let (wake, exec) = stats.take_interval();
    let i = &s.interval;
    // None (the field left out) where a figure is not defined yet: no NaN in the journal.
    let law = stats::LawReport::from(s.core.law_figures());
    let est = operator.estimate(s);
    tracing::info!(
        target: "cstrctl::stats",
        ticks = s.ticks,
        deadline_misses = s.lifetime.deadline_misses,
        missed_cycles = s.lifetime.missed_cycles,
        interval_deadline_misses = i.deadline_misses,
        interval_missed_cycles = i.missed_cycles,
        longest_miss_run = s.lifetime.longest_miss_run,
        ticks_without_new_sample = s.looped.stale_ticks,
        samples_ok = s.core.samples_ok,
        samples_rejected = s.core.rejected.total(),
        filter_failures = s.core.filter_failures,
        records_dropped = s.looped.records_dropped,
        recorder_events_lost = s.looped.recorder_events_lost,
        wakeup_p50_us = wake.p50,
        wakeup_p99_us = wake.p99,
        wakeup_p999_us = wake.p999,
        wakeup_max_us = wake.max,
        exec_p50_us = exec.p50,
        exec_p99_us = exec.p99,
        exec_max_us = exec.max,
        temperature_hat_k = est.map(|e| e.0),
        c_hat_mol_cm3 = est.map(|e| e.1),
        last_sample_temperature_k = s.sample.map(|l| l.temperature_k),
        last_sample_plant_time_s = s.sample.map(|l| crate::runtime::human::round_to(l.plant_time_s, 6)),
        mode = if s.reasons == 0 { "normal" } else { "fail-safe" },
        u_changes = s.core.u_changes,
        u_changes_per_minute = law.u_changes_per_minute,
        mean_u_cal_cm2_s_k = law.mean_u_cal_cm2_s_k,
        singular_time_fraction = law.singular_time_fraction,
        dwell_holds = s.core.actuator.dwell_holds,
        rate_limited = s.core.actuator.rate_limited,
        "loop stats"
    );
    // The line a person reads; the event above is for `journalctl -o json` and filters.
    tracing::info!(target: "cstrctl::human", "{}", operator.stats_line(s, wake.p99));
    for (reason, n) in s.core.rejected.iter().filter(|(_, n)| *n > 0) {
        tracing::info!(target: "cstrctl::stats", reason, count = n, "samples rejected");
    }
}

/// Filter failures and consistency detections since the last call, once each, at warning:
/// an operator filters on `FILTER_EVENT` (`restart`, `inflation`).
fn log_filter_events(s: &Snapshot, seen: &mut CoreCounters, model: &Cstr) {
    let c = &s.core;
    if c.filter_failures > seen.filter_failures {
        tracing::warn!(
            filter_event = "restart",
            filter_failures = c.filter_failures,
            new_failures = c.filter_failures - seen.filter_failures,
            filter_fail_safes = c.filter_fail_safes,
            temperature_hat_k = model.temperature(s.estimate.x[1]),
            "filter step refused: restarted from the last good estimate"
        );
    }
    if c.consistency_inflations > seen.consistency_inflations {
        let (w, kind) = s.consistency.unwrap_or_default();
        tracing::warn!(
            filter_event = "inflation",
            inconsistency = kind.map_or("unknown", |k| k.as_str()),
            consistency_inflations = c.consistency_inflations,
            window_mean_nis = w.mean_nis,
            window_mean_z = w.mean_z,
            "filter inconsistent with its innovations: covariance inflated"
        );
    }
    if c.command_gaps > seen.command_gaps {
        tracing::warn!(
            filter_event = "command_gap",
            command_gaps = c.command_gaps,
            temperature_hat_k = model.temperature(s.estimate.x[1]),
            "no command for longer than the plant's command timeout: the plant applied its \
             own fail-safe U meanwhile; the filter's covariance restarted"
        );
    }
    *seen = *c;
}

fn log_mode_change(s: &Snapshot) {
    let r = FailSafeReasons(s.reasons);
    if r.is_empty() {
        tracing::info!(
            mode = "normal",
            mode_changes = s.core.mode_changes,
            "normal operation resumed"
        );
    } else {
        tracing::warn!(
            mode = "fail-safe",
            fail_safe_reasons = r.describe(),
            mode_changes = s.core.mode_changes,
            "entering fail-safe mode"
        );
    }
}

/// The non-real-time side of a recording: the writer thread and its inputs.
struct Recording {
    /// The real-time end, until the loop takes it.
    tx: Option<crate::runtime::recorder::RecorderTx>,
    reconfigs: std::sync::mpsc::Sender<serde_json::Value>,
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<crate::runtime::recorder::WriterReport>,
}

/// Start the recorder's writer if `cfg.recorder` is enabled, its first file written (so that
/// a directory it cannot write is an error at start-up). The core was built at `core_start_ns`.
fn start_recorder(
    cfg: &ControllerConfig,
    key: Option<&Key>,
    core_start_ns: u64,
) -> Result<Option<Recording>> {
    if !cfg.recorder.enabled {
        return Ok(None);
    }
    let config = serde_json::to_value(cfg)?;
    // Replay rebuilds the core from this JSON: it must give back this very configuration.
    let back: ControllerConfig = serde_json::from_value(config.clone())?;
    if &back != cfg {
        return Err(anyhow!("recorder: the configuration does not read back from JSON unchanged"));
    }
    let (tx, rx) = crate::runtime::recorder::queue(cfg.recorder.queue_capacity);
    let (reconf_tx, reconf_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let setup = crate::runtime::recorder::WriterSetup {
        spec: cfg.recorder.clone(),
        run_id: crate::runtime::recorder::new_run_id(),
        core_start_ns,
        key_fingerprint: key.map(crate::runtime::recorder::key_fingerprint),
        config,
    };
    let dir = cfg.recorder.dir.display().to_string();
    let thread = crate::runtime::recorder::spawn_writer(setup, rx, reconf_rx, stop.clone())
        .with_context(|| format!("recorder.dir {dir}: cannot start recording"))?;
    tracing::info!(
        dir,
        max_file_bytes = cfg.recorder.max_file_bytes,
        max_files = cfg.recorder.max_files,
        "recording"
    );
    Ok(Some(Recording { tx: Some(tx), reconfigs: reconf_tx, stop, thread }))
}

/// The other ends of a loop's queues and flags.
#[derive(Debug)]
pub struct LoopEnds {
    /// Tick records in.
    pub records: rtrb::Consumer<TickRecord>,
    /// Snapshots in.
    pub snapshots: rtrb::Consumer<Snapshot>,
    /// Run-time changes to the loop.
    pub reconfig: rtrb::Producer<rt_loop::Reconfig>,
    /// Set to stop the loop.
    pub stop: Arc<AtomicBool>,
    /// Ticks completed.
    pub heartbeat: Arc<AtomicU64>,
}

/// The loop `cfg` describes, on `clock` and `socket`, running `core` and signing with `key`;
/// and the other ends of its queues. The daemon and the tests build it alike.
pub fn build_loop<C: Clock, E: Datagrams>(
    cfg: &ControllerConfig,
    clock: C,
    socket: E,
    key: Option<Key>,
    core: ControllerCore,
) -> (RtLoop<C, E>, LoopEnds) {
    let period_ns = cfg.period_us * 1000;
    let now = clock.monotonic_ns();
    let (rec_tx, rec_rx) = rtrb::RingBuffer::<TickRecord>::new(cfg.queue_capacity);
    let (snap_tx, snap_rx) = rtrb::RingBuffer::<Snapshot>::new(1024);
    let (reconf_tx, reconf_rx) = rtrb::RingBuffer::<rt_loop::Reconfig>::new(8);
    let stop = Arc::new(AtomicBool::new(false));
    let heartbeat = Arc::new(AtomicU64::new(0));
    let rt_loop = RtLoop {
        clock,
        socket,
        plant: cfg.plant,
        key,
        core,
        // Re-laid by the loop when it starts; the grid is absolute from there.
        schedule: Schedule::new(now + period_ns, period_ns),
        tracker: DeadlineTracker::new(period_ns, Some(cfg.deadline_us() * 1000)),
        snapshot_every: snapshot_every(cfg),
        records: rec_tx,
        snapshots: snap_tx,
        stop: stop.clone(),
        heartbeat: heartbeat.clone(),
        final_fail_safe: true,
        reconfig: reconf_rx,
        align: cfg.align.enabled.then_some(rt_loop::Align {
            lead_ns: cfg.align.lead_us * 1000,
            max_wait_ns: cfg.align.max_wait_us * 1000,
        }),
        spin_ns: cfg.rt.spin_us * 1000,
        started_ns: now,
        cpu_at_start_ns: 0,
        recorder: None,
    };
    let ends =
        LoopEnds { records: rec_rx, snapshots: snap_rx, reconfig: reconf_tx, stop, heartbeat };
    (rt_loop, ends)
}

type ReadyRx = std::sync::mpsc::Receiver<Result<String, String>>;

/// Start the real-time thread: set it up as `opts` says, then run the loop on it. The receiver
/// tells how the set-up went.
fn spawn_loop<C, E>(
    rt_loop: RtLoop<C, E>,
    opts: RtOptions,
    prefault: usize,
) -> Result<(std::thread::JoinHandle<Option<LoopExit>>, ReadyRx)>
where
    C: Clock + Send + 'static,
    E: Datagrams + Send + 'static,
{
    let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<String, String>>(1);
    let thread = std::thread::Builder::new()
        .name("cstrctl-rt".into())
        .stack_size(prefault + (1 << 20))
        .spawn(move || -> Option<LoopExit> {
            let applied = opts.apply_to_current_thread().and_then(|a| {
                if prefault > 0 {
                    os::prefault_stack(prefault)?;
                }
                Ok(a)
            });
            match applied {
                Ok(a) => {
                    let _ = ready_tx.send(Ok(a.to_string()));
                    Some(rt_loop.run())
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e.to_string()));
                    None
                }
            }
        })
        .context("cannot start the real-time thread")?;
    Ok((thread, ready_rx))
}

/// Run the daemon on a bound socket until `shutdown` resolves; returns the final report
/// (also written to `stats_path`).
pub async fn run(
    cfg: ControllerConfig,
    socket: UdpSocket,
    mut events: tokio::sync::mpsc::Receiver<Event>,
    log: crate::runtime::service::LogHandle,
) -> Result<Report> {
    let mut cfg = cfg;
    let model = cfg.physical.groups();
    let key = crate::runtime::files::resolve_key(cfg.key_file.as_deref(), "samples and commands")?;
    let now = os::monotonic_now_ns();
    let core = cfg.core(key.clone(), now).map_err(|e| {
        anyhow!("filter: {}", e.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; "))
    })?;
    let mut seen = CoreCounters::default();
    let mut operator = operator::Operator::new(&cfg, now);
    let mut stats = Stats::new(
        model,
        &cfg.filter.estimate,
        cfg.telemetry_path.as_deref().map(|p| (p, cfg.telemetry_decimation)),
        cfg.period_us as f64,
        cfg.deadline_us() as f64,
    )?;
    let local = socket.local_addr().ok();
    let opts = cfg.rt.options();
    // Held until this function returns, after the loop has stopped.
    let _pm_qos =
        cfg.rt.hold_cpu_dma_latency().map_err(|e| anyhow!("rt.cpu_dma_latency_us: {e}"))?;
    let prefault = cfg.rt.prefault_stack_kib * 1024;
    let mut recording = start_recorder(&cfg, key.as_ref(), now)?;
    let (thread, ends, ready_rx) = match TestHooks::from_env()? {
        None => {
            let (mut rt_loop, ends) = build_loop(&cfg, os::OsClock, socket, key, core);
            rt_loop.recorder = recording.as_mut().and_then(|r| r.tx.take());
            let (thread, ready) = spawn_loop(rt_loop, opts, prefault)?;
            (thread, ends, ready)
        }
        Some(h) => {
            tracing::warn!(hooks = ?h, "{} is set: timing faults injected into the loop (tests only)", TestHooks::ENV);
            let clock = HookedClock {
                stall: h.stall_at_tick.map(|t| (t, h.stall_ms * 1_000_000)),
                sleeps: 0,
            };
            let socket = HookedSocket {
                socket,
                every_n: h.inject_delay_every_n_ticks,
                delay_ns: h.inject_delay_us * 1000,
                sends: 0,
            };
            let (mut rt_loop, ends) = build_loop(&cfg, clock, socket, key, core);
            rt_loop.recorder = recording.as_mut().and_then(|r| r.tx.take());
            let (thread, ready) = spawn_loop(rt_loop, opts, prefault)?;
            (thread, ends, ready)
        }
    };
    let LoopEnds {
        records: mut rec_rx,
        snapshots: mut snap_rx,
        reconfig: mut reconf_tx,
        stop,
        heartbeat,
    } = ends;
    match ready_rx.recv() {
        Ok(Ok(applied)) => tracing::info!(
            listen = %local.map_or("?".into(), |a| a.to_string()),
            plant = %cfg.plant,
            period_us = cfg.period_us,
            deadline_us = cfg.deadline_us(),
            mode = cfg.mode.as_str(),
            rt = %applied,
            cpu_dma_latency_us = cfg.rt.cpu_dma_latency_us,
            "controller loop running"
        ),
        Ok(Err(e)) => {
            let _ = thread.join();
            return Err(anyhow!("real-time setup of the loop thread failed: {e}"));
        }
        Err(_) => return Err(anyhow!("the real-time thread died during setup")),
    }
    tracing::warn!(
        mode = "fail-safe",
        fail_safe_reasons = FailSafeReasons(FailSafeReasons::NO_SAMPLES).describe(),
        fail_safe_u_cal_cm2_s_k = cfg.fail_safe_u(),
        "fail-safe until the first valid sample"
    );
    crate::runtime::service::notify(&[
        sd_notify::NotifyState::Ready,
        sd_notify::NotifyState::Status("running, awaiting samples"),
    ]);
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let wd_interval = crate::runtime::service::watchdog_interval();
    let mut watchdog = crate::runtime::service::Watchdog::new(heartbeat.clone());
    let mut wd_tick =
        tokio::time::interval(wd_interval.map_or(Duration::from_secs(3600), |d| d / 2));
    if let Some(d) = wd_interval {
        tracing::info!(watchdog_usec = d.as_micros() as u64, "systemd watchdog enabled");
    }
    loop {
        tokio::select! {
            ev = events.recv() => match ev {
                None | Some(Event::Shutdown) => break,
                Some(Event::Reload(r)) => {
                    let applied = (*r).and_then(|new| {
                        check_reload(&cfg, &new)?;
                        let r = new.reconfig(&model);
                        reconf_tx.push(r).map_err(|_| "the loop has not taken the previous reload yet; try again".to_string())?;
                        if let Some(rec) = &recording {
                            // The writer pairs it with the loop's event of the change.
                            let _ = rec.reconfigs.send(serde_json::to_value(&new).unwrap_or_default());
                        }
                        log.set_level(&new.log.level).map_err(|e| e.to_string())?;
                        Ok(new)
                    });
                    match applied {
                        Ok(new) => {
                            tracing::info!(
                                log_level = new.log.level.as_str(),
                                stats_interval_s = new.stats_interval_s,
                                u_lower_cal_cm2_s_k = new.control.u_lower_cal_cm2_s_k,
                                u_upper_cal_cm2_s_k = new.control.u_upper_cal_cm2_s_k,
                                "SIGHUP: configuration reloaded"
                            );
                            cfg = new;
                        }
                        Err(e) => tracing::error!(error = %e, "SIGHUP: configuration not reloaded, keeping the running one"),
                    }
                }
            },
            _ = wd_tick.tick(), if wd_interval.is_some() => watchdog.poll(),
            _ = tick.tick() => {
                drain(&mut rec_rx, &mut snap_rx, &mut stats, &model, &mut seen, &mut operator);
                if thread.is_finished() {
                    break;
                }
            }
        }
    }
    crate::runtime::service::notify(&[
        sd_notify::NotifyState::Stopping,
        sd_notify::NotifyState::Status("stopping"),
    ]);
    stop.store(true, Ordering::Relaxed);
    let exit = tokio::task::spawn_blocking(move || thread.join())
        .await
        .map_err(|e| anyhow!("joining the real-time thread: {e}"))?
        .map_err(|_| anyhow!("the real-time thread panicked"))?
        .ok_or_else(|| anyhow!("the real-time thread stopped during setup"))?;
    drain(&mut rec_rx, &mut snap_rx, &mut stats, &model, &mut seen, &mut operator);
    if let Some(e) = stats.close_telemetry() {
        tracing::error!(error = %e, "telemetry incomplete");
    }
    let mut report = stats.report(&exit.snapshot);
    if let Some(rec) = recording {
        rec.stop.store(true, Ordering::Release);
        let w = tokio::task::spawn_blocking(move || rec.thread.join())
            .await
            .map_err(|e| anyhow!("joining the recorder: {e}"))?
            .map_err(|_| anyhow!("the recorder thread panicked"))?;
        if let Some(e) = &w.error {
            tracing::error!(error = %e, "recording incomplete");
        }
        tracing::info!(
            records = w.records_written,
            bytes = w.bytes_written,
            files = w.files_started,
            events_lost = w.events_lost,
            first_file = %w.first_file.as_deref().map_or("".into(), |p| p.display().to_string()),
            "recording closed"
        );
        report.recorder = Some(w);
    }
    if let Some(path) = &cfg.stats_path {
        let text = serde_json::to_string_pretty(&report)? + "\n";
        crate::runtime::files::write_output(path, &text)
            .with_context(|| format!("cannot write stats to {}", path.display()))?;
    }
    tracing::info!(
        ticks = report.ticks,
        deadline_misses = report.deadline_misses,
        missed_cycles = report.missed_cycles,
        ticks_without_new_sample = report.ticks_without_new_sample,
        samples_ok = report.samples_ok,
        samples_rejected = report.samples_rejected,
        wakeup_p99_us = report.wakeup_latency_us.p99,
        exec_p99_us = report.exec_time_us.p99,
        telemetry_rows = report.telemetry_rows,
        "controller stopped"
    );
    Ok(report)
}

fn drain(
    rec: &mut rtrb::Consumer<TickRecord>,
    snaps: &mut rtrb::Consumer<Snapshot>,
    stats: &mut Stats,
    model: &Cstr,
    seen: &mut CoreCounters,
    operator: &mut operator::Operator,
) {
    while let Ok(r) = rec.pop() {
        stats.on_record(&r);
        if let Some(w) = operator.on_record(&r) {
            tracing::warn!(sample_timeout = true, "{w}");
        }
    }
    if let Some(e) = stats.take_telemetry_error() {
        tracing::error!(error = %e, "telemetry write failed; control continues, rows from now on are lost");
    }
    let now = os::monotonic_now_ns();
    let mut newest = None;
    while let Ok(s) = snaps.pop() {
        if let Some((reason, w)) = operator.key_mismatch(&s) {
            tracing::warn!(key_mismatch = reason, "{w}");
        }
        if s.filter_event {
            log_filter_events(&s, seen, model);
        }
        if s.mode_changed {
            log_mode_change(&s);
        }
        if s.periodic {
            log_snapshot(&s, stats, operator);
        }
        if s.periodic || s.mode_changed {
            let status = operator.status(&s, now);
            crate::runtime::service::notify(&[sd_notify::NotifyState::Status(&status)]);
        }
        newest = Some(s);
    }
    if let Some(w) = operator.silence(now) {
        tracing::warn!(no_samples = true, "{w}");
        if let Some(s) = &newest {
            let status = operator.status(s, now);
            crate::runtime::service::notify(&[sd_notify::NotifyState::Status(&status)]);
        }
    }
}
