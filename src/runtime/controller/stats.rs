//! The non-real-time side of the loop's accounting: latency histograms (hdrhistogram) from the
//! tick records, the telemetry CSV, and the run report. Runs on the tokio side, never on the
//! real-time thread.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use crate::core::controller::FailSafeReasons;
use crate::core::model::cstr::Cstr;
use crate::core::protocol::{Mode, Reject};
use crate::runtime::controller::rt_loop::{Snapshot, TickRecord};
pub use crate::runtime::stats::{Percentiles, latency_histogram, percentiles};

/// Latency histograms over some span.
#[derive(Debug, Clone)]
pub struct Histograms {
    wakeup: Histogram<u64>,
    exec: Histogram<u64>,
    period: Histogram<u64>,
}

impl Default for Histograms {
    fn default() -> Self {
        Histograms {
            wakeup: latency_histogram(),
            exec: latency_histogram(),
            period: latency_histogram(),
        }
    }
}

impl Histograms {
    fn reset(&mut self) {
        self.wakeup.reset();
        self.exec.reset();
        self.period.reset();
    }
}

/// The telemetry CSV (decimated), written here, off the real-time thread.
#[derive(Debug)]
struct Telemetry {
    path: PathBuf,
    out: Option<csv::Writer<BufWriter<File>>>,
    decimation: u64,
    rows: u64,
    lost: u64,
    error: Option<String>,
    reported: bool,
}

