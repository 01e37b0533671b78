//! The plant simulator process: the true CSTR in (scaled) real time behind a UDP socket.
//!
//! Periodic on absolute deadlines like the controller: sample k leaves at wall time
//! start + k·sample_period/time_scale. Between samples the thread waits on the socket (ppoll,
//! ns resolution) and applies each command on receipt, integrating the plant up to the
//! plant time of its arrival first. Faults (loss, duplication, reordering, delay) can be
//! injected into the sample stream for tests.
//!
//! What the plant does is [`crate::core::plant_tick::PlantTick`], which the closed loop drives
//! too; [`run`] only reads the clock, moves datagrams, writes the record and says what
//! happened in the log.

mod record;
mod setup;
mod view;

use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::core::model::cstr::Cstr;
use crate::core::plant::PlantCore;
use crate::core::plant_tick::{Applied, Datagram, Made};
use crate::core::protocol::MAX_DATAGRAM;
use crate::runtime::clock::{Clock, OsClock};
use crate::runtime::human::{KeyNotice, Side, Silence, round_to};
use crate::runtime::net;
use crate::runtime::stats::Percentiles;

pub use self::record::{RecordRow, read_record};
pub use self::setup::{PlantConfig, PlantSetup};
pub use self::view::{PlantPublished, PlantPublisher, PlantView, publisher};
pub use crate::core::faults::Faults;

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

/// Run the plant on a bound socket until the duration is reached or `stop` is set.
/// `publish`: where observers (the HTTP endpoint) get the plant's state, once per sample.
pub fn run(
    setup: &PlantSetup,
    socket: UdpSocket,
    stop: Arc<AtomicBool>,
    mut publish: Option<PlantPublisher>,
) -> Result<PlantSummary> {
    let cfg = setup.config();
    let model = setup.model();
    let key = crate::runtime::files::resolve_key(cfg.key_file.as_deref(), "commands and samples")?;
    let applied = setup
        .rt_options()
        .apply_to_current_thread()
        .map_err(|e| anyhow::anyhow!("real-time set-up of the plant failed: {e}"))?;
    // Held until the plant returns.
    let _pm_qos =
        cfg.rt.hold_cpu_dma_latency().map_err(|e| anyhow::anyhow!("rt.cpu_dma_latency_us: {e}"))?;
    let clock = OsClock;
    let start = clock.monotonic().0 + 5_000_000;
    let mut tick = setup.tick(key, start);
    // Both outputs are opened now (a previous run's kept as NAME.1): a path that cannot be
    // written stops the start, not the end.
    let mut record = cfg.record_path.as_deref().map(record::Writer::create).transpose()?;
    let summary_file = match &cfg.summary_path {
        Some(p) => Some(
            crate::runtime::files::create_run_output(p)
                .with_context(|| format!("summary_path {}: cannot create", p.display()))?,
        ),
        None => None,
    };
    let mut rtt = crate::runtime::stats::latency_histogram();
    let mut rtt_buckets = crate::runtime::stats::Buckets::default();
    let mut out = Outgoing { socket: &socket, to: cfg.controller, sent: 0, errors: 0 };
    let mut samples_before_peer = 0u64;
    let mut buf = [0u8; MAX_DATAGRAM + 1];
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
    let mut log = PlantLog::new(setup, start);
    while let Some(deadline) = tick.sample_due() {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // Wait for the slot, applying commands as they arrive and releasing delayed samples.
        loop {
            let now = clock.monotonic().0;
            tick.poll_release(now, |b| out.send(b));
            if now >= deadline || stop.load(Ordering::Relaxed) {
                break;
            }
            let wake = tick.next_wakeup().unwrap_or(deadline);
            if net::wait_readable_until(&socket, wake.min(now + 100_000_000)) {
                while let Ok((n, src)) = socket.recv_from(&mut buf) {
                    let now = clock.monotonic().0;
                    if let Ok(a) = tick.handle_datagram(&buf[..n], src, now) {
                        if let Some(r) = a.round_trip_ns {
                            rtt.saturating_record(r.max(1));
                            rtt_buckets.record(r.max(1));
                        }
                        log.applied(&a, now, tick.core());
                    }
                }
            }
        }
        let now = clock.monotonic().0;
        let mut d = Datagram::empty();
        let made = tick.poll_sample(now, clock.unix().0, &mut d);
        let core = tick.core();
        log.made(&made, now, core, out.sent);
        samples_before_peer += u64::from(!core.negotiation().knows_peer());
        log.peer(core);
        // The round trip starts when the datagram leaves, not before the plant's own work.
        tick.mark_sent(made.sample.seq, clock.monotonic().0);
        let went = tick.send_sample(now, d, |b| out.send(b)).went();
        let core = tick.core();
        let x = core.state();
        let (c_mol_cm3, temperature_k) = (model.concentration(x[0]), model.temperature(x[1]));
        if let Some(w) = &mut record {
            w.write(&RecordRow {
                t_s: made.t_s,
                c_mol_cm3,
                temperature_k,
                measured_temperature_k: made.sample.temperature_k,
                u_cal_cm2_s_k: core.u(),
                plant_mode: core.mode(),
                last_command_seq: core.last_command_seq(),
                sent: u8::from(went),
            })?;
        }
        if let Some(p) = &mut publish {
            p.publish(PlantView {
                counters: *core.counters(),
                samples: tick.samples(),
                datagrams_sent: out.sent,
                send_errors: out.errors,
                late_samples: tick.late_samples(),
                plant_time_s: made.t_s,
                temperature_k,
                c_mol_cm3,
                measured_temperature_k: made.sample.temperature_k,
                u_cal_cm2_s_k: core.u(),
                mode: core.mode(),
                round_trip: rtt_buckets,
            });
        }
    }
    crate::runtime::service::notify(&[sd_notify::NotifyState::Stopping]);
    if let Some(w) = record {
        w.finish()?;
    }
    let core = tick.core();
    let c = core.counters();
    let fc = tick.fault_counts();
    let summary = PlantSummary {
        samples: tick.samples(),
        datagrams_sent: out.sent,
        samples_before_peer,
        faults_dropped: fc.dropped,
        faults_duplicated: fc.duplicated,
        faults_reordered: fc.reordered,
        faults_delayed: fc.delayed,
        send_errors: out.errors,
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
        late_samples: tick.late_samples(),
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
        final_temperature_k = round_to(summary.final_temperature_k, 4),
        "plant stopped"
    );
    Ok(summary)
}

