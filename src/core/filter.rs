//! The nonlinear filter of the paper, Eqs. (16)–(17), and the continuous-discrete EKF, both
//! in a factored (square-root) form that keeps P symmetric positive semi-definite by
//! construction.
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
//! with the measurement term off).
//!
//! Continuous-discrete form: x̂' = f, P' = f_x P + P f_xᵀ + Qn between samples, then a
//! discrete update with the measurement variance R (Potter's square-root update, the
//! factored equivalent of the Joseph form). The two agree when R = M⁻¹/Δt: M weighs a
//! residual held for a time Δt, so a sample of variance R carries the information
//! R⁻¹ = M Δt. (With the paper's M = 20 and Δτ = 0.001 that is R = 50, far above the true
//! variance of error model I: the paper's M is a bandwidth choice, not a noise model.)
//!
//! # Why a factor, and which (design note)
//!
//! The filter carries S with P = S Sᵀ instead of P. With A = [h_xᵀ M (y − h)]_x (symmetric),
//!
//! ```text
//! S' = (f_x + ½ P A) S        ⇒   (S Sᵀ)' = f_x P + P f_xᵀ + P A P      = Eq. (17) without Qn
//! ```
//!
//! so whatever the integrator's truncation error does to S, the P it stands for is S Sᵀ:
//! symmetric and positive semi-definite. No inverse of S is needed, so the paper's singular
//! P(0) = 2·𝟙 (rank one: S = [√2 0; √2 0]) is carried exactly, and its rank is kept as the
//! Riccati equation keeps it. Qn enters by splitting: after each integration piece of length
//! h, P ← S Sᵀ + Qn h is re-factored by a semi-definite Cholesky ([`psd_factor`]); that costs
//! one n×n factorisation per sample when Qn ≠ 0 and nothing when it is off.
//!
//! Why not P itself (the paper's equations as written), symmetrised after each step with
//! round-off-sized negative diagonal elements raised to a floor: with the paper's rank-one
//! P = v vᵀ and no process noise, a component of v that crosses zero leaves its diagonal
//! element a hair below zero, and what the floor misses fails the filter, at the cost of a
//! re-initialisation and fail-safe cooling (docs/ESTIMATOR.md, "Square-root covariance", has
//! the figures). A Joseph-form update alone would not help the continuous form, whose P
//! never sees a discrete update. An eigenvalue clip after each step would, but hides the
//! error rather than removing it and costs a symmetric eigen-decomposition per sample. The factored form costs the same matrix products as Eq. (17) (P = S Sᵀ, then
//! (f_x + ½ P A) S instead of f_x P, its transpose and P A P): docs/PERFORMANCE.md has the
//! figures.
//!
//! # Health
//!
//! A step is refused, the estimate left at its last good value and the caller told
//! ([`FilterError`]) when it yields a non-finite value, a covariance that has blown up
//! (trace P above `p_max`) or collapsed (a diagonal element underflowed to zero), or an
//! estimate outside the model's domain. A negative eigenvalue cannot occur: that is what
//! the factor buys, and why round-off is not a failure. No NaN is ever returned as an
//! estimate.

use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};

use crate::core::integrate::{IntegrateError, Integrator, IntegratorConfig, OdeState};
use crate::core::model::Model;

/// The filter's integrated state: the estimate and a factor of P.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterState<const NX: usize> {
    /// x̂ (z in the augmented case).
    pub x: SVector<f64, NX>,
    /// S, a factor of P = S Sᵀ (neither unique nor triangular between re-factorisations).
    pub s: SMatrix<f64, NX, NX>,
}

impl<const NX: usize> FilterState<NX> {
    /// A state from x̂ and a positive semi-definite P (factored here).
    pub fn from_covariance(
        x: SVector<f64, NX>,
        p: &SMatrix<f64, NX, NX>,
    ) -> Result<Self, FilterError> {
        Ok(FilterState { x, s: psd_factor(p).map_err(FilterError::NotPsd)? })
    }

    /// P = S Sᵀ.
    pub fn p(&self) -> SMatrix<f64, NX, NX> {
        self.s * self.s.transpose()
    }

