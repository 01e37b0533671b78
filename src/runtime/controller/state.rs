//! The state file: the trips and the operator's mode saved so that a restart is not a reset
//! (`core::persisted`; docs/OPERATING.md, "Restarts").
//!
//! Where: `state_path`, else `$STATE_DIRECTORY/controller-state.json` under systemd
//! (`StateDirectory=`), else nowhere (a controller run by hand without `state_path` forgets
//! its trips on a restart, and says so at start and in `status`). Written on the tokio side,
//! from the snapshots it drains, whenever what is saved changes (a ramp's progress at most
//! once a second), before the board shows the snapshot: so the reply to an operator's command
//! comes after its state is on disk. Written atomically: a temporary file beside it, written
//! and fsynced, renamed over the old one, then the directory fsynced, so a crash leaves the
//! old file or the new one, never half of one. Never on the real-time thread.
//!
//! At start ([`plan`]): no file is a first start; a file that cannot be read, is not what this
//! build writes, or holds a set point or a manual U the configuration now refuses, is not
//! guessed at: the controller restores what it can and starts with the `state_unknown` trip
//! (maximum cooling until acknowledged), saying why. With the alarms off there is no trip to
//! start in: such a start is refused.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::core::alarms::{AlarmId, AlarmState};
use crate::core::operator::{Authority, Request};
use crate::core::persisted::{Persisted, Restored, StateFile};

use super::ControllerSetup;

/// The file's name in the state directory.
pub const STATE_FILE_NAME: &str = "controller-state.json";

/// The most bytes read from a state file (one is a few hundred).
const MAX_STATE_BYTES: u64 = 64 * 1024;

/// Where the state goes: `state_path`, else in `state_dir` (`$STATE_DIRECTORY`, its first
/// entry); None: nowhere.
pub fn resolve(state_path: Option<&Path>, state_dir: Option<&Path>) -> Option<PathBuf> {
    state_path.map(Path::to_path_buf).or_else(|| state_dir.map(|d| d.join(STATE_FILE_NAME)))
}

/// `$STATE_DIRECTORY` as systemd sets it (several directories colon-separated: the first is
/// the unit's own).
pub fn state_directory() -> Option<PathBuf> {
    let v = std::env::var_os("STATE_DIRECTORY")?;
    let s = v.to_str()?.split(':').next()?.to_string();
    (!s.is_empty()).then(|| PathBuf::from(s))
}

/// Read the state file at `path`: None when there is none (a first start); an error says why
/// it cannot be read or parsed.
pub fn read(path: &Path) -> Result<Option<StateFile>, String> {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("cannot read it: {e}")),
    };
    if !meta.file_type().is_file() {
        return Err("not a regular file".into());
    }
    if meta.len() > MAX_STATE_BYTES {
        return Err(format!("{} bytes: larger than a state file ({MAX_STATE_BYTES})", meta.len()));
    }
    let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read it: {e}"))?;
    serde_json::from_str(&text).map(Some).map_err(|e| format!("not a state file: {e}"))
}

/// Write `bytes` to `path` atomically: `.NAME.tmp` beside it, written and fsynced, renamed
/// over `path`, the directory fsynced (mode 0600; the directory is created if missing).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::os::unix::fs::OpenOptionsExt as _;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp"));
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)?;
    f.write_all(bytes)?;
    f.sync_all()?;
    drop(f);
    std::fs::rename(&tmp, path)?;
    std::fs::File::open(dir)?.sync_all()
}

/// What a start restores: the state for the core, and what the recording and `status` say.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Plan {
    /// The state to restore (None: nothing to restore).
    pub state: Option<Persisted>,
    /// What the recording's header keeps (and a replay applies), and `status` shows.
    pub restored: Restored,
}

/// Why a start is refused: a saved trip with no alarms to hold it.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct StartRefused(pub String);

