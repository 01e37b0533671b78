//! The CSTR filter at the dimension a configuration asks for.
//!
//! The filter is generic over its dimension at compile time; which parameters are estimated
//! is a run-time choice, so this enum holds one instance per supported n (2 to 5: the state
//! plus up to three parameters) and presents a dimension-free interface in physical terms.

use nalgebra::{SMatrix, Vector1, Vector2};

use crate::core::config::{FieldError, FilterSpec, InitialEstimate, P0Spec, RelativeTo, Validator};
use crate::core::consistency::{ConsistencyMonitor, Cusum, Inconsistency, WindowStats};
use crate::core::filter::{Filter, FilterError, FilterSettings, FilterState, InputProfile};
use crate::core::model::Model;
use crate::core::model::augmented::{Augmented, Parametric};
use crate::core::model::cstr::Cstr;

/// Largest augmented dimension supported.
pub const MAX_N: usize = 5;

/// σ the consistency monitor normalises with when neither `filter.consistency.
/// measurement_sd_k` nor `filter.measurement_noise` says: error model I at T^d, K.
pub const DEFAULT_MONITOR_SD_K: f64 = 46.0;

/// The filter and its prior, at one dimension.
#[derive(Debug, Clone)]
struct Inner<Mdl, const N: usize> {
    filter: Filter<Mdl, N, 1, 1>,
    /// The prior (x̂(0), a factor of P(0)).
    prior: FilterState<N>,
    /// What a covariance inflation adds to P (`filter.consistency.inflate_p`).
    inflation: SMatrix<f64, N, N>,
    /// Plant seconds per unit of model time (the residence time).
    tau_s: f64,
}

/// A CSTR estimator with 0 to 3 estimated parameters, with its consistency monitor.
#[derive(Debug, Clone)]
pub struct Estimator {
    dim: Dim,
    monitor: Option<Monitor>,
    inflations: u64,
    noise: NoiseSource,
    /// The R of the last sample (dimensionless).
    r: f64,
    /// T0, K (R in kelvin for reports).
    t0_k: f64,
    /// Gates Qn on the innovations' whiteness (`filter.process_noise_gate`; None: Qn always).
    gate: Option<ProcessNoiseGate>,
}

/// The consistency monitor and the measurement variance it normalises with.
#[derive(Debug, Clone)]
struct Monitor {
    test: ConsistencyMonitor,
    /// R of the measurement noise, dimensionless ((σ/T0)²); None: the filter's own R.
    r: Option<f64>,
}

/// Where the filter's R comes from, sample by sample (`filter.measurement_noise`).
#[derive(Debug, Clone, Copy, PartialEq)]
enum NoiseSource {
    /// The paper's M (or `filter.r`): one R throughout.
    Fixed,
    /// The sensor's declared noise at the current estimate: R(x̂) = var + (rel (x̂2 +
    /// offset))², with offset ψ for a fraction of T, 0 for a fraction of T − T^d; bounded.
    Declared { var: f64, rel: f64, offset: f64, min: f64, max: f64 },
    /// Estimated from the innovations.
    Adaptive(AdaptiveR),
}

impl NoiseSource {
    /// R for a sample about to be used, at the estimate x̂2 before it and its variance P22
    /// (None: unchanged). A relative noise is evaluated at E[(x2 + offset)²] = (x̂2 +
    /// offset)² + P22, not at x̂2 alone: near T^d (error model II) x̂2 ≈ 0 would declare a
    /// nearly exact sensor and the filter would trust one sample absolutely while it does
    /// not yet know x2 (docs/ESTIMATOR.md).
    fn variance(&self, x2_p22: impl FnOnce() -> (f64, f64)) -> Option<f64> {
        match *self {
            NoiseSource::Fixed => None,
            NoiseSource::Declared { var, rel, offset, min, max } => {
                let (x2, p22) = x2_p22();
                let rel2 = if rel == 0.0 { 0.0 } else { rel * rel * ((x2 + offset).powi(2) + p22) };
                Some((var + rel2).clamp(min, max))
            }
            NoiseSource::Adaptive(a) => Some(a.r),
        }
    }
}