    /// The diagonal of P (the squared row norms of S).
    pub fn p_diag(&self) -> SVector<f64, NX> {
        SVector::from_fn(|i, _| self.s.row(i).norm_squared())
    }

    /// trace P = ‖S‖²_F.
    pub fn p_trace(&self) -> f64 {
        self.s.norm_squared()
    }
}

impl<const NX: usize> OdeState for FilterState<NX> {
    #[inline]
    fn axpy(&mut self, a: f64, o: &Self) {
        self.x += o.x * a;
        self.s += o.s * a;
    }

    fn error_norm(err: &Self, y0: &Self, y1: &Self, atol: f64, rtol: f64) -> f64 {
        let e = SVector::error_norm(&err.x, &y0.x, &y1.x, atol, rtol);
        let mut es: f64 = 0.0;
        for i in 0..NX * NX {
            let scale = atol + rtol * y0.s[i].abs().max(y1.s[i].abs());
            es = es.max(err.s[i].abs() / scale);
        }
        e.max(es)
    }

    fn is_finite(&self) -> bool {
        self.x.iter().chain(self.s.iter()).all(|v| v.is_finite())
    }

    #[inline]
    fn scaled(&self, a: f64) -> Self {
        FilterState { x: self.x * a, s: self.s * a }
    }
}

/// Which filter equations (config `filter.form`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FilterForm {
    /// Paper Eqs. (16)–(17), the sample held between samples.
    #[default]
    Continuous,
    /// Propagation between samples, discrete (Potter square-root) update at each sample.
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
    /// trace P exceeded `p_max`: the covariance blew up.
    #[error("covariance blew up (trace P above p_max)")]
    BlowUp,
    /// A diagonal element of P reached exactly zero (underflow): the filter would claim
    /// perfect knowledge of that component and never correct it again.
    #[error("covariance collapsed at diagonal element {0}")]
    Collapsed(usize),
    /// The estimate left the model's domain (`Model::in_domain`).
    #[error("estimate outside the model's domain")]
    OutOfDomain,
    /// A covariance handed in (P(0), an inflation) is not positive semi-definite: its
    /// factorisation met a negative pivot at this index.
    #[error("covariance not positive semi-definite (pivot {0})")]
    NotPsd(usize),
    /// The innovation variance of the discrete update was not positive.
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
    /// R, the measurement variance (continuous-discrete form); only its diagonal is used
    /// (components are processed one after the other).
    pub r: SMatrix<f64, NY, NY>,
    /// Qn, the fictitious process noise added to P' (zero: off). Positive semi-definite.
    pub process_noise: SMatrix<f64, NX, NX>,
    /// Integrator.
    pub integrator: IntegratorConfig,
    /// The nominal sample period: how long a sample is held (continuous form).
    pub sample_period: f64,
    /// Longest interval integrated in one call of the integrator; longer ones are split.
    pub max_step: f64,
    /// Longest interval the filter bridges at all; beyond, [`FilterError::GapTooLong`].
    pub max_gap: f64,
    /// Largest trace of P accepted; beyond, [`FilterError::BlowUp`].
    pub p_max: f64,
}

/// A nonlinear filter for model `Mdl`, generic over its dimensions.
#[derive(Debug, Clone)]
pub struct Filter<Mdl, const NX: usize, const NU: usize, const NY: usize> {
    model: Mdl,
    settings: FilterSettings<NX, NY>,
    /// Qn ≠ 0 (its splitting step is skipped otherwise).
    has_process_noise: bool,
    /// The share of Qn applied, [0, 1] ([`Filter::set_process_noise_scale`]; 1 unless a
    /// caller gates it).
    qn_scale: f64,
    integrator: Integrator,
    state: FilterState<NX>,
    t: f64,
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
    /// y − h(x̂) before the sample was used (x̂ predicted to the sample's time for the
    /// continuous-discrete form; at the previous sample for the continuous form, which
    /// folds the sample in over the interval that ends at it).
    pub innovation: SVector<f64, NY>,
    /// h_x P h_xᵀ at the same x̂ and P: the filter's own share of the innovation variance
    /// (add the measurement noise variance for the normalised innovation squared).
    pub hph: SMatrix<f64, NY, NY>,
}

