//! Fixed-size, allocation-free ODE integrators: classic RK4 with a fixed number of sub-steps,
//! and the adaptive Kutta–Merson method (5 stages, 4th order, embedded error estimate).
//!
//! Both work on any [`OdeState`]: a plain `SVector`, or the filter's (x̂, P) pair, which
//! carries only the n(n+3)/2 independent components into the error norm.

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// A state an integrator can step: a finite-dimensional vector space, copied by value.
pub trait OdeState: Copy {
    /// self ← self + a·x.
    fn axpy(&mut self, a: f64, x: &Self);

    /// max_i |err_i| / (atol + rtol·max(|y0_i|, |y1_i|)), over the independent components.
    fn error_norm(err: &Self, y0: &Self, y1: &Self, atol: f64, rtol: f64) -> f64;

    /// True when every component is finite.
    fn is_finite(&self) -> bool;

    /// a·self.
    fn scaled(&self, a: f64) -> Self;
}

impl<const D: usize> OdeState for SVector<f64, D> {
    #[inline]
    fn axpy(&mut self, a: f64, x: &Self) {
        *self += x * a;
    }

    fn error_norm(err: &Self, y0: &Self, y1: &Self, atol: f64, rtol: f64) -> f64 {
        let mut e: f64 = 0.0;
        for i in 0..D {
            let scale = atol + rtol * y0[i].abs().max(y1[i].abs());
            e = e.max(err[i].abs() / scale);
        }
        e
    }

    fn is_finite(&self) -> bool {
        self.iter().all(|v| v.is_finite())
    }

    #[inline]
    fn scaled(&self, a: f64) -> Self {
        self * a
    }
}

/// Which integrator, with its settings (config `filter.integrator`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "kebab-case", deny_unknown_fields)]
pub enum IntegratorConfig {
    /// Classic RK4 with `substeps` equal steps per interval.
    Rk4 {
        /// Steps per integration interval, 1..=10000.
        substeps: u32,
    },
    /// Adaptive Kutta–Merson with a per-component `atol + rtol·|z|` error norm.
    Merson {
        /// Absolute tolerance, > 0.
        atol: f64,
        /// Relative tolerance, ≥ 0.
        rtol: f64,
        /// Most steps (accepted + rejected) per interval before giving up, 1..=1e6.
        max_steps: u32,
    },
}

impl Default for IntegratorConfig {
    fn default() -> Self {
        IntegratorConfig::Rk4 { substeps: 2 }
    }
}

/// Why an integration interval failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum IntegrateError {
    /// A non-finite value appeared in the state or its derivative.
    #[error("non-finite value in the integrated state")]
    NonFinite,
    /// The adaptive step fell below the resolution of the time variable.
    #[error("step size underflow")]
    StepUnderflow,
    /// The step budget of one interval was used up.
    #[error("step budget exhausted")]
    TooManySteps,
}

/// Work counters, for benchmarks and the run summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct IntegratorStats {
    /// Accepted steps.
    pub accepted: u64,
    /// Rejected (adaptive) steps.
    pub rejected: u64,
    /// Right-hand-side evaluations.
    pub evaluations: u64,
}

/// An integrator with its state (the adaptive step carried over between intervals).
#[derive(Debug, Clone, Copy)]
pub struct Integrator {
    config: IntegratorConfig,
    h_last: f64,
    stats: IntegratorStats,
}

impl Integrator {
    /// A new integrator.
    pub fn new(config: IntegratorConfig) -> Self {
        Integrator { config, h_last: 0.0, stats: IntegratorStats::default() }
    }

    /// Its configuration.
    pub fn config(&self) -> IntegratorConfig {
        self.config
    }

    /// Work done so far.
    pub fn stats(&self) -> IntegratorStats {
        self.stats
    }

    /// Integrate y' = f(t, y) from (t0, y0) to t1 (t1 ≥ t0; t1 == t0 returns y0).
    pub fn integrate<S: OdeState>(
        &mut self,
        mut f: impl FnMut(f64, &S) -> S,
        t0: f64,
        y0: S,
        t1: f64,
    ) -> Result<S, IntegrateError> {
        if t1 <= t0 {
            return Ok(y0);
        }
        let y = match self.config {
            IntegratorConfig::Rk4 { substeps } => {
                let n = substeps.max(1);
                let h = (t1 - t0) / f64::from(n);
                let mut y = y0;
                for i in 0..n {
                    y = rk4_step(&mut f, t0 + h * f64::from(i), &y, h);
                }
                self.stats.accepted += u64::from(n);
                self.stats.evaluations += 4 * u64::from(n);
                y
            }
            IntegratorConfig::Merson { atol, rtol, max_steps } => {
                self.merson(&mut f, t0, y0, t1, atol, rtol, max_steps)?
            }
        };
        if y.is_finite() { Ok(y) } else { Err(IntegrateError::NonFinite) }
    }