/// What to start from, given the file at `path` as [`read`] found it, for `setup`.
pub fn plan(
    setup: &ControllerSetup,
    path: &Path,
    read: Result<Option<StateFile>, String>,
) -> Result<Plan, StartRefused> {
    let shown = path.display().to_string();
    let mut restored = Restored { path: Some(shown.clone()), ..Restored::default() };
    let file = match read {
        Ok(None) => return Ok(Plan { state: None, restored }),
        Ok(Some(f)) => f,
        Err(why) => {
            restored.unknown = Some(format!("{shown}: {why}"));
            return unknown(setup, restored, None);
        }
    };
    let mut state = match file.state() {
        Ok(s) => s,
        Err(why) => {
            restored.unknown = Some(format!("{shown}: {why}"));
            return unknown(setup, restored, None);
        }
    };
    let mut why = Vec::new();
    let alarms_on = setup.config().alarms.enabled;
    let core = setup.core(None, 0);
    let (configured, _) = core.alarms();
    for (i, id) in AlarmId::ALL.into_iter().enumerate() {
        let st = state.alarms[i];
        if st != AlarmState::Normal && !configured.get(id).enabled {
            if id.is_trip() {
                return Err(StartRefused(format!(
                    "{shown}: the saved state holds the trip {} {} but that alarm is not \
                     configured now (alarms.enabled, alarms.{}.enabled): a restart is not a \
                     reset; configure it again, or check the reactor and remove the file",
                    id.name(),
                    st.as_str(),
                    id.name()
                )));
            }
            state.alarms[i] = AlarmState::Normal;
        }
    }
    let model = setup.model();
    let limits = setup.operator_limits();
    for (what, t) in [
        ("the saved set point", state.setpoint_target_k),
        ("the saved ramp's point", state.setpoint_current_k),
    ] {
        let req = Request::Setpoint { temperature_k: t, ramp_k_per_min: None };
        if let Err(e) = crate::core::operator::validate(req, &model, &limits, 0) {
            why.push(format!("{what}, {t} K, is refused now: {e}"));
        }
    }
    if !why.is_empty() {
        // The configured set point instead; where the ramp was is meaningless without it.
        let p = core.operator_view().setpoint;
        (state.setpoint_target_k, state.setpoint_current_k, state.ramp_k_per_min) =
            (p.target_k, p.current_k, 0.0);
    }
    if state.ramp_k_per_min > limits.max_ramp_k_per_min {
        why.push(format!(
            "the saved ramp, {} K/min, is faster than operator.max_ramp_k_per_min ({} K/min)",
            state.ramp_k_per_min, limits.max_ramp_k_per_min
        ));
        state.ramp_k_per_min = limits.max_ramp_k_per_min;
    }
    if state.authority == Authority::Manual {
        let u = state.manual_u_cal_cm2_s_k;
        let req = Request::Manual { u_cal_cm2_s_k: u };
        if let Err(e) = crate::core::operator::validate(req, &model, &limits, 0) {
            why.push(format!("the saved manual U is refused now: {e}; auto instead"));
            (state.authority, state.manual_u_cal_cm2_s_k) = (Authority::Auto, f64::NAN);
        }
    }
    restored.state = Some(file);
    if why.is_empty() {
        return Ok(Plan { state: Some(state), restored });
    }
    restored.unknown = Some(format!("{shown}: {}", why.join("; ")));
    if !alarms_on {
        return Err(StartRefused(format!(
            "{}; with the alarms off there is no trip to start in: fix the configuration or \
             the file",
            restored.unknown.as_deref().unwrap_or_default()
        )));
    }
    Ok(Plan { state: Some(state), restored })
}

fn unknown(
    setup: &ControllerSetup,
    restored: Restored,
    state: Option<Persisted>,
) -> Result<Plan, StartRefused> {
    if !setup.config().alarms.enabled {
        return Err(StartRefused(format!(
            "{}: the state saved before the restart cannot be restored, and with the alarms \
             off there is no trip to start in: check the reactor, then remove or fix the file",
            restored.unknown.as_deref().unwrap_or_default()
        )));
    }
    Ok(Plan { state, restored })
}

/// The plan a recording's header describes (what the daemon restored), for a replay: the
/// state as the daemon took it, and whether it started with the `state_unknown` trip.
pub fn replayed(setup: &ControllerSetup, restored: &Restored) -> Plan {
    let path = restored.path.clone().unwrap_or_default();
    let read = match (&restored.state, &restored.unknown) {
        (Some(f), _) => Ok(Some(f.clone())),
        (None, Some(why)) => Err(why.clone()),
        (None, None) => Ok(None),
    };
    let mut plan = plan(setup, Path::new(&path), read).unwrap_or_default();
    // The reason as recorded (the replay reads no file).
    plan.restored = restored.clone();
    plan
}