impl<Mdl, const NX: usize, const NU: usize, const NY: usize> Filter<Mdl, NX, NU, NY>
where
    Mdl: Model<NX, NU, NY>,
{
    /// A filter at time `t0` with estimate `x0` and P(0) = `p0` (positive semi-definite).
    pub fn new(
        model: Mdl,
        settings: FilterSettings<NX, NY>,
        t0: f64,
        x0: SVector<f64, NX>,
        p0: SMatrix<f64, NX, NX>,
    ) -> Result<Self, FilterError> {
        psd_factor(&settings.process_noise).map_err(FilterError::NotPsd)?;
        Ok(Filter {
            model,
            integrator: Integrator::new(settings.integrator),
            has_process_noise: settings.process_noise.iter().any(|q| *q != 0.0),
            qn_scale: 1.0,
            settings,
            state: FilterState::from_covariance(x0, &p0)?,
            t: t0,
        })
    }

    /// The model.
    pub fn model(&self) -> &Mdl {
        &self.model
    }

    /// The current estimate and the factor of P.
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
    pub fn integrator_stats(&self) -> crate::core::integrate::IntegratorStats {
        self.integrator.stats()
    }

    /// Restart from (x0, S0) at time t, P = S0 S0ᵀ.
    pub fn reinitialize(&mut self, t: f64, state: FilterState<NX>) {
        self.state = state;
        self.t = t;
        self.integrator = Integrator::new(self.settings.integrator);
    }

    /// P ← P + `add` (positive semi-definite), the estimate kept: a covariance inflation
    /// that restores the gain of a filter whose P has faded below its real error.
    pub fn inflate(&mut self, add: &SMatrix<f64, NX, NX>) -> Result<(), FilterError> {
        let p = self.state.p() + add;
        self.state.s = psd_factor(&p).map_err(FilterError::NotPsd)?;
        Ok(())
    }

    /// Apply `scale` × Qn over the intervals to come (clamped to [0, 1]; 0 skips the
    /// splitting step): a process noise that is on only while the innovations say the
    /// model does not fit (`estimator::ProcessNoiseGate`).
    pub fn set_process_noise_scale(&mut self, scale: f64) {
        self.qn_scale = if scale.is_finite() { scale.clamp(0.0, 1.0) } else { 1.0 };
    }

    /// Set the measurement noise of the samples to come, R (diagonal) per sample: the
    /// discrete update uses R, the continuous form M = R⁻¹/Δt, the same information per
    /// sample (module doc). Nothing is allocated; a non-positive or non-finite element is
    /// refused and nothing changes.
    pub fn set_measurement_variance(&mut self, r: &SVector<f64, NY>) -> Result<(), FilterError> {
        if !r.iter().all(|v| *v > 0.0 && v.is_finite()) {
            return Err(FilterError::SingularInnovation);
        }
        for j in 0..NY {
            self.settings.r[(j, j)] = r[j];
            self.settings.m[(j, j)] = 1.0 / (r[j] * self.settings.sample_period);
        }
        Ok(())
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
    #[allow(non_snake_case)]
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
        match self.try_advance(t1, u, y) {
            Ok((s, up)) => {
                self.state = s;
                self.t = t1;
                Ok(up)
            }
            Err(e) => {
                self.t = t1;
                Err(e)
            }
        }
    }

    fn try_advance(
        &mut self,
        t1: f64,
        u: &InputProfile<NU>,
        y: &SVector<f64, NY>,
    ) -> Result<(FilterState<NX>, Update<NY>), FilterError> {
        let mut integ = self.integrator;
        let (s, update) = match self.settings.form {
            FilterForm::Continuous => {
                // The sample is held over at most one nominal period before it; a start that
                // differs from the filter's time by round-off is the filter's time.
                let mut t_hold = (t1 - self.settings.sample_period).max(self.t);
                let resolution = 1e-9 * self.settings.sample_period + 8.0 * f64::EPSILON * t1.abs();
                if t_hold - self.t <= resolution {
                    t_hold = self.t;
                }
                let update = self.innovation(&self.state, y);
                let s = self.integrate_span(&mut integ, self.t, self.state, t_hold, u, None)?;
                (self.integrate_span(&mut integ, t_hold, s, t1, u, Some(y))?, update)
            }
            FilterForm::ContinuousDiscrete => {
                let s = self.integrate_span(&mut integ, self.t, self.state, t1, u, None)?;
                self.potter_update(&s, y)?
            }
        };
        check(&s, self.settings.p_max)?;
        if !self.model.in_domain(&s.x) {
            return Err(FilterError::OutOfDomain);
        }
        self.integrator = integ;
        Ok((s, update))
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
        // One chunk, the usual case, without the division and the ceil: span ≤ max_step
        // makes span / max_step ≤ 1, so the general branch would give one chunk of span.
        let (chunks, h) = if span <= self.settings.max_step {
            (1.0, span)
        } else {
            let chunks = (span / self.settings.max_step).ceil().max(1.0);
            (chunks, span / chunks)
        };
        let mut s = s0;
        let rhs = |_t: f64, s: &FilterState<NX>| self.rhs(s, u, y);
        for i in 0..chunks as u64 {
            let a = t0 + h * i as f64;
            s = integ.integrate(rhs, a, s, a + h).map_err(FilterError::Integration)?;
            if self.has_process_noise && self.qn_scale > 0.0 {
                // Lie splitting: the Qn term of Eq. (17) over this piece, P ← S Sᵀ + Qn h.
                let p = s.p() + self.settings.process_noise * (h * self.qn_scale);
                // S Sᵀ is symmetric exactly and Qn was checked symmetric when it was set.
                s.s = factor(&p, false).map_err(|_| FilterError::NonFinite)?;
            }
        }
        Ok(s)
    }

    /// The right-hand side of Eq. (16) and the factored Eq. (17) (module doc); with
    /// `y = None`, the prediction equations.
    #[allow(non_snake_case)]
    fn rhs(
        &self,
        s: &FilterState<NX>,
        u: &SVector<f64, NU>,
        y: Option<&SVector<f64, NY>>,
    ) -> FilterState<NX> {
        let x = &s.x;
        let (mut dx, mut G) = self.model.f_and_jacobian(x, u);
        if let Some(y) = y {
            let P = s.p();
            let H = self.model.h_x(x);
            let M = &self.settings.m;
            let Mr = M * (y - self.model.h(x));
            dx += P * (H.transpose() * Mr); // paper Eq. (16)
            // A = [h_xᵀ M (y − h)]_x = Σ_j (M r)_j ∇²h_j − h_xᵀ M h_x      paper Eq. (17)
            let A = self.model.h_xx_weighted(x, &Mr) - H.transpose() * M * H;
            G += P * A * 0.5;
        }
        FilterState { x: dx, s: G * s.s }
    }

    /// y − h(x̂) and h_x P h_xᵀ at `s`.
    #[allow(non_snake_case)]
    fn innovation(&self, s: &FilterState<NX>, y: &SVector<f64, NY>) -> Update<NY> {
        let HS = self.model.h_x(&s.x) * s.s;
        Update { innovation: y - self.model.h(&s.x), hph: HS * HS.transpose() }
    }

    /// The discrete update in Potter's square-root form, one measurement component at a
    /// time (R diagonal): S⁺ = S (I − γ a aᵀ/σ²), a = Sᵀ h_jᵀ, σ² = aᵀa + R_jj,
    /// γ = 1/(1 + √(R_jj/σ²)); S⁺S⁺ᵀ is the Joseph-form P⁺ exactly.
    #[allow(non_snake_case)]
    fn potter_update(
        &self,
        prior: &FilterState<NX>,
        y: &SVector<f64, NY>,
    ) -> Result<(FilterState<NX>, Update<NY>), FilterError> {
        let H = self.model.h_x(&prior.x);
        let update = self.innovation(prior, y);
        let r0 = update.innovation;
        let mut s = *prior;
        for j in 0..NY {
            let h = H.row(j);
            let a = s.s.transpose() * h.transpose();
            let rj = self.settings.r[(j, j)];
            let sigma2 = a.norm_squared() + rj;
            if !(sigma2 > 0.0 && sigma2.is_finite()) {
                return Err(FilterError::SingularInnovation);
            }
            let k = s.s * a / sigma2;
            let gamma = 1.0 / (1.0 + (rj / sigma2).sqrt());
            // The residual at the prior's linearisation (EKF), corrected for the components
            // already folded in (none before the first).
            let resid = if j == 0 { r0[j] } else { r0[j] - (h * (s.x - prior.x))[0] };
            s.x += k * resid;
            s.s -= k * a.transpose() * gamma;
        }
        Ok((s, update))
    }
}

