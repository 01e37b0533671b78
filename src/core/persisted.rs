//! What survives a restart of the controller: every alarm's ISA-18.2 state (a latched trip and
//! its acknowledgement among them) and the operator's mode (auto or manual and the manual U,
//! the set point and a ramp in progress). A restart is not a reset (IEC 61511): a controller
//! killed while tripped starts tripped.
//!
//! Pure: [`Persisted`] is taken from a snapshot's views on the tokio side, compared with the
//! last one written, and put in a file there (`runtime::controller::state`: written
//! atomically, never on the real-time thread); [`StateFile`] is its JSON form, read back and
//! checked here, field by field, so that a file that is not exactly what this build writes is
//! refused as such rather than half-read. How a start uses it, and what happens when it cannot:
//! `ControllerCore::restore`, `Alarms::raise_state_unknown`, docs/OPERATING.md, "Restarts".

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::core::alarms::{AlarmId, AlarmState, AlarmView};
use crate::core::operator::{Authority, OperatorView};

/// The format of [`StateFile`] this build writes and reads.
pub const STATE_FORMAT: u32 = 1;

/// The state that survives a restart (`Copy`: compared at every snapshot on the tokio side;
/// equal when every field is, bit for bit, a NaN manual U in auto included).
#[derive(Debug, Clone, Copy)]
pub struct Persisted {
    /// Every alarm's state, in the order of [`AlarmId::ALL`].
    pub alarms: [AlarmState; AlarmId::COUNT],
    /// Who drives U.
    pub authority: Authority,
    /// The manual U, cal/(cm² s K) (NaN in auto).
    pub manual_u_cal_cm2_s_k: f64,
    /// Where the set point is going, K.
    pub setpoint_target_k: f64,
    /// The set point in force, K (a ramp's point; = the target without one).
    pub setpoint_current_k: f64,
    /// The ramp's rate, K/min (0: none in progress).
    pub ramp_k_per_min: f64,
}

impl PartialEq for Persisted {
    fn eq(&self, o: &Persisted) -> bool {
        self.same_but_the_ramp(o)
            && self.setpoint_current_k.to_bits() == o.setpoint_current_k.to_bits()
    }
}

impl Persisted {
    /// What a snapshot's views say.
    pub fn of(alarms: &AlarmView, op: &OperatorView) -> Persisted {
        let sp = &op.setpoint;
        Persisted {
            alarms: alarms.states(),
            authority: op.authority,
            manual_u_cal_cm2_s_k: match op.authority {
                Authority::Manual => op.manual_u_cal_cm2_s_k,
                Authority::Auto => f64::NAN,
            },
            setpoint_target_k: sp.target_k,
            setpoint_current_k: sp.current_k,
            ramp_k_per_min: if sp.current_k == sp.target_k { 0.0 } else { sp.ramp_k_per_min },
        }
    }

    /// The same state but for where a ramp has got to (which moves at every sample: the
    /// tokio side saves it at most once a second, and at once on any other change).
    pub fn same_but_the_ramp(&self, other: &Persisted) -> bool {
        let bits = |p: &Persisted| {
            (
                p.alarms,
                p.authority,
                p.manual_u_cal_cm2_s_k.to_bits(),
                p.setpoint_target_k.to_bits(),
                p.ramp_k_per_min.to_bits(),
            )
        };
        bits(self) == bits(other)
    }

    /// A trip is latched or active (a trip alarm not `NORM`).
    pub fn tripped(&self) -> bool {
        AlarmId::ALL
            .into_iter()
            .zip(self.alarms)
            .any(|(id, s)| id.is_trip() && s != AlarmState::Normal)
    }

