//! The nonlinear filter of the paper, Eqs. (16)–(17), and the continuous-discrete EKF.
//!
//! Continuous form (the paper's):
//!
//! ```text
//! x̂' = f(x̂, u) + P h_xᵀ M (y − h(x̂))                         (16)
//! P' = f_x P + P f_xᵀ + P [h_xᵀ M (y − h(x̂))]_x P  (+ Qn)      (17)
//! ```
//!
//! integrated between samples with the newest sample held over the interval that ends at it
//! (at most one nominal sample period; before that, after lost samples, the filter predicts
//! with the measurement term off). n for x̂ plus n(n+1)/2 for the symmetric P: n(n+3)/2
//! equations (P is stored whole for nalgebra, its derivative is symmetrised and only its upper
//! triangle enters the adaptive error norm).
//!
//! Continuous-discrete form: x̂' = f, P' = f_x P + P f_xᵀ + Qn between samples, then a
//! discrete update with the measurement variance R in Joseph form. The two agree when
//! R = M⁻¹/Δt: M weighs a residual held for a time Δt, so a sample of variance R carries the
//! information R⁻¹ = M Δt. (With the paper's M = 20 and Δτ = 0.001 that is R = 50, far above
//! the true variance of error model I: the paper's M is a bandwidth choice, not a noise model.)
//!
//! Safety: P is symmetrised after every step; a step that yields a non-finite value or a
//! non-positive diagonal of P is rejected, the estimate is left at its last good value, and
//! the caller is told ([`FilterError`]) so it can reset and go fail-safe. No NaN is ever
//! returned as an estimate.
//!
//! Without process noise the Riccati equation keeps the rank of P: the paper's singular
//! P(0) = 2·𝟙 stays rank one, P = v vᵀ with v → 0, and a diagonal element that is tiny next
//! to the others is then within the integrator's truncation error of zero. Such an element
//! (≤ 1e-6 of the largest diagonal element, however negative) is raised to the configured
//! floor and counted in [`Filter::floor_repairs`] — as robot_localization does with its
//! covariance diagonal — instead of failing the filter on round-off. A diagonal element that
//! goes negative by more than that is a real loss of definiteness and fails the step.

use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};

use crate::integrate::{IntegrateError, Integrator, IntegratorConfig, OdeState};
use crate::model::Model;

/// The filter's integrated state: the estimate and P.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterState<const NX: usize> {
    /// x̂ (z in the augmented case).
    pub x: SVector<f64, NX>,
    /// P, symmetric.
    pub p: SMatrix<f64, NX, NX>,
}

impl<const NX: usize> OdeState for FilterState<NX> {
    #[inline]
    fn axpy(&mut self, a: f64, o: &Self) {
        self.x += o.x * a;
        self.p += o.p * a;
    }

    fn error_norm(err: &Self, y0: &Self, y1: &Self, atol: f64, rtol: f64) -> f64 {
        let mut e = SVector::error_norm(&err.x, &y0.x, &y1.x, atol, rtol);
        for c in 0..NX {
            for r in 0..=c {
                let scale = atol + rtol * y0.p[(r, c)].abs().max(y1.p[(r, c)].abs());
                e = e.max(err.p[(r, c)].abs() / scale);
            }
        }
        e
    }

    fn is_finite(&self) -> bool {
        self.x.iter().chain(self.p.iter()).all(|v| v.is_finite())
    }

    #[inline]
    fn scaled(&self, a: f64) -> Self {
        FilterState { x: self.x * a, p: self.p * a }
    }
}

/// Which filter equations (config `filter.form`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FilterForm {
    /// Paper Eqs. (16)–(17), the sample held between samples.
    #[default]
    Continuous,
    /// Propagation between samples, discrete Joseph-form update at each sample.
    ContinuousDiscrete,
}

