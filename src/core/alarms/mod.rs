//! Alarms on the reactor's temperature and the filter's health, and the high-high trip.
//!
//! Pure, like the rest of the core: every evaluation takes the plant time of the sample it
//! answers (plant seconds), so delays run on the plant's clock and the state machine is tested
//! in simulated time. Nothing here allocates: the median window is a fixed array.
//!
//! **The alarms** (config `alarms`, docs/ALARMS.md):
//!
//! | name | on | raised when |
//! |---|---|---|
//! | `measured_high`, `measured_low` | the raw measurement, median of the last N samples | above / below the limit |
//! | `estimate_high`, `estimate_low` | T̂, the filter's estimate | above / below the limit |
//! | `measured_high_high`, `estimate_high_high` | as above | above the trip limit: the **trip** |
//! | `filter_inconsistent` | the core's filter events | a covariance inflation, a refused filter step or a gate restart within `hold_s` |
//! | `filter_fail_safe` | the core's health | the loop is fail-safe because the filter is not trusted (restarted, recovering) |
//! | `extinguished` | x̂ against the model's point of no return | the estimate is past the separatrix of the least cooling (`model::ignition`): no U in range re-ignites the reactor |
//! | `state_unknown` | the controller's start | the state saved before a restart could not be restored: the **trip** from the start |
//! | `actuator` | the plant's read-back (protocol v2) | it disagreed with the commands for `tolerance_s` (`core::actuator`'s discrepancy time) |
//!
//! A limit alarm is raised once its value has been past the limit for `on_delay_s` and cleared
//! once it has been back by more than `deadband_k` for `off_delay_s`; a value inside the
//! deadband restarts both delays, so noise about the limit cannot chatter it. The measured
//! alarms see a median, not the samples: under error model I a single sample is ±46 K
//! (docs/MODEL.md), and a median needs half its window past the limit, which one wild sample
//! never is. They are blind until the window is full (N samples of a session).
//!
//! **States** (ISA-18.2's alarm state model, states A–E): `NORM` (normal), `UNACK` (active,
//! unacknowledged), `ACKED` (active, acknowledged), `RTNUN` (returned to normal,
//! unacknowledged) and, for the trips, `LATCHED` (returned to normal, still latched). An
//! acknowledgement moves `UNACK` → `ACKED`, `RTNUN` → `NORM` and `LATCHED` → `NORM`. Shelving,
//! suppression by design and out-of-service (states F–H) are not implemented: every
//! configured alarm is always annunciated.
//!
//! **The trip** holds while either high-high alarm is not `NORM`: the command is maximum
//! cooling (the upper bound of U), whatever the law, the fail-safe U or the operator asked
//! (`ControllerCore::decide`). A trip alarm latches: when its temperature is back below the
//! limit less the deadband it goes to `LATCHED`, not `RTNUN`, and only an acknowledgement given
//! then releases it. An acknowledgement while the temperature is still high acknowledges the
//! alarm (`ACKED`) but does not pre-arm the release: the operator acknowledges again once it
//! is clear, as a trip's reset is done on a plant seen to be safe.

mod spec;
mod view;

pub use spec::{
    ActuatorSpec, AlarmsSpec, ConditionSpec, DelaySpec, LimitSpec, MAX_MEDIAN_SAMPLES, SpecChange,
};
pub use view::{AlarmEntry, AlarmId, AlarmState, AlarmView, Priority};

use view::Direction;

/// A condition held for a delay: the debounced `active`, and since when (plant time) the
/// opposite has held without a break.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Debounce {
    active: bool,
    pending_since: Option<f64>,
}

impl Debounce {
    /// The condition at `t_s`: Some(true) raise, Some(false) clear, None neither (inside the
    /// deadband, or no value: both delays start over). True when `active` changed.
    fn update(&mut self, t_s: f64, want: Option<bool>, on_delay_s: f64, off_delay_s: f64) -> bool {
        match want {
            Some(w) if w != self.active => {
                let since = *self.pending_since.get_or_insert(t_s);
                let delay = if w { on_delay_s } else { off_delay_s };
                if t_s - since >= delay {
                    self.active = w;
                    self.pending_since = None;
                    return true;
                }
                false
            }
            _ => {
                self.pending_since = None;
                false
            }
        }
    }
}

impl Default for AlarmView {
    fn default() -> Self {
        Alarms::new(&AlarmsSpec::default()).view()
    }
}