/// The run report (also the final stats JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report {
    /// Ticks run.
    pub ticks: u64,
    /// Commands sent after their deadline.
    pub deadline_misses: u64,
    /// Grid starts skipped because the loop was late.
    pub missed_cycles: u64,
    /// Longest run of consecutive misses.
    pub longest_miss_run: u64,
    /// Ticks that found no new sample: most of them at a loop faster than the samples (a
    /// 1 kHz loop on 10 Hz samples: 99 %), nothing amiss. (`stale_ticks` in older summaries:
    /// the alias reads them.)
    #[serde(alias = "stale_ticks")]
    pub ticks_without_new_sample: u64,
    /// Samples accepted.
    pub samples_ok: u64,
    /// Datagrams rejected (all reasons).
    pub samples_rejected: u64,
    /// Rejections by reason (only non-zero ones).
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// Duplicate or replayed samples (`replay`).
    pub samples_duplicate: u64,
    /// Samples older than one already applied (`stale`).
    pub samples_late: u64,
    /// Filter failures (each a restart from the last good estimate).
    pub filter_failures: u64,
    /// Times the failure budget was spent and the loop went fail-safe for the filter.
    pub filter_fail_safes: u64,
    /// Covariance inflations by the consistency monitor.
    pub consistency_inflations: u64,
    /// Ticks that found more than one new sample (a catch-up after a stall).
    pub catch_up_ticks: u64,
    /// The most samples one tick found.
    pub max_samples_per_tick: u64,
    /// Plant sessions seen.
    pub sessions: u64,
    /// Changes between normal and fail-safe.
    pub mode_changes: u64,
    /// Filter restarts forced by the innovation gate.
    pub gate_restarts: u64,
    /// Gaps between commands beyond the plant's command timeout (each restarted the
    /// filter's covariance: `plant_command_timeout_ms`).
    #[serde(default)]
    pub command_gaps: u64,
    /// Samples whose send stamp disagreed with their receipt: not used for the input timing
    /// (protocol v1; docs/PROTOCOL.md, "What sent_unix_ns is used for").
    #[serde(default)]
    pub implausible_stamps: u64,
    /// The protocol version of the plant's last accepted sample (null: none yet).
    #[serde(default)]
    pub peer_version: Option<u8>,
    /// Commands sent before the plant's first accepted sample (on `auto`: in version 2, which a
    /// version-1 plant refuses).
    #[serde(default)]
    pub commands_before_peer: u64,
    /// Samples that carried the plant's read-back (version 2).
    #[serde(default)]
    pub readback_samples: u64,
    /// Changes of the mode the plant reports (version 2; the first report included).
    #[serde(default)]
    pub plant_mode_changes: u64,
    /// Read-backs whose applied U was not the named command's while the plant followed
    /// commands (an actuator fault).
    #[serde(default)]
    pub actuator_mismatches: u64,
    /// Read-backs refused, by reason (non-zero only; docs/PROTOCOL.md, "Refused read-backs").
    #[serde(default)]
    pub readback_refused: BTreeMap<String, u64>,
    /// Read-backs that disagreed with the commands, by kind (non-zero only; docs/ALARMS.md).
    #[serde(default)]
    pub readback_discrepant: BTreeMap<String, u64>,
    /// Times two filters started side by side, one per hypothesis of U (`core::bank`).
    #[serde(default)]
    pub hypothesis_episodes: u64,
    /// Times the other hypothesis took over the estimate.
    #[serde(default)]
    pub hypothesis_switches: u64,
    /// The U the estimate integrated at the end: `reported` or `commanded`.
    #[serde(default)]
    pub estimate_integrates: String,
    /// Commands sent.
    pub commands: u64,
    /// Receive errors.
    pub recv_errors: u64,
    /// Send errors.
    pub send_errors: u64,
    /// Tick records the queue had no room for.
    pub records_dropped: u64,
    /// Grid shifts to follow the samples' phase (`align`).
    pub realignments: u64,
    /// Ticks that waited on the socket for their sample (`align`).
    pub waited_for_sample: u64,
    /// Ticks whose early wakeup came at or after their start (`rt.spin_us`).
    pub spin_overruns: u64,
    /// CPU time of the real-time thread per second of loop, % of one CPU (its own
    /// `CLOCK_THREAD_CPUTIME_ID` over the wall time since the loop started).
    pub rt_thread_cpu_percent: f64,
    /// Heap allocations of the real-time thread after its first tick (must be 0; null when
    /// not counted).
    pub rt_thread_allocations: Option<u64>,
    /// Tick records received by this side.
    pub records_seen: u64,
    /// Telemetry rows written.
    pub telemetry_rows: u64,
    /// Telemetry rows that could not be written.
    pub telemetry_rows_lost: u64,
    /// Why telemetry stopped, if it did.
    pub telemetry_error: Option<String>,
    /// Wakeup latency, actual − scheduled start.
    pub wakeup_latency_us: Percentiles,
    /// Execution time, wakeup to command sent.
    pub exec_time_us: Percentiles,
    /// Time between successive wakeups.
    pub period_us: Percentiles,
    /// Configured period.
    pub configured_period_us: f64,
    /// Configured deadline.
    pub configured_deadline_us: f64,
    /// Mode at the end.
    pub final_mode: String,
    /// Fail-safe reasons at the end.
    pub final_fail_safe_reasons: String,
    /// Changes of the commanded U (fail-safe ones included).
    #[serde(default)]
    pub u_changes: u64,
    /// The law's per-run figures: changes of U per minute, time-averaged U, fraction of
    /// plant time in the singular interval (null before two samples).
    #[serde(default)]
    pub law: LawReport,
    /// What the actuator limits did: moves started, requests held by the dwell, commands cut
    /// short by the rate limit.
    #[serde(default)]
    pub actuator: crate::core::control::ActuatorCounts,
    /// Flight-recorder events the real-time thread lost to a full queue (`recorder`).
    #[serde(default)]
    pub recorder_events_lost: u64,
    /// What the flight recorder wrote (null: not recording).
    #[serde(default)]
    pub recorder: Option<crate::runtime::recorder::WriterReport>,
}

/// [`crate::core::controller::LawFigures`] with null for a figure not yet defined.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LawReport {
    /// Changes of U per minute of plant time.
    pub u_changes_per_minute: Option<f64>,
    /// Time-averaged U, cal/(cm² s K).
    pub mean_u_cal_cm2_s_k: Option<f64>,
    /// Fraction of plant time in the singular interval.
    pub singular_time_fraction: Option<f64>,
}

impl From<crate::core::controller::LawFigures> for LawReport {
    fn from(f: crate::core::controller::LawFigures) -> Self {
        let some = |x: f64| x.is_finite().then_some(x);
        LawReport {
            u_changes_per_minute: some(f.u_changes_per_minute),
            mean_u_cal_cm2_s_k: some(f.mean_u_cal_cm2_s_k),
            singular_time_fraction: some(f.singular_time_fraction),
        }
    }
}

