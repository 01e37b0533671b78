//! What an operator may ask of the running controller, checked before it reaches the loop.
//!
//! A request from the control socket (or a scenario's schedule) is validated here, on the
//! non-real-time side, against the model and the configured limits: a set point must have a
//! steady state whose U^d lies inside the bounds of U, and inside the operator's limits; a
//! manual U inside the bounds. What passes is an [`OperatorCommand`], plain `Copy` data that
//! goes to the real-time thread through the same wait-free queue kind as SIGHUP's
//! reconfiguration. The loop applies it between ticks and reports what is in force in its
//! snapshots ([`OperatorView`]).
//!
//! The set point's steady state (c^d, U^d at T^d) comes from the model's steady-state
//! equations, so that x^d and u^d of the law (Eq. 26) stay consistent with each other:
//! f1 = 0 gives c/c0 = 1/(1 + r(T)) and f2 = 0 then gives u = U/U^d in closed form.
//!
//! A set point must also keep clear of the alarm limits ([`Clearances`]): held there, the law's
//! own excursion (its overshoot after a change, its ripple once settled) and the spread of the
//! signal an alarm watches (T̂, or the median of the measurements) must not reach a limit,
//! by the margins measured for the shipped loop (docs/ALARMS.md, "Set points and the alarm
//! limits"). The configuration's set-point range is checked against them at load and at
//! SIGHUP, and every operator's set point here.

use nalgebra::Vector2;

use crate::core::alarms::{AlarmId, AlarmsSpec};
use crate::core::model::cstr::Cstr;

/// A steady state of the model at a given temperature: the law's x^d and u^d.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SteadyPoint {
    /// T^d, K.
    pub temperature_k: f64,
    /// c^d, mol/cm³.
    pub concentration_mol_cm3: f64,
    /// U^d, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// x^d, dimensionless (relative to the model's design point).
    pub x: Vector2<f64>,
    /// u^d = U^d / U^d(design), dimensionless.
    pub u: f64,
}

/// The steady state of `model` at temperature `t_k`, with its U^d; None where there is none
/// (the coolant at or above T, or a U^d that is negative or not finite). Closed form, no
/// allocation: the loop calls it at each step of a ramp.
pub fn steady_state_at(model: &Cstr, t_k: f64) -> Option<SteadyPoint> {
    let s = &model.scales;
    let x2 = (t_k - s.t_d) / s.t0;
    let tt = x2 + model.psi;
    if !t_k.is_finite() || tt <= model.psi_c {
        return None;
    }
    let r = (model.theta - model.e0 / tt).exp();
    let c = 1.0 / (1.0 + r);
    let u = (1.0 - tt - model.l * c * r) / (model.k * (tt - model.psi_c));
    if !u.is_finite() || u < 0.0 {
        return None;
    }
    let x = Vector2::new(c - model.phi, x2);
    Some(SteadyPoint {
        temperature_k: t_k,
        concentration_mol_cm3: model.concentration(x[0]),
        u_cal_cm2_s_k: model.u_physical(u),
        x,
        u,
    })
}

/// The slowest ramp accepted, K/min: 0.6 K an hour, so that the slowest ramp across the widest
/// operator range (`operator.setpoint_min_k` 1 K to `_max_k` 5000 K) still arrives within a
/// year, and a ramp's step per sample (0.1 s: 1.7e-5 K) is far above the resolution of the
/// set point's f64 (about 1e-13 K at 500 K). A ramp of 5e-324 K/min never arrived.
pub const MIN_RAMP_K_PER_MIN: f64 = 0.01;

/// The least time between two `reset-filter` commands of the control socket, s. A reset
/// restarts the filter's covariance from P(0) around its estimate, and the loop then switches
/// on a re-converging estimate: on the shipped law and filter, error model I, one reset moved
/// T up to 7.3 K further from T^d (median 3.8 K) over the next 100 s of plant time
/// (tests/it/operating.rs, `one_filter_reset_costs_a_few_kelvin`; docs/OPERATING.md); 600 a
/// second for 10 s moved it 10.6 K.
pub const MIN_FILTER_RESET_INTERVAL_S: u64 = 60;

/// Whether a `reset-filter` may go to the loop now: at most one per
/// [`MIN_FILTER_RESET_INTERVAL_S`]. Pure: the caller gives the (monotonic) time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ResetGate {
    /// Monotonic time of the last reset let through, ns.
    last_ns: Option<u64>,
}

impl ResetGate {
    /// May a reset go at monotonic `now_ns`?
    pub fn check(&self, now_ns: u64) -> Result<(), Refusal> {
        let min_ns = MIN_FILTER_RESET_INTERVAL_S * 1_000_000_000;
        match self.last_ns {
            Some(last) if now_ns.saturating_sub(last) < min_ns => {
                let since = now_ns.saturating_sub(last);
                Err(Refusal::ResetTooSoon {
                    since_s: since / 1_000_000_000,
                    wait_s: (min_ns - since).div_ceil(1_000_000_000),
                })
            }
            _ => Ok(()),
        }
    }

