//! The flight recorder: every input of the controller core and every command it produced, in
//! a compact, versioned, append-only file, so that `cstrctl replay` can run a fresh core
//! through the same inputs and check its commands bit for bit.
//!
//! What the core's outputs depend on, and so what is recorded:
//! - the configuration it was built with (the whole controller config as JSON), the monotonic
//!   time it was built at (`core_start_ns`: the sample timeout counts from it) and which HMAC
//!   key it verifies with (a fingerprint, never the key);
//! - every datagram handed to `handle_datagram`: bytes (up to `MAX_DATAGRAM + 1`, the
//!   receive buffer: an oversized datagram arrives truncated to that and is refused as such),
//!   source address and the receive time it was handed;
//! - every `poll_command`: its three arguments (monotonic now, the wall clock, consecutive
//!   misses) and the command's bytes as sent; beside them the tick's timing for figures;
//! - every run-time change (SIGHUP reload): the tick and the new configuration;
//! - the final fail-safe command on exit.
//!
//! The core reads no clock, random number or environment of its own (time comes in as
//! arguments: `controller::core`), so nothing else enters.
//!
//! # Real-time side
//! The loop pushes fixed-size [`RecEvent`]s into a preallocated wait-free queue (rtrb) through
//! [`RecorderTx`]: no allocation, lock or system call; a full queue loses the event and counts
//! it. Each event carries a sequence number, so the writer sees a loss as a gap and records
//! it ([`Record::Lost`]): a replay knows where it cannot be exact.
//!
//! # File format (version 1)
//! A file is `MAGIC` (8 bytes) and the format version (u16 LE), then records, each framed as
//! `len: u32 LE`, `crc32: u32 LE` (of the payload, `crc32fast`), `payload: len bytes`. The
//! payload's first byte is the record type; integers are LEB128 varints, times are zigzag
//! varints of the difference to the previous time in the same file (so each file decodes on
//! its own). The first record of every file is a [`Header`] (JSON). A file the writer closed
//! ends with an [`Record::End`] record.
//!
//! # Rotation
//! A file grows to at most `recorder.max_file_bytes`, then the next one of the run starts
//! (index + 1, a header of its own); the oldest files beyond `recorder.max_files` are
//! deleted. The core's state is not checkpointed: a file that does not start its run (an index
//! above 0) replays exactly only after the files before it. `cstrctl replay` says so, and refuses
//! a set whose first file is not the run's first.

use std::io::{BufWriter, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, SocketAddrV4};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::core::config::Validator;
use crate::core::protocol::{DATAGRAM_LEN, Key, MAX_DATAGRAM, Sample};

/// First bytes of every recording file.
pub const MAGIC: &[u8; 8] = b"CSTRREC\n";
/// The format version this code writes and reads.
pub const FORMAT_VERSION: u16 = 1;
/// Length of the magic and the version.
pub const FILE_PREAMBLE_LEN: u64 = 10;
/// Length of a record's frame (length and CRC).
pub const FRAME_LEN: u64 = 8;
/// The longest record payload a reader accepts (a header with a large config is a few KiB).
pub const MAX_RECORD_LEN: u32 = 1 << 20;
/// The most datagram bytes an event holds: the loop's receive buffer.
pub const MAX_BYTES: usize = MAX_DATAGRAM + 1;
/// The extension of recording files.
pub const EXTENSION: &str = "cstrrec";

/// The recorder's configuration (config `recorder`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderSpec {
    /// Record.
    pub enabled: bool,
    /// Directory of the files (created if needed); relative: to the working directory.
    pub dir: PathBuf,
    /// A file is closed and the next started before it would pass this size, bytes.
    pub max_file_bytes: u64,
    /// Files kept in `dir` (the oldest beyond are deleted).
    pub max_files: u32,
    /// Capacity of the queue from the real-time thread, events (each at most 208 bytes).
    pub queue_capacity: usize,
}

impl Default for RecorderSpec {
    fn default() -> Self {
        RecorderSpec {
            enabled: false,
            dir: PathBuf::from("out/recordings"),
            max_file_bytes: 64 << 20,
            max_files: 16,
            queue_capacity: 1 << 14,
        }
    }
}

