//! The estimator tuned to its sensor (issue: as good as the best hand-tuned EKF, without hand
//! tuning): R from the sensor's declared noise or from the innovations, a non-singular P(0)
//! for the service. In simulated time, seeded, exact.

use cstrctl::core::config::{
    AdaptiveNoiseSpec, FilterSpec, MeasurementNoiseSpec, P0Sd, P0Spec, ProcessNoiseGateSpec,
    Validator,
};
use cstrctl::core::estimator::ProcessNoiseGate;
use cstrctl::core::filter::FilterForm;
use cstrctl::core::noise::NoiseModel;
use cstrctl::offline::scenario::{CaseSpec, Scenario};
use cstrctl::offline::{sim, sweep};

/// One open-loop case of the estimation benchmark (U = U^d, x̂(0) at the desired state)
/// with `filter` and additive Gaussian noise of `sigma_k`.
fn gaussian_case(filter: FilterSpec, sigma_k: f64, seed: u64) -> CaseSpec {
    let s = Scenario::load("estimation-benchmark").unwrap();
    CaseSpec {
        name: "gaussian".into(),
        noise: NoiseModel::Gaussian { sigma_k },
        seed,
        filter,
        ..s.cases[0].clone()
    }
}

fn shipped_filter() -> FilterSpec {
    Scenario::load("estimation-benchmark").unwrap().cases[0].filter.clone()
}

/// With additive noise of known σ and the shipped (adaptive) settings, the estimate of R
/// converges to the true variance within a factor of 2, whatever σ: the initial 50 K is
/// forgotten within the window. Checked at the end of the run and as the mean over its
/// last 100 s.
#[test]
fn the_adaptive_r_converges_to_the_true_noise_variance() {
    for (sigma_k, seed) in [(46.0, 1), (10.0, 2), (2.0, 3)] {
        let run = sim::run_case(&gaussian_case(shipped_filter(), sigma_k, seed)).unwrap();
        let end = run.summary.estimation.final_measurement_sd_k;
        let tail: Vec<f64> = run
            .records
            .iter()
            .filter(|r| r.t_s >= 400.0)
            .map(|r| r.estimate.measurement_sd_k)
            .collect();
        let mean_var = tail.iter().map(|s| s * s).sum::<f64>() / tail.len() as f64;
        for (what, var) in [("final", end * end), ("mean of the last 100 s", mean_var)] {
            let ratio = var / (sigma_k * sigma_k);
            assert!(
                (0.5..=2.0).contains(&ratio),
                "σ = {sigma_k} K: {what} R̂ is {ratio:.3} × the true variance"
            );
        }
        assert_eq!(run.summary.filter_failures, 0);
        // It did move: the initial guess was 50 K.
        let first = run.records[0].estimate.measurement_sd_k;
        assert_eq!(first, 50.0, "the configured initial σ until the window has data");
    }
}

/// A declared σ is used as given: the filter's R is (σ/T0)² on every sample, and the run is
/// bit for bit the one with that R written as `filter.r`.
#[test]
fn a_declared_sigma_is_used_as_given() {
    let sigma_k = 12.5;
    let declared = FilterSpec {
        measurement_noise: Some(MeasurementNoiseSpec {
            sd_k: Some(sigma_k),
            ..MeasurementNoiseSpec::default()
        }),
        ..shipped_filter()
    };
    let a = sim::run_case(&gaussian_case(declared, sigma_k, 4)).unwrap();
    assert!(
        a.records.iter().all(|r| (r.estimate.measurement_sd_k - sigma_k).abs() < 1e-12),
        "R is the declared one throughout"
    );
    let t0 = a.model.scales.t0;
    // The same R as `filter.r`; its monitor told the same σ (without a measurement_noise the
    // monitor's default is 46 K), so that nothing but where R comes from differs.
    let mut fixed =
        FilterSpec { measurement_noise: None, r: Some((sigma_k / t0).powi(2)), ..shipped_filter() };
    if let Some(c) = &mut fixed.consistency {
        c.measurement_sd_k = Some(sigma_k);
    }
    let b = sim::run_case(&gaussian_case(fixed, sigma_k, 4)).unwrap();
    assert_eq!(a.records.len(), b.records.len());
    for (x, y) in a.records.iter().zip(&b.records) {
        assert_eq!(x.estimate, y.estimate, "t = {} s", x.t_s);
    }
}

