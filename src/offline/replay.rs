//! `cstrctl replay`: a recording (`crate::runtime::recorder`) fed through a fresh controller core at
//! the recorded times, every command compared bit for bit with the one the daemon sent; and,
//! with another configuration, the same samples through other settings (open loop: the plant
//! never saw those commands, so the other filter integrates with the recorded ones).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};

use crate::core::controller::ControllerCore;
use crate::core::deadline::{TickOutcome, TickTiming};
use crate::core::operator::OperatorCommand;
use crate::core::protocol::{self, Command, Key, MAX_DATAGRAM, Mode};
use crate::core::time::{MonoNs, UnixNs};
use crate::runtime::controller::rt_loop::TickRecord;
use crate::runtime::controller::{ControllerConfig, ControllerSetup};
use crate::runtime::recorder::{self, EventKind, FileRecords, Header, ReadError, RecEvent, Record};

/// The files of one run, in order, read.
#[derive(Debug)]
pub struct Loaded {
    /// The header of the first file.
    pub header: Header,
    /// Every file's records (up to its first bad one).
    pub files: Vec<FileRecords>,
}

/// The files `paths` name, in order: a directory gives its newest run; a file gives itself and
/// the later files of its run beside it.
pub fn resolve(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let files =
                recorder::list_files(p).with_context(|| format!("reading {}", p.display()))?;
            let last = files
                .iter()
                .filter_map(|f| recorder::parse_file_name(f))
                .map(|(run, _)| run)
                .max()
                .ok_or_else(|| {
                    anyhow!("{}: no recording files (cstrctl-*.cstrrec)", p.display())
                })?;
            out.extend(
                files
                    .into_iter()
                    .filter(|f| recorder::parse_file_name(f).is_some_and(|(r, _)| r == last)),
            );
        } else {
            if !p.exists() {
                bail!("{}: no such file", p.display());
            }
            out.push(p.clone());
            if let Some((run, index)) = recorder::parse_file_name(p) {
                let dir =
                    p.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
                let mut later: Vec<(u32, PathBuf)> = recorder::list_files(dir)
                    .unwrap_or_default()
                    .into_iter()
                    .filter_map(|f| {
                        let (r, i) = recorder::parse_file_name(&f)?;
                        (r == run && i > index && !paths.contains(&f)).then_some((i, f))
                    })
                    .collect();
                later.sort();
                out.extend(later.into_iter().map(|(_, f)| f));
            }
        }
    }
    out.dedup();
    Ok(out)
}

/// Read `files` (in order). The first must start with a header; a file that cannot be opened
/// is an error, a bad record is not (it ends the replay there: `FileRecords::error`).
pub fn load(files: &[PathBuf]) -> Result<Loaded> {
    let mut read = Vec::new();
    for f in files {
        read.push(recorder::read_file(f).with_context(|| format!("cannot read {}", f.display()))?);
    }
    let first = read.first().ok_or_else(|| anyhow!("no recording given"))?;
    let header = match first.records.first() {
        Some((_, Record::Header(h))) => (**h).clone(),
        _ => {
            return Err(match &first.error {
                Some(e) => anyhow!("{e}"),
                None => anyhow!("{}: does not start with a header record", first.path.display()),
            });
        }
    };
    Ok(Loaded { header, files: read })
}

/// The first command that differs.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    /// The tick.
    pub tick: u64,
    /// Its poll time (monotonic ns).
    pub now_ns: u64,
    /// The recorded command's bytes.
    pub recorded: Vec<u8>,
    /// The replayed command's bytes.
    pub replayed: Vec<u8>,
}

/// The open-loop comparison with another configuration.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct OpenLoop {
    /// Ticks compared.
    pub ticks: u64,
    /// Ticks at which U differs.
    pub ticks_u_differs: u64,
    /// Changes of U, recorded configuration / other.
    pub u_changes: (u64, u64),
    /// Mean U over the ticks, cal/(cm² s K), recorded / other.
    pub mean_u_cal_cm2_s_k: (f64, f64),
    /// Fail-safe ticks, recorded / other.
    pub fail_safe_ticks: (u64, u64),
    /// Largest |ΔT̂|, K.
    pub max_abs_dt_hat_k: f64,
    /// RMS ΔT̂, K.
    pub rms_dt_hat_k: f64,
    /// Largest |Δβ| where both are finite.
    pub max_abs_dbeta: f64,
    /// Samples accepted, recorded / other.
    pub samples_ok: (u64, u64),
    /// Samples rejected, recorded / other.
    pub samples_rejected: (u64, u64),
    /// Run-time changes not applied to the other configuration.
    pub reconfigs_skipped: u64,
}

