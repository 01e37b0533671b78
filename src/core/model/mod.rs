//! The process model seen by the filter, the controller and the plant simulator.
//!
//! One trait, generic over the dimensions through const generics so every vector and matrix
//! is a fixed-size nalgebra type and nothing is allocated on the per-sample path:
//! `NX` states (the estimated vector `z` of paper Eq. (19), parameters included when they are
//! estimated), `NU` inputs and `NY` measured outputs.
//!
//! Time inside a model is the model's own (dimensionless for the CSTR: τ = q t / V);
//! [`Model::seconds_per_time_unit`] converts plant seconds.

pub mod augmented;
pub mod cascade;
pub mod cstr;
pub mod ignition;

use nalgebra::{SMatrix, SVector};

/// A control-affine model (paper Eq. 23), ẋ = w(x) + S(x) u, observed through y = h(x) + η.
pub trait Model<const NX: usize, const NU: usize, const NY: usize> {
    /// w(x): the drift of Eq. (23).
    fn drift(&self, x: &SVector<f64, NX>) -> SVector<f64, NX>;

    /// S(x): the input matrix of Eq. (23).
    fn input_matrix(&self, x: &SVector<f64, NX>) -> SMatrix<f64, NX, NU>;

    /// f(x, u) = w(x) + S(x) u (paper Eq. 1).
    fn f(&self, x: &SVector<f64, NX>, u: &SVector<f64, NU>) -> SVector<f64, NX> {
        self.drift(x) + self.input_matrix(x) * u
    }

    /// f_x = ∂f/∂x at (x, u), analytic.
    fn jacobian(&self, x: &SVector<f64, NX>, u: &SVector<f64, NU>) -> SMatrix<f64, NX, NX>;

    /// f and f_x together, as the filter's right-hand side wants them: a model whose two
    /// share work (the augmented one's split) does it once.
    fn f_and_jacobian(
        &self,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
    ) -> (SVector<f64, NX>, SMatrix<f64, NX, NX>) {
        (self.f(x, u), self.jacobian(x, u))
    }

    /// h(x): the noise-free measurement (paper Eq. 2).
    fn h(&self, x: &SVector<f64, NX>) -> SVector<f64, NY>;

    /// h_x = ∂h/∂x.
    fn h_x(&self, x: &SVector<f64, NX>) -> SMatrix<f64, NY, NX>;

    /// Σ_j w_j ∇²h_j(x), the second-order part of `[h_xᵀ M (y − h)]_x` in paper Eq. (17).
    /// Zero for a linear measurement (the default).
    fn h_xx_weighted(&self, _x: &SVector<f64, NX>, _w: &SVector<f64, NY>) -> SMatrix<f64, NX, NX> {
        SMatrix::zeros()
    }

    /// The state the unfiltered controller acts on: `prior` with the measured components
    /// replaced by the measurement itself (the paper's "unfiltered response").
    fn state_from_measurement(
        &self,
        y: &SVector<f64, NY>,
        prior: &SVector<f64, NX>,
    ) -> SVector<f64, NX>;

    /// Plant seconds per unit of model time.
    fn seconds_per_time_unit(&self) -> f64;

    /// Whether x lies where the model means something (a filter whose estimate leaves it
    /// has diverged, whatever its P says). Everywhere, by default.
    fn in_domain(&self, _x: &SVector<f64, NX>) -> bool {
        true
    }
}

/// Finite-difference Jacobian (central differences), for checking analytic ones in tests.
pub fn numeric_jacobian<const NX: usize, const NU: usize, const NY: usize>(
    model: &impl Model<NX, NU, NY>,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
) -> SMatrix<f64, NX, NX> {
    let mut j = SMatrix::<f64, NX, NX>::zeros();
    for c in 0..NX {
        let h = 1e-6 * x[c].abs().max(1e-3);
        let mut xp = *x;
        let mut xm = *x;
        xp[c] += h;
        xm[c] -= h;
        let col = (model.f(&xp, u) - model.f(&xm, u)) / (2.0 * h);
        j.set_column(c, &col);
    }
    j
}
