//! A cascade of `TANKS` CSTRs in series with only the temperature of the last one measured:
//! a model with many unmeasured states, for measuring how the filter's cost grows with n (the
//! paper's n(n+3)/2 equations: 65 at n = 10).
//!
//! Every tank is the reactor of [`Cstr`] (same volume, flow, kinetics, coolant and the same
//! dimensionless groups); tank i is fed by the outlet of tank i − 1, tank 1 by the feed
//! (c0, T0). Paper Eqs. (27)–(28) for tank i, with its inflow (c_{i−1}, T_{i−1}) in place of
//! the feed:
//!
//! ```text
//! dc_i/dt = (q/V)(c_{i−1} − c_i) − K c_i exp(−E_A/T_i)
//! dT_i/dt = (q/V)(T_{i−1} − T_i) + J K c_i exp(−E_A/T_i) − (U A_R/(ρ Cp V))(T_i − Tc)
//! ```
//!
//! With the scalings of Eqs. (30)–(31) (x1 = (c − c^d)/c0, x2 = (T − T^d)/T0, τ = q t/V,
//! u = U/U^d), c_{i−1}/c0 = x1_{i−1} + φ and T_{i−1}/T0 = x2_{i−1} + ψ, so
//!
//! ```text
//! dx1_i/dτ = a_i − x1_i − φ − (x1_i + φ) r_i
//! dx2_i/dτ = b_i − x2_i − ψ − L (x1_i + φ) r_i − k (x2_i + ψ − ψc) u
//! r_i = exp(θ − E0/(x2_i + ψ))
//! (a_1, b_1) = (1, 1)                       the feed
//! (a_i, b_i) = (x1_{i−1} + φ, x2_{i−1} + ψ)  the outlet of tank i − 1, for i > 1
//! ```
//!
//! which for one tank is Eqs. (30)–(31) term for term (the tests check that `Cascade<1, 2>` is
//! [`Cstr`] to the bit). The x-origin is the desired state of a single tank in every tank, so
//! the operating point of the downstream tanks is not x = 0: see [`Cascade::steady_state`].
//!
//! Input: one shared coolant, u = U/U^d the same in every tank (NU = 1, the input of the
//! single CSTR), so S(x) is the single column
//! (0, −k(x2_1 + ψ − ψc), …, 0, −k(x2_N + ψ − ψc)).
//!
//! State order (x1_1, x2_1, …, x1_N, x2_N), NX = 2N (in the code tanks are counted from 0:
//! the states of tank i are `x[2 i]`, `x[2 i + 1]`); measurement y = x2_N (NY = 1). The
//! Jacobian is block lower bidiagonal: each tank's 2×2 block of [`Cstr`] on the diagonal and
//! the identity (the inflow) below it. Nothing here allocates on the per-sample path.

use nalgebra::{SMatrix, SVector};

use super::Model;
use super::cstr::Cstr;

/// A cascade that cannot be built, or has no steady state where one was looked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CascadeError {
    /// The state dimension is not two per tank (or there is no tank).
    #[error("a cascade of {tanks} tanks needs {} states, not {nx}", 2 * tanks)]
    Dimension {
        /// TANKS.
        tanks: usize,
        /// NX.
        nx: usize,
    },
    /// No steady temperature of this tank (counted from 0) with T/T0 in 0.5..3.
    #[error("no steady state of tank {0} with T/T0 in 0.5..3")]
    NoSteadyState(usize),
}

/// `TANKS` identical CSTRs in series (module doc); `NX` must be `2 * TANKS`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cascade<const TANKS: usize, const NX: usize> {
    tank: Cstr,
}

impl<const TANKS: usize, const NX: usize> Cascade<TANKS, NX> {
    /// A cascade of `TANKS` copies of `tank`. The dimensions are checked here because
    /// `NX = 2 * TANKS` cannot be written as a const-generic bound on stable Rust.
    pub fn new(tank: Cstr) -> Result<Self, CascadeError> {
        if TANKS == 0 || NX != 2 * TANKS {
            return Err(CascadeError::Dimension { tanks: TANKS, nx: NX });
        }
        Ok(Cascade { tank })
    }

    /// The model of one tank.
    pub fn tank(&self) -> &Cstr {
        &self.tank
    }

    /// exp(θ − E0/(x2 + ψ)), written as in [`Cstr`] so one tank matches it to the bit.
    #[inline]
    fn rate(&self, x2: f64) -> f64 {
        (self.tank.theta - self.tank.e0 / (x2 + self.tank.psi)).exp()
    }