impl RecorderSpec {
    /// Check every field (named `recorder.…`).
    pub fn validate(&self, v: &mut Validator) {
        if self.dir.as_os_str().is_empty() {
            v.fail("recorder.dir", "\"\"", "a directory path");
        }
        v.int_range("recorder.max_file_bytes", self.max_file_bytes, 1 << 16, 1 << 40);
        v.int_range("recorder.max_files", u64::from(self.max_files), 1, 100_000);
        v.int_range("recorder.queue_capacity", self.queue_capacity as u64, 64, 1 << 22);
    }
}

/// What an event is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    /// A datagram handed to `handle_datagram`.
    Datagram,
    /// A `poll_command` and the command sent.
    Poll,
    /// A run-time change applied at the start of a tick (its configuration comes to the
    /// writer from the non-real-time side, in order).
    Reconfig,
    /// The final fail-safe command.
    Shutdown,
}

/// One event from the real-time thread: fixed size, no heap.
#[derive(Debug, Clone, Copy)]
pub struct RecEvent {
    /// Sequence number (set by [`RecorderTx`]).
    pub seq: u64,
    /// What it is.
    pub kind: EventKind,
    /// The tick.
    pub tick: u64,
    /// Datagram: the receive time handed to the core; Poll: `now_ns` of `poll_command`;
    /// Reconfig: the tick's wakeup.
    pub now_ns: u64,
    /// Poll: `now_unix_ns` of `poll_command`.
    pub unix_ns: u64,
    /// Poll: `consecutive_misses` of `poll_command`.
    pub consecutive_misses: u64,
    /// Poll: the tick's scheduled start.
    pub scheduled_ns: u64,
    /// Poll: its wakeup.
    pub woke_ns: u64,
    /// Poll: when its command left.
    pub sent_ns: u64,
    /// Poll: it missed its deadline.
    pub missed: bool,
    /// Poll: grid starts skipped after it.
    pub skipped: u64,
    /// Poll: samples accepted in the tick.
    pub new_samples: u32,
    /// Poll: datagrams rejected in the tick.
    pub rejected: u32,
    /// Datagram: its source.
    pub src: SocketAddr,
    /// Bytes used of `bytes`.
    pub len: u8,
    /// Datagram: its bytes; Poll and Shutdown: the command's.
    pub bytes: [u8; MAX_BYTES],
}

impl RecEvent {
    /// An empty event of `kind` at `tick`.
    pub const fn new(kind: EventKind, tick: u64) -> Self {
        RecEvent {
            seq: 0,
            kind,
            tick,
            now_ns: 0,
            unix_ns: 0,
            consecutive_misses: 0,
            scheduled_ns: 0,
            woke_ns: 0,
            sent_ns: 0,
            missed: false,
            skipped: 0,
            new_samples: 0,
            rejected: 0,
            src: SocketAddr::V4(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, 0)),
            len: 0,
            bytes: [0; MAX_BYTES],
        }
    }

    /// Copy `b` (at most [`MAX_BYTES`]) into the event.
    pub fn set_bytes(&mut self, b: &[u8]) {
        let n = b.len().min(MAX_BYTES);
        self.bytes[..n].copy_from_slice(&b[..n]);
        self.len = n as u8;
    }

    /// The bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes[..self.len as usize]
    }
}

/// The real-time side of the recorder: a wait-free push that never blocks.
#[derive(Debug)]
pub struct RecorderTx {
    tx: rtrb::Producer<RecEvent>,
    next_seq: u64,
    lost: u64,
    /// `next_seq`, published for the writer: losses at the very end leave no gap before a
    /// later event, so the writer compares its count with this one when it closes.
    pushed: Arc<AtomicU64>,
}

/// The writer's end of the queue.
#[derive(Debug)]
pub struct RecorderRx {
    rx: rtrb::Consumer<RecEvent>,
    pushed: Arc<AtomicU64>,
}

impl RecorderTx {
    /// Push `ev` (numbered here); a full queue loses it and counts it.
    #[inline]
    pub fn push(&mut self, mut ev: RecEvent) {
        ev.seq = self.next_seq;
        self.next_seq += 1;
        if self.tx.push(ev).is_err() {
            self.lost += 1;
        }
        self.pushed.store(self.next_seq, Ordering::Release);
    }