/// Start `core` from `plan`: restore its state, then raise `state_unknown` if the plan says
/// the saved state could not be (wholly) restored. The daemon and a replay do the same.
pub fn apply(core: &mut crate::core::controller::ControllerCore, plan: &Plan) {
    if let Some(s) = &plan.state {
        core.restore(s);
    }
    if plan.restored.unknown.is_some() {
        core.raise_state_unknown();
    }
}

/// The saving end on the tokio side: the last state written, when, and how the last write
/// went.
#[derive(Debug)]
pub struct Saver {
    path: PathBuf,
    last: Option<Persisted>,
    last_write_ns: u64,
    /// The last write failed: its kind and the error in words.
    error: Option<(std::io::ErrorKind, String)>,
    writes: u64,
}

/// How saving stands, for the control socket's board (`Copy`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SaveStatus {
    /// A state file is kept.
    pub enabled: bool,
    /// The last write failed, of this kind (None: it did not, or none was made yet).
    pub error: Option<std::io::ErrorKind>,
    /// Writes made so far (successful or not).
    pub writes: u64,
}

impl Saver {
    /// Save to `path`.
    pub fn new(path: PathBuf) -> Saver {
        Saver { path, last: None, last_write_ns: 0, error: None, writes: 0 }
    }

    /// Its file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// How it stands.
    pub fn status(&self) -> SaveStatus {
        SaveStatus { enabled: true, error: self.error.as_ref().map(|e| e.0), writes: self.writes }
    }