    /// (a_i, b_i): the inflow of tank `i` as c/c0 and T/T0.
    #[inline]
    fn inflow(&self, x: &SVector<f64, NX>, i: usize) -> (f64, f64) {
        if i == 0 {
            (1.0, 1.0)
        } else {
            (x[2 * i - 2] + self.tank.phi, x[2 * i - 1] + self.tank.psi)
        }
    }

    /// The steady state at a constant input `u`, tank by tank from the feed.
    ///
    /// With its inflow (a, b) fixed, a tank is at rest when x1 + φ = a/(1 + r) and
    /// g(T/T0) = b − T/T0 − L a r/(1 + r) − k u (T/T0 − ψc) = 0. Of the roots of g in
    /// 0.5 < T/T0 < 3 the hottest is taken: for the first tank at u = 1 that is the desired
    /// state x = 0 of the paper (the upper stable state; where that state does not exist, at
    /// u = 3 say, the lower one), and downstream it continues the same branch. Stability is
    /// not checked here; the tests check it at u = 0.5, 1 and 3 for up to 10 tanks. The roots
    /// are bracketed on a fine grid and refined by bisection to the resolution of f64.
    pub fn steady_state(&self, u: f64) -> Result<SVector<f64, NX>, CascadeError> {
        let m = &self.tank;
        let mut x = SVector::<f64, NX>::zeros();
        let (mut a, mut b) = (1.0, 1.0);
        for i in 0..TANKS {
            let g = |tt: f64| {
                let r = (m.theta - m.e0 / tt).exp();
                b - tt - m.l * a * r / (1.0 + r) - m.k * (tt - m.psi_c) * u
            };
            let tt = hottest_root(g).ok_or(CascadeError::NoSteadyState(i))?;
            let r = (m.theta - m.e0 / tt).exp();
            x[2 * i] = a / (1.0 + r) - m.phi;
            x[2 * i + 1] = tt - m.psi;
            (a, b) = (x[2 * i] + m.phi, x[2 * i + 1] + m.psi);
        }
        Ok(x)
    }
}

/// The largest root of `g` on 0.5..3, scanning down from 3 on a grid of 25 000 cells.
fn hottest_root(g: impl Fn(f64) -> f64) -> Option<f64> {
    let (lo, hi, n) = (0.5, 3.0, 25_000);
    let step = (hi - lo) / f64::from(n);
    let mut b = hi;
    let mut gb = g(b);
    for i in (0..n).rev() {
        let a = lo + step * f64::from(i);
        let ga = g(a);
        if gb == 0.0 {
            return Some(b);
        }
        if ga.signum() != gb.signum() {
            let (mut l, mut r, gl) = (a, b, ga);
            for _ in 0..100 {
                let mid = 0.5 * (l + r);
                if mid <= l || mid >= r {
                    break;
                }
                if g(mid).signum() == gl.signum() {
                    l = mid;
                } else {
                    r = mid;
                }
            }
            return Some(0.5 * (l + r));
        }
        b = a;
        gb = ga;
    }
    None
}

impl<const TANKS: usize, const NX: usize> Model<NX, 1, 1> for Cascade<TANKS, NX> {
    fn drift(&self, x: &SVector<f64, NX>) -> SVector<f64, NX> {
        let m = &self.tank;
        let mut w = SVector::<f64, NX>::zeros();
        for i in 0..TANKS {
            let (a, b) = self.inflow(x, i);
            let (x1, x2) = (x[2 * i], x[2 * i + 1]);
            let r = self.rate(x2);
            let c = x1 + m.phi;
            w[2 * i] = a - x1 - m.phi - c * r;
            w[2 * i + 1] = b - x2 - m.psi - m.l * c * r;
        }
        w
    }

    fn input_matrix(&self, x: &SVector<f64, NX>) -> SMatrix<f64, NX, 1> {
        let m = &self.tank;
        let mut s = SMatrix::<f64, NX, 1>::zeros();
        for i in 0..TANKS {
            s[2 * i + 1] = -m.k * (x[2 * i + 1] + m.psi - m.psi_c);
        }
        s
    }

    fn jacobian(&self, x: &SVector<f64, NX>, u: &SVector<f64, 1>) -> SMatrix<f64, NX, NX> {
        let m = &self.tank;
        let mut j = SMatrix::<f64, NX, NX>::zeros();
        for i in 0..TANKS {
            let (r1, r2) = (2 * i, 2 * i + 1);
            let tt = x[r2] + m.psi;
            let r = self.rate(x[r2]);
            let c = x[r1] + m.phi;
            let dr = r * m.e0 / (tt * tt); // ∂r/∂x2
            j[(r1, r1)] = -1.0 - r;
            j[(r1, r2)] = -c * dr;
            j[(r2, r1)] = -m.l * r;
            j[(r2, r2)] = -1.0 - m.l * c * dr - m.k * u[0];
            if i > 0 {
                // The inflow from tank i − 1.
                j[(r1, r1 - 2)] = 1.0;
                j[(r2, r2 - 2)] = 1.0;
            }
        }
        j
    }