    /// Record a datagram handed to the core at `now_ns` in `tick`.
    #[inline]
    pub fn datagram(&mut self, tick: u64, now_ns: u64, src: SocketAddr, bytes: &[u8]) {
        let mut ev = RecEvent::new(EventKind::Datagram, tick);
        ev.now_ns = now_ns;
        ev.src = src;
        ev.set_bytes(bytes);
        self.push(ev);
    }

    /// Events lost to a full queue.
    pub fn lost(&self) -> u64 {
        self.lost
    }
}

impl RecorderRx {
    /// Events waiting.
    pub fn len(&self) -> usize {
        self.rx.slots()
    }

    /// No event waiting.
    pub fn is_empty(&self) -> bool {
        self.rx.is_empty()
    }

    /// The oldest event waiting.
    pub fn pop(&mut self) -> Option<RecEvent> {
        self.rx.pop().ok()
    }
}

/// A queue of `capacity` events: the real-time end and the writer's.
pub fn queue(capacity: usize) -> (RecorderTx, RecorderRx) {
    let (tx, rx) = rtrb::RingBuffer::new(capacity);
    let pushed = Arc::new(AtomicU64::new(0));
    (RecorderTx { tx, next_seq: 0, lost: 0, pushed: pushed.clone() }, RecorderRx { rx, pushed })
}

/// The first record of every file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// [`FORMAT_VERSION`].
    pub format_version: u16,
    /// The version of `cstrctl` that recorded.
    pub build_version: String,
    /// Names the run: every file of one run has it.
    pub run_id: String,
    /// The file's place in its run, from 0.
    pub file_index: u32,
    /// Sequence number of the file's first event.
    pub first_seq: u64,
    /// The monotonic time the core was built at, ns.
    pub core_start_ns: u64,
    /// A fingerprint of the HMAC key the core verified with ([`key_fingerprint`]); None:
    /// unauthenticated.
    pub key_fingerprint: Option<String>,
    /// The controller configuration the core was built with (file 0), or in force when the
    /// file started (later files).
    pub config: serde_json::Value,
}

/// A fingerprint of `key`: the first 16 bytes, hex, of its tag on a fixed sample. It tells
/// whether a key is the one recorded with, and reveals nothing of the key.
pub fn key_fingerprint(key: &Key) -> String {
    let s = Sample { seq: 0, plant_time_s: 0.0, temperature_k: 0.0, sent_unix_ns: 0 };
    let mut buf = [0u8; MAX_DATAGRAM];
    let n = crate::core::protocol::encode_sample(&s, Some(key), &mut buf);
    buf[DATAGRAM_LEN..n.min(DATAGRAM_LEN + 16)].iter().map(|b| format!("{b:02x}")).collect()
}

/// One record of a file, decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// The file's header.
    Header(Box<Header>),
    /// A datagram handed to the core.
    Datagram {
        /// The tick.
        tick: u64,
        /// The receive time handed to the core.
        now_ns: u64,
        /// Its source.
        src: SocketAddr,
        /// Its bytes.
        bytes: Vec<u8>,
    },
    /// A poll and the command sent.
    Poll(Box<PollRecord>),
    /// A run-time change at the start of `tick`: the new configuration.
    Reconfig {
        /// The tick.
        tick: u64,
        /// The tick's wakeup.
        now_ns: u64,
        /// The new controller configuration.
        config: serde_json::Value,
    },
    /// Events lost (queue full) before the next record.
    Lost {
        /// How many.
        count: u64,
    },
    /// The final fail-safe command's bytes.
    Shutdown {
        /// The tick count at exit.
        tick: u64,
        /// Its bytes.
        command: Vec<u8>,
    },
    /// The writer closed the file: `continued` when the run goes on in the next file.
    End {
        /// The run goes on in the next file.
        continued: bool,
    },
}

/// A poll record.
#[derive(Debug, Clone, PartialEq)]
pub struct PollRecord {
    /// The tick.
    pub tick: u64,
    /// `now_ns` of `poll_command`.
    pub now_ns: u64,
    /// `now_unix_ns` of `poll_command`.
    pub unix_ns: u64,
    /// `consecutive_misses` of `poll_command`.
    pub consecutive_misses: u64,
    /// The tick's scheduled start.
    pub scheduled_ns: u64,
    /// Its wakeup.
    pub woke_ns: u64,
    /// When its command left.
    pub sent_ns: u64,
    /// It missed its deadline.
    pub missed: bool,
    /// Grid starts skipped after it.
    pub skipped: u64,
    /// Samples accepted in it.
    pub new_samples: u32,
    /// Datagrams rejected in it.
    pub rejected: u32,
    /// The command's bytes as sent.
    pub command: Vec<u8>,
}

