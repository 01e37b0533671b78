//! The plant's configuration file, [`PlantConfig`], its validation, and the [`PlantSetup`]
//! the daemon and the closed loop build their plant from.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::core::config::{ConfigError, PlantSpec, Validator, parse_json, require_fields};
use crate::core::model::cstr::Cstr;
use crate::core::noise::{Noise, NoiseModel};
use crate::core::plant::{PlantCore, PlantSettings};
use crate::core::plant_tick::{PlantClock, PlantTick, SampleGrid};
use crate::core::protocol::{CommandLimits, Key};
use crate::runtime::files::read_file;
use crate::runtime::net::Endpoint;
use crate::runtime::os::RtOptions;

use super::Faults;

/// The plant simulator's configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    /// The socket to bind: `IP:port` or `fd:N`.
    pub listen: Endpoint,
    /// The controller's address: where samples go, the only source of commands accepted.
    pub controller: SocketAddr,
    /// The true plant.
    pub plant: PlantSpec,
    /// Measurement noise.
    pub noise: NoiseModel,
    /// Seed of the noise.
    pub seed: u64,
    /// Plant time between samples, s.
    pub sample_period_s: f64,
    /// Plant seconds per wall second (1: real time).
    pub time_scale: f64,
    /// Plant time to run, s; null: until SIGTERM.
    pub duration_s: Option<f64>,
    /// U before the first command.
    pub initial_u_cal_cm2_s_k: f64,
    /// No command for this long (wall): hold, then go to the fail-safe U, ms.
    pub command_timeout_ms: u64,
    /// U on timeout; default: `u_max_cal_cm2_s_k` (maximum cooling).
    pub fail_safe_u_cal_cm2_s_k: Option<f64>,
    /// Smallest U accepted from a command.
    pub u_min_cal_cm2_s_k: f64,
    /// Largest U accepted from a command.
    pub u_max_cal_cm2_s_k: f64,
    /// Per-sample record (true state, measurement, applied U) as CSV.
    pub record_path: Option<PathBuf>,
    /// Summary JSON written on exit.
    pub summary_path: Option<PathBuf>,
    /// A line on the plant's state and counters every this many wall seconds.
    pub stats_interval_s: f64,
    /// HMAC-SHA256 key file; null: unauthenticated.
    pub key_file: Option<PathBuf>,
    /// Faults injected into the sample stream.
    pub faults: Faults,
    /// A fault of the actuator or of its read-back, for tests of the controller's read-back
    /// check (`core::faults::ActuatorFault`; null: none).
    pub actuator_fault: Option<crate::core::faults::ActuatorFault>,
    /// The wire protocol: `version` 1, 2 or `"auto"` (docs/PROTOCOL.md).
    pub protocol: crate::core::protocol::ProtocolSpec,
    /// Logging.
    pub log: crate::runtime::service::LogSpec,
    /// Real-time options of the plant's thread (same fields as the controller's `rt`; the
    /// plant's own timing drives the sample stream a HIL run measures).
    pub rt: crate::runtime::os::RtSpec,
    /// The HTTP endpoint (`/metrics`; `runtime::http`, docs/OPERATING.md); off by default.
    pub http: crate::runtime::net::HttpSpec,
}

impl Default for PlantConfig {
    fn default() -> Self {
        PlantConfig {
            listen: Endpoint::Addr(([127, 0, 0, 1], 9101).into()),
            controller: ([127, 0, 0, 1], 9100).into(),
            plant: PlantSpec::default(),
            noise: NoiseModel::ModelI {},
            seed: 1,
            sample_period_s: 0.1,
            time_scale: 1.0,
            duration_s: None,
            initial_u_cal_cm2_s_k: 5e-4,
            command_timeout_ms: 1000,
            fail_safe_u_cal_cm2_s_k: None,
            u_min_cal_cm2_s_k: 0.0,
            u_max_cal_cm2_s_k: 1.5e-3,
            record_path: None,
            summary_path: None,
            stats_interval_s: 10.0,
            key_file: None,
            faults: Faults::default(),
            actuator_fault: None,
            protocol: crate::core::protocol::ProtocolSpec::default(),
            log: crate::runtime::service::LogSpec::default(),
            rt: crate::runtime::os::RtSpec {
                prefault_stack_kib: 0,
                ..crate::runtime::os::RtSpec::default()
            },
            http: crate::runtime::net::HttpSpec::default(),
        }
    }
}

