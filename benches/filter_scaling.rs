//! How the cost of one filter sample interval grows with the dimension n: the filter of paper
//! Eqs. (16)–(17) (n(n+3)/2 equations) integrated over Δτ = 0.001 (a 0.1 s sample period) on
//! a cascade of CSTRs with only the last temperature measured, at n = 4, 6, 10, 20 (2, 3, 5,
//! 10 tanks; 14, 27, 65, 230 equations), and on the single CSTR at n = 2 for reference; with
//! RK4 (one step) and adaptive Kutta–Merson (atol 1e-8, rtol 1e-6).
//!
//! Every case starts at the steady state for u = 1 with P(0) = 0.1·I and sees a deterministic
//! pseudo-noise measurement, ±0.1 (±35 K) about the steady temperature of the measured tank.
//! After each case the integrator's right-hand-side evaluations per interval are printed (the
//! work Merson chose; RK4 does 4) with the number of filter failures (reset to x(0), P(0)).
//!
//! Run: `cargo bench --bench filter_scaling`; names: `filter scaling n=<n> <rk4|merson>`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use cstrctl::core::filter::{Filter, FilterForm, FilterSettings};
use cstrctl::core::integrate::IntegratorConfig;
use cstrctl::core::model::Model;
use cstrctl::core::model::cascade::Cascade;
use cstrctl::core::model::cstr::{Cstr, CstrPhysical};
use nalgebra::{SMatrix, SVector, Vector1};

const DT: f64 = 0.001;

fn settings<const N: usize>(integrator: IntegratorConfig) -> FilterSettings<N, 1> {
    FilterSettings {
        form: FilterForm::Continuous,
        m: SMatrix::<f64, 1, 1>::new(20.0),
        r: SMatrix::<f64, 1, 1>::new(50.0),
        process_noise: SMatrix::zeros(),
        integrator,
        sample_period: DT,
        max_step: 0.01,
        max_gap: 1e9,
        p_max: 1e6,
    }
}

/// Samples between restarts of the filter's clock at τ = 0 (with its estimate and P kept).
/// Criterion runs millions of intervals; left to grow to τ ~ 1e4 the sample times carry
/// round-off above the filter's 1e-9·Δτ tolerance for "the hold starts at the filter's time",
/// and it would then integrate a spurious sliver of prediction before each hold.
const REBASE: u64 = 10_000;

fn interval<Mdl: Model<N, 1, 1>, const N: usize>(
    c: &mut Criterion,
    name: &str,
    model: Mdl,
    x0: SVector<f64, N>,
    integrator: IntegratorConfig,
) {
    let p0 = SMatrix::<f64, N, N>::identity() * 0.1;
    let y0 = model.h(&x0)[0];
    let mut f = Filter::new(model, settings::<N>(integrator), 0.0, x0, p0).expect("a PSD P(0)");
    let prior = *f.state();
    let u = Vector1::new(1.0);
    let (mut total, mut k, mut resets, mut evaluations) = (0u64, 0u64, 0u64, 0u64);
    c.bench_function(name, |b| {
        b.iter(|| {
            total += 1;
            k += 1;
            if k > REBASE {
                evaluations += f.integrator_stats().evaluations;
                let s = *f.state();
                f.reinitialize(0.0, s);
                k = 1;
            }
            // The pseudo-noise of benches/filter.rs, about the measured steady temperature.
            let e = 0.1 * (((total.wrapping_mul(2654435761) >> 8) % 2001) as f64 / 1000.0 - 1.0);
            let t = k as f64 * DT;
            if f.handle_sample(t, &u, &Vector1::new(black_box(y0 + e))).is_err() {
                resets += 1;
                evaluations += f.integrator_stats().evaluations;
                f.reinitialize(t, prior);
            }
            black_box(f.state().x[0])
        })
    });
    evaluations += f.integrator_stats().evaluations;
    let per = evaluations as f64 / total.max(1) as f64;
    eprintln!(
        "{name}: {per:.3} rhs evaluations per interval over {total} intervals, {resets} resets"
    );
}

fn both<Mdl: Model<N, 1, 1> + Copy, const N: usize>(
    c: &mut Criterion,
    model: Mdl,
    x0: SVector<f64, N>,
) {
    let rk4 = IntegratorConfig::Rk4 { substeps: 1 };
    let merson = IntegratorConfig::Merson { atol: 1e-8, rtol: 1e-6, max_steps: 1000 };
    interval(c, &format!("filter scaling n={N} rk4"), model, x0, rk4);
    interval(c, &format!("filter scaling n={N} merson"), model, x0, merson);
}

fn cascade<const TANKS: usize, const N: usize>(c: &mut Criterion, tank: Cstr) {
    let model = Cascade::<TANKS, N>::new(tank).expect("NX = 2·TANKS");
    let x0 = model.steady_state(1.0).expect("steady state at u = 1");
    both(c, model, x0);
}

fn filter_scaling(c: &mut Criterion) {
    let m = CstrPhysical::default().groups();
    // The single CSTR at its desired state (x = 0 at u = 1), for reference.
    both(c, m, m.steady_states(1.0)[2]);
    cascade::<2, 4>(c, m);
    cascade::<3, 6>(c, m);
    cascade::<5, 10>(c, m);
    cascade::<10, 20>(c, m);
}

criterion_group!(benches, filter_scaling);
criterion_main!(benches);