    /// A reset went to the loop at monotonic `now_ns`.
    pub fn admitted(&mut self, now_ns: u64) {
        self.last_ns = Some(now_ns);
    }
}

/// How far a held set point must stay from one alarm's limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clearance {
    /// The alarm (a limit alarm on T̂ or on the median of the measurements).
    pub alarm: AlarmId,
    /// Its limit, K.
    pub limit_k: f64,
    /// The margin a set point keeps from it, K.
    pub margin_k: f64,
    /// The margin's config field.
    pub margin_field: &'static str,
}

impl Clearance {
    /// A high alarm (the set point stays below it), or a low one.
    pub fn is_high(&self) -> bool {
        matches!(
            self.alarm,
            AlarmId::EstimateHigh
                | AlarmId::EstimateHighHigh
                | AlarmId::MeasuredHigh
                | AlarmId::MeasuredHighHigh
        )
    }

    /// The farthest set point it allows: the limit less the margin (a high alarm), or plus.
    pub fn setpoint_k(&self) -> f64 {
        if self.is_high() { self.limit_k - self.margin_k } else { self.limit_k + self.margin_k }
    }

    /// `t_k` keeps clear of it.
    pub fn allows(&self, t_k: f64) -> bool {
        if self.is_high() { t_k <= self.setpoint_k() } else { t_k >= self.setpoint_k() }
    }

    /// `alarms.estimate_high.limit_k (470 K) less operator.estimate_margin_k (5 K)`.
    pub fn describe(&self) -> String {
        format!(
            "alarms.{}.limit_k ({} K) {} {} ({} K)",
            self.alarm.name(),
            self.limit_k,
            if self.is_high() { "less" } else { "plus" },
            self.margin_field,
            self.margin_k
        )
    }
}

/// The alarm limits a held set point keeps clear of, each with its margin: the configured
/// (enabled) limit alarms on T̂ (margin `operator.estimate_margin_k`) and on the median of the
/// measurements (`operator.measured_margin_k`). `Copy`, for the control socket's limits.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Clearances {
    list: [Option<Clearance>; 6],
}

impl Clearances {
    /// Those of `alarms` (none when the alarms are off), with the two margins, K.
    pub fn of(alarms: &AlarmsSpec, estimate_margin_k: f64, measured_margin_k: f64) -> Clearances {
        let mut list = [None; 6];
        if alarms.enabled {
            let ids = [
                AlarmId::EstimateHighHigh,
                AlarmId::EstimateHigh,
                AlarmId::MeasuredHighHigh,
                AlarmId::MeasuredHigh,
                AlarmId::EstimateLow,
                AlarmId::MeasuredLow,
            ];
            for (slot, id) in list.iter_mut().zip(ids) {
                let Some(l) = alarms.limit(id).filter(|l| l.enabled) else { continue };
                let (margin_k, margin_field) = if id.is_measured() {
                    (measured_margin_k, "operator.measured_margin_k")
                } else {
                    (estimate_margin_k, "operator.estimate_margin_k")
                };
                *slot = Some(Clearance { alarm: id, limit_k: l.limit_k, margin_k, margin_field });
            }
        }
        Clearances { list }
    }

    /// Every clearance.
    pub fn iter(&self) -> impl Iterator<Item = &Clearance> + '_ {
        self.list.iter().flatten()
    }

    /// The clearances `t_k` does not keep, the tightest first.
    pub fn violated(&self, t_k: f64) -> Vec<Clearance> {
        let mut v: Vec<Clearance> = self.iter().filter(|c| !c.allows(t_k)).copied().collect();
        v.sort_by(|a, b| {
            let gap = |c: &Clearance| (t_k - c.setpoint_k()).abs();
            gap(b).total_cmp(&gap(a))
        });
        v
    }

    /// The set points they allow: from the highest low limit plus its margin to the lowest
    /// high limit less its margin (±∞ where there is none).
    pub fn band(&self) -> (f64, f64) {
        let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
        for c in self.iter() {
            if c.is_high() {
                hi = hi.min(c.setpoint_k());
            } else {
                lo = lo.max(c.setpoint_k());
            }
        }
        (lo, hi)
    }
}

/// The limits an operator's request is checked against (config `operator` and `control`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorLimits {
    /// Least set point accepted, K (`operator.setpoint_min_k`).
    pub setpoint_min_k: f64,
    /// Greatest set point accepted, K (`operator.setpoint_max_k`).
    pub setpoint_max_k: f64,
    /// Fastest ramp accepted, K/min (`operator.max_ramp_k_per_min`).
    pub max_ramp_k_per_min: f64,
    /// The bounds of U, cal/(cm² s K) (`control.u_lower_…`, `control.u_upper_…`).
    pub u_bounds_cal_cm2_s_k: (f64, f64),
    /// The alarm limits a held set point keeps clear of.
    pub clearances: Clearances,
}