impl PlantConfig {
    /// Read, parse and validate a file.
    pub fn load(path: &Path) -> Result<PlantConfig, ConfigError> {
        let file = path.display().to_string();
        let text = read_file(path)?;
        let cfg = PlantConfig::parse(&file, &text)?;
        cfg.validate(&file)?;
        Ok(cfg)
    }

    /// Parse a file's text (not yet validated). `listen` and `controller` must be given: the
    /// other fields have defaults, but an empty file is far more likely a mistake than a wish
    /// for the default addresses.
    pub fn parse(file: &str, text: &str) -> Result<PlantConfig, ConfigError> {
        require_fields(
            file,
            text,
            &[
                ("listen", "\"IP:port\" to bind, or \"fd:N\""),
                ("controller", "the controller's \"IP:port\""),
            ],
        )?;
        parse_json(file, text)
    }

    /// Check every field.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let mut v = Validator::default();
        self.plant.validate(&mut v, "plant.");
        match self.noise {
            NoiseModel::ModelII { sigma } => v.range("noise.sigma", sigma, 0.0, 10.0),
            NoiseModel::Gaussian { sigma_k } => v.range("noise.sigma_k", sigma_k, 0.0, 1000.0),
            _ => {}
        }
        v.range("sample_period_s", self.sample_period_s, 1e-4, 100.0);
        v.range("time_scale", self.time_scale, 1e-3, 1e4);
        // The wall-time sample period, only from two valid values: a bad one is reported once,
        // as itself, not again as a time_scale derived from it.
        if !v.failed("sample_period_s")
            && !v.failed("time_scale")
            && self.sample_period_s / self.time_scale < 50e-6
        {
            v.fail(
                "time_scale",
                self.time_scale,
                format!("at most sample_period_s / 50 µs = {}", self.sample_period_s / 50e-6),
            );
        }
        if let Some(d) = self.duration_s {
            v.range_open_low("duration_s", d, 0.0, 1e7);
        }
        let umax = crate::core::config::U_MAX_CAL_CM2_S_K;
        v.range("u_min_cal_cm2_s_k", self.u_min_cal_cm2_s_k, 0.0, umax);
        let u_min = if v.failed("u_min_cal_cm2_s_k") { 0.0 } else { self.u_min_cal_cm2_s_k };
        v.range("u_max_cal_cm2_s_k", self.u_max_cal_cm2_s_k, u_min, umax);
        v.range("initial_u_cal_cm2_s_k", self.initial_u_cal_cm2_s_k, 0.0, umax);
        if let Some(u) = self.fail_safe_u_cal_cm2_s_k {
            v.range("fail_safe_u_cal_cm2_s_k", u, 0.0, umax);
        }
        v.int_range("command_timeout_ms", self.command_timeout_ms, 1, 3_600_000);
        if let Some(f) = &self.actuator_fault {
            f.validate(&mut v, "actuator_fault.");
            if let crate::core::faults::ActuatorFault::Stuck { u_cal_cm2_s_k: u, .. } = f {
                v.range("actuator_fault.u_cal_cm2_s_k", *u, u_min, self.u_max_cal_cm2_s_k);
            }
        }
        v.path("record_path", self.record_path.as_deref());
        v.path("summary_path", self.summary_path.as_deref());
        v.path("key_file", self.key_file.as_deref());
        // A line of stats every 0.1 s at most: a tiny interval floods the log.
        v.range("stats_interval_s", self.stats_interval_s, 0.1, 86_400.0);
        if self.listen == Endpoint::Addr(self.controller) {
            v.fail(
                "listen",
                self.controller,
                "an address other than `controller`'s: listen is this plant's socket, \
                 controller the controller's (the plant would sample to itself)",
            );
        }
        self.faults.validate(&mut v, "faults.");
        self.log.validate(&mut v);
        self.rt.validate(&mut v);
        self.http.validate(&mut v);
        if self.rt.spin_us != 0 {
            v.fail("rt.spin_us", self.rt.spin_us, "0 (only the controller's loop spins)");
        }
        v.finish(file)
    }

    pub(crate) fn fail_safe_u(&self) -> f64 {
        self.fail_safe_u_cal_cm2_s_k.unwrap_or(self.u_max_cal_cm2_s_k)
    }

    /// The settings of the pure core, with `key` for the commands.
    pub fn core_settings(&self, key: Option<Key>) -> PlantSettings {
        PlantSettings {
            controller: self.controller,
            key,
            limits: CommandLimits { u_min: self.u_min_cal_cm2_s_k, u_max: self.u_max_cal_cm2_s_k },
            command_timeout_ns: self.command_timeout_ms * 1_000_000,
            fail_safe_u_cal_cm2_s_k: self.fail_safe_u(),
            initial_u_cal_cm2_s_k: self.initial_u_cal_cm2_s_k,
            max_step_s: self.sample_period_s / f64::from(self.plant.substeps.max(1)),
            version: self.protocol.version,
        }
    }

    /// The plant core this configuration runs, started at monotonic `now_ns`: the true CSTR
    /// in its initial state, its noise seeded.
    pub fn core(&self, key: Option<Key>, now_ns: u64) -> PlantCore {
        let model = self.plant.physical.groups();
        let x0 = model
            .to_state(self.plant.initial_concentration_mol_cm3, self.plant.initial_temperature_k);
        let noise = Noise::new(self.noise, model.psi, model.scales.t0, self.seed);
        PlantCore::new(self.core_settings(key), model, x0, noise, now_ns)
            .with_parameter_steps(self.plant.steps())
            .with_actuator_fault(self.actuator_fault)
    }

    /// Wall ns between samples.
    pub fn sample_period_ns(&self) -> u64 {
        (self.sample_period_s / self.time_scale * 1e9).round() as u64
    }
}