/// Aggregates records and snapshots.
#[derive(Debug)]
pub struct Stats {
    lifetime: Histograms,
    interval: Histograms,
    last_woke: Option<u64>,
    records_seen: u64,
    telemetry: Option<Telemetry>,
    model: Cstr,
    n_params: usize,
    period_us: f64,
    deadline_us: f64,
}

impl Stats {
    /// New, with an optional telemetry CSV, created now (a previous run's kept:
    /// `files::create_run_output`); one that cannot be created is an error now, not a run
    /// without telemetry. A write that fails later loses rows, counted, and
    /// [`Stats::take_telemetry_error`] says why.
    pub fn new(
        model: Cstr,
        params: &[String],
        telemetry: Option<(&Path, u64)>,
        period_us: f64,
        deadline_us: f64,
    ) -> std::io::Result<Stats> {
        let telemetry = match telemetry {
            None => None,
            Some((path, decimation)) => {
                let header = TelemetryRow::header(params);
                let opened = crate::runtime::files::create_run_output(path).and_then(|f| {
                    let mut out = csv::WriterBuilder::new()
                        .has_headers(false)
                        .from_writer(BufWriter::with_capacity(1 << 16, f));
                    out.write_record(&header)?;
                    Ok(out)
                });
                let (out, error) = match opened {
                    Ok(out) => (Some(out), None),
                    Err(e) => {
                        let m = format!("telemetry_path {}: cannot create: {e}", path.display());
                        return Err(std::io::Error::new(e.kind(), m));
                    }
                };
                Some(Telemetry {
                    path: path.to_path_buf(),
                    out,
                    decimation: decimation.max(1),
                    rows: 0,
                    lost: 0,
                    error,
                    reported: false,
                })
            }
        };
        Ok(Stats {
            lifetime: Histograms::default(),
            interval: Histograms::default(),
            last_woke: None,
            records_seen: 0,
            telemetry,
            model,
            n_params: params.len(),
            period_us,
            deadline_us,
        })
    }

    /// Take one tick record.
    pub fn on_record(&mut self, r: &TickRecord) {
        self.records_seen += 1;
        let period = self.last_woke.map(|w| r.timing.woke_ns.saturating_sub(w));
        self.last_woke = Some(r.timing.woke_ns);
        for h in [&mut self.lifetime, &mut self.interval] {
            h.wakeup.saturating_record(r.outcome.wakeup_latency_ns.max(1));
            h.exec.saturating_record(r.outcome.exec_ns.max(1));
            if let Some(p) = period {
                h.period.saturating_record(p.max(1));
            }
        }
        if let Some(t) = &mut self.telemetry {
            if r.tick % t.decimation == 0 {
                let row = TelemetryRow::of(r, &self.model, self.n_params);
                match &mut t.out {
                    Some(out) => {
                        if let Err(e) = out.serialize(row) {
                            t.error = Some(format!("{}: {e}", t.path.display()));
                            t.out = None;
                            t.lost += 1;
                        } else {
                            t.rows += 1;
                        }
                    }
                    None => t.lost += 1,
                }
            }
        }
    }

    /// A telemetry failure not yet reported (taken once).
    pub fn take_telemetry_error(&mut self) -> Option<String> {
        let t = self.telemetry.as_mut()?;
        if t.reported {
            return None;
        }
        t.reported = t.error.is_some();
        t.error.clone()
    }

    /// Interval percentiles (wakeup, exec), then reset the interval.
    pub fn take_interval(&mut self) -> (Percentiles, Percentiles) {
        let r = (percentiles(&self.interval.wakeup), percentiles(&self.interval.exec));
        self.interval.reset();
        r
    }

    /// Flush and close the telemetry file; returns an error message if it failed.
    pub fn close_telemetry(&mut self) -> Option<String> {
        let t = self.telemetry.as_mut()?;
        if let Some(mut out) = t.out.take() {
            if let Err(e) = out.flush().and_then(|_| out.get_ref().get_ref().sync_data()) {
                t.error = Some(format!("{}: {e}", t.path.display()));
            }
        }
        t.error.clone()
    }

