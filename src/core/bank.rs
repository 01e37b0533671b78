//! Which U the filter integrates while the plant's read-back disagrees with the commands:
//! decided by evidence, a bank of two filters.
//!
//! While the read-back agrees with the commands (`core::actuator`) there is one filter, the
//! loop's estimator, and it integrates the U the plant reports, exactly as before this
//! module: nothing else runs. When they start to disagree, the read-back and the commands
//! are two hypotheses of what the plant applies: the commanded U (the plant follows the
//! commands, its read-back is wrong: a bug, a holder of the key) or the reported U (its
//! actuator does not follow them, and says so). The estimator is copied (no allocation) and
//! the two filter side by side, each with its hypothesis's input, the same measurements and
//! its own innovation gate: fault isolation by a bank of filters (Willsky 1976, "A survey of
//! design methods for failure detection in dynamic systems", Automatica 12; Frank 1990,
//! "Fault diagnosis in dynamic systems using analytical and knowledge-based redundancy",
//! Automatica 26). The one the measurements bear out drives the loop's estimate: Page's
//! CUSUM of the log-likelihood ratio of the other's innovation over the driver's,
//!
//! ```text
//! λ_k = (ν_d² − ν_o²) / (2 S_k),   S_k = max(S_d, S_o),   g_k = max(0, g_{k−1} + λ_k)
//! ```
//!
//! (ν the innovation, S = h_x P h_xᵀ + R its variance by each filter's own R), and the two
//! swap roles when g reaches [`EVIDENCE`]: on the samples since the driver last led, the
//! other predicts the measurements e^EVIDENCE times as well (Wald's sequential probability
//! ratio test in Page's form for a change; Basseville & Nikiforov 1993, "Detection of
//! abrupt changes", §2.2). One variance for both, the larger: a filter's own S is its own
//! view of its noise, and a wrong hypothesis's grows with its error (the adaptive R and the
//! consistency monitor take the model error in), while the right one's lags a noise that
//! grows as the reactor moves away (error model II); with each filter's own S the right one
//! lost to its own overconfidence and the two swapped back and forth (docs/ESTIMATOR.md).
//!
//! An episode starts with the commanded U driving. That is a decision on the harm, not on
//! trust: if the actuator does not follow the commands, no law acts on the plant, whatever
//! its estimate, and only the estimate is wrong until the evidence says; if the read-back
//! lies, a law that acts on the lie drives the real reactor (the attack that tripped it). A
//! later episode in the same plant session starts with what the evidence chose last (an
//! actuator found stuck stays stuck). Once the read-back agrees again for long enough (the
//! discrepancy time back at 0) the other filter stops, and the estimate integrates the
//! reported U as before.
//!
//! Deterministic and fixed-size: the second estimator is built with the first; the copy and
//! the swap move nothing on the heap.

use crate::core::estimator::{Estimator, SampleOutcome};
use crate::core::filter::FilterError;

/// The log-likelihood ratio at which the other hypothesis takes over (e^12 ≈ 160,000 to 1;
/// docs/ESTIMATOR.md for the choice).
pub const EVIDENCE: f64 = 12.0;

/// A hypothesis of the U the plant applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Hypothesis {
    /// The U this controller commanded (the plant follows its commands; the read-back, if it
    /// says otherwise, is wrong).
    Commanded,
    /// The U the plant reports (its actuator does what it says).
    #[default]
    Reported,
}

impl Hypothesis {
    /// Its name in logs, stats and metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            Hypothesis::Commanded => "commanded",
            Hypothesis::Reported => "reported",
        }
    }

    fn other(self) -> Hypothesis {
        match self {
            Hypothesis::Commanded => Hypothesis::Reported,
            Hypothesis::Reported => Hypothesis::Commanded,
        }
    }
}

/// The input over one sample interval: (u before, the switch's plant time, u after),
/// dimensionless (`Estimator::handle_sample_switched`).
pub type Input = (f64, f64, f64);

/// What the bank has done (in `CoreCounters`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BankCounts {
    /// Times the two filters started side by side.
    pub episodes: u64,
    /// Times the other hypothesis took over.
    pub switches: u64,
    /// Samples filtered twice.
    pub samples_two: u64,
    /// Steps of the second filter it refused (it restarted from its last good estimate).
    pub other_failures: u64,
    /// The two filters run now.
    pub active: bool,
    /// The hypothesis the loop's estimate integrates now (`Reported` outside an episode).
    pub driver: Hypothesis,
    /// The evidence for the other hypothesis now, g.
    pub evidence: f64,
    /// The other filter's T̂ now, dimensionless x2 (NaN outside an episode).
    pub other_x2: f64,
}

