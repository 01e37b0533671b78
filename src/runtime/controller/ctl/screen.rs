//! `cstrctl ctl status` for a person: one screen, its figures rounded as in the stats line,
//! and the words of its mode, state and actuator lines.

use crate::runtime::human::sig;

use super::wire::{ActuatorStatus, StateStatus, StatusReport};

/// The `actuator` line of `status`: whether the plant's read-back agrees with the commands,
/// and while it does not, which U the estimate integrates and how far the evidence is.
pub fn actuator_words(a: &ActuatorStatus) -> String {
    let tally = if a.refused + a.discrepant > 0 {
        format!(" ({} refused, {} disagreed so far)", a.refused, a.discrepant)
    } else {
        String::new()
    };
    if a.agrees {
        return format!("read-back agrees with the commands{tally}");
    }
    let last = a.last.as_deref().unwrap_or("disagrees");
    let mut t = format!(
        "READ-BACK DISAGREES ({last}, {} s); the estimate integrates the {} U",
        sig(a.discrepancy_s, 2),
        a.estimate_integrates
    );
    if let Some(other) = a.other_temperature_hat_k {
        t.push_str(&format!(
            "; with the other, T̂ {} K (evidence {} of {})",
            sig(other, 5),
            sig(a.evidence, 2),
            sig(a.evidence_needed, 2)
        ));
    }
    t + &tally
}

/// `cstrctl ctl status` for a person: one screen, figures rounded as in the stats line.
pub fn status_screen(s: &StatusReport) -> String {
    use std::fmt::Write as _;
    let opt = |x: Option<f64>, n: usize| x.map_or("—".to_string(), |v| sig(v, n));
    let mut o = String::new();
    let up = s.uptime_s;
    let _ = writeln!(
        o,
        "cstrctl controller, pid {}, up {} ({} ticks)",
        s.pid,
        if up >= 3600.0 {
            format!("{} h {:02} min", (up / 3600.0) as u64, ((up % 3600.0) / 60.0) as u64)
        } else {
            format!("{} s", sig(up, 3))
        },
        s.ticks
    );
    let _ = writeln!(o, "mode         {} (law on the {} state)", mode_words(s), s.control_mode);
    if s.tripped {
        let _ = writeln!(o, "time to act  {}", time_to_act_words(s.time_to_extinction_s));
    }
    match (s.temperature_measured_k, s.plant_time_s) {
        (Some(t), Some(p)) => {
            let _ = writeln!(o, "T measured   {} K at plant time {} s", sig(t, 5), sig(p, 6));
        }
        _ => {
            let _ = writeln!(o, "T measured   — (no sample yet)");
        }
    }
    let params: String =
        s.params.iter().map(|p| format!(", {}̂ {}", p.name, sig(p.value, 4))).collect();
    let _ = writeln!(
        o,
        "estimate     T̂ {} K, ĉ {} mol/cm³{params}",
        opt(s.temperature_hat_k, 5),
        opt(s.c_hat_mol_cm3, 4)
    );
    let manual =
        s.manual_u_cal_cm2_s_k.map_or(String::new(), |u| format!(" (manual U {})", sig(u, 4)));
    let _ = writeln!(
        o,
        "U in force   {} cal/(cm² s K){manual}, β {}",
        opt(s.u_cal_cm2_s_k, 4),
        opt(s.beta, 3)
    );
    let sp = &s.setpoint;
    let ramp = if sp.ramp_k_per_min > 0.0 && sp.current_k != sp.target_k {
        format!(", ramping to {} K at {} K/min", sig(sp.target_k, 5), sig(sp.ramp_k_per_min, 3))
    } else {
        String::new()
    };
    let _ = writeln!(
        o,
        "set point    T^d {} K{ramp} (c^d {} mol/cm³, U^d {} cal/(cm² s K))",
        sig(sp.current_k, 5),
        sig(sp.c_d_mol_cm3, 4),
        sig(sp.u_d_cal_cm2_s_k, 4)
    );
    let f = &s.filter;
    let window = match (f.nis_window_mean, f.consistency_monitor) {
        (Some(n), _) => format!("NIS window mean {} (z {})", sig(n, 3), opt(f.z_window_mean, 2)),
        (None, true) => "NIS window filling".into(),
        (None, false) => "no consistency monitor".into(),
    };
    let _ = writeln!(
        o,
        "filter       {window}; inflations {}, failures {} (fail-safes {}), gate restarts {}, \
         operator resets {}",
        f.inflations, f.failures, f.failure_fail_safes, f.gate_restarts, f.operator_resets
    );
    let _ = writeln!(
        o,
        "deadlines    {} misses, {} in the last minute",
        s.deadline_misses, s.deadline_misses_last_minute
    );
    let _ = writeln!(o, "samples      {} ok, {} rejected", s.samples_ok, s.samples_rejected);
    let standing: Vec<String> =
        s.alarms.iter().map(|a| format!("{} {} ({})", a.name, a.state, a.priority)).collect();
    let _ = writeln!(
        o,
        "alarms       {}{}",
        if s.tripped { "TRIPPED: maximum cooling until acknowledged and clear; " } else { "" },
        if standing.is_empty() { "none standing".to_string() } else { standing.join(", ") }
    );
    let _ = writeln!(o, "state        {}", state_words(s.state.as_ref()));
    if let Some(a) = &s.actuator {
        let _ = writeln!(o, "actuator     {}", actuator_words(a));
    }
    let r = &s.recorder;
    let _ = writeln!(
        o,
        "recorder     {}",
        if r.enabled {
            format!("on, {} ({} events lost)", r.dir, r.events_lost)
        } else {
            "off".into()
        }
    );
    let _ = writeln!(
        o,
        "operator     {} commands applied (last id {})",
        s.operator_commands_applied, s.last_applied_id
    );
    if let Some(a) = s.snapshot_age_s.filter(|a| *a > 1.0) {
        let _ = writeln!(o, "(counters from a snapshot {} s old)", sig(a, 2));
    }
    o
}