/// The measurement noise estimated from the post-fit residuals over an exponential window
/// (residual-based covariance matching: Mohamed & Schwarz 1999, "Adaptive Kalman filtering
/// for INS/GPS", J. Geodesy 73; with a forgetting factor, Akhlaghi, Zhou & Huang 2017,
/// "Adaptive adjustment of noise covariance in Kalman filter for dynamic state estimation").
/// For a consistent filter the residual ε = y − h(x̂⁺) after the discrete update has
/// E[ε²] = R − h_x P⁺ h_xᵀ, so
///
/// ```text
/// R̂ = ⟨ε² + h_x P⁺ h_xᵀ⟩,   clamped to [R_min, R_max]
/// ```
///
/// with ⟨·⟩ the running mean over the first W samples and an exponential window of W
/// samples after (weight 1/min(k, W)); for the first 30 samples (W if shorter), R is the
/// configured initial one. With a [`StartR`], R is at most its bound until the window has
/// filled (the first W samples): the initial R is a guess and the filling window carries
/// the start's transient, both err large, and under a small noise that throws away the
/// first samples, where the state's slow component is learnt (docs/ESTIMATOR.md).
/// Both terms are positive and of the size of R, so the estimate is positive and a
/// transient with a large P cannot swamp it. (The innovation form, ⟨ν²⟩ − ⟨h_x P⁻ h_xᵀ⟩,
/// subtracts two terms of the size of P, which with a large P(0) can dwarf R, so their
/// difference can hold the estimate at its floor for minutes: docs/ESTIMATOR.md.)
/// While P⁻ is large against R̂ the residual carries little information and R̂ moves
/// slowly; once P⁻ ≪ R̂ it converges to R (+2 P⁻, a conservative bias). Fixed size,
/// nothing allocated: one multiply-add per sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptiveR {
    r: f64,
    initial: f64,
    mean: f64,
    n: u64,
    window: u64,
    min: f64,
    max: f64,
    /// An upper bound on R from the samples themselves while the window fills (None: off).
    start: Option<StartR>,
}

/// An upper confidence bound on R from the measurements alone, for the start of a run: the
/// plant's temperature moves smoothly (its second difference over one sample interval is
/// far below any sensor noise here), so the second difference d_k = y_k − 2 y_{k−1} +
/// y_{k−2} is noise, of variance 6 R for a white noise of slowly varying R, and R̂ = Σ d²/(6 m)
/// over the m differences so far. The bound is R̂ ν/χ²_ν(1 − confidence), with ν the
/// effective degrees of freedom of Σ d²: consecutive differences are correlated (−2/3 at lag
/// 1, 1/6 at lag 2), so ν < m. A bound, not the estimate itself: a few samples may say that
/// the noise is smaller than assumed, and only as far as they are sure of it, so a large
/// noise (where a small R would make the start overconfident) keeps the R it had.
/// Fixed size, nothing allocated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartR {
    /// Φ⁻¹(1 − confidence) (negative).
    z: f64,
    prev: [f64; 2],
    seen: u64,
    sum_d2: f64,
}

impl StartR {
    /// A bound at one-sided `confidence` ∈ (0.5, 1).
    pub fn new(confidence: f64) -> Self {
        StartR {
            z: crate::core::consistency::normal_quantile(1.0 - confidence),
            prev: [0.0; 2],
            seen: 0,
            sum_d2: 0.0,
        }
    }

    /// Fold in a sample `y` (dimensionless).
    pub fn observe(&mut self, y: f64) {
        if !y.is_finite() {
            return;
        }
        if self.seen >= 2 {
            let d = y - 2.0 * self.prev[0] + self.prev[1];
            self.sum_d2 += d * d;
        }
        self.prev = [y, self.prev[0]];
        self.seen += 1;
    }

    /// The upper confidence bound on R from the samples so far (infinite with too few).
    pub fn bound(&self) -> f64 {
        if self.seen < 3 {
            return f64::INFINITY;
        }
        let m = (self.seen - 2) as f64;
        // ν = 2 (E Σd²)²/Var Σd² for white Gaussian noise, with Var Σd² = 2 (6R)² (m +
        // 2 (m − 1) (2/3)² + 2 (m − 2) (1/6)²).
        let nu = m * m / (m + 8.0 / 9.0 * (m - 1.0) + (m - 2.0).max(0.0) / 18.0);
        // Wilson–Hilferty: χ²_ν(p)/ν ≈ (1 − v + z √v)³, v = 2/(9ν); ≤ 0: too few to bound.
        let v = 2.0 / (9.0 * nu);
        let base = 1.0 - v + self.z * v.sqrt();
        if base <= 0.0 {
            return f64::INFINITY;
        }
        self.sum_d2 / (6.0 * m) / (base * base * base)
    }
}

/// Samples before the first estimate replaces the initial R.
const WARMUP: u64 = 30;

impl AdaptiveR {
    /// Start from R = `initial`, window `window` samples, bounds [`min`, `max`] (all
    /// dimensionless variances).
    pub fn new(initial: f64, window: u64, min: f64, max: f64) -> Self {
        AdaptiveR {
            r: initial,
            initial,
            mean: 0.0,
            n: 0,
            window: window.max(1),
            min,
            max,
            start: None,
        }
    }

    /// As [`AdaptiveR::new`], and while the window fills R is at most `start`'s bound.
    pub fn with_start(mut self, start: StartR) -> Self {
        self.start = Some(start);
        self
    }