/// The second filter and the evidence between the two.
#[derive(Debug, Clone)]
pub struct Bank {
    other: Estimator,
    counts: BankCounts,
    /// The hypothesis an episode starts with: the commanded U, or the last one the evidence
    /// chose in this plant session (an actuator found stuck stays stuck).
    prior: Hypothesis,
    /// T0, K (R from an estimate's σ).
    t0_k: f64,
    /// The other filter's samples refused by its gate in a row.
    other_refused: u32,
}

/// The innovation gate the other filter passes, as the loop's filter does (the controller's
/// `InnovationGate`): R (dimensionless), the χ² threshold, refusals in a row before a restart.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate {
    /// R of the gate, dimensionless.
    pub r: f64,
    /// The χ² threshold on the normalised innovation squared.
    pub threshold: f64,
    /// Refusals in a row before the filter restarts from its estimate.
    pub max_consecutive: u32,
}

/// The log-likelihood ratio of one sample for the other hypothesis over the driver, their
/// innovations `nu_d`, `nu_o` weighed by one variance `s` (the larger of the two filters'):
/// (ν_d² − ν_o²)/(2 S). One variance for both, so that only how well each predicts the
/// sample counts: a filter's own S is its own estimate of its noise, and the wrong
/// hypothesis's grows with its error (the adaptive R and the consistency monitor take the
/// model error in), while the right one's lags a noise that grows as the reactor moves.
fn evidence(nu_d: f64, nu_o: f64, s: f64) -> f64 {
    let l = (nu_d * nu_d - nu_o * nu_o) / (2.0 * s);
    if l.is_nan() { 0.0 } else { l }
}

impl Bank {
    /// Beside `est` (its clone: the only allocation, at construction); T0 in K.
    pub fn new(est: &Estimator, t0_k: f64) -> Self {
        Bank {
            other: est.clone(),
            counts: BankCounts { other_x2: f64::NAN, ..BankCounts::default() },
            prior: Hypothesis::Commanded,
            t0_k,
            other_refused: 0,
        }
    }

    /// The counters.
    pub fn counts(&self) -> BankCounts {
        self.counts
    }

    /// The other filter (while the two run).
    pub fn other(&self) -> Option<&Estimator> {
        self.counts.active.then_some(&self.other)
    }

    /// A new plant session: the two no longer run, and what the evidence found is forgotten
    /// (a new plant).
    pub fn new_session(&mut self) {
        self.end();
        self.prior = Hypothesis::Commanded;
    }

    /// The two no longer run (the read-back agrees again): the estimate integrates the
    /// reported U from now on.
    pub fn end(&mut self) {
        let c = &mut self.counts;
        (c.active, c.driver, c.evidence, c.other_x2) = (false, Hypothesis::Reported, 0.0, f64::NAN);
    }

    fn begin(&mut self, est: &Estimator) {
        self.other.copy_from(est);
        let c = &mut self.counts;
        self.other_refused = 0;
        (c.active, c.driver, c.evidence) = (true, self.prior, 0.0);
        c.episodes += 1;
    }

    /// The evidence `lambda` for the other over the driver; true when it takes over (the
    /// two estimators swapped).
    fn weigh(&mut self, est: &mut Estimator, lambda: f64) -> bool {
        let c = &mut self.counts;
        c.evidence = (c.evidence + lambda).max(0.0);
        if c.evidence < EVIDENCE {
            return false;
        }
        std::mem::swap(est, &mut self.other);
        c.driver = c.driver.other();
        c.evidence = 0.0;
        c.switches += 1;
        self.prior = self.counts.driver;
        true
    }