const T_HEADER: u8 = 1;
const T_DATAGRAM: u8 = 2;
const T_POLL: u8 = 3;
const T_RECONFIG: u8 = 4;
const T_LOST: u8 = 5;
const T_SHUTDOWN: u8 = 6;
const T_END: u8 = 7;

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn zigzag(v: i64) -> u64 {
    ((v << 1) ^ (v >> 63)) as u64
}

fn unzigzag(v: u64) -> i64 {
    ((v >> 1) as i64) ^ -((v & 1) as i64)
}

fn put_bytes(out: &mut Vec<u8>, b: &[u8]) {
    put_varint(out, b.len() as u64);
    out.extend_from_slice(b);
}

fn put_addr(out: &mut Vec<u8>, a: &SocketAddr) {
    match a.ip() {
        IpAddr::V4(ip) => {
            out.push(4);
            out.extend_from_slice(&ip.octets());
        }
        IpAddr::V6(ip) => {
            out.push(6);
            out.extend_from_slice(&ip.octets());
        }
    }
    out.extend_from_slice(&a.port().to_le_bytes());
}

/// The delta state of one file: times relative to the previous one.
#[derive(Debug, Default, Clone, Copy)]
struct Deltas {
    last_t: u64,
    last_offset: i64,
}

impl Deltas {
    fn put_time(&mut self, out: &mut Vec<u8>, t: u64) {
        put_varint(out, zigzag(t.wrapping_sub(self.last_t) as i64));
        self.last_t = t;
    }

    fn put_offset(&mut self, out: &mut Vec<u8>, offset: i64) {
        put_varint(out, zigzag(offset.wrapping_sub(self.last_offset)));
        self.last_offset = offset;
    }
}

/// Encodes records into payloads (a file's delta state).
#[derive(Debug, Default)]
struct Encoder {
    d: Deltas,
}

impl Encoder {
    fn event(&mut self, ev: &RecEvent, reconfig: Option<&serde_json::Value>, out: &mut Vec<u8>) {
        match ev.kind {
            EventKind::Datagram => {
                out.push(T_DATAGRAM);
                put_varint(out, ev.tick);
                self.d.put_time(out, ev.now_ns);
                put_addr(out, &ev.src);
                put_bytes(out, ev.bytes());
            }
            EventKind::Poll => {
                out.push(T_POLL);
                put_varint(out, ev.tick);
                self.d.put_time(out, ev.scheduled_ns);
                self.d.put_time(out, ev.woke_ns);
                self.d.put_time(out, ev.now_ns);
                self.d.put_time(out, ev.sent_ns);
                self.d.put_offset(out, ev.unix_ns.wrapping_sub(ev.now_ns) as i64);
                put_varint(out, ev.consecutive_misses);
                out.push(u8::from(ev.missed));
                put_varint(out, ev.skipped);
                put_varint(out, u64::from(ev.new_samples));
                put_varint(out, u64::from(ev.rejected));
                put_bytes(out, ev.bytes());
            }
            EventKind::Reconfig => {
                out.push(T_RECONFIG);
                put_varint(out, ev.tick);
                self.d.put_time(out, ev.now_ns);
                let json = reconfig.map(|c| c.to_string()).unwrap_or_default();
                put_bytes(out, json.as_bytes());
            }
            EventKind::Shutdown => {
                out.push(T_SHUTDOWN);
                put_varint(out, ev.tick);
                put_bytes(out, ev.bytes());
            }
        }
    }
}

/// A payload being read; errors say what was short or wrong.
struct Cursor<'a> {
    b: &'a [u8],
    at: usize,
}

