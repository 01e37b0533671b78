//! The controller daemon's configuration: the raw file ([`ControllerConfig`], serde, defaults
//! filled in) and what it describes once validated ([`ControllerSetup`]: the core's settings,
//! the checked filter, the law and the other run-time values, built once). `load`, `parse`,
//! `check-config` and SIGHUP all go through [`ControllerSetup::new`].

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::core::config::{
    ConfigError, ControlSpec, FilterSpec, Validator, parse_json, require_fields,
};
use crate::core::control::{BangBang, ControlMode};
use crate::core::controller::{ControllerCore, CoreSettings, InnovationGate, Reconfig};
use crate::core::estimator::Estimator;
use crate::core::model::cstr::{Cstr, CstrPhysical};
use crate::core::model::ignition::Separatrix;
use crate::core::operator::{Clearances, OperatorLimits, OperatorView, SteadyPoint};
use crate::core::protocol::{Key, Plausibility};
use crate::runtime::files::read_file;
use crate::runtime::net::Endpoint;
use crate::runtime::os::{RtOptions, RtSpec};

use crate::core::tick::Align;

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

/// What an operator may ask (config `operator`; see `core::operator`): the limits a set point
/// or a ramp is checked against, the margins it keeps from the alarm limits, and the set
/// point to start at.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorSpec {
    /// Least set point accepted, K.
    pub setpoint_min_k: f64,
    /// Greatest set point accepted, K.
    pub setpoint_max_k: f64,
    /// Fastest ramp accepted, K per minute.
    pub max_ramp_k_per_min: f64,
    /// The set point to start at, K, checked like an operator's (None: the design point,
    /// `physical.desired_temperature_k`).
    pub setpoint_k: Option<f64>,
    /// How far a set point stays from the limits of the alarms on T̂ (`estimate_*`), K: the
    /// law's excursion and T̂'s spread there (docs/ALARMS.md, "Set points and the alarm
    /// limits").
    pub estimate_margin_k: f64,
    /// How far it stays from the limits of the alarms on the median of the measurements
    /// (`measured_*`), K: the law's excursion and the median's spread.
    pub measured_margin_k: f64,
}

/// `operator.estimate_margin_k`'s default, K: measured (docs/ALARMS.md).
pub const ESTIMATE_MARGIN_K: f64 = 5.0;
/// `operator.measured_margin_k`'s default, K: measured (docs/ALARMS.md).
pub const MEASURED_MARGIN_K: f64 = 18.0;

impl Default for OperatorSpec {
    fn default() -> Self {
        OperatorSpec {
            setpoint_min_k: 448.0,
            setpoint_max_k: 465.0,
            max_ramp_k_per_min: 60.0,
            setpoint_k: None,
            estimate_margin_k: ESTIMATE_MARGIN_K,
            measured_margin_k: MEASURED_MARGIN_K,
        }
    }
}

/// Least and greatest `operator.setpoint_min_k` / `setpoint_max_k`, K.
pub const SETPOINT_RANGE_K: (f64, f64) = (1.0, 5000.0);
/// Greatest `operator.max_ramp_k_per_min`.
pub const MAX_RAMP_K_PER_MIN: f64 = 6000.0;
/// How far (relative) the model's steady state at T^d may be from the configured c^d and U^d
/// (`physical`): the shipped design point is reconstructed to four figures (docs/MODEL.md), so
/// its own residual is of order 1e-4.
pub const DESIGN_POINT_TOLERANCE: f64 = 1e-2;

