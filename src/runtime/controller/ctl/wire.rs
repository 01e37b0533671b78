//! The wire format: a request line, a reply line, and what `status` answers.

use serde::{Deserialize, Serialize};

use crate::core::operator::{Request, SetpointView};

/// The longest request line accepted, bytes (its newline not counted).
pub const MAX_REQUEST_BYTES: usize = 4096;
/// A request line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "kebab-case", deny_unknown_fields)]
pub enum WireRequest {
    /// The state of the loop.
    Status,
    /// A new set point, K, optionally ramped, K/min.
    Setpoint {
        /// T^d, K.
        temperature_k: f64,
        /// Ramp rate, K/min (absent: a step).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        ramp_k_per_min: Option<f64>,
    },
    /// The operator's U.
    Manual {
        /// U, cal/(cm² s K).
        u_cal_cm2_s_k: f64,
    },
    /// Back to the law.
    Auto,
    /// Restart the estimator from P(0) around the current estimate.
    ResetFilter,
    /// Acknowledge the alarms.
    Ack,
}

impl WireRequest {
    /// The command's name as on the wire and in the journal (`OPERATOR_COMMAND=`).
    pub fn name(&self) -> &'static str {
        match self {
            WireRequest::Status => "status",
            WireRequest::Setpoint { .. } => "setpoint",
            WireRequest::Manual { .. } => "manual",
            WireRequest::Auto => "auto",
            WireRequest::ResetFilter => "reset-filter",
            WireRequest::Ack => "ack",
        }
    }

    /// The core's request (None: `status`, which changes nothing).
    pub fn to_request(self) -> Option<Request> {
        Some(match self {
            WireRequest::Status => return None,
            WireRequest::Setpoint { temperature_k, ramp_k_per_min } => {
                Request::Setpoint { temperature_k, ramp_k_per_min }
            }
            WireRequest::Manual { u_cal_cm2_s_k } => Request::Manual { u_cal_cm2_s_k },
            WireRequest::Auto => Request::Auto,
            WireRequest::ResetFilter => Request::ResetFilter,
            WireRequest::Ack => Request::Ack,
        })
    }
}

impl From<Request> for WireRequest {
    fn from(r: Request) -> Self {
        match r {
            Request::Setpoint { temperature_k, ramp_k_per_min } => {
                WireRequest::Setpoint { temperature_k, ramp_k_per_min }
            }
            Request::Manual { u_cal_cm2_s_k } => WireRequest::Manual { u_cal_cm2_s_k },
            Request::Auto => WireRequest::Auto,
            Request::ResetFilter => WireRequest::ResetFilter,
            Request::Ack => WireRequest::Ack,
        }
    }
}

/// Why a request failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// Not one JSON request.
    Malformed,
    /// Longer than [`MAX_REQUEST_BYTES`]; the connection is closed.
    Oversize,
    /// Valid, but refused by the model or the limits (the reason says which).
    Refused,
    /// The peer may not use the socket.
    Access,
    /// Too many connections at once.
    Busy,
    /// Queued, but the loop did not show it applied within [`APPLY_WAIT`].
    NotConfirmed,
    /// Applied, but the state file could not be written: a restart would not restore it.
    NotSaved,
}

/// A reply line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reply {
    /// The request succeeded.
    pub ok: bool,
    /// The command replied to (None: the request was not understood).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
    /// Why not, when not ok.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorKind>,
    /// In words: the change made, or the reason it was not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// The command's number (`last_applied_id` in the loop's view).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<u64>,
    /// The values the command changes, before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub before: Option<String>,
    /// And after it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub after: Option<String>,
    /// For `status`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub status: Option<Box<StatusReport>>,
}

impl Reply {
    pub(super) fn error(
        command: Option<&str>,
        kind: ErrorKind,
        message: impl Into<String>,
    ) -> Reply {
        Reply {
            ok: false,
            command: command.map(str::to_string),
            error: Some(kind),
            message: Some(message.into()),
            id: None,
            before: None,
            after: None,
            status: None,
        }
    }

    pub(super) fn line(&self) -> String {
        let mut s = serde_json::to_string(self).unwrap_or_else(|_| {
            r#"{"ok":false,"error":"malformed","message":"reply not encodable"}"#.into()
        });
        s.push('\n');
        s
    }
}

impl Reply {
    pub(super) fn clean(mut self) -> Reply {
        if self.ok {
            self.error = None;
            self.message = None;
        }
        self
    }
}

/// The set point in a status.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SetpointStatus {
    /// Where it is going, K.
    pub target_k: f64,
    /// Where the law's set point is now, K.
    pub current_k: f64,
    /// The ramp's rate, K/min (0: no ramp in progress).
    pub ramp_k_per_min: f64,
    /// c^d, mol/cm³.
    pub c_d_mol_cm3: f64,
    /// U^d, cal/(cm² s K).
    pub u_d_cal_cm2_s_k: f64,
}

