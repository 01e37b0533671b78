//! Caution while the estimate does not yet know which side of the set point the plant is on.
//!
//! The paper's law is certainty-equivalent: it bangs U on the sign of β at the estimate x̂, as
//! if x̂ were the state. At the start of a run the estimate is a few samples of a ±46 K sensor
//! old, and its sign is a coin flip; the two wrong moves do not cost the same. Below the set
//! point the reactor heats itself slowly (the most heating U can give is U = 0: at the
//! paper's start T rises 0.05 K/s), above it the most cooling is three times U^d: a second of
//! cooling a cold reactor costs the ISE several times what a second of not cooling a hot one
//! does (docs/CONTROL.md, "The start"). The Bayes decision over the estimate's distribution
//! weighs each side by what a wrong move costs there.
//!
//! That cost is the gradient of the optimal return V (the least ISE to go from x): over a
//! short interval Δ, E[V(x + Δ (w + S u))] is E[V] + Δ E[∇V·w] + Δ E[∇V·S] u, linear in u, so
//! the expected-cost choice is a bound, by the sign of
//!
//! ```text
//! b = E[ ∇V(x)ᵀ S(x) ],   x ~ N(x̂, P)      (u* where b < 0, u_* where b > 0)
//! ```
//!
//! the expected switching function of V where the paper's β is that of F = |x̂ − x^d|²_Q
//! (Eq. 25). ∇V at a point is the costate of the law's own trajectory from it (the law
//! assumed to know the state from then on), by the discrete adjoint of an explicit Euler
//! rollout over a horizon, with U frozen along it: the law is within 0.2 % of the optimum
//! (docs/CONTROL.md), where ∂V/∂x with the control held is ∂V/∂x (the envelope theorem), so
//! no switching time is differentiated. The expectation is a Gauss–Hermite quadrature along
//! x2 (S depends on x2 only), x1 at its mean given x2.
//!
//! Where it acts: only on a bound the law asks for (its singular interval is kept), only
//! while the estimate's probability of being on the wrong side of the set point is at least
//! `min_doubt` (otherwise b has the sign of β and nothing is computed), and only by turning
//! the bound into the other one. With P small it is the law, bit for bit. Fixed size, nothing
//! allocated: the rollout's states and Jacobians live in the struct.

use nalgebra::{Matrix2, Vector2};

use crate::core::control::BangBang;
use crate::core::model::Model;

/// Longest rollout, steps.
pub const MAX_STEPS: usize = 400;

/// Probabilists' Gauss–Hermite nodes and weights (normalised to 1) of order 8, for N(0, 1).
const GH_NODES: [f64; 8] = [
    -4.144547186125894,
    -2.802485861287542,
    -1.636519042435108,
    -0.539079811351375,
    0.539079811351375,
    1.636519042435108,
    2.802485861287542,
    4.144547186125894,
];
const GH_WEIGHTS: [f64; 8] = [
    1.126145383753684e-4,
    9.635220120788266e-3,
    1.172399078287138e-1,
    3.730122576790775e-1,
    3.730122576790775e-1,
    1.172399078287138e-1,
    9.635220120788266e-3,
    1.126145383753684e-4,
];

/// The caution's settings, in the model's time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CautionSettings {
    /// Euler steps of the rollout (≤ [`MAX_STEPS`]).
    pub steps: usize,
    /// Their length, model time.
    pub step: f64,
    /// Least probability of the wrong side at which the caution is computed.
    pub min_doubt: f64,
    /// The quadrature's σ over the estimate's.
    pub spread: f64,
    /// Longest start, plant s from the session's first sample.
    pub window_s: f64,
}

/// The caution's state: its settings and the rollout's buffers.
#[derive(Debug, Clone)]
pub struct Caution {
    settings: CautionSettings,
    /// Each rollout step's Jacobian (the backward pass's).
    steps_jac: [Matrix2<f64>; MAX_STEPS],
    /// The states along it.
    xs: [Vector2<f64>; MAX_STEPS],
    /// Samples at which it was computed, and those at which it turned the law's bound.
    pub counts: CautionCounts,
    /// Plant time of the session's start while the start lasts (None: over, the law alone).
    start_s: Option<f64>,
}