/// What the filter's alarms are judged from, at a sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FilterHealth {
    /// Covariance inflations, refused filter steps and gate restarts so far (monotonic).
    pub events: u64,
    /// The loop is fail-safe because of the filter.
    pub fail_safe: bool,
}

/// The median of the last N measurements, in a fixed ring.
#[derive(Debug, Clone)]
struct MedianWindow {
    ring: [f64; MAX_MEDIAN_SAMPLES],
    n: usize,
    len: usize,
    head: usize,
}

impl MedianWindow {
    fn new(n: usize) -> Self {
        let n = n.clamp(1, MAX_MEDIAN_SAMPLES);
        MedianWindow { ring: [0.0; MAX_MEDIAN_SAMPLES], n, len: 0, head: 0 }
    }

    fn clear(&mut self) {
        (self.len, self.head) = (0, 0);
    }

    /// Take `x`; the median once the window is full.
    fn push(&mut self, x: f64) -> Option<f64> {
        self.ring[self.head] = x;
        self.head = (self.head + 1) % self.n;
        self.len = (self.len + 1).min(self.n);
        if self.len < self.n {
            return None;
        }
        let mut w = [0.0; MAX_MEDIAN_SAMPLES];
        let w = &mut w[..self.n];
        w.copy_from_slice(&self.ring[..self.n]);
        let mid = self.n / 2;
        let (_, m, _) = w.select_nth_unstable_by(mid, f64::total_cmp);
        Some(*m)
    }
}

/// One alarm's settings and state.
#[derive(Debug, Clone, Copy)]
struct Alarm {
    entry: AlarmEntry,
    deadband_k: f64,
    on_delay_s: f64,
    off_delay_s: f64,
    debounce: Debounce,
}

impl Alarm {
    fn new(id: AlarmId, spec: &AlarmsSpec) -> Self {
        let (enabled, priority, limit_k, deadband_k, on_delay_s, off_delay_s) =
            match (spec.limit(id), spec.condition(id)) {
                (Some(l), _) => {
                    let p = if id.is_trip() { Priority::Critical } else { l.priority };
                    (l.enabled, p, l.limit_k, l.deadband_k, l.on_delay_s, l.off_delay_s)
                }
                (None, Some(c)) => (c.enabled, c.priority, f64::NAN, 0.0, 0.0, c.hold_s),
                (None, None) if id == AlarmId::Actuator => {
                    let a = &spec.actuator;
                    (a.enabled, a.priority, f64::NAN, 0.0, 0.0, a.hold_s)
                }
                (None, None) if id == AlarmId::Extinguished => {
                    let e = &spec.extinguished;
                    (e.enabled, e.priority, f64::NAN, 0.0, e.on_delay_s, e.off_delay_s)
                }
                // state_unknown: not configured on its own (there whenever the alarms are),
                // critical as a trip is; its condition clears at once (`handle_reactor`).
                (None, None) => (true, Priority::Critical, f64::NAN, 0.0, 0.0, 0.0),
            };
        Alarm {
            entry: AlarmEntry {
                id,
                enabled: enabled && spec.enabled,
                state: AlarmState::Normal,
                priority,
                limit_k,
                value_k: f64::NAN,
                changed_at_s: f64::NAN,
            },
            deadband_k,
            on_delay_s,
            off_delay_s,
            debounce: Debounce::default(),
        }
    }

    /// The raise/clear condition of a limit alarm at `value`.
    fn limit_condition(&self, value: f64) -> Option<bool> {
        let (l, d) = (self.entry.limit_k, self.deadband_k);
        match self.entry.id.direction() {
            Direction::High if value > l => Some(true),
            Direction::High if value < l - d => Some(false),
            Direction::Low if value < l => Some(true),
            Direction::Low if value > l + d => Some(false),
            _ => None,
        }
    }

    /// The condition `want` at `t_s` with `value`; true when the state changed.
    fn step(&mut self, t_s: f64, want: Option<bool>, value: f64) -> bool {
        if !self.entry.enabled
            || !self.debounce.update(t_s, want, self.on_delay_s, self.off_delay_s)
        {
            return false;
        }
        let next = self.entry.state.on_condition(self.debounce.active, self.entry.id.is_trip());
        self.set(next, t_s, value)
    }

    fn set(&mut self, next: AlarmState, t_s: f64, value: f64) -> bool {
        if next == self.entry.state {
            return false;
        }
        self.entry.state = next;
        self.entry.changed_at_s = t_s;
        self.entry.value_k = value;
        true
    }
}

