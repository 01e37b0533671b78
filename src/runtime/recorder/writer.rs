//! The recorder's writer: a thread of its own that drains the queue into files, rotating
//! them by size and pruning the oldest. The bytes are the format's (`core::recording`); this
//! is only where they go.

use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::RecorderSpec;
use super::files::{file_name, list_files};
use super::queue::RecorderRx;
use crate::core::recording::{
    self, EventKind, FILE_PREAMBLE_LEN, FORMAT_VERSION, FRAME_LEN, Header, RecEvent,
};

/// What the writer did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct WriterReport {
    /// Records written (headers and ends included).
    pub records_written: u64,
    /// Bytes written over all files.
    pub bytes_written: u64,
    /// Files started.
    pub files_started: u64,
    /// Old files deleted by rotation.
    pub files_deleted: u64,
    /// Events in no file: lost to a full queue (gaps seen by the writer), or taken while
    /// recording was stopped (a full disk). The loop's `recorder_events_lost` is this figure.
    pub events_lost: u64,
    /// The first file of this run.
    pub first_file: Option<PathBuf>,
    /// Why recording stopped, the last time it did (it may have resumed in a new file since).
    pub error: Option<String>,
}

/// How often a stopped recording tries to start its next file.
const RETRY: Duration = Duration::from_secs(1);

/// What the writer needs to start.
#[derive(Debug, Clone)]
pub struct WriterSetup {
    /// Directory and limits.
    pub spec: RecorderSpec,
    /// Names the run (and its files).
    pub run_id: String,
    /// The core's start time.
    pub core_start_ns: u64,
    /// Fingerprint of the key, if any.
    pub key_fingerprint: Option<String>,
    /// The configuration (JSON) the core was built with.
    pub config: serde_json::Value,
    /// What the core was started from (the saved state; None: no state file kept).
    pub restored: Option<crate::core::persisted::Restored>,
}

struct OpenFile {
    out: BufWriter<std::fs::File>,
    bytes: u64,
    enc: recording::Encoder,
}

/// The file being written, or none: before the first, after a failure (until the next file
/// starts), after the close.
enum Out {
    Closed,
    Open(OpenFile),
}

impl Out {
    /// The open file. None is open only while recording is stopped, and nothing writes then:
    /// a write that finds none is an error of the recording, not a panic of its thread.
    fn file(&mut self) -> std::io::Result<&mut OpenFile> {
        match self {
            Out::Open(f) => Ok(f),
            Out::Closed => Err(std::io::Error::other("no recording file is open")),
        }
    }

    fn is_open(&self) -> bool {
        matches!(self, Out::Open(_))
    }

    /// The open file, if any; closed after.
    fn take(&mut self) -> Option<OpenFile> {
        match std::mem::replace(self, Out::Closed) {
            Out::Open(f) => Some(f),
            Out::Closed => None,
        }
    }
}

/// The writer: drains the queue into files. Runs on a thread of its own.
struct Writer {
    setup: WriterSetup,
    index: u32,
    out: Out,
    report: WriterReport,
    next_seq: u64,
    config: serde_json::Value,
    payload: Vec<u8>,
    framed: Vec<u8>,
    /// `report.bytes_written`, for readers while it runs (the HTTP endpoint's metrics).
    bytes_counter: Arc<AtomicU64>,
}

impl Writer {
    fn open(&mut self, first_seq: u64) -> std::io::Result<()> {
        let dir = &self.setup.spec.dir;
        std::fs::create_dir_all(dir)?;
        let path = dir.join(file_name(&self.setup.run_id, self.index));
        let f = std::fs::OpenOptions::new().write(true).create_new(true).open(&path)?;
        let mut out = BufWriter::with_capacity(1 << 16, f);
        out.write_all(&recording::preamble())?;
        self.out = Out::Open(OpenFile {
            out,
            bytes: FILE_PREAMBLE_LEN,
            enc: recording::Encoder::default(),
        });
        self.report.files_started += 1;
        if self.report.first_file.is_none() {
            self.report.first_file = Some(path);
        }
        let h = Header {
            format_version: FORMAT_VERSION,
            build_version: env!("CARGO_PKG_VERSION").to_string(),
            run_id: self.setup.run_id.clone(),
            file_index: self.index,
            first_seq,
            core_start_ns: self.setup.core_start_ns,
            key_fingerprint: self.setup.key_fingerprint.clone(),
            config: self.config.clone(),
            // Every file's header says it; a replay (from file 0) applies it.
            restored: self.setup.restored.clone(),
        };
        let mut p = Vec::new();
        recording::header_payload(&h, &mut p).map_err(std::io::Error::other)?;
        self.frame(&p)?;
        // The header on disk at once: a daemon that fails right after start leaves a file
        // that says what it was, not an empty one.
        self.out.file()?.out.flush()?;
        self.prune()
    }