/// What the caution has done, counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CautionCounts {
    /// Samples at which b was computed (the estimate in doubt, the law at a bound).
    pub evaluated: u64,
    /// Of those, samples at which the other bound was sent.
    pub turned: u64,
    /// Starts (sessions), and starts that ended with the estimate sure of its side (the rest
    /// ran out of `window_s`, or are on).
    pub starts: u64,
    /// Of those, ended by the estimate sure of its side.
    pub sure: u64,
}

/// Φ(x), the standard normal distribution function (Abramowitz–Stegun 7.1.26 on erf,
/// |error| < 1.5e-7: a threshold test needs no more).
fn normal_cdf(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.3275911 * z);
    let poly = t
        * (0.254829592
            + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    let erf = 1.0 - poly * (-z * z).exp();
    if x >= 0.0 { 0.5 * (1.0 + erf) } else { 0.5 * (1.0 - erf) }
}

impl Caution {
    /// A caution with `settings` (steps clamped to [`MAX_STEPS`]).
    pub fn new(mut settings: CautionSettings) -> Self {
        settings.steps = settings.steps.clamp(1, MAX_STEPS);
        Caution {
            settings,
            steps_jac: [Matrix2::zeros(); MAX_STEPS],
            xs: [Vector2::zeros(); MAX_STEPS],
            counts: CautionCounts::default(),
            start_s: None,
        }
    }

    /// A session starts at plant time `t_s` (its first sample, the estimate at its prior):
    /// the caution is on until the estimate is first sure of its side while the law asks for
    /// a bound, or for `window_s` at most.
    pub fn start(&mut self, t_s: f64) {
        self.start_s = Some(t_s);
        self.counts.starts += 1;
    }

    /// Whether the start is still on.
    pub fn in_start(&self) -> bool {
        self.start_s.is_some()
    }

    /// Its settings.
    pub fn settings(&self) -> &CautionSettings {
        &self.settings
    }