/// Whether `physical`'s design point (T^d, c^d, U^d) is a steady state of its model within
/// [`DESIGN_POINT_TOLERANCE`]; if not, why, with the values that are.
pub fn check_design_point(physical: &CstrPhysical) -> Result<(), String> {
    let model = physical.groups();
    let t = physical.desired_temperature_k;
    let Some(p) = crate::core::operator::steady_state_at(&model, t) else {
        return Err(format!(
            "the model has no steady state at T^d = {t} K (it would need a negative U, or the \
             coolant is not below it)"
        ));
    };
    let (c_d, u_d) = (physical.desired_concentration_mol_cm3, physical.design_u_cal_cm2_s_k);
    let dc = p.concentration_mol_cm3 / c_d - 1.0;
    // p.u is U/U^d at that steady state: 1 when U^d holds T^d.
    let du = p.u - 1.0;
    if dc.abs() <= DESIGN_POINT_TOLERANCE && du.abs() <= DESIGN_POINT_TOLERANCE {
        return Ok(());
    }
    Err(format!(
        "T^d = {t} K, c^d = {c_d:e} mol/cm³ and U^d = {u_d:e} cal/(cm² s K) are not a steady \
         state of the model (within {} %): at {t} K it holds c = {:.4e} mol/cm³ with U = {:.4e} \
         cal/(cm² s K). To run at {t} K keep the design point and set operator.setpoint_k = \
         {t}; or move the design point consistently: desired_concentration_mol_cm3 = {:.4e}, \
         design_u_cal_cm2_s_k = {:.4e} and heat_removal_group = {:.4} (k is proportional to U^d)",
        DESIGN_POINT_TOLERANCE * 100.0,
        p.concentration_mol_cm3,
        p.u_cal_cm2_s_k,
        p.concentration_mol_cm3,
        p.u_cal_cm2_s_k,
        physical.heat_removal_group * p.u,
    ))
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
    /// Sent in every version-2 command: the plant is to go fail-safe when no further command
    /// comes within this, ms (0: its own `command_timeout_ms` alone; a plant never waits
    /// longer than its own).
    pub plant_fail_safe_after_ms: u64,
    /// The wire protocol: `version` 1, 2 or `"auto"` (docs/PROTOCOL.md).
    pub protocol: crate::core::protocol::ProtocolSpec,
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
    /// Alarms on T, T̂ and the filter's health, and the high-high trip (docs/ALARMS.md); off
    /// when absent.
    pub alarms: crate::core::alarms::AlarmsSpec,
    /// Real-time options of the loop thread.
    pub rt: RtSpec,
    /// Phase alignment of the ticks to the samples.
    pub align: AlignSpec,
    /// What an operator may ask, and the set point to start at.
    pub operator: OperatorSpec,
    /// Periodic stats report, s.
    pub stats_interval_s: f64,
    /// A status snapshot (what `cstrctl ctl status` serves) at least this often, ms of ticks.
    pub status_interval_ms: u64,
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
    /// The operator's control socket (`super::ctl`, docs/OPERATING.md).
    pub control_socket: super::ctl::ControlSocketSpec,
    /// The HTTP endpoint (`/metrics`; `runtime::http`, docs/OPERATING.md); off by default.
    pub http: crate::runtime::net::HttpSpec,
    /// Where the trips and the operator's mode are saved to survive a restart
    /// (`super::state`, docs/OPERATING.md, "Restarts"); null: `$STATE_DIRECTORY/
    /// controller-state.json` when systemd sets `StateDirectory=`, else nowhere.
    pub state_path: Option<PathBuf>,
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
            plant_fail_safe_after_ms: 0,
            protocol: crate::core::protocol::ProtocolSpec::default(),
            max_consecutive_misses: 10,
            filter_recovery_samples: 20,
            fail_safe_u_cal_cm2_s_k: None,
            plausibility: PlausibilitySpec::default(),
            innovation_gate: GateSpec::default(),
            alarms: crate::core::alarms::AlarmsSpec::default(),
            rt: RtSpec::default(),
            align: AlignSpec::default(),
            operator: OperatorSpec::default(),
            stats_interval_s: 10.0,
            status_interval_ms: 100,
            stats_path: None,
            telemetry_path: None,
            telemetry_decimation: 1,
            queue_capacity: 1 << 16,
            socket_rcvbuf_bytes: 1 << 20,
            key_file: None,
            log: crate::runtime::service::LogSpec::default(),
            recorder: crate::runtime::recorder::RecorderSpec::default(),
            control_socket: super::ctl::ControlSocketSpec::default(),
            http: crate::runtime::net::HttpSpec::default(),
            state_path: None,
        }
    }
}

