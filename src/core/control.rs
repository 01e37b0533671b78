//! The instantaneous-optimal controller of paper Eqs. (20)–(26).
//!
//! For ẋ = w(x) + S(x) u the rate of change of F = (x̂ − x^d)ᵀ Q (x̂ − x^d) is
//! Ḟ = βᵀ u + γ with β = 2 S(x̂)ᵀ Q (x̂ − x^d) (Eq. 25), so Ḟ is least with u_i at its upper
//! bound where β_i < 0 and at its lower bound where β_i > 0 (Eq. 26); on a singular interval,
//! |β_i| ≤ ε, u_i takes its final desired value. The CSTR case (Eqs. 34–35,
//! β = −2 k (x̂2 + ψ − ψc) q2 x̂2) is this law applied to [`crate::core::model::cstr::Cstr`].

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

use crate::core::model::Model;

/// Where β is computed from (config `mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControlMode {
    /// β from the filter's estimate x̂ (the paper's filtered response).
    Filtered,
    /// β from the raw measurement in place of the measured states (the unfiltered response).
    Unfiltered,
    /// β from the true state: simulation only, the paper's deterministic reference.
    Deterministic,
    /// No feedback: u held at a fixed value (the estimation studies, Figs. 3–5).
    OpenLoop,
}

impl ControlMode {
    /// Name as in configs and summaries.
    pub fn as_str(self) -> &'static str {
        match self {
            ControlMode::Filtered => "filtered",
            ControlMode::Unfiltered => "unfiltered",
            ControlMode::Deterministic => "deterministic",
            ControlMode::OpenLoop => "open-loop",
        }
    }
}

/// The bang-bang law of Eq. (26) for NX states and NU bounded inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BangBang<const NX: usize, const NU: usize> {
    /// The diagonal of Q, q_i ≥ 0.
    pub q: SVector<f64, NX>,
    /// x^d, the desired state.
    pub x_desired: SVector<f64, NX>,
    /// u_*, the lower bounds.
    pub lower: SVector<f64, NU>,
    /// u*, the upper bounds.
    pub upper: SVector<f64, NU>,
    /// The final desired input, used on singular intervals.
    pub u_desired: SVector<f64, NU>,
    /// ε: |β_i| ≤ ε is treated as singular.
    pub singular_epsilon: f64,
    /// The actuator's limits, applied to the command by [`Actuator`] (off: the paper's law).
    pub limits: ActuatorLimits,
}

/// What the actuator allows, in plant time: applied by [`Actuator`] to the law's output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorLimits {
    /// Least plant time between the starts of two moves of the input, s (0: none). Without a
    /// rate limit a move is one change of the command, so this is the least time between
    /// changes of U.
    pub min_dwell_s: f64,
    /// Largest change of the input per plant second, in the law's units (infinite: none).
    pub rate_per_s: f64,
    /// |β| at or above which a request for a bound goes past the dwell (infinite: never).
    pub dwell_yield_beta: f64,
}

impl ActuatorLimits {
    /// No limit: the paper's law.
    pub const NONE: ActuatorLimits = ActuatorLimits {
        min_dwell_s: 0.0,
        rate_per_s: f64::INFINITY,
        dwell_yield_beta: f64::INFINITY,
    };

    /// Whether every limit is off.
    pub fn is_none(&self) -> bool {
        self.min_dwell_s <= 0.0 && self.rate_per_s == f64::INFINITY
    }
}

/// What [`Actuator`] has done, counted over its life.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActuatorCounts {
    /// Moves started: changes of the level the input heads for.
    pub moves: u64,
    /// Steps at which the law asked for another level and the dwell held the current one.
    pub dwell_holds: u64,
    /// Steps at which the rate limit kept the input short of its level.
    pub rate_limited: u64,
}