    /// The alarms not `NORM`, by name.
    pub fn standing(&self) -> impl Iterator<Item = (AlarmId, AlarmState)> + '_ {
        AlarmId::ALL.into_iter().zip(self.alarms).filter(|(_, s)| *s != AlarmState::Normal)
    }

    /// In words, for the journal and `status`: `TRIPPED (estimate_high_high LATCHED), manual
    /// U 0.0007, set point 450 K`.
    pub fn describe(&self) -> String {
        let standing: Vec<String> =
            self.standing().map(|(id, s)| format!("{} {}", id.name(), s.as_str())).collect();
        let mut out = Vec::new();
        out.push(match (self.tripped(), standing.is_empty()) {
            (true, _) => format!("TRIPPED ({})", standing.join(", ")),
            (false, true) => "no alarm standing".to_string(),
            (false, false) => format!("alarms {}", standing.join(", ")),
        });
        out.push(match self.authority {
            Authority::Manual => format!("manual U {}", self.manual_u_cal_cm2_s_k),
            Authority::Auto => "auto".to_string(),
        });
        out.push(if self.ramp_k_per_min > 0.0 {
            format!(
                "set point {} K ramping to {} K at {} K/min",
                self.setpoint_current_k, self.setpoint_target_k, self.ramp_k_per_min
            )
        } else {
            format!("set point {} K", self.setpoint_target_k)
        });
        out.join(", ")
    }

    /// Its file form, stamped `written_unix_ns`.
    pub fn to_file(&self, written_unix_ns: u64) -> StateFile {
        StateFile {
            format: STATE_FORMAT,
            written_unix_ns,
            alarms: self
                .standing()
                .map(|(id, s)| (id.name().to_string(), s.as_str().to_string()))
                .collect(),
            authority: self.authority.as_str().to_string(),
            manual_u_cal_cm2_s_k: self
                .manual_u_cal_cm2_s_k
                .is_finite()
                .then_some(self.manual_u_cal_cm2_s_k),
            setpoint: SetpointFile {
                target_k: self.setpoint_target_k,
                current_k: self.setpoint_current_k,
                ramp_k_per_min: self.ramp_k_per_min,
            },
        }
    }
}

/// The state file (JSON; docs/OPERATING.md, "Restarts"). Every field is required and no other
/// is allowed: a file that is not exactly this is not restored from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateFile {
    /// [`STATE_FORMAT`].
    pub format: u32,
    /// When it was written (the controller's wall clock), unix ns.
    pub written_unix_ns: u64,
    /// The alarms not `NORM`: name → `UNACK`, `ACKED`, `RTNUN` or `LATCHED`.
    pub alarms: BTreeMap<String, String>,
    /// `auto` or `manual`.
    pub authority: String,
    /// The manual U, cal/(cm² s K) (null in auto).
    pub manual_u_cal_cm2_s_k: Option<f64>,
    /// The set point.
    pub setpoint: SetpointFile,
}

/// The set point in a [`StateFile`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetpointFile {
    /// Where it is going, K.
    pub target_k: f64,
    /// Where it is, K.
    pub current_k: f64,
    /// The ramp's rate, K/min (0: none).
    pub ramp_k_per_min: f64,
}

impl StateFile {
    /// The state it holds, or why it holds none this build can restore (its format, a name,
    /// a state or a value that is not one). Whether the set point and the manual U are
    /// allowed by the configuration now running is the caller's to check.
    pub fn state(&self) -> Result<Persisted, String> {
        if self.format != STATE_FORMAT {
            return Err(format!("format {} (this build reads format {STATE_FORMAT})", self.format));
        }
        let mut alarms = [AlarmState::Normal; AlarmId::COUNT];
        for (name, state) in &self.alarms {
            let id = AlarmId::from_name(name).ok_or_else(|| format!("unknown alarm {name:?}"))?;
            let st = AlarmState::from_name(state)
                .ok_or_else(|| format!("alarm {name}: unknown state {state:?}"))?;
            if st == AlarmState::Latched && !id.is_trip() {
                return Err(format!("alarm {name}: LATCHED, but it is not a trip"));
            }
            let i = AlarmId::ALL.iter().position(|a| *a == id).expect("in ALL");
            alarms[i] = st;
        }
        let (authority, manual) = match (self.authority.as_str(), self.manual_u_cal_cm2_s_k) {
            ("auto", None) => (Authority::Auto, f64::NAN),
            ("manual", Some(u)) if u.is_finite() => (Authority::Manual, u),
            (a, u) => {
                return Err(format!("authority {a:?} with manual_u_cal_cm2_s_k {u:?}"));
            }
        };
        let sp = &self.setpoint;
        let finite = [sp.target_k, sp.current_k, sp.ramp_k_per_min].iter().all(|v| v.is_finite());
        if !finite || sp.ramp_k_per_min < 0.0 {
            return Err(format!(
                "set point {} K → {} K at {} K/min",
                sp.current_k, sp.target_k, sp.ramp_k_per_min
            ));
        }
        Ok(Persisted {
            alarms,
            authority,
            manual_u_cal_cm2_s_k: manual,
            setpoint_target_k: sp.target_k,
            setpoint_current_k: sp.current_k,
            ramp_k_per_min: if sp.current_k == sp.target_k { 0.0 } else { sp.ramp_k_per_min },
        })
    }
}