/// Why a filter step was refused. The estimate is left at its last good value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FilterError {
    /// The integrator failed (non-finite values, step underflow, step budget).
    #[error("integration failed: {0}")]
    Integration(IntegrateError),
    /// The result held a non-finite value.
    #[error("non-finite estimate or covariance")]
    NonFinite,
    /// A diagonal element of P was zero or negative.
    #[error("P lost positive definiteness at diagonal element {0}")]
    NotPositive(usize),
    /// The innovation variance of the discrete update could not be inverted.
    #[error("singular innovation variance")]
    SingularInnovation,
    /// The requested time lies before the filter's time.
    #[error("time runs backwards")]
    Backwards,
    /// The interval to integrate exceeds the configured maximum gap.
    #[error("gap too long to bridge")]
    GapTooLong,
}

/// Settings of a [`Filter`], in model time units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterSettings<const NX: usize, const NY: usize> {
    /// Which equations.
    pub form: FilterForm,
    /// M, the weight of the residual (continuous form).
    pub m: SMatrix<f64, NY, NY>,
    /// R, the measurement variance (continuous-discrete form).
    pub r: SMatrix<f64, NY, NY>,
    /// Qn, the fictitious process noise added to P' (zero: off).
    pub process_noise: SMatrix<f64, NX, NX>,
    /// Integrator.
    pub integrator: IntegratorConfig,
    /// The nominal sample period: how long a sample is held (continuous form).
    pub sample_period: f64,
    /// Longest interval integrated in one call of the integrator; longer ones are split.
    pub max_step: f64,
    /// Longest interval the filter bridges at all; beyond, [`FilterError::GapTooLong`].
    pub max_gap: f64,
    /// Floor of the diagonal of P (see the module doc); 0 disables the repair.
    pub p_floor: f64,
}

/// A diagonal element of P within this fraction of the largest is round-off, not a failure.
pub const ROUND_OFF_FRACTION: f64 = 1e-6;

/// A nonlinear filter for model `Mdl`, generic over its dimensions.
#[derive(Debug, Clone)]
pub struct Filter<Mdl, const NX: usize, const NU: usize, const NY: usize> {
    model: Mdl,
    settings: FilterSettings<NX, NY>,
    integrator: Integrator,
    state: FilterState<NX>,
    t: f64,
    floor_repairs: u64,
}

/// The input over a sample interval: `before` until `switch_at`, `after` from then on (a
/// command that reached the plant part-way through the interval).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputProfile<const NU: usize> {
    /// Input before the switch.
    pub before: SVector<f64, NU>,
    /// Model time of the switch (−∞: `after` throughout).
    pub switch_at: f64,
    /// Input from the switch on.
    pub after: SVector<f64, NU>,
}

impl<const NU: usize> InputProfile<NU> {
    /// One input held over the whole interval.
    pub fn constant(u: SVector<f64, NU>) -> Self {
        InputProfile { before: u, switch_at: f64::NEG_INFINITY, after: u }
    }
}

/// The outcome of one accepted sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Update<const NY: usize> {
    /// y − h(x̂) before the sample was used.
    pub innovation: SVector<f64, NY>,
}

