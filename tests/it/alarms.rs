//! The alarms and the trip on the whole loop, in simulated time (the in-memory `Pair`, as
//! `cstrctl hil` configures the two daemons at ×100): the shipped configuration raises no
//! alarm over normal runs, and a plant driven into a runaway is held by the trip, which stays
//! latched until it is acknowledged with the temperature clear.

use crate::support::repo_file;
use cstrctl::core::alarms::{AlarmId, AlarmState};
use cstrctl::core::config::ParameterStep;
use cstrctl::core::control::ControlMode;
use cstrctl::core::operator::{Action, OperatorCommand};
use cstrctl::runtime::closed_loop::Pair;
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup};
use cstrctl::runtime::plant::PlantConfig;

/// Wall ns per sample at ×100 (0.1 s of plant time per sample).
const SAMPLE_NS: u64 = 1_000_000;

/// The shipped plant and controller configurations, the plant at ×100 for `duration_s` of
/// plant time with noise seed `seed` (error model I, as shipped).
/// The operator's acknowledgement, as the control socket hands it to the loop.
const ACK: OperatorCommand = OperatorCommand { id: 1, action: Action::Ack };

fn shipped(duration_s: f64, seed: u64) -> (PlantConfig, ControllerConfig) {
    let mut p = PlantConfig::load(&repo_file("config/plant.json")).unwrap();
    (p.time_scale, p.duration_s, p.seed) = (100.0, Some(duration_s), seed);
    let c = ControllerSetup::load(&repo_file("config/controller.json")).unwrap().into_config();
    (p, c)
}

#[test]
fn the_shipped_configuration_raises_no_alarm_over_normal_runs() {
    for seed in 1..=3 {
        let (p, c) = shipped(3600.0, seed);
        assert!(c.alarms.enabled, "the shipped config has its alarms on");
        let mut pair = Pair::from_configs(&p, &c, None).unwrap();
        pair.run_to_end();
        let (view, _) = pair.controller().alarms();
        // Every configured alarm was evaluated: the measured ones once their median was full.
        assert_eq!(view.iter().count(), AlarmId::COUNT, "seed {seed}");
        assert!(view.measured_median_k().is_finite(), "seed {seed}");
        assert_eq!(
            (view.changes(), view.standing(), view.tripped()),
            (0, 0, false),
            "seed {seed}: {:?}",
            view.entries().filter(|e| e.state != AlarmState::Normal).collect::<Vec<_>>()
        );
        // A normal run: the loop held the set point (what makes "no alarm" the right answer).
        let m = *pair.plant().model();
        let late = pair.samples().iter().filter(|s| s.t_s > 120.0);
        let worst = late.map(|s| (m.temperature(s.x[1]) - m.scales.t_d).abs()).fold(0.0, f64::max);
        assert!(worst < 5.0, "seed {seed}: |T − T^d| up to {worst} K after 120 s");
    }
}

/// The start-ups: the plant starts at 440.91 K (the paper's initial state), the filter at
/// T^d with its P(0), and T̂ swings widely before it settles: over 3,000 seeds of 120 s, from
/// 386 K to 504 K, for at most 1.4 s above 480 K and 9.1 s below 430 K (docs/ALARMS.md). The
/// on-delays of the estimate's trip (3 s) and low alarm (20 s) ride over that; seed 2062 is
/// the start-up that stays above 480 K longest.
#[test]
fn the_shipped_configuration_raises_no_alarm_at_start_up() {
    for seed in (1..=150).chain([2062]) {
        let (p, c) = shipped(120.0, seed);
        let mut pair = Pair::from_configs(&p, &c, None).unwrap();
        pair.run_to_end();
        let (view, _) = pair.controller().alarms();
        assert_eq!(
            view.changes(),
            0,
            "seed {seed}: {:?}",
            view.entries().filter(|e| e.changed_at_s.is_finite()).collect::<Vec<_>>()
        );
    }
}

/// The runaway: the heat-transfer group k falls from 0.5 to 0.2 at 100 s (fouling) while the
/// controller holds U at U^d (open loop, as an operator's fixed manual U would). At U^d the
/// fouled reactor heats up to a steady state at 491 K; the most
/// cooling (u = 3: k·u = 0.6) holds it.
fn runaway(alarms_on: bool) -> (PlantConfig, ControllerConfig) {
    let (mut p, mut c) = shipped(600.0, 1);
    p.plant.parameter_steps =
        vec![ParameterStep { at_s: 100.0, parameter: "k".into(), value: 0.2 }];
    c.mode = ControlMode::OpenLoop;
    c.alarms.enabled = alarms_on;
    (p, c)
}