/// What a replay found.
#[derive(Debug, Clone, Default)]
pub struct Outcome {
    /// Files replayed.
    pub files: Vec<PathBuf>,
    /// Datagrams fed.
    pub datagrams: u64,
    /// Commands compared (polls and the final one).
    pub commands: u64,
    /// Of them, identical.
    pub identical: u64,
    /// Run-time changes applied.
    pub reconfigs: u64,
    /// Operator commands applied (set points, manual and auto, filter resets, acks).
    pub operator_commands: u64,
    /// The last tick replayed.
    pub last_tick: Option<u64>,
    /// The first command that differs (the replay stops there).
    pub mismatch: Option<Mismatch>,
    /// Why the replay stopped before the end of the recording (a bad or truncated record, lost
    /// events, a missing file).
    pub stopped: Option<String>,
    /// The recording ends without an end record (the daemon did not stop cleanly).
    pub no_end: bool,
    /// Per tick, the record the daemon's telemetry would have had (when asked for).
    pub ticks: Vec<TickRecord>,
    /// Per tick (parallel to `ticks`), the operator's settings in force after it: the set
    /// point and auto or manual, as the recorded operator commands left them.
    pub operator: Vec<crate::core::operator::OperatorView>,
    /// Per tick (parallel to `ticks`), whether the reactor was tripped (the latched trip's
    /// most cooling, which overrides the law, the fail-safe and the operator).
    pub tripped: Vec<bool>,
    /// The comparison with another configuration (when asked for).
    pub open_loop: Option<OpenLoop>,
    /// What the daemon started from, as its recording says (the saved state restored, or why
    /// it started with the `state_unknown` trip); the replay starts from the same.
    pub restored: Option<String>,
    /// The replayed core's alarms at the end (their states, ISA-18.2, and when each last
    /// changed): what the daemon's were, for a replay that is exact.
    pub final_alarms: Option<crate::core::alarms::AlarmView>,
    /// The replayed core's counters at the end (the read-back check's and the bank's among
    /// them).
    pub final_counters: Option<crate::core::controller::CoreCounters>,
}

impl Outcome {
    /// Exact: every command identical, and the whole recording replayed.
    pub fn exact(&self) -> bool {
        self.mismatch.is_none() && self.stopped.is_none() && self.commands == self.identical
    }
}

/// What to do.
#[derive(Debug, Default)]
pub struct Options {
    /// The HMAC key (else the recorded config's `key_file`, if it can be read).
    pub key: Option<Key>,
    /// Replay the samples through this configuration too (open loop).
    pub other: Option<ControllerConfig>,
    /// Keep the per-tick records (for figures).
    pub keep_ticks: bool,
}

/// The recorded configuration of `l`.
pub fn recorded_config(l: &Loaded) -> Result<ControllerConfig> {
    serde_json::from_value(l.header.config.clone())
        .context("the recording's header holds no controller configuration this cstrctl reads")
}

/// The key to replay with: `given`, else the recorded config's `key_file`; checked against the
/// recorded fingerprint.
fn key_for(l: &Loaded, cfg: &ControllerConfig, given: Option<Key>) -> Result<Option<Key>> {
    let Some(fp) = &l.header.key_fingerprint else { return Ok(None) };
    let key = match given {
        Some(k) => k,
        None => match cfg.key_file.as_deref().map(crate::runtime::files::load_key) {
            Some(Ok(k)) => k,
            _ => bail!(
                "the recording was made with an HMAC key (fingerprint {fp}); give it with --key FILE"
            ),
        },
    };
    let have = recorder::key_fingerprint(&key);
    if &have != fp {
        bail!("the key given has fingerprint {have}; the recording was made with {fp}");
    }
    Ok(Some(key))
}

fn describe(bytes: &[u8], key: Option<&Key>) -> String {
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    match protocol::decode_command(bytes, key) {
        Ok(c) => format!(
            "seq {} reply_to {} U {:e} {} [{hex}]",
            c.seq,
            c.reply_to,
            c.u_cal_cm2_s_k,
            if c.mode == Mode::Normal { "normal" } else { "fail-safe" }
        ),
        Err(e) => format!("undecodable ({e}) [{hex}]"),
    }
}