/// The controller's alarms: their settings, states and the median of the measurements.
#[derive(Debug, Clone)]
pub struct Alarms {
    alarms: [Alarm; AlarmId::COUNT],
    median: MedianWindow,
    /// Plant time of the last evaluation (a new session starts plant time over).
    last_t_s: f64,
    /// [`FilterHealth::events`] at the last evaluation.
    filter_events: u64,
    /// The latest median of the measurements, K (NaN until the window is full).
    median_k: f64,
    changes: u64,
    /// `alarms.actuator.tolerance_s` (kept with the alarms off too: the read-back's
    /// discrepancy time is capped at it, `core::actuator`).
    actuator_tolerance_s: f64,
}

impl Alarms {
    /// The alarms `spec` describes (validated), all `NORM`.
    pub fn new(spec: &AlarmsSpec) -> Self {
        let alarms = AlarmId::ALL.map(|id| Alarm::new(id, spec));
        // Indexed by AlarmId::index, not in the order of ALL.
        let mut by_index = alarms;
        for a in alarms {
            by_index[a.entry.id.index()] = a;
        }
        Alarms {
            alarms: by_index,
            median: MedianWindow::new(spec.measured_median_samples as usize),
            last_t_s: f64::NEG_INFINITY,
            filter_events: 0,
            median_k: f64::NAN,
            changes: 0,
            actuator_tolerance_s: spec.actuator.tolerance_s,
        }
    }

    /// Take the limits, deadbands, delays and priorities of `spec` (a SIGHUP's, validated)
    /// from the next sample on. Every state stays, a latched trip included, and so do the
    /// delays under way: each sample's condition is read against the limits in force, so a
    /// value already past a lowered limit has been past it at least as long as its pending
    /// delay says. Which alarms exist and the median's length stay as started
    /// ([`AlarmsSpec::differences`]). No allocation.
    pub fn reconfigure(&mut self, spec: &AlarmsSpec) {
        for a in &mut self.alarms {
            let new = Alarm::new(a.entry.id, spec);
            a.entry.priority = new.entry.priority;
            a.entry.limit_k = new.entry.limit_k;
            a.deadband_k = new.deadband_k;
            a.on_delay_s = new.on_delay_s;
            a.off_delay_s = new.off_delay_s;
        }
        self.actuator_tolerance_s = spec.actuator.tolerance_s;
    }

    /// Any alarm is configured.
    pub fn enabled(&self) -> bool {
        self.alarms.iter().any(|a| a.entry.enabled)
    }

    /// Plant time went back (a new session): delays and the median start over; states stay.
    fn clock(&mut self, t_s: f64) {
        if t_s < self.last_t_s {
            self.median.clear();
            self.median_k = f64::NAN;
            for a in &mut self.alarms {
                a.debounce.pending_since = None;
            }
        }
        self.last_t_s = t_s;
    }

    fn step(&mut self, id: AlarmId, t_s: f64, want: Option<bool>, value: f64) {
        if self.alarms[id.index()].step(t_s, want, value) {
            self.changes += 1;
        }
    }

    fn step_limit(&mut self, id: AlarmId, t_s: f64, value: f64) {
        let want = self.alarms[id.index()].limit_condition(value);
        self.step(id, t_s, want, value);
    }

    /// A measured temperature at plant time `t_s` (every sample that passed the codec, the
    /// plausibility check and the sequence check: the filter's gate has no say here).
    pub fn handle_measurement(&mut self, t_s: f64, temperature_k: f64) {
        if !self.enabled() {
            return;
        }
        self.clock(t_s);
        let Some(m) = self.median.push(temperature_k) else { return };
        self.median_k = m;
        for id in [AlarmId::MeasuredHighHigh, AlarmId::MeasuredHigh, AlarmId::MeasuredLow] {
            self.step_limit(id, t_s, m);
        }
    }

    /// The estimate T̂ and the filter's health after the sample at plant time `t_s`.
    pub fn handle_estimate(&mut self, t_s: f64, t_hat_k: f64, filter: FilterHealth) {
        if !self.enabled() {
            return;
        }
        self.clock(t_s);
        for id in [AlarmId::EstimateHighHigh, AlarmId::EstimateHigh, AlarmId::EstimateLow] {
            self.step_limit(id, t_s, t_hat_k);
        }
        let new_events = filter.events > self.filter_events;
        self.filter_events = filter.events;
        self.step(AlarmId::FilterInconsistent, t_s, Some(new_events), f64::NAN);
        self.step(AlarmId::FilterFailSafe, t_s, Some(filter.fail_safe), f64::NAN);
    }