impl Cursor<'_> {
    fn u8(&mut self) -> Result<u8, String> {
        let v = *self.b.get(self.at).ok_or("record ends early")?;
        self.at += 1;
        Ok(v)
    }

    fn varint(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = self.u8()?;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err("varint longer than 64 bits".into())
    }

    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let end =
            self.at.checked_add(n).filter(|&e| e <= self.b.len()).ok_or("record ends early")?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn bytes(&mut self) -> Result<Vec<u8>, String> {
        let n = self.varint()?;
        let n = usize::try_from(n).map_err(|_| "length out of range")?;
        Ok(self.take(n)?.to_vec())
    }

    fn addr(&mut self) -> Result<SocketAddr, String> {
        let ip = match self.u8()? {
            4 => IpAddr::V4(Ipv4Addr::from(<[u8; 4]>::try_from(self.take(4)?).expect("4"))),
            6 => IpAddr::V6(Ipv6Addr::from(<[u8; 16]>::try_from(self.take(16)?).expect("16"))),
            f => return Err(format!("address family {f} (expected 4 or 6)")),
        };
        let port = u16::from_le_bytes(<[u8; 2]>::try_from(self.take(2)?).expect("2"));
        Ok(SocketAddr::new(ip, port))
    }
}

/// Decodes payloads (a file's delta state).
#[derive(Debug, Default)]
struct Decoder {
    d: Deltas,
}

impl Decoder {
    fn time(&mut self, c: &mut Cursor<'_>) -> Result<u64, String> {
        let t = self.d.last_t.wrapping_add(unzigzag(c.varint()?) as u64);
        self.d.last_t = t;
        Ok(t)
    }

    fn offset(&mut self, c: &mut Cursor<'_>) -> Result<i64, String> {
        let o = self.d.last_offset.wrapping_add(unzigzag(c.varint()?));
        self.d.last_offset = o;
        Ok(o)
    }

    fn record(&mut self, payload: &[u8]) -> Result<Record, String> {
        let mut c = Cursor { b: payload, at: 0 };
        let r = match c.u8()? {
            T_HEADER => {
                let h: Header = serde_json::from_slice(c.take(payload.len() - 1)?)
                    .map_err(|e| format!("header: {e}"))?;
                Record::Header(Box::new(h))
            }
            T_DATAGRAM => Record::Datagram {
                tick: c.varint()?,
                now_ns: self.time(&mut c)?,
                src: c.addr()?,
                bytes: c.bytes()?,
            },
            T_POLL => {
                let tick = c.varint()?;
                let scheduled_ns = self.time(&mut c)?;
                let woke_ns = self.time(&mut c)?;
                let now_ns = self.time(&mut c)?;
                let sent_ns = self.time(&mut c)?;
                let unix_ns = now_ns.wrapping_add(self.offset(&mut c)? as u64);
                let consecutive_misses = c.varint()?;
                let missed = c.u8()? != 0;
                let skipped = c.varint()?;
                let new_samples = c.varint()? as u32;
                let rejected = c.varint()? as u32;
                let command = c.bytes()?;
                Record::Poll(Box::new(PollRecord {
                    tick,
                    now_ns,
                    unix_ns,
                    consecutive_misses,
                    scheduled_ns,
                    woke_ns,
                    sent_ns,
                    missed,
                    skipped,
                    new_samples,
                    rejected,
                    command,
                }))
            }
            T_RECONFIG => {
                let tick = c.varint()?;
                let now_ns = self.time(&mut c)?;
                let json = c.bytes()?;
                let config = serde_json::from_slice(&json)
                    .map_err(|e| format!("reconfiguration at tick {tick}: {e}"))?;
                Record::Reconfig { tick, now_ns, config }
            }
            T_LOST => Record::Lost { count: c.varint()? },
            T_SHUTDOWN => Record::Shutdown { tick: c.varint()?, command: c.bytes()? },
            T_END => Record::End { continued: c.u8()? != 0 },
            t => return Err(format!("unknown record type {t}")),
        };
        if c.at != payload.len() {
            return Err(format!("{} bytes left over in the record", payload.len() - c.at));
        }
        Ok(r)
    }
}

/// A recording file that cannot be read on from some point.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}: at byte {offset}: {message}")]
pub struct ReadError {
    /// The file.
    pub file: String,
    /// Where the bad record (or the short read) starts.
    pub offset: u64,
    /// What is wrong.
    pub message: String,
}