impl From<SetpointView> for SetpointStatus {
    fn from(v: SetpointView) -> Self {
        SetpointStatus {
            target_k: v.target_k,
            current_k: v.current_k,
            ramp_k_per_min: v.ramp_k_per_min,
            c_d_mol_cm3: v.c_d_mol_cm3,
            u_d_cal_cm2_s_k: v.u_d_cal_cm2_s_k,
        }
    }
}

/// The filter's health in a status.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FilterStatus {
    /// The filter has a consistency monitor (`filter.consistency`).
    #[serde(default)]
    pub consistency_monitor: bool,
    /// The monitor's last full window: mean NIS (1 for a consistent filter); None: no
    /// monitor, or no window has filled yet.
    pub nis_window_mean: Option<f64>,
    /// Its mean normalised innovation.
    pub z_window_mean: Option<f64>,
    /// Covariance inflations by the monitor.
    pub inflations: u64,
    /// Refused filter steps (each a restart from the last good estimate).
    pub failures: u64,
    /// Times the failure budget sent the loop fail-safe.
    pub failure_fail_safes: u64,
    /// Restarts after a run of innovation-gate rejections.
    pub gate_restarts: u64,
    /// Restarts an operator asked for.
    pub operator_resets: u64,
}

/// An estimated parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamStatus {
    /// Its name in `filter.estimate`.
    pub name: String,
    /// Its estimate.
    pub value: f64,
}

/// An alarm not in `NORM`, in a status (docs/ALARMS.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlarmStatus {
    /// Its name (`ALARM=` in the journal).
    pub name: String,
    /// Its ISA-18.2 state: `UNACK`, `ACKED`, `RTNUN` or `LATCHED`.
    pub state: String,
    /// Its priority.
    pub priority: String,
}

/// The plant's read-back against the commands in a status (protocol version 2;
/// docs/ALARMS.md, "actuator").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActuatorStatus {
    /// The read-back agrees with the commands (the discrepancy time is 0 and one filter runs).
    pub agrees: bool,
    /// The discrepancy time, plant s (the alarm at `alarms.actuator.tolerance_s`).
    pub discrepancy_s: f64,
    /// The last verdict other than "agrees": a refusal's reason or a disagreement's kind.
    pub last: Option<String>,
    /// The U the estimate integrates: `reported` (the read-back's) or `commanded`.
    pub estimate_integrates: String,
    /// Two filters run, one per hypothesis (`core::bank`).
    pub two_filters: bool,
    /// The other hypothesis's T̂, K (while two run).
    pub other_temperature_hat_k: Option<f64>,
    /// The evidence for the other hypothesis (a log-likelihood ratio; it takes over at
    /// `evidence_needed`).
    pub evidence: f64,
    /// The evidence at which the other takes over.
    pub evidence_needed: f64,
    /// Read-backs refused so far.
    pub refused: u64,
    /// Read-backs that disagreed so far.
    pub discrepant: u64,
    /// Times the other hypothesis took over.
    pub switches: u64,
}

/// The flight recorder in a status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecorderStatus {
    /// Recording.
    pub enabled: bool,
    /// Its directory (relative: to the daemon's working directory).
    pub dir: String,
    /// Events lost to a full queue.
    pub events_lost: u64,
}

/// What survives a restart, in a status (docs/OPERATING.md, "Restarts").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateStatus {
    /// The state file.
    pub path: String,
    /// What this run restored from it at its start, in words (None: nothing: a first start).
    pub restored: Option<String>,
    /// Why the saved state could not be (wholly) restored: the run started with the
    /// `state_unknown` trip.
    pub unknown: Option<String>,
    /// The last write failed (its error): a restart now would not restore the state in force.
    pub save_error: Option<String>,
}