/// A request, as a client sends it (before validation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    /// A new desired temperature, K; with a ramp in K per minute (None: a step).
    Setpoint { temperature_k: f64, ramp_k_per_min: Option<f64> },
    /// The operator's U, cal/(cm² s K).
    Manual { u_cal_cm2_s_k: f64 },
    /// Back to the law, bumpless.
    Auto,
    /// Restart the estimator from P(0) around the current estimate.
    ResetFilter,
    /// Acknowledge the alarms (and a trip whose cause has cleared).
    Ack,
}

/// A validated request, for the loop: `Copy`, no allocation. `id` numbers the commands of one
/// run (from 1), so a client can tell from a snapshot when its command is in force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorCommand {
    /// Sequence number, from 1 per run.
    pub id: u64,
    /// What to do.
    pub action: Action,
}

/// What a validated command does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Move the set point to `target` (its steady state), at `ramp_k_per_min` (0: at once).
    Setpoint { target: SteadyPoint, ramp_k_per_min: f64 },
    /// Hold U at this value (inside the bounds), cal/(cm² s K).
    Manual { u_cal_cm2_s_k: f64 },
    /// Back to the law.
    Auto,
    /// Restart the estimator's covariance around the current estimate.
    ResetFilter,
    /// Acknowledge.
    Ack,
}

/// Why a request was refused, in words an operator can act on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// Not a finite number.
    NotFinite { what: &'static str },
    /// Outside `operator.setpoint_min_k`..`setpoint_max_k`.
    OutsideLimits { temperature_k: f64, min_k: f64, max_k: f64 },
    /// The model has no steady state at this temperature (with a U ≥ 0); `reachable_k` as
    /// below.
    NoSteadyState { temperature_k: f64, reachable_k: Option<(f64, f64)> },
    /// Its steady state needs a U^d outside the bounds; `reachable_k` is the range of set points
    /// (within the operator's limits) whose U^d lies inside them, if any.
    UOutsideBounds {
        temperature_k: f64,
        u_cal_cm2_s_k: f64,
        bounds: (f64, f64),
        reachable_k: Option<(f64, f64)>,
    },
    /// A ramp slower than [`MIN_RAMP_K_PER_MIN`] or faster than
    /// `operator.max_ramp_k_per_min`.
    Ramp { k_per_min: f64, max_k_per_min: f64 },
    /// A manual U outside the bounds.
    ManualOutsideBounds { u_cal_cm2_s_k: f64, bounds: (f64, f64) },
    /// A filter reset within [`MIN_FILTER_RESET_INTERVAL_S`] of the last: `since_s` ago, the
    /// next allowed in `wait_s`.
    ResetTooSoon { since_s: u64, wait_s: u64 },
    /// Held there, the loop's excursion and the spread of what an alarm watches would reach
    /// the alarm's limit: `clearance` is the one it misses by most; `reachable_k` as above.
    TooCloseToAlarm { temperature_k: f64, clearance: Clearance, reachable_k: Option<(f64, f64)> },
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Refusal::NotFinite { what } => write!(f, "{what} must be a finite number"),
            Refusal::OutsideLimits { temperature_k, min_k, max_k } => write!(
                f,
                "set point {temperature_k} K is outside the operator limits {min_k}..{max_k} K \
                 (operator.setpoint_min_k, operator.setpoint_max_k)"
            ),
            Refusal::NoSteadyState { temperature_k, reachable_k } => {
                write!(
                    f,
                    "the reactor has no steady state at {temperature_k} K (it would need a \
                     negative U, or the coolant is not below it)"
                )?;
                write_reachable(f, reachable_k)
            }
            Refusal::UOutsideBounds { temperature_k, u_cal_cm2_s_k, bounds, reachable_k } => {
                write!(
                    f,
                    "holding {temperature_k} K needs U^d = {u_cal_cm2_s_k:.4e} cal/(cm² s K), \
                     outside the bounds {:.4e}..{:.4e}",
                    bounds.0, bounds.1
                )?;
                write_reachable(f, reachable_k)
            }
            Refusal::Ramp { k_per_min, max_k_per_min } => write!(
                f,
                "ramp {k_per_min} K/min: must be from {MIN_RAMP_K_PER_MIN} K/min (0.6 K an \
                 hour) to {max_k_per_min} K/min (operator.max_ramp_k_per_min)"
            ),
            Refusal::ResetTooSoon { since_s, wait_s } => write!(
                f,
                "the filter was reset {since_s} s ago; the next reset is accepted in {wait_s} s \
                 (at most one every {MIN_FILTER_RESET_INTERVAL_S} s: each restarts the \
                 filter's covariance, and the loop then works on a re-converging estimate, \
                 which moved T up to 7 K from T^d in tests; docs/OPERATING.md)"
            ),
            Refusal::ManualOutsideBounds { u_cal_cm2_s_k, bounds } => write!(
                f,
                "manual U {u_cal_cm2_s_k} cal/(cm² s K) is outside the bounds of U {}..{} \
                 (control.u_lower_cal_cm2_s_k, control.u_upper_cal_cm2_s_k)",
                bounds.0, bounds.1
            ),
            Refusal::TooCloseToAlarm { temperature_k, clearance: c, reachable_k } => {
                write!(
                    f,
                    "set point {temperature_k} K is too close to alarms.{}.limit_k = {} K: a \
                     set point stays {} K {} it ({}: the law's excursion and the spread of \
                     what the alarm watches, docs/ALARMS.md), so {} {} K",
                    c.alarm.name(),
                    c.limit_k,
                    c.margin_k,
                    if c.is_high() { "below" } else { "above" },
                    c.margin_field,
                    if c.is_high() { "at most" } else { "at least" },
                    c.setpoint_k()
                )?;
                write_reachable(f, reachable_k)
            }
        }
    }
}