/// A multiplicative declared noise follows the estimate and its uncertainty: error model
/// II's 5 % of |T − T^d|, taken at E[(T − T^d)²], gives a σ that shrinks as the estimate
/// nears T^d and P falls, down to `min_sd_k`.
#[test]
fn a_relative_noise_follows_the_estimate_down_to_its_floor() {
    let spec = FilterSpec {
        measurement_noise: Some(MeasurementNoiseSpec {
            relative: Some(0.05),
            relative_to: cstrctl::core::config::RelativeTo::Desired,
            min_sd_k: 0.2,
            ..MeasurementNoiseSpec::default()
        }),
        ..shipped_filter()
    };
    let case =
        CaseSpec { noise: NoiseModel::ModelII { sigma: 0.5 }, ..gaussian_case(spec, 0.0, 1) };
    let run = sim::run_case(&case).unwrap();
    let m = run.model;
    // R is set from the estimate before each sample and its variance (E[(T − T^d)²] =
    // (T̂ − T^d)² + P22 T0²); a record holds the estimate after its sample, so each σ is
    // compared with the previous record's estimate.
    for w in run.records.windows(2) {
        let dt_hat = (m.temperature(w[0].estimate.x[1]) - m.scales.t_d).abs();
        let var_k2 = w[0].estimate.p_diag[1] * m.scales.t0 * m.scales.t0;
        let want = (0.05 * (dt_hat * dt_hat + var_k2).sqrt()).max(0.2);
        assert!(
            (w[1].estimate.measurement_sd_k - want).abs() < 1e-9 * want.max(1.0),
            "t = {} s: σ {} K, want {want} K",
            w[1].t_s,
            w[1].estimate.measurement_sd_k
        );
    }
    assert_eq!(run.records.last().unwrap().estimate.measurement_sd_k, 0.2, "at the floor");
}

/// The benchmark the issue sets: on `estimation-benchmark` (the shipped settings, no
/// per-case tuning) over seeds 1..20, the median RMS |T̂ − T| over 50–500 s at or below the
/// best hand-tuned EKF under error model I and within 1.5× under model II, with no filter
/// failure; with error model II's noise declared (5 % of |T − T^d|, no adaptive R), at or
/// below the EKF. The EKF figures (0.227 K and 0.00545 K over seeds 1..20, the best of a
/// grid of R, Q and P(0) settings of filterpy's ExtendedKalmanFilter on the same measurement
/// sequences) are those of docs/PERFORMANCE.md, "5. Against a reference EKF"
/// (bench/results/2026-12-15-ekf-compare.md; bench/ekf_compare.py). Measured here: 0.202 K
/// (0.89×), 0.00766 K (1.41×) and declared 0.00493 K (0.905×); over seeds 1..50 against that
/// run's EKF: 0.91×, 1.26× and 0.86× (docs/ESTIMATOR.md, "Past the best EKF").
#[test]
fn the_shipped_estimator_matches_the_best_hand_tuned_ekf() {
    const BEST_EKF_K: [(&str, f64, f64); 2] = [("model-I", 0.227, 1.0), ("model-II", 0.00545, 1.5)];
    let s = Scenario::load("estimation-benchmark").unwrap();
    let w = sweep::run(&s, 1..=20, 2).unwrap();
    for (name, ekf, factor) in BEST_EKF_K {
        let c = w.cases.iter().find(|c| c.name == name).unwrap();
        assert_eq!(c.filter_failures, 0, "{name}");
        let rms = c.rms_estimation_error_k.median;
        assert!(rms <= factor * ekf, "{name}: median RMS {rms} K against {factor} × {ekf} K");
    }
    let mut declared = s.clone();
    declared.cases.retain(|c| c.name == "model-II");
    declared.cases[0].filter.measurement_noise = Some(MeasurementNoiseSpec {
        relative: Some(0.05),
        relative_to: cstrctl::core::config::RelativeTo::Desired,
        min_sd_k: 0.01,
        ..MeasurementNoiseSpec::default()
    });
    let d = sweep::run(&declared, 1..=20, 2).unwrap();
    assert_eq!(d.cases[0].filter_failures, 0);
    let rms = d.cases[0].rms_estimation_error_k.median;
    assert!(rms <= 0.00545, "model II, noise declared: median RMS {rms} K against 0.00545 K");
    // And the paper's settings on the same samples are what the comparison starts from
    // (issue: 0.352 K and 0.468 K): the shipped ones are better under both models.
    let p = sweep::run(&Scenario::load("paper-estimation").unwrap(), 1..=20, 2).unwrap();
    for name in ["model-I", "model-II"] {
        let shipped = w.cases.iter().find(|c| c.name == name).unwrap().rms_estimation_error_k;
        let paper = p.cases.iter().find(|c| c.name == name).unwrap().rms_estimation_error_k;
        assert!(shipped.median < paper.median, "{name}: {shipped:?} against {paper:?}");
    }
}

