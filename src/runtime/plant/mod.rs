//! The plant simulator process: the true CSTR in (scaled) real time behind a UDP socket.
//!
//! Periodic on absolute deadlines like the controller: sample k leaves at wall time
//! start + k·sample_period/time_scale. Between samples the thread waits on the socket (ppoll,
//! ns resolution) and applies each command on receipt, integrating the plant up to the
//! plant time of its arrival first. Faults (loss, duplication, reordering, delay) can be
//! injected into the sample stream for tests.

mod record;
mod setup;
mod view;

use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::core::faults::FaultQueue;
use crate::core::protocol::MAX_DATAGRAM;
use crate::runtime::net;
use crate::runtime::os;
use crate::runtime::stats::Percentiles;

use crate::core::plant::{PlantCore, PlantMode};

pub use self::record::{RecordRow, read_record};
pub use self::setup::PlantConfig;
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