fn write_reachable(
    f: &mut std::fmt::Formatter<'_>,
    reachable_k: Option<(f64, f64)>,
) -> std::fmt::Result {
    match reachable_k {
        Some((lo, hi)) => write!(f, "; set points from {lo:.2} to {hi:.2} K can be held"),
        None => write!(f, "; no set point within the operator limits can be held"),
    }
}

impl std::error::Error for Refusal {}

/// The range of set points within the operator's limits and clear of the alarm limits whose
/// steady state's U^d lies inside the bounds: the widest contiguous run on a 0.01 K grid,
/// refined to 1e-6 K at both ends. None: there is none. (Off the real-time thread: a scan of
/// the limits.)
pub fn reachable_range(model: &Cstr, limits: &OperatorLimits) -> Option<(f64, f64)> {
    let (lo_u, hi_u) = limits.u_bounds_cal_cm2_s_k;
    let ok = |t: f64| {
        steady_state_at(model, t).is_some_and(|p| (lo_u..=hi_u).contains(&p.u_cal_cm2_s_k))
    };
    let (band_lo, band_hi) = limits.clearances.band();
    let (a, b) = (limits.setpoint_min_k.max(band_lo), limits.setpoint_max_k.min(band_hi));
    if !(a.is_finite() && b.is_finite() && a <= b) {
        return None;
    }
    let n = (((b - a) / 0.01).ceil() as usize).clamp(1, 1_000_000);
    let at = |i: usize| if i >= n { b } else { a + (b - a) * i as f64 / n as f64 };
    let (mut best, mut run): (Option<(usize, usize)>, Option<usize>) = (None, None);
    for i in 0..=n {
        match (ok(at(i)), run) {
            (true, None) => run = Some(i),
            (false, Some(s)) => {
                if best.is_none_or(|(x, y)| i - 1 - s > y - x) {
                    best = Some((s, i - 1));
                }
                run = None;
            }
            _ => {}
        }
    }
    if let Some(s) = run
        && best.is_none_or(|(x, y)| n - s > y - x)
    {
        best = Some((s, n));
    }
    let (i, j) = best?;
    // Bisect each end between the last point inside and the first outside.
    let refine = |mut inside: f64, mut outside: f64| {
        for _ in 0..60 {
            let m = 0.5 * (inside + outside);
            if ok(m) {
                inside = m;
            } else {
                outside = m;
            }
        }
        inside
    };
    let lo = if i == 0 { a } else { refine(at(i), at(i - 1)) };
    let hi = if j == n { b } else { refine(at(j), at(j + 1)) };
    Some((lo, hi))
}

