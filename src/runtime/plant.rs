//! The plant simulator process: the true CSTR in (scaled) real time behind a UDP socket.
//!
//! Periodic on absolute deadlines like the controller: sample k leaves at wall time
//! start + k·sample_period/time_scale. Between samples the thread waits on the socket (ppoll,
//! ns resolution) and applies each command on receipt, integrating the plant up to the
//! plant time of its arrival first. Faults (loss, duplication, reordering, delay) can be
//! injected into the sample stream for tests.

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::core::config::{ConfigError, PlantSpec, Validator, parse_json, require_fields};
use crate::core::faults::FaultQueue;
use crate::core::noise::{Noise, NoiseModel};
use crate::core::protocol::{CommandLimits, Key, MAX_DATAGRAM};
use crate::runtime::files::read_file;
use crate::runtime::net::{self, Endpoint};
use crate::runtime::os;
use crate::runtime::stats::Percentiles;

use crate::core::plant::{PlantCore, PlantMode, PlantSettings};

pub use crate::core::faults::Faults;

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

    fn fail_safe_u(&self) -> f64 {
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

/// The plant's run summary (`summary_path`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlantSummary {
    /// Samples produced (before faults).
    pub samples: u64,
    /// Datagrams sent (after faults).
    pub datagrams_sent: u64,
    /// Samples made before the controller's version was known (on `auto`: version 2 and,
    /// after docs/PROTOCOL.md's looking, both; a version-1 controller refuses the version-2
    /// ones).
    #[serde(default)]
    pub samples_before_peer: u64,
    /// Samples dropped by fault injection.
    pub faults_dropped: u64,
    /// Samples duplicated.
    pub faults_duplicated: u64,
    /// Samples reordered.
    pub faults_reordered: u64,
    /// Samples delayed.
    pub faults_delayed: u64,
    /// Send errors.
    pub send_errors: u64,
    /// Commands applied.
    pub commands_ok: u64,
    /// Commands in fail-safe mode among them.
    pub commands_fail_safe: u64,
    /// Commands rejected, by reason (non-zero only).
    pub commands_rejected_by_reason: std::collections::BTreeMap<String, u64>,
    /// Times the plant went fail-safe on timeout.
    pub timeouts: u64,
    /// Controller sessions seen.
    pub controller_sessions: u64,
    /// Samples sent later than their slot by more than one period.
    pub late_samples: u64,
    /// Sample sent → first command answering it received, µs.
    pub round_trip_us: Percentiles,
    /// Plant time reached, s.
    pub plant_time_s: f64,
    /// Final true temperature, K.
    pub final_temperature_k: f64,
    /// Final U.
    pub final_u_cal_cm2_s_k: f64,
    /// Final mode.
    pub final_mode: String,
    /// Plant seconds per wall second.
    pub time_scale: f64,
}

/// The plant's state and counters for observers off its loop (the HTTP endpoint,
/// `runtime::http`): `Copy`, pushed once per sample through a wait-free queue.
#[derive(Debug, Clone, Copy)]
pub struct PlantView {
    /// The core's counters.
    pub counters: crate::core::plant::PlantCounters,
    /// Samples produced (before faults).
    pub samples: u64,
    /// Datagrams sent (after faults).
    pub datagrams_sent: u64,
    /// Send errors.
    pub send_errors: u64,
    /// Samples sent later than their slot by more than one period.
    pub late_samples: u64,
    /// Plant time, s.
    pub plant_time_s: f64,
    /// True temperature, K.
    pub temperature_k: f64,
    /// True concentration, mol/cm³.
    pub c_mol_cm3: f64,
    /// The temperature last sent (with its noise), K.
    pub measured_temperature_k: f64,
    /// U in force, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// Why that U.
    pub mode: PlantMode,
    /// Sample sent → first command answering it received.
    pub round_trip: crate::runtime::stats::Buckets,
}

/// The plant loop's end of the observers' queue ([`publisher`]).
#[derive(Debug)]
pub struct PlantPublisher(rtrb::Producer<PlantView>);

/// The observers' end: the newest [`PlantView`] the plant pushed.
#[derive(Debug)]
pub struct PlantPublished(std::sync::Mutex<(rtrb::Consumer<PlantView>, Option<PlantView>)>);

impl PlantPublisher {
    /// Offer `view` to the observers; a full queue (no observer reading) skips it, never
    /// waits. (The plant's loop, once per sample; a test, with a view of its own.)
    pub fn publish(&mut self, view: PlantView) {
        let _ = self.0.push(view);
    }
}

/// A queue from the plant's loop to observers.
pub fn publisher() -> (PlantPublisher, PlantPublished) {
    // A few slots: an observer reads only the newest; a full queue skips a push, never waits.
    let (tx, rx) = rtrb::RingBuffer::new(8);
    (PlantPublisher(tx), PlantPublished(std::sync::Mutex::new((rx, None))))
}