    /// The sample `y` (dimensionless) is about to be used: while the window fills, R for it
    /// is at most the start's bound (which includes `y`).
    #[inline(always)]
    pub fn before_sample(&mut self, y: f64) {
        // Only while the window fills: the rest out of line, off every later sample's path.
        if self.n < self.window {
            self.before_sample_filling(y);
        }
    }

    #[inline(never)]
    fn before_sample_filling(&mut self, y: f64) {
        let Some(st) = &mut self.start else { return };
        st.observe(y);
        let r = if self.n < WARMUP.min(self.window) { self.initial } else { self.mean };
        self.r = r.min(st.bound()).clamp(self.min, self.max);
    }

    /// Fold in one accepted sample's post-fit residual ε and h_x P⁺ h_xᵀ.
    pub fn observe(&mut self, residual: f64, hph_posterior: f64) {
        let v = residual * residual + hph_posterior;
        if !v.is_finite() {
            return;
        }
        self.n += 1;
        self.mean += (v - self.mean) / self.n.min(self.window) as f64;
        if self.n >= WARMUP.min(self.window) {
            self.r = self.mean.clamp(self.min, self.max);
        }
    }

    /// The current R̂.
    pub fn r(&self) -> f64 {
        self.r
    }

    /// Start over from `initial` (a new plant session: the residuals so far say nothing of
    /// the sensor that comes now).
    fn restart(&mut self) {
        let start = self.start.map(|st| StartR { prev: [0.0; 2], seen: 0, sum_d2: 0.0, ..st });
        *self =
            AdaptiveR { start, ..AdaptiveR::new(self.initial, self.window, self.min, self.max) };
    }
}

/// Process noise only while the model does not fit: the lag-1 autocorrelation ρ of the
/// normalised innovations z = ν/√(h_x P⁻ h_xᵀ + R), estimated over an exponential window
/// (weight 1/min(k, W)), scales Qn by clamp((ρ − ρ0)/ρ0, 0, 1) for the next interval.
/// Innovations of a filter whose model fits are white (ρ ≈ 0 ± 1/√W), so Qn stays off and
/// P keeps shrinking, which is what a least-squares fit of an exact model wants; a model
/// error (a parameter that stepped, an input the filter did not see) makes consecutive
/// innovations alike, ρ rises and Qn comes back as a floor under P. Off (scale 0) for the
/// first 30 samples. One multiply-add per moment per sample, nothing allocated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessNoiseGate {
    window: u64,
    /// 1/window: the means' weight once the window has filled.
    inv_window: f64,
    rho0: f64,
    n: u64,
    prev: f64,
    lag1: f64,
    lag0: f64,
    scale: f64,
    /// Samples left with all of Qn after a consistency inflation.
    hold: u64,
}

impl ProcessNoiseGate {
    /// Window `window` samples, threshold `rho0` ∈ (0, 0.5].
    pub fn new(window: u64, rho0: f64) -> Self {
        let window = window.max(1);
        ProcessNoiseGate {
            window,
            inv_window: 1.0 / window as f64,
            rho0,
            n: 0,
            prev: 0.0,
            lag1: 0.0,
            lag0: 0.0,
            scale: 0.0,
            hold: 0,
        }
    }

    /// Fold in one normalised innovation; returns the share of Qn for the next interval.
    pub fn observe(&mut self, z: f64) -> f64 {
        if !z.is_finite() {
            return self.scale;
        }
        // Few divisions: the update is a serial chain the next interval's Qn step waits for.
        self.n += 1;
        let inv_w = if self.n < self.window { 1.0 / self.n as f64 } else { self.inv_window };
        if self.n > 1 {
            self.lag1 += (z * self.prev - self.lag1) * inv_w;
        }
        self.lag0 += (z * z - self.lag0) * inv_w;
        self.prev = z;
        if self.hold > 0 {
            self.hold -= 1;
            self.scale = 1.0;
        } else if self.n >= WARMUP && self.lag0 > 0.0 {
            // (ρ − ρ0)/ρ0 with ρ = lag1/lag0, and no division while it is ≤ 0.
            let floor = self.rho0 * self.lag0;
            let excess = self.lag1 - floor;
            self.scale = if excess > 0.0 { (excess / floor).min(1.0) } else { 0.0 };
        }
        self.scale
    }

    /// The consistency monitor found the filter inconsistent: all of Qn for the next
    /// window (a bias under a large noise barely correlates consecutive innovations, so ρ
    /// alone would not see it; the monitor's CUSUM does).
    pub fn open(&mut self) -> f64 {
        self.hold = self.window;
        self.scale = 1.0;
        self.scale
    }

    /// The share of Qn in force.
    pub fn scale(&self) -> f64 {
        self.scale
    }
}

