//! The CSTR filter at the dimension a configuration asks for.
//!
//! The filter is generic over its dimension at compile time; which parameters are estimated
//! is a run-time choice, so this enum holds one instance per supported n (2 to 5: the state
//! plus up to three parameters) and presents a dimension-free interface in physical terms.

use nalgebra::{SMatrix, SVector, Vector1, Vector2};

use crate::config::{FieldError, FilterSpec, InitialEstimate, P0Spec, Validator};
use crate::filter::{Filter, FilterError, FilterSettings, FilterState, InputProfile};
use crate::model::augmented::{Augmented, Parametric};
use crate::model::cstr::Cstr;

/// Largest augmented dimension supported.
pub const MAX_N: usize = 5;

/// The filter and its prior, at one dimension.
#[derive(Debug, Clone)]
struct Inner<Mdl, const N: usize> {
    filter: Filter<Mdl, N, 1, 1>,
    x0: SVector<f64, N>,
    p0: SMatrix<f64, N, N>,
    /// Plant seconds per unit of model time (the residence time).
    tau_s: f64,
}

/// A CSTR estimator with 0 to 3 estimated parameters.
#[derive(Debug, Clone)]
pub enum Estimator {
    /// n = 2: c and T.
    N2(Box<Inner2>),
    /// n = 3: one parameter.
    N3(Box<Inner3>),
    /// n = 4: two parameters.
    N4(Box<Inner4>),
    /// n = 5: three parameters.
    N5(Box<Inner5>),
}

#[doc(hidden)]
#[derive(Debug, Clone)]
pub struct Inner2(Inner<Cstr, 2>);
#[doc(hidden)]
#[derive(Debug, Clone)]
pub struct Inner3(Inner<Augmented<Cstr, 2, 3>, 3>);
#[doc(hidden)]
#[derive(Debug, Clone)]
pub struct Inner4(Inner<Augmented<Cstr, 2, 4>, 4>);
#[doc(hidden)]
#[derive(Debug, Clone)]
pub struct Inner5(Inner<Augmented<Cstr, 2, 5>, 5>);

macro_rules! each {
    ($self:expr, $i:ident => $body:expr) => {
        match $self {
            Estimator::N2(b) => {
                let $i = &b.0;
                $body
            }
            Estimator::N3(b) => {
                let $i = &b.0;
                $body
            }
            Estimator::N4(b) => {
                let $i = &b.0;
                $body
            }
            Estimator::N5(b) => {
                let $i = &b.0;
                $body
            }
        }
    };
    (mut $self:expr, $i:ident => $body:expr) => {
        match $self {
            Estimator::N2(b) => {
                let $i = &mut b.0;
                $body
            }
            Estimator::N3(b) => {
                let $i = &mut b.0;
                $body
            }
            Estimator::N4(b) => {
                let $i = &mut b.0;
                $body
            }
            Estimator::N5(b) => {
                let $i = &mut b.0;
                $body
            }
        }
    };
}

/// A snapshot of the estimate in physical terms, fixed-size (nothing allocated).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// x̂ (dimensionless c and T).
    pub x: [f64; 2],
    /// Estimated parameters, in the order configured; `n_params` are valid.
    pub params: [f64; 3],
    /// How many parameters are estimated.
    pub n_params: usize,
    /// The diagonal of P; the first 2 + n_params are valid.
    pub p_diag: [f64; MAX_N],
}

fn settings<const N: usize>(
    spec: &FilterSpec,
    tau_s: f64,
    sample_period_s: f64,
) -> FilterSettings<N, 1> {
    let dt = sample_period_s / tau_s;
    let mut q = SMatrix::<f64, N, N>::zeros();
    for (i, v) in spec.process_noise.iter().enumerate().take(N) {
        q[(i, i)] = *v;
    }
    FilterSettings {
        form: spec.form,
        m: SMatrix::<f64, 1, 1>::new(spec.m),
        r: SMatrix::<f64, 1, 1>::new(spec.r.unwrap_or(1.0 / (spec.m * dt))),
        process_noise: q,
        integrator: spec.integrator,
        sample_period: dt,
        max_step: spec.max_step_s / tau_s,
        max_gap: spec.max_gap_s / tau_s,
        p_floor: spec.p_floor,
    }
}

fn p0_matrix<const N: usize>(p0: &P0Spec) -> SMatrix<f64, N, N> {
    match p0 {
        P0Spec::All(v) => SMatrix::repeat(*v),
        P0Spec::Matrix(rows) => SMatrix::from_fn(|i, j| rows[i][j]),
    }
}

