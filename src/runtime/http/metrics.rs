//! `/metrics`: the Prometheus text format (OpenMetrics when the scraper asks for it), encoded
//! by `prometheus-client` from the newest state the tokio side drained. The counters live in
//! the loop's stats and are mirrored here, never counted twice: a collector copies the newest
//! snapshot at each scrape and encodes it.
//!
//! Units are SI base units, as Prometheus names them: seconds, kelvin, mol/m³ (the config's
//! mol/cm³ × 10⁶), W/(m² K) (the config's cal/(cm² s K) × [`W_PER_M2_K`]). The metric list
//! with units is in docs/OPERATING.md.

use std::borrow::Cow;
use std::fmt;
use std::sync::atomic::Ordering;

use hyper::StatusCode;
use hyper::header::ACCEPT;
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric, NoLabelSet};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;

use super::{ControllerSource, PlantSource, Reply, Req, Router, Source};
use crate::core::alarms::AlarmState;
use crate::core::bank::Hypothesis;
use crate::core::controller::{FailSafeReason, FailSafeReasons};
use crate::core::model::cstr::Cstr;
use crate::core::operator::Authority;
use crate::core::plant::PlantMode;
use crate::runtime::controller::published::{Board, Tallies};
use crate::runtime::plant::PlantView;
use crate::runtime::stats::Buckets;

/// The OpenMetrics text format's content type.
pub const OPENMETRICS: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// mol/cm³ → mol/m³.
pub const MOL_PER_M3: f64 = 1e6;

/// cal/(cm² s K) → W/(m² K), with the thermochemical calorie (4.184 J) and 10⁴ cm² per m².
pub const W_PER_M2_K: f64 = 4.184e4;

/// Whether the scraper's `Accept` asks for OpenMetrics (Prometheus lists it first).
fn wants_openmetrics(req: &Req) -> bool {
    req.headers
        .get_all(ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.contains("application/openmetrics-text"))
}

/// The reply to `GET /metrics`.
pub fn reply(router: &Router, req: &Req) -> Reply {
    let mut registry = Registry::with_prefix_and_labels(
        "cstrctl",
        [(Cow::Borrowed("reactor"), Cow::Owned(router.reactor.clone()))].into_iter(),
    );
    registry.register_collector(Box::new(BuildInfo));
    match &router.source {
        Source::Controller(c) => registry.register_collector(Box::new(ControllerScrape::of(c))),
        Source::Plant(p) => registry.register_collector(Box::new(PlantScrape::of(p))),
    }
    let mut text = String::with_capacity(32 * 1024);
    let (encoded, content_type) = if wants_openmetrics(req) {
        (prometheus_client::encoding::text::encode(&mut text, &registry), OPENMETRICS)
    } else {
        (
            prometheus_client::encoding::prometheus_text::encode(&mut text, &registry),
            prometheus_client::encoding::prometheus_text::CONTENT_TYPE,
        )
    };
    match encoded {
        Ok(()) => Reply::full(content_type, text),
        Err(_) => Reply::text(StatusCode::INTERNAL_SERVER_ERROR, "metrics: encoding failed"),
    }
}

// ---------------------------------------------------------------------------------------
// Encoding helpers: one family each.

fn counter(e: &mut DescriptorEncoder, name: &str, help: &str, v: u64) -> fmt::Result {
    let m = e.encode_descriptor(name, help, None, MetricType::Counter)?;
    ConstCounter::new(v).encode(m)
}

/// A gauge; left out when `v` is None or not finite (no NaN series before there is a value).
fn gauge(e: &mut DescriptorEncoder, name: &str, help: &str, v: Option<f64>) -> fmt::Result {
    match v.filter(|v| v.is_finite()) {
        Some(v) => {
            ConstGauge::new(v).encode(e.encode_descriptor(name, help, None, MetricType::Gauge)?)
        }
        None => Ok(()),
    }
}

fn labelled<'a>(
    e: &mut DescriptorEncoder,
    kind: MetricType,
    (name, help, label): (&str, &str, &str),
    items: impl IntoIterator<Item = (&'a str, f64)>,
) -> fmt::Result {
    let mut m = e.encode_descriptor(name, help, None, kind)?;
    for (l, v) in items {
        let labels = [(label, l)];
        let f = m.encode_family(&labels)?;
        match kind {
            MetricType::Counter => ConstCounter::new(v as u64).encode(f)?,
            _ => ConstGauge::new(v).encode(f)?,
        }
    }
    Ok(())
}