impl ControllerConfig {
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
        if !self.physical.positive_fields().iter().any(|(n, _)| v.failed(&format!("physical.{n}")))
            && let Err(why) = check_design_point(&self.physical)
        {
            v.fail("physical.desired_temperature_k", self.physical.desired_temperature_k, why);
        }
        v.range("sample_period_s", self.sample_period_s, 1e-4, 100.0);
        self.filter.validate(&mut v, "filter.", false);
        self.control.validate(&mut v, "control.");
        if self.control.caution.is_some() {
            crate::core::config::CautionSpec::check_filter(&mut v, "control.caution", &self.filter);
        }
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
        v.int_range("plant_fail_safe_after_ms", self.plant_fail_safe_after_ms, 0, 3_600_000);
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
        self.alarms.validate(&mut v, "alarms.");
        if self.alarms.enabled {
            // A measured limit outside the plausible range is never seen: such samples are
            // refused before any alarm looks at them.
            use crate::core::alarms::AlarmId;
            for id in AlarmId::ALL.into_iter().filter(|id| id.is_measured()) {
                let l = self.alarms.limit(id).map_or(f64::NAN, |l| l.limit_k);
                if self.alarms.limit(id).is_some_and(|l| l.enabled)
                    && !(p.temperature_min_k..=p.temperature_max_k).contains(&l)
                {
                    v.fail(
                        &format!("alarms.{}.limit_k", id.name()),
                        l,
                        format!(
                            "within the plausible temperatures [{}, {}] K (plausibility)",
                            p.temperature_min_k, p.temperature_max_k
                        ),
                    );
                }
            }
        }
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
        self.validate_operator(&mut v);
        // A line of stats every 0.1 s at most: a tiny interval floods the log.
        v.range("stats_interval_s", self.stats_interval_s, 0.1, 86_400.0);
        v.int_range("status_interval_ms", self.status_interval_ms, 1, 60_000);
        v.path("stats_path", self.stats_path.as_deref());
        v.path("telemetry_path", self.telemetry_path.as_deref());
        v.path("key_file", self.key_file.as_deref());
        v.path("state_path", self.state_path.as_deref());
        v.int_range("telemetry_decimation", self.telemetry_decimation, 1, 1_000_000);
        v.int_range("queue_capacity", self.queue_capacity as u64, 16, 1 << 24);
        v.int_range("socket_rcvbuf_bytes", self.socket_rcvbuf_bytes as u64, 0, 1 << 28);
        self.log.validate(&mut v);
        self.recorder.validate(&mut v);
        self.control_socket.validate(&mut v);
        self.http.validate(&mut v);
        v.finish(file)
    }

    fn validate_operator(&self, v: &mut Validator) {
        let o = &self.operator;
        let (lo, hi) = SETPOINT_RANGE_K;
        v.range("operator.setpoint_min_k", o.setpoint_min_k, lo, hi);
        v.range("operator.setpoint_max_k", o.setpoint_max_k, o.setpoint_min_k.max(lo), hi);
        v.range(
            "operator.max_ramp_k_per_min",
            o.max_ramp_k_per_min,
            crate::core::operator::MIN_RAMP_K_PER_MIN,
            MAX_RAMP_K_PER_MIN,
        );
        v.range("operator.estimate_margin_k", o.estimate_margin_k, 0.0, 100.0);
        v.range("operator.measured_margin_k", o.measured_margin_k, 0.0, 100.0);
        let failed = [
            "operator.setpoint_min_k",
            "operator.setpoint_max_k",
            "operator.estimate_margin_k",
            "operator.measured_margin_k",
            "control.u_lower_cal_cm2_s_k",
            "control.u_upper_cal_cm2_s_k",
        ]
        .iter()
        .any(|f| v.failed(f))
            || crate::core::alarms::AlarmId::ALL
                .iter()
                .any(|id| v.failed(&format!("alarms.{}.limit_k", id.name())));
        if failed {
            return;
        }
        // The range against the alarm limits: held anywhere in it, the loop keeps clear of
        // every limit by its margin.
        let clear = self.clearances();
        for (field, t) in [
            ("operator.setpoint_min_k", o.setpoint_min_k),
            ("operator.setpoint_max_k", o.setpoint_max_k),
        ] {
            let missed = clear.violated(t);
            let Some(first) = missed.first() else { continue };
            let each: Vec<String> = missed.iter().map(|c| c.describe()).collect();
            v.fail(
                field,
                t,
                format!(
                    "{} {} K: a set point keeps clear of {} (held there, the law's excursion \
                     and the spread of what each alarm watches; docs/ALARMS.md, \"Set points and \
                     the alarm limits\")",
                    if first.is_high() { "at most" } else { "at least" },
                    first.setpoint_k(),
                    each.join(", ")
                ),
            );
        }
        if v.failed("operator.setpoint_min_k") || v.failed("operator.setpoint_max_k") {
            return;
        }
        let start = o.setpoint_k.unwrap_or(self.physical.desired_temperature_k);
        let req =
            crate::core::operator::Request::Setpoint { temperature_k: start, ramp_k_per_min: None };
        if let Err(why) = crate::core::operator::validate(
            req,
            &self.physical.groups(),
            &self.operator_limits(),
            0,
        ) {
            match o.setpoint_k {
                Some(t) => v.fail("operator.setpoint_k", t, why.to_string()),
                None => v.fail(
                    "operator.setpoint_k",
                    "null",
                    format!(
                        "a set point to start at that can be held (null starts at the design \
                         point, physical.desired_temperature_k = {start} K: {why})"
                    ),
                ),
            }
        }
    }

    /// The alarm limits a held set point keeps clear of (`core::operator::Clearances`).
    pub fn clearances(&self) -> Clearances {
        Clearances::of(
            &self.alarms,
            self.operator.estimate_margin_k,
            self.operator.measured_margin_k,
        )
    }

    /// The limits an operator's request is checked against.
    pub fn operator_limits(&self) -> OperatorLimits {
        OperatorLimits {
            setpoint_min_k: self.operator.setpoint_min_k,
            setpoint_max_k: self.operator.setpoint_max_k,
            max_ramp_k_per_min: self.operator.max_ramp_k_per_min,
            u_bounds_cal_cm2_s_k: (
                self.control.u_lower_cal_cm2_s_k,
                self.control.u_upper_cal_cm2_s_k,
            ),
            clearances: self.clearances(),
        }
    }

    /// The deadline, µs.
    pub fn deadline_us(&self) -> u64 {
        self.deadline_us.unwrap_or(self.period_us)
    }

    /// U in fail-safe mode.
    pub fn fail_safe_u(&self) -> f64 {
        self.fail_safe_u_cal_cm2_s_k.unwrap_or(self.control.u_upper_cal_cm2_s_k)
    }

    /// Ticks between periodic snapshots.
    fn snapshot_every(&self) -> u64 {
        ((self.stats_interval_s * 1e6) / self.period_us as f64).round().max(1.0) as u64
    }

    /// Ticks between status snapshots (at least one).
    pub fn status_every(&self) -> u64 {
        (self.status_interval_ms.saturating_mul(1000) / self.period_us.max(1)).max(1)
    }
}

/// A controller configuration, validated, and the run-time values it describes, built once:
/// what the daemon runs, what SIGHUP hands the loop, what `check-config` checks.
#[derive(Debug, Clone)]
pub struct ControllerSetup {
    config: ControllerConfig,
    model: Cstr,
    /// The core's settings, without the key (resolved when the daemon starts).
    settings: CoreSettings,
    /// The filter at its prior: every core starts from a copy.
    estimator: Estimator,
    reconfig: Reconfig,
    rt: RtOptions,
    align: Option<Align>,
    /// `operator.setpoint_k`'s steady state (None: the design point).
    setpoint: Option<SteadyPoint>,
}