/// The closed-loop effect (scenario tuned-control): the tuned estimator under error model I
/// follows the deterministic loop at least as closely as the paper's filter, median over
/// seeds.
#[test]
fn the_tuned_estimator_in_the_closed_loop() {
    let s = Scenario::load("tuned-control").unwrap();
    let w = sweep::run(&s, 1..=20, 2).unwrap();
    let ratio = |n: &str| {
        let c = w.cases.iter().find(|c| c.name == n).unwrap();
        assert_eq!(c.filter_failures, 0, "{n}");
        c.ise_ratio_to_deterministic.unwrap()
    };
    for m in ["model-I", "model-II"] {
        let (tuned, paper) = (ratio(&format!("{m}-tuned")), ratio(&format!("{m}-filtered")));
        assert!(tuned.median <= paper.median, "{m}: tuned {tuned:?}, paper {paper:?}");
        assert!(tuned.median < 1.05, "{m}: {tuned:?}");
    }
}

/// Bad settings get errors that name the field and what is allowed.
#[test]
fn measurement_noise_settings_are_validated() {
    let errors = |f: &FilterSpec| {
        let mut v = Validator::default();
        f.validate(&mut v, "filter.", true);
        v.errors.iter().map(|e| format!("{}: {}", e.field, e.allowed)).collect::<Vec<_>>()
    };
    let adaptive = MeasurementNoiseSpec {
        adaptive: Some(AdaptiveNoiseSpec::default()),
        ..MeasurementNoiseSpec::default()
    };
    let has = |errs: &[String], field: &str, allowed: &str| {
        assert!(
            errs.iter().any(|e| e.starts_with(field) && e.contains(allowed)),
            "{field} / {allowed}: {errs:?}"
        )
    };
    // Adaptive needs the discrete update's innovations.
    let e = errors(&FilterSpec {
        form: FilterForm::Continuous,
        measurement_noise: Some(adaptive.clone()),
        ..shipped_filter()
    });
    has(&e, "filter.measurement_noise.adaptive", "continuous-discrete");
    // Declared and adaptive at once.
    let e = errors(&FilterSpec {
        measurement_noise: Some(MeasurementNoiseSpec { sd_k: Some(5.0), ..adaptive.clone() }),
        ..shipped_filter()
    });
    has(&e, "filter.measurement_noise.adaptive", "not both");
    // Neither.
    let e = errors(&FilterSpec {
        measurement_noise: Some(MeasurementNoiseSpec::default()),
        ..shipped_filter()
    });
    has(&e, "filter.measurement_noise.sd_k", "at least one of");
    // R given twice.
    let e = errors(&FilterSpec { r: Some(1.0), ..shipped_filter() });
    has(&e, "filter.r", "either filter.r or");
    // Out of range.
    let e = errors(&FilterSpec {
        measurement_noise: Some(MeasurementNoiseSpec {
            sd_k: Some(-1.0),
            relative: Some(2.0),
            ..MeasurementNoiseSpec::default()
        }),
        ..shipped_filter()
    });
    has(&e, "filter.measurement_noise.sd_k", "[0, 1000]");
    has(&e, "filter.measurement_noise.relative", "[0, 1]");
    let e = errors(&FilterSpec {
        measurement_noise: Some(MeasurementNoiseSpec {
            adaptive: Some(AdaptiveNoiseSpec {
                initial_sd_k: 50.0,
                window_samples: 3,
                start_confidence: Some(1.5),
            }),
            ..MeasurementNoiseSpec::default()
        }),
        ..shipped_filter()
    });
    has(&e, "filter.measurement_noise.adaptive.window_samples", "10");
    has(&e, "filter.measurement_noise.adaptive.start_confidence", "(0.5, 0.9999]");
    // The process-noise gate: only with a process noise to gate, and in range.
    let e = errors(&FilterSpec {
        process_noise: vec![],
        process_noise_gate: Some(ProcessNoiseGateSpec::default()),
        ..shipped_filter()
    });
    has(&e, "filter.process_noise_gate", "non-zero filter.process_noise");
    let e = errors(&FilterSpec {
        process_noise_gate: Some(ProcessNoiseGateSpec { window_samples: 3, autocorrelation: 0.7 }),
        ..shipped_filter()
    });
    has(&e, "filter.process_noise_gate.window_samples", "10");
    has(&e, "filter.process_noise_gate.autocorrelation", "0.5");
    // P(0) as standard deviations: one per estimated parameter.
    let e = errors(&FilterSpec {
        estimate: vec!["k".into()],
        p0: P0Spec::Sd(P0Sd {
            concentration_sd_mol_cm3: 2e-7,
            temperature_sd_k: 35.0,
            parameter_sd: vec![],
        }),
        consistency: None,
        ..shipped_filter()
    });
    has(&e, "filter.p0.parameter_sd", "1 numbers");
    assert!(errors(&shipped_filter()).is_empty(), "{:?}", errors(&shipped_filter()));
}

