//! The core's counters and the law's figures over a plant session.

use crate::core::actuator::ReadbackCounts;
use crate::core::bank::BankCounts;
use crate::core::model::cstr::Cstr;
use crate::core::protocol::{PlantState, RejectCounts};

use super::reasons::FailSafeReason;

/// Counters of the core (monotonic over the process lifetime, but the law's figures, which
/// are the current plant session's).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CoreCounters {
    /// Samples accepted and fed to the filter.
    pub samples_ok: u64,
    /// Entries into each fail-safe reason, in [`FailSafeReason::ALL`]'s order: the reason
    /// rising at a tick's health update (the start's `no_samples` counts as one).
    pub fail_safe_entries: [u64; FailSafeReason::ALL.len()],
    /// Datagrams rejected, by reason.
    pub rejected: RejectCounts,
    /// Filter failures (each followed by a re-initialisation from the last good estimate).
    pub filter_failures: u64,
    /// Times `filter_max_failures` within the window sent the loop fail-safe.
    pub filter_fail_safes: u64,
    /// Covariance inflations by the consistency monitor.
    pub consistency_inflations: u64,
    /// Polls (ticks) that found more than one new sample: a catch-up after a stall.
    pub catch_up_ticks: u64,
    /// The most samples one poll found.
    pub max_samples_per_tick: u64,
    /// New plant sessions detected (sequence numbers started over).
    pub sessions: u64,
    /// Changes between normal and fail-safe mode.
    pub mode_changes: u64,
    /// Filter restarts after `max_consecutive` innovation-gate rejections.
    pub gate_restarts: u64,
    /// Gaps between commands longer than the plant's command timeout (each restarted the
    /// filter's covariance at the next sample: `plant_command_timeout_ns`).
    pub command_gaps: u64,
    /// Samples whose send stamp (`sent_unix_ns`) disagreed with the controller's own
    /// observation of when it came (not a Unix clock, or a wrong one): their stamp was not used
    /// for the input timing (protocol v1; docs/PROTOCOL.md, "What sent_unix_ns is used for").
    pub implausible_stamps: u64,
    /// The version the plant was found to speak (None: not yet; `Negotiation::settled`:
    /// the version of its samples once it has held for a few of them).
    pub peer_version: Option<u8>,
    /// Commands produced before the plant's version was known (before its first accepted
    /// sample, and after a new session's): on `auto` these go out in version 2, and a
    /// version-1 plant refuses them (as `version`); no later one.
    pub commands_before_peer: u64,
    /// Samples that carried the plant's read-back (version 2).
    pub readback_samples: u64,
    /// What the plant last said it does with U (version 2; None: never said).
    pub plant_state: Option<PlantState>,
    /// Changes of `plant_state` (the first report included).
    pub plant_mode_changes: u64,
    /// Read-backs in which the plant, following commands, applied a U other than the one of
    /// the command it names (an actuator fault an operator must see).
    pub actuator_mismatches: u64,
    /// The read-back check: refusals by reason, disagreements by kind, the discrepancy time
    /// (`core::actuator`).
    pub readback: ReadbackCounts,
    /// The bank of two filters (`core::bank`): which hypothesis of U the estimate integrates.
    pub bank: BankCounts,
    /// Commands produced.
    pub commands: u64,
    /// Commands whose U differs from the previous command's: changes of U at the actuator
    /// (fail-safe ones included).
    pub u_changes: u64,
    /// What the actuator limits did (`control.min_dwell_s`, `control.rate_limit_…`).
    pub actuator: crate::core::control::ActuatorCounts,
    /// What the law's caution did (`control.caution`; zero without it).
    pub caution: crate::core::caution::CautionCounts,
    /// Plant time between consecutive accepted samples of the current session, summed, s:
    /// the time the figures below are over.
    pub law_time_s: f64,
    /// ∫ U dt over `law_time_s`, with the U the plant was sent, cal/(cm² s K)·s.
    pub u_integral: f64,
    /// The part of `law_time_s` that followed a sample at which the law was singular
    /// (|β| ≤ ε: U = U^d), s.
    pub singular_time_s: f64,
    /// Changes of U over the figures' span: `u_changes` since the current plant session
    /// started (the first session: since the start).
    pub law_u_changes: u64,
}