    /// The read-back's discrepancy time (`core::actuator`) after the sample at plant time
    /// `t_s`: the actuator alarm's condition holds once it has reached the tolerance and
    /// stops once it is back at 0 (between, neither: the alarm stays as it is, and a hold
    /// under way starts over).
    pub fn handle_actuator(&mut self, t_s: f64, discrepancy_s: f64) {
        if !self.enabled() {
            return;
        }
        self.clock(t_s);
        let want = if discrepancy_s >= self.actuator_tolerance_s {
            Some(true)
        } else if discrepancy_s <= 0.0 {
            Some(false)
        } else {
            None
        };
        self.step(AlarmId::Actuator, t_s, want, f64::NAN);
    }

    /// `alarms.actuator.tolerance_s` in force, s.
    pub fn actuator_tolerance_s(&self) -> f64 {
        self.actuator_tolerance_s
    }

    /// The reactor as the model sees it after the sample at plant time `t_s` (after
    /// [`Self::handle_estimate`]): `extinguished`, the estimate (T̂ `t_hat_k`) is past the
    /// point of no return (`model::ignition`); and a `state_unknown` trip raised at the start
    /// latches at the first sample (its cause, a start without the saved state, is over once
    /// the controller sees the reactor; the trip holds until acknowledged).
    pub fn handle_reactor(&mut self, t_s: f64, t_hat_k: f64, extinguished: bool) {
        if !self.enabled() {
            return;
        }
        self.step(AlarmId::Extinguished, t_s, Some(extinguished), t_hat_k);
        self.step(AlarmId::StateUnknown, t_s, Some(false), f64::NAN);
    }

    /// The state saved before a restart could not be restored: `state_unknown` is raised
    /// (unacknowledged, a trip: maximum cooling until it is acknowledged once latched) at
    /// plant time `t_s`. Nothing without the alarms (false).
    pub fn raise_state_unknown(&mut self, t_s: f64) -> bool {
        if !self.enabled() {
            return false;
        }
        let a = &mut self.alarms[AlarmId::StateUnknown.index()];
        a.debounce = Debounce { active: true, pending_since: None };
        if a.set(AlarmState::Unacknowledged, t_s, f64::NAN) {
            self.changes += 1;
        }
        true
    }

    /// Take the states saved before a restart (`states[i]` for [`AlarmId::ALL`]`[i]`), as
    /// they were: an active one active (it clears through its off-delay like any other), a
    /// latched trip latched. Not counted as changes (nothing happened in this run); the
    /// values and times of the changes are this run's (NaN). Alarms not configured stay out.
    pub fn restore(&mut self, states: &[AlarmState; AlarmId::COUNT]) {
        for (id, st) in AlarmId::ALL.into_iter().zip(states) {
            let a = &mut self.alarms[id.index()];
            if !a.entry.enabled {
                continue;
            }
            a.entry.state = *st;
            a.debounce = Debounce { active: st.is_active(), pending_since: None };
        }
    }

    /// Acknowledge every alarm (ISA-18.2: `UNACK` → `ACKED`, `RTNUN` → `NORM`, a `LATCHED`
    /// trip released); `t_s` is the plant time it takes effect at. The number changed.
    pub fn acknowledge(&mut self, t_s: f64) -> usize {
        let mut n = 0;
        for a in &mut self.alarms {
            let next = a.entry.state.on_ack();
            let value = a.entry.value_k;
            if a.set(next, t_s, value) {
                n += 1;
            }
        }
        self.changes += n as u64;
        n
    }

    /// The reactor is tripped (see the module docs).
    pub fn tripped(&self) -> bool {
        self.alarms.iter().any(|a| a.entry.id.is_trip() && a.entry.state != AlarmState::Normal)
    }

    /// The latest median of the measurements, K (NaN until its window is full).
    pub fn measured_median_k(&self) -> f64 {
        self.median_k
    }

    /// Every alarm's state, in the order of [`AlarmId::ALL`] (what a restart restores).
    pub fn states(&self) -> [AlarmState; AlarmId::COUNT] {
        AlarmId::ALL.map(|id| self.alarms[id.index()].entry.state)
    }