impl Estimator {
    /// Build from a validated spec. `model` is the filter's model of the plant (with the
    /// nominal parameters); `true_x0` is used for `initial_state: "true"`.
    pub fn new(
        spec: &FilterSpec,
        model: Cstr,
        true_x0: Vector2<f64>,
        sample_period_s: f64,
    ) -> Result<Estimator, Vec<FieldError>> {
        let mut v = Validator::default();
        spec.validate(&mut v, "filter.", true);
        if !v.errors.is_empty() {
            return Err(v.errors);
        }
        let x0 = match &spec.initial_state {
            InitialEstimate::Named(s) if s == "true" => true_x0,
            InitialEstimate::Named(_) => Vector2::zeros(),
            InitialEstimate::State(crate::config::InitialState {
                concentration_mol_cm3,
                temperature_k,
            }) => model.to_state(*concentration_mol_cm3, *temperature_k),
        };
        let idx: Vec<usize> =
            spec.estimate.iter().filter_map(|n| <Cstr as Parametric<2, 1>>::index_of(n)).collect();
        let mut base = model;
        for (name, v) in &spec.initial_parameters {
            if let Some(i) = <Cstr as Parametric<2, 1>>::index_of(name) {
                base.set(i, *v);
            }
        }
        let tau = model.scales.residence_time_s;
        fn aug_err(e: crate::model::augmented::AugmentError) -> Vec<FieldError> {
            vec![FieldError {
                field: "filter.estimate".into(),
                value: e.to_string(),
                allowed: "up to 3 of k, theta, e0, l".into(),
            }]
        }
        macro_rules! build {
            ($n:literal, $variant:ident, $inner:ident) => {{
                let a = Augmented::<Cstr, 2, $n>::new(base, &idx).map_err(aug_err)?;
                let z0 = a.augment(&x0);
                let p0 = p0_matrix::<$n>(&spec.p0);
                let filter =
                    Filter::new(a, settings::<$n>(spec, tau, sample_period_s), 0.0, z0, p0);
                Estimator::$variant(Box::new($inner(Inner { filter, x0: z0, p0, tau_s: tau })))
            }};
        }
        Ok(match idx.len() {
            0 => {
                let p0 = p0_matrix::<2>(&spec.p0);
                let filter =
                    Filter::new(model, settings::<2>(spec, tau, sample_period_s), 0.0, x0, p0);
                Estimator::N2(Box::new(Inner2(Inner { filter, x0, p0, tau_s: tau })))
            }
            1 => build!(3, N3, Inner3),
            2 => build!(4, N4, Inner4),
            _ => build!(5, N5, Inner5),
        })
    }

    /// The augmented dimension n.
    pub fn dimension(&self) -> usize {
        match self {
            Estimator::N2(_) => 2,
            Estimator::N3(_) => 3,
            Estimator::N4(_) => 4,
            Estimator::N5(_) => 5,
        }
    }

    /// The filter's time, plant seconds.
    pub fn time_s(&self) -> f64 {
        each!(self, i => i.filter.time() * i.tau_s)
    }

    /// Use a sample of the dimensionless temperature `y` taken at plant time `t_s`, with the
    /// dimensionless input `u` held since the previous one. Returns the innovation.
    pub fn handle_sample(&mut self, t_s: f64, u: f64, y: f64) -> Result<f64, FilterError> {
        self.handle_sample_switched(t_s, u, f64::NEG_INFINITY, u, y)
    }

    /// As [`Estimator::handle_sample`], with the input `u_before` until plant time
    /// `switch_at_s` and `u_after` from then on.
    pub fn handle_sample_switched(
        &mut self,
        t_s: f64,
        u_before: f64,
        switch_at_s: f64,
        u_after: f64,
        y: f64,
    ) -> Result<f64, FilterError> {
        let y = Vector1::new(y);
        each!(mut self, i => {
            let u = InputProfile {
                before: Vector1::new(u_before),
                switch_at: switch_at_s / i.tau_s,
                after: Vector1::new(u_after),
            };
            i.filter.handle_sample_with(t_s / i.tau_s, &u, &y).map(|up| up.innovation[0])
        })
    }

    /// Restart from the configured prior at plant time `t_s`.
    pub fn reset_to_prior(&mut self, t_s: f64) {
        each!(mut self, i => {
            let t = t_s / i.tau_s;
            i.filter.reinitialize(t, i.x0, i.p0)
        })
    }

    /// Restart at plant time `t_s` from the current estimate (the last good one) with the
    /// configured P(0): keeps what was learnt, forgets the covariance that went bad.
    pub fn reset_keep_estimate(&mut self, t_s: f64) {
        each!(mut self, i => {
            let t = t_s / i.tau_s;
            let x = i.filter.state().x;
            i.filter.reinitialize(t, x, i.p0)
        })
    }

    /// The current estimate.
    pub fn estimate(&self) -> Estimate {
        each!(self, i => snapshot(i.filter.state()))
    }

    /// The model the controller acts on: the nominal CSTR with the estimated parameters.
    pub fn control_model(&self) -> Cstr {
        match self {
            Estimator::N2(b) => *b.0.filter.model(),
            Estimator::N3(b) => with_params(&b.0.filter),
            Estimator::N4(b) => with_params(&b.0.filter),
            Estimator::N5(b) => with_params(&b.0.filter),
        }
    }

    /// How many times a diagonal element of P was raised to its floor.
    pub fn floor_repairs(&self) -> u64 {
        each!(self, i => i.filter.floor_repairs())
    }

    /// Integrator work so far.
    pub fn integrator_stats(&self) -> crate::integrate::IntegratorStats {
        each!(self, i => i.filter.integrator_stats())
    }
}

fn with_params<const N: usize>(f: &Filter<Augmented<Cstr, 2, N>, N, 1, 1>) -> Cstr {
    let a = f.model();
    let mut m = *a.base();
    for (j, &p) in a.params().iter().enumerate() {
        m.set(p, f.state().x[2 + j]);
    }
    m
}

fn snapshot<const N: usize>(s: &FilterState<N>) -> Estimate {
    let mut e = Estimate { x: [s.x[0], s.x[1]], n_params: N - 2, ..Estimate::default() };
    for j in 0..N - 2 {
        e.params[j] = s.x[2 + j];
    }
    for j in 0..N {
        e.p_diag[j] = s.p[(j, j)];
    }
    e
}