    /// Delete the oldest files beyond `max_files`, never one of this run's the writer has
    /// not rotated past (the one being written): a clock that stepped back would otherwise
    /// make this run sort oldest and lose its newest file.
    fn prune(&mut self) -> std::io::Result<()> {
        let current = self.setup.spec.dir.join(file_name(&self.setup.run_id, self.index));
        let files: Vec<PathBuf> =
            list_files(&self.setup.spec.dir)?.into_iter().filter(|p| *p != current).collect();
        let keep = (self.setup.spec.max_files.max(1) as usize).saturating_sub(1);
        if files.len() > keep {
            for p in &files[..files.len() - keep] {
                std::fs::remove_file(p)?;
                self.report.files_deleted += 1;
            }
        }
        Ok(())
    }

    fn frame(&mut self, payload: &[u8]) -> std::io::Result<()> {
        let f = self.out.file()?;
        self.framed.clear();
        recording::frame(payload, &mut self.framed);
        f.out.write_all(&self.framed)?;
        let n = FRAME_LEN + payload.len() as u64;
        f.bytes += n;
        self.report.bytes_written += n;
        self.bytes_counter.store(self.report.bytes_written, Ordering::Relaxed);
        self.report.records_written += 1;
        Ok(())
    }

    fn lost(&mut self, count: u64) -> std::io::Result<()> {
        let mut p = Vec::new();
        recording::lost_payload(count, &mut p);
        self.frame(&p)
    }

    fn close(&mut self, continued: bool) -> std::io::Result<()> {
        if self.out.is_open() {
            let mut p = Vec::new();
            recording::end_payload(continued, &mut p);
            self.frame(&p)?;
        }
        if let Some(mut f) = self.out.take() {
            f.out.flush()?;
            f.out.get_ref().sync_data()?;
        }
        Ok(())
    }

    /// The events lost to a full queue before `ev` (counted), and `ev` is the last seen.
    fn take_gap(&mut self, ev: &RecEvent) -> u64 {
        let gap = ev.seq.wrapping_sub(self.next_seq);
        self.report.events_lost += gap;
        self.next_seq = ev.seq + 1;
        gap
    }

    /// Recording cannot go on: say so at once, and drop the file (its last record may be torn;
    /// readers stop at the first bad frame).
    fn fail(&mut self, e: &std::io::Error) {
        let dir = self.setup.spec.dir.display().to_string();
        self.report.error = Some(format!("{dir}: {e}"));
        tracing::error!(
            error = %e,
            dir,
            events_lost = self.report.events_lost,
            "recording stopped: events are lost (and counted) until it can write again, then \
             it goes on in a new file"
        );
        self.out = Out::Closed;
    }

    /// `ev` taken from the queue while recording is stopped: counted as lost. A change's
    /// configuration is still taken from its channel, so that the next file's header has the
    /// configuration in force and the next change pairs with its own.
    fn drop_event(
        &mut self,
        ev: &RecEvent,
        rx: &RecorderRx,
        reconfigs: &std::sync::mpsc::Receiver<serde_json::Value>,
    ) -> u64 {
        let gap = self.take_gap(ev);
        self.report.events_lost += 1;
        rx.count_dropped(1);
        if ev.kind == EventKind::Reconfig
            && let Ok(c) = reconfigs.recv_timeout(Duration::from_secs(5))
        {
            self.config = c;
        }
        gap + 1
    }

    /// Start the next file after a failure, its first record the count of `lost` events
    /// since. A file that cannot be started is removed, and the same index tried next time.
    fn resume(&mut self, lost: u64) -> std::io::Result<PathBuf> {
        self.index += 1;
        let path = self.setup.spec.dir.join(file_name(&self.setup.run_id, self.index));
        let r = self.open(self.next_seq).and_then(|()| {
            if lost > 0 {
                self.lost(lost)?;
            }
            self.out.file()?.out.flush()
        });
        match r {
            Ok(()) => Ok(path),
            Err(e) => {
                if let Some(f) = self.out.take() {
                    // Not flushed again on drop: the file goes anyway.
                    drop(f.out.into_parts());
                }
                let _ = std::fs::remove_file(&path);
                self.index -= 1;
                Err(e)
            }
        }
    }