    /// ∇V at `x0`: the adjoint of the law's rollout from it, U held as the law chose it. The
    /// rollout is linearly implicit Euler, x_{k+1} = x_k + h (I − h f_x)⁻¹ f: a hot node's
    /// reaction runs faster than any explicit step of this length is stable for (0.05 s at
    /// 530 K), and the step's Jacobian is (I − h f_x)⁻¹ (the change of f_x neglected).
    fn costate<M: Model<2, 1, 1>>(
        &mut self,
        model: &M,
        law: &BangBang<2, 1>,
        x0: Vector2<f64>,
    ) -> Vector2<f64> {
        let (n, h) = (self.settings.steps, self.settings.step);
        let mut x = x0;
        for k in 0..n {
            let (_, u) = law.compute(model, &x);
            let (f, j) = model.f_and_jacobian(&x, &u);
            let m = Matrix2::identity() - j * h;
            let det = m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(1, 0)];
            let a = Matrix2::new(m[(1, 1)], -m[(0, 1)], -m[(1, 0)], m[(0, 0)]) / det;
            self.xs[k] = x;
            self.steps_jac[k] = a;
            x += a * f * h;
        }
        // J = Σ h |x_k − x^d|²_Q; λ_k = h ∇e(x_k) + A_kᵀ λ_{k+1}, λ_n = 0.
        let mut lam = Vector2::zeros();
        for k in (0..n).rev() {
            let e = (self.xs[k] - law.x_desired).component_mul(&law.q) * 2.0;
            lam = e * h + self.steps_jac[k].tr_mul(&lam);
        }
        lam
    }

    /// The input to send when the law asks for `u_law` at plant time `t_s`, at the estimate
    /// `x` with state covariance `p`: `u_law`, or, during a start, the other bound where the
    /// expected switching function of the optimal return says it costs less.
    pub fn decide<M: Model<2, 1, 1>>(
        &mut self,
        model: &M,
        law: &BangBang<2, 1>,
        t_s: f64,
        x: &Vector2<f64>,
        p: &Matrix2<f64>,
        u_law: f64,
    ) -> f64 {
        let Some(t0) = self.start_s else { return u_law };
        // (A NaN time ends the start too.)
        let within = t_s - t0 <= self.settings.window_s;
        if !within {
            self.start_s = None;
            return u_law;
        }
        let (lo, hi) = (law.lower[0], law.upper[0]);
        if u_law != lo && u_law != hi {
            return u_law;
        }
        let d = x[1] - law.x_desired[1];
        let var = p[(1, 1)];
        if !(var > 0.0 && var.is_finite()) {
            return u_law;
        }
        if normal_cdf(-d.abs() / var.sqrt()) < self.settings.min_doubt {
            // The estimate knows its side: the start is over.
            self.start_s = None;
            self.counts.sure += 1;
            return u_law;
        }
        self.counts.evaluated += 1;
        let slope = p[(0, 1)] / var;
        let sd = var.sqrt() * self.settings.spread;
        let mut b = 0.0;
        for (z, w) in GH_NODES.iter().zip(GH_WEIGHTS) {
            let x2 = x[1] + sd * z;
            let xn = Vector2::new(x[0] + slope * (x2 - x[1]), x2);
            if !model.in_domain(&xn) {
                continue;
            }
            let lam = self.costate(model, law, xn);
            b += w * (model.input_matrix(&xn).transpose() * lam)[0];
        }
        let u = if !b.is_finite() || b == 0.0 {
            u_law
        } else if b < 0.0 {
            hi
        } else {
            lo
        };
        if u != u_law {
            self.counts.turned += 1;
        }
        u
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::control::ActuatorLimits;
    use crate::core::model::cstr::CstrPhysical;
    use nalgebra::Vector1;

    fn law() -> BangBang<2, 1> {
        BangBang {
            q: Vector2::new(1.0, 1.0),
            x_desired: Vector2::zeros(),
            lower: Vector1::new(0.0),
            upper: Vector1::new(3.0),
            u_desired: Vector1::new(1.0),
            singular_epsilon: 0.002,
            limits: ActuatorLimits::NONE,
        }
    }

    /// The shipped settings (config `control.caution`: 60 s in 0.5 s steps, 1e-3, 1.25).
    fn shipped() -> Caution {
        let mut c = Caution::new(CautionSettings {
            steps: 120,
            step: 0.005,
            min_doubt: 1e-3,
            spread: 1.25,
            window_s: 60.0,
        });
        c.start(0.0);
        c
    }

    /// P with σ(T̂) = `sd_k` and σ(ĉ) of the service's P(0), uncorrelated.
    fn p(sd_k: f64) -> Matrix2<f64> {
        Matrix2::new((2e-7f64 / 6.52154e-6).powi(2), 0.0, 0.0, (sd_k / 350.0).powi(2))
    }

    #[test]
    fn the_normal_cdf_is_close() {
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-9);
        assert!((normal_cdf(1.0) - 0.841344746).abs() < 2e-7);
        assert!((normal_cdf(-2.0) - 0.022750132).abs() < 2e-7);
        assert!((normal_cdf(-3.090232) - 0.001).abs() < 1e-7);
    }

    /// After the first ±46 K sample the filter's σ(T̂) is about 29 K: an estimate 10 K above
    /// T^d is as likely as not a cold reactor, and cooling a cold one costs more than not
    /// cooling a hot one, so the law's cooling is turned into heating; 40 K above, the other
    /// side is unlikely enough and the law's cooling stands. An estimate below T^d is heated
    /// either way (the caution never adds cooling there).
    #[test]
    fn a_doubtful_start_is_not_cooled_a_confident_one_is() {
        let m = CstrPhysical::default().groups();
        let l = law();
        let mut c = shipped();
        let at = |k: f64| Vector2::new(0.0, k / 350.0);
        let (b, u) = l.compute(&m, &at(10.0));
        assert!(b[0] < -l.singular_epsilon && u[0] == 3.0, "the law cools at +10 K: {b}");
        assert_eq!(c.decide(&m, &l, 1.0, &at(10.0), &p(29.0), u[0]), 0.0);
        assert_eq!(c.decide(&m, &l, 1.0, &at(40.0), &p(29.0), 3.0), 3.0);
        assert_eq!(c.decide(&m, &l, 1.0, &at(-10.0), &p(29.0), 0.0), 0.0);
        assert_eq!(c.counts, CautionCounts { evaluated: 3, turned: 1, starts: 1, sure: 0 });
        // The same +10 K once the estimate is sure of its side (σ 2 K): the law, not
        // computed, and the start is over: from then on the law's bound stands whatever P.
        assert_eq!(c.decide(&m, &l, 1.0, &at(10.0), &p(2.0), 3.0), 3.0);
        assert_eq!((c.counts.evaluated, c.counts.sure, c.in_start()), (3, 1, false));
        assert_eq!(c.decide(&m, &l, 1.1, &at(10.0), &p(29.0), 3.0), 3.0);
        assert_eq!(c.counts.evaluated, 3);
        // A new session starts it again; past its window it ends by itself.
        c.start(100.0);
        assert_eq!(c.decide(&m, &l, 100.0, &at(10.0), &p(29.0), 3.0), 0.0);
        assert_eq!(c.decide(&m, &l, 161.0, &at(10.0), &p(29.0), 3.0), 3.0);
        assert!(!c.in_start());
    }

    /// The caution changes nothing but a bound the law asks for while in doubt: U^d on the
    /// singular interval stays, and so does any command with a P that says nothing (zero,
    /// non-finite).
    #[test]
    fn the_singular_interval_and_a_degenerate_p_are_left_alone() {
        let m = CstrPhysical::default().groups();
        let l = law();
        let mut c = shipped();
        let x = Vector2::new(0.0, 1.0 / 350.0);
        assert_eq!(c.decide(&m, &l, 1.0, &x, &p(29.0), 1.0), 1.0);
        for bad in [0.0, f64::NAN, f64::INFINITY] {
            let mut q = p(29.0);
            q[(1, 1)] = bad;
            assert_eq!(c.decide(&m, &l, 1.0, &Vector2::new(0.0, 0.03), &q, 3.0), 3.0);
        }
        assert_eq!((c.counts.evaluated, c.counts.turned), (0, 0));
    }

    /// The costate is the gradient of the rollout's cost with U held as the law chose it:
    /// against central differences of that cost, at a cold, a near and a hot state (the
    /// step's Jacobian neglects the change of f_x, a relative error of a few per cent at most).
    #[test]
    fn the_costate_is_the_gradient_of_the_rollouts_cost() {
        let m = CstrPhysical::default().groups();
        let l = law();
        let mut c = shipped();
        let (n, h) = (c.settings.steps, c.settings.step);
        for x0 in
            [Vector2::new(0.030668, -0.057143), Vector2::new(0.0, 0.01), Vector2::new(0.0, 0.05)]
        {
            let lam = c.costate(&m, &l, x0);
            let us: Vec<f64> = (0..n)
                .scan(x0, |x, _| {
                    let u = l.compute(&m, x).1;
                    let (f, j) = m.f_and_jacobian(x, &u);
                    let a = (Matrix2::identity() - j * h).try_inverse().unwrap();
                    *x += a * f * h;
                    Some(u[0])
                })
                .collect();
            let cost = |mut x: Vector2<f64>| {
                let mut total = 0.0;
                for &u in &us {
                    total += h * (x - l.x_desired).component_mul(&l.q).dot(&(x - l.x_desired));
                    let (f, j) = m.f_and_jacobian(&x, &Vector1::new(u));
                    let a = (Matrix2::identity() - j * h).try_inverse().unwrap();
                    x += a * f * h;
                }
                total
            };
            for i in 0..2 {
                let mut e = Vector2::zeros();
                e[i] = 1e-6;
                let fd = (cost(x0 + e) - cost(x0 - e)) / 2e-6;
                assert!(
                    (lam[i] - fd).abs() <= 0.05 * fd.abs() + 1e-9,
                    "x0 {x0:?}, component {i}: adjoint {} against {fd}",
                    lam[i]
                );
            }
        }
    }
}
