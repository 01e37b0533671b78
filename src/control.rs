//! The instantaneous-optimal controller of paper Eqs. (20)–(26).
//!
//! For ẋ = w(x) + S(x) u the rate of change of F = (x̂ − x^d)ᵀ Q (x̂ − x^d) is
//! Ḟ = βᵀ u + γ with β = 2 S(x̂)ᵀ Q (x̂ − x^d) (Eq. 25), so Ḟ is least with u_i at its upper
//! bound where β_i < 0 and at its lower bound where β_i > 0 (Eq. 26); on a singular interval,
//! |β_i| ≤ ε, u_i takes its final desired value. The CSTR case (Eqs. 34–35,
//! β = −2 k (x̂2 + ψ − ψc) q2 x̂2) is this law applied to [`crate::model::cstr::Cstr`].

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

use crate::model::Model;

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
    use crate::model::cstr::CstrPhysical;
    use nalgebra::{Vector1, Vector2};

    fn law() -> BangBang<2, 1> {
        BangBang {
            q: Vector2::new(1.0, 1.0),
            x_desired: Vector2::zeros(),
            lower: Vector1::new(0.0),
            upper: Vector1::new(3.0),
            u_desired: Vector1::new(1.0),
            singular_epsilon: 0.0,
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
        };
        let (beta, u) = c.compute(&Two, &Vector2::new(0.5, 0.5));
        assert_eq!(beta, Vector2::new(1.0, -2.0));
        assert_eq!(u, Vector2::new(-1.0, 2.0));
    }
}