/// The actuator limits of one input applied to a law's output: a minimum dwell between the
/// starts of moves and a rate limit, both in plant time. Pure (time comes in as an argument)
/// and allocation-free; with [`ActuatorLimits::NONE`] the output is the law's, bit for bit.
///
/// A move starts when the law asks for a level other than the one the input heads for and at
/// least `min_dwell_s` has passed since the previous move started; until then the request is
/// held (counted in `dwell_holds`). The input then goes to the level at no more than
/// `rate_per_s` per plant second of the steps' times.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Actuator {
    /// The input now (the last output).
    pub level: f64,
    /// The level it heads for.
    pub target: f64,
    /// Plant time at which the current move started (−∞: none yet).
    pub moved_at_s: f64,
    /// Plant time of the last step (NaN: none yet).
    pub last_s: f64,
    /// Counters.
    pub counts: ActuatorCounts,
}

impl Actuator {
    /// An actuator at `level`, with no move yet (the first may start at once).
    pub fn new(level: f64) -> Self {
        Actuator {
            level,
            target: level,
            moved_at_s: f64::NEG_INFINITY,
            last_s: f64::NAN,
            counts: ActuatorCounts::default(),
        }
    }

    /// The input at plant time `t_s` when the law asks for `wanted`.
    pub fn step(&mut self, limits: &ActuatorLimits, wanted: f64, t_s: f64) -> f64 {
        self.step_at(limits, wanted, f64::NAN, t_s)
    }

    /// As [`Actuator::step`], with the β the law's request came from: a request made at
    /// |β| ≥ `dwell_yield_beta` is not held by the dwell.
    pub fn step_at(&mut self, limits: &ActuatorLimits, wanted: f64, beta: f64, t_s: f64) -> f64 {
        if wanted != self.target {
            if t_s - self.moved_at_s >= limits.min_dwell_s
                || limits.min_dwell_s <= 0.0
                || beta.abs() >= limits.dwell_yield_beta
            {
                self.target = wanted;
                self.moved_at_s = t_s;
                self.counts.moves += 1;
            } else {
                self.counts.dwell_holds += 1;
            }
        }
        let dt = if self.last_s.is_nan() { 0.0 } else { (t_s - self.last_s).max(0.0) };
        self.last_s = t_s;
        if limits.rate_per_s == f64::INFINITY {
            self.level = self.target;
        } else {
            let max = limits.rate_per_s * dt;
            let d = self.target - self.level;
            if d.abs() > max {
                self.level += max.copysign(d);
                self.counts.rate_limited += 1;
            } else {
                self.level = self.target;
            }
        }
        self.level
    }

    /// The plant's clock started over (a new session): the times kept refer to the old one,
    /// so the next move may start at once and the next step ramps from nothing.
    pub fn restart_clock(&mut self) {
        self.moved_at_s = f64::NEG_INFINITY;
        self.last_s = f64::NAN;
    }

    /// The input was set to `level` at plant time `t_s` from outside the limits (a fail-safe
    /// command): a change counts as a move, and the limits go on from there.
    pub fn force(&mut self, level: f64, t_s: f64) {
        if level != self.level || level != self.target {
            self.moved_at_s = t_s;
            self.counts.moves += 1;
        }
        self.level = level;
        self.target = level;
        self.last_s = t_s;
    }
}

impl<const NX: usize, const NU: usize> BangBang<NX, NU> {
    /// β = 2 S(x)ᵀ Q (x − x^d), paper Eq. (25).
    pub fn beta<const NY: usize>(
        &self,
        model: &impl Model<NX, NU, NY>,
        x: &SVector<f64, NX>,
    ) -> SVector<f64, NU> {
        let s = model.input_matrix(x);
        (s.transpose() * (x - self.x_desired).component_mul(&self.q)) * 2.0
    }

    /// u from β, paper Eq. (26) with the singular-interval rule. A non-finite β_i is treated
    /// as singular: the law never emits a non-finite input.
    pub fn law(&self, beta: &SVector<f64, NU>) -> SVector<f64, NU> {
        SVector::from_fn(|i, _| {
            let b = beta[i];
            if !b.is_finite() || b.abs() <= self.singular_epsilon {
                self.u_desired[i]
            } else if b < 0.0 {
                self.upper[i]
            } else {
                self.lower[i]
            }
        })
    }

    /// Whether the law at β takes the singular branch (U = U^d) for input `i`.
    pub fn is_singular(&self, beta: &SVector<f64, NU>, i: usize) -> bool {
        !beta[i].is_finite() || beta[i].abs() <= self.singular_epsilon
    }