    #[allow(clippy::too_many_arguments)]
    fn merson<S: OdeState>(
        &mut self,
        f: &mut impl FnMut(f64, &S) -> S,
        t0: f64,
        y0: S,
        t1: f64,
        atol: f64,
        rtol: f64,
        max_steps: u32,
    ) -> Result<S, IntegrateError> {
        let span = t1 - t0;
        if span <= 16.0 * f64::EPSILON * t1.abs().max(1.0) {
            // An interval at the resolution of t: one step, no control to speak of.
            self.stats.accepted += 1;
            self.stats.evaluations += 5;
            return Ok(merson_step(f, t0, &y0, span).0);
        }
        let mut h = if self.h_last > 0.0 { self.h_last.min(span) } else { span };
        let (mut t, mut y) = (t0, y0);
        let mut steps = 0u32;
        while t < t1 {
            if steps >= max_steps {
                return Err(IntegrateError::TooManySteps);
            }
            steps += 1;
            // Stretch a step that would leave a sliver of the interval (a round-off residue
            // would otherwise become a step of 1e-17 and an underflow).
            let last = t + 1.01 * h >= t1;
            let h_try = if last { t1 - t } else { h };
            if h_try <= f64::EPSILON * t1.abs().max(1.0) {
                return Err(IntegrateError::StepUnderflow);
            }
            let (y_new, err) = merson_step(f, t, &y, h_try);
            self.stats.evaluations += 5;
            let e = S::error_norm(&err, &y, &y_new, atol, rtol);
            if !e.is_finite() || !y_new.is_finite() {
                // Shrink hard; a NaN from a too-long step is often cured by a short one.
                self.stats.rejected += 1;
                h = h_try * 0.1;
                continue;
            }
            // Standard controller for a 4th-order method with a 3rd-order estimate.
            let factor = if e == 0.0 { 5.0 } else { (0.9 * e.powf(-0.25)).clamp(0.2, 5.0) };
            if e <= 1.0 {
                t = if last { t1 } else { t + h_try };
                y = y_new;
                self.stats.accepted += 1;
                // Remember the step the error allows, not the clipped last one.
                if !last || h_try >= h {
                    self.h_last = h_try * factor;
                }
                h = h_try * factor;
            } else {
                self.stats.rejected += 1;
                h = h_try * factor;
            }
        }
        Ok(y)
    }
}

/// One classic Runge–Kutta step.
#[inline]
pub fn rk4_step<S: OdeState>(f: &mut impl FnMut(f64, &S) -> S, t: f64, y: &S, h: f64) -> S {
    let k1 = f(t, y);
    let mut y2 = *y;
    y2.axpy(0.5 * h, &k1);
    let k2 = f(t + 0.5 * h, &y2);
    let mut y3 = *y;
    y3.axpy(0.5 * h, &k2);
    let k3 = f(t + 0.5 * h, &y3);
    let mut y4 = *y;
    y4.axpy(h, &k3);
    let k4 = f(t + h, &y4);
    let mut out = *y;
    out.axpy(h / 6.0, &k1);
    out.axpy(h / 3.0, &k2);
    out.axpy(h / 3.0, &k3);
    out.axpy(h / 6.0, &k4);
    out
}