impl<Mdl, const NX: usize, const NU: usize, const NY: usize> Filter<Mdl, NX, NU, NY>
where
    Mdl: Model<NX, NU, NY>,
{
    /// A filter at time `t0` with estimate `x0` and P(0) = `p0`.
    pub fn new(
        model: Mdl,
        settings: FilterSettings<NX, NY>,
        t0: f64,
        x0: SVector<f64, NX>,
        p0: SMatrix<f64, NX, NX>,
    ) -> Self {
        Filter {
            model,
            integrator: Integrator::new(settings.integrator),
            settings,
            state: FilterState { x: x0, p: p0 },
            t: t0,
            floor_repairs: 0,
        }
    }

    /// The model.
    pub fn model(&self) -> &Mdl {
        &self.model
    }

    /// The current estimate and P.
    pub fn state(&self) -> &FilterState<NX> {
        &self.state
    }

    /// The filter's time.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// The settings.
    pub fn settings(&self) -> &FilterSettings<NX, NY> {
        &self.settings
    }

    /// Integrator work counters.
    pub fn integrator_stats(&self) -> crate::integrate::IntegratorStats {
        self.integrator.stats()
    }

    /// How many times a diagonal element of P was raised to the floor.
    pub fn floor_repairs(&self) -> u64 {
        self.floor_repairs
    }

    /// Restart from (x0, P0) at time t.
    pub fn reinitialize(&mut self, t: f64, x0: SVector<f64, NX>, p0: SMatrix<f64, NX, NX>) {
        self.state = FilterState { x: x0, p: p0 };
        self.t = t;
        self.integrator = Integrator::new(self.settings.integrator);
    }

    /// Replace the settings that may change at run time (weights, noise, integrator).
    pub fn set_settings(&mut self, settings: FilterSettings<NX, NY>) {
        self.settings = settings;
        self.integrator = Integrator::new(settings.integrator);
    }

    /// Advance to time `t1` with input `u` held, using the sample `y` taken at `t1`.
    ///
    /// On error nothing changes but the time, which moves to `t1` when the error is about the
    /// numerics (so a caller that resets does so at the right time).
    pub fn handle_sample(
        &mut self,
        t1: f64,
        u: &SVector<f64, NU>,
        y: &SVector<f64, NY>,
    ) -> Result<Update<NY>, FilterError> {
        self.handle_sample_with(t1, &InputProfile::constant(*u), y)
    }

    /// As [`Filter::handle_sample`], with an input that switched during the interval.
    pub fn handle_sample_with(
        &mut self,
        t1: f64,
        u: &InputProfile<NU>,
        y: &SVector<f64, NY>,
    ) -> Result<Update<NY>, FilterError> {
        if t1 < self.t {
            return Err(FilterError::Backwards);
        }
        if t1 - self.t > self.settings.max_gap {
            return Err(FilterError::GapTooLong);
        }
        let innovation = y - self.model.h(&self.state.x);
        let result = self.try_advance(t1, u, y);
        match result {
            Ok(s) => {
                self.state = s;
                self.t = t1;
                Ok(Update { innovation })
            }
            Err(e) => {
                self.t = t1;
                Err(e)
            }
        }
    }

    /// Predict to `t1` with no measurement (for display or a stale tick); the filter's own
    /// state is unchanged.
    pub fn predict(&self, t1: f64, u: &SVector<f64, NU>) -> Result<FilterState<NX>, FilterError> {
        let mut integ = self.integrator;
        self.integrate_span(&mut integ, self.t, self.state, t1, &InputProfile::constant(*u), None)
    }

    fn try_advance(
        &mut self,
        t1: f64,
        u: &InputProfile<NU>,
        y: &SVector<f64, NY>,
    ) -> Result<FilterState<NX>, FilterError> {
        let mut integ = self.integrator;
        let s = match self.settings.form {
            FilterForm::Continuous => {
                // The sample is held over at most one nominal period before it; a start that
                // differs from the filter's time by round-off is the filter's time.
                let mut t_hold = (t1 - self.settings.sample_period).max(self.t);
                let resolution = 1e-9 * self.settings.sample_period + 8.0 * f64::EPSILON * t1.abs();
                if t_hold - self.t <= resolution {
                    t_hold = self.t;
                }
                let s = self.integrate_span(&mut integ, self.t, self.state, t_hold, u, None)?;
                self.integrate_span(&mut integ, t_hold, s, t1, u, Some(y))?
            }
            FilterForm::ContinuousDiscrete => {
                let s = self.integrate_span(&mut integ, self.t, self.state, t1, u, None)?;
                self.joseph_update(&s, y)?
            }
        };
        let mut s = s;
        let repairs = apply_floor(&mut s.p, self.settings.p_floor);
        check(&s)?;
        self.integrator = integ;
        self.floor_repairs += repairs;
        Ok(s)
    }

    fn integrate_span(
        &self,
        integ: &mut Integrator,
        t0: f64,
        s0: FilterState<NX>,
        t1: f64,
        u: &InputProfile<NU>,
        y: Option<&SVector<f64, NY>>,
    ) -> Result<FilterState<NX>, FilterError> {
        if u.switch_at > t0 && u.switch_at < t1 {
            let s = self.integrate_piece(integ, t0, s0, u.switch_at, &u.before, y)?;
            return self.integrate_piece(integ, u.switch_at, s, t1, &u.after, y);
        }
        let held = if u.switch_at >= t1 { &u.before } else { &u.after };
        self.integrate_piece(integ, t0, s0, t1, held, y)
    }

    fn integrate_piece(
        &self,
        integ: &mut Integrator,
        t0: f64,
        s0: FilterState<NX>,
        t1: f64,
        u: &SVector<f64, NU>,
        y: Option<&SVector<f64, NY>>,
    ) -> Result<FilterState<NX>, FilterError> {
        let span = t1 - t0;
        if span <= 0.0 {
            return Ok(s0);
        }
        let chunks = (span / self.settings.max_step).ceil().max(1.0);
        let h = span / chunks;
        let mut s = s0;
        let rhs = |_t: f64, s: &FilterState<NX>| self.rhs(s, u, y);
        for i in 0..chunks as u64 {
            let a = t0 + h * i as f64;
            s = integ.integrate(rhs, a, s, a + h).map_err(FilterError::Integration)?;
            symmetrize(&mut s.p);
        }
        Ok(s)
    }

    /// The right-hand side of Eqs. (16)–(17); with `y = None`, the prediction equations.
    #[allow(non_snake_case)]
    fn rhs(
        &self,
        s: &FilterState<NX>,
        u: &SVector<f64, NU>,
        y: Option<&SVector<f64, NY>>,
    ) -> FilterState<NX> {
        let x = &s.x;
        let P = &s.p;
        let F = self.model.jacobian(x, u);
        let FP = F * P;
        let mut dx = self.model.f(x, u);
        let mut dP = FP + FP.transpose() + self.settings.process_noise;
        if let Some(y) = y {
            let H = self.model.h_x(x);
            let M = &self.settings.m;
            let Mr = M * (y - self.model.h(x));
            let HtMr = H.transpose() * Mr;
            dx += P * HtMr; // paper Eq. (16)
            // [h_xᵀ M (y − h)]_x = Σ_j (M r)_j ∇²h_j − h_xᵀ M h_x       paper Eq. (17)
            let A = self.model.h_xx_weighted(x, &Mr) - H.transpose() * M * H;
            dP += P * A * P;
        }
        symmetrize(&mut dP);
        FilterState { x: dx, p: dP }
    }

    /// Discrete update in Joseph form: P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ.
    #[allow(non_snake_case)]
    fn joseph_update(
        &self,
        s: &FilterState<NX>,
        y: &SVector<f64, NY>,
    ) -> Result<FilterState<NX>, FilterError> {
        let H = self.model.h_x(&s.x);
        let R = &self.settings.r;
        let PHt = s.p * H.transpose();
        let S = H * PHt + R;
        let Sinv = S.try_inverse().ok_or(FilterError::SingularInnovation)?;
        let K = PHt * Sinv;
        let x = s.x + K * (y - self.model.h(&s.x));
        let IKH = SMatrix::<f64, NX, NX>::identity() - K * H;
        let mut p = IKH * s.p * IKH.transpose() + K * R * K.transpose();
        symmetrize(&mut p);
        Ok(FilterState { x, p })
    }
}