/// The records of one file up to the first that cannot be read, and that error (None: the
/// whole file read).
#[derive(Debug)]
pub struct FileRecords {
    /// The file.
    pub path: PathBuf,
    /// Its records, each with its byte offset.
    pub records: Vec<(u64, Record)>,
    /// The first error; the records before it are good.
    pub error: Option<ReadError>,
    /// Bytes of the file.
    pub len: u64,
}

/// Read a recording file: every record up to the first bad one (a bad CRC or length, an
/// undecodable record, or the end of the file inside a record).
pub fn read_file(path: &Path) -> std::io::Result<FileRecords> {
    let data = std::fs::read(path)?;
    let file = path.display().to_string();
    let mut out = FileRecords {
        path: path.to_path_buf(),
        records: Vec::new(),
        error: None,
        len: data.len() as u64,
    };
    let fail = |offset: u64, message: String| ReadError { file: file.clone(), offset, message };
    if data.len() < FILE_PREAMBLE_LEN as usize || &data[..8] != MAGIC {
        out.error = Some(fail(0, "not a cstrctl recording (no magic bytes \"CSTRREC\")".into()));
        return Ok(out);
    }
    let version = u16::from_le_bytes([data[8], data[9]]);
    if version != FORMAT_VERSION {
        out.error = Some(fail(
            8,
            format!("format version {version}; this cstrctl reads version {FORMAT_VERSION}"),
        ));
        return Ok(out);
    }
    let mut dec = Decoder::default();
    let mut at = FILE_PREAMBLE_LEN as usize;
    while at < data.len() {
        let off = at as u64;
        if data.len() - at < FRAME_LEN as usize {
            out.error = Some(fail(
                off,
                format!(
                    "truncated: {} bytes where a record frame of {FRAME_LEN} starts",
                    data.len() - at
                ),
            ));
            break;
        }
        let len = u32::from_le_bytes(data[at..at + 4].try_into().expect("4"));
        let crc = u32::from_le_bytes(data[at + 4..at + 8].try_into().expect("4"));
        if len == 0 || len > MAX_RECORD_LEN {
            out.error = Some(fail(off, format!("bad record length {len} (1 to {MAX_RECORD_LEN})")));
            break;
        }
        let start = at + FRAME_LEN as usize;
        let Some(payload) = data.get(start..start + len as usize) else {
            out.error = Some(fail(
                off,
                format!("truncated: a record of {len} bytes, {} in the file", data.len() - start),
            ));
            break;
        };
        let actual = crc32fast::hash(payload);
        if actual != crc {
            out.error = Some(fail(
                off,
                format!("bad CRC: recorded {crc:08x}, the {len} bytes give {actual:08x}"),
            ));
            break;
        }
        match dec.record(payload) {
            Ok(r) => out.records.push((off, r)),
            Err(e) => {
                out.error = Some(fail(off, e));
                break;
            }
        }
        at = start + len as usize;
    }
    Ok(out)
}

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
    /// Events the real-time side lost (gaps seen by the writer).
    pub events_lost: u64,
    /// The first file of this run.
    pub first_file: Option<PathBuf>,
    /// Why recording stopped early, if it did.
    pub error: Option<String>,
}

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
}

/// The file name of file `index` of run `run_id`.
pub fn file_name(run_id: &str, index: u32) -> String {
    format!("cstrctl-{run_id}-{index:05}.{EXTENSION}")
}

/// A run id from the wall clock: sortable, unique per start.
pub fn new_run_id() -> String {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{ns:020}")
}

/// The recording files in `dir`, oldest first (by name: run id, then index).
pub fn list_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == EXTENSION)
                && p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("cstrctl-"))
        })
        .collect();
    // By the numbers in the name, not the text: an index past 99999 would sort first.
    v.sort_by_key(|p| (file_order(p), p.clone()));
    Ok(v)
}

/// (run id, file index) of a recording file's name `cstrctl-RUN-INDEX.cstrrec`; None for a
/// name of another shape (sorted first, so it is never taken for the newest).
fn file_order(p: &Path) -> Option<(u128, u64)> {
    let stem = p.file_stem()?.to_str()?.strip_prefix("cstrctl-")?;
    let (run, index) = stem.rsplit_once('-')?;
    Some((run.parse().ok()?, index.parse().ok()?))
}