/// A factor L (lower triangular) with L Lᵀ = P of a symmetric positive semi-definite P, by a
/// Cholesky that accepts zero pivots (the column is then zero). Err(j) when pivot j is
/// negative beyond round-off, or zero with a non-zero column below it (P indefinite), or P
/// is not finite or not symmetric.
pub fn psd_factor<const N: usize>(p: &SMatrix<f64, N, N>) -> Result<SMatrix<f64, N, N>, usize> {
    factor(p, true)
}

/// [`psd_factor`], with the symmetry check only when `check_symmetry` (a P symmetric by
/// construction skips it on the per-sample path; the lower triangle is what is factored).
#[inline(always)]
fn factor<const N: usize>(
    p: &SMatrix<f64, N, N>,
    check_symmetry: bool,
) -> Result<SMatrix<f64, N, N>, usize> {
    let scale = (0..N).map(|i| p[(i, i)].abs()).fold(0.0, f64::max);
    let tol = 1e-12 * scale;
    let mut l = SMatrix::<f64, N, N>::zeros();
    for j in 0..N {
        if !p.column(j).iter().all(|v| v.is_finite()) {
            return Err(j);
        }
        let mut d = p[(j, j)];
        for k in 0..j {
            d -= l[(j, k)] * l[(j, k)];
        }
        if d < -tol {
            return Err(j);
        }
        if d <= tol {
            // A zero pivot: what remains of the column must be zero too (Cauchy–Schwarz on
            // the Schur complement), up to round-off.
            for i in j + 1..N {
                let mut v = p[(i, j)];
                for k in 0..j {
                    v -= l[(i, k)] * l[(j, k)];
                }
                if v.abs() > 1e-6 * (p[(i, i)].abs() * scale).sqrt() + tol {
                    return Err(j);
                }
            }
            continue;
        }
        let ljj = d.sqrt();
        l[(j, j)] = ljj;
        for i in j + 1..N {
            if check_symmetry && (p[(i, j)] - p[(j, i)]).abs() > 1e-9 * scale {
                return Err(j);
            }
            let mut v = p[(i, j)];
            for k in 0..j {
                v -= l[(i, k)] * l[(j, k)];
            }
            l[(i, j)] = v / ljj;
        }
    }
    Ok(l)
}