/// Per-run figures of the law, from [`CoreCounters`].
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct LawFigures {
    /// Changes of U per minute of plant time.
    pub u_changes_per_minute: f64,
    /// Time-averaged U, cal/(cm² s K).
    pub mean_u_cal_cm2_s_k: f64,
    /// Fraction of plant time in the singular interval.
    pub singular_time_fraction: f64,
}

impl CoreCounters {
    /// A count that moves when something about the plant's side of the wire is to be logged
    /// at once: the first implausible send stamp, the version the plant speaks, a change of
    /// the plant's mode, the first actuator mismatch, a refused read-back, the bank's two
    /// filters starting and the other taking over (the tokio side limits the rate of the
    /// lines a peer can drive).
    pub fn wire_events(&self) -> u64 {
        self.implausible_stamps.min(1)
            + u64::from(self.peer_version.unwrap_or(0))
            + self.plant_mode_changes
            + self.actuator_mismatches.min(1)
            + self.readback.refused_total()
            + self.bank.episodes
            + self.bank.switches
    }

    /// The law's figures in the current plant session (NaN before two samples).
    pub fn law_figures(&self) -> LawFigures {
        let t = self.law_time_s;
        let per = |x: f64| if t > 0.0 { x / t } else { f64::NAN };
        LawFigures {
            u_changes_per_minute: per(self.law_u_changes as f64 * 60.0),
            mean_u_cal_cm2_s_k: per(self.u_integral),
            singular_time_fraction: per(self.singular_time_s),
        }
    }

    /// A new plant session: the law's figures start over.
    pub(super) fn restart_law_figures(&mut self) {
        self.law_time_s = 0.0;
        self.u_integral = 0.0;
        self.singular_time_s = 0.0;
        self.law_u_changes = 0;
    }
}

impl CoreCounters {
    /// The law's accounting over the interval from `t0` to `t1` between two samples: the
    /// plant applied `u_before` (dimensionless) up to `split`, then `u_after`.
    pub(super) fn account_law(
        &mut self,
        model: &Cstr,
        (t0, t1): (f64, f64),
        u_before: f64,
        split: f64,
        u_after: f64,
        singular: bool,
    ) {
        self.law_time_s += t1 - t0;
        self.u_integral +=
            model.u_physical(u_before) * (split - t0) + model.u_physical(u_after) * (t1 - split);
        if singular {
            self.singular_time_s += t1 - t0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::*;

    #[test]
    fn the_law_figures_are_time_averages() {
        let mut c = core(ControlMode::Unfiltered);
        // Before two samples there is no time to average over: null in the stats report
        // (which must read back: `hil` reads the controller's stats file).
        let r = crate::runtime::controller::stats::LawReport::from(c.counters().law_figures());
        assert_eq!(r, Default::default());
        let json = serde_json::to_string(&r).unwrap();
        assert_eq!(
            serde_json::from_str::<crate::runtime::controller::stats::LawReport>(&json).unwrap(),
            r
        );
        c.law.law.singular_epsilon = f64::INFINITY;
        // Always singular: U = U^d all the time.
        alternate(&mut c, 101);
        let f = c.counters().law_figures();
        assert!((c.counters().law_time_s - 10.0).abs() < 1e-9);
        assert!((f.mean_u_cal_cm2_s_k - 5e-4).abs() < 1e-15, "{f:?}");
        assert!((f.singular_time_fraction - 1.0).abs() < 1e-12, "{f:?}");
        assert_eq!(f.u_changes_per_minute, 0.0);
        let mut c = core(ControlMode::Unfiltered);
        alternate(&mut c, 101);
        let f = c.counters().law_figures();
        // 0 and 1.5e-3 in turn, each for half the time; 101 changes in 10 s.
        assert!((f.mean_u_cal_cm2_s_k - 7.5e-4).abs() < 1e-12, "{f:?}");
        assert_eq!(f.singular_time_fraction, 0.0);
        assert!((f.u_changes_per_minute - 606.0).abs() < 1e-9, "{f:?}");
        let r = crate::runtime::controller::stats::LawReport::from(f);
        assert_eq!(r.singular_time_fraction, Some(0.0));
        assert_eq!(r.u_changes_per_minute, Some(f.u_changes_per_minute));
    }
}
