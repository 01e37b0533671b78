//! Why the loop is fail-safe: the reasons, the health they are judged from, and the filter's
//! failure budget.

use super::CoreSettings;

/// A reason for the controller to be in fail-safe mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailSafeReason {
    /// No valid sample yet, or none for `sample_timeout`.
    NoSamples,
    /// Too many consecutive deadline misses.
    DeadlineMisses,
    /// The filter failed and is recovering.
    Filter,
}

impl FailSafeReason {
    /// Every reason, in the order they are described.
    pub const ALL: [FailSafeReason; 3] =
        [FailSafeReason::NoSamples, FailSafeReason::DeadlineMisses, FailSafeReason::Filter];

    /// Its name in logs and stats.
    pub fn as_str(self) -> &'static str {
        match self {
            FailSafeReason::NoSamples => "no_samples",
            FailSafeReason::DeadlineMisses => "deadline_misses",
            FailSafeReason::Filter => "filter_failure",
        }
    }

    /// Its bit in [`FailSafeReasons::bits`].
    const fn bit(self) -> u8 {
        match self {
            FailSafeReason::NoSamples => 1,
            FailSafeReason::DeadlineMisses => 2,
            FailSafeReason::Filter => 4,
        }
    }
}

/// Why the controller is in fail-safe mode: a set of [`FailSafeReason`]s (empty: normal).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FailSafeReasons(u8);

impl From<FailSafeReason> for FailSafeReasons {
    fn from(r: FailSafeReason) -> Self {
        FailSafeReasons(r.bit())
    }
}

impl FailSafeReasons {
    /// No reason: normal operation.
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// `r` holds.
    pub fn contains(self, r: FailSafeReason) -> bool {
        self.0 & r.bit() != 0
    }

    /// `r` holds if `on`.
    pub fn set(&mut self, r: FailSafeReason, on: bool) {
        if on {
            self.0 |= r.bit();
        } else {
            self.0 &= !r.bit();
        }
    }

    /// The reasons that hold, in the order of [`FailSafeReason::ALL`].
    pub fn iter(self) -> impl Iterator<Item = FailSafeReason> {
        FailSafeReason::ALL.into_iter().filter(move |r| self.contains(*r))
    }

    /// As one byte (telemetry and stats keep the set so: no heap, `Copy`); see
    /// [`Self::from_bits`].
    pub fn bits(self) -> u8 {
        self.0
    }

    /// The set of [`Self::bits`]; bits of no reason are dropped.
    pub fn from_bits(bits: u8) -> Self {
        FailSafeReasons(bits & FailSafeReason::ALL.iter().fold(0, |m, r| m | r.bit()))
    }

    /// Names of the reasons, for logs ("no_samples+filter_failure"; "none" when empty).
    pub fn describe(self) -> String {
        let v: Vec<&str> = self.iter().map(FailSafeReason::as_str).collect();
        if v.is_empty() { "none".into() } else { v.join("+") }
    }
}

/// Most failures a failure budget may count (config `filter.failures.max_failures`).
pub const MAX_FAILURE_BUDGET: usize = 64;

/// The failure budget: the plant times of the recent filter failures, a ring of the last
/// `filter_max_failures`.
#[derive(Debug, Clone)]
pub(super) struct FailureBudget {
    pub(super) times: [f64; MAX_FAILURE_BUDGET],
    /// The next slot.
    pub(super) head: usize,
}

impl FailureBudget {
    pub(super) fn new() -> Self {
        FailureBudget { times: [f64::NEG_INFINITY; MAX_FAILURE_BUDGET], head: 0 }
    }

    /// Record a filter failure at plant time `t_s`; true when `max_failures` of them fall
    /// within the window ending at it.
    pub(super) fn spend(&mut self, t_s: f64, max_failures: u32, window_s: f64) -> bool {
        let n = (max_failures as usize).clamp(1, MAX_FAILURE_BUDGET);
        self.times[self.head % n] = t_s;
        self.head = (self.head + 1) % n;
        // The oldest of the last n failures is the slot to be written next.
        let oldest = self.times[self.head % n];
        t_s - oldest <= window_s
    }
}

/// The loop's health: why it is fail-safe, and what that is judged from.
#[derive(Debug, Clone, Copy)]
pub(super) struct Health {
    pub(super) reasons: FailSafeReasons,
    /// Monotonic time of the last valid sample.
    pub(super) last_valid_ns: Option<u64>,
    /// Monotonic time the core started (the sample timeout counts from it before a sample).
    pub(super) start_ns: u64,
    /// Valid samples still to come before a filter failure stops holding the loop fail-safe.
    pub(super) recovering: u32,
}