/// Check `req` against the model and the limits; the command the loop applies, numbered `id`.
pub fn validate(
    req: Request,
    model: &Cstr,
    limits: &OperatorLimits,
    id: u64,
) -> Result<OperatorCommand, Refusal> {
    let action = match req {
        Request::Setpoint { temperature_k, ramp_k_per_min } => {
            if !temperature_k.is_finite() {
                return Err(Refusal::NotFinite { what: "the set point" });
            }
            if !(limits.setpoint_min_k..=limits.setpoint_max_k).contains(&temperature_k) {
                return Err(Refusal::OutsideLimits {
                    temperature_k,
                    min_k: limits.setpoint_min_k,
                    max_k: limits.setpoint_max_k,
                });
            }
            if let Some(&clearance) = limits.clearances.violated(temperature_k).first() {
                return Err(Refusal::TooCloseToAlarm {
                    temperature_k,
                    clearance,
                    reachable_k: reachable_range(model, limits),
                });
            }
            let ramp = match ramp_k_per_min {
                None => 0.0,
                Some(r)
                    if r.is_finite()
                        && r >= MIN_RAMP_K_PER_MIN
                        && r <= limits.max_ramp_k_per_min =>
                {
                    r
                }
                Some(r) => {
                    return Err(Refusal::Ramp {
                        k_per_min: r,
                        max_k_per_min: limits.max_ramp_k_per_min,
                    });
                }
            };
            let target =
                steady_state_at(model, temperature_k).ok_or_else(|| Refusal::NoSteadyState {
                    temperature_k,
                    reachable_k: reachable_range(model, limits),
                })?;
            let (lo, hi) = limits.u_bounds_cal_cm2_s_k;
            if !(lo..=hi).contains(&target.u_cal_cm2_s_k) {
                return Err(Refusal::UOutsideBounds {
                    temperature_k,
                    u_cal_cm2_s_k: target.u_cal_cm2_s_k,
                    bounds: (lo, hi),
                    reachable_k: reachable_range(model, limits),
                });
            }
            Action::Setpoint { target, ramp_k_per_min: ramp }
        }
        Request::Manual { u_cal_cm2_s_k } => {
            if !u_cal_cm2_s_k.is_finite() {
                return Err(Refusal::NotFinite { what: "the manual U" });
            }
            let bounds = limits.u_bounds_cal_cm2_s_k;
            if !(bounds.0..=bounds.1).contains(&u_cal_cm2_s_k) {
                return Err(Refusal::ManualOutsideBounds { u_cal_cm2_s_k, bounds });
            }
            Action::Manual { u_cal_cm2_s_k }
        }
        Request::Auto => Action::Auto,
        Request::ResetFilter => Action::ResetFilter,
        Request::Ack => Action::Ack,
    };
    Ok(OperatorCommand { id, action })
}

/// Who drives U.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Authority {
    /// The law (the default).
    #[default]
    Auto,
    /// The operator's U.
    Manual,
}

impl Authority {
    /// Name as in `status` and the journal.
    pub fn as_str(self) -> &'static str {
        match self {
            Authority::Auto => "auto",
            Authority::Manual => "manual",
        }
    }
}

/// The set point in force, and where a ramp is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetpointView {
    /// Where the set point is going, K.
    pub target_k: f64,
    /// The set point the law uses now, K (= `target_k` when no ramp is in progress).
    pub current_k: f64,
    /// The ramp's rate, K/min (0: none in progress).
    pub ramp_k_per_min: f64,
    /// c^d at `current_k`, mol/cm³.
    pub c_d_mol_cm3: f64,
    /// U^d at `current_k`, cal/(cm² s K).
    pub u_d_cal_cm2_s_k: f64,
}

/// What the operator set is in force: part of every snapshot of the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorView {
    /// Auto or manual.
    pub authority: Authority,
    /// The manual U, cal/(cm² s K) (NaN in auto).
    pub manual_u_cal_cm2_s_k: f64,
    /// The set point.
    pub setpoint: SetpointView,
    /// The id of the last operator command applied (0: none yet).
    pub last_applied_id: u64,
    /// Operator commands applied.
    pub applied: u64,
    /// Filter restarts asked by an operator.
    pub filter_resets: u64,
}

/// The set point in force and the ramp towards a new one, in plant time: what the law's x^d
/// and u^d are taken from. Pure and `Copy`; the core advances it at each accepted sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetpointState {
    /// Where the set point is going.
    pub target: SteadyPoint,
    /// The set point the law uses now.
    pub current: SteadyPoint,
    /// The ramp's rate, K/min (0: no ramp in progress).
    pub ramp_k_per_min: f64,
    /// Plant time the ramp was last advanced to (None: from the next sample on).
    pub ramp_at_s: Option<f64>,
}

impl SetpointState {
    /// The model's own design point (x^d = 0, u^d = 1): the set point of a core no operator
    /// has moved, which leaves the law exactly as configured.
    pub fn design(model: &Cstr) -> Self {
        let s = &model.scales;
        let p = SteadyPoint {
            temperature_k: s.t_d,
            concentration_mol_cm3: s.c_d,
            u_cal_cm2_s_k: s.u_d,
            x: Vector2::zeros(),
            u: 1.0,
        };
        SetpointState { target: p, current: p, ramp_k_per_min: 0.0, ramp_at_s: None }
    }