fn encode(core: &ControllerCore, cmd: &Command, key: Option<&Key>) -> Vec<u8> {
    let mut out = [0u8; MAX_DATAGRAM];
    let n = core.encode_command(cmd, key, &mut out);
    out[..n].to_vec()
}

/// Replay `l`. A recording that does not start its run (file index > 0) is refused: the core's
/// state at its start is not recorded.
pub fn replay(l: &Loaded, opts: Options) -> Result<Outcome> {
    let h = &l.header;
    if h.file_index != 0 {
        bail!(
            "{} is file {} of run {}: the recording starts mid-run (the files before it were \
             rotated away or not given), and the core's state at its start is not recorded, \
             so it cannot be replayed exactly; replay from file {}",
            l.files[0].path.display(),
            h.file_index,
            h.run_id,
            recorder::file_name(&h.run_id, 0)
        );
    }
    let cfg = recorded_config(l)?;
    let key = key_for(l, &cfg, opts.key)?;
    let build = |c: &ControllerConfig| {
        ControllerSetup::in_process("the recorded configuration", c.clone())
            .map(|s| s.core(key.clone(), h.core_start_ns))
    };
    let mut core = build(&cfg)?;
    // The state the daemon restored before its first tick, as its header records it.
    let start_from = |core: &mut ControllerCore, c: &ControllerConfig| -> Result<()> {
        if let Some(r) = &h.restored {
            let setup = ControllerSetup::in_process("the recorded configuration", c.clone())?;
            let plan = crate::runtime::controller::state::replayed(&setup, r);
            crate::runtime::controller::state::apply(core, &plan);
        }
        Ok(())
    };
    start_from(&mut core, &cfg)?;
    let model = cfg.physical.groups();
    let mut other: Option<(ControllerCore, OpenLoopAcc)> = match &opts.other {
        None => None,
        Some(o) => {
            // The plant the recording came from is the source to accept, whatever the other
            // file names.
            let o = ControllerConfig { plant: cfg.plant, ..o.clone() };
            let mut oc = build(&o)?;
            start_from(&mut oc, &o)?;
            Some((oc, OpenLoopAcc::default()))
        }
    };
    let restored = h.restored.as_ref().map(|r| match (&r.unknown, &r.state) {
        (Some(why), _) => format!("started with the state_unknown trip: {why}"),
        (None, Some(f)) => match f.state() {
            Ok(p) => format!("restored: {}", p.describe()),
            Err(e) => format!("restored from a state this cstrctl reads as: {e}"),
        },
        (None, None) => "no saved state (a first start)".to_string(),
    });
    let mut out = Outcome {
        files: l.files.iter().map(|f| f.path.clone()).collect(),
        restored,
        ..Default::default()
    };
    let mut ended = false;
    'files: for (i, f) in l.files.iter().enumerate() {
        if ended {
            out.stopped = Some(format!(
                "{}: follows a file that ended the run; not replayed",
                f.path.display()
            ));
            break;
        }
        for (off, r) in &f.records {
            match r {
                Record::Header(fh) => {
                    if fh.run_id != h.run_id || fh.file_index as usize != i {
                        out.stopped = Some(format!(
                            "{}: at byte {off}: file {} of run {}, where file {i} of run {} \
                             was expected (a file of the run is missing)",
                            f.path.display(),
                            fh.file_index,
                            fh.run_id,
                            h.run_id
                        ));
                        break 'files;
                    }
                }
                Record::Event(ev) if ev.kind == EventKind::Datagram => {
                    out.datagrams += 1;
                    out.last_tick = Some(ev.tick);
                    let _ = core.handle_datagram(ev.bytes(), ev.src, ev.now_ns);
                    if let Some((o, _)) = other.as_mut() {
                        let _ = o.handle_datagram(ev.bytes(), ev.src, ev.now_ns);
                    }
                }
                Record::Event(p) if p.kind == EventKind::Poll => {
                    out.last_tick = Some(p.tick);
                    let cmd = core.poll_command(
                        MonoNs(p.now_ns),
                        UnixNs(p.unix_ns),
                        p.consecutive_misses,
                    );
                    let bytes = encode(&core, &cmd, key.as_ref());
                    out.commands += 1;
                    if bytes != p.bytes() {
                        out.mismatch = Some(Mismatch {
                            tick: p.tick,
                            now_ns: p.now_ns,
                            recorded: p.bytes().to_vec(),
                            replayed: bytes,
                        });
                        break 'files;
                    }
                    out.identical += 1;
                    if opts.keep_ticks {
                        out.ticks.push(tick_record(&core, &cmd, p));
                        out.operator.push(core.operator_view());
                        out.tripped.push(core.tripped());
                    }
                    if let Some((o, acc)) = other.as_mut() {
                        // The plant applied the recorded command (`cmd`, checked identical
                        // above), never the other's: the other filter integrates with it.
                        let oc = o.poll_command_applied(
                            MonoNs(p.now_ns),
                            UnixNs(p.unix_ns),
                            p.consecutive_misses,
                            cmd.u_cal_cm2_s_k,
                        );
                        acc.add(&core, &cmd, o, &oc, &model);
                    }
                }
                Record::Event(ev) if ev.kind == EventKind::Operator => {
                    // An input like a datagram: applied at the recorded tick, before its
                    // datagrams, as the loop applied it.
                    let Some(cmd) = OperatorCommand::from_bytes(ev.bytes(), core.model()) else {
                        out.stopped = Some(format!(
                            "{}: at byte {off}: an operator command this cstrctl cannot read \
                             ({} bytes)",
                            f.path.display(),
                            ev.bytes().len()
                        ));
                        break 'files;
                    };
                    out.last_tick = Some(ev.tick);
                    core.operate(&cmd, MonoNs(ev.now_ns));
                    out.operator_commands += 1;
                    if let Some((o, _)) = other.as_mut() {
                        if let Some(c) = OperatorCommand::from_bytes(ev.bytes(), o.model()) {
                            o.operate(&c, MonoNs(ev.now_ns));
                        }
                    }
                }
                Record::Event(ev) => {
                    // The final command (the decoder makes no other kind of event record).
                    let cmd = core.shutdown_command();
                    let bytes = encode(&core, &cmd, key.as_ref());
                    out.commands += 1;
                    if bytes != ev.bytes() {
                        out.mismatch = Some(Mismatch {
                            tick: out.last_tick.map_or(0, |t| t + 1),
                            now_ns: 0,
                            recorded: ev.bytes().to_vec(),
                            replayed: bytes,
                        });
                        break 'files;
                    }
                    out.identical += 1;
                }
                Record::Reconfig { config, .. } => {
                    let new: ControllerConfig = serde_json::from_value(config.clone())
                        .with_context(|| {
                            format!("{}: at byte {off}: reconfiguration", f.path.display())
                        })?;
                    let new = ControllerSetup::in_process("the reconfiguration", new)?;
                    core.reconfigure(&new.reconfig());
                    out.reconfigs += 1;
                    if let Some((_, acc)) = other.as_mut() {
                        acc.reconfigs_skipped += 1;
                    }
                }
                Record::Lost { count } => {
                    out.stopped = Some(format!(
                        "{}: at byte {off}: {count} events lost here (the recorder's queue was \
                         full); the replay cannot be exact beyond",
                        f.path.display()
                    ));
                    break 'files;
                }
                Record::End { continued } => {
                    if !continued {
                        ended = true;
                    }
                }
            }
        }
        if let Some(e) = &f.error {
            out.stopped = Some(stop_text(e, f));
            break;
        }
        if i + 1 == l.files.len() && !ended {
            let last_is_end =
                matches!(f.records.last(), Some((_, Record::End { continued: true })));
            if last_is_end {
                out.stopped = Some(format!(
                    "{}: the run goes on in file {} of run {}, which was not found",
                    f.path.display(),
                    i + 1,
                    h.run_id
                ));
            } else {
                out.no_end = true;
            }
        }
    }
    out.open_loop = other.map(|(o, acc)| acc.finish(&core, &o));
    out.final_alarms = Some(core.alarms().0);
    out.final_counters = Some(*core.counters());
    Ok(out)
}