/// The run id and index of a recording file, from its name.
pub fn parse_file_name(path: &Path) -> Option<(String, u32)> {
    let stem = path.file_stem()?.to_str()?.strip_prefix("cstrctl-")?;
    let (run, index) = stem.rsplit_once('-')?;
    Some((run.to_string(), index.parse().ok()?))
}

struct OpenFile {
    out: BufWriter<std::fs::File>,
    bytes: u64,
    enc: Encoder,
}

/// The writer: drains the queue into files. Runs on a thread of its own.
struct Writer {
    setup: WriterSetup,
    index: u32,
    file: Option<OpenFile>,
    report: WriterReport,
    next_seq: u64,
    config: serde_json::Value,
    payload: Vec<u8>,
}

impl Writer {
    fn open(&mut self, first_seq: u64) -> std::io::Result<()> {
        let dir = &self.setup.spec.dir;
        std::fs::create_dir_all(dir)?;
        let path = dir.join(file_name(&self.setup.run_id, self.index));
        let f = std::fs::OpenOptions::new().write(true).create_new(true).open(&path)?;
        let mut out = BufWriter::with_capacity(1 << 16, f);
        out.write_all(MAGIC)?;
        out.write_all(&FORMAT_VERSION.to_le_bytes())?;
        self.file = Some(OpenFile { out, bytes: FILE_PREAMBLE_LEN, enc: Encoder::default() });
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
        };
        let mut p = vec![T_HEADER];
        p.extend_from_slice(&serde_json::to_vec(&h).map_err(std::io::Error::other)?);
        self.frame(&p)?;
        // The header on disk at once: a daemon that fails right after start leaves a file
        // that says what it was, not an empty one.
        if let Some(f) = self.file.as_mut() {
            f.out.flush()?;
        }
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
        let f = self.file.as_mut().expect("a file is open");
        f.out.write_all(&(payload.len() as u32).to_le_bytes())?;
        f.out.write_all(&crc32fast::hash(payload).to_le_bytes())?;
        f.out.write_all(payload)?;
        let n = FRAME_LEN + payload.len() as u64;
        f.bytes += n;
        self.report.bytes_written += n;
        self.report.records_written += 1;
        Ok(())
    }

    fn close(&mut self, continued: bool) -> std::io::Result<()> {
        if self.file.is_some() {
            self.frame(&[T_END, u8::from(continued)])?;
            let mut f = self.file.take().expect("open");
            f.out.flush()?;
            f.out.get_ref().sync_data()?;
        }
        Ok(())
    }

    fn write_event(
        &mut self,
        ev: &RecEvent,
        reconfigs: &std::sync::mpsc::Receiver<serde_json::Value>,
    ) -> std::io::Result<()> {
        if ev.seq != self.next_seq {
            let count = ev.seq.wrapping_sub(self.next_seq);
            self.report.events_lost += count;
            let mut p = vec![T_LOST];
            put_varint(&mut p, count);
            if self.file.is_some() {
                self.frame(&p)?;
            }
        }
        self.next_seq = ev.seq + 1;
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
        self.file.as_mut().expect("open").enc.event(ev, reconfig.as_ref(), &mut p);
        if self.file.as_ref().expect("open").bytes + FRAME_LEN + p.len() as u64 + 10 > max {
            self.close(true)?;
            self.index += 1;
            self.open(ev.seq)?;
            p.clear();
            self.file.as_mut().expect("open").enc.event(ev, reconfig.as_ref(), &mut p);
        }
        let r = self.frame(&p);
        self.payload = p;
        r
    }
}

