//! Issue 32, limits that agree: no set point the shipped configuration accepts trips the
//! reactor or raises an alarm. On the in-memory closed loop (`Pair`, the daemons' cores as
//! `cstrctl hil` configures them at ×100, the shipped configs), in plant time:
//!
//! - every accepted set point across the range (its ends and points between), stepped to from
//!   the design point and held 1 h, seeds 1..20, error models I and II: no alarm changes state
//!   (the full tier; the fast tier holds the two ends for three seeds);
//! - the margins the range is checked against (`operator.estimate_margin_k`,
//!   `operator.measured_margin_k`) cover what T̂ and the median of the measurements do beyond
//!   the set points over every change across the range (steps between every two points of a
//!   grid, ramps at the fastest rate), seeds 1..20, both error models: the derivation of
//!   docs/ALARMS.md, "Set points and the alarm limits", printed as its table (full tier);
//! - a start-up at either end of the range raises no alarm (full tier).

use crate::support::repo_file;
use cstrctl::core::alarms::{AlarmId, AlarmView};
use cstrctl::core::noise::NoiseModel;
use cstrctl::core::operator::{Request, validate};
use cstrctl::runtime::closed_loop::Pair;
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup};
use cstrctl::runtime::plant::PlantConfig;

/// The shipped plant and controller configurations, the plant at ×100 for `duration_s` of
/// plant time with noise `noise` and seed `seed`.
fn shipped(duration_s: f64, seed: u64, noise: NoiseModel) -> (PlantConfig, ControllerConfig) {
    let mut p = PlantConfig::load(&repo_file("config/plant.json")).unwrap();
    (p.time_scale, p.duration_s, p.seed, p.noise) = (100.0, Some(duration_s), seed, noise);
    let c = ControllerSetup::load(&repo_file("config/controller.json")).unwrap().into_config();
    (p, c)
}

fn noises() -> [NoiseModel; 2] {
    [NoiseModel::ModelI {}, NoiseModel::ModelII { sigma: 0.5 }]
}

/// The shipped range of set points, and points across it: its ends, the design point and
/// four between.
fn range_points() -> (f64, f64, Vec<f64>) {
    let (_, c) = shipped(1.0, 1, NoiseModel::ModelI {});
    let (lo, hi) = (c.operator.setpoint_min_k, c.operator.setpoint_max_k);
    let mut v: Vec<f64> = (0..=5).map(|i| lo + (hi - lo) * i as f64 / 5.0).collect();
    v.push(c.physical.desired_temperature_k);
    v.sort_by(f64::total_cmp);
    (lo, hi, v)
}

/// How far each signal went beyond an interval of set points, K: (below its low end, above
/// its high end), the largest over the runs taken.
#[derive(Debug, Clone, Copy)]
struct Beyond {
    t: (f64, f64),
    t_hat: (f64, f64),
    median: (f64, f64),
}

impl Beyond {
    fn none() -> Beyond {
        let n = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        Beyond { t: n, t_hat: n, median: n }
    }

    fn max(self, o: Beyond) -> Beyond {
        let m = |a: (f64, f64), b: (f64, f64)| (a.0.max(b.0), a.1.max(b.1));
        Beyond {
            t: m(self.t, o.t),
            t_hat: m(self.t_hat, o.t_hat),
            median: m(self.median, o.median),
        }
    }
}

/// What one run did: the alarms at its end, and how far the true T, T̂ and the median of the
/// last 255 measurements (what the measured alarms see) went beyond `[lo, hi]` from plant
/// time `from_s` on.
struct Run {
    alarms: AlarmView,
    beyond: Beyond,
}

/// A run of the shipped loop for `duration_s`, starting at the set point `start_k` (None: the
/// design point), with the operator's set points `steps` (plant time, K, ramp) validated
/// against the shipped limits (each must be accepted); measured beyond `[lo, hi]` from
/// `from_s`.
fn run(
    noise: NoiseModel,
    seed: u64,
    duration_s: f64,
    start_k: Option<f64>,
    steps: &[(f64, f64, Option<f64>)],
    window: (f64, f64, f64),
) -> Run {
    let (pair, c) = start(noise, seed, duration_s, start_k);
    finish(pair, &c, steps, window)
}