fn stop_text(e: &ReadError, f: &FileRecords) -> String {
    format!("{e} (of {} bytes; the {} records before it were replayed)", f.len, f.records.len())
}

/// The tick record the daemon's loop made for poll `p` (its telemetry row).
fn tick_record(core: &ControllerCore, cmd: &Command, p: &RecEvent) -> TickRecord {
    let timing = TickTiming {
        scheduled_ns: p.scheduled_ns,
        woke_ns: p.woke_ns,
        sent_ns: p.sent_ns,
        finished_ns: p.sent_ns,
    };
    let outcome = TickOutcome {
        wakeup_latency_ns: p.woke_ns.saturating_sub(p.scheduled_ns),
        exec_ns: p.sent_ns.saturating_sub(p.woke_ns),
        missed: p.missed,
        consecutive_misses: p.consecutive_misses,
    };
    TickRecord::after_command(
        core,
        cmd,
        p.tick,
        timing,
        outcome,
        p.skipped,
        (p.new_samples, p.rejected),
    )
}

#[derive(Debug, Default)]
struct OpenLoopAcc {
    s: OpenLoop,
    /// The other configuration's last command's U.
    last_u_other: Option<f64>,
    sum_u: (f64, f64),
    sum_dt2: f64,
    reconfigs_skipped: u64,
}