/// A plant configuration validated once, with what the plant's tick and its driver take from
/// it in their own units: the sample grid, the plant-time map, the fault injector, the
/// real-time options (as the controller's `ControllerSetup`).
#[derive(Debug, Clone)]
pub struct PlantSetup {
    config: PlantConfig,
    model: Cstr,
    grid: SampleGrid,
    rt: RtOptions,
}

impl PlantSetup {
    /// Read, parse and validate a file.
    pub fn load(path: &Path) -> Result<PlantSetup, ConfigError> {
        Ok(PlantSetup::in_process(PlantConfig::load(path)?))
    }

    /// Validate `config` (`file` names it in the errors).
    pub fn new(file: &str, config: PlantConfig) -> Result<PlantSetup, ConfigError> {
        config.validate(file)?;
        Ok(PlantSetup::in_process(config))
    }

    /// What `config` describes for a plant run in process (the closed loop of `sim` and the
    /// tests), not validated: the plant core takes any configuration, and a simulated case
    /// may set what the daemon refuses.
    pub fn in_process(config: PlantConfig) -> PlantSetup {
        let grid = SampleGrid {
            period_s: config.sample_period_s,
            period_ns: config.sample_period_ns(),
            last_sample: config.duration_s.map(|d| (d / config.sample_period_s).round() as u64),
        };
        PlantSetup { model: config.plant.physical.groups(), grid, rt: config.rt.options(), config }
    }

    /// The configuration (defaults filled in).
    pub fn config(&self) -> &PlantConfig {
        &self.config
    }

    /// The true plant's model (its units for the record and the logs).
    pub fn model(&self) -> Cstr {
        self.model
    }

    /// The sample grid: the period in plant seconds and in wall ns, the last sample.
    pub fn grid(&self) -> SampleGrid {
        self.grid
    }

    /// The daemon's plant time: wall time since the start times `time_scale`.
    pub fn clock(&self) -> PlantClock {
        PlantClock::Scaled { scale: self.config.time_scale }
    }

    /// The faults injected into the samples sent.
    pub fn faults(&self) -> &Faults {
        &self.config.faults
    }

    /// The real-time options of the plant's thread.
    pub fn rt_options(&self) -> &RtOptions {
        &self.rt
    }

    /// The plant core, with `key` for the commands, started at monotonic `now_ns`
    /// ([`PlantConfig::core`]).
    pub fn core(&self, key: Option<Key>, now_ns: u64) -> PlantCore {
        self.config.core(key, now_ns)
    }

    /// The daemon's tick: the core started at `start_ns` (its sample 0), samples and commands
    /// signed with `key`, on the scaled wall clock, with the configuration's faults.
    pub fn tick(&self, key: Option<Key>, start_ns: u64) -> PlantTick {
        let core = self.core(key.clone(), start_ns);
        PlantTick::new(core, key, start_ns, self.grid, self.clock(), Some(self.faults()))
    }
}
