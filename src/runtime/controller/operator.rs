//! The controller's lines for a person: the periodic stats line rounded to meaningful digits
//! with the current T̂, T^d, ĉ, U, U^d and β; the STATUS= line; and the warnings in words of
//! [`crate::runtime::human`] (a key on one side only, no samples, a timeout shorter than the
//! samples' period). On the tokio side, from the tick records and snapshots.

use std::net::SocketAddr;

use crate::core::controller::FailSafeReasons;
use crate::core::model::cstr::Cstr;
use crate::runtime::human::{KeyNotice, SampleCadence, Side, Silence, sig};

use super::config::ControllerConfig;
use super::rt_loop::{Snapshot, TickRecord};

/// What the operator lines need beyond the snapshot.
#[derive(Debug, Clone)]
pub struct Operator {
    key: KeyNotice,
    silence: Silence,
    cadence: SampleCadence,
    model: Cstr,
    plant: SocketAddr,
    t_desired_k: f64,
    u_design: f64,
    /// U and β of the newest tick record.
    last_u: f64,
    last_beta: f64,
    /// The newest record's wakeup, monotonic ns: the time of the tokio side's checks.
    last_ns: u64,
}

impl Operator {
    /// For a daemon running `cfg`, started at monotonic `now_ns`.
    pub fn new(cfg: &ControllerConfig, now_ns: u64) -> Self {
        let model = cfg.physical.groups();
        Operator {
            key: KeyNotice::new(Side::Controller),
            silence: Silence::new(cfg.plant, now_ns),
            cadence: SampleCadence::new(cfg.sample_timeout_ms),
            t_desired_k: model.temperature(cfg.control.law(&model).x_desired[1]),
            u_design: cfg.physical.design_u_cal_cm2_s_k,
            model,
            plant: cfg.plant,
            last_u: f64::NAN,
            last_beta: f64::NAN,
            last_ns: now_ns,
        }
    }

    /// Take one tick record; the warning a new sample brings, if any.
    pub fn on_record(&mut self, r: &TickRecord) -> Option<String> {
        self.last_u = r.u_cal_cm2_s_k;
        self.last_beta = r.beta;
        self.last_ns = r.timing.woke_ns;
        if r.new_samples > 0 {
            self.silence.on_sample(r.timing.woke_ns);
            return self.cadence.on_sample(r.timing.woke_ns);
        }
        None
    }

    /// The key mismatch the snapshot's counters show, once: (reason, sentence).
    pub fn key_mismatch(&mut self, s: &Snapshot) -> Option<(&'static str, &'static str)> {
        self.key.check(&s.core.rejected, s.core.samples_ok)
    }

    /// The no-sample warning due at monotonic `now_ns`, if any (rate-limited).
    pub fn silence(&mut self, now_ns: u64) -> Option<String> {
        self.silence.poll(now_ns.max(self.last_ns))
    }

    /// T̂ and ĉ, or None before the first sample: until then the estimate is the filter's
    /// prior, not an estimate of anything.
    pub fn estimate(&self, s: &Snapshot) -> Option<(f64, f64)> {
        s.sample.map(|_| {
            (self.model.temperature(s.estimate.x[1]), self.model.concentration(s.estimate.x[0]))
        })
    }

    fn mode(s: &Snapshot) -> String {
        let mode = if s.alarms.tripped() {
            "TRIPPED (maximum cooling until acknowledged)".into()
        } else if s.reasons == 0 {
            "normal".into()
        } else {
            format!("FAIL-SAFE ({})", FailSafeReasons::from_bits(s.reasons).describe())
        };
        match s.alarms.standing() {
            0 => mode,
            1 => format!("{mode}, 1 alarm standing"),
            n => format!("{mode}, {n} alarms standing"),
        }
    }

    /// The periodic line: what the loop does now, then its counters, rounded.
    pub fn stats_line(&self, s: &Snapshot, wakeup_p99_us: f64) -> String {
        let est = match (self.estimate(s), s.sample) {
            (Some((t, c)), Some(l)) => format!(
                "T̂ {} K (T^d {} K, last y {} K at plant t {} s), ĉ {} mol/cm³",
                sig(t, 4),
                sig(self.t_desired_k, 4),
                sig(l.temperature_k, 4),
                sig(l.plant_time_s, 6),
                sig(c, 3)
            ),
            _ => format!(
                "T̂ — (no sample yet from {}), T^d {} K",
                self.plant,
                sig(self.t_desired_k, 4)
            ),
        };
        let law = super::stats::LawReport::from(s.core.law_figures());
        let rate = law
            .u_changes_per_minute
            .map_or("rate: none yet".into(), |r| format!("{}/min", sig(r, 3)));
        let rejected = s
            .core
            .rejected
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(r, n)| format!("{r} {n}"))
            .collect::<Vec<_>>();
        format!(
            "{}: {est}; U {} (U^d {}) cal/(cm² s K), β {}; changes of U {} ({rate}); \
             samples {} ok, {} rejected{}; ticks {}, deadline misses {} ({} this interval), \
             wakeup p99 {} µs{}",
            Self::mode(s),
            sig(self.last_u, 3),
            sig(self.u_design, 3),
            sig(self.last_beta, 3),
            s.core.u_changes,
            s.core.samples_ok,
            s.core.rejected.total(),
            if rejected.is_empty() { String::new() } else { format!(" ({})", rejected.join(", ")) },
            s.ticks,
            s.lifetime.deadline_misses,
            s.interval.deadline_misses,
            sig(wakeup_p99_us, 3),
            match s.looped.recorder_events_lost {
                0 => String::new(),
                n => format!("; recording: {n} events lost"),
            },
        )
    }

    /// The STATUS= line (`systemctl status`).
    pub fn status(&self, s: &Snapshot, now_ns: u64) -> String {
        let t = match self.estimate(s) {
            Some((t, _)) => format!("T̂ {} K", sig(t, 4)),
            None => format!(
                "T̂ none yet: no sample from {} for {} s",
                self.plant,
                self.silence.silent_s(now_ns.max(self.last_ns))
            ),
        };
        format!(
            "{}; ticks {}, deadline misses {}, samples {} ok / {} rejected, {t}",
            Self::mode(s),
            s.ticks,
            s.lifetime.deadline_misses,
            s.core.samples_ok,
            s.core.rejected.total(),
        )
    }
}