    /// One sample `y` at plant time `t_s` through `est` (the loop's estimator), which passed
    /// the loop's innovation gate: while `disagree` is false and the two do not run, `est`
    /// alone with the `reported` input, as without the bank. Otherwise both, each with its
    /// hypothesis's input (the other through its own `gate`, as it would be were it the
    /// loop's); the result is the driver's (after a swap, the new driver's). A step the
    /// other filter refuses restarts it from its last good estimate and is evidence against
    /// it; a step only the driver refuses hands over at once.
    pub fn step(
        &mut self,
        est: &mut Estimator,
        t_s: f64,
        (commanded, reported): (Input, Input),
        y: f64,
        disagree: bool,
        gate: Option<Gate>,
    ) -> Result<SampleOutcome, FilterError> {
        match (self.counts.active, disagree) {
            (false, false) => {
                return est.handle_sample_switched(t_s, reported.0, reported.1, reported.2, y);
            }
            (false, true) => self.begin(est),
            (true, false) => {
                self.end();
                return est.handle_sample_switched(t_s, reported.0, reported.1, reported.2, y);
            }
            (true, true) => {}
        }
        let mine = self.input(commanded, reported, true);
        let d = est.handle_sample_switched(t_s, mine.0, mine.1, mine.2, y);
        let (nu_o, s_o, o) = self.step_other(t_s, (commanded, reported), y, gate);
        self.counts.samples_two += 1;
        let out = match (d, o) {
            (Ok(d), Some(Ok(o))) => {
                let lambda =
                    evidence(d.innovation, o.innovation, d.innovation_var.max(o.innovation_var));
                if self.weigh(est, lambda) { Ok(o) } else { Ok(d) }
            }
            (Ok(d), None) => {
                // The other's gate refused the sample: weighed by its distance from it.
                let lambda = evidence(d.innovation, nu_o, d.innovation_var.max(s_o));
                self.weigh(est, lambda);
                Ok(d)
            }
            (Ok(d), Some(Err(_))) => {
                self.fail_other(t_s);
                self.counts.evidence = 0.0;
                Ok(d)
            }
            (Err(_), Some(Ok(o))) => {
                self.weigh(est, f64::INFINITY);
                // The one that failed is the other now: it restarts.
                self.fail_other(t_s);
                Ok(o)
            }
            (Err(e), _) => Err(e),
        };
        self.counts.other_x2 = self.other.estimate().x[1];
        out
    }

    /// The input of the driver (`driver`) or of the other hypothesis.
    fn input(&self, commanded: Input, reported: Input, driver: bool) -> Input {
        match (self.counts.driver, driver) {
            (Hypothesis::Commanded, true) | (Hypothesis::Reported, false) => commanded,
            _ => reported,
        }
    }

    fn fail_other(&mut self, t_s: f64) {
        self.other.reset_keep_estimate(t_s);
        self.counts.other_failures += 1;
    }

    /// The other filter's step on sample `y`, through its own gate: (its innovation and
    /// variance before the step, the step's outcome; None: its gate refused the sample).
    fn step_other(
        &mut self,
        t_s: f64,
        (commanded, reported): (Input, Input),
        y: f64,
        gate: Option<Gate>,
    ) -> (f64, f64, Option<Result<SampleOutcome, FilterError>>) {
        let x = self.other.estimate();
        let nu = y - x.x[1];
        let s = x.p_diag[1] + (x.measurement_sd_k / self.t0_k).powi(2);
        if let Some(g) = gate {
            let nis = nu * nu / (x.p_diag[1] + g.r);
            if !(nis.is_finite() && nis <= g.threshold) {
                self.other.observe_refused(y);
                self.other_refused += 1;
                if self.other_refused >= g.max_consecutive.max(1) {
                    // As the loop's gate restarts its filter (`ControllerCore::gate`).
                    self.other_refused = 0;
                    self.other.reset_keep_estimate(self.other.time_s());
                }
                return (nu, s, None);
            }
        }
        self.other_refused = 0;
        let input = self.input(commanded, reported, false);
        (nu, s, Some(self.other.handle_sample_switched(t_s, input.0, input.1, input.2, y)))
    }

    /// A sample `y` at plant time `t_s` the loop's innovation gate refused on the driver:
    /// while the two run, the other takes it through its own gate, and the evidence weighs
    /// the driver's distance from it (as the gate does: against its last estimate and its
    /// variance) against the other's innovation. True when the other took over.
    pub fn refused(
        &mut self,
        est: &mut Estimator,
        t_s: f64,
        inputs: (Input, Input),
        y: f64,
        gate: Option<Gate>,
    ) -> bool {
        if !self.counts.active {
            return false;
        }
        let x = est.estimate();
        let nu_d = y - x.x[1];
        let s_d = x.p_diag[1] + (x.measurement_sd_k / self.t0_k).powi(2);
        let (nu_o, s_o, o) = self.step_other(t_s, inputs, y, gate);
        let lambda = match o {
            Some(Ok(o)) => evidence(nu_d, o.innovation, s_d.max(o.innovation_var)),
            Some(Err(_)) => {
                self.fail_other(t_s);
                0.0
            }
            None => evidence(nu_d, nu_o, s_d.max(s_o)),
        };
        let swapped = self.weigh(est, lambda);
        self.counts.other_x2 = self.other.estimate().x[1];
        swapped
    }

