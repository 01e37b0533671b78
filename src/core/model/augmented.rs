//! Parameter estimation by state augmentation, paper Eqs. (18)–(19).
//!
//! z = (x, k_i…) with k' = 0: the augmented model is again a [`Model`], so the same filter
//! estimates states and any subset of the parameters a [`Parametric`] model exposes.

use nalgebra::{SMatrix, SVector};

use super::Model;

/// A model whose constant parameters can be read, replaced and differentiated by index.
pub trait Parametric<const NX: usize, const NU: usize>: Copy {
    /// Parameter names, in index order (as used in configs).
    const NAMES: &'static [&'static str];

    /// The value of parameter `i`.
    fn get(&self, i: usize) -> f64;

    /// Replace parameter `i`.
    fn set(&mut self, i: usize, v: f64);

    /// ∂f/∂k_i at (x, u).
    fn df_dparam(&self, x: &SVector<f64, NX>, u: &SVector<f64, NU>, i: usize) -> SVector<f64, NX>;

    /// The index of a parameter by name.
    fn index_of(name: &str) -> Option<usize> {
        Self::NAMES.iter().position(|n| *n == name)
    }
}

/// Most parameters a model may have estimated at once.
pub const MAX_ESTIMATED: usize = 8;

/// The base model `B` (NB states) augmented with NX − NB of its parameters as constant states.
#[derive(Debug, Clone, Copy)]
pub struct Augmented<B, const NB: usize, const NX: usize> {
    base: B,
    params: [usize; MAX_ESTIMATED],
}

/// A bad choice of estimated parameters.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AugmentError {
    /// The number of parameters does not match the filter's dimension.
    #[error("{given} parameters given, the augmented dimension needs {needed}")]
    Count {
        /// How many were named.
        given: usize,
        /// How many the dimension needs.
        needed: usize,
    },
    /// A parameter index is out of range or repeated.
    #[error("parameter index {0} is unknown or repeated")]
    Index(usize),
}

impl<B, const NB: usize, const NX: usize> Augmented<B, NB, NX> {
    /// Augment `base` with the parameters of the given indices, in that order.
    pub fn new<const NU: usize>(base: B, params: &[usize]) -> Result<Self, AugmentError>
    where
        B: Parametric<NB, NU>,
    {
        let needed = NX.saturating_sub(NB);
        if params.len() != needed || NX < NB || needed > MAX_ESTIMATED {
            return Err(AugmentError::Count { given: params.len(), needed });
        }
        let mut idx = [0; MAX_ESTIMATED];
        for (j, &p) in params.iter().enumerate() {
            if p >= B::NAMES.len() || params[..j].contains(&p) {
                return Err(AugmentError::Index(p));
            }
            idx[j] = p;
        }
        Ok(Augmented { base, params: idx })
    }

    /// The base model with its parameters as they were given.
    pub fn base(&self) -> &B {
        &self.base
    }

    /// The indices of the estimated parameters.
    pub fn params(&self) -> &[usize] {
        &self.params[..NX - NB]
    }

    /// The augmented vector z of a base state, with the parameters at the base model's values.
    pub fn augment<const NU: usize>(&self, x: &SVector<f64, NB>) -> SVector<f64, NX>
    where
        B: Parametric<NB, NU>,
    {
        let mut z = SVector::<f64, NX>::zeros();
        z.fixed_rows_mut::<NB>(0).copy_from(x);
        for (j, &p) in self.params().iter().enumerate() {
            z[NB + j] = self.base.get(p);
        }
        z
    }

    /// The base model with the estimated parameters taken from z, and the base state.
    fn split<const NU: usize>(&self, z: &SVector<f64, NX>) -> (B, SVector<f64, NB>)
    where
        B: Parametric<NB, NU>,
    {
        let mut m = self.base;
        for (j, &p) in self.params().iter().enumerate() {
            m.set(p, z[NB + j]);
        }
        (m, z.fixed_rows::<NB>(0).into_owned())
    }
}

impl<B, const NB: usize, const NX: usize, const NU: usize, const NY: usize> Model<NX, NU, NY>
    for Augmented<B, NB, NX>