impl PlantPublished {
    /// The newest view (None before the first sample).
    pub fn newest(&self) -> Option<PlantView> {
        let mut g = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let (rx, newest) = &mut *g;
        while let Ok(v) = rx.pop() {
            *newest = Some(v);
        }
        *newest
    }
}

/// One encoded sample (held back or delayed by the fault injector).
#[derive(Debug, Clone, Copy)]
struct Pending {
    len: usize,
    buf: [u8; MAX_DATAGRAM],
}

/// Run the plant on a bound socket until the duration is reached or `stop` is set.
/// `publish`: where observers (the HTTP endpoint) get the plant's state, once per sample.
pub fn run(
    cfg: &PlantConfig,
    socket: UdpSocket,
    stop: Arc<AtomicBool>,
    mut publish: Option<PlantPublisher>,
) -> Result<PlantSummary> {
    let model = cfg.plant.physical.groups();
    let key = crate::runtime::files::resolve_key(cfg.key_file.as_deref(), "commands and samples")?;
    let applied = cfg
        .rt
        .options()
        .apply_to_current_thread()
        .map_err(|e| anyhow::anyhow!("real-time set-up of the plant failed: {e}"))?;
    // Held until the plant returns.
    let _pm_qos =
        cfg.rt.hold_cpu_dma_latency().map_err(|e| anyhow::anyhow!("rt.cpu_dma_latency_us: {e}"))?;
    let start = os::monotonic_now_ns() + 5_000_000;
    let mut core = cfg.core(key.clone(), start);
    // Both outputs are opened now (a previous run's kept as NAME.1): a path that cannot be
    // written stops the start, not the end.
    let mut record = match &cfg.record_path {
        Some(p) => {
            let f = crate::runtime::files::create_run_output(p)
                .with_context(|| format!("record_path {}: cannot create", p.display()))?;
            Some(csv::Writer::from_writer(f))
        }
        None => None,
    };
    let summary_file = match &cfg.summary_path {
        Some(p) => Some(
            crate::runtime::files::create_run_output(p)
                .with_context(|| format!("summary_path {}: cannot create", p.display()))?,
        ),
        None => None,
    };
    let period_ns = cfg.sample_period_ns();
    let plant_time_at = |now_ns: u64| now_ns.saturating_sub(start) as f64 * 1e-9 * cfg.time_scale;
    let n_samples = cfg.duration_s.map(|d| (d / cfg.sample_period_s).round() as u64);
    let mut rtt = crate::runtime::stats::latency_histogram();
    let mut rtt_buckets = crate::runtime::stats::Buckets::default();
    let mut faults = FaultQueue::<Pending>::new(&cfg.faults);
    let (mut sent, mut send_errors, mut late) = (0u64, 0u64, 0u64);
    let mut samples_before_peer = 0u64;
    let mut buf = [0u8; MAX_DATAGRAM + 1];
    let send = |socket: &UdpSocket, b: &[u8], sent: &mut u64, errors: &mut u64| {
        if socket.send_to(b, cfg.controller).is_ok() {
            *sent += 1;
        } else {
            *errors += 1;
        }
    };
    tracing::info!(
        listen = %socket.local_addr().map_or("?".into(), |a| a.to_string()),
        controller = %cfg.controller,
        time_scale = cfg.time_scale,
        sample_period_s = cfg.sample_period_s,
        noise = cfg.noise.label(),
        rt = %applied,
        cpu_dma_latency_us = cfg.rt.cpu_dma_latency_us,
        "plant running"
    );
    crate::runtime::service::notify(&[
        sd_notify::NotifyState::Ready,
        sd_notify::NotifyState::Status("running"),
    ]);
    let mut key_notice = crate::runtime::human::KeyNotice::new(crate::runtime::human::Side::Plant);
    let stats_every_ns = (cfg.stats_interval_s * 1e9) as u64;
    let mut next_stats_ns = start + stats_every_ns;
    let mut k: u64 = 0;
    let mut peer_version = None;
    let mut said_old_session = false;
    // Whether a command was ever applied: before the first, the fail-safe U after the timeout
    // is the start-up's (info); after it, a controller that stopped (warning).
    let mut commanded_before = false;
    let mut silence = crate::runtime::human::Silence::of("command", cfg.controller, start);
    loop {
        if stop.load(Ordering::Relaxed) || n_samples.is_some_and(|n| k > n) {
            break;
        }
        let deadline = start + k * period_ns;
        // Wait for the slot, applying commands as they arrive and releasing delayed samples.
        loop {
            let now = os::monotonic_now_ns();
            faults
                .release_due(now, |p| send(&socket, &p.buf[..p.len], &mut sent, &mut send_errors));
            if now >= deadline || stop.load(Ordering::Relaxed) {
                break;
            }
            let wake = faults.next_due().map_or(deadline, |d| d.min(deadline));
            if net::wait_readable_until(&socket, wake.min(now + 100_000_000)) {
                while let Ok((n, src)) = socket.recv_from(&mut buf) {
                    let now = os::monotonic_now_ns();
                    let t = plant_time_at(now).min(k as f64 * cfg.sample_period_s);
                    let was = core.mode();
                    let ok_before = core.counters().commands_ok;
                    if let Ok(Some(r)) = core.handle_datagram(&buf[..n], src, now, t) {
                        rtt.saturating_record(r.max(1));
                        rtt_buckets.record(r.max(1));
                    }
                    if core.counters().commands_ok > ok_before {
                        silence.on_sample(now);
                    }
                    if was != PlantMode::Commanded && core.mode() == PlantMode::Commanded {
                        let plant_time_s = crate::runtime::human::round_to(t, 6);
                        let sessions = core.counters().sessions;
                        if commanded_before {
                            tracing::warn!(
                                u_cal_cm2_s_k = core.u(),
                                plant_time_s,
                                controller_sessions = sessions,
                                "a command again: plant leaves its fail-safe U"
                            );
                        } else {
                            // The start-up: the controller's first command, a normal state.
                            tracing::info!(
                                u_cal_cm2_s_k = core.u(),
                                plant_time_s,
                                controller_sessions = sessions,
                                "the controller's first command: plant follows its commands"
                            );
                        }
                        commanded_before = true;
                    }
                }
            }
        }
        let now = os::monotonic_now_ns();
        if now > deadline + period_ns {
            late += 1;
        }
        let t_k = k as f64 * cfg.sample_period_s;
        if core.poll_timeout(now, t_k.min(plant_time_at(now))) {
            let plant_time_s = crate::runtime::human::round_to(t_k, 6);
            if commanded_before {
                tracing::warn!(
                    timeout_ms = cfg.command_timeout_ms,
                    fail_safe_u_cal_cm2_s_k = cfg.fail_safe_u(),
                    plant_time_s,
                    "no command within the timeout: plant at its fail-safe U"
                );
            } else {
                // No controller yet: what a plant started first (as README says) does, not a
                // fault. A controller that does not come is warned of below (`silence`).
                tracing::info!(
                    timeout_ms = cfg.command_timeout_ms,
                    fail_safe_u_cal_cm2_s_k = cfg.fail_safe_u(),
                    plant_time_s,
                    "no command yet from the controller at {}: plant at its fail-safe U until \
                     the first",
                    cfg.controller
                );
            }
        }
        if let Some(w) = silence.poll(now) {
            tracing::warn!(controller = %cfg.controller, "{w}");
        }
        core.advance_to(t_k);
        if let Some((reason, w)) =
            key_notice.check(&core.counters().rejected, core.counters().commands_ok)
        {
            tracing::warn!(key_mismatch = reason, "{w}");
        }
        let old_sessions = core.counters().rejected.get(crate::core::protocol::Reject::OldSession);
        if old_sessions > 0 && !said_old_session {
            said_old_session = true;
            let w = crate::runtime::human::old_session_notice(crate::runtime::human::Side::Plant);
            tracing::warn!(old_session = old_sessions, "{w}");
        }
        if now >= next_stats_ns {
            next_stats_ns = now + stats_every_ns;
            tracing::info!("{}", status_line(&core, &model, sent));
        }
        let sample = core.make_sample(now, os::realtime_now_unix_ns());
        let mut p = Pending { len: 0, buf: [0u8; MAX_DATAGRAM] };
        p.len = core.encode_sample(&sample, key.as_ref(), &mut p.buf);
        samples_before_peer += u64::from(!core.negotiation().knows_peer());
        if let Some(v) = core.peer_version()
            && Some(v) != peer_version
        {
            peer_version = Some(v);
            let how = if core.negotiation().looked() {
                format!(
                    " (it answered none of the first {} samples in version 2: found by \
                     sending version 1 as well)",
                    crate::core::protocol::PROBE_AFTER
                )
            } else {
                String::new()
            };
            tracing::info!(
                peer_version = v,
                protocol_version = cfg.protocol.version.describe(),
                "the controller speaks protocol version {v}{how}"
            );
        }
        // The round trip starts when the datagram leaves, not before the plant's own work.
        core.mark_sent(sample.seq, os::monotonic_now_ns());
        let went = faults
            .offer(k, now, p, |p| send(&socket, &p.buf[..p.len], &mut sent, &mut send_errors))
            .went();
        if let Some(w) = &mut record {
            let x = core.state();
            w.serialize(RecordRow {
                t_s: t_k,
                c_mol_cm3: model.concentration(x[0]),
                temperature_k: model.temperature(x[1]),
                measured_temperature_k: sample.temperature_k,
                u_cal_cm2_s_k: core.u(),
                plant_mode: core.mode(),
                last_command_seq: core.last_command_seq(),
                sent: u8::from(went),
            })
            // Each row goes out whole, in one write, as it is made: a killed plant leaves
            // every row before it complete.
            .and_then(|()| w.flush().map_err(csv::Error::from))
            .context("writing the plant record")?;
        }
        if let Some(p) = &mut publish {
            let x = core.state();
            p.publish(PlantView {
                counters: *core.counters(),
                samples: k + 1,
                datagrams_sent: sent,
                send_errors,
                late_samples: late,
                plant_time_s: t_k,
                temperature_k: model.temperature(x[1]),
                c_mol_cm3: model.concentration(x[0]),
                measured_temperature_k: sample.temperature_k,
                u_cal_cm2_s_k: core.u(),
                mode: core.mode(),
                round_trip: rtt_buckets,
            });
        }
        k += 1;
    }
    crate::runtime::service::notify(&[sd_notify::NotifyState::Stopping]);
    if let Some(mut w) = record {
        w.flush().context("writing the plant record")?;
    }
    let c = core.counters();
    let fc = faults.counts();
    let summary = PlantSummary {
        samples: k,
        datagrams_sent: sent,
        samples_before_peer,
        faults_dropped: fc.dropped,
        faults_duplicated: fc.duplicated,
        faults_reordered: fc.reordered,
        faults_delayed: fc.delayed,
        send_errors,
        commands_ok: c.commands_ok,
        commands_fail_safe: c.commands_fail_safe,
        commands_rejected_by_reason: c
            .rejected
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(r, n)| (r.to_string(), n))
            .collect(),
        timeouts: c.timeouts,
        controller_sessions: c.sessions,
        late_samples: late,
        round_trip_us: crate::runtime::stats::percentiles(&rtt),
        plant_time_s: core.time_s(),
        final_temperature_k: model.temperature(core.state()[1]),
        final_u_cal_cm2_s_k: core.u(),
        final_mode: core.mode().as_str().to_string(),
        time_scale: cfg.time_scale,
    };
    if let (Some(p), Some(mut f)) = (&cfg.summary_path, summary_file) {
        use std::io::Write as _;
        f.write_all((serde_json::to_string_pretty(&summary)? + "\n").as_bytes())
            .with_context(|| format!("cannot write summary {}", p.display()))?;
    }
    tracing::info!(
        samples = summary.samples,
        commands_ok = summary.commands_ok,
        timeouts = summary.timeouts,
        round_trip_p50_us = summary.round_trip_us.p50,
        final_temperature_k = crate::runtime::human::round_to(summary.final_temperature_k, 4),
        "plant stopped"
    );
    Ok(summary)
}

