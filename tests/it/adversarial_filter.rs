//! The filter and the control law under inputs no plant would send (issue #5, "Faults"):
//! time steps backwards, zero, huge or not finite, and temperatures far outside the model:
//! a step is taken or refused, the estimate stays finite, and the law's output stays in
//! bounds.

use crate::support::{core_filter_specs, model};
use cstrctl::core::config::{ControlSpec, FilterSpec, P0Spec};
use cstrctl::core::estimator::Estimator;
use nalgebra::Vector2;
use proptest::prelude::*;

/// How the next sample's plant time relates to the plant's clock.
#[derive(Debug, Clone, Copy)]
enum Step {
    Normal,
    Zero,
    Back(f64),
    Ahead(f64),
    Absolute(f64),
}

fn step() -> impl Strategy<Value = Step> {
    prop_oneof![
        6 => Just(Step::Normal),
        1 => Just(Step::Zero),
        1 => prop_oneof![0.0..10.0, any::<f64>()].prop_map(Step::Back),
        1 => prop_oneof![0.0..120.0, Just(1e9), Just(1e300), Just(f64::MAX)].prop_map(Step::Ahead),
        1 => prop_oneof![any::<f64>(), Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY)]
            .prop_map(Step::Absolute),
    ]
}

fn input() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => proptest::sample::select(vec![0.0, 1.0, 3.0]),
        2 => any::<f64>(),
        1 => -10.0..10.0,
        1 => proptest::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e300]),
    ]
}

fn measurement() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -0.1..0.1,
        2 => any::<f64>(),
        1 => -20.0..20.0,
        1 => proptest::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e300, f64::MAX]),
    ]
}

/// The filter's own properties also run k and θ estimated, with process noise.
fn filter_specs() -> impl Strategy<Value = FilterSpec> {
    let mut specs = core_filter_specs();
    specs.push(FilterSpec {
        estimate: vec!["k".into(), "theta".into()],
        p0: P0Spec::Matrix(vec![
            vec![1.0, 0.0, 0.0, 0.0],
            vec![0.0, 1.0, 0.0, 0.0],
            vec![0.0, 0.0, 1.0, 0.0],
            vec![0.0, 0.0, 0.0, 1.0],
        ]),
        process_noise: vec![1e-6; 4],
        ..FilterSpec::default()
    });
    proptest::sample::select(specs)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// The estimator driven with arbitrary times, inputs and measurements, re-initialised from
    /// the last good estimate on every error as the daemon does: after every step the estimate
    /// (x̂, the parameters, the diagonal of P) is finite with a positive diagonal, a refused
    /// step leaves the estimate as it was, and the bang-bang law on it gives a finite u inside
    /// [u_*, u*].
    #[test]
    fn prop_the_filter_never_yields_a_non_finite_estimate_or_control(
        spec in filter_specs(),
        steps in proptest::collection::vec((step(), input(), measurement()), 1..120),
    ) {
        let m = model();
        let mut est = Estimator::new(&spec, m, Vector2::zeros(), 0.1).unwrap();
        let law = ControlSpec::default().law(&m);
        let mut clock = 0.0f64;
        for (s, u, y) in steps {
            let t = match s {
                Step::Normal => { clock += 0.1; clock }
                Step::Zero => clock,
                Step::Back(d) => clock - d,
                Step::Ahead(d) => clock + d,
                Step::Absolute(t) => t,
            };
            let before = est.estimate();
            match est.handle_sample(t, u, y) {
                Ok(_) => {}
                Err(_) => {
                    prop_assert_eq!(est.estimate(), before, "a refused step changed the estimate");
                    est.reset_keep_estimate(t);
                }
            }
            let e = est.estimate();
            let n = 2 + e.n_params;
            prop_assert!(e.x.iter().all(|v| v.is_finite()), "x̂ {:?} after ({:?}, {}, {})", e.x, s, u, y);
            prop_assert!(e.params[..e.n_params].iter().all(|v| v.is_finite()), "{:?}", e);
            prop_assert!(e.p_diag[..n].iter().all(|v| v.is_finite() && *v >= 0.0), "P {:?}", e.p_diag);
            let (_, uc) = law.compute(&est.control_model(), &Vector2::new(e.x[0], e.x[1]));
            prop_assert!(
                uc[0].is_finite() && uc[0] >= law.lower[0] && uc[0] <= law.upper[0],
                "u = {} outside [{}, {}]", uc[0], law.lower[0], law.upper[0]
            );
        }
    }
}

/// The property test above would pass trivially if every adversarial step failed before
/// touching the filter. It does not: with ordinary inputs the filter accepts and moves, and a
/// poisoned measurement is refused without moving it.
#[test]
fn the_filter_accepts_ordinary_samples_and_refuses_poisoned_ones() {
    let m = model();
    let mut est = Estimator::new(&FilterSpec::default(), m, Vector2::zeros(), 0.1).unwrap();
    let x0 = est.estimate();
    for k in 1..=20 {
        est.handle_sample(k as f64 * 0.1, 1.0, -0.02).unwrap();
    }
    let x1 = est.estimate();
    assert_ne!(x0.x, x1.x, "the filter moved");
    let mut t = 2.0;
    for (u, y) in [(1.0, f64::NAN), (1.0, f64::INFINITY), (1.0, 1e300), (f64::NAN, 0.0)] {
        t += 0.1;
        let before = est.estimate();
        assert!(est.handle_sample(t, u, y).is_err(), "u {u}, y {y} accepted");
        assert_eq!(est.estimate(), before, "refused, unchanged");
        est.reset_keep_estimate(t);
        assert_eq!(est.estimate().x, x1.x, "the reset keeps the estimate");
    }
    est.handle_sample(t + 0.1, 1.0, -0.02).unwrap();
    assert_ne!(est.estimate().x, x1.x, "and it moves on");
}