impl OpenLoopAcc {
    fn add(
        &mut self,
        a: &ControllerCore,
        ca: &Command,
        b: &ControllerCore,
        cb: &Command,
        model: &crate::core::model::cstr::Cstr,
    ) {
        let s = &mut self.s;
        s.ticks += 1;
        let (ua, ub) = (ca.u_cal_cm2_s_k, cb.u_cal_cm2_s_k);
        if ua != ub {
            s.ticks_u_differs += 1;
        }
        self.sum_u.0 += ua;
        self.sum_u.1 += ub;
        // The other's changes of U as a core counts them (`u_changes`): from U^d, so a first
        // command that is not U^d is one (issue 34: counted from the first command on, the
        // figure was one fewer than the stats').
        let before = self.last_u_other.unwrap_or(b.model().scales.u_d);
        s.u_changes.1 += u64::from(before != ub);
        self.last_u_other = Some(ub);
        s.fail_safe_ticks.0 += u64::from(ca.mode != Mode::Normal);
        s.fail_safe_ticks.1 += u64::from(cb.mode != Mode::Normal);
        let dt = model.temperature(a.estimate().x[1]) - model.temperature(b.estimate().x[1]);
        if dt.is_finite() {
            s.max_abs_dt_hat_k = s.max_abs_dt_hat_k.max(dt.abs());
            self.sum_dt2 += dt * dt;
        }
        let db = a.law_output().0 - b.law_output().0;
        if db.is_finite() {
            s.max_abs_dbeta = s.max_abs_dbeta.max(db.abs());
        }
    }

    fn finish(mut self, a: &ControllerCore, b: &ControllerCore) -> OpenLoop {
        let n = self.s.ticks.max(1) as f64;
        self.s.mean_u_cal_cm2_s_k = (self.sum_u.0 / n, self.sum_u.1 / n);
        self.s.rms_dt_hat_k = (self.sum_dt2 / n).sqrt();
        // The recorded configuration's: its core's own count, exactly what the daemon's
        // stats say. (The other core is fed the recorded commands' U for its filter, so its
        // own counter counts those: its changes are counted from its commands, in `add`.)
        self.s.u_changes.0 = a.counters().u_changes;
        self.s.samples_ok = (a.counters().samples_ok, b.counters().samples_ok);
        self.s.samples_rejected = (a.counters().rejected.total(), b.counters().rejected.total());
        self.s.reconfigs_skipped = self.reconfigs_skipped;
        self.s
    }
}