/// What `status` answers: one screen for a person, or `--json` for a script.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    /// Where U comes from: `tripped` (the trip's maximum cooling over everything),
    /// `fail-safe`, `manual` or `auto`.
    pub mode: String,
    /// Why fail-safe (empty otherwise).
    pub fail_safe_reasons: Vec<String>,
    /// The high-high trip holds U at its upper bound (over every mode).
    #[serde(default)]
    pub tripped: bool,
    /// The alarms not in `NORM` (none configured, or all normal: empty).
    #[serde(default)]
    pub alarms: Vec<AlarmStatus>,
    /// The plant's read-back against the commands (None: no version-2 read-back yet).
    #[serde(default)]
    pub actuator: Option<ActuatorStatus>,
    /// While tripped: plant seconds until the model, held at the trip's U from the estimate,
    /// passes the point of no return (0: past it; None: not tripped, or not within an hour):
    /// the operator's time to act (`model::ignition`, docs/ALARMS.md).
    #[serde(default)]
    pub time_to_extinction_s: Option<f64>,
    /// The state file (None: none kept: a restart forgets the trips and the mode).
    #[serde(default)]
    pub state: Option<StateStatus>,
    /// The configured law's input: `filtered`, `unfiltered` or `open-loop`.
    pub control_mode: String,
    /// The newest accepted sample's temperature, K (None: no sample yet).
    pub temperature_measured_k: Option<f64>,
    /// Its plant time, s.
    pub plant_time_s: Option<f64>,
    /// T̂, K (None before the first sample: the filter's prior is no estimate).
    pub temperature_hat_k: Option<f64>,
    /// ĉ, mol/cm³.
    pub c_hat_mol_cm3: Option<f64>,
    /// Estimated parameters (k̂ when `filter.estimate` has k).
    pub params: Vec<ParamStatus>,
    /// U in force, cal/(cm² s K) (None before the first tick record).
    pub u_cal_cm2_s_k: Option<f64>,
    /// β at the last sample.
    pub beta: Option<f64>,
    /// The set point.
    pub setpoint: SetpointStatus,
    /// The operator's U in manual (None in auto).
    pub manual_u_cal_cm2_s_k: Option<f64>,
    /// The filter's health.
    pub filter: FilterStatus,
    /// Ticks so far.
    pub ticks: u64,
    /// Deadline misses since start.
    pub deadline_misses: u64,
    /// Deadline misses in the last 60 s of wall time.
    pub deadline_misses_last_minute: u64,
    /// Samples accepted.
    pub samples_ok: u64,
    /// Datagrams rejected.
    pub samples_rejected: u64,
    /// Since the loop started, s.
    pub uptime_s: f64,
    /// The flight recorder.
    pub recorder: RecorderStatus,
    /// Heap allocations on the real-time thread after its first tick (None: not counted).
    pub allocations_after_first_tick: Option<u64>,
    /// Operator commands the loop has applied.
    pub operator_commands_applied: u64,
    /// The id of the last one (0: none).
    pub last_applied_id: u64,
    /// Age of the snapshot the counters come from, s.
    pub snapshot_age_s: Option<f64>,
    /// The controller's process id.
    pub pid: u32,
}

pub(super) fn parse(line: &[u8]) -> Result<WireRequest, String> {
    let text = std::str::from_utf8(line).map_err(|_| "not UTF-8".to_string())?;
    let req: WireRequest = serde_json::from_str(text.trim()).map_err(|e| e.to_string())?;
    // serde's `deny_unknown_fields` does not reach the variants without fields of an
    // internally tagged enum: `{"cmd":"auto","x":1}` parsed as `auto`. Any other field is an
    // error (docs/OPERATING.md), for them as for `setpoint`.
    if matches!(
        req,
        WireRequest::Status | WireRequest::Auto | WireRequest::ResetFilter | WireRequest::Ack
    ) && let Ok(serde_json::Value::Object(o)) = serde_json::from_str(text.trim())
        && let Some(k) = o.keys().find(|k| *k != "cmd")
    {
        return Err(format!("unknown field `{k}`: `{}` takes no fields", req.name()));
    }
    Ok(req)
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_parse_from_one_json_object_and_anything_else_is_malformed() {
        assert_eq!(parse(br#"{"cmd":"status"}"#), Ok(WireRequest::Status));
        assert_eq!(
            parse(br#" {"cmd":"setpoint","temperature_k":450,"ramp_k_per_min":5} "#),
            Ok(WireRequest::Setpoint { temperature_k: 450.0, ramp_k_per_min: Some(5.0) })
        );
        assert_eq!(
            parse(br#"{"cmd":"manual","u_cal_cm2_s_k":0.001}"#),
            Ok(WireRequest::Manual { u_cal_cm2_s_k: 1e-3 })
        );
        assert_eq!(parse(br#"{"cmd":"reset-filter"}"#), Ok(WireRequest::ResetFilter));
        assert_eq!(
            parse(br#"{"cmd":"auto","extra":1}"#),
            Err("unknown field `extra`: `auto` takes no fields".into())
        );
        for bad in [
            &b"status"[..],
            br#"{"cmd":"setpoint"}"#,
            br#"{"cmd":"setpoint","temperature_k":"hot"}"#,
            br#"{"cmd":"setpoint","temperature_k":450,"extra":1}"#,
            // Issue 34, point 2: the commands without fields took any.
            br#"{"cmd":"auto","extra":1}"#,
            br#"{"cmd":"ack","temperature_k":450}"#,
            br#"{"cmd":"reset-filter","force":true}"#,
            br#"{"cmd":"status","x":null}"#,
            br#"{"cmd":"explode"}"#,
            b"\xff\xfe",
        ] {
            assert!(parse(bad).is_err(), "{}", String::from_utf8_lossy(bad));
        }
        // Every request goes back to the wire as it came.
        for w in [
            WireRequest::Setpoint { temperature_k: 450.0, ramp_k_per_min: None },
            WireRequest::Manual { u_cal_cm2_s_k: 2e-4 },
            WireRequest::Auto,
            WireRequest::Ack,
        ] {
            let text = serde_json::to_string(&w).unwrap();
            assert_eq!(parse(text.as_bytes()), Ok(w), "{text}");
            assert_eq!(WireRequest::from(w.to_request().unwrap()), w);
        }
    }
}
