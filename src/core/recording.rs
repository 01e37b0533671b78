//! The flight recorder's format (version 1), on byte slices: the events of the real-time loop
//! and the records of a file, encoded to and decoded from bytes, with their CRC framing. No
//! file, thread or clock here (those are `runtime::recorder`'s): a whole file is built and read
//! back in memory in the tests below.
//!
//! A file is `MAGIC` (8 bytes) and the format version (u16 LE), then records, each framed as
//! `len: u32 LE`, `crc32: u32 LE` (of the payload, `crc32fast`), `payload: len bytes`. The
//! payload's first byte is the record type; integers are LEB128 varints, times are zigzag
//! varints of the difference to the previous time in the same file (so each file decodes on
//! its own). The first record of every file is a [`Header`] (JSON). A file the writer closed
//! ends with an [`Record::End`] record.
//!
//! The event the loop pushes and the event a reader decodes are one type, [`RecEvent`]: what
//! a replay reads back is what the loop recorded, field for field (its sequence number
//! included, counted from the header's `first_seq` and the losses recorded).

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, SocketAddrV4};

use serde::{Deserialize, Serialize};

use crate::core::protocol::{DATAGRAM_LEN, Key, MAX_DATAGRAM, Sample};
use crate::core::tick::TickDone;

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
/// The most datagram bytes an event holds: the loop's receive buffer (an oversized datagram
/// arrives truncated to that and is refused as such).
pub const MAX_BYTES: usize = MAX_DATAGRAM + 1;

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
    /// An operator's command applied at the start of a tick (`core::operator`): its bytes
    /// are `OperatorCommand::to_bytes`.
    Operator,
}

/// One event of the real-time loop: fixed size, no heap. Pushed by the loop, written by the
/// writer, and read back by a replay as the same value. The fields a kind does not use are
/// left at [`RecEvent::new`]'s values.
#[derive(Debug, Clone, Copy)]
pub struct RecEvent {
    /// Sequence number (set by the recorder's queue; on reading, counted from the header).
    pub seq: u64,
    /// What it is.
    pub kind: EventKind,
    /// The tick.
    pub tick: u64,
    /// Datagram: the receive time handed to the core; Poll: `now_ns` of `poll_command`;
    /// Reconfig and Operator: the tick's wakeup.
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
    /// Datagram: its bytes; Poll and Shutdown: the command's; Operator: the operator's
    /// command's.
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