    fn h(&self, x: &SVector<f64, NX>) -> SVector<f64, 1> {
        SVector::<f64, 1>::new(x[NX - 1])
    }

    fn h_x(&self, _x: &SVector<f64, NX>) -> SMatrix<f64, 1, NX> {
        let mut hx = SMatrix::<f64, 1, NX>::zeros();
        hx[NX - 1] = 1.0;
        hx
    }

    fn state_from_measurement(
        &self,
        y: &SVector<f64, 1>,
        prior: &SVector<f64, NX>,
    ) -> SVector<f64, NX> {
        let mut x = *prior;
        x[NX - 1] = y[0];
        x
    }

    fn seconds_per_time_unit(&self) -> f64 {
        self.tank.scales.residence_time_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::cstr::CstrPhysical;
    use crate::core::model::numeric_jacobian;
    use nalgebra::Vector2;

    fn cstr() -> Cstr {
        CstrPhysical::default().groups()
    }

    fn cascade<const T: usize, const N: usize>() -> Cascade<T, N> {
        Cascade::<T, N>::new(cstr()).unwrap()
    }

    /// A deterministic point near the steady state: every component moved by up to ±`size`.
    fn perturbed<const N: usize>(x: &SVector<f64, N>, size: f64, seed: f64) -> SVector<f64, N> {
        SVector::<f64, N>::from_fn(|i, _| x[i] + size * (seed * (i as f64 + 1.0)).sin())
    }

    #[test]
    fn one_tank_is_the_cstr_to_the_bit() {
        let m = cstr();
        let c = cascade::<1, 2>();
        for (x, u) in [([0.0, 0.0], 1.0), ([0.030668, -0.057143], 3.0), ([0.5, -0.3], 0.0)] {
            let x = Vector2::new(x[0], x[1]);
            let u = SVector::<f64, 1>::new(u);
            assert_eq!(c.drift(&x), m.drift(&x));
            assert_eq!(c.input_matrix(&x), m.input_matrix(&x));
            assert_eq!(c.f(&x, &u), m.f(&x, &u));
            assert_eq!(c.jacobian(&x, &u), m.jacobian(&x, &u));
            assert_eq!(c.h(&x), m.h(&x));
            assert_eq!(c.h_x(&x), m.h_x(&x));
            let y = SVector::<f64, 1>::new(0.01);
            assert_eq!(c.state_from_measurement(&y, &x), m.state_from_measurement(&y, &x));
        }
        assert_eq!(c.seconds_per_time_unit(), m.seconds_per_time_unit());
        // And its steady state at u = 1 is the desired state of the paper.
        let ss = c.steady_state(1.0).unwrap();
        let want = m.steady_states(1.0)[2];
        assert!((ss - want).norm() < 1e-12, "{ss} vs {want}");
    }

    #[test]
    fn the_first_tank_does_not_see_the_ones_downstream() {
        let m = cstr();
        let c = cascade::<3, 6>();
        let x = perturbed(&c.steady_state(1.0).unwrap(), 0.02, 0.7);
        let u = SVector::<f64, 1>::new(1.3);
        let x0 = Vector2::new(x[0], x[1]);
        let f = c.f(&x, &u);
        assert_eq!(Vector2::new(f[0], f[1]), m.f(&x0, &u));
    }

    #[test]
    fn tank_equations_match_the_physical_balances() {
        // Paper Eqs. (27)–(28) in CGS for tank 2 of 3, fed by tank 1, against the dimensionless
        // model times the scales: dx1/dτ = (V/q) (dc/dt)/c0, dx2/dτ = (V/q) (dT/dt)/T0.
        let p = CstrPhysical::default();
        let m = p.groups();
        let c = cascade::<3, 6>();
        let x = perturbed(&c.steady_state(1.0).unwrap(), 0.01, 1.9);
        let u = 1.7;
        let f = c.f(&x, &SVector::<f64, 1>::new(u));
        let qv = 1.0 / p.residence_time_s;
        // U A_R/(ρ Cp V) = u (U^d A_R/(ρ Cp q)) (q/V).
        let heat = u * p.heat_removal_group * qv;
        for i in 1..3 {
            let (c_in, t_in) = (m.concentration(x[2 * i - 2]), m.temperature(x[2 * i - 1]));
            let (ci, ti) = (m.concentration(x[2 * i]), m.temperature(x[2 * i + 1]));
            let rate = p.frequency_factor_per_s * ci * (-p.activation_temperature_k / ti).exp();
            let dc = qv * (c_in - ci) - rate;
            let dt = qv * (t_in - ti) + p.adiabatic_heat_k_cm3_mol * rate
                - heat * (ti - p.coolant_temperature_k);
            let want = [dc / (qv * p.feed_concentration_mol_cm3), dt / (qv * p.feed_temperature_k)];
            for (g, w) in [f[2 * i], f[2 * i + 1]].iter().zip(want) {
                assert!((g - w).abs() <= 1e-9 * (1.0 + w.abs()), "tank {i}: {g} vs {w}");
            }
        }
    }

    fn check_jacobian<const T: usize, const N: usize>() {
        let c = cascade::<T, N>();
        let ss = c.steady_state(1.0).unwrap();
        for (size, seed, u) in [(0.0, 0.0, 1.0), (0.01, 0.37, 2.5), (0.03, 1.3, 0.0)] {
            let x = perturbed(&ss, size, seed);
            let u = SVector::<f64, 1>::new(u);
            let a = c.jacobian(&x, &u);
            let n = numeric_jacobian(&c, &x, &u);
            assert!((a - n).norm() <= 1e-6 * (1.0 + a.norm()), "{T} tanks at {x}: {a} vs {n}");
        }
    }

    #[test]
    fn jacobian_matches_finite_differences_for_2_3_5_10_tanks() {
        check_jacobian::<2, 4>();
        check_jacobian::<3, 6>();
        check_jacobian::<5, 10>();
        check_jacobian::<10, 20>();
    }

    fn check_steady_state<const T: usize, const N: usize>() {
        let c = cascade::<T, N>();
        for u in [0.5, 1.0, 3.0] {
            let ss = c.steady_state(u).unwrap();
            let us = SVector::<f64, 1>::new(u);
            let f = c.f(&ss, &us);
            assert!(f.norm() < 1e-12, "{T} tanks, u = {u}: residual {f}");
            // Block triangular: the eigenvalues are those of the tanks' 2×2 blocks.
            let j = c.jacobian(&ss, &us);
            for i in 0..T {
                let ev = j.fixed_view::<2, 2>(2 * i, 2 * i).into_owned().complex_eigenvalues();
                assert!(ev.iter().all(|e| e.re < 0.0), "tank {i} at u = {u} unstable: {ev}");
            }
        }
        // At u = 1 the first tank is at the desired state, and the tanks downstream, fed with
        // the little reactant left, cool toward the coolant temperature.
        let ss = c.steady_state(1.0).unwrap();
        assert!(ss.fixed_rows::<2>(0).norm() < 1e-4, "{ss}");
        for i in 1..T {
            assert!(ss[2 * i + 1] < ss[2 * i - 1], "tank {i} not cooler: {ss}");
            assert!(ss[2 * i + 1] + c.tank().psi > c.tank().psi_c, "below the coolant: {ss}");
        }
    }

    #[test]
    fn steady_state_has_zero_residual_and_is_stable() {
        check_steady_state::<1, 2>();
        check_steady_state::<2, 4>();
        check_steady_state::<3, 6>();
        check_steady_state::<5, 10>();
        check_steady_state::<10, 20>();
    }

    #[test]
    fn only_the_last_temperature_is_measured() {
        let c = cascade::<3, 6>();
        let x = perturbed(&SVector::<f64, 6>::zeros(), 0.1, 0.9);
        assert_eq!(c.h(&x)[0], x[5]);
        let mut want = SMatrix::<f64, 1, 6>::zeros();
        want[5] = 1.0;
        assert_eq!(c.h_x(&x), want);
        let y = SVector::<f64, 1>::new(0.25);
        let mut z = x;
        z[5] = 0.25;
        assert_eq!(c.state_from_measurement(&y, &x), z);
    }

    #[test]
    fn a_wrong_dimension_is_refused() {
        assert_eq!(
            Cascade::<2, 5>::new(cstr()).unwrap_err(),
            CascadeError::Dimension { tanks: 2, nx: 5 }
        );
        assert_eq!(
            Cascade::<0, 0>::new(cstr()).unwrap_err(),
            CascadeError::Dimension { tanks: 0, nx: 0 }
        );
        assert!(Cascade::<10, 20>::new(cstr()).is_ok());
    }
}