/// One Kutta–Merson step: c = (0, 1/3, 1/3, 1/2, 1), b = (1/6, 0, 0, 2/3, 1/6).
/// Returns the 4th-order solution and Merson's error estimate h/30 (2k1 − 9k3 + 8k4 − k5)
/// (one fifth of the difference from the embedded 3rd-order solution).
#[inline]
pub fn merson_step<S: OdeState>(f: &mut impl FnMut(f64, &S) -> S, t: f64, y: &S, h: f64) -> (S, S) {
    let k1 = f(t, y);
    let mut y2 = *y;
    y2.axpy(h / 3.0, &k1);
    let k2 = f(t + h / 3.0, &y2);
    let mut y3 = *y;
    y3.axpy(h / 6.0, &k1);
    y3.axpy(h / 6.0, &k2);
    let k3 = f(t + h / 3.0, &y3);
    let mut y4 = *y;
    y4.axpy(h / 8.0, &k1);
    y4.axpy(3.0 * h / 8.0, &k3);
    let k4 = f(t + 0.5 * h, &y4);
    let mut y5 = *y;
    y5.axpy(h / 2.0, &k1);
    y5.axpy(-1.5 * h, &k3);
    y5.axpy(2.0 * h, &k4);
    let k5 = f(t + h, &y5);
    let mut out = *y;
    out.axpy(h / 6.0, &k1);
    out.axpy(2.0 * h / 3.0, &k4);
    out.axpy(h / 6.0, &k5);
    let mut err = k1.scaled(h / 15.0);
    err.axpy(-0.3 * h, &k3);
    err.axpy(8.0 * h / 30.0, &k4);
    err.axpy(-h / 30.0, &k5);
    (out, err)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    /// y'' = −y as a system: y = (cos t, −sin t) from (1, 0).
    fn oscillator(_t: f64, y: &Vector2<f64>) -> Vector2<f64> {
        Vector2::new(y[1], -y[0])
    }

    fn exact(t: f64) -> Vector2<f64> {
        Vector2::new(t.cos(), -t.sin())
    }

    #[test]
    fn rk4_converges_with_order_four() {
        let err = |n: u32| {
            let mut i = Integrator::new(IntegratorConfig::Rk4 { substeps: n });
            let y = i.integrate(oscillator, 0.0, Vector2::new(1.0, 0.0), 2.0).unwrap();
            (y - exact(2.0)).norm()
        };
        for n in [10, 20, 40] {
            let order = (err(n) / err(2 * n)).log2();
            assert!((order - 4.0).abs() < 0.15, "observed order {order} at n = {n}");
        }
    }

    #[test]
    fn merson_fixed_steps_converge_with_order_four() {
        let err = |n: u32| {
            let h = 2.0 / f64::from(n);
            let mut y = Vector2::new(1.0, 0.0);
            let mut f = oscillator;
            for k in 0..n {
                y = merson_step(&mut f, h * f64::from(k), &y, h).0;
            }
            (y - exact(2.0)).norm()
        };
        for n in [10, 20, 40] {
            let order = (err(n) / err(2 * n)).log2();
            assert!((order - 4.0).abs() < 0.3, "observed order {order} at n = {n}");
        }
    }

    #[test]
    fn merson_error_estimate_tracks_the_true_local_error() {
        // The estimate is of the local error's order: within a factor of 10 for a small step.
        let y0 = Vector2::new(1.0, 0.0);
        let h = 0.1;
        let (y1, est) = merson_step(&mut oscillator, 0.0, &y0, h);
        let true_err = (y1 - exact(h)).norm();
        let ratio = est.norm() / true_err;
        assert!((0.1..10.0).contains(&ratio), "estimate/true = {ratio}");
    }

    #[test]
    fn adaptive_merson_meets_its_tolerance_and_adapts() {
        let mut errors = Vec::new();
        for tol in [1e-4, 1e-7, 1e-10] {
            let mut i = Integrator::new(IntegratorConfig::Merson {
                atol: tol,
                rtol: tol,
                max_steps: 100_000,
            });
            let y = i.integrate(oscillator, 0.0, Vector2::new(1.0, 0.0), 10.0).unwrap();
            let e = (y - exact(10.0)).norm();
            // Global error of a locally controlled method over ~1.6 periods: a modest multiple
            // of the tolerance (the local errors add up over the steps).
            assert!(e < 500.0 * tol, "tol {tol}: error {e}");
            assert!(i.stats().accepted > 1);
            errors.push((e, i.stats().accepted));
        }
        // Tighter tolerance: smaller error, more steps.
        assert!(errors[0].0 > 100.0 * errors[2].0 && errors[2].1 > errors[0].1, "{errors:?}");
    }

    #[test]
    fn merson_refuses_a_blow_up() {
        // y' = y², y(0) = 1 blows up at t = 1.
        let mut i =
            Integrator::new(IntegratorConfig::Merson { atol: 1e-8, rtol: 1e-8, max_steps: 500 });
        let r = i.integrate(
            |_t, y: &SVector<f64, 1>| SVector::<f64, 1>::new(y[0] * y[0]),
            0.0,
            SVector::<f64, 1>::new(1.0),
            2.0,
        );
        assert!(r.is_err(), "{r:?}");
    }
}
