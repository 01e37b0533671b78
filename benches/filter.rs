//! Cost of one sample interval of the filter (paper Eqs. 16–17 integrated over Δτ = 0.001,
//! i.e. a 0.1 s sample period), for n = 2 (c, T) and n = 3 (c, T, k: the paper's nine
//! equations), with RK4 (one step) and adaptive Kutta–Merson.
//!
//! And one sample of the whole estimator as the shipped controller config configures it
//! (continuous-discrete EKF with the adaptive R, process noise and the consistency monitor),
//! at n = 2 and with k estimated (n = 3).
//!
//! Run: `cargo bench --bench filter`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use cstrctl::core::filter::{Filter, FilterForm, FilterSettings};
use cstrctl::core::integrate::IntegratorConfig;
use cstrctl::core::model::Model;
use cstrctl::core::model::augmented::Augmented;
use cstrctl::core::model::cstr::{CstrPhysical, param};
use nalgebra::{SMatrix, SVector, Vector1, Vector2};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

fn settings<const N: usize>(integrator: IntegratorConfig) -> FilterSettings<N, 1> {
    FilterSettings {
        form: FilterForm::Continuous,
        m: SMatrix::<f64, 1, 1>::new(20.0),
        r: SMatrix::<f64, 1, 1>::new(50.0),
        process_noise: SMatrix::zeros(),
        integrator,
        sample_period: 0.001,
        max_step: 0.01,
        max_gap: 1e9,
        p_max: 1e6,
    }
}

fn interval<Mdl: Model<N, 1, 1>, const N: usize>(
    c: &mut Criterion,
    name: &str,
    model: Mdl,
    x0: SVector<f64, N>,
    p0: SMatrix<f64, N, N>,
    integrator: IntegratorConfig,
) {
    let mut f = Filter::new(model, settings::<N>(integrator), 0.0, x0, p0).expect("a PSD P(0)");
    let prior = *f.state();
    let u = Vector1::new(1.0);
    let mut k = 0u64;
    c.bench_function(name, |b| {
        b.iter(|| {
            k += 1;
            // A deterministic pseudo-noise around the steady state, ±0.1 (±35 K).
            let y = 0.1 * (((k.wrapping_mul(2654435761) >> 8) % 2001) as f64 / 1000.0 - 1.0);
            let r = f.handle_sample(k as f64 * 0.001, &u, &Vector1::new(black_box(y)));
            if r.is_err() {
                f.reinitialize(k as f64 * 0.001, prior);
            }
            black_box(f.state().x[0])
        })
    });
}

fn filter_interval(c: &mut Criterion) {
    let m = CstrPhysical::default().groups();
    let rk4 = IntegratorConfig::Rk4 { substeps: 1 };
    let merson = IntegratorConfig::Merson { atol: 1e-8, rtol: 1e-6, max_steps: 1000 };
    let x0 = Vector2::new(0.030668, -0.057143);
    let a = Augmented::<_, 2, 3>::new(m, &[param::K]).unwrap();
    let mut z0 = a.augment(&x0);
    z0[2] = 0.3;
    // The paper's table, k̂(0) = 0.3.
    let p3 = SMatrix::<f64, 3, 3>::new(1.0, -1.0, -1.0, -1.0, 12.0, -2.0, -1.0, -2.0, 25.0);
    interval(c, "filter interval n=2 rk4", m, Vector2::zeros(), SMatrix::repeat(2.0), rk4);
    interval(c, "filter interval n=2 merson", m, Vector2::zeros(), SMatrix::repeat(2.0), merson);
    interval(c, "filter interval n=3 rk4", a, z0, p3, rk4);
    interval(c, "filter interval n=3 merson", a, z0, p3, merson);
}

fn shipped_estimator(c: &mut Criterion) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/controller.json");
    let shipped = cstrctl::runtime::controller::ControllerSetup::load(std::path::Path::new(path))
        .expect("the shipped controller config")
        .into_config()
        .filter;
    let m = CstrPhysical::default().groups();
    let mut with_k = shipped.clone();
    with_k.estimate = vec!["k".into()];
    if let cstrctl::core::config::P0Spec::Sd(sd) = &mut with_k.p0 {
        sd.parameter_sd = vec![0.1];
    }
    with_k.process_noise.push(1e-7);
    with_k.consistency =
        with_k.consistency.map(|c| cstrctl::core::config::ConsistencySpec { inflate_p: None, ..c });
    // Two inputs about the design point (x = 0), ±0.1 (±35 K): a hashed sequence whose
    // consecutive values are strongly correlated (a sawtooth; the innovations are too, so the
    // process-noise gate, where configured, is open and Qn applied at every sample: the most
    // work a sample can take), and white noise of the same spread (σ 0.1/√3), as a sensor
    // gives (the gate shut).
    let sawtooth = || -> Box<dyn FnMut(u64) -> f64> {
        Box::new(|k: u64| 0.1 * (((k.wrapping_mul(2654435761) >> 8) % 2001) as f64 / 1000.0 - 1.0))
    };
    let white = || -> Box<dyn FnMut(u64) -> f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        Box::new(move |_| {
            0.1 / 3f64.sqrt() * Distribution::<f64>::sample(&StandardNormal, &mut rng)
        })
    };
    let cases = [
        ("estimator sample shipped n=2", &shipped, sawtooth()),
        ("estimator sample shipped n=3", &with_k, sawtooth()),
        ("estimator sample shipped white noise n=2", &shipped, white()),
        ("estimator sample shipped white noise n=3", &with_k, white()),
    ];
    for (name, spec, mut input) in cases {
        let mut e = cstrctl::core::estimator::Estimator::new(spec, m, Vector2::zeros(), 0.1)
            .expect("a valid filter spec");
        let mut k = 0u64;
        c.bench_function(name, |b| {
            b.iter(|| {
                k += 1;
                let y = input(k);
                let t = k as f64 * 0.1;
                if e.handle_sample(t, 1.0, black_box(y)).is_err() {
                    e.reset_keep_estimate(t);
                }
                black_box(e.estimate().x[0])
            })
        });
    }
}

criterion_group!(benches, filter_interval, shipped_estimator);
criterion_main!(benches);