    fn write_event(
        &mut self,
        ev: &RecEvent,
        reconfigs: &std::sync::mpsc::Receiver<serde_json::Value>,
    ) -> std::io::Result<()> {
        let gap = self.take_gap(ev);
        if gap > 0 && self.out.is_open() {
            self.lost(gap)?;
        }
        let reconfig = if ev.kind == EventKind::Reconfig {
            // Sent by the non-real-time side before or right after it handed the change to
            // the loop: wait for it a little.
            let c = reconfigs.recv_timeout(Duration::from_secs(5)).map_err(|_| {
                std::io::Error::other("a reconfiguration was applied but its config never came")
            })?;
            self.config = c;
            Some(self.config.clone())
        } else {
            None
        };
        let mut p = std::mem::take(&mut self.payload);
        p.clear();
        let max = self.setup.spec.max_file_bytes;
        // Encode with the current file's deltas; if it would not fit, start the next file
        // and encode again with its fresh state.
        self.out.file()?.enc.event(ev, reconfig.as_ref(), &mut p);
        if self.out.file()?.bytes + FRAME_LEN + p.len() as u64 + 10 > max {
            self.close(true)?;
            self.index += 1;
            self.open(ev.seq)?;
            p.clear();
            self.out.file()?.enc.event(ev, reconfig.as_ref(), &mut p);
        }
        let r = self.frame(&p);
        self.payload = p;
        r
    }
}

/// The writer's thread: drains `rx` into files under `setup.spec.dir` until `stop` is set and
/// the queue is empty. `reconfigs` brings the configuration of each run-time change, in the
/// order they were handed to the loop. An I/O error stops the recording at once (logged; the
/// queue is still drained, so the loop never notices, and what it drains is counted lost);
/// every [`RETRY`] the next file is tried, and recording goes on there once it can be written.
pub fn spawn_writer(
    setup: WriterSetup,
    rx: RecorderRx,
    reconfigs: std::sync::mpsc::Receiver<serde_json::Value>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<WriterReport>> {
    spawn_writer_counted(setup, rx, reconfigs, stop, Arc::default())
}

/// [`spawn_writer`], keeping `bytes` at the bytes written so far while it runs.
pub fn spawn_writer_counted(
    setup: WriterSetup,
    mut rx: RecorderRx,
    reconfigs: std::sync::mpsc::Receiver<serde_json::Value>,
    stop: Arc<AtomicBool>,
    bytes: Arc<AtomicU64>,
) -> std::io::Result<std::thread::JoinHandle<WriterReport>> {
    let config = setup.config.clone();
    let mut w = Writer {
        setup,
        index: 0,
        out: Out::Closed,
        report: WriterReport::default(),
        next_seq: 0,
        config,
        payload: Vec::with_capacity(256),
        framed: Vec::with_capacity(512),
        bytes_counter: bytes,
    };
    // The first file is opened here, so that a directory that cannot be written is an error
    // at start-up, not a silent loss.
    w.open(0)?;
    std::thread::Builder::new().name("cstrctl-recorder".into()).spawn(move || {
        // While recording is stopped: when it was last tried, and the events lost since it
        // last wrote.
        let mut failed: Option<Instant> = None;
        let mut lost_since = 0;
        loop {
            let stopping = stop.load(Ordering::Acquire);
            let mut any = false;
            while let Some(ev) = rx.pop() {
                any = true;
                if failed.is_some() {
                    lost_since += w.drop_event(&ev, &rx, &reconfigs);
                } else if let Err(e) = w.write_event(&ev, &reconfigs) {
                    // The event being written is lost with the file's unflushed tail.
                    w.report.events_lost += 1;
                    rx.count_dropped(1);
                    w.fail(&e);
                    failed = Some(Instant::now());
                    lost_since = 1;
                }
            }
            if any && failed.is_none() {
                if let Out::Open(f) = &mut w.out {
                    if let Err(e) = f.out.flush() {
                        w.fail(&e);
                        failed = Some(Instant::now());
                        lost_since = 0;
                    }
                }
            }
            if let Some(at) = failed
                && !stopping
                && at.elapsed() >= RETRY
            {
                failed = Some(Instant::now());
                if let Ok(path) = w.resume(lost_since) {
                    tracing::warn!(
                        file = %path.display(),
                        events_lost = w.report.events_lost,
                        lost_while_stopped = lost_since,
                        "recording resumed in a new file"
                    );
                    failed = None;
                    lost_since = 0;
                }
            }
            if stopping && rx.is_empty() {
                break;
            }
            if !any {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        // Events lost after the last one that came through.
        let total = rx.pushed();
        if total > w.next_seq {
            let count = total - w.next_seq;
            w.report.events_lost += count;
            if failed.is_none() {
                if let Err(e) = w.lost(count) {
                    w.fail(&e);
                    failed = Some(Instant::now());
                }
            }
        }
        if failed.is_none() {
            if let Err(e) = w.close(false) {
                w.fail(&e);
            }
        }
        w.report
    })
}