/// Where U comes from, the strongest first: `TRIPPED (…)`, `FAIL-SAFE (…)`, `MANUAL (…)`, each
/// that holds (a manual U stays set under a trip and comes back when it is released), else
/// `auto`.
pub fn mode_words(s: &StatusReport) -> String {
    let mut parts = Vec::new();
    if s.tripped {
        parts.push(format!(
            "TRIPPED (maximum cooling{}, until acknowledged once clear)",
            s.u_cal_cm2_s_k.map_or(String::new(), |u| format!(", U {}", sig(u, 4)))
        ));
    }
    if !s.fail_safe_reasons.is_empty() {
        parts.push(format!("FAIL-SAFE ({})", s.fail_safe_reasons.join(", ")));
    }
    if let Some(u) = s.manual_u_cal_cm2_s_k {
        parts.push(format!("MANUAL (U {})", sig(u, 4)));
    }
    if parts.is_empty() { "auto".to_string() } else { parts.join(", ") }
}

/// The operator's time to act while tripped, in words.
pub fn time_to_act_words(t: Option<f64>) -> String {
    match t {
        Some(t) if t <= 0.0 => "none: the estimate is past the point of no return, no U in range \
                                re-ignites the reactor"
            .to_string(),
        Some(t) => format!(
            "{} of plant time at the trip's U before the reactor passes the point of no return \
             (from there no U in range re-ignites it)",
            crate::runtime::human::duration_words(t)
        ),
        None => {
            "the model does not reach the point of no return within 1 h at the trip's U".to_string()
        }
    }
}

/// What survives a restart, in words.
fn state_words(st: Option<&StateStatus>) -> String {
    let Some(st) = st else {
        return "not saved (no state_path, no $STATE_DIRECTORY): a restart forgets the trips and \
                the mode"
            .to_string();
    };
    let mut t = match &st.save_error {
        Some(e) => {
            format!("NOT SAVED: {e}: a restart now would not restore the trips and the mode")
        }
        None => format!("saved to {}", st.path),
    };
    match (&st.restored, &st.unknown) {
        (_, Some(why)) => t.push_str(&format!(
            "; started with the state_unknown trip: {why}{}",
            st.restored.as_ref().map_or(String::new(), |r| format!(" (restored: {r})"))
        )),
        (Some(r), None) => t.push_str(&format!("; restored at start: {r}")),
        (None, None) => {}
    }
    t
}

#[cfg(test)]
mod tests {
    use super::super::wire::ActuatorStatus;
    use super::*;

    /// The `actuator` line: agreeing, and disagreeing with the other hypothesis's T̂.
    #[test]
    fn the_actuator_line_says_how_the_read_back_disagrees_and_what_the_estimate_follows() {
        let mut a = ActuatorStatus {
            agrees: true,
            discrepancy_s: 0.0,
            last: None,
            estimate_integrates: "reported".into(),
            two_filters: false,
            other_temperature_hat_k: None,
            evidence: 0.0,
            evidence_needed: 12.0,
            refused: 0,
            discrepant: 0,
            switches: 0,
        };
        assert_eq!(actuator_words(&a), "read-back agrees with the commands");
        (a.agrees, a.discrepancy_s, a.last) = (false, 1.0, Some("own_mode".into()));
        (a.estimate_integrates, a.two_filters) = ("commanded".into(), true);
        (a.other_temperature_hat_k, a.evidence, a.discrepant) = (Some(452.3149), 0.84, 212);
        assert_eq!(
            actuator_words(&a),
            "READ-BACK DISAGREES (own_mode, 1 s); the estimate integrates the commanded U; with \
             the other, T̂ 452.31 K (evidence 0.84 of 12) (0 refused, 212 disagreed so far)"
        );
    }
}