/// The health check of a filter state: finite, trace P at most `p_max`, no diagonal
/// element of P exactly zero. (Negative ones cannot occur: P = S Sᵀ.)
pub fn check<const NX: usize>(s: &FilterState<NX>, p_max: f64) -> Result<(), FilterError> {
    if !s.is_finite() {
        return Err(FilterError::NonFinite);
    }
    if s.p_trace() > p_max {
        return Err(FilterError::BlowUp);
    }
    if let Some(i) = s.p_diag().iter().position(|d| *d <= 0.0) {
        return Err(FilterError::Collapsed(i));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::cstr::{Cstr, CstrPhysical};
    use crate::core::noise::{Noise, NoiseModel};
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
            p_max: 1e6,
        }
    }

    fn cstr() -> Cstr {
        CstrPhysical::default().groups()
    }

    fn paper_filter(st: FilterSettings<2, 1>) -> Filter<Cstr, 2, 1, 1> {
        Filter::new(cstr(), st, 0.0, Vector2::zeros(), Matrix2::repeat(2.0)).unwrap()
    }

    /// Run the filter on noise-free samples of the true trajectory from x(0).
    fn run(form: FilterForm, integ: IntegratorConfig, n: usize) -> FilterState<2> {
        let m = cstr();
        let x0 = Vector2::new(0.030668, -0.057143);
        let mut plant = Integrator::new(IntegratorConfig::Rk4 { substeps: 4 });
        let u = Vector1::new(1.0);
        let mut x = x0;
        let mut f = paper_filter(settings(form, integ));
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
        assert!((a.p() - b.p()).norm() < 1e-6 * (1.0 + a.p().norm()), "{} vs {}", a.p(), b.p());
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
        // last fraction of a kelvin is slow to go: the bound leaves room for it.
        assert!((m.temperature(s.x[1]) - m.temperature(x[1])).abs() < 0.2);
        assert!((s.x[0] - x[0]).abs() < 1e-3, "{} vs {}", s.x, x);
        assert!(check(&s, 1e6).is_ok());
        assert_eq!(s.p(), s.p().transpose());
    }

    /// The failure of the unfactored form: the paper's rank-one P(0), no process noise, error
    /// model I. Integrating P itself, round-off takes a diagonal element below zero where a
    /// component of v crosses zero, and the step is refused (docs/ESTIMATOR.md, "Square-root
    /// covariance"); P = S Sᵀ cannot.
    #[test]
    fn the_papers_singular_p0_runs_on_noisy_samples_without_a_refused_step() {
        let m = cstr();
        let u = Vector1::new(1.0);
        for seed in 1..=20 {
            let mut noise = Noise::new(NoiseModel::ModelI {}, m.psi, m.scales.t0, seed);
            let mut x = Vector2::new(0.030668, -0.057143);
            let mut plant = Integrator::new(IntegratorConfig::Rk4 { substeps: 4 });
            for form in [FilterForm::Continuous, FilterForm::ContinuousDiscrete] {
                let mut f = paper_filter(settings(form, IntegratorConfig::Rk4 { substeps: 1 }));
                for k in 1..=3000 {
                    let t = k as f64 * 0.001;
                    x = plant.integrate(|_, x| m.f(x, &u), t - 0.001, x, t).unwrap();
                    let y = Vector1::new(noise.measure(x[1]));
                    f.handle_sample(t, &u, &y).unwrap_or_else(|e| panic!("seed {seed} k {k}: {e}"));
                    let d = f.state().p_diag();
                    assert!(d.iter().all(|v| *v >= 0.0), "seed {seed}: {d}");
                }
            }
        }
    }

    #[test]
    fn a_poisoned_step_is_refused_and_the_estimate_kept() {
        let mut f =
            paper_filter(settings(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }));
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
    fn a_covariance_that_blows_up_is_refused() {
        let mut st = settings(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 });
        st.p_max = 10.0;
        st.process_noise = Matrix2::identity() * 1e4;
        let mut f = paper_filter(st);
        let u = Vector1::new(1.0);
        assert_eq!(f.handle_sample(0.001, &u, &Vector1::new(0.0)), Err(FilterError::BlowUp));
        assert!((f.state().p() - Matrix2::repeat(2.0)).norm() < 1e-15, "the estimate is kept");
    }

    #[test]
    fn the_semi_definite_factor_takes_rank_one_and_refuses_indefinite() {
        let l = psd_factor(&Matrix2::repeat(2.0)).unwrap();
        assert!((l * l.transpose() - Matrix2::repeat(2.0)).norm() < 1e-15);
        assert_eq!(l[(1, 1)], 0.0);
        let p = Matrix2::new(4.0, 2.0, 2.0, 3.0);
        let l = psd_factor(&p).unwrap();
        assert!((l * l.transpose() - p).norm() < 1e-14);
        assert_eq!(psd_factor(&Matrix2::new(1.0, 2.0, 2.0, 1.0)), Err(1), "eigenvalue −1");
        assert_eq!(psd_factor(&Matrix2::new(0.0, 1.0, 1.0, 0.0)), Err(0), "zero pivot, column 1");
        assert_eq!(psd_factor(&Matrix2::new(-1.0, 0.0, 0.0, 1.0)), Err(0));
        assert_eq!(psd_factor(&Matrix2::new(1.0, f64::NAN, f64::NAN, 1.0)), Err(0));
        assert_eq!(psd_factor(&Matrix2::zeros()), Ok(Matrix2::zeros()));
        assert!(
            Filter::new(
                cstr(),
                settings(FilterForm::Continuous, Default::default()),
                0.0,
                Vector2::zeros(),
                Matrix2::new(1.0, 2.0, 2.0, 1.0)
            )
            .is_err()
        );
    }

    /// Potter's update against the Joseph form computed directly.
    #[allow(non_snake_case)]
    #[test]
    fn the_potter_update_is_the_joseph_update() {
        let m = cstr();
        let st = settings(FilterForm::ContinuousDiscrete, IntegratorConfig::Rk4 { substeps: 1 });
        let f = Filter::new(m, st, 0.0, Vector2::new(0.01, -0.02), Matrix2::identity()).unwrap();
        let prior = FilterState::from_covariance(
            Vector2::new(0.01, -0.02),
            &Matrix2::new(3.0, 1.0, 1.0, 2.0),
        )
        .unwrap();
        let y = Vector1::new(0.05);
        let (post, up) = f.potter_update(&prior, &y).unwrap();
        let P = prior.p();
        let H = m.h_x(&prior.x);
        let R = st.r;
        let S = H * P * H.transpose() + R;
        let K = P * H.transpose() * S.try_inverse().unwrap();
        let IKH = Matrix2::identity() - K * H;
        let joseph = IKH * P * IKH.transpose() + K * R * K.transpose();
        assert!((post.p() - joseph).norm() < 1e-12 * joseph.norm(), "{} vs {joseph}", post.p());
        let x = prior.x + K * (y - m.h(&prior.x));
        assert!((post.x - x).norm() < 1e-15);
        assert_eq!(up.innovation, y - m.h(&prior.x));
        assert!((up.hph[0] - (H * P * H.transpose())[0]).abs() < 1e-15);
    }

    #[test]
    fn process_noise_keeps_p_from_fading() {
        let mut st = settings(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 });
        let u = Vector1::new(1.0);
        let fade = |st| {
            let mut f = paper_filter(st);
            for k in 1..=5000 {
                f.handle_sample(k as f64 * 0.001, &u, &Vector1::new(0.0)).unwrap();
            }
            f.state().p_diag()[1]
        };
        let without = fade(st);
        st.process_noise = Matrix2::from_diagonal(&Vector2::new(1e-4, 1e-4));
        let with = fade(st);
        // Without Qn P → 0 (the gain fades); with it P settles where Qn balances the
        // information of the samples: about √(Qn/M) for the measured state.
        assert!(without < 1e-3, "{without}");
        assert!(with > 10.0 * without && with < 1.0, "{with} vs {without}");
    }

    #[test]
    fn inflation_adds_to_p_and_keeps_the_estimate() {
        let mut f =
            paper_filter(settings(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }));
        let x = f.state().x;
        f.inflate(&Matrix2::identity()).unwrap();
        assert!((f.state().p() - Matrix2::new(3.0, 2.0, 2.0, 3.0)).norm() < 1e-14);
        assert_eq!(f.state().x, x);
        assert!(f.inflate(&Matrix2::new(-5.0, 0.0, 0.0, 0.0)).is_err());
    }

    #[test]
    fn a_switch_inside_the_interval_is_integrated_piecewise() {
        let st = settings(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 });
        let mk = || paper_filter(st);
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
    fn non_finite_states_are_detected() {
        let mut s = FilterState { x: Vector2::zeros(), s: Matrix2::identity() };
        assert_eq!(check(&s, 1e6), Ok(()));
        s.s[(1, 1)] = 0.0;
        assert_eq!(check(&s, 1e6), Err(FilterError::Collapsed(1)));
        s.s[(1, 0)] = 1e-200;
        assert_eq!(check(&s, 1e6), Err(FilterError::Collapsed(1)), "underflows when squared");
        s.s[(1, 1)] = 1e-100;
        assert_eq!(check(&s, 1e6), Ok(()), "tiny is not zero");
        s.x[0] = f64::NAN;
        assert_eq!(check(&s, 1e6), Err(FilterError::NonFinite));
        // Out of the CSTR's domain: T = 0 K.
        let mut f =
            paper_filter(settings(FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }));
        let y = Vector1::new(-cstr().psi - 10.0);
        let u = Vector1::new(1.0);
        let r = (1..=200).map(|k| f.handle_sample(k as f64 * 0.001, &u, &y)).find(|r| r.is_err());
        assert_eq!(r, Some(Err(FilterError::OutOfDomain)));
    }
}