/// What one sample did to the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleOutcome {
    /// y − h(x̂) (dimensionless; `filter::Update::innovation`).
    pub innovation: f64,
    /// The normalised innovation squared r²/(h_x P h_xᵀ + R) (NaN without a monitor).
    pub nis: f64,
    /// The innovation's variance h_x P h_xᵀ + R by the filter's own R (dimensionless): what
    /// the bank of filters weighs the innovation by (`core::bank`).
    pub innovation_var: f64,
    /// The consistency monitor fired on this sample, and P was inflated.
    pub inflated: Option<Inconsistency>,
}

/// The filter at its dimension.
#[derive(Debug, Clone)]
enum Dim {
    /// n = 2: c and T.
    N2(Box<Inner2>),
    /// n = 3: one parameter.
    N3(Box<Inner3>),
    /// n = 4: two parameters.
    N4(Box<Inner4>),
    /// n = 5: three parameters.
    N5(Box<Inner5>),
}

#[derive(Debug, Clone)]
struct Inner2(Inner<Cstr, 2>);
#[derive(Debug, Clone)]
struct Inner3(Inner<Augmented<Cstr, 2, 3>, 3>);
#[derive(Debug, Clone)]
struct Inner4(Inner<Augmented<Cstr, 2, 4>, 4>);
#[derive(Debug, Clone)]
struct Inner5(Inner<Augmented<Cstr, 2, 5>, 5>);