impl ControllerSetup {
    /// Read, parse and validate a file.
    pub fn load(path: &Path) -> Result<ControllerSetup, ConfigError> {
        let file = path.display().to_string();
        let text = read_file(path)?;
        ControllerSetup::parse(&file, &text)
    }

    /// Parse and validate a file's text. `listen` and `plant` must be given: `{}` is not a
    /// controller config. The defaults of the other fields are safe, but a controller that
    /// binds some default port and commands whatever answers on another is not.
    pub fn parse(file: &str, text: &str) -> Result<ControllerSetup, ConfigError> {
        require_fields(
            file,
            text,
            &[("listen", "\"IP:port\" to bind, or \"fd:N\""), ("plant", "the plant's \"IP:port\"")],
        )?;
        ControllerSetup::new(file, parse_json(file, text)?)
    }

    /// Validate `config` (from `file`, which the errors name) and build what it describes.
    pub fn new(file: &str, config: ControllerConfig) -> Result<ControllerSetup, ConfigError> {
        config.validate(file)?;
        ControllerSetup::in_process(file, config)
    }

    /// What `config` describes for a core run in process (`sim`, a replay, the closed loop
    /// of the tests), checking only the filter, as the core needs: a simulated case may be
    /// `deterministic`, which the daemon refuses, and a recording replays under the rules it
    /// was made with.
    pub fn in_process(
        file: &str,
        config: ControllerConfig,
    ) -> Result<ControllerSetup, ConfigError> {
        let model = config.physical.groups();
        // Beyond the field checks, the filter refuses a P(0) it cannot factor.
        let estimator =
            Estimator::new(&config.filter, model, Vector2::zeros(), config.sample_period_s)
                .map_err(|errors| ConfigError::Invalid { file: file.to_string(), errors })?;
        let c = &config;
        let law = c.control.law(&model);
        let u_bounds = (c.control.u_lower_cal_cm2_s_k, c.control.u_upper_cal_cm2_s_k);
        let settings = CoreSettings {
            mode: c.mode,
            plant: c.plant,
            key: None,
            plausibility: Plausibility {
                temperature_min_k: c.plausibility.temperature_min_k,
                temperature_max_k: c.plausibility.temperature_max_k,
            },
            sample_timeout_ns: c.sample_timeout_ms * 1_000_000,
            plant_command_timeout_ns: c.plant_command_timeout_ms * 1_000_000,
            version: c.protocol.version,
            plant_fail_safe_after_ns: c.plant_fail_safe_after_ms * 1_000_000,
            max_consecutive_misses: c.max_consecutive_misses,
            filter_recovery_samples: c.filter_recovery_samples,
            filter_max_failures: c.filter.failures.max_failures,
            filter_failure_window_s: c.filter.failures.window_s,
            fail_safe_u_cal_cm2_s_k: c.fail_safe_u(),
            open_loop_u_cal_cm2_s_k: c.control.open_loop_u_cal_cm2_s_k,
            u_bounds_cal_cm2_s_k: u_bounds,
            gate: c.innovation_gate.enabled.then(|| InnovationGate {
                r: (c.innovation_gate.noise_sd_k / model.scales.t0).powi(2),
                threshold: c.innovation_gate.threshold,
                max_consecutive: c.innovation_gate.max_consecutive,
            }),
            alarms: c.alarms,
            separatrix: Separatrix::new(&model, model.u_of(u_bounds.0)),
            caution: c.control.caution.map(|k| k.settings(model.scales.residence_time_s)),
        };
        let reconfig = Reconfig {
            law,
            snapshot_every: c.snapshot_every(),
            open_loop_u_cal_cm2_s_k: c.control.open_loop_u_cal_cm2_s_k,
            u_bounds_cal_cm2_s_k: u_bounds,
            alarms: c.alarms,
            separatrix: settings.separatrix,
        };
        let align = c.align.enabled.then_some(Align {
            lead_ns: c.align.lead_us * 1000,
            max_wait_ns: c.align.max_wait_us * 1000,
        });
        let rt = c.rt.options();
        let setpoint =
            c.operator.setpoint_k.and_then(|t| crate::core::operator::steady_state_at(&model, t));
        Ok(ControllerSetup { config, model, settings, estimator, reconfig, rt, align, setpoint })
    }

    /// The configuration (validated, defaults filled in): what the recorder writes and
    /// `check-config` prints.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// The configuration, by value.
    pub fn into_config(self) -> ControllerConfig {
        self.config
    }

    /// The filter's model of the plant (the law's and the reports' units).
    pub fn model(&self) -> Cstr {
        self.model
    }

    /// The settings of the pure core, with `key` for the samples.
    pub fn core_settings(&self, key: Option<Key>) -> CoreSettings {
        CoreSettings { key, ..self.settings.clone() }
    }

    /// The law of Eq. (26) for the CSTR from the control settings.
    pub fn law(&self) -> &BangBang<2, 1> {
        &self.reconfig.law
    }

    /// The run-time part (what SIGHUP may change): what the loop applies, and what a replay
    /// applies at the recorded tick.
    pub fn reconfig(&self) -> Reconfig {
        self.reconfig
    }

    /// The real-time options of the loop thread.
    pub fn rt_options(&self) -> &RtOptions {
        &self.rt
    }

    /// Phase alignment of the ticks to the samples; None: off.
    pub fn align(&self) -> Option<Align> {
        self.align
    }