fn histogram(e: &mut DescriptorEncoder, name: &str, help: &str, b: &Buckets) -> fmt::Result {
    let mut m = e.encode_descriptor(name, help, None, MetricType::Histogram)?;
    let mut buckets: Vec<(f64, u64)> = crate::runtime::stats::BUCKET_BOUNDS_NS
        .iter()
        .zip(b.counts.iter())
        .map(|(&ns, &n)| (ns as f64 * 1e-9, n))
        .collect();
    buckets.push((f64::INFINITY, b.counts[b.counts.len() - 1]));
    m.encode_histogram::<NoLabelSet>(b.sum_ns as f64 * 1e-9, b.count, &buckets, None)
}

fn flag(on: bool) -> f64 {
    if on { 1.0 } else { 0.0 }
}

/// `cstrctl_build_info{version}` 1.
#[derive(Debug)]
struct BuildInfo;

impl Collector for BuildInfo {
    fn encode(&self, mut e: DescriptorEncoder) -> fmt::Result {
        let mut m = e.encode_descriptor(
            "build",
            "The running cstrctl's version (always 1)",
            None,
            MetricType::Info,
        )?;
        m.encode_info(&[("version", env!("CARGO_PKG_VERSION"))])
    }
}

// ---------------------------------------------------------------------------------------
// The controller.

/// What one scrape of the controller encodes: a copy of the newest drained state.
#[derive(Debug)]
struct ControllerScrape {
    board: Board,
    tallies: Tallies,
    recorder_bytes: u64,
    recorder_enabled: bool,
    model: Cstr,
    params: Vec<String>,
}

impl ControllerScrape {
    fn of(c: &ControllerSource) -> ControllerScrape {
        let cfg = c.setup.config();
        ControllerScrape {
            board: *c.published.board.borrow(),
            tallies: *c.published.tallies.borrow(),
            recorder_bytes: c.published.recorder_bytes.load(Ordering::Relaxed),
            recorder_enabled: cfg.recorder.enabled,
            model: c.setup.model(),
            params: cfg.filter.estimate.clone(),
        }
    }
}