macro_rules! each {
    ($self:expr, $i:ident => $body:expr) => {
        match &$self.dim {
            Dim::N2(b) => {
                let $i = &b.0;
                $body
            }
            Dim::N3(b) => {
                let $i = &b.0;
                $body
            }
            Dim::N4(b) => {
                let $i = &b.0;
                $body
            }
            Dim::N5(b) => {
                let $i = &b.0;
                $body
            }
        }
    };
    (mut $self:expr, $i:ident => $body:expr) => {
        match &mut $self.dim {
            Dim::N2(b) => {
                let $i = &mut b.0;
                $body
            }
            Dim::N3(b) => {
                let $i = &mut b.0;
                $body
            }
            Dim::N4(b) => {
                let $i = &mut b.0;
                $body
            }
            Dim::N5(b) => {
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
    /// σ of the measurement noise the filter used for the last sample, K
    /// ([`Estimator::measurement_sd_k`]).
    pub measurement_sd_k: f64,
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
        p_max: spec.p_max,
    }
}

fn p0_matrix<const N: usize>(p0: &P0Spec, model: &Cstr) -> SMatrix<f64, N, N> {
    let m = p0.matrix(N, model.scales.c0, model.scales.t0);
    SMatrix::from_fn(|i, j| m[(i, j)])
}

/// What one sample's step needs of the estimator besides the filter (borrowed apart from
/// it so that [`SampleStep::run`] is written once for every dimension).
struct SampleStep<'a> {
    noise: &'a mut NoiseSource,
    /// The R of the last sample ([`Estimator`]'s).
    r: &'a mut f64,
    gate: Option<&'a mut ProcessNoiseGate>,
    /// The monitor takes z = r/√(hph + R) too.
    want_z: bool,
}

impl SampleStep<'_> {
    /// The noise for the sample, the filter's step, the adaptive R's and the gate's updates;
    /// returns the innovation, h_x P h_xᵀ, and z = r/√(hph + R) where the gate or the
    /// monitor takes it (computed once for both).
    fn run<Mdl: Model<N, 1, 1>, const N: usize>(
        &mut self,
        i: &mut Inner<Mdl, N>,
        t_s: f64,
        (u_before, switch_at_s, u_after): (f64, f64, f64),
        y: f64,
    ) -> Result<(f64, f64, Option<f64>), FilterError> {
        if let NoiseSource::Adaptive(a) = self.noise {
            a.before_sample(y);
        }
        let state = i.filter.state();
        if let Some(r) = self.noise.variance(|| (state.x[1], state.p_diag()[1])) {
            i.filter.set_measurement_variance(&Vector1::new(r))?;
            *self.r = r;
        }
        let y = Vector1::new(y);
        let u = InputProfile {
            before: Vector1::new(u_before),
            // No division for the usual no switch (−∞, the same after it).
            switch_at: if switch_at_s.is_finite() { switch_at_s / i.tau_s } else { switch_at_s },
            after: Vector1::new(u_after),
        };
        let up = i.filter.handle_sample_with(t_s / i.tau_s, &u, &y)?;
        let (r, hph) = (up.innovation[0], up.hph[(0, 0)]);
        if let NoiseSource::Adaptive(a) = self.noise {
            // h = x2: the residual and h_x P⁺ h_xᵀ at the updated estimate.
            let post = i.filter.state();
            a.observe(y[0] - post.x[1], post.p_diag()[1]);
        }
        let z_own = (self.gate.is_some() || self.want_z).then(|| r / (hph + *self.r).sqrt());
        if let (Some(g), Some(z)) = (self.gate.as_deref_mut(), z_own) {
            // The filter holds the gate's scale (set wherever the gate's changes).
            let before = g.scale();
            let scale = g.observe(z);
            if scale != before {
                i.filter.set_process_noise_scale(scale);
            }
        }
        Ok((r, hph, z_own))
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
            InitialEstimate::State(crate::core::config::InitialState {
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
        let t0 = model.scales.t0;
        fn aug_err(e: crate::core::model::augmented::AugmentError) -> Vec<FieldError> {
            vec![FieldError {
                field: "filter.estimate".into(),
                value: e.to_string(),
                allowed: "up to 3 of k, theta, e0, l".into(),
            }]
        }
        let factor_err = |field: &str| {
            let field = field.to_string();
            move |e: FilterError| {
                vec![FieldError {
                    field: field.clone(),
                    value: e.to_string(),
                    allowed: "a positive semi-definite matrix".into(),
                }]
            }
        };
        macro_rules! inner {
            ($n:literal, $model:expr, $z0:expr) => {{
                let p0 = p0_matrix::<$n>(&spec.p0, &model);
                let inflate = spec.consistency.as_ref().and_then(|c| c.inflate_p.as_ref());
                let inflation = inflate.map_or(p0, |p| p0_matrix::<$n>(p, &model));
                let filter =
                    Filter::new($model, settings::<$n>(spec, tau, sample_period_s), 0.0, $z0, p0)
                        .map_err(factor_err("filter.p0"))?;
                crate::core::filter::psd_factor(&inflation).map_err(|j| {
                    factor_err("filter.consistency.inflate_p")(FilterError::NotPsd(j))
                })?;
                Inner { prior: *filter.state(), filter, inflation, tau_s: tau }
            }};
        }
        macro_rules! build {
            ($n:literal, $variant:ident, $inner:ident) => {{
                let a = Augmented::<Cstr, 2, $n>::new(base, &idx).map_err(aug_err)?;
                let z0 = a.augment(&x0);
                Dim::$variant(Box::new($inner(inner!($n, a, z0))))
            }};
        }
        let dim = match idx.len() {
            0 => Dim::N2(Box::new(Inner2(inner!(2, model, x0)))),
            1 => build!(3, N3, Inner3),
            2 => build!(4, N4, Inner4),
            _ => build!(5, N5, Inner5),
        };
        let monitor = spec.consistency.as_ref().map(|c| Monitor {
            test: ConsistencyMonitor::new(
                c.window_samples as usize,
                c.significance,
                c.persist_samples,
                Cusum { allowance: c.bias_allowance, threshold: c.bias_threshold },
            ),
            r: match (c.measurement_sd_k, &spec.measurement_noise) {
                (Some(sd), _) => Some((sd / t0).powi(2)),
                (None, Some(_)) => None,
                (None, None) => Some((DEFAULT_MONITOR_SD_K / t0).powi(2)),
            },
        });
        let var = |sd_k: f64| (sd_k / t0).powi(2);
        let noise = match &spec.measurement_noise {
            None => NoiseSource::Fixed,
            Some(mn) => match &mn.adaptive {
                Some(a) => {
                    let ar = AdaptiveR::new(
                        var(a.initial_sd_k),
                        u64::from(a.window_samples),
                        var(mn.min_sd_k),
                        var(mn.max_sd_k),
                    );
                    NoiseSource::Adaptive(match a.start_confidence {
                        None => ar,
                        Some(c) => ar.with_start(StartR::new(c)),
                    })
                }
                None => NoiseSource::Declared {
                    var: var(mn.sd_k.unwrap_or(0.0)),
                    rel: mn.relative.unwrap_or(0.0),
                    offset: match mn.relative_to {
                        RelativeTo::Absolute => model.scales.t_d / t0,
                        RelativeTo::Desired => 0.0,
                    },
                    min: var(mn.min_sd_k),
                    max: var(mn.max_sd_k),
                },
            },
        };
        let gate = spec
            .process_noise_gate
            .as_ref()
            .map(|g| ProcessNoiseGate::new(u64::from(g.window_samples), g.autocorrelation));
        let mut est = Estimator { dim, monitor, inflations: 0, noise, r: 0.0, t0_k: t0, gate };
        if let Some(g) = &est.gate {
            let scale = g.scale();
            each!(mut est, i => i.filter.set_process_noise_scale(scale));
        }
        est.r = est
            .noise
            .variance(|| (x0[1], each!(est, i => i.prior.p_diag()[1])))
            .unwrap_or_else(|| each!(est, i => i.filter.settings().r[(0, 0)]));
        Ok(est)
    }

    /// The augmented dimension n.
    pub fn dimension(&self) -> usize {
        match self.dim {
            Dim::N2(_) => 2,
            Dim::N3(_) => 3,
            Dim::N4(_) => 4,
            Dim::N5(_) => 5,
        }
    }

    /// The filter's time, plant seconds.
    pub fn time_s(&self) -> f64 {
        each!(self, i => i.filter.time() * i.tau_s)
    }

    /// Use a sample of the dimensionless temperature `y` taken at plant time `t_s`, with the
    /// dimensionless input `u` held since the previous one. On an error the estimate is
    /// left at its last good value (the caller restarts it: [`Estimator::reset_keep_estimate`]).
    pub fn handle_sample(
        &mut self,
        t_s: f64,
        u: f64,
        y: f64,
    ) -> Result<SampleOutcome, FilterError> {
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
    ) -> Result<SampleOutcome, FilterError> {
        // The monitor normalises with the filter's own R unless it was given a σ.
        let monitor_own_r = matches!(&self.monitor, Some(m) if m.r.is_none());
        let mut step = SampleStep {
            noise: &mut self.noise,
            r: &mut self.r,
            gate: self.gate.as_mut(),
            want_z: monitor_own_r,
        };
        let input = (u_before, switch_at_s, u_after);
        // One dispatch on the dimension for the whole sample.
        let (r, hph, z_own) = each!(mut self, i => step.run(i, t_s, input, y))?;
        Ok(self.observe(r, hph, z_own))
    }

    /// Count a sample the innovation gate refused into the consistency window: a filter
    /// whose estimate has left the truth refuses the truth, and that is what the monitor is
    /// there to see. Returns the detection, if this sample completed one (P inflated).
    pub fn observe_refused(&mut self, y: f64) -> Option<Inconsistency> {
        let e = self.estimate();
        self.observe(y - e.x[1], e.p_diag[1], None).inflated
    }

    /// Feed the monitor the innovation `r` with h_x P h_xᵀ = `hph`; `z_own`: r/√(hph + R)
    /// with the filter's R, when the caller has it.
    #[inline]
    fn observe(&mut self, r: f64, hph: f64, z_own: Option<f64>) -> SampleOutcome {
        let innovation_var = hph + self.r;
        let Some(m) = &mut self.monitor else {
            return SampleOutcome { innovation: r, nis: f64::NAN, innovation_var, inflated: None };
        };
        let s = hph + m.r.unwrap_or(self.r);
        let nis = r * r / s;
        let found = match (m.r, z_own) {
            (None, Some(z)) => m.test.observe_normalised(z, r),
            _ => m.test.observe(r, s),
        };
        if found.is_some() {
            // The inflation is validated positive semi-definite at construction, and S Sᵀ is,
            // so the sum is: the factorisation cannot fail but on non-finite values, which
            // a step's health check has already refused.
            let ok = each!(mut self, i => i.filter.inflate(&i.inflation).is_ok());
            if ok {
                self.inflations += 1;
            }
            if let Some(g) = &mut self.gate {
                let scale = g.open();
                each!(mut self, i => i.filter.set_process_noise_scale(scale));
            }
        }
        SampleOutcome { innovation: r, nis, innovation_var, inflated: found }
    }

    /// The measurement noise σ the filter used for the last sample, K (the declared or
    /// adaptive one; with the paper's M, the σ that M stands for: √(1/(M Δτ)) T0).
    pub fn measurement_sd_k(&self) -> f64 {
        self.r.sqrt() * self.t0_k
    }

    /// Covariance inflations by the consistency monitor so far.
    pub fn inflations(&self) -> u64 {
        self.inflations
    }

    /// The consistency monitor's last full window (None: no monitor).
    pub fn consistency(&self) -> Option<WindowStats> {
        self.monitor.as_ref().map(|m| m.test.last())
    }

    /// Restart from the configured prior at plant time `t_s` (a new plant session: the
    /// adaptive R starts over too; a restart that keeps the estimate keeps R̂, since the
    /// sensor has not changed).
    pub fn reset_to_prior(&mut self, t_s: f64) {
        if let NoiseSource::Adaptive(a) = &mut self.noise {
            a.restart();
        }
        if let Some(g) = &mut self.gate {
            *g = ProcessNoiseGate::new(g.window, g.rho0);
            each!(mut self, i => i.filter.set_process_noise_scale(0.0));
        }
        each!(mut self, i => {
            let t = t_s / i.tau_s;
            i.filter.reinitialize(t, i.prior)
        });
        if let Some(m) = &mut self.monitor {
            m.test.clear();
        }
    }

    /// Restart at plant time `t_s` from the current estimate (the last good one) with the
    /// configured P(0): keeps what was learnt, forgets the covariance that went bad.
    pub fn reset_keep_estimate(&mut self, t_s: f64) {
        each!(mut self, i => {
            let t = t_s / i.tau_s;
            let x = i.filter.state().x;
            i.filter.reinitialize(t, FilterState { x, s: i.prior.s })
        });
        if let Some(m) = &mut self.monitor {
            m.test.clear();
        }
    }

    /// The covariance of the state's estimate (x1, x2: P's upper-left block).
    pub fn state_covariance(&self) -> nalgebra::Matrix2<f64> {
        each!(self, i => {
            let s = &i.filter.state().s;
            let (r0, r1) = (s.row(0), s.row(1));
            nalgebra::Matrix2::new(r0.dot(&r0), r0.dot(&r1), r0.dot(&r1), r1.dot(&r1))
        })
    }

    /// The current estimate.
    pub fn estimate(&self) -> Estimate {
        let e = each!(self, i => snapshot(i.filter.state()));
        Estimate { measurement_sd_k: self.measurement_sd_k(), ..e }
    }

    /// The model the controller acts on: the nominal CSTR with the estimated parameters.
    pub fn control_model(&self) -> Cstr {
        match &self.dim {
            Dim::N2(b) => *b.0.filter.model(),
            Dim::N3(b) => with_params(&b.0.filter),
            Dim::N4(b) => with_params(&b.0.filter),
            Dim::N5(b) => with_params(&b.0.filter),
        }
    }

    /// Integrator work so far.
    pub fn integrator_stats(&self) -> crate::core::integrate::IntegratorStats {
        each!(self, i => i.filter.integrator_stats())
    }
}

impl Estimator {
    /// Become what `other` is, an estimator of the same configuration (a clone of this one),
    /// without allocating: the bank's second hypothesis starts from the first's state
    /// (`core::bank`). Every field is copied (the destructuring names them all, so a new
    /// field cannot be forgotten); only an estimator of another dimension is cloned anew.
    pub fn copy_from(&mut self, other: &Estimator) {
        let Estimator { dim, monitor, inflations, noise, r, t0_k, gate } = other;
        match (&mut self.dim, dim) {
            (Dim::N2(a), Dim::N2(b)) => a.0.clone_from(&b.0),
            (Dim::N3(a), Dim::N3(b)) => a.0.clone_from(&b.0),
            (Dim::N4(a), Dim::N4(b)) => a.0.clone_from(&b.0),
            (Dim::N5(a), Dim::N5(b)) => a.0.clone_from(&b.0),
            (a, b) => *a = b.clone(),
        }
        match (&mut self.monitor, monitor) {
            (Some(a), Some(b)) => {
                a.test.clone_from(&b.test);
                a.r = b.r;
            }
            (a, b) => *a = b.clone(),
        }
        (self.inflations, self.noise, self.r, self.t0_k, self.gate) =
            (*inflations, *noise, *r, *t0_k, *gate);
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
    let d = s.p_diag();
    e.p_diag[..N].copy_from_slice(d.as_slice());
    e
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    /// A smooth temperature (dimensionless): 20 K approached over ~5 s, as the plant's start,
    /// sampled every 0.1 s, plus white noise of σ `sd` (dimensionless).
    fn samples(seed: u64, sd: f64, n: usize) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|k| {
                let t = k as f64 * 0.1;
                let x = -20.0 / 350.0 * (-t / 5.0).exp();
                let e: f64 = StandardNormal.sample(&mut rng);
                x + sd * e
            })
            .collect()
    }

    /// The gate's scale is (ρ − ρ0)/ρ0 clamped to [0, 1], ρ the lag-1 autocorrelation of the
    /// normalised innovations over an exponential window (weight 1/min(k, W)), off for the
    /// first 30 samples, all of Qn for a window after `open`: against that definition written
    /// out with divisions, on white innovations (shut), an AR(1) of φ 0.25 (partly open) and
    /// of φ 0.6 (open).
    #[test]
    fn the_gate_opens_by_the_innovations_lag_1_autocorrelation() {
        let (w, rho0) = (300u64, 0.2);
        for (phi, seed) in [(0.0, 1u64), (0.25, 2), (0.6, 3)] {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut g = ProcessNoiseGate::new(w, rho0);
            let (mut lag0, mut lag1, mut prev, mut z) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
            let mut scales = Vec::new();
            for k in 1..=3000u64 {
                let e: f64 = StandardNormal.sample(&mut rng);
                z = phi * z + e;
                let wk = k.min(w) as f64;
                if k > 1 {
                    lag1 += (z * prev - lag1) / wk;
                }
                lag0 += (z * z - lag0) / wk;
                prev = z;
                let want =
                    if k < WARMUP { 0.0 } else { ((lag1 / lag0 - rho0) / rho0).clamp(0.0, 1.0) };
                let got = g.observe(z);
                assert!((got - want).abs() < 1e-9, "φ {phi}, sample {k}: {got} against {want}");
                scales.push(got);
            }
            let late = &scales[1000..];
            let mean = late.iter().sum::<f64>() / late.len() as f64;
            match phi {
                0.0 => assert!(mean < 0.05, "white: {mean}"),
                0.25 => assert!((0.05..0.6).contains(&mean), "φ 0.25: {mean}"),
                _ => assert!(mean > 0.99, "φ 0.6: {mean}"),
            }
        }
        // An inflation opens it for a window, whatever ρ says (here −1: alternating signs).
        let mut g = ProcessNoiseGate::new(w, rho0);
        assert_eq!(g.open(), 1.0);
        let alt = |k: u64| if k % 2 == 0 { 1.0 } else { -1.0 };
        for k in 0..w {
            assert_eq!(g.observe(alt(k)), 1.0);
        }
        assert_eq!(g.observe(alt(w)), 0.0);
    }

    /// The bound holds at its confidence: over 4000 runs, after 30 and 100 samples it is
    /// below the true R in about 1 − confidence of them, never more than 1.5 times as often
    /// (with ν = m, as if the differences were independent, it would be below R in 4.5 % of
    /// runs at 99 %), after 10 samples less often (conservative); and its median is within a
    /// factor 1.05–2.5 of R at 100 samples.
    #[test]
    fn the_start_bound_covers_the_noise_at_its_confidence() {
        let sd = 1.0 / 350.0;
        let r = sd * sd;
        for (n, confidence) in [(10, 0.99), (30, 0.99), (100, 0.99), (30, 0.9), (100, 0.9)] {
            let mut below = 0;
            let mut ratios = Vec::new();
            for seed in 0..4000 {
                let mut st = StartR::new(confidence);
                for y in samples(seed, sd, n) {
                    st.observe(y);
                }
                let b = st.bound();
                below += usize::from(b < r);
                ratios.push(b / r);
            }
            let miss = below as f64 / 4000.0;
            let alpha = 1.0 - confidence;
            assert!(
                miss <= 1.5 * alpha + 0.003 && (miss >= 0.3 * alpha || n < 30),
                "{n} samples at {confidence}: below R in {miss:.4} of runs"
            );
            if n == 100 {
                ratios.sort_by(f64::total_cmp);
                let med = ratios[2000];
                assert!((1.05..=2.5).contains(&med), "{n} samples: median bound {med:.3} R");
            }
        }
        // Too few samples to say anything: no bound.
        let mut st = StartR::new(0.99);
        st.observe(0.0);
        st.observe(0.01);
        assert_eq!(st.bound(), f64::INFINITY);
        st.observe(0.0);
        assert_eq!(st.bound(), f64::INFINITY, "one difference, ν = 1: no bound at 99 %");
    }

    /// The adaptive R with the start bound: under a noise far below the configured initial σ
    /// (1 K against 50 K) R falls to the noise's size within the first 30 samples, where it
    /// would otherwise stay at 50 K; under a noise near the initial σ (46 K) R is never
    /// lowered below the truth by more than the bound's sampling error; and once the window
    /// has filled R is the residual estimate alone.
    #[test]
    fn the_adaptive_r_starts_from_the_samples_when_they_say_so() {
        let var = |k: f64| (k / 350.0).powi(2);
        let fresh =
            || AdaptiveR::new(var(50.0), 100, var(0.1), var(500.0)).with_start(StartR::new(0.99));
        let mut a = fresh();
        let mut plain = AdaptiveR::new(var(50.0), 100, var(0.1), var(500.0));
        let ys = samples(7, 1.0 / 350.0, 200);
        for (k, &y) in ys.iter().enumerate() {
            a.before_sample(y);
            plain.before_sample(y);
            if k == 29 {
                let sd = a.r().sqrt() * 350.0;
                assert!((1.0..3.0).contains(&sd), "σ at sample 30: {sd:.3} K");
                assert_eq!(plain.r(), var(50.0));
            }
            if k >= 100 {
                assert_eq!(a.r(), plain.r(), "sample {k}: the window alone");
            }
            // Residuals of a filter that follows the samples: the noise itself.
            let e = y - (-20.0 / 350.0 * (-(k as f64) * 0.1 / 5.0).exp());
            a.observe(e, 0.0);
            plain.observe(e, 0.0);
        }
        for seed in 0..200 {
            let mut a = fresh();
            for (k, &y) in samples(seed, 46.0 / 350.0, 30).iter().enumerate() {
                a.before_sample(y);
                assert!(a.r() <= var(50.0) + 1e-15);
                assert!(
                    a.r() >= var(46.0) * 0.5,
                    "seed {seed}, sample {k}: σ {} K",
                    a.r().sqrt() * 350.0
                );
            }
        }
        // A new session starts the bound over.
        let mut a = fresh();
        for &y in &ys[..50] {
            a.before_sample(y);
            a.observe(0.0, var(1.0));
        }
        a.restart();
        a.before_sample(0.5);
        assert_eq!(a.r(), var(50.0));
    }
}