    /// Restart the other filter too, from its own estimate (the operator's filter reset).
    pub fn reset_keep_estimate(&mut self, t_s: f64) {
        if self.counts.active {
            self.other.reset_keep_estimate(t_s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::config::{FilterSpec, P0Spec};
    use crate::core::filter::FilterForm;
    use crate::core::integrate::rk4_step;
    use crate::core::model::Model;
    use crate::core::model::cstr::CstrPhysical;
    use nalgebra::{Vector1, Vector2};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    /// The continuous-discrete filter with a declared 1 K sensor, at T^d.
    fn estimator() -> (Estimator, crate::core::model::cstr::Cstr) {
        let model = CstrPhysical::default().groups();
        let spec = FilterSpec {
            form: FilterForm::ContinuousDiscrete,
            p0: P0Spec::All(1e-4),
            r: Some((1.0 / model.scales.t0).powi(2)),
            ..FilterSpec::default()
        };
        (Estimator::new(&spec, model, Vector2::zeros(), 0.1).unwrap(), model)
    }

    /// `n` samples every 0.1 s of a plant held at dimensionless `u` from the desired state,
    /// with 1 K of noise: (t, y).
    fn plant(
        model: &crate::core::model::cstr::Cstr,
        u: f64,
        n: usize,
        seed: u64,
    ) -> Vec<(f64, f64)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let tau = model.seconds_per_time_unit();
        let mut x = Vector2::zeros();
        let uu = Vector1::new(u);
        let mut f = |_t: f64, x: &Vector2<f64>| model.f(x, &uu);
        (1..=n)
            .map(|k| {
                for _ in 0..4 {
                    x = rk4_step(&mut f, 0.0, &x, 0.025 / tau);
                }
                let e: f64 = StandardNormal.sample(&mut rng);
                (k as f64 * 0.1, x[1] + e / model.scales.t0)
            })
            .collect()
    }

    const AT_U: fn(f64) -> Input = |u| (u, f64::NEG_INFINITY, u);

    /// The copy is the estimator: the same step gives the same bits; the two hypotheses with
    /// the same input never part, and the evidence never reaches its threshold.
    #[test]
    fn the_copy_is_exact_and_identical_hypotheses_gather_no_evidence() {
        let (mut est, model) = estimator();
        let samples = plant(&model, 1.0, 3000, 1);
        for &(t, y) in &samples[..100] {
            est.handle_sample(t, 1.0, y).unwrap();
        }
        let mut bank = Bank::new(&est, model.scales.t0);
        for &(t, y) in &samples[100..] {
            let o = bank.step(&mut est, t, (AT_U(1.0), AT_U(1.0)), y, true, None).unwrap();
            let other = bank.other().unwrap().estimate();
            assert_eq!(est.estimate(), other, "t {t}");
            assert!(o.innovation.is_finite());
        }
        let c = bank.counts();
        assert_eq!((c.episodes, c.switches, c.samples_two), (1, 0, 2900));
        assert_eq!(c.evidence, 0.0);
        // Agreement again: one filter, the reported input.
        bank.step(&mut est, 300.1, (AT_U(1.0), AT_U(1.0)), 0.0, false, None).unwrap();
        assert!(bank.other().is_none() && !bank.counts().active);
    }

    /// A plant at no cooling (u = 0) whose read-back says so, the commands at U^d (u = 1):
    /// the commanded hypothesis drives first, the reported one takes over once the samples
    /// bear it out (1 K noise: 5.5 s), and the estimate is then the one that
    /// integrated the truth all along; a later episode starts with it.
    #[test]
    fn the_hypothesis_the_samples_bear_out_takes_over() {
        let (mut est, model) = estimator();
        let mut bank = Bank::new(&est, model.scales.t0);
        let samples = plant(&model, 0.0, 600, 2);
        let mut truth = est.clone();
        let mut switched_at = None;
        for &(t, y) in &samples {
            bank.step(&mut est, t, (AT_U(1.0), AT_U(0.0)), y, true, None).unwrap();
            let undecided = bank.counts().switches == 0;
            assert_eq!(bank.counts().driver == Hypothesis::Commanded, undecided, "t {t}");
            truth.handle_sample(t, 0.0, y).unwrap();
            if bank.counts().switches > 0 && switched_at.is_none() {
                switched_at = Some(t);
            }
        }
        let at = switched_at.expect("the reported U took over");
        assert!(at < 10.0, "after {at} s");
        assert_eq!(bank.counts().switches, 1);
        assert_eq!(est.estimate(), truth.estimate(), "the filter of the reported U all along");
        bank.end();
        bank.step(&mut est, 60.1, (AT_U(1.0), AT_U(0.0)), samples[599].1, true, None).unwrap();
        assert_eq!(bank.counts().driver, Hypothesis::Reported, "what the evidence chose");
        bank.new_session();
        assert_eq!(bank.counts().driver, Hypothesis::Reported);
        bank.step(&mut est, 60.2, (AT_U(1.0), AT_U(0.0)), samples[599].1, true, None).unwrap();
        assert_eq!(bank.counts().driver, Hypothesis::Commanded, "a new plant: the commands first");
    }
}