impl Collector for ControllerScrape {
    fn encode(&self, mut e: DescriptorEncoder) -> fmt::Result {
        let e = &mut e;
        let b = &self.board;
        // The counters from the newest snapshot (every status_interval_ms, 100 ms shipped):
        // consistent with each other and with the stats file, which is the last snapshot.
        let Some(s) = b.snapshot else { return Ok(()) };
        let c = &s.core;
        let record = b.record;
        counter(e, "ticks", "Ticks of the loop run", s.ticks)?;
        counter(
            e,
            "deadline_misses",
            "Ticks whose command left after its deadline",
            s.lifetime.deadline_misses,
        )?;
        counter(
            e,
            "missed_cycles",
            "Grid starts skipped because the loop was late",
            s.lifetime.missed_cycles,
        )?;
        gauge(
            e,
            "longest_deadline_miss_run",
            "The longest run of consecutive deadline misses, ticks",
            Some(s.lifetime.longest_miss_run as f64),
        )?;
        counter(
            e,
            "ticks_without_new_sample",
            "Ticks that found no new sample (99 % at a 1 kHz loop on 10 Hz samples)",
            s.looped.stale_ticks,
        )?;
        histogram(
            e,
            "wakeup_latency_seconds",
            "How late the loop woke after each tick's scheduled start",
            &self.tallies.wakeup,
        )?;
        histogram(e, "exec_time_seconds", "Execution time of each tick", &self.tallies.exec)?;
        counter(e, "samples_accepted", "Samples accepted and fed to the filter", c.samples_ok)?;
        labelled(
            e,
            MetricType::Counter,
            ("samples_rejected", "Datagrams rejected, by reason", "reason"),
            c.rejected.iter().map(|(r, n)| (r, n as f64)),
        )?;
        let reasons = FailSafeReasons::from_bits(record.map_or(s.reasons, |r| r.reasons));
        labelled(
            e,
            MetricType::Counter,
            ("fail_safe_entries", "Entries into fail-safe, by reason", "reason"),
            FailSafeReason::ALL
                .iter()
                .zip(c.fail_safe_entries)
                .map(|(r, n)| (r.as_str(), n as f64)),
        )?;
        labelled(
            e,
            MetricType::Gauge,
            ("fail_safe", "1 while the reason holds the loop fail-safe", "reason"),
            FailSafeReason::ALL.iter().map(|r| (r.as_str(), flag(reasons.contains(*r)))),
        )?;
        let authority = s.operator.authority;
        let mode = if !reasons.is_empty() { "fail-safe" } else { authority.as_str() };
        labelled(
            e,
            MetricType::Gauge,
            ("mode", "1 for the mode in force: auto, manual or fail-safe", "mode"),
            [Authority::Auto.as_str(), Authority::Manual.as_str(), "fail-safe"]
                .map(|m| (m, flag(m == mode))),
        )?;
        gauge(
            e,
            "tripped",
            "1 while the high-high trip forces maximum cooling",
            Some(flag(s.alarms.tripped())),
        )?;
        labelled(
            e,
            MetricType::Gauge,
            ("alarm_active", "1 while the alarm is not in its normal state", "alarm"),
            s.alarms.iter().map(|(name, state, _)| (name, flag(state != AlarmState::Normal))),
        )?;
        let rb = &c.readback;
        labelled(
            e,
            MetricType::Counter,
            ("readback_refused", "Version-2 read-backs refused, by reason", "reason"),
            rb.refused_iter().map(|(r, n)| (r, n as f64)),
        )?;
        labelled(
            e,
            MetricType::Counter,
            ("readback_discrepant", "Read-backs that disagreed with the commands, by kind", "kind"),
            rb.discrepant_iter().map(|(k, n)| (k, n as f64)),
        )?;
        gauge(
            e,
            "readback_discrepancy_seconds",
            "The read-back's discrepancy time, plant s (the actuator alarm at its tolerance)",
            Some(rb.discrepancy_s),
        )?;
        labelled(
            e,
            MetricType::Gauge,
            ("estimate_hypothesis", "1 for the U the estimate integrates", "hypothesis"),
            [Hypothesis::Reported, Hypothesis::Commanded]
                .map(|h| (h.as_str(), flag(h == c.bank.driver))),
        )?;
        gauge(
            e,
            "estimate_two_filters",
            "1 while two filters run, one per hypothesis of U (the read-back disagrees)",
            Some(flag(c.bank.active)),
        )?;
        counter(
            e,
            "estimate_hypothesis_switches",
            "Times the other hypothesis of U took over the estimate",
            c.bank.switches,
        )?;
        counter(
            e,
            "filter_failures",
            "Filter failures, each a restart from the last good estimate",
            c.filter_failures,
        )?;
        counter(
            e,
            "filter_fail_safes",
            "Times the filter's failure budget was spent and the loop went fail-safe",
            c.filter_fail_safes,
        )?;
        counter(
            e,
            "filter_inflations",
            "Covariance inflations by the consistency monitor",
            c.consistency_inflations,
        )?;
        counter(
            e,
            "filter_gate_restarts",
            "Filter restarts forced by the innovation gate",
            c.gate_restarts,
        )?;
        counter(
            e,
            "filter_command_gap_restarts",
            "Covariance restarts after a gap in commands beyond the plant's timeout",
            c.command_gaps,
        )?;
        counter(
            e,
            "filter_operator_resets",
            "Filter restarts asked by an operator",
            s.operator.filter_resets,
        )?;
        gauge(
            e,
            "filter_nis_window_mean",
            "Mean normalised innovation squared over the consistency window (about 1 when consistent)",
            s.consistency.filter(|w| w.0.filled).map(|w| w.0.mean_nis),
        )?;
        let sample = record.and_then(|r| r.sample).or(s.sample);
        gauge(
            e,
            "temperature_measured_kelvin",
            "T of the newest accepted sample",
            sample.map(|l| l.temperature_k),
        )?;
        gauge(
            e,
            "last_sample_plant_time_seconds",
            "Plant time of the newest accepted sample",
            sample.map(|l| l.plant_time_s),
        )?;
        // Before the first sample the filter holds its prior, not an estimate.
        let est = sample.map(|_| record.map_or(s.estimate, |r| r.estimate));
        gauge(
            e,
            "temperature_estimate_kelvin",
            "The filter's estimate T̂",
            est.map(|x| self.model.temperature(x.x[1])),
        )?;
        gauge(
            e,
            "concentration_estimate_moles_per_cubic_meter",
            "The filter's estimate ĉ",
            est.map(|x| self.model.concentration(x.x[0]) * MOL_PER_M3),
        )?;
        if let Some(x) = est.filter(|x| x.n_params > 0) {
            labelled(
                e,
                MetricType::Gauge,
                ("parameter_estimate", "An estimated model parameter (k̂)", "parameter"),
                self.params
                    .iter()
                    .zip(x.params.iter().take(x.n_params))
                    .map(|(n, v)| (n.as_str(), *v)),
            )?;
        }
        let u = record.map_or(s.u_cal_cm2_s_k, |r| r.u_cal_cm2_s_k);
        gauge(
            e,
            "heat_transfer_coefficient_watts_per_square_meter_kelvin",
            "U of the last command sent",
            Some(u * W_PER_M2_K),
        )?;
        gauge(e, "beta", "The switching function β at the last sample", record.map(|r| r.beta))?;
        let sp = s.operator.setpoint;
        gauge(
            e,
            "setpoint_temperature_kelvin",
            "The set point the law uses now (T^d)",
            Some(sp.current_k),
        )?;
        gauge(
            e,
            "setpoint_target_temperature_kelvin",
            "Where the set point is going (a ramp's end)",
            Some(sp.target_k),
        )?;
        counter(e, "u_changes", "Commands whose U differs from the previous one", c.u_changes)?;
        counter(e, "commands", "Commands sent", c.commands)?;
        counter(e, "send_errors", "Commands the socket refused", s.looped.send_errors)?;
        counter(
            e,
            "receive_errors",
            "Receive errors other than would-block",
            s.looped.recv_errors,
        )?;
        counter(
            e,
            "tick_records_dropped",
            "Tick records the queue to this side had no room for",
            s.looped.records_dropped,
        )?;
        if self.recorder_enabled {
            counter(
                e,
                "recorder_written_bytes",
                "Bytes the flight recorder wrote",
                self.recorder_bytes,
            )?;
            counter(
                e,
                "recorder_events_lost",
                "Flight-recorder events lost to a full queue",
                s.looped.recorder_events_lost,
            )?;
        }
        gauge(
            e,
            "loop_running_seconds",
            "Wall time since the loop started, as of the newest snapshot",
            Some(s.looped.running_ns as f64 * 1e-9),
        )?;
        gauge(
            e,
            "snapshot_age_seconds",
            "Age of the snapshot these figures come from",
            Some(b.now_ns.saturating_sub(b.snapshot_at_ns) as f64 * 1e-9),
        )?;
        gauge(
            e,
            "rt_thread_allocations",
            "Heap allocations of the real-time thread after its first tick (must be 0)",
            s.looped.allocations_after_first_tick.map(|n| n as f64),
        )?;
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// The plant.

/// What one scrape of the plant encodes.
#[derive(Debug)]
struct PlantScrape(Option<PlantView>);

impl PlantScrape {
    fn of(p: &PlantSource) -> PlantScrape {
        PlantScrape(p.published.newest())
    }
}

impl Collector for PlantScrape {
    fn encode(&self, mut e: DescriptorEncoder) -> fmt::Result {
        let e = &mut e;
        let Some(v) = &self.0 else { return Ok(()) };
        let c = &v.counters;
        counter(e, "plant_samples", "Samples produced (before injected faults)", v.samples)?;
        counter(e, "plant_datagrams_sent", "Sample datagrams sent", v.datagrams_sent)?;
        counter(e, "plant_send_errors", "Sample datagrams the socket refused", v.send_errors)?;
        counter(
            e,
            "plant_late_samples",
            "Samples sent later than their slot by more than one period",
            v.late_samples,
        )?;
        counter(e, "plant_commands_accepted", "Commands applied", c.commands_ok)?;
        counter(
            e,
            "plant_commands_fail_safe",
            "Applied commands that were in fail-safe mode",
            c.commands_fail_safe,
        )?;
        labelled(
            e,
            MetricType::Counter,
            ("plant_commands_rejected", "Command datagrams rejected, by reason", "reason"),
            c.rejected.iter().map(|(r, n)| (r, n as f64)),
        )?;
        counter(
            e,
            "plant_timeouts",
            "Times no command came within the timeout and the plant went to its fail-safe U",
            c.timeouts,
        )?;
        counter(e, "plant_controller_sessions", "Controller sessions seen", c.sessions)?;
        gauge(e, "plant_time_seconds", "The plant's own time", Some(v.plant_time_s))?;
        gauge(e, "plant_temperature_kelvin", "The true T", Some(v.temperature_k))?;
        gauge(
            e,
            "plant_temperature_measured_kelvin",
            "T as last sent, with its noise",
            Some(v.measured_temperature_k),
        )?;
        gauge(
            e,
            "plant_concentration_moles_per_cubic_meter",
            "The true c",
            Some(v.c_mol_cm3 * MOL_PER_M3),
        )?;
        gauge(
            e,
            "plant_heat_transfer_coefficient_watts_per_square_meter_kelvin",
            "U in force",
            Some(v.u_cal_cm2_s_k * W_PER_M2_K),
        )?;
        labelled(
            e,
            MetricType::Gauge,
            ("plant_mode", "1 for why U is what it is: initial, commanded or fail-safe", "mode"),
            [PlantMode::Initial, PlantMode::Commanded, PlantMode::TimedOut]
                .map(|m| (m.as_str(), flag(m == v.mode))),
        )?;
        histogram(
            e,
            "plant_round_trip_seconds",
            "Sample sent to the first command answering it received",
            &v.round_trip,
        )?;
        Ok(())
    }
}