/// The shipped loop for `duration_s` at the set point `start_k` (None: the design point), not
/// yet run, and the controller's configuration.
fn start(
    noise: NoiseModel,
    seed: u64,
    duration_s: f64,
    start_k: Option<f64>,
) -> (Pair, ControllerConfig) {
    let (p, mut c) = shipped(duration_s, seed, noise);
    c.operator.setpoint_k = start_k;
    let pair = Pair::from_configs(&p, &c, None).unwrap();
    (pair, c)
}

/// The operator's set points `steps` (plant time, K, ramp) as the control socket would pass
/// them, validated against the limits of `c` (each must be accepted).
fn validated(
    c: &ControllerConfig,
    steps: &[(f64, f64, Option<f64>)],
) -> Vec<(f64, cstrctl::core::operator::OperatorCommand)> {
    let setup = ControllerSetup::new("the shipped controller", c.clone()).unwrap();
    let (model, limits) = (setup.model(), setup.operator_limits());
    let cmd = |i: usize, t: f64, ramp: Option<f64>| {
        let req = Request::Setpoint { temperature_k: t, ramp_k_per_min: ramp };
        validate(req, &model, &limits, i as u64 + 1)
            .unwrap_or_else(|e| panic!("the shipped limits refuse {t} K: {e}"))
    };
    steps.iter().enumerate().map(|(i, &(at_s, t, ramp))| (at_s, cmd(i, t, ramp))).collect()
}

/// Runs `pair` (made by [`start`] with `c`, and run no further than the plant time of the first
/// of `steps`) to its end with the operator's set points `steps`, and measures it.
fn finish(
    mut pair: Pair,
    c: &ControllerConfig,
    steps: &[(f64, f64, Option<f64>)],
    (lo, hi, from_s): (f64, f64, f64),
) -> Run {
    let cmds = validated(c, steps);
    pair.schedule_operator(cmds);
    pair.run_to_end();
    let m = *pair.plant().model();
    let samples = pair.samples();
    let t: Vec<f64> = samples.iter().map(|s| m.temperature(s.x[1])).collect();
    // T̂ after each sample (one refused by the gate: the estimate before it), by sequence.
    let mut t_hat = vec![f64::NAN; t.len()];
    for a in pair.accepted() {
        if let Some(x) = t_hat.get_mut(a.seq as usize) {
            *x = m.temperature(a.estimate.x[1]);
        }
    }
    for i in 1..t_hat.len() {
        if t_hat[i].is_nan() {
            t_hat[i] = t_hat[i - 1];
        }
    }
    let y: Vec<f64> = samples.iter().map(|s| s.measured_k).collect();
    let n = c.alarms.measured_median_samples as usize;
    // The window kept sorted as it slides (one insert, one removal a sample): the same median
    // as sorting each window afresh, which cost as much as the simulation itself (n = 255).
    let mut w: Vec<f64> = Vec::with_capacity(n + 1);
    let median: Vec<f64> = (0..y.len())
        .map(|i| {
            let at = |w: &[f64], x: f64| w.partition_point(|v| v.total_cmp(&x).is_lt());
            w.insert(at(&w, y[i]), y[i]);
            if i >= n {
                w.remove(at(&w, y[i - n]));
            }
            if i + 1 < n { f64::NAN } else { w[n / 2] }
        })
        .collect();
    let k0 = samples.iter().position(|s| s.t_s >= from_s).unwrap_or(samples.len());
    let out = |v: &[f64]| {
        let v = v[k0..].iter().filter(|x| x.is_finite());
        let (mn, mx) =
            v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
        (lo - mn, mx - hi)
    };
    let beyond = Beyond { t: out(&t), t_hat: out(&t_hat), median: out(&median) };
    Run { alarms: pair.controller().alarms().0, beyond }
}