    /// The core this configuration runs, with `key` for the samples, started at monotonic
    /// `now_ns`.
    pub fn core(&self, key: Option<Key>, now_ns: u64) -> ControllerCore {
        let mut core = ControllerCore::new(
            self.core_settings(key),
            self.estimator.clone(),
            self.reconfig.law,
            self.model,
            now_ns,
        );
        if let Some(p) = self.setpoint {
            core.start_at_setpoint(p);
        }
        core
    }

    /// The limits an operator's request is checked against (`operator`, and the bounds of U
    /// in force: SIGHUP may change them).
    pub fn operator_limits(&self) -> OperatorLimits {
        self.config.operator_limits()
    }

    /// Check that `new` differs from this one only in what can change at run time
    /// ([`RELOADABLE`]); the error names the fields that cannot. The safe state is fixed for
    /// the run: the upper bound of U is the trip's U (and, with `fail_safe_u_cal_cm2_s_k`
    /// null, the fail-safe U), so it is refused by name as turning the trip off is.
    pub fn check_reload(&self, new: &ControllerSetup) -> Result<(), ReloadError> {
        let a = serde_json::to_value(&self.config).unwrap_or_default();
        let b = serde_json::to_value(&new.config).unwrap_or_default();
        let mut fields = Vec::new();
        if let (Some(a), Some(b)) = (a.as_object(), b.as_object()) {
            for (k, va) in a {
                let vb = b.get(k).unwrap_or(&serde_json::Value::Null);
                if k == "control" && va.get("caution") != vb.get("caution") {
                    // The caution's buffers are allocated with the core, off the loop's thread.
                    fields.push("control.caution".to_string());
                    continue;
                }
                if va == vb || k == "stats_interval_s" || k == "control" {
                    continue;
                }
                if k == "alarms" {
                    // Its limits may change; which alarms exist may not.
                    let fixed = self.config.alarms.differences(&new.config.alarms);
                    fields.extend(
                        fixed
                            .into_iter()
                            .filter(|c| !c.reloadable)
                            .map(|c| format!("alarms.{}", c.field)),
                    );
                    continue;
                }
                if k == "log" && va.get("target") == vb.get("target") {
                    continue;
                }
                fields.push(if k == "log" { "log.target".to_string() } else { k.clone() });
            }
        }
        let (old_u, new_u) =
            (self.config.control.u_upper_cal_cm2_s_k, new.config.control.u_upper_cal_cm2_s_k);
        if old_u.to_bits() != new_u.to_bits() {
            let fail_safe = if self.config.fail_safe_u_cal_cm2_s_k.is_none() {
                " and, with fail_safe_u_cal_cm2_s_k null, the fail-safe U"
            } else {
                ""
            };
            fields.push(format!(
                "control.u_upper_cal_cm2_s_k ({old_u} → {new_u}: the trip's U{fail_safe}, fixed \
                 for the run)"
            ));
        }
        if fields.is_empty() { Ok(()) } else { Err(ReloadError::NotReloadable { fields }) }
    }

    /// Check that what an operator has put in force (`op`, from the newest snapshot) is
    /// allowed by this configuration: the set point (its target and where a ramp is) and a
    /// manual U. A reload that would leave the loop holding what the new limits refuse is
    /// refused as a whole.
    pub fn check_in_force(&self, op: &OperatorView) -> Result<(), ReloadError> {
        let model = self.model;
        let limits = self.operator_limits();
        let sp = &op.setpoint;
        for t in [sp.target_k, sp.current_k] {
            let req =
                crate::core::operator::Request::Setpoint { temperature_k: t, ramp_k_per_min: None };
            if let Err(why) = crate::core::operator::validate(req, &model, &limits, 0) {
                return Err(ReloadError::InForce {
                    what: format!("the set point in force, {t} K"),
                    why: why.to_string(),
                });
            }
        }
        if op.authority == crate::core::operator::Authority::Manual {
            let u = op.manual_u_cal_cm2_s_k;
            let req = crate::core::operator::Request::Manual { u_cal_cm2_s_k: u };
            if let Err(why) = crate::core::operator::validate(req, &model, &limits, 0) {
                return Err(ReloadError::InForce {
                    what: format!("the manual U in force, {u}"),
                    why: why.to_string(),
                });
            }
        }
        Ok(())
    }
}

/// The fields SIGHUP may change; anything else needs a restart.
pub const RELOADABLE: [&str; 4] = [
    "log.level",
    "stats_interval_s",
    "control but its u_upper_cal_cm2_s_k and caution",
    "the alarms' limits, deadbands, delays and priorities",
];