impl Health {
    /// The filter failed or restarted: `samples` valid samples (at least one) before it is
    /// trusted again.
    pub(super) fn recover(&mut self, samples: u32) {
        self.recovering = samples.max(1);
    }

    /// The reasons at `now_ns` with `consecutive_misses`; true when the mode changed.
    pub(super) fn update(
        &mut self,
        now_ns: u64,
        consecutive_misses: u64,
        s: &CoreSettings,
    ) -> bool {
        let before = self.reasons;
        let since = self.last_valid_ns.unwrap_or(self.start_ns);
        let stale =
            self.last_valid_ns.is_none() || now_ns.saturating_sub(since) > s.sample_timeout_ns;
        self.reasons.set(FailSafeReason::NoSamples, stale);
        self.reasons.set(
            FailSafeReason::DeadlineMisses,
            s.max_consecutive_misses > 0 && consecutive_misses >= s.max_consecutive_misses,
        );
        self.reasons.set(FailSafeReason::Filter, self.recovering > 0);
        before.is_empty() != self.reasons.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::*;

    #[test]
    fn fail_safe_reasons_are_a_set_that_iterates_in_order_and_keeps_its_bits() {
        let mut r = FailSafeReasons::default();
        assert_eq!((r.is_empty(), r.describe()), (true, "none".to_string()));
        r.set(FailSafeReason::Filter, true);
        r.set(FailSafeReason::NoSamples, true);
        r.set(FailSafeReason::DeadlineMisses, true);
        r.set(FailSafeReason::DeadlineMisses, false);
        assert_eq!(
            r.iter().collect::<Vec<_>>(),
            [FailSafeReason::NoSamples, FailSafeReason::Filter]
        );
        assert_eq!(r.describe(), "no_samples+filter_failure");
        assert!(r.contains(FailSafeReason::Filter) && !r.contains(FailSafeReason::DeadlineMisses));
        assert_eq!(FailSafeReasons::from_bits(r.bits()), r);
        assert_eq!(FailSafeReasons::from_bits(0xf8), FailSafeReasons::default());
    }

    #[test]
    fn each_entry_into_a_fail_safe_reason_is_counted_once() {
        let mut c = core(ControlMode::Filtered);
        let entries = |c: &ControllerCore| c.counters().fail_safe_entries;
        // The start holds no_samples: one entry, however many ticks it lasts.
        c.poll_command(MonoNs(1), UnixNs(0), 0);
        c.poll_command(MonoNs(2), UnixNs(0), 0);
        assert_eq!(entries(&c), [1, 0, 0]);
        feed(&mut c, 0, 0.0, 460.0, 3).unwrap();
        c.poll_command(MonoNs(4), UnixNs(0), 0);
        // Deadline misses in a row, twice, with a good tick between.
        for k in 0..2 {
            c.poll_command(MonoNs(5 + 3 * k), UnixNs(0), 5);
            c.poll_command(MonoNs(6 + 3 * k), UnixNs(0), 5);
            c.poll_command(MonoNs(7 + 3 * k), UnixNs(0), 0);
        }
        let i = FailSafeReason::ALL.iter().position(|r| *r == FailSafeReason::DeadlineMisses);
        let mut want = [1, 0, 0];
        want[i.unwrap()] += 2;
        assert_eq!(entries(&c), want);
    }

    #[test]
    fn deadline_misses_and_filter_failures_go_fail_safe_and_recover() {
        let mut c = core(ControlMode::Filtered);
        feed(&mut c, 0, 0.0, 460.0, 0).unwrap();
        assert_eq!(c.poll_command(MonoNs(1), UnixNs(0), 4).mode, Mode::Normal);
        assert_eq!(c.poll_command(MonoNs(2), UnixNs(0), 5).mode, Mode::FailSafe);
        assert_eq!(c.reasons().describe(), "deadline_misses");
        assert_eq!(c.poll_command(MonoNs(3), UnixNs(0), 0).mode, Mode::Normal);
        // A gap the filter cannot bridge (> max_gap_s = 60 s) is a filter failure. (10 ms
        // later: a plant could have run that far by then, so it is not implausible.)
        let ms = 1_000_000;
        feed(&mut c, 1, 100.0, 460.0, 10 * ms).unwrap();
        assert_eq!(c.counters().filter_failures, 1);
        assert_eq!(c.poll_command(MonoNs(10 * ms + 1), UnixNs(0), 0).mode, Mode::FailSafe);
        for k in 2..5 {
            feed(&mut c, k, 100.0 + k as f64 * 0.1, 460.0, 10 * ms + k).unwrap();
        }
        assert_eq!(c.poll_command(MonoNs(11 * ms), UnixNs(0), 0).mode, Mode::Normal);
        assert!(c.estimate().x.iter().all(|v| v.is_finite()));
    }
}