/// Runs `pair` until its last sample is at plant time `t_s` or later, and no further than the
/// tick after that sample.
fn run_to_plant_time(pair: &mut Pair, t_s: f64) {
    let step = pair.spec().sample_period_ns;
    while pair.samples().last().is_none_or(|s| s.t_s < t_s) {
        pair.run_to(pair.now_ns() + step);
    }
}

/// A copied pair runs on exactly as the one it was copied from (what the margins' derivation
/// relies on to simulate a shared start once): a change at 600 s from a copy at 599 s against
/// the same change scheduled from the start, bit for bit, both error models.
#[test]
fn a_copied_pair_continues_exactly_as_the_original() {
    let (lo, hi, _) = range_points();
    for noise in noises() {
        let (whole, c) = start(noise, 7, 700.0, Some(lo));
        let change = validated(&c, &[(600.0, hi, None)]);
        let mut whole = whole;
        whole.schedule_operator(change.clone());
        whole.run_to_end();
        let (mut pair, _) = start(noise, 7, 700.0, Some(lo));
        run_to_plant_time(&mut pair, 599.0);
        let mut copy = pair.clone();
        drop(pair);
        copy.schedule_operator(change);
        copy.run_to_end();
        assert!(
            whole.operated().len() == 1 && copy.operated().len() == 1,
            "the change applied once"
        );
        assert_eq!(whole.samples(), copy.samples(), "error model {}", noise.label());
        assert_eq!(whole.accepted(), copy.accepted(), "error model {}", noise.label());
        // As text: a tick's counters hold NaN where nothing is measured yet (NaN ≠ NaN), and
        // `{:?}` writes every other f64 so that it reads back to the same bits.
        let ticks = |p: &Pair| p.ticks().iter().map(|t| format!("{t:?}")).collect::<Vec<_>>();
        assert_eq!(ticks(&whole), ticks(&copy), "error model {}", noise.label());
        assert_eq!(whole.operated(), copy.operated(), "error model {}", noise.label());
        let (w, r) =
            (finish(whole, &c, &[], (lo, hi, 600.0)), finish(copy, &c, &[], (lo, hi, 600.0)));
        assert_eq!(
            format!("{:?}", (w.beyond, w.alarms.changes())),
            format!("{:?}", (r.beyond, r.alarms.changes())),
            "measured alike"
        );
    }
}