where
    B: Model<NB, NU, NY> + Parametric<NB, NU>,
{
    fn drift(&self, z: &SVector<f64, NX>) -> SVector<f64, NX> {
        let (m, x) = self.split(z);
        let mut out = SVector::<f64, NX>::zeros();
        out.fixed_rows_mut::<NB>(0).copy_from(&m.drift(&x));
        out
    }

    fn input_matrix(&self, z: &SVector<f64, NX>) -> SMatrix<f64, NX, NU> {
        let (m, x) = self.split(z);
        let mut out = SMatrix::<f64, NX, NU>::zeros();
        out.fixed_rows_mut::<NB>(0).copy_from(&m.input_matrix(&x));
        out
    }

    fn jacobian(&self, z: &SVector<f64, NX>, u: &SVector<f64, NU>) -> SMatrix<f64, NX, NX> {
        let (m, x) = self.split(z);
        let mut j = SMatrix::<f64, NX, NX>::zeros();
        j.fixed_view_mut::<NB, NB>(0, 0).copy_from(&m.jacobian(&x, u));
        for (c, &p) in self.params().iter().enumerate() {
            j.fixed_view_mut::<NB, 1>(0, NB + c).copy_from(&m.df_dparam(&x, u, p));
        }
        j
    }

    fn f_and_jacobian(
        &self,
        z: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
    ) -> (SVector<f64, NX>, SMatrix<f64, NX, NX>) {
        // One split for both (the filter asks for them at every stage of every step); the
        // figures are those of `f` and `jacobian`: the parameters' rows of f are zero.
        let (m, x) = self.split(z);
        let mut f = SVector::<f64, NX>::zeros();
        f.fixed_rows_mut::<NB>(0).copy_from(&m.f(&x, u));
        let mut j = SMatrix::<f64, NX, NX>::zeros();
        j.fixed_view_mut::<NB, NB>(0, 0).copy_from(&m.jacobian(&x, u));
        for (c, &p) in self.params().iter().enumerate() {
            j.fixed_view_mut::<NB, 1>(0, NB + c).copy_from(&m.df_dparam(&x, u, p));
        }
        (f, j)
    }

    fn h(&self, z: &SVector<f64, NX>) -> SVector<f64, NY> {
        let (m, x) = self.split(z);
        m.h(&x)
    }

    fn h_x(&self, z: &SVector<f64, NX>) -> SMatrix<f64, NY, NX> {
        let (m, x) = self.split(z);
        let mut out = SMatrix::<f64, NY, NX>::zeros();
        out.fixed_view_mut::<NY, NB>(0, 0).copy_from(&m.h_x(&x));
        out
    }

    fn h_xx_weighted(&self, z: &SVector<f64, NX>, w: &SVector<f64, NY>) -> SMatrix<f64, NX, NX> {
        let (m, x) = self.split(z);
        let mut out = SMatrix::<f64, NX, NX>::zeros();
        out.fixed_view_mut::<NB, NB>(0, 0).copy_from(&m.h_xx_weighted(&x, w));
        out
    }

    fn state_from_measurement(
        &self,
        y: &SVector<f64, NY>,
        prior: &SVector<f64, NX>,
    ) -> SVector<f64, NX> {
        let (m, x) = self.split(prior);
        let mut out = *prior;
        out.fixed_rows_mut::<NB>(0).copy_from(&m.state_from_measurement(y, &x));
        out
    }

    fn seconds_per_time_unit(&self) -> f64 {
        self.base.seconds_per_time_unit()
    }

    fn in_domain(&self, z: &SVector<f64, NX>) -> bool {
        let (m, x) = self.split(z);
        m.in_domain(&x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::model::cstr::{CstrPhysical, param};
    use crate::core::model::numeric_jacobian;

    #[test]
    fn augmented_jacobian_matches_finite_differences() {
        let base = CstrPhysical::default().groups();
        let a = Augmented::<_, 2, 5>::new(base, &[param::K, param::THETA, param::E0]).unwrap();
        let mut z = a.augment(&SVector::<f64, 2>::new(0.03, -0.05));
        z[2] = 0.3;
        let u = SVector::<f64, 1>::new(2.0);
        let an = Model::<5, 1, 1>::jacobian(&a, &z, &u);
        let fd = numeric_jacobian::<5, 1, 1>(&a, &z, &u);
        assert!((an - fd).norm() <= 1e-5 * (1.0 + an.norm()), "{an} vs {fd}");
        // Parameters are constant: their rows of f are zero.
        let f = Model::<5, 1, 1>::f(&a, &z, &u);
        assert_eq!([f[2], f[3], f[4]], [0.0; 3]);
    }

    #[test]
    fn f_and_jacobian_together_are_f_and_jacobian_bit_for_bit() {
        // The filter's right-hand side uses the one-split form: it must not move a figure.
        let base = CstrPhysical::default().groups();
        let a3 = Augmented::<_, 2, 3>::new(base, &[param::K]).unwrap();
        let a5 = Augmented::<_, 2, 5>::new(base, &[param::L, param::THETA, param::E0]).unwrap();
        for (x1, x2, u) in [(0.03, -0.05, 2.0), (-0.2, 0.4, 0.0), (0.5, -0.3, -1.5)] {
            let u = SVector::<f64, 1>::new(u);
            let mut z = a3.augment(&SVector::<f64, 2>::new(x1, x2));
            z[2] = 0.3;
            let (f, j) = Model::<3, 1, 1>::f_and_jacobian(&a3, &z, &u);
            assert_eq!(f.map(f64::to_bits), Model::<3, 1, 1>::f(&a3, &z, &u).map(f64::to_bits));
            assert_eq!(j.map(f64::to_bits), a3.jacobian(&z, &u).map(f64::to_bits));
            let z = a5.augment(&SVector::<f64, 2>::new(x1, x2));
            let (f, j) = Model::<5, 1, 1>::f_and_jacobian(&a5, &z, &u);
            assert_eq!(f.map(f64::to_bits), Model::<5, 1, 1>::f(&a5, &z, &u).map(f64::to_bits));
            assert_eq!(j.map(f64::to_bits), a5.jacobian(&z, &u).map(f64::to_bits));
        }
    }

    #[test]
    fn bad_parameter_choices_are_refused() {
        let base = CstrPhysical::default().groups();
        assert_eq!(
            Augmented::<_, 2, 3>::new(base, &[]).unwrap_err(),
            AugmentError::Count { given: 0, needed: 1 }
        );
        assert_eq!(Augmented::<_, 2, 4>::new(base, &[0, 0]).unwrap_err(), AugmentError::Index(0));
        assert_eq!(Augmented::<_, 2, 3>::new(base, &[9]).unwrap_err(), AugmentError::Index(9));
    }
}