    /// The `Poll` event of the finished tick `done` ([`Tick::finish_tick`]), whose command
    /// went out as `bytes`.
    ///
    /// [`Tick::finish_tick`]: crate::core::tick::Tick::finish_tick
    pub fn poll(done: &TickDone, bytes: &[u8]) -> Self {
        let r = &done.record;
        let mut ev = RecEvent::new(EventKind::Poll, r.tick);
        ev.now_ns = done.poll.now.0;
        ev.unix_ns = done.poll.unix.0;
        ev.consecutive_misses = done.poll.misses_before;
        let t = r.timing;
        (ev.scheduled_ns, ev.woke_ns, ev.sent_ns) = (t.scheduled_ns, t.woke_ns, t.sent_ns);
        (ev.missed, ev.skipped) = (r.outcome.missed, r.skipped);
        (ev.new_samples, ev.rejected) = (r.new_samples, r.rejected);
        ev.set_bytes(bytes);
        ev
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

/// Equal in every field, the bytes compared up to `len` (what lies beyond is not the event's).
impl PartialEq for RecEvent {
    fn eq(&self, o: &Self) -> bool {
        let key = |e: &Self| {
            (
                (e.seq, e.kind, e.tick, e.now_ns, e.unix_ns, e.consecutive_misses),
                (e.scheduled_ns, e.woke_ns, e.sent_ns, e.missed, e.skipped),
                (e.new_samples, e.rejected, e.src),
            )
        };
        key(self) == key(o) && self.bytes() == o.bytes()
    }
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
    /// What the core was started from before its first tick: the state saved before a restart
    /// and whether it could be restored (`core::persisted`); absent in recordings made without
    /// a state file, and in those made before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restored: Option<crate::core::persisted::Restored>,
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
    /// A datagram, a poll and its command, or the final command: the event as pushed.
    Event(Box<RecEvent>),
    /// A run-time change at the start of the event's tick, and its new configuration.
    Reconfig {
        /// The event (its tick, and the tick's wakeup as `now_ns`).
        event: Box<RecEvent>,
        /// The new controller configuration.
        config: serde_json::Value,
    },
    /// Events lost (queue full) before the next record.
    Lost {
        /// How many.
        count: u64,
    },
    /// The writer closed the file: `continued` when the run goes on in the next file.
    End {
        /// The run goes on in the next file.
        continued: bool,
    },
}

const T_HEADER: u8 = 1;
const T_DATAGRAM: u8 = 2;
const T_POLL: u8 = 3;
const T_RECONFIG: u8 = 4;
const T_LOST: u8 = 5;
const T_SHUTDOWN: u8 = 6;
const T_END: u8 = 7;
/// Added in version 1 without a change of version: a reader of before never met one, and
/// the old kinds are unchanged.
const T_OPERATOR: u8 = 8;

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

/// The preamble of every file: the magic and the format version.
pub fn preamble() -> [u8; FILE_PREAMBLE_LEN as usize] {
    let mut p = [0u8; FILE_PREAMBLE_LEN as usize];
    p[..8].copy_from_slice(MAGIC);
    p[8..].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    p
}

/// Append `payload` framed (length, CRC, payload) to `out`.
pub fn frame(payload: &[u8], out: &mut Vec<u8>) {
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
    out.extend_from_slice(payload);
}

/// The payload of a header record.
pub fn header_payload(h: &Header, out: &mut Vec<u8>) -> Result<(), serde_json::Error> {
    out.push(T_HEADER);
    serde_json::to_writer(&mut *out, h)
}

/// The payload of a record of `count` lost events.
pub fn lost_payload(count: u64, out: &mut Vec<u8>) {
    out.push(T_LOST);
    put_varint(out, count);
}

/// The payload of a file's end record.
pub fn end_payload(continued: bool, out: &mut Vec<u8>) {
    out.push(T_END);
    out.push(u8::from(continued));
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

/// Encodes events into payloads, with one file's delta state (a new file, a new encoder).
#[derive(Debug, Default)]
pub struct Encoder {
    d: Deltas,
}

impl Encoder {
    /// Append the payload of `ev` to `out`; `reconfig` is the configuration of a
    /// [`EventKind::Reconfig`] event.
    pub fn event(
        &mut self,
        ev: &RecEvent,
        reconfig: Option<&serde_json::Value>,
        out: &mut Vec<u8>,
    ) {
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
            EventKind::Operator => {
                out.push(T_OPERATOR);
                put_varint(out, ev.tick);
                self.d.put_time(out, ev.now_ns);
                put_bytes(out, ev.bytes());
            }
        }
    }
}

impl Encoder {
    /// Append the payload of `r` to `out`: the inverse of decoding it.
    pub fn record(&mut self, r: &Record, out: &mut Vec<u8>) -> Result<(), serde_json::Error> {
        match r {
            Record::Header(h) => header_payload(h, out)?,
            Record::Event(ev) => self.event(ev, None, out),
            Record::Reconfig { event, config } => self.event(event, Some(config), out),
            Record::Lost { count } => lost_payload(*count, out),
            Record::End { continued } => end_payload(*continued, out),
        }
        Ok(())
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

    fn bytes(&mut self) -> Result<&[u8], String> {
        let n = self.varint()?;
        let n = usize::try_from(n).map_err(|_| "length out of range")?;
        self.take(n)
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

/// Decodes payloads, with one file's delta state and its count of events.
#[derive(Debug, Default)]
struct Decoder {
    d: Deltas,
    next_seq: u64,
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

    fn event(&mut self, kind: EventKind, tick: u64) -> Box<RecEvent> {
        let mut ev = Box::new(RecEvent::new(kind, tick));
        ev.seq = self.next_seq;
        self.next_seq += 1;
        ev
    }

    fn bytes_into(ev: &mut RecEvent, b: &[u8]) -> Result<(), String> {
        if b.len() > MAX_BYTES {
            return Err(format!("{} bytes in an event (at most {MAX_BYTES})", b.len()));
        }
        ev.set_bytes(b);
        Ok(())
    }

    fn record(&mut self, payload: &[u8]) -> Result<Record, String> {
        let mut c = Cursor { b: payload, at: 0 };
        let r = match c.u8()? {
            T_HEADER => {
                let h: Header = serde_json::from_slice(c.take(payload.len() - 1)?)
                    .map_err(|e| format!("header: {e}"))?;
                self.next_seq = h.first_seq;
                Record::Header(Box::new(h))
            }
            T_DATAGRAM => {
                let mut ev = self.event(EventKind::Datagram, c.varint()?);
                ev.now_ns = self.time(&mut c)?;
                ev.src = c.addr()?;
                Self::bytes_into(&mut ev, c.bytes()?)?;
                Record::Event(ev)
            }
            T_POLL => {
                let mut ev = self.event(EventKind::Poll, c.varint()?);
                ev.scheduled_ns = self.time(&mut c)?;
                ev.woke_ns = self.time(&mut c)?;
                ev.now_ns = self.time(&mut c)?;
                ev.sent_ns = self.time(&mut c)?;
                ev.unix_ns = ev.now_ns.wrapping_add(self.offset(&mut c)? as u64);
                ev.consecutive_misses = c.varint()?;
                ev.missed = c.u8()? != 0;
                ev.skipped = c.varint()?;
                ev.new_samples = c.varint()? as u32;
                ev.rejected = c.varint()? as u32;
                Self::bytes_into(&mut ev, c.bytes()?)?;
                Record::Event(ev)
            }
            T_RECONFIG => {
                let mut event = self.event(EventKind::Reconfig, c.varint()?);
                event.now_ns = self.time(&mut c)?;
                let config = serde_json::from_slice(c.bytes()?)
                    .map_err(|e| format!("reconfiguration at tick {}: {e}", event.tick))?;
                Record::Reconfig { event, config }
            }
            T_LOST => {
                let count = c.varint()?;
                self.next_seq = self.next_seq.wrapping_add(count);
                Record::Lost { count }
            }
            T_SHUTDOWN => {
                let mut ev = self.event(EventKind::Shutdown, c.varint()?);
                Self::bytes_into(&mut ev, c.bytes()?)?;
                Record::Event(ev)
            }
            T_OPERATOR => {
                let mut ev = self.event(EventKind::Operator, c.varint()?);
                ev.now_ns = self.time(&mut c)?;
                Self::bytes_into(&mut ev, c.bytes()?)?;
                Record::Event(ev)
            }
            T_END => Record::End { continued: c.u8()? != 0 },
            t => return Err(format!("unknown record type {t}")),
        };
        if c.at != payload.len() {
            return Err(format!("{} bytes left over in the record", payload.len() - c.at));
        }
        Ok(r)
    }
}

/// Where the bytes of a file cannot be read on, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct FormatError {
    /// Where the bad record (or the short read) starts, from the file's first byte.
    pub offset: u64,
    /// What is wrong.
    pub message: String,
}

/// The records of a file's bytes, each with its byte offset, up to the first that cannot be
/// read (a bad magic, version, CRC or length, an undecodable record, or the end of the bytes
/// inside a record), and that error (None: all of `data` read).
pub fn decode_file(data: &[u8]) -> (Vec<(u64, Record)>, Option<FormatError>) {
    let mut records = Vec::new();
    let fail = |offset: u64, message: String| Some(FormatError { offset, message });
    if data.len() < FILE_PREAMBLE_LEN as usize || &data[..8] != MAGIC {
        return (records, fail(0, "not a cstrctl recording (no magic bytes \"CSTRREC\")".into()));
    }
    let version = u16::from_le_bytes([data[8], data[9]]);
    if version != FORMAT_VERSION {
        let m = format!("format version {version}; this cstrctl reads version {FORMAT_VERSION}");
        return (records, fail(8, m));
    }
    let mut dec = Decoder::default();
    let mut at = FILE_PREAMBLE_LEN as usize;
    while at < data.len() {
        let off = at as u64;
        if data.len() - at < FRAME_LEN as usize {
            let m = format!(
                "truncated: {} bytes where a record frame of {FRAME_LEN} starts",
                data.len() - at
            );
            return (records, fail(off, m));
        }
        let len = u32::from_le_bytes(data[at..at + 4].try_into().expect("4"));
        let crc = u32::from_le_bytes(data[at + 4..at + 8].try_into().expect("4"));
        if len == 0 || len > MAX_RECORD_LEN {
            return (
                records,
                fail(off, format!("bad record length {len} (1 to {MAX_RECORD_LEN})")),
            );
        }
        let start = at + FRAME_LEN as usize;
        let Some(payload) = data.get(start..start + len as usize) else {
            let m =
                format!("truncated: a record of {len} bytes, {} in the file", data.len() - start);
            return (records, fail(off, m));
        };
        let actual = crc32fast::hash(payload);
        if actual != crc {
            let m = format!("bad CRC: recorded {crc:08x}, the {len} bytes give {actual:08x}");
            return (records, fail(off, m));
        }
        match dec.record(payload) {
            Ok(r) => records.push((off, r)),
            Err(e) => return (records, fail(off, e)),
        }
        at = start + len as usize;
    }
    (records, None)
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

    fn datagram(seq: u64) -> RecEvent {
        let mut d = RecEvent::new(EventKind::Datagram, 7);
        d.seq = seq;
        d.now_ns = 1_000_000_123;
        d.src = "[::1]:9101".parse().unwrap();
        d.set_bytes(&[1, 2, 3]);
        d
    }

    fn poll(seq: u64) -> RecEvent {
        let mut p = RecEvent::new(EventKind::Poll, 7);
        p.seq = seq;
        (p.scheduled_ns, p.woke_ns, p.now_ns, p.sent_ns) =
            (999_000_000, 1_000_000_000, 1_000_000_200, 1_000_000_300);
        p.unix_ns = 1_700_000_000_000_000_000;
        (p.consecutive_misses, p.missed, p.skipped, p.new_samples, p.rejected) = (3, true, 2, 1, 4);
        p.set_bytes(&[9; 40]);
        p
    }

    fn header(first_seq: u64) -> Header {
        Header {
            format_version: FORMAT_VERSION,
            build_version: "test".into(),
            run_id: "00000000000000000042".into(),
            file_index: 0,
            first_seq,
            core_start_ns: 5,
            key_fingerprint: None,
            config: serde_json::json!({ "period_us": 1000 }),
            restored: None,
        }
    }

    /// A file in memory: a header, then each event (and a loss before the event at `lost`),
    /// then an end record.
    fn file(first_seq: u64, events: &[(RecEvent, Option<serde_json::Value>)]) -> Vec<u8> {
        let mut out = preamble().to_vec();
        let mut p = Vec::new();
        header_payload(&header(first_seq), &mut p).unwrap();
        frame(&p, &mut out);
        let mut enc = Encoder::default();
        let mut next = first_seq;
        for (ev, config) in events {
            if ev.seq != next {
                p.clear();
                lost_payload(ev.seq - next, &mut p);
                frame(&p, &mut out);
            }
            next = ev.seq + 1;
            p.clear();
            enc.event(ev, config.as_ref(), &mut p);
            frame(&p, &mut out);
        }
        p.clear();
        end_payload(false, &mut p);
        frame(&p, &mut out);
        out
    }

    #[test]
    fn a_file_in_memory_decodes_to_the_events_that_were_encoded() {
        let mut reconfig = RecEvent::new(EventKind::Reconfig, 8);
        (reconfig.seq, reconfig.now_ns) = (13, 1_000_500_000);
        let mut shutdown = RecEvent::new(EventKind::Shutdown, 9);
        shutdown.seq = 15;
        shutdown.set_bytes(&[5; 48]);
        let mut operator = RecEvent::new(EventKind::Operator, 9);
        (operator.seq, operator.now_ns) = (14, 1_000_600_000);
        operator.set_bytes(&[7; 25]);
        let config = serde_json::json!({ "control": { "min_dwell_s": 1.0 } });
        // Twice the same events: the second pair is encoded against the first's deltas.
        let events = [
            (datagram(10), None),
            (poll(11), None),
            (datagram(12), None),
            (reconfig, Some(config.clone())),
            (operator, None),
            (shutdown, None),
            (poll(20), None),
        ];
        let bytes = file(10, &events);
        let (records, error) = decode_file(&bytes);
        assert_eq!(error, None);
        let mut want = vec![Record::Header(Box::new(header(10)))];
        for (ev, config) in &events[..6] {
            want.push(match config {
                Some(c) => Record::Reconfig { event: Box::new(*ev), config: c.clone() },
                None => Record::Event(Box::new(*ev)),
            });
        }
        want.push(Record::Lost { count: 4 });
        want.push(Record::Event(Box::new(events[6].0)));
        want.push(Record::End { continued: false });
        let got: Vec<Record> = records.iter().map(|(_, r)| r.clone()).collect();
        assert_eq!(got, want);
        assert_eq!(records[0].0, FILE_PREAMBLE_LEN);
    }

    #[test]
    fn a_flipped_byte_or_a_cut_is_named_at_the_record_it_spoils() {
        let bytes = file(0, &[(datagram(0), None), (poll(1), None), (datagram(2), None)]);
        let (good, _) = decode_file(&bytes);
        let third = good[2].0 as usize;
        let mut bad = bytes.clone();
        bad[third + FRAME_LEN as usize + 2] ^= 1;
        let (records, e) = decode_file(&bad);
        let e = e.unwrap();
        assert_eq!((records.len(), e.offset), (2, third as u64));
        assert!(e.message.starts_with("bad CRC"), "{}", e.message);
        let (records, e) = decode_file(&bytes[..third + 5]);
        assert_eq!((records.len(), e.clone().unwrap().offset), (2, third as u64));
        assert!(e.unwrap().message.contains("truncated"));
        let (records, e) = decode_file(&bytes[..third + 12]);
        assert_eq!(records.len(), 2);
        assert!(e.unwrap().message.contains("a record of"));
        let mut other = bytes.clone();
        other[8] = 2;
        assert_eq!(decode_file(&other).1.unwrap().offset, 8);
        assert_eq!(decode_file(b"CSTRRE").1.unwrap().offset, 0);
    }

    /// docs/CONFIG.md gives the queue's memory per event.
    #[test]
    fn an_event_is_at_most_248_bytes() {
        let n = std::mem::size_of::<RecEvent>();
        assert!(n <= 248 && n > 200, "{n}");
    }
}