/// The plant's periodic line: its state and counters, rounded for a person.
fn status_line(core: &PlantCore, model: &crate::core::model::cstr::Cstr, sent: u64) -> String {
    use crate::runtime::human::sig;
    let x = core.state();
    let c = core.counters();
    format!(
        "plant t {} s: T {} K, c {} mol/cm³, U {} cal/(cm² s K) ({}); samples sent {sent}, \
         commands {} ok, {} rejected, timeouts {}",
        sig(core.time_s(), 6),
        sig(model.temperature(x[1]), 4),
        sig(model.concentration(x[0]), 3),
        sig(core.u(), 3),
        core.mode().as_str(),
        c.commands_ok,
        c.rejected.total(),
        c.timeouts,
    )
}

/// One row of the plant's record (`record_path`): what the plant wrote, as `hil` and the
/// tests read it back, by column name.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RecordRow {
    /// Plant time of the sample, s.
    pub t_s: f64,
    /// True concentration, mol/cm³.
    pub c_mol_cm3: f64,
    /// True temperature, K.
    pub temperature_k: f64,
    /// The temperature sent (with its noise), K.
    pub measured_temperature_k: f64,
    /// U applied, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// Why that U.
    pub plant_mode: PlantMode,
    /// The newest command applied (empty: none yet).
    pub last_command_seq: Option<u64>,
    /// 1 when the sample left at once, 0 when the fault injector dropped or held it.
    pub sent: u8,
}

/// Read a plant record written by [`run`]. A last row without its line end (a plant killed
/// while writing it, or a full disk) is left out.
pub fn read_record(path: &Path) -> Result<Vec<RecordRow>> {
    let mut bytes =
        std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let whole = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    bytes.truncate(whole);
    let mut r = csv::Reader::from_reader(bytes.as_slice());
    r.deserialize()
        .enumerate()
        .map(|(i, row)| row.with_context(|| format!("{}: row {}", path.display(), i + 1)))
        .collect()
}