    /// What the snapshot carries.
    pub fn view(&self) -> AlarmView {
        AlarmView {
            entries: self.alarms.map(|a| a.entry),
            tripped: self.tripped(),
            changes: self.changes,
            measured_median_k: self.median_k,
        }
    }
}

#[cfg(test)]
mod tests {
    //! The engine's tests, and the helpers spec.rs's tests use too.
    pub(super) use super::*;
    use AlarmState::*;

    pub(super) fn on() -> AlarmsSpec {
        AlarmsSpec { enabled: true, measured_median_samples: 5, ..AlarmsSpec::default() }
    }

    pub(super) fn state(a: &Alarms, id: AlarmId) -> AlarmState {
        a.view().get(id).state
    }

    /// T̂ at `t_k` every 0.1 s from `from_s` for `secs`, filter healthy.
    pub(super) fn hold(a: &mut Alarms, from_s: f64, secs: f64, t_k: f64) -> f64 {
        let n = (secs * 10.0).round() as u64;
        for k in 0..n {
            a.handle_estimate(from_s + k as f64 * 0.1, t_k, FilterHealth::default());
        }
        from_s + n as f64 * 0.1
    }

    #[test]
    fn an_alarm_is_raised_after_its_on_delay_and_cleared_past_its_deadband_after_its_off_delay() {
        let mut a = Alarms::new(&on());
        let id = AlarmId::EstimateHigh; // 470 K, deadband 2 K, 5 s both ways
        // 4.9 s above: not yet. The delay counts from the first sample above (t = 0).
        let t = hold(&mut a, 0.0, 5.0, 471.0);
        assert_eq!(state(&a, id), Normal);
        a.handle_estimate(t, 471.0, FilterHealth::default());
        assert_eq!(state(&a, id), Unacknowledged);
        assert_eq!(a.view().get(id).value_k, 471.0);
        assert_eq!(a.view().get(id).changed_at_s, t);
        // Inside the deadband (468..470 K) it never clears, however long.
        let t = hold(&mut a, t + 0.1, 100.0, 469.0);
        assert_eq!(state(&a, id), Unacknowledged);
        // Below 468 K for 5 s: returned to normal, unacknowledged.
        let t = hold(&mut a, t, 5.0, 467.0);
        assert_eq!(state(&a, id), Unacknowledged);
        a.handle_estimate(t, 467.0, FilterHealth::default());
        assert_eq!(state(&a, id), ReturnedUnacknowledged);
        assert_eq!(a.view().changes(), 2);
    }

    /// A SIGHUP's limits take effect from the next sample; the states and the delays under way
    /// stay, a latched trip included; which alarms exist does not change.
    #[test]
    fn new_limits_apply_from_the_next_sample_and_every_state_stays() {
        let mut a = Alarms::new(&on());
        let (hi, hh) = (AlarmId::EstimateHigh, AlarmId::EstimateHighHigh);
        // 466 K for 3 s: below the 470 K limit.
        let t = hold(&mut a, 0.0, 3.0, 466.0);
        assert_eq!(state(&a, hi), Normal);
        let mut lower = on();
        lower.estimate_high.limit_k = 465.0;
        lower.estimate_high.priority = Priority::Medium;
        lower.estimate_low.enabled = false;
        a.reconfigure(&lower);
        let e = *a.view().get(hi);
        assert_eq!((e.limit_k, e.priority, e.state), (465.0, Priority::Medium, Normal));
        assert!(a.view().get(AlarmId::EstimateLow).enabled, "enabled stays as started");
        // Past the new limit: raised after its 5 s on-delay, counted from the first sample
        // after the change (the value was not past the old limit before).
        let t2 = hold(&mut a, t, 5.0, 466.0);
        assert_eq!(state(&a, hi), Normal);
        a.handle_estimate(t2, 466.0, FilterHealth::default());
        assert_eq!(state(&a, hi), Unacknowledged);
        assert_eq!(a.view().get(hi).changed_at_s, t2);
        // A tripped, acknowledged reactor: a higher trip limit does not release the latch; the
        // trip clears against the new limit and its deadband, then waits for its ack.
        let mut a = Alarms::new(&on());
        let t = hold(&mut a, 0.0, 3.5, 485.0);
        a.acknowledge(t);
        let mut higher = on();
        higher.estimate_high_high.limit_k = 490.0;
        a.reconfigure(&higher);
        assert!(a.tripped());
        assert_eq!(state(&a, hh), Acknowledged);
        // 484 K is clear of 490 − 5 K: after the 5 s off-delay the trip is latched, not gone.
        let t = hold(&mut a, t, 5.5, 484.0);
        assert_eq!(state(&a, hh), Latched);
        assert!(a.tripped());
        a.acknowledge(t);
        assert!(!a.tripped());
        // The same spec again changes nothing (a replayed reconfiguration).
        let seen = |a: &Alarms| -> Vec<_> {
            a.view().entries().map(|e| (e.state, e.priority, e.limit_k.to_bits())).collect()
        };
        let before = seen(&a);
        a.reconfigure(&higher);
        assert_eq!(seen(&a), before);
    }