    /// Save `p` (from a snapshot drained at monotonic `now_ns`, wall clock `now_unix_ns`) if it
    /// differs from the last written: at once, or for a ramp's progress alone at most once a
    /// second; after a failed write, again at most once a second. The write's outcome when
    /// one was made (Err: the error in words).
    pub fn save(
        &mut self,
        p: &Persisted,
        now_ns: u64,
        now_unix_ns: u64,
    ) -> Option<Result<(), String>> {
        let second = now_ns.saturating_sub(self.last_write_ns) >= 1_000_000_000;
        let due = match &self.last {
            _ if self.error.is_some() => second,
            None => true,
            Some(l) if l == p => false,
            Some(l) if l.same_but_the_ramp(p) => second,
            Some(_) => true,
        };
        if !due {
            return None;
        }
        let text = serde_json::to_string_pretty(&p.to_file(now_unix_ns)).unwrap_or_default() + "\n";
        let r = write_atomic(&self.path, text.as_bytes());
        self.last_write_ns = now_ns;
        self.writes += 1;
        Some(match r {
            Ok(()) => {
                self.last = Some(*p);
                self.error = None;
                Ok(())
            }
            Err(e) => {
                let words = format!("{}: cannot write: {e}", self.path.display());
                self.error = Some((e.kind(), words.clone()));
                Err(words)
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::alarms::AlarmId;

    fn setup() -> ControllerSetup {
        let text =
            r#"{ "listen": "127.0.0.1:0", "plant": "127.0.0.1:9", "alarms": { "enabled": true } }"#;
        ControllerSetup::parse("c.json", text).unwrap()
    }

    fn saved() -> Persisted {
        let core = setup().core(None, 0);
        let mut p = Persisted::of(&core.alarms().0, &core.operator_view());
        p.alarms[0] = AlarmState::Latched;
        (p.authority, p.manual_u_cal_cm2_s_k) = (Authority::Manual, 7e-4);
        (p.setpoint_target_k, p.setpoint_current_k) = (450.0, 450.0);
        p
    }

    #[test]
    fn a_saved_state_is_written_atomically_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = resolve(None, Some(dir.path())).unwrap();
        assert_eq!(path, dir.path().join(STATE_FILE_NAME));
        assert_eq!(
            resolve(Some(Path::new("/x/s.json")), Some(dir.path())).unwrap(),
            Path::new("/x/s.json")
        );
        assert_eq!(resolve(None, None), None);
        assert_eq!(read(&path), Ok(None), "no file: a first start");
        let mut s = Saver::new(path.clone());
        let p = saved();
        assert_eq!(s.save(&p, 1, 1_700_000_000_000_000_000), Some(Ok(())));
        assert_eq!(s.save(&p, 2, 2), None, "unchanged: not written again");
        let f = read(&path).unwrap().unwrap();
        assert_eq!(f.state().unwrap(), p);
        assert_eq!(f.written_unix_ns, 1_700_000_000_000_000_000);
        // No temporary left beside it; mode 0600.
        use std::os::unix::fs::PermissionsExt as _;
        let names: Vec<_> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, [STATE_FILE_NAME]);
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
        // A ramp's progress alone: once a second.
        let mut q = p;
        (q.setpoint_current_k, q.ramp_k_per_min) = (449.0, 5.0);
        let mut r = q;
        r.setpoint_current_k = 448.5;
        assert_eq!(s.save(&q, 3, 3), Some(Ok(())), "a new ramp: at once");
        assert_eq!(s.save(&r, 500_000_000, 4), None);
        assert_eq!(s.save(&r, 1_000_000_003, 5), Some(Ok(())));
    }

    #[test]
    fn a_failed_write_says_why_and_is_tried_again() {
        let dir = tempfile::tempdir().unwrap();
        // A directory where the file should be: rename fails.
        let path = dir.path().join("state.json");
        std::fs::create_dir(&path).unwrap();
        let mut s = Saver::new(path.clone());
        let e = s.save(&saved(), 1, 1).unwrap().unwrap_err();
        assert!(e.starts_with(&format!("{}: cannot write", path.display())), "{e}");
        assert!(s.status().error.is_some());
        assert_eq!(s.save(&saved(), 2, 2), None, "again after a second");
        std::fs::remove_dir(&path).unwrap();
        assert_eq!(s.save(&saved(), 1_000_000_002, 3), Some(Ok(())));
        assert_eq!(s.status(), SaveStatus { enabled: true, error: None, writes: 2 });
    }

    /// What a start restores: a first start nothing; a good file all of it; a file that
    /// cannot be read, or a part the configuration now refuses, the `state_unknown` trip with
    /// the reason (and what can be restored); a saved trip without its alarm, no start.
    #[test]
    fn a_start_restores_what_it_can_and_trips_on_what_it_cannot() {
        let s = setup();
        let path = Path::new("/state/controller-state.json");
        let p = plan(&s, path, Ok(None)).unwrap();
        assert_eq!((p.state, p.restored.unknown.as_deref()), (None, None));
        let good = saved().to_file(1);
        let p = plan(&s, path, Ok(Some(good.clone()))).unwrap();
        assert_eq!(p.state, Some(saved()));
        assert_eq!(p.restored.unknown, None);
        let mut core = s.core(None, 0);
        apply(&mut core, &p);
        assert!(core.tripped());
        assert_eq!(core.operator_view().authority, Authority::Manual);
        assert_eq!(core.setpoint().temperature_k, 450.0);
        // Unreadable: nothing restored, state_unknown.
        let p = plan(&s, path, Err("not a state file: EOF".into())).unwrap();
        assert_eq!(p.state, None);
        assert_eq!(
            p.restored.unknown.as_deref(),
            Some("/state/controller-state.json: not a state file: EOF")
        );
        let mut core = s.core(None, 0);
        apply(&mut core, &p);
        assert!(core.tripped());
        assert_eq!(core.alarms().0.get(AlarmId::StateUnknown).state, AlarmState::Unacknowledged);
        // A set point refused now: the rest restored, the configured set point, state_unknown.
        let mut far = saved();
        (far.setpoint_target_k, far.setpoint_current_k) = (485.0, 485.0);
        let p = plan(&s, path, Ok(Some(far.to_file(1)))).unwrap();
        let st = p.state.unwrap();
        assert_eq!((st.setpoint_target_k, st.authority), (460.91, Authority::Manual));
        let why = p.restored.unknown.unwrap();
        assert!(why.contains("the saved set point, 485 K, is refused now: set point 485 K is outside the operator limits"), "{why}");
        // Alarms off: no trip to start in.
        let off = ControllerSetup::parse(
            "c.json",
            r#"{ "listen": "127.0.0.1:0", "plant": "127.0.0.1:9" }"#,
        )
        .unwrap();
        let e = plan(&off, path, Err("bad".into())).unwrap_err().to_string();
        assert!(e.contains("no trip to start in"), "{e}");
        let e = plan(&off, path, Ok(Some(good))).unwrap_err().to_string();
        assert!(
            e.contains(
                "holds the trip estimate_high_high LATCHED but that alarm is not configured"
            ),
            "{e}"
        );
        // A replay's plan from the recorded header is the daemon's.
        let daemon = plan(&s, path, Ok(Some(far.to_file(1)))).unwrap();
        assert_eq!(replayed(&s, &daemon.restored), daemon);
    }
}