    /// A new target, reached at once (`ramp_k_per_min` 0) or at that rate from plant time
    /// `now_s` (the last sample's; None: from the next sample's).
    pub fn aim(&mut self, target: SteadyPoint, ramp_k_per_min: f64, now_s: Option<f64>) {
        self.target = target;
        if ramp_k_per_min > 0.0 && target.temperature_k != self.current.temperature_k {
            self.ramp_k_per_min = ramp_k_per_min;
            self.ramp_at_s = now_s;
        } else {
            self.current = target;
            self.ramp_k_per_min = 0.0;
            self.ramp_at_s = None;
        }
    }

    /// Advance a ramp to plant time `t_s` (a sample's); true when the set point moved. The
    /// steady state is recomputed at each step, so x^d and u^d stay a consistent pair; a
    /// step where the model has none (not met between two set points that can be held)
    /// keeps the last one. A plant time that goes back (a new session) restarts the step.
    pub fn advance(&mut self, model: &Cstr, t_s: f64) -> bool {
        if self.ramp_k_per_min <= 0.0 {
            return false;
        }
        let dt = self.ramp_at_s.map_or(0.0, |a| (t_s - a).max(0.0));
        self.ramp_at_s = Some(t_s);
        let (from, to) = (self.current.temperature_k, self.target.temperature_k);
        let step = self.ramp_k_per_min / 60.0 * dt;
        if step >= (to - from).abs() {
            self.current = self.target;
            self.ramp_k_per_min = 0.0;
            self.ramp_at_s = None;
            return true;
        }
        if step <= 0.0 {
            return false;
        }
        match steady_state_at(model, from + step.copysign(to - from)) {
            Some(p) => {
                self.current = p;
                true
            }
            None => false,
        }
    }

    /// As an operator sees it.
    pub fn view(&self) -> SetpointView {
        SetpointView {
            target_k: self.target.temperature_k,
            current_k: self.current.temperature_k,
            ramp_k_per_min: self.ramp_k_per_min,
            c_d_mol_cm3: self.current.concentration_mol_cm3,
            u_d_cal_cm2_s_k: self.current.u_cal_cm2_s_k,
        }
    }
}

/// The fixed-size record of an applied command in the flight recorder: id (u64 LE), the
/// action's tag (u8), then its values (f64 LE): a set point's temperature and ramp, or a
/// manual U. A set point is recorded by its temperature: a replay derives the same steady
/// state from the same model ([`steady_state_at`] is deterministic).
pub const COMMAND_BYTES: usize = 8 + 1 + 16;

impl OperatorCommand {
    /// Its record (see [`COMMAND_BYTES`]).
    pub fn to_bytes(&self) -> [u8; COMMAND_BYTES] {
        let mut b = [0u8; COMMAND_BYTES];
        b[..8].copy_from_slice(&self.id.to_le_bytes());
        let (tag, a, c) = match self.action {
            Action::Setpoint { target, ramp_k_per_min } => {
                (1, target.temperature_k, ramp_k_per_min)
            }
            Action::Manual { u_cal_cm2_s_k } => (2, u_cal_cm2_s_k, 0.0),
            Action::Auto => (3, 0.0, 0.0),
            Action::ResetFilter => (4, 0.0, 0.0),
            Action::Ack => (5, 0.0, 0.0),
        };
        b[8] = tag;
        b[9..17].copy_from_slice(&a.to_le_bytes());
        b[17..25].copy_from_slice(&c.to_le_bytes());
        b
    }

    /// The command of a record, a set point's steady state from `model`; None: not a record
    /// of one (a wrong length or tag, or a set point with no steady state in `model`).
    pub fn from_bytes(b: &[u8], model: &Cstr) -> Option<OperatorCommand> {
        if b.len() != COMMAND_BYTES {
            return None;
        }
        let f = |i: usize| f64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"));
        let id = u64::from_le_bytes(b[..8].try_into().expect("8 bytes"));
        let action = match b[8] {
            1 => Action::Setpoint { target: steady_state_at(model, f(9))?, ramp_k_per_min: f(17) },
            2 => Action::Manual { u_cal_cm2_s_k: f(9) },
            3 => Action::Auto,
            4 => Action::ResetFilter,
            5 => Action::Ack,
            _ => return None,
        };
        Some(OperatorCommand { id, action })
    }
}