fn symmetrize<const NX: usize>(p: &mut SMatrix<f64, NX, NX>) {
    for c in 0..NX {
        for r in 0..c {
            let v = 0.5 * (p[(r, c)] + p[(c, r)]);
            p[(r, c)] = v;
            p[(c, r)] = v;
        }
    }
}

/// Raise round-off-sized diagonal elements of P to `floor` (module doc); returns how many.
fn apply_floor<const NX: usize>(p: &mut SMatrix<f64, NX, NX>, floor: f64) -> u64 {
    if floor <= 0.0 {
        return 0;
    }
    let largest = (0..NX).map(|i| p[(i, i)]).fold(0.0, f64::max);
    let mut n = 0;
    for i in 0..NX {
        let d = p[(i, i)];
        if d.is_finite() && d < floor && d.abs() <= ROUND_OFF_FRACTION * largest.max(floor) {
            p[(i, i)] = floor;
            n += 1;
        }
    }
    n
}

/// The health check of a filter state: finite, and P with a positive diagonal. Semi-definite
/// P (such as the paper's singular P(0) = 2 in every element) passes.
pub fn check<const NX: usize>(s: &FilterState<NX>) -> Result<(), FilterError> {
    if !s.is_finite() {
        return Err(FilterError::NonFinite);
    }
    for i in 0..NX {
        if s.p[(i, i)] <= 0.0 {
            return Err(FilterError::NotPositive(i));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::cstr::{Cstr, CstrPhysical};
    use nalgebra::{Matrix2, Vector1, Vector2};

    fn settings(form: FilterForm, integrator: IntegratorConfig) -> FilterSettings<2, 1> {
        let dt = 0.001;
        FilterSettings {
            form,
            m: SMatrix::<f64, 1, 1>::new(20.0),
            r: SMatrix::<f64, 1, 1>::new(1.0 / (20.0 * dt)),
            process_noise: SMatrix::zeros(),
            integrator,
            sample_period: dt,
            max_step: 0.01,
            max_gap: 10.0,
            p_floor: 1e-12,
        }
    }

    fn cstr() -> Cstr {
        CstrPhysical::default().groups()
    }

    /// Run the filter on noise-free samples of the true trajectory from x(0).
    fn run(form: FilterForm, integ: IntegratorConfig, n: usize) -> FilterState<2> {
        let m = cstr();
        let x0 = Vector2::new(0.030668, -0.057143);
        let mut plant = Integrator::new(IntegratorConfig::Rk4 { substeps: 4 });
        let u = Vector1::new(1.0);
        let mut x = x0;
        let mut f =
            Filter::new(m, settings(form, integ), 0.0, Vector2::zeros(), Matrix2::repeat(2.0));
        for k in 1..=n {
            let t = k as f64 * 0.001;
            x = plant.integrate(|_, x| m.f(x, &u), t - 0.001, x, t).unwrap();
            f.handle_sample(t, &u, &Vector1::new(x[1])).unwrap();
        }
        *f.state()
    }

    #[test]
    fn rk4_and_merson_agree_on_the_filter_equations() {
        let a = run(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }, 2000);
        let b = run(
            FilterForm::Continuous,
            IntegratorConfig::Merson { atol: 1e-10, rtol: 1e-10, max_steps: 10_000 },
            2000,
        );
        assert!((a.x - b.x).norm() < 1e-7, "{} vs {}", a.x, b.x);
        assert!((a.p - b.p).norm() < 1e-6 * (1.0 + a.p.norm()), "{} vs {}", a.p, b.p);
    }

    #[test]
    fn continuous_and_discrete_forms_agree_with_r_equal_inverse_m_dt() {
        let a = run(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }, 2000);
        let b = run(FilterForm::ContinuousDiscrete, IntegratorConfig::Rk4 { substeps: 1 }, 2000);
        // Both converge on the noise-free trajectory; the forms differ at O(Δt).
        assert!((a.x - b.x).norm() < 2e-3, "{} vs {}", a.x, b.x);
    }

    #[test]
    fn noise_free_samples_pull_the_estimate_onto_the_truth() {
        let s = run(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }, 2000);
        let m = cstr();
        // After 2 τ (200 s), truth is the decay toward the desired state.
        let mut plant = Integrator::new(IntegratorConfig::Rk4 { substeps: 2000 });
        let u = Vector1::new(1.0);
        let x = plant.integrate(|_, x| m.f(x, &u), 0.0, Vector2::new(0.030668, -0.057143), 2.0);
        let x = x.unwrap();
        // Without process noise the gain fades with P (the paper's remark on P → 0), so the
        // last fraction of a kelvin is slow to go: 0.09 K left at 200 s here.
        assert!((m.temperature(s.x[1]) - m.temperature(x[1])).abs() < 0.2);
        assert!((s.x[0] - x[0]).abs() < 1e-3, "{} vs {}", s.x, x);
        assert!(check(&s).is_ok());
        assert_eq!(s.p, s.p.transpose());
    }

    #[test]
    fn a_poisoned_step_is_refused_and_the_estimate_kept() {
        let m = cstr();
        let mut f = Filter::new(
            m,
            settings(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }),
            0.0,
            Vector2::zeros(),
            Matrix2::repeat(2.0),
        );
        let before = *f.state();
        let u = Vector1::new(1.0);
        assert!(f.handle_sample(0.001, &u, &Vector1::new(f64::NAN)).is_err());
        assert_eq!(*f.state(), before);
        assert!(f.handle_sample(0.002, &u, &Vector1::new(f64::INFINITY)).is_err());
        assert_eq!(*f.state(), before);
        assert_eq!(f.handle_sample(0.0015, &u, &Vector1::new(0.0)), Err(FilterError::Backwards));
        assert_eq!(f.handle_sample(20.0, &u, &Vector1::new(0.0)), Err(FilterError::GapTooLong));
        // and it still works after.
        assert!(f.handle_sample(0.003, &u, &Vector1::new(0.0)).is_ok());
    }

    #[test]
    fn round_off_below_zero_is_floored_and_a_real_loss_is_not() {
        let mut p = Matrix2::new(1e-20, 1e-11, 1e-11, 1.0);
        assert_eq!(apply_floor(&mut p, 1e-12), 1);
        assert_eq!(p[(0, 0)], 1e-12);
        let mut p = Matrix2::new(-1e-9, 0.0, 0.0, 1.0);
        assert_eq!(apply_floor(&mut p, 1e-12), 1);
        let mut p = Matrix2::new(-1e-3, 0.0, 0.0, 1.0);
        assert_eq!(apply_floor(&mut p, 1e-12), 0);
        assert_eq!(
            check(&FilterState { x: Vector2::zeros(), p }),
            Err(FilterError::NotPositive(0))
        );
        let mut p = Matrix2::new(-1e-20, 0.0, 0.0, 1.0);
        assert_eq!(apply_floor(&mut p, 0.0), 0, "floor 0 disables the repair");
    }

    #[test]
    fn a_switch_inside_the_interval_is_integrated_piecewise() {
        let m = cstr();
        let st = settings(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 });
        let mk = || Filter::new(m, st, 0.0, Vector2::zeros(), Matrix2::repeat(2.0));
        let y = Vector1::new(0.01);
        let (u0, u3) = (Vector1::new(0.0), Vector1::new(3.0));
        let mut a = mk();
        a.handle_sample_with(0.001, &InputProfile { before: u0, switch_at: 0.0005, after: u3 }, &y)
            .unwrap();
        let (mut b, mut c) = (mk(), mk());
        b.handle_sample(0.001, &u0, &y).unwrap();
        c.handle_sample(0.001, &u3, &y).unwrap();
        // About halfway between the two constant inputs (f is affine in u; the rest of the
        // equations bend it only slightly over one interval), and differing from both.
        let mid = 0.5 * (b.state().x[1] + c.state().x[1]);
        let spread = (b.state().x[1] - c.state().x[1]).abs();
        assert!(
            (a.state().x[1] - mid).abs() < 0.05 * spread,
            "{} vs {mid} ± {spread}",
            a.state().x[1]
        );
        assert_ne!(a.state().x, b.state().x);
        // A switch at or before the interval's start is the `after` input throughout.
        let mut d = mk();
        d.handle_sample_with(0.001, &InputProfile { before: u0, switch_at: 0.0, after: u3 }, &y)
            .unwrap();
        assert_eq!(d.state(), c.state());
    }

    #[test]
    fn a_negative_diagonal_is_detected() {
        let mut s = FilterState { x: Vector2::zeros(), p: Matrix2::identity() };
        assert_eq!(check(&s), Ok(()));
        s.p[(1, 1)] = -1e-9;
        assert_eq!(check(&s), Err(FilterError::NotPositive(1)));
        s.p[(1, 1)] = 1.0;
        s.x[0] = f64::NAN;
        assert_eq!(check(&s), Err(FilterError::NonFinite));
    }
}