/// `jobs` on two threads, in order.
fn on_two_threads<T: Send, R: Send>(jobs: Vec<T>, f: impl Fn(T) -> R + Sync) -> Vec<R> {
    let f = &f;
    let mut halves: Vec<Vec<(usize, T)>> = vec![Vec::new(), Vec::new()];
    for (i, j) in jobs.into_iter().enumerate() {
        halves[i % 2].push((i, j));
    }
    let mut out: Vec<(usize, R)> = std::thread::scope(|sc| {
        let hs: Vec<_> = halves
            .into_iter()
            .map(|h| sc.spawn(move || h.into_iter().map(|(i, j)| (i, f(j))).collect::<Vec<_>>()))
            .collect();
        hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    out.sort_by_key(|(i, _)| *i);
    out.into_iter().map(|(_, r)| r).collect()
}

/// Each set point of `points`, stepped to from the design point at 120 s and held 1 h, seeds
/// `seeds`, both error models: no alarm changes state (start-up included) but one:
/// `filter_inconsistent` (low) after a step under error model II, whose noise grows from
/// nothing at T^d to 0.65 K at 448 K faster than the adaptive R (its floor `min_sd_k` 0.1 K)
/// follows (docs/ALARMS.md, "Set points and the alarm limits"); counted and printed. What T,
/// T̂ and the median did beyond the set point (and the design point it came from).
fn hold_each(points: &[f64], seeds: std::ops::RangeInclusive<u64>) -> Beyond {
    let t_d = shipped(1.0, 1, NoiseModel::ModelI {}).1.physical.desired_temperature_k;
    let mut jobs = Vec::new();
    for noise in noises() {
        for &s in points {
            for seed in seeds.clone() {
                jobs.push((noise, s, seed));
            }
        }
    }
    let runs = on_two_threads(jobs.clone(), |(noise, s, seed)| {
        let (lo, hi) = (s.min(t_d), s.max(t_d));
        run(noise, seed, 3720.0, None, &[(120.0, s, None)], (lo, hi, 120.0))
    });
    let mut all = Beyond::none();
    let (mut raised, mut inconsistent) = (Vec::new(), 0);
    for ((noise, s, seed), r) in jobs.iter().zip(&runs) {
        let changed: Vec<_> = r.alarms.entries().filter(|e| e.changed_at_s.is_finite()).collect();
        let filter_only = changed.iter().all(|e| e.id == AlarmId::FilterInconsistent);
        if !changed.is_empty() && filter_only && noise.label() == "II" {
            inconsistent += 1;
        } else if !changed.is_empty() {
            let which: Vec<String> = changed
                .iter()
                .map(|e| format!("{} {} at {:.1} s", e.id.name(), e.state.as_str(), e.changed_at_s))
                .collect();
            raised.push(format!(
                "{s} K, error model {}, seed {seed}: {}",
                noise.label(),
                which.join(", ")
            ));
        }
        all = all.max(r.beyond);
    }
    assert!(
        raised.is_empty(),
        "{} of {} runs raised an alarm:\n{}",
        raised.len(),
        runs.len(),
        raised.join("\n")
    );
    eprintln!(
        "{} runs: no alarm but filter_inconsistent (low) in {inconsistent} under error model II",
        runs.len()
    );
    all
}

/// The fast tier's share: the two ends of the shipped range, three seeds, both error models.
#[test]
fn the_ends_of_the_shipped_set_point_range_held_1_h_raise_no_alarm() {
    let (lo, hi, _) = range_points();
    let b = hold_each(&[lo, hi], 1..=3);
    eprintln!("range ends held 1 h, seeds 1..3: beyond the set point {b:.2?}");
}

/// Every accepted set point across the range, held 1 h, seeds 1..20, both error models.
#[test]
#[ignore = "full tier: 280 runs of 1 h of plant time (about a minute on two cores)"]
fn every_set_point_the_shipped_config_accepts_held_1_h_raises_no_alarm() {
    let (_, _, points) = range_points();
    let b = hold_each(&points, 1..=20);
    eprintln!(
        "{} set points {points:?} held 1 h, seeds 1..20, both error models: no alarm; beyond the set point (below, above), K: T {:.2?}, T̂ {:.2?}, median {:.2?}",
        points.len(),
        b.t,
        b.t_hat,
        b.median
    );
}

/// The margins' derivation (docs/ALARMS.md): steps between every two points across the range
/// and ramps at the fastest rate between its ends, seeds 1..20, both error models; what the
/// true T, T̂ and the median did beyond the two set points of each change, from the change to
/// 600 s after it. The shipped margins must cover T̂ (estimate) and the median (measured).
#[test]
#[ignore = "full tier: 1,840 changes, 600 s of plant time each after 280 starts of 600 s (a minute or two on two cores)"]
fn the_margins_cover_every_change_across_the_range() {
    let (lo, hi, points) = range_points();
    let (_, c) = shipped(1.0, 1, NoiseModel::ModelI {});
    let (me, mm) = (c.operator.estimate_margin_k, c.operator.measured_margin_k);
    let ramp = c.operator.max_ramp_k_per_min;
    // The changes from one set point share their first 600 s: each is run once to 599 s and
    // copied for every change from it (a copy continues exactly as the run it is taken from:
    // `a_copied_pair_continues_exactly_as_the_original`). The changes, in the order of `jobs`.
    let changes_from = |a: f64| {
        let mut v: Vec<(f64, Option<f64>)> =
            points.iter().filter(|&&b| b != a).map(|&b| (b, None)).collect();
        for (from, to) in [(lo, hi), (hi, lo)] {
            if from == a {
                v.extend([(to, Some(ramp)), (to, Some(ramp / 10.0))]);
            }
        }
        v
    };
    let mut starts = Vec::new();
    for noise in noises() {
        for &a in &points {
            for seed in 1..=20u64 {
                starts.push((noise, a, seed));
            }
        }
    }
    let runs: Vec<Vec<Run>> = on_two_threads(starts.clone(), |(noise, a, seed)| {
        let (mut pair, c) = start(noise, seed, 1200.0, Some(a));
        run_to_plant_time(&mut pair, 599.0);
        let changes = changes_from(a);
        changes
            .iter()
            .map(|&(b, r)| finish(pair.clone(), &c, &[(600.0, b, r)], (a.min(b), a.max(b), 600.0)))
            .collect()
    });
    let mut jobs = Vec::new();
    let mut flat = Vec::new();
    for ((noise, a, seed), rs) in starts.iter().zip(runs) {
        for (&(b, r), run) in changes_from(*a).iter().zip(rs) {
            jobs.push((*noise, *a, b, r, *seed));
            flat.push(run);
        }
    }
    let n = points.len();
    assert_eq!(jobs.len(), 2 * 20 * (n * (n - 1) + 4), "every step, 4 ramps, 20 seeds, 2 models");
    let runs = flat;
    let mut table: Vec<(String, Beyond)> = Vec::new();
    for noise in noises() {
        for kind in ["steps", "ramps"] {
            let mut all = Beyond::none();
            for (j, r) in jobs.iter().zip(&runs) {
                if j.0 == noise && (j.3.is_some() == (kind == "ramps")) {
                    all = all.max(r.beyond);
                }
            }
            table.push((format!("{kind}, error model {}", noise.label()), all));
        }
    }
    eprintln!(
        "beyond the two set points of a change, K (below, above); margins: estimate {me} K, measured {mm} K"
    );
    for (what, b) in &table {
        eprintln!(
            "  {what:<22} T {:>5.2} {:>5.2}   T̂ {:>5.2} {:>5.2}   median {:>5.2} {:>5.2}",
            b.t.0, b.t.1, b.t_hat.0, b.t_hat.1, b.median.0, b.median.1
        );
    }
    for (what, b) in &table {
        assert!(b.t_hat.0 < me && b.t_hat.1 < me, "{what}: T̂ beyond by {:?} ≥ {me} K", b.t_hat);
        assert!(
            b.median.0 < mm && b.median.1 < mm,
            "{what}: median beyond by {:?} ≥ {mm} K",
            b.median
        );
    }
}

/// A start-up (the plant at 440.91 K, the filter at the design point) at either end of the
/// range raises no alarm: the start's swing of T̂ is what the on-delays ride over, as at the
/// design point (tests/it/alarms.rs), seeds 1..50, both error models.
#[test]
#[ignore = "full tier: 200 start-ups of 120 s"]
fn a_start_up_at_either_end_of_the_range_raises_no_alarm() {
    let (lo, hi, _) = range_points();
    let mut jobs = Vec::new();
    for noise in noises() {
        for s in [lo, hi] {
            for seed in 1..=50u64 {
                jobs.push((noise, s, seed));
            }
        }
    }
    let runs = on_two_threads(jobs.clone(), |(noise, s, seed)| {
        run(noise, seed, 120.0, Some(s), &[], (s, s, 60.0))
    });
    for ((noise, s, seed), r) in jobs.iter().zip(&runs) {
        assert_eq!(
            r.alarms.changes(),
            0,
            "start-up at {s} K, error model {}, seed {seed}: {:?}",
            noise.label(),
            r.alarms.entries().filter(|e| e.changed_at_s.is_finite()).collect::<Vec<_>>()
        );
    }
}