    /// The report at `snap` (lifetime figures).
    pub fn report(&self, snap: &Snapshot) -> Report {
        let c = &snap.core;
        let (rows, lost, err) =
            self.telemetry.as_ref().map_or((0, 0, None), |t| (t.rows, t.lost, t.error.clone()));
        let reasons = FailSafeReasons::from_bits(snap.reasons);
        Report {
            ticks: snap.ticks,
            deadline_misses: snap.lifetime.deadline_misses,
            missed_cycles: snap.lifetime.missed_cycles,
            longest_miss_run: snap.lifetime.longest_miss_run,
            ticks_without_new_sample: snap.looped.stale_ticks,
            samples_ok: c.samples_ok,
            samples_rejected: c.rejected.total(),
            rejected_by_reason: c
                .rejected
                .iter()
                .filter(|(_, n)| *n > 0)
                .map(|(r, n)| (r.to_string(), n))
                .collect(),
            samples_duplicate: c.rejected.get(Reject::Replay),
            samples_late: c.rejected.get(Reject::Stale),
            filter_failures: c.filter_failures,
            filter_fail_safes: c.filter_fail_safes,
            consistency_inflations: c.consistency_inflations,
            catch_up_ticks: c.catch_up_ticks,
            max_samples_per_tick: c.max_samples_per_tick,
            sessions: c.sessions,
            mode_changes: c.mode_changes,
            gate_restarts: c.gate_restarts,
            command_gaps: c.command_gaps,
            implausible_stamps: c.implausible_stamps,
            peer_version: c.peer_version,
            commands_before_peer: c.commands_before_peer,
            readback_samples: c.readback_samples,
            plant_mode_changes: c.plant_mode_changes,
            actuator_mismatches: c.actuator_mismatches,
            readback_refused: nonzero(c.readback.refused_iter()),
            readback_discrepant: nonzero(c.readback.discrepant_iter()),
            hypothesis_episodes: c.bank.episodes,
            hypothesis_switches: c.bank.switches,
            estimate_integrates: c.bank.driver.as_str().into(),
            commands: c.commands,
            recv_errors: snap.looped.recv_errors,
            send_errors: snap.looped.send_errors,
            records_dropped: snap.looped.records_dropped,
            realignments: snap.looped.realignments,
            waited_for_sample: snap.looped.waited_for_sample,
            spin_overruns: snap.looped.spin_overruns,
            rt_thread_cpu_percent: if snap.looped.running_ns > 0 {
                100.0 * snap.looped.cpu_ns as f64 / snap.looped.running_ns as f64
            } else {
                0.0
            },
            rt_thread_allocations: snap.looped.allocations_after_first_tick,
            records_seen: self.records_seen,
            telemetry_rows: rows,
            telemetry_rows_lost: lost,
            telemetry_error: err,
            wakeup_latency_us: percentiles(&self.lifetime.wakeup),
            exec_time_us: percentiles(&self.lifetime.exec),
            period_us: percentiles(&self.lifetime.period),
            configured_period_us: self.period_us,
            configured_deadline_us: self.deadline_us,
            final_mode: if reasons.is_empty() { "normal" } else { "fail-safe" }.to_string(),
            final_fail_safe_reasons: reasons.describe(),
            u_changes: c.u_changes,
            law: c.law_figures().into(),
            actuator: c.actuator,
            recorder_events_lost: snap.looped.recorder_events_lost,
            recorder: None,
        }
    }
}