/// The service's default P(0) is not singular (the paper's 2·𝟙 is rank one), and is the
/// one the shipped config states in physical units.
#[test]
fn the_shipped_p0_is_not_singular() {
    let f = shipped_filter();
    let P0Spec::Sd(sd) = &f.p0 else { panic!("the shipped P(0) is given as σ: {:?}", f.p0) };
    let m = cstrctl::core::model::cstr::CstrPhysical::default().groups();
    let p = f.p0.matrix(2, m.scales.c0, m.scales.t0);
    let eig = p.clone().symmetric_eigenvalues();
    assert!(eig.iter().all(|e| *e > 0.0), "{p}");
    assert!((p[(1, 1)].sqrt() * m.scales.t0 - sd.temperature_sd_k).abs() < 1e-9);
    assert!(matches!(f.form, FilterForm::ContinuousDiscrete));
}

/// Standard normal deviates from a fixed seed (SplitMix64 and Box–Muller): the gate's tests
/// need a known white sequence, not a particular generator.
fn normals(seed: u64, n: usize) -> Vec<f64> {
    let mut state = seed;
    let mut next = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let (a, b) = (next().max(f64::MIN_POSITIVE), next());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        })
        .collect()
}

/// The process-noise gate is shut while the innovations are white (a model that fits) and
/// opens when consecutive innovations are alike (a model error), fully at twice the
/// threshold; a consistency inflation opens it for one window whatever ρ says.
#[test]
fn the_process_noise_gate_opens_on_correlated_innovations_only() {
    for seed in 1..=5 {
        let mut g = ProcessNoiseGate::new(300, 0.2);
        let z = normals(seed, 20_000);
        let open = z.iter().filter(|z| g.observe(**z) > 0.0).count();
        // ρ of white noise over 300 samples has σ ≈ 0.06: above 0.2 (3.5 σ) rarely.
        assert!(open < 200, "seed {seed}: open on {open} of 20000 white samples");
        // AR(1) with ρ = 0.6: all of Qn once the window has seen it.
        let mut prev = 0.0;
        let mut last = 0.0;
        for (k, e) in normals(seed + 100, 2000).iter().enumerate() {
            prev = 0.6 * prev + 0.8 * e;
            last = g.observe(prev);
            if k >= 1000 {
                assert_eq!(last, 1.0, "seed {seed}, sample {k}: correlated, scale {last}");
            }
        }
        assert_eq!(last, 1.0);
        // An inflation holds it open for the window, then ρ decides again.
        let mut g = ProcessNoiseGate::new(300, 0.2);
        let w = normals(seed + 200, 2000);
        for z in &w[..1000] {
            g.observe(*z);
        }
        assert_eq!(g.open(), 1.0);
        let held = w[1000..1300].iter().filter(|z| g.observe(**z) == 1.0).count();
        assert_eq!(held, 300, "seed {seed}");
        let after = w[1300..].iter().filter(|z| g.observe(**z) > 0.0).count();
        assert!(after < 50, "seed {seed}: {after} of 700 open after the hold");
    }
}

/// Shut from the start: for its first 30 samples the gate has no estimate of ρ and applies
/// no process noise; a non-finite innovation changes nothing.
#[test]
fn the_process_noise_gate_starts_shut() {
    let mut g = ProcessNoiseGate::new(300, 0.2);
    for k in 0..29 {
        assert_eq!(g.observe(1.0), 0.0, "sample {k}");
    }
    assert_eq!(g.observe(f64::NAN), 0.0);
    // 30 equal innovations are perfectly alike: ρ = 1 − 1/30, far above 0.2.
    assert_eq!(g.observe(1.0), 1.0);
}