impl Action {
    /// Its name, as in the journal and the recorder's listing.
    pub fn as_str(&self) -> &'static str {
        match self {
            Action::Setpoint { .. } => "setpoint",
            Action::Manual { .. } => "manual",
            Action::Auto => "auto",
            Action::ResetFilter => "reset-filter",
            Action::Ack => "ack",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::cstr::CstrPhysical;

    fn limits() -> OperatorLimits {
        OperatorLimits {
            setpoint_min_k: 400.0,
            setpoint_max_k: 520.0,
            max_ramp_k_per_min: 60.0,
            u_bounds_cal_cm2_s_k: (0.0, 1.5e-3),
            clearances: Clearances::default(),
        }
    }

    #[test]
    fn the_design_point_is_its_own_steady_state() {
        // docs/MODEL.md: T^d = 460.91 K, c^d = 1.531e-7 mol/cm³ at U^d = 5e-4 (reconstructed to
        // four figures, so the residual is of that order).
        let phys = CstrPhysical::default();
        let m = phys.groups();
        let p = steady_state_at(&m, phys.desired_temperature_k).unwrap();
        assert!((p.concentration_mol_cm3 / phys.desired_concentration_mol_cm3 - 1.0).abs() < 1e-3);
        assert!((p.u_cal_cm2_s_k / phys.design_u_cal_cm2_s_k - 1.0).abs() < 1e-3, "{p:?}");
        assert!(p.x.norm() < 1e-4 && (p.u - 1.0).abs() < 1e-3);
    }

    #[test]
    fn a_steady_point_zeroes_the_model_drift_with_its_input() {
        use crate::core::model::Model;
        use nalgebra::Vector1;
        let m = CstrPhysical::default().groups();
        for t in [420.0, 450.0, 470.0, 500.0] {
            let p = steady_state_at(&m, t).unwrap();
            let f = m.drift(&p.x) + m.input_matrix(&p.x) * Vector1::new(p.u);
            assert!(f.norm() < 1e-12, "{t} K: f = {f:?}");
        }
        // At or below the coolant (350 K) there is none.
        assert_eq!(steady_state_at(&m, 350.0), None);
        assert_eq!(steady_state_at(&m, f64::NAN), None);
    }

    /// Issue 34, point 2: ~600 resets a second for 10 s moved T 10.6 K from T^d. One a
    /// minute, refused meanwhile with how long ago and how long to wait.
    #[test]
    fn filter_resets_are_let_through_at_most_one_a_minute() {
        let s = 1_000_000_000u64;
        let mut g = ResetGate::default();
        assert_eq!(g.check(5 * s), Ok(()));
        g.admitted(5 * s);
        let e = g.check(17 * s).unwrap_err();
        assert_eq!(e, Refusal::ResetTooSoon { since_s: 12, wait_s: 48 });
        assert!(e.to_string().contains("reset 12 s ago; the next reset is accepted in 48 s"));
        assert!(g.check(65 * s - 1).is_err());
        assert_eq!(g.check(65 * s), Ok(()));
        // A flood: 6000 asked within 10 s, one let through.
        let mut g = ResetGate::default();
        let mut through = 0;
        for i in 0..6000u64 {
            let now = 100 * s + i * s / 600;
            if g.check(now).is_ok() {
                g.admitted(now);
                through += 1;
            }
        }
        assert_eq!(through, 1);
    }

    #[test]
    fn requests_outside_what_the_reactor_or_the_operator_allows_are_refused_with_the_reason() {
        let m = CstrPhysical::default().groups();
        let l = limits();
        let ok = validate(
            Request::Setpoint { temperature_k: 450.0, ramp_k_per_min: Some(5.0) },
            &m,
            &l,
            7,
        )
        .unwrap();
        assert_eq!(ok.id, 7);
        let Action::Setpoint { target, ramp_k_per_min } = ok.action else { panic!() };
        assert_eq!((target.temperature_k, ramp_k_per_min), (450.0, 5.0));
        let refuse = |r| validate(r, &m, &l, 1).unwrap_err();
        assert!(matches!(
            refuse(Request::Setpoint { temperature_k: 600.0, ramp_k_per_min: None }),
            Refusal::OutsideLimits { .. }
        ));
        // A ramp from MIN_RAMP_K_PER_MIN up: 5e-324 K/min was accepted and never arrived.
        for slow in [0.0, 5e-324, 0.009] {
            let e = refuse(Request::Setpoint { temperature_k: 450.0, ramp_k_per_min: Some(slow) });
            assert!(matches!(e, Refusal::Ramp { .. }), "{slow}: {e:?}");
            assert!(e.to_string().contains("must be from 0.01 K/min"), "{e}");
        }
        let slowest = Request::Setpoint { temperature_k: 450.0, ramp_k_per_min: Some(0.01) };
        let Action::Setpoint { target, ramp_k_per_min } =
            validate(slowest, &m, &l, 2).unwrap().action
        else {
            panic!()
        };
        // The slowest ramp arrives: 0.01 K in a minute of 0.1 s samples.
        let t = |k: f64| steady_state_at(&m, k).unwrap();
        let mut sp = SetpointState::design(&m);
        let to = t(460.92);
        sp.aim(to, ramp_k_per_min, Some(0.0));
        let mut at = 0.0;
        while sp.view().ramp_k_per_min > 0.0 && at < 70.0 {
            at += 0.1;
            sp.advance(&m, at);
        }
        assert!((59.9..60.2).contains(&at), "arrived at {at} s");
        assert_eq!(sp.view().current_k, 460.92);
        assert_eq!(target.temperature_k, 450.0);
        assert!(matches!(
            refuse(Request::Manual { u_cal_cm2_s_k: 2e-3 }),
            Refusal::ManualOutsideBounds { .. }
        ));
        // Held only with a U ≥ 0 between the two roots of f2's numerator (≈ 400 and 520 K):
        // outside them no steady state; inside, bounds of U narrower than the steady states'
        // U^d refuse the ends, each refusal with the range that can be held.
        let wide = OperatorLimits { setpoint_min_k: 351.0, setpoint_max_k: 700.0, ..l };
        let all = reachable_range(&m, &wide).unwrap();
        assert!(all.0 > 390.0 && all.0 < 450.0 && all.1 > 470.0 && all.1 < 530.0, "{all:?}");
        let e = refuse_in(&m, &wide, all.1 + 1.0);
        assert!(matches!(e, Refusal::NoSteadyState { reachable_k: Some(_), .. }), "{e:?}");
        let narrow = OperatorLimits { u_bounds_cal_cm2_s_k: (4e-4, 6e-4), ..wide };
        let r = reachable_range(&m, &narrow).unwrap();
        assert!(r.0 > all.0 && r.1 < all.1 && r.0 < 460.91 && r.1 > 460.91, "{r:?}");
        for t in [r.0 - 0.5, r.1 + 0.5] {
            let e = refuse_in(&m, &narrow, t);
            assert!(matches!(e, Refusal::UOutsideBounds { reachable_k: Some(_), .. }), "{e:?}");
            assert!(e.to_string().contains("can be held"), "{e}");
        }
        for t in [r.0 + 1e-3, r.1 - 1e-3] {
            let p = steady_state_at(&m, t).unwrap();
            assert!((4e-4..=6e-4).contains(&p.u_cal_cm2_s_k), "{t}: {p:?}");
        }
    }

    /// A set point whose loop would reach an alarm limit is refused naming the limit, the
    /// margin and what can be held; the range that can be held is the band the clearances
    /// leave inside the operator's limits.
    #[test]
    fn a_set_point_too_close_to_an_alarm_limit_is_refused_naming_the_limit_and_the_margin() {
        let m = CstrPhysical::default().groups();
        let alarms = AlarmsSpec { enabled: true, ..AlarmsSpec::default() };
        let c = Clearances::of(&alarms, 5.0, 18.0);
        // Highs: T̂ 470 − 5, 480 − 5; median 490 − 18, 500 − 18. Lows: T̂ 430 + 5, median 430 + 18.
        assert_eq!(c.band(), (448.0, 465.0));
        assert_eq!(c.iter().count(), 6);
        let l = OperatorLimits { clearances: c, ..limits() };
        let e = refuse_in(&m, &l, 485.0);
        let Refusal::TooCloseToAlarm { clearance, reachable_k: Some(r), .. } = e else {
            panic!("{e:?}")
        };
        assert_eq!(clearance.alarm, AlarmId::EstimateHigh, "the tightest first");
        assert!((r.0 - 448.0).abs() < 1e-6 && (r.1 - 465.0).abs() < 1e-6, "{r:?}");
        let text = e.to_string();
        assert!(
            text.starts_with(
                "set point 485 K is too close to alarms.estimate_high.limit_k = 470 K: a set \
                 point stays 5 K below it (operator.estimate_margin_k"
            ) && text.ends_with("so at most 465 K; set points from 448.00 to 465.00 K can be held"),
            "{text}"
        );
        // The tightest first: 470 − 5, 490 − 18, 480 − 5, 500 − 18.
        let v: Vec<AlarmId> = c.violated(485.0).iter().map(|c| c.alarm).collect();
        assert_eq!(
            v,
            [
                AlarmId::EstimateHigh,
                AlarmId::MeasuredHigh,
                AlarmId::EstimateHighHigh,
                AlarmId::MeasuredHighHigh
            ]
        );
        let low = refuse_in(&m, &l, 440.0).to_string();
        assert!(
            low.contains("alarms.measured_low.limit_k = 430 K") && low.contains("at least 448 K"),
            "{low}"
        );
        for t in [448.0, 460.91, 465.0] {
            validate(Request::Setpoint { temperature_k: t, ramp_k_per_min: None }, &m, &l, 1)
                .unwrap();
        }
        // Alarms off: nothing to keep clear of.
        let off = Clearances::of(&AlarmsSpec::default(), 5.0, 18.0);
        assert_eq!(off.band(), (f64::NEG_INFINITY, f64::INFINITY));
    }

    fn refuse_in(m: &Cstr, l: &OperatorLimits, t: f64) -> Refusal {
        validate(Request::Setpoint { temperature_k: t, ramp_k_per_min: None }, m, l, 1).unwrap_err()
    }
}