/// One row of the telemetry CSV (`telemetry_path`): written here, read back by `hil` for its
/// figures, by column name. The columns of the estimated parameters (`NAME_hat`) and of P's
/// diagonal (`pII`) depend on the filter: written in place, not read back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetryRow<'a> {
    /// Tick number.
    pub tick: u64,
    /// Its scheduled start, monotonic ns.
    pub scheduled_ns: u64,
    /// Wakeup latency, µs.
    pub wakeup_latency_us: f64,
    /// Execution time, µs.
    pub exec_us: f64,
    /// 1: the tick missed its deadline.
    pub missed: u8,
    /// Grid starts skipped after it.
    pub skipped: u64,
    /// Samples accepted in the tick.
    pub new_samples: u32,
    /// Datagrams rejected in the tick.
    pub rejected: u32,
    /// The newest accepted sample's sequence number (empty: none yet).
    pub sample_seq: Option<u64>,
    /// Its plant time, s (empty: none yet).
    pub plant_time_s: Option<f64>,
    /// Its temperature, K (empty: none yet).
    pub y_k: Option<f64>,
    /// Its innovation, K (empty: none yet).
    pub innovation_k: Option<f64>,
    /// Estimated concentration, mol/cm³ (empty before the first sample: the filter's prior
    /// is no estimate of anything).
    pub c_hat_mol_cm3: Option<f64>,
    /// Estimated temperature, K (empty before the first sample).
    pub temperature_hat_k: Option<f64>,
    /// Estimated parameters, in the filter's order.
    #[serde(skip_deserializing)]
    pub params: &'a [f64],
    /// P's diagonal.
    #[serde(skip_deserializing)]
    pub p_diag: &'a [f64],
    /// β at the last sample.
    pub beta: f64,
    /// U commanded, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// `normal` or `fail-safe`.
    pub mode: std::borrow::Cow<'a, str>,
    /// Why fail-safe (empty: normal).
    pub fail_safe_reasons: String,
}

impl<'a> TelemetryRow<'a> {
    /// The header of a file whose filter estimates `params`.
    pub fn header(params: &[String]) -> Vec<String> {
        let fixed = "tick,scheduled_ns,wakeup_latency_us,exec_us,missed,skipped,new_samples,rejected,sample_seq,plant_time_s,y_k,innovation_k,c_hat_mol_cm3,temperature_hat_k";
        let mut h: Vec<String> = fixed.split(',').map(String::from).collect();
        h.extend(params.iter().map(|p| format!("{p}_hat")));
        h.extend((0..2 + params.len()).map(|i| format!("p{i}{i}")));
        h.extend(["beta", "u_cal_cm2_s_k", "mode", "fail_safe_reasons"].map(String::from));
        h
    }

    /// The row of tick record `r`, with `n_params` parameters estimated.
    pub fn of(r: &'a TickRecord, m: &Cstr, n_params: usize) -> Self {
        let e = &r.estimate;
        TelemetryRow {
            tick: r.tick,
            scheduled_ns: r.timing.scheduled_ns,
            wakeup_latency_us: r.outcome.wakeup_latency_ns as f64 / 1000.0,
            exec_us: r.outcome.exec_ns as f64 / 1000.0,
            missed: u8::from(r.outcome.missed),
            skipped: r.skipped,
            new_samples: r.new_samples,
            rejected: r.rejected,
            sample_seq: r.sample.map(|l| l.seq),
            plant_time_s: r.sample.map(|l| l.plant_time_s),
            y_k: r.sample.map(|l| l.temperature_k),
            innovation_k: r.sample.map(|l| l.innovation_k),
            c_hat_mol_cm3: r.sample.map(|_| m.concentration(e.x[0])),
            temperature_hat_k: r.sample.map(|_| m.temperature(e.x[1])),
            params: &e.params[..n_params],
            p_diag: &e.p_diag[..2 + n_params],
            beta: r.beta,
            u_cal_cm2_s_k: r.u_cal_cm2_s_k,
            mode: if r.mode == Mode::Normal { "normal" } else { "fail-safe" }.into(),
            fail_safe_reasons: FailSafeReasons::from_bits(r.reasons).describe(),
        }
    }
}

/// The rows of a telemetry CSV, by column name (the filter-dependent columns left out).
pub fn read_telemetry(path: &Path) -> std::io::Result<Vec<TelemetryRow<'static>>> {
    let mut r = csv::Reader::from_path(path)?;
    r.deserialize().collect::<Result<_, _>>().map_err(std::io::Error::other)
}

/// The non-zero counts of `it`, by name.
fn nonzero(it: impl Iterator<Item = (&'static str, u64)>) -> BTreeMap<String, u64> {
    it.filter(|(_, n)| *n > 0).map(|(k, n)| (k.to_string(), n)).collect()
}