/// What a controller starts from (recorded in the flight recording's header, so that a replay
/// starts from the same): the saved state it restored, and why it started with the
/// `state_unknown` trip if it did.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Restored {
    /// The state restored (None: none, or none that could be).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<StateFile>,
    /// Why the saved state could not be restored, in full or in part: the controller starts
    /// with the `state_unknown` trip (None: it could, or there was none to restore).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unknown: Option<String>,
    /// Where it was read from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> Persisted {
        let mut alarms = [AlarmState::Normal; AlarmId::COUNT];
        alarms[0] = AlarmState::Latched;
        alarms[4] = AlarmState::ReturnedUnacknowledged;
        Persisted {
            alarms,
            authority: Authority::Manual,
            manual_u_cal_cm2_s_k: 7e-4,
            setpoint_target_k: 450.0,
            setpoint_current_k: 455.5,
            ramp_k_per_min: 5.0,
        }
    }

    #[test]
    fn a_state_reads_back_from_its_file_exactly() {
        let s = state();
        let f = s.to_file(1_700_000_000_000_000_000);
        let text = serde_json::to_string_pretty(&f).unwrap();
        let back: StateFile = serde_json::from_str(&text).unwrap();
        let r = back.state().unwrap();
        assert_eq!(r.alarms, s.alarms);
        assert_eq!((r.authority, r.manual_u_cal_cm2_s_k), (Authority::Manual, 7e-4));
        assert_eq!(
            (r.setpoint_target_k, r.setpoint_current_k, r.ramp_k_per_min),
            (450.0, 455.5, 5.0)
        );
        assert!(r.tripped());
        assert_eq!(
            r.describe(),
            "TRIPPED (estimate_high_high LATCHED, estimate_high RTNUN), manual U 0.0007, set point \
             455.5 K ramping to 450 K at 5 K/min"
        );
        assert!(text.contains(r#""estimate_high_high": "LATCHED""#), "{text}");
    }

    #[test]
    fn anything_but_what_this_build_writes_is_refused_with_the_reason() {
        let good = serde_json::to_value(state().to_file(1)).unwrap();
        let refuse = |patch: &dyn Fn(&mut serde_json::Value)| -> String {
            let mut v = good.clone();
            patch(&mut v);
            match serde_json::from_value::<StateFile>(v) {
                Err(e) => e.to_string(),
                Ok(f) => f.state().unwrap_err(),
            }
        };
        assert!(refuse(&|v| v["format"] = 2.into()).contains("format 2"));
        assert!(refuse(&|v| v["alarms"]["no_such"] = "UNACK".into()).contains("unknown alarm"));
        assert!(
            refuse(&|v| v["alarms"]["estimate_high"] = "LATCHED".into()).contains("not a trip")
        );
        assert!(refuse(&|v| v["alarms"]["estimate_low"] = "HOT".into()).contains("unknown state"));
        assert!(refuse(&|v| v["authority"] = "auto".into()).contains("authority"));
        assert!(refuse(&|v| v["setpoint"]["ramp_k_per_min"] = (-1.0).into()).contains("set point"));
        assert!(refuse(&|v| v["extra"] = 1.into()).contains("unknown field"));
        assert!(
            refuse(&|v| {
                v.as_object_mut().unwrap().remove("setpoint");
            })
            .contains("missing field")
        );
    }
}