/// The highest true temperature from plant time `from_s` on, K.
fn max_t_after(pair: &Pair, from_s: f64) -> f64 {
    let m = pair.plant().model();
    pair.samples()
        .iter()
        .filter(|s| s.t_s >= from_s)
        .map(|s| m.temperature(s.x[1]))
        .fold(f64::NEG_INFINITY, f64::max)
}

#[test]
fn without_the_trip_the_fouled_reactor_runs_away() {
    let (p, c) = runaway(false);
    let mut pair = Pair::from_configs(&p, &c, None).unwrap();
    pair.run_to_end();
    let hottest = max_t_after(&pair, 100.0);
    // On the hot branch: 30 K above T^d, past the trip limit (480 K) for good. (docs/MODEL.md:
    // with no cooling at all the hot steady state is 520 K.)
    let m = *pair.plant().model();
    let end_k = m.temperature(pair.samples().last().unwrap().x[1]);
    eprintln!("without the trip: hottest {hottest} K, at the end {end_k} K");
    assert!(hottest > 490.0 && end_k > 490.0, "hottest {hottest} K, at the end {end_k} K");
    assert!(pair.ticks().iter().all(|t| t.command.u_cal_cm2_s_k == 5e-4), "U held at U^d");
}

#[test]
fn the_trip_holds_the_fouled_reactor_at_the_most_cooling_until_acknowledged_clear() {
    let (p, c) = runaway(true);
    let u_max = c.control.u_upper_cal_cm2_s_k;
    let mut pair = Pair::from_configs(&p, &c, None).unwrap();
    // Run sample by sample to the trip.
    while !pair.controller().tripped() {
        let next = pair.now_ns() + SAMPLE_NS;
        assert!(next <= 600 * 10 * SAMPLE_NS, "no trip in 600 s");
        pair.run_to(next);
    }
    let trip_tick = pair.ticks().len();
    let trip_s = pair.controller().last_sample().unwrap().plant_time_s;
    let (view, _) = pair.controller().alarms();
    let hh = view.get(AlarmId::EstimateHighHigh);
    assert_eq!(hh.state, AlarmState::Unacknowledged);
    assert!(hh.value_k > 480.0, "{hh:?}");
    assert!(trip_s > 100.0, "tripped at {trip_s} s, after the fouling");
    // The operator acknowledges at once, while it is still hot: acknowledged, not released.
    pair.operate(&ACK);
    assert!(pair.controller().tripped());
    assert_eq!(
        pair.controller().alarms().0.get(AlarmId::EstimateHighHigh).state,
        AlarmState::Acknowledged
    );
    // 300 s on: the reactor is quenched, the trip's cause long gone, and the trip still holds
    // the most cooling, latched.
    let end_ns = pair.now_ns() + 3000 * SAMPLE_NS;
    pair.run_to(end_ns);
    let (view, _) = pair.controller().alarms();
    assert_eq!(view.get(AlarmId::EstimateHighHigh).state, AlarmState::Latched);
    assert!(view.tripped());
    let held = &pair.ticks()[trip_tick..];
    assert!(held.iter().all(|t| t.command.u_cal_cm2_s_k == u_max), "U at its upper bound");
    let m = *pair.plant().model();
    let now_k = m.temperature(pair.samples().last().unwrap().x[1]);
    let hottest = max_t_after(&pair, trip_s);
    eprintln!("trip at {trip_s} s, hottest {hottest} K, after 300 s {now_k} K");
    // Held: a few kelvin past the trip limit (the on-delay and the filter's lag), never near
    // the 491 K of the run without the trip, then below the trip's release (480 − 5 K): the
    // fouled reactor at the most cooling (k·u = 0.6) has a steady state near 452 K.
    assert!(hottest < 487.0, "hottest after the trip {hottest} K");
    assert!(now_k < 475.0, "held at {now_k} K");
    // The acknowledgement now, with the temperature clear, releases it: open loop again.
    pair.operate(&ACK);
    assert_eq!(pair.controller().alarms().1, Some(pair.now_ns()), "it changed an alarm");
    assert!(!pair.controller().tripped());
    let released = pair.ticks().len();
    pair.run_to(pair.now_ns() + 10 * SAMPLE_NS);
    assert!(pair.ticks()[released..].iter().all(|t| t.command.u_cal_cm2_s_k == 5e-4));
}