/// The socket's sending end and its counts.
struct Outgoing<'a> {
    socket: &'a UdpSocket,
    to: SocketAddr,
    sent: u64,
    errors: u64,
}

impl Outgoing<'_> {
    fn send(&mut self, b: &[u8]) {
        if self.socket.send_to(b, self.to).is_ok() {
            self.sent += 1;
        } else {
            self.errors += 1;
        }
    }
}

/// What the plant says in its log, and what decides when: the first command against one
/// after a silence, a notice said once, the periodic line.
struct PlantLog<'a> {
    cfg: &'a PlantConfig,
    model: Cstr,
    key_notice: KeyNotice,
    said_old_session: bool,
    peer_version: Option<u8>,
    /// Whether a command was ever applied: before the first, the fail-safe U after the
    /// timeout is the start-up's (info); after it, a controller that stopped (warning).
    commanded_before: bool,
    silence: Silence,
    stats_every_ns: u64,
    next_stats_ns: u64,
}

impl<'a> PlantLog<'a> {
    fn new(setup: &'a PlantSetup, start: u64) -> Self {
        let cfg = setup.config();
        let stats_every_ns = (cfg.stats_interval_s * 1e9) as u64;
        PlantLog {
            cfg,
            model: setup.model(),
            key_notice: KeyNotice::new(Side::Plant),
            said_old_session: false,
            peer_version: None,
            commanded_before: false,
            silence: Silence::of("command", cfg.controller, start),
            stats_every_ns,
            next_stats_ns: start + stats_every_ns,
        }
    }

    /// A command applied at `now`.
    fn applied(&mut self, a: &Applied, now: u64, core: &PlantCore) {
        self.silence.on_sample(now);
        if !a.took_over {
            return;
        }
        let plant_time_s = round_to(a.t_s, 6);
        let sessions = core.counters().sessions;
        if self.commanded_before {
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
        self.commanded_before = true;
    }

    /// The sample `m` made at `now`, `sent` datagrams before it.
    fn made(&mut self, m: &Made, now: u64, core: &PlantCore, sent: u64) {
        let cfg = self.cfg;
        if m.timed_out {
            let plant_time_s = round_to(m.t_s, 6);
            if self.commanded_before {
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
        if let Some(w) = self.silence.poll(now) {
            tracing::warn!(controller = %cfg.controller, "{w}");
        }
        let c = core.counters();
        if let Some((reason, w)) = self.key_notice.check(&c.rejected, c.commands_ok) {
            tracing::warn!(key_mismatch = reason, "{w}");
        }
        let old_sessions = c.rejected.get(crate::core::protocol::Reject::OldSession);
        if old_sessions > 0 && !self.said_old_session {
            self.said_old_session = true;
            let w = crate::runtime::human::old_session_notice(Side::Plant);
            tracing::warn!(old_session = old_sessions, "{w}");
        }
        if now >= self.next_stats_ns {
            self.next_stats_ns = now + self.stats_every_ns;
            tracing::info!("{}", status_line(core, &self.model, sent));
        }
    }

    /// The controller's version, said when it is first known or changes.
    fn peer(&mut self, core: &PlantCore) {
        let Some(v) = core.peer_version().filter(|&v| Some(v) != self.peer_version) else {
            return;
        };
        self.peer_version = Some(v);
        let how = if core.negotiation().looked() {
            format!(
                " (it answered none of the first {} samples in version 2: found by sending \
                 version 1 as well)",
                crate::core::protocol::PROBE_AFTER
            )
        } else {
            String::new()
        };
        tracing::info!(
            peer_version = v,
            protocol_version = self.cfg.protocol.version.describe(),
            "the controller speaks protocol version {v}{how}"
        );
    }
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