/// The writer's thread: drains `rx` into files under `setup.spec.dir` until `stop` is set and
/// the queue is empty. `reconfigs` brings the configuration of each run-time change, in the
/// order they were handed to the loop. An I/O error stops the recording (the queue is still
/// drained, so the loop never notices) and is reported.
pub fn spawn_writer(
    setup: WriterSetup,
    rx: RecorderRx,
    reconfigs: std::sync::mpsc::Receiver<serde_json::Value>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<WriterReport>> {
    let config = setup.config.clone();
    let mut w = Writer {
        setup,
        index: 0,
        file: None,
        report: WriterReport::default(),
        next_seq: 0,
        config,
        payload: Vec::with_capacity(256),
    };
    // The first file is opened here, so that a directory that cannot be written is an error
    // at start-up, not a silent loss.
    w.open(0)?;
    let RecorderRx { mut rx, pushed } = rx;
    std::thread::Builder::new().name("cstrctl-recorder".into()).spawn(move || {
        let mut failed = false;
        loop {
            let stopping = stop.load(Ordering::Acquire);
            let mut any = false;
            while let Ok(ev) = rx.pop() {
                any = true;
                if !failed {
                    if let Err(e) = w.write_event(&ev, &reconfigs) {
                        w.report.error = Some(format!("{}: {e}", w.setup.spec.dir.display()));
                        tracing::error!(error = %e, dir = %w.setup.spec.dir.display(), "recording stopped");
                        failed = true;
                        w.file = None;
                    }
                }
            }
            if any && !failed {
                if let Some(f) = w.file.as_mut() {
                    if let Err(e) = f.out.flush() {
                        w.report.error = Some(format!("{}: {e}", w.setup.spec.dir.display()));
                        failed = true;
                        w.file = None;
                    }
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
        let total = pushed.load(Ordering::Acquire);
        if total > w.next_seq {
            let count = total - w.next_seq;
            w.report.events_lost += count;
            if !failed {
                let mut p = vec![T_LOST];
                put_varint(&mut p, count);
                if let Err(e) = w.frame(&p) {
                    w.report.error = Some(format!("{}: {e}", w.setup.spec.dir.display()));
                    failed = true;
                }
            }
        }
        if !failed {
            if let Err(e) = w.close(false) {
                w.report.error = Some(format!("{}: {e}", w.setup.spec.dir.display()));
            }
        }
        w.report
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_and_zigzag_round_trip() {
        for v in [0u64, 1, 127, 128, 300, u64::MAX >> 1, u64::MAX] {
            let mut b = Vec::new();
            put_varint(&mut b, v);
            assert_eq!(Cursor { b: &b, at: 0 }.varint().unwrap(), v);
        }
        for v in [0i64, -1, 1, i64::MIN, i64::MAX, -123_456_789] {
            assert_eq!(unzigzag(zigzag(v)), v);
        }
    }

    #[test]
    fn events_encode_and_decode_to_the_same_values() {
        let mut enc = Encoder::default();
        let mut dec = Decoder::default();
        let mut d = RecEvent::new(EventKind::Datagram, 7);
        d.now_ns = 1_000_000_123;
        d.src = "[::1]:9101".parse().unwrap();
        d.set_bytes(&[1, 2, 3]);
        let mut p = RecEvent::new(EventKind::Poll, 7);
        (p.scheduled_ns, p.woke_ns, p.now_ns, p.sent_ns) =
            (999_000_000, 1_000_000_000, 1_000_000_200, 1_000_000_300);
        p.unix_ns = 1_700_000_000_000_000_000;
        (p.consecutive_misses, p.missed, p.skipped, p.new_samples, p.rejected) = (3, true, 2, 1, 4);
        p.set_bytes(&[9; 40]);
        for _ in 0..2 {
            let mut b = Vec::new();
            enc.event(&d, None, &mut b);
            assert_eq!(
                dec.record(&b).unwrap(),
                Record::Datagram { tick: 7, now_ns: d.now_ns, src: d.src, bytes: vec![1, 2, 3] }
            );
            b.clear();
            enc.event(&p, None, &mut b);
            let Record::Poll(r) = dec.record(&b).unwrap() else { panic!("a poll") };
            assert_eq!(
                (r.scheduled_ns, r.woke_ns, r.now_ns, r.sent_ns, r.unix_ns),
                (p.scheduled_ns, p.woke_ns, p.now_ns, p.sent_ns, p.unix_ns)
            );
            assert_eq!(
                (r.consecutive_misses, r.missed, r.skipped, r.new_samples, r.rejected),
                (3, true, 2, 1, 4)
            );
            assert_eq!(r.command, vec![9; 40]);
        }
    }

    /// docs/CONFIG.md gives the queue's memory per event.
    #[test]
    fn an_event_is_at_most_208_bytes() {
        let n = std::mem::size_of::<RecEvent>();
        assert!(n <= 208 && n > 160, "{n}");
    }

    #[test]
    fn file_names_parse_back() {
        let n = file_name("00000000000000000042", 3);
        assert_eq!(parse_file_name(Path::new(&n)), Some(("00000000000000000042".into(), 3)));
    }
}