/// The replay's report, for people.
pub fn text(o: &Outcome, key: Option<&Key>) -> String {
    let mut s = String::new();
    let files: Vec<String> = o.files.iter().map(|f| f.display().to_string()).collect();
    let _ = writeln!(s, "replayed {} file(s): {}", files.len(), files.join(", "));
    if let Some(r) = &o.restored {
        let _ = writeln!(s, "start: {r}");
    }
    let _ = writeln!(
        s,
        "{} datagrams fed, {} run-time changes applied, {} commands compared, {} identical{}",
        o.datagrams,
        o.reconfigs,
        o.commands,
        o.identical,
        o.last_tick.map_or(String::new(), |t| format!(", up to tick {t}"))
    );
    if let Some(m) = &o.mismatch {
        let _ = writeln!(
            s,
            "MISMATCH at tick {} (poll at monotonic {} ns):\n  recorded: {}\n  replayed: {}",
            m.tick,
            m.now_ns,
            describe(&m.recorded, key),
            describe(&m.replayed, key)
        );
    }
    if let Some(e) = &o.stopped {
        let _ = writeln!(s, "STOPPED: {e}");
    }
    if o.no_end {
        let _ = writeln!(
            s,
            "note: the recording has no end record (the daemon did not stop cleanly, or the \
             last file was cut at a record boundary): replayed up to its last record"
        );
    }
    if o.exact() {
        let _ = writeln!(s, "exact: every command bit-for-bit the same");
    }
    if let Some(ol) = &o.open_loop {
        let _ = writeln!(
            s,
            "\nOPEN LOOP — the other configuration's commands were never sent: the samples are \
             those the plant produced under the recorded commands, so these are the other \
             settings' answers to this data, not what a loop running them would have done.\n\
             {:<34} {:>14} {:>14}\n\
             {:<34} {:>14} {:>14}\n\
             {:<34} {:>14} {:>14}\n\
             {:<34} {:>14.6e} {:>14.6e}\n\
             {:<34} {:>14} {:>14}\n\
             {:<34} {:>14} {:>14}\n\
             ticks compared {}, U differs at {} ({:.1} %); T̂ difference max {:.3} K, RMS {:.3} K; β difference max {:.3e}",
            "",
            "recorded",
            "other",
            "changes of U",
            ol.u_changes.0,
            ol.u_changes.1,
            "fail-safe ticks",
            ol.fail_safe_ticks.0,
            ol.fail_safe_ticks.1,
            "mean U, cal/(cm² s K)",
            ol.mean_u_cal_cm2_s_k.0,
            ol.mean_u_cal_cm2_s_k.1,
            "samples accepted",
            ol.samples_ok.0,
            ol.samples_ok.1,
            "samples rejected",
            ol.samples_rejected.0,
            ol.samples_rejected.1,
            ol.ticks,
            ol.ticks_u_differs,
            100.0 * ol.ticks_u_differs as f64 / ol.ticks.max(1) as f64,
            ol.max_abs_dt_hat_k,
            ol.rms_dt_hat_k,
            ol.max_abs_dbeta,
        );
        if ol.reconfigs_skipped > 0 {
            let _ = writeln!(
                s,
                "({} recorded run-time changes were not applied to the other configuration)",
                ol.reconfigs_skipped
            );
        }
    }
    s
}

/// `cstrctl replay`: the text to print and whether the replay was exact (and complete).
pub fn run(
    paths: &[PathBuf],
    key_file: Option<&Path>,
    other: Option<&Path>,
) -> Result<(String, bool)> {
    let files = resolve(paths)?;
    let l = load(&files)?;
    let key = key_file.map(crate::runtime::files::load_key).transpose()?;
    let other = other.map(ControllerSetup::load).transpose()?.map(ControllerSetup::into_config);
    let open_loop = other.is_some();
    let cfg = recorded_config(&l)?;
    let used_key = key_for(&l, &cfg, key.clone())?;
    let o = replay(&l, Options { key, other, keep_ticks: false })?;
    let t = text(&o, used_key.as_ref());
    let ok = if open_loop { o.mismatch.is_none() && o.stopped.is_none() } else { o.exact() };
    Ok((t, ok))
}

/// A recorded run's replay, for `cstrctl hil`'s summary.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Check {
    /// Every command identical and the whole recording replayed.
    pub exact: bool,
    /// Commands compared.
    pub commands: u64,
    /// Of them, identical.
    pub identical: u64,
    /// Why the replay stopped early or what differed (None: exact).
    pub note: Option<String>,
}

/// Replay the newest run in `dir`; an error only if it cannot be read at all. A mismatch is
/// in [`Check::note`] (and `exact` false).
pub fn check_dir(dir: &Path) -> Result<Check> {
    let files = resolve(&[dir.to_path_buf()])?;
    let l = load(&files)?;
    let o = replay(&l, Options::default())?;
    let note = if o.exact() {
        None
    } else {
        Some(
            text(&o, None)
                .lines()
                .filter(|l| {
                    l.starts_with("MISMATCH") || l.starts_with("STOPPED") || l.starts_with("  ")
                })
                .collect::<Vec<_>>()
                .join("; "),
        )
    };
    Ok(Check { exact: o.exact(), commands: o.commands, identical: o.identical, note })
}