/// Why a SIGHUP did not change the running configuration (it keeps running unchanged).
#[derive(Debug, thiserror::Error)]
pub enum ReloadError {
    /// The file does not load.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// It changes fields that only a restart can (named, in the file's order).
    #[error(
        "cannot change at run time: {} (only {} can; restart to apply the rest)",
        .fields.join(", "),
        RELOADABLE.join(", ")
    )]
    NotReloadable {
        /// The fields.
        fields: Vec<String>,
    },
    /// The new limits refuse what an operator has in force.
    #[error(
        "{what} would not be allowed by the new configuration ({why}): move it first, or restart"
    )]
    InForce {
        /// What (the set point in force, the manual U).
        what: String,
        /// Why the new limits refuse it.
        why: String,
    },
    /// The loop's queue of changes is full.
    #[error("the loop has not taken the previous reload yet; try again")]
    Busy,
    /// The new log level cannot be applied.
    #[error("{0}")]
    LogLevel(anyhow::Error),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::service::LogTarget;

    const MINIMAL: &str = r#"{ "listen": "127.0.0.1:0", "plant": "127.0.0.1:9" }"#;

    fn setup(cfg: ControllerConfig) -> ControllerSetup {
        ControllerSetup::new("c.json", cfg).unwrap()
    }

    fn running() -> ControllerSetup {
        ControllerSetup::parse("c.json", MINIMAL).unwrap()
    }

    #[test]
    fn a_reload_that_changes_a_field_fixed_at_start_is_refused_naming_the_field() {
        let old = running();
        let new = setup(ControllerConfig { period_us: 2000, ..old.config().clone() });
        let e = old.check_reload(&new).unwrap_err();
        match &e {
            ReloadError::NotReloadable { fields } => assert_eq!(fields, &["period_us"]),
            other => panic!("{other:?}"),
        }
        assert_eq!(
            e.to_string(),
            "cannot change at run time: period_us (only log.level, stats_interval_s, control but \
             its u_upper_cal_cm2_s_k and caution, the alarms' limits, deadbands, delays and \
             priorities can; restart to apply the rest)"
        );
        // The log's target is fixed too; its level is not. Every fixed field is named.
        let mut cfg = old.config().clone();
        cfg.log.target = LogTarget::Stderr;
        cfg.log.level = "debug".into();
        cfg.sample_timeout_ms += 1;
        let Err(ReloadError::NotReloadable { fields }) = old.check_reload(&setup(cfg)) else {
            panic!("accepted")
        };
        assert_eq!(fields, ["log.target", "sample_timeout_ms"]);
    }

    #[test]
    fn a_reload_of_the_reloadable_fields_is_accepted_and_carries_them_to_the_loop() {
        let old = running();
        let mut cfg = old.config().clone();
        cfg.log.level = "debug".into();
        cfg.stats_interval_s = 2.0;
        cfg.control.u_lower_cal_cm2_s_k = 1e-4;
        let new = setup(cfg);
        old.check_reload(&new).unwrap();
        let r = new.reconfig();
        assert_eq!(r.u_bounds_cal_cm2_s_k, (1e-4, 1.5e-3));
        // The point of no return moves with the least cooling.
        assert_ne!(r.separatrix, old.reconfig().separatrix);
        assert!(r.separatrix.is_some());
        // 2 s of 1 ms ticks.
        assert_eq!(r.snapshot_every, 2000);
        assert_eq!(r.law, new.config().control.law(&new.model()));
        assert_ne!(r.law, *old.law());
    }

    /// The issue's attack: `control.u_upper_cal_cm2_s_k: 0` reloaded while tripped would have
    /// sent the trip's U (and a null fail-safe U) to no cooling. The safe state is fixed for the
    /// run: any change of the upper bound is refused by name, with what it would have changed.
    #[test]
    fn a_reload_may_not_move_the_trips_or_the_fail_safes_u() {
        let old = running();
        // No cooling at all is refused before the comparison: no set point can be held.
        let mut cfg = old.config().clone();
        cfg.control.u_upper_cal_cm2_s_k = 0.0;
        let e = ControllerSetup::new("c.json", cfg).unwrap_err().to_string();
        assert!(e.contains("outside the bounds 0.0000e0..0.0000e0"), "{e}");
        for u in [6e-4, 1e-3, 2e-3] {
            let mut cfg = old.config().clone();
            cfg.control.u_upper_cal_cm2_s_k = u;
            let new = setup(cfg);
            let Err(ReloadError::NotReloadable { fields }) = old.check_reload(&new) else {
                panic!("accepted u_upper {u}")
            };
            assert_eq!(fields.len(), 1);
            assert!(
                fields[0].starts_with(&format!("control.u_upper_cal_cm2_s_k (0.0015 → {u}: the trip's U and, with fail_safe_u_cal_cm2_s_k null, the fail-safe U, fixed for the run)")),
                "{fields:?}"
            );
        }
        // An explicit fail-safe U is fixed as a top-level field; with it the upper bound is
        // the trip's U alone.
        let mut cfg = old.config().clone();
        cfg.fail_safe_u_cal_cm2_s_k = Some(1.5e-3);
        let explicit = setup(cfg.clone());
        let Err(ReloadError::NotReloadable { fields }) = old.check_reload(&explicit) else {
            panic!("accepted")
        };
        assert_eq!(fields, ["fail_safe_u_cal_cm2_s_k"]);
        cfg.control.u_upper_cal_cm2_s_k = 1e-3;
        let lower = setup(cfg.clone());
        let Err(ReloadError::NotReloadable { fields }) = explicit.check_reload(&lower) else {
            panic!("accepted")
        };
        assert_eq!(
            fields,
            ["control.u_upper_cal_cm2_s_k (0.0015 → 0.001: the trip's U, fixed for the run)"]
        );
        let e = explicit.check_reload(&lower).unwrap_err().to_string();
        assert!(e.starts_with("cannot change at run time: control.u_upper_cal_cm2_s_k"), "{e}");
    }

    /// An operator moves an alarm's limit with SIGHUP; turning an alarm, the trip or the
    /// alarms on or off, or a new median length, needs a restart and is refused by name.
    #[test]
    fn a_reload_may_move_the_alarms_limits_but_not_which_alarms_exist() {
        let mut cfg = running().into_config();
        cfg.alarms.enabled = true;
        let old = setup(cfg.clone());
        let mut moved = cfg.clone();
        moved.alarms.estimate_high.limit_k = 472.0;
        moved.alarms.estimate_high_high.on_delay_s = 1.0;
        moved.alarms.filter_inconsistent.hold_s = 30.0;
        let new = setup(moved);
        old.check_reload(&new).unwrap();
        let r = new.reconfig();
        assert_eq!(r.alarms.estimate_high.limit_k, 472.0);
        assert_eq!(r.alarms, new.config().alarms);
        let mut fixed = cfg.clone();
        fixed.alarms.estimate_high_high.enabled = false;
        fixed.alarms.measured_median_samples = 101;
        fixed.alarms.estimate_low.limit_k = 425.0;
        let Err(ReloadError::NotReloadable { fields }) = old.check_reload(&setup(fixed)) else {
            panic!("accepted")
        };
        assert_eq!(fields, ["alarms.measured_median_samples", "alarms.estimate_high_high.enabled"]);
        let mut off = cfg;
        off.alarms.enabled = false;
        let Err(ReloadError::NotReloadable { fields }) = old.check_reload(&setup(off)) else {
            panic!("accepted")
        };
        assert_eq!(fields, ["alarms.enabled"]);
    }

    #[test]
    fn the_setup_refuses_what_validation_refuses_as_a_config_error_naming_the_field() {
        let text = r#"{ "listen": "127.0.0.1:0", "plant": "127.0.0.1:9", "filter": { "m": -1 } }"#;
        match ControllerSetup::parse("c.json", text).unwrap_err() {
            ConfigError::Invalid { file, errors } => {
                assert_eq!(file, "c.json");
                assert_eq!(errors.len(), 1, "{errors:?}");
                assert_eq!(errors[0].field, "filter.m");
            }
            other => panic!("{other:?}"),
        }
        // A file without the addresses is refused before any default is taken.
        let e = ControllerSetup::parse("c.json", "{}").unwrap_err().to_string();
        assert!(e.contains("field `listen`") && e.contains("field `plant`"), "{e}");
        // `deterministic` is for simulation: refused by the daemon's setup, not in process.
        let det = ControllerConfig { mode: ControlMode::Deterministic, ..running().into_config() };
        let e = ControllerSetup::new("c.json", det.clone()).unwrap_err().to_string();
        assert!(e.contains("field `mode`"), "{e}");
        ControllerSetup::in_process("c.json", det).unwrap();
    }

    #[test]
    fn the_core_settings_are_the_configs_in_the_cores_units() {
        let cfg = ControllerConfig {
            sample_timeout_ms: 700,
            plant_command_timeout_ms: 0,
            fail_safe_u_cal_cm2_s_k: Some(1e-3),
            ..running().into_config()
        };
        let s = setup(cfg.clone());
        let c = s.core_settings(None);
        assert_eq!(c.plant, cfg.plant);
        assert_eq!(c.sample_timeout_ns, 700_000_000);
        assert_eq!(c.plant_command_timeout_ns, 0);
        assert_eq!(c.fail_safe_u_cal_cm2_s_k, 1e-3);
        assert_eq!(s.core(None, 0).safe_state_u(), (1.5e-3, 1e-3));
        assert!(c.key.is_none());
        // The gate's R is its σ over the model's temperature scale, squared.
        let g = c.gate.unwrap();
        let t0 = s.model().scales.t0;
        assert_eq!(g.r, (cfg.innovation_gate.noise_sd_k / t0).powi(2));
        assert_eq!(s.align(), None);
        let aligned = setup(ControllerConfig {
            align: AlignSpec { enabled: true, lead_us: 40, max_wait_us: 200 },
            ..cfg
        });
        assert_eq!(aligned.align(), Some(Align { lead_ns: 40_000, max_wait_ns: 200_000 }));
    }

    #[test]
    fn two_cores_of_one_setup_start_alike() {
        let s = running();
        let (a, b) = (s.core(None, 5), s.core(None, 5));
        assert_eq!(a.estimate(), b.estimate());
        assert_eq!(
            a.estimate(),
            ControllerSetup::parse("c.json", MINIMAL).unwrap().core(None, 5).estimate()
        );
    }

    /// The issue's defect: T^d moved to 450 K with c^d and U^d left at the 460.91 K design
    /// point was accepted, and the loop ended 1.88 K off. Refused now, naming a consistent
    /// design point (which is accepted) and the set point that does the job.
    #[test]
    fn an_inconsistent_design_point_is_refused_naming_the_consistent_one() {
        let base = running().into_config();
        check_design_point(&base.physical).unwrap();
        let mut cfg = base.clone();
        cfg.physical.desired_temperature_k = 450.0;
        let e = ControllerSetup::new("c.json", cfg.clone()).unwrap_err().to_string();
        assert!(e.contains("field `physical.desired_temperature_k`"), "{e}");
        assert!(e.contains("operator.setpoint_k = 450"), "{e}");
        let p = crate::core::operator::steady_state_at(&cfg.physical.groups(), 450.0).unwrap();
        cfg.physical.desired_concentration_mol_cm3 = p.concentration_mol_cm3;
        cfg.physical.design_u_cal_cm2_s_k = p.u_cal_cm2_s_k;
        cfg.physical.heat_removal_group *= p.u;
        for v in [p.concentration_mol_cm3, p.u_cal_cm2_s_k] {
            assert!(e.contains(&format!("{v:.4e}")), "{v:.4e} named in {e}");
        }
        ControllerSetup::new("c.json", cfg).unwrap();
        // The model's own physics (k/U^d) is unchanged by such a move: same steady state.
        let m = base.physical.groups();
        let q = crate::core::operator::steady_state_at(&m, 450.0).unwrap();
        assert!((q.u_cal_cm2_s_k / p.u_cal_cm2_s_k - 1.0).abs() < 1e-12);
    }

    #[test]
    fn an_initial_set_point_is_checked_like_a_command_and_the_core_starts_at_it() {
        let mut cfg = running().into_config();
        cfg.operator.setpoint_k = Some(450.0);
        let s = setup(cfg.clone());
        let core = s.core(None, 0);
        let v = core.operator_view();
        assert_eq!((v.setpoint.current_k, v.setpoint.target_k, v.applied), (450.0, 450.0, 0));
        cfg.operator.setpoint_k = Some(495.0);
        let e = ControllerSetup::new("c.json", cfg.clone()).unwrap_err().to_string();
        assert!(e.contains("field `operator.setpoint_k`") && e.contains("448..465"), "{e}");
        cfg.operator = OperatorSpec {
            setpoint_min_k: 500.0,
            setpoint_max_k: 450.0,
            max_ramp_k_per_min: 0.0,
            setpoint_k: None,
            ..OperatorSpec::default()
        };
        let e = ControllerSetup::new("c.json", cfg).unwrap_err().to_string();
        assert!(e.contains("field `operator.setpoint_max_k`") && e.contains("[500, 5000]"), "{e}");
        assert!(
            e.contains("field `operator.max_ramp_k_per_min`") && e.contains("[0.01, 6000]"),
            "{e}"
        );
        // No set point configured: the design point, the law exactly as configured.
        let s = running();
        assert_eq!(s.core(None, 0).operator_view().setpoint.current_k, 460.91);
        assert_eq!(s.operator_limits().u_bounds_cal_cm2_s_k, (0.0, 1.5e-3));
    }

    /// The issue's case: `operator.setpoint_max_k: 500` with the trip at 480 K was accepted.
    /// Held at 500 K the loop is past every high limit; refused naming each limit it reaches
    /// with its margin, and the farthest set point allowed. The low end alike; with the alarms
    /// off there is nothing to reach.
    #[test]
    fn a_set_point_range_that_reaches_an_alarm_limit_is_refused_naming_limits_and_margins() {
        let shipped = ControllerSetup::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("config/controller.json"),
        )
        .unwrap()
        .into_config();
        let mut cfg = shipped.clone();
        cfg.operator.setpoint_max_k = 500.0;
        let e = ControllerSetup::new("c.json", cfg).unwrap_err().to_string();
        for want in [
            "field `operator.setpoint_max_k` = 500: allowed: at most 465 K",
            "alarms.estimate_high.limit_k (470 K) less operator.estimate_margin_k (5 K)",
            "alarms.estimate_high_high.limit_k (480 K) less operator.estimate_margin_k (5 K)",
            "alarms.measured_high.limit_k (490 K) less operator.measured_margin_k (18 K)",
            "alarms.measured_high_high.limit_k (500 K) less operator.measured_margin_k (18 K)",
        ] {
            assert!(e.contains(want), "{want} in {e}");
        }
        let mut cfg = shipped.clone();
        cfg.operator.setpoint_min_k = 440.0;
        let e = ControllerSetup::new("c.json", cfg).unwrap_err().to_string();
        assert!(
            e.contains("field `operator.setpoint_min_k` = 440: allowed: at least 448 K: a set point keeps clear of alarms.measured_low.limit_k (430 K) plus operator.measured_margin_k (18 K)"),
            "{e}"
        );
        // A trip lowered into the range is refused as well: the same check, from the other end.
        let mut cfg = shipped.clone();
        cfg.alarms.estimate_high_high.limit_k = 468.0;
        cfg.alarms.estimate_high.limit_k = 466.0;
        let e = ControllerSetup::new("c.json", cfg).unwrap_err().to_string();
        assert!(e.contains("field `operator.setpoint_max_k` = 465: allowed: at most 461 K"), "{e}");
        // The design point is the start when no set point is given: it must keep clear too.
        let mut cfg = shipped.clone();
        cfg.alarms.estimate_high.limit_k = 462.0;
        cfg.operator.setpoint_max_k = 457.0;
        let e = ControllerSetup::new("c.json", cfg).unwrap_err().to_string();
        assert!(e.contains("field `operator.setpoint_k` = null: allowed: a set point to start at that can be held (null starts at the design point"), "{e}");
        // Alarms off: the range may be as wide as the reactor allows.
        let mut cfg = shipped;
        cfg.alarms.enabled = false;
        (cfg.operator.setpoint_min_k, cfg.operator.setpoint_max_k) = (430.0, 490.0);
        ControllerSetup::new("c.json", cfg).unwrap();
    }

    #[test]
    fn the_shipped_configs_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
        for f in ["controller.json", "reactor2.json"] {
            ControllerSetup::load(&dir.join(f)).unwrap_or_else(|e| panic!("{e}"));
        }
    }
}