    #[test]
    fn noise_about_the_limit_restarts_the_delays_and_does_not_chatter() {
        let mut a = Alarms::new(&on());
        // Alternating 471 / 469 K (above, inside the deadband) every 0.1 s for 10 min: never
        // 5 s above without a break, so never raised.
        for k in 0..6000u64 {
            let v = if k % 2 == 0 { 471.0 } else { 469.0 };
            a.handle_estimate(k as f64 * 0.1, v, FilterHealth::default());
        }
        assert_eq!(state(&a, AlarmId::EstimateHigh), Normal);
        // Raised, then 471 / 467 K alternating: each sample inside or past the limit
        // restarts the off-delay, so it stays raised: one raise, no clear.
        let t = hold(&mut a, 600.0, 6.0, 471.0);
        for k in 0..600u64 {
            let v = if k % 2 == 0 { 471.0 } else { 467.0 };
            a.handle_estimate(t + k as f64 * 0.1, v, FilterHealth::default());
        }
        assert_eq!(state(&a, AlarmId::EstimateHigh), Unacknowledged);
        assert_eq!(a.view().changes(), 1);
    }

    #[test]
    fn acknowledgement_follows_isa_18_2() {
        let mut a = Alarms::new(&on());
        let id = AlarmId::EstimateHigh;
        // Active, acknowledged, then back to normal: NORM without a second ack.
        let t = hold(&mut a, 0.0, 6.0, 475.0);
        assert_eq!(state(&a, id), Unacknowledged);
        assert_eq!(a.acknowledge(t), 1);
        assert_eq!(state(&a, id), Acknowledged);
        assert_eq!(a.acknowledge(t), 0, "nothing left to acknowledge");
        let t = hold(&mut a, t, 6.0, 460.0);
        assert_eq!(state(&a, id), Normal);
        // Active and back unacknowledged: RTNUN, and the ack makes it NORM.
        let t = hold(&mut a, t, 6.0, 475.0);
        let t = hold(&mut a, t, 6.0, 460.0);
        assert_eq!(state(&a, id), ReturnedUnacknowledged);
        // RTNUN that comes back before the ack is active and unacknowledged again.
        let t = hold(&mut a, t, 6.0, 475.0);
        assert_eq!(state(&a, id), Unacknowledged);
        let t = hold(&mut a, t, 6.0, 460.0);
        a.acknowledge(t);
        assert_eq!(state(&a, id), Normal);
        assert!(!a.tripped(), "a high alarm does not trip");
    }

    #[test]
    fn a_trip_latches_until_acknowledged_once_clear() {
        let mut a = Alarms::new(&on());
        let id = AlarmId::EstimateHighHigh; // 480 K, deadband 5 K, 3 s on, 5 s off
        let t = hold(&mut a, 0.0, 3.5, 485.0);
        assert_eq!(state(&a, id), Unacknowledged);
        assert!(a.tripped());
        // An acknowledgement while still hot acknowledges, and the trip holds.
        a.acknowledge(t);
        assert_eq!(state(&a, id), Acknowledged);
        assert!(a.tripped());
        // Below the limit but inside the deadband (475..480 K): still active.
        let t = hold(&mut a, t, 60.0, 477.0);
        assert_eq!(state(&a, id), Acknowledged);
        // Clear (below 475 K for 5 s): latched, not released by the earlier ack.
        let t = hold(&mut a, t, 5.5, 470.0);
        assert_eq!(state(&a, id), Latched);
        assert!(a.tripped());
        let t = hold(&mut a, t, 600.0, 460.0);
        assert!(a.tripped(), "a latched trip does not release by itself");
        // The ack given now, with the cause gone, releases it.
        a.acknowledge(t);
        assert_eq!(state(&a, id), Normal);
        assert!(!a.tripped());
        // A trip that comes back while latched is active again.
        let t = hold(&mut a, t, 3.5, 485.0);
        let t = hold(&mut a, t, 5.5, 460.0);
        assert_eq!(state(&a, id), Latched);
        let _ = hold(&mut a, t, 3.5, 485.0);
        assert_eq!(state(&a, id), Unacknowledged);
    }