    /// β and u at state x.
    pub fn compute<const NY: usize>(
        &self,
        model: &impl Model<NX, NU, NY>,
        x: &SVector<f64, NX>,
    ) -> (SVector<f64, NU>, SVector<f64, NU>) {
        let beta = self.beta(model, x);
        (beta, self.law(&beta))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::cstr::CstrPhysical;
    use nalgebra::{Vector1, Vector2};

    fn law() -> BangBang<2, 1> {
        BangBang {
            q: Vector2::new(1.0, 1.0),
            x_desired: Vector2::zeros(),
            lower: Vector1::new(0.0),
            upper: Vector1::new(3.0),
            u_desired: Vector1::new(1.0),
            singular_epsilon: 0.0,
            limits: ActuatorLimits::NONE,
        }
    }

    #[test]
    fn the_cstr_case_is_eq_34_35() {
        let m = CstrPhysical::default().groups();
        let c = law();
        for x2 in [-0.057143, -0.001, 0.002, 0.3] {
            let x = Vector2::new(0.01, x2);
            let (beta, u) = c.compute(&m, &x);
            // paper Eq. (34) with q2 = 1.
            let eq34 = -2.0 * m.k * (x2 + m.psi - m.psi_c) * x2;
            assert!((beta[0] - eq34).abs() <= 1e-15 * eq34.abs().max(1.0), "{beta} vs {eq34}");
            // Eq. (35): too cold (x2 < 0) → β > 0 → least cooling; too hot → most cooling.
            assert_eq!(u[0], if x2 < 0.0 { 0.0 } else { 3.0 });
        }
    }

    #[test]
    fn singular_and_non_finite_beta_give_the_desired_input() {
        let mut c = law();
        c.singular_epsilon = 1e-6;
        assert_eq!(c.law(&Vector1::new(5e-7))[0], 1.0);
        assert_eq!(c.law(&Vector1::new(-5e-7))[0], 1.0);
        assert_eq!(c.law(&Vector1::new(f64::NAN))[0], 1.0);
        assert_eq!(c.law(&Vector1::new(-2e-6))[0], 3.0);
    }

    #[test]
    fn without_limits_the_actuator_passes_the_law_through() {
        let mut a = Actuator::new(1.0);
        for (k, w) in [3.0, 0.0, 0.0, 3.0, 1.0, 0.1 + 0.2].into_iter().enumerate() {
            assert_eq!(a.step(&ActuatorLimits::NONE, w, k as f64 * 0.1).to_bits(), w.to_bits());
        }
        assert_eq!(a.counts, ActuatorCounts { moves: 5, dwell_holds: 0, rate_limited: 0 });
    }

    #[test]
    fn the_dwell_holds_a_level_until_it_has_passed() {
        let lim = ActuatorLimits { min_dwell_s: 1.0, ..ActuatorLimits::NONE };
        let mut a = Actuator::new(1.0);
        // The law alternates every 0.1 s; the input may change once per second.
        let mut changes = Vec::new();
        let mut prev = a.level;
        for k in 0..50 {
            let t = k as f64 * 0.1;
            let u = a.step(&lim, if k % 2 == 0 { 3.0 } else { 0.0 }, t);
            if u != prev {
                changes.push(t);
            }
            prev = u;
        }
        assert!(changes.len() >= 4, "{changes:?}");
        for w in changes.windows(2) {
            assert!(w[1] - w[0] >= 1.0 - 1e-12, "{changes:?}");
        }
        assert_eq!(a.counts.moves as usize, changes.len());
        assert!(a.counts.dwell_holds > 0);
    }

    #[test]
    fn the_dwell_yields_to_a_large_beta_only() {
        let lim =
            ActuatorLimits { min_dwell_s: 1.0, dwell_yield_beta: 0.3, ..ActuatorLimits::NONE };
        let mut a = Actuator::new(1.0);
        assert_eq!(a.step_at(&lim, 3.0, -0.5, 0.0), 3.0);
        // Within the dwell: a request at |β| < 0.3 is held, one at |β| ≥ 0.3 goes through.
        assert_eq!(a.step_at(&lim, 0.0, 0.29, 0.1), 3.0);
        assert_eq!(a.step_at(&lim, 0.0, 0.3, 0.2), 0.0);
        // The yielded move restarts the dwell; a small β (or none: NaN) is held again.
        assert_eq!(a.step_at(&lim, 1.0, 0.01, 0.3), 0.0);
        assert_eq!(a.step(&lim, 1.0, 1.1), 0.0);
        assert_eq!(a.step(&lim, 1.0, 1.2), 1.0);
        assert_eq!(a.counts, ActuatorCounts { moves: 3, dwell_holds: 3, rate_limited: 0 });
    }

    #[test]
    fn the_rate_limit_ramps_in_plant_time() {
        let lim = ActuatorLimits { rate_per_s: 0.5, ..ActuatorLimits::NONE };
        let mut a = Actuator::new(1.0);
        assert_eq!(a.step(&lim, 3.0, 10.0), 1.0, "no time has passed at the first step");
        assert_eq!(a.step(&lim, 3.0, 11.0), 1.5);
        // Two steps at the same plant time move nothing.
        assert_eq!(a.step(&lim, 3.0, 11.0), 1.5);
        assert_eq!(a.step(&lim, 3.0, 13.0), 2.5);
        assert_eq!(a.step(&lim, 3.0, 20.0), 3.0);
        assert_eq!(a.step(&lim, 0.0, 21.0), 2.5);
        assert_eq!(a.counts.rate_limited, 5);
        assert_eq!(a.counts.moves, 2);
    }

    #[test]
    fn a_forced_level_restarts_the_dwell() {
        let lim = ActuatorLimits { min_dwell_s: 5.0, ..ActuatorLimits::NONE };
        let mut a = Actuator::new(1.0);
        assert_eq!(a.step(&lim, 0.0, 0.0), 0.0);
        a.force(3.0, 10.0);
        assert_eq!(a.step(&lim, 0.0, 12.0), 3.0, "within 5 s of the forced change");
        assert_eq!(a.step(&lim, 0.0, 15.0), 0.0);
    }

    #[test]
    fn several_inputs_switch_independently() {
        // A made-up linear model with two inputs: β_i = 2 (Sᵀ Q (x − x^d))_i.
        struct Two;
        impl Model<2, 2, 1> for Two {
            fn drift(&self, _x: &SVector<f64, 2>) -> SVector<f64, 2> {
                SVector::zeros()
            }
            fn input_matrix(&self, _x: &SVector<f64, 2>) -> nalgebra::SMatrix<f64, 2, 2> {
                nalgebra::Matrix2::new(1.0, 0.0, 0.0, -1.0)
            }
            fn jacobian(
                &self,
                _x: &SVector<f64, 2>,
                _u: &SVector<f64, 2>,
            ) -> nalgebra::SMatrix<f64, 2, 2> {
                nalgebra::SMatrix::zeros()
            }
            fn h(&self, x: &SVector<f64, 2>) -> SVector<f64, 1> {
                Vector1::new(x[0])
            }
            fn h_x(&self, _x: &SVector<f64, 2>) -> nalgebra::SMatrix<f64, 1, 2> {
                nalgebra::SMatrix::<f64, 1, 2>::new(1.0, 0.0)
            }
            fn state_from_measurement(
                &self,
                y: &SVector<f64, 1>,
                p: &SVector<f64, 2>,
            ) -> SVector<f64, 2> {
                Vector2::new(y[0], p[1])
            }
            fn seconds_per_time_unit(&self) -> f64 {
                1.0
            }
        }
        let c = BangBang {
            q: Vector2::new(1.0, 2.0),
            x_desired: Vector2::zeros(),
            lower: Vector2::new(-1.0, -2.0),
            upper: Vector2::new(1.0, 2.0),
            u_desired: Vector2::zeros(),
            singular_epsilon: 0.0,
            limits: ActuatorLimits::NONE,
        };
        let (beta, u) = c.compute(&Two, &Vector2::new(0.5, 0.5));
        assert_eq!(beta, Vector2::new(1.0, -2.0));
        assert_eq!(u, Vector2::new(-1.0, 2.0));
    }
}