    /// `extinguished` follows the model's verdict on the estimate with its delays; critical,
    /// but no trip (there is nothing left to cool).
    #[test]
    fn extinguished_follows_the_point_of_no_return_with_its_delays_and_does_not_trip() {
        let mut a = Alarms::new(&on());
        let id = AlarmId::Extinguished; // 20 s on, 5 s off
        for k in 0..200u64 {
            a.handle_reactor(k as f64 * 0.1, 405.0, true);
        }
        assert_eq!(state(&a, id), Normal, "19.9 s: not yet");
        a.handle_reactor(20.0, 405.0, true);
        assert_eq!(state(&a, id), Unacknowledged);
        assert_eq!(a.view().get(id).priority, Priority::Critical);
        assert_eq!(a.view().get(id).value_k, 405.0);
        assert!(!a.tripped());
        // A plant started over: no longer past it; cleared after 5 s.
        for k in 0..=50u64 {
            a.handle_reactor(20.1 + k as f64 * 0.1, 440.0, false);
        }
        assert_eq!(state(&a, id), ReturnedUnacknowledged);
        // Off: not evaluated.
        let mut spec = on();
        spec.extinguished.enabled = false;
        let mut b = Alarms::new(&spec);
        for k in 0..300u64 {
            b.handle_reactor(k as f64 * 0.1, 405.0, true);
        }
        assert_eq!(b.view().standing(), 0);
    }

    /// A start without the saved state: `state_unknown` trips at once; at the first sample
    /// its cause is over and it latches; an acknowledgement then releases it. One given
    /// before the first sample acknowledges it and the latch still waits for another.
    #[test]
    fn a_start_without_the_saved_state_trips_until_acknowledged_once_latched() {
        let id = AlarmId::StateUnknown;
        let mut a = Alarms::new(&on());
        assert!(a.raise_state_unknown(0.0));
        assert!(a.tripped());
        assert_eq!((state(&a, id), a.view().changes()), (Unacknowledged, 1));
        a.acknowledge(0.0);
        assert_eq!(state(&a, id), Acknowledged);
        a.handle_estimate(0.0, 460.0, FilterHealth::default());
        a.handle_reactor(0.0, 460.0, false);
        assert_eq!(state(&a, id), Latched);
        assert!(a.tripped());
        a.acknowledge(0.1);
        assert!(!a.tripped());
        // Without the alarms there is no such trip to start in.
        let mut off = Alarms::new(&AlarmsSpec::default());
        assert!(!off.raise_state_unknown(0.0));
        assert!(!off.tripped());
    }

    /// Saved states come back as they were: an active trip clears through its off-delay to
    /// `LATCHED` and waits for its acknowledgement; a latched one is released by one; an
    /// alarm not configured now stays out. Not counted as changes of this run.
    #[test]
    fn restored_states_go_on_as_they_were() {
        let mut saved = [Normal; AlarmId::COUNT];
        let at = |id| AlarmId::ALL.iter().position(|a| *a == id).unwrap();
        saved[at(AlarmId::EstimateHighHigh)] = Acknowledged;
        saved[at(AlarmId::MeasuredHighHigh)] = Latched;
        saved[at(AlarmId::EstimateHigh)] = ReturnedUnacknowledged;
        saved[at(AlarmId::MeasuredLow)] = Unacknowledged;
        let mut spec = on();
        spec.measured_low.enabled = false;
        let mut a = Alarms::new(&spec);
        a.restore(&saved);
        assert!(a.tripped());
        assert_eq!(a.view().changes(), 0);
        assert_eq!(state(&a, AlarmId::MeasuredLow), Normal, "not configured");
        let mut want = saved;
        want[at(AlarmId::MeasuredLow)] = Normal;
        assert_eq!(a.states(), want);
        assert_eq!(a.view().states(), want);
        // T̂ clear of the trip: after its 5 s off-delay the acknowledged trip is latched.
        let t = hold(&mut a, 0.0, 5.5, 460.0);
        assert_eq!(state(&a, AlarmId::EstimateHighHigh), Latched);
        assert!(a.tripped());
        a.acknowledge(t);
        assert!(!a.tripped());
        assert_eq!(a.view().standing(), 0);
    }

    #[test]
    fn the_measured_alarms_see_a_median_that_ignores_single_wild_samples() {
        let mut a = Alarms::new(&on()); // median of 5; measured_high_high at 500 K, 1 s
        let mut t = 0.0;
        // Every other sample 900 K (two in five at most): the median stays at 460 K.
        for k in 0..200u64 {
            a.handle_measurement(t, if k % 5 < 2 { 900.0 } else { 460.0 });
            t += 0.1;
        }
        assert!(!a.tripped());
        assert_eq!(a.measured_median_k(), 460.0);
        // Three in five above: the median is above, and after 1 s it trips.
        for k in 0..20u64 {
            a.handle_measurement(t, if k % 5 < 3 { 510.0 } else { 460.0 });
            t += 0.1;
        }
        assert!(a.tripped());
        assert_eq!(state(&a, AlarmId::MeasuredHighHigh), Unacknowledged);
        // The median window must fill before the measured alarms see anything.
        let mut b = Alarms::new(&on());
        for k in 0..4 {
            b.handle_measurement(k as f64, 900.0);
            assert!(b.measured_median_k().is_nan());
        }
    }

    #[test]
    fn the_filter_alarms_follow_its_events_and_its_fail_safe() {
        let mut a = Alarms::new(&on());
        let f = |events, fail_safe| FilterHealth { events, fail_safe };
        a.handle_estimate(0.0, 460.0, f(0, false));
        assert_eq!(a.view().standing(), 0);
        // An inflation: raised at once, cleared 60 s after the last one.
        a.handle_estimate(0.1, 460.0, f(1, true));
        assert_eq!(state(&a, AlarmId::FilterInconsistent), Unacknowledged);
        assert_eq!(state(&a, AlarmId::FilterFailSafe), Unacknowledged);
        a.handle_estimate(0.2, 460.0, f(1, false));
        assert_eq!(state(&a, AlarmId::FilterFailSafe), ReturnedUnacknowledged);
        // Another at 30 s: the hold starts over from the first sample after it (30.1 s).
        // (At 90.1 s exactly the hold's end is a matter of rounding: not asserted.)
        for k in 3..=902u64 {
            let t = k as f64 * 0.1;
            a.handle_estimate(t, 460.0, f(if k >= 300 { 2 } else { 1 }, false));
            let want = if k <= 900 { Unacknowledged } else { ReturnedUnacknowledged };
            if k != 901 {
                assert_eq!(state(&a, AlarmId::FilterInconsistent), want, "at {t} s");
            }
        }
    }

    #[test]
    fn a_new_session_restarts_the_delays_and_the_median() {
        let mut a = Alarms::new(&on());
        let t = hold(&mut a, 100.0, 4.0, 475.0);
        assert_eq!(state(&a, AlarmId::EstimateHigh), Normal);
        // Plant time starts over at 0: the 4 s above before it do not count.
        let _ = hold(&mut a, 0.0, 4.0, 475.0);
        assert_eq!(state(&a, AlarmId::EstimateHigh), Normal);
        assert!(t > 0.0);
        for k in 0..5 {
            a.handle_measurement(200.0 + k as f64, 460.0);
        }
        assert_eq!(a.measured_median_k(), 460.0);
        a.handle_measurement(0.0, 460.0);
        assert!(a.measured_median_k().is_nan(), "the window starts over");
    }

    #[test]
    fn disabled_alarms_do_nothing_and_are_not_listed() {
        let mut a = Alarms::new(&AlarmsSpec::default());
        let _ = hold(&mut a, 0.0, 60.0, 600.0);
        assert!(!a.tripped());
        assert_eq!(a.view().iter().count(), 0);
        let mut spec = on();
        spec.measured_high.enabled = false;
        let v = Alarms::new(&spec).view();
        let names: Vec<_> = v.iter().map(|(n, _, _)| n).collect();
        assert_eq!(
            names,
            [
                "estimate_high_high",
                "measured_high_high",
                "state_unknown",
                "extinguished",
                "estimate_high",
                "estimate_low",
                "measured_low",
                "filter_fail_safe",
                "filter_inconsistent",
                "actuator"
            ]
        );
        assert_eq!(v.get(AlarmId::EstimateHighHigh).priority, Priority::Critical);
    }
}
