//! Wire protocol between the controller and the plant simulator, versions 1 and 2.
//!
//! One UDP datagram carries one message. Every multi-byte field is little-endian and every `f64`
//! is IEEE-754 binary64. A datagram is a fixed body (40 bytes in version 1, 80 in version 2),
//! optionally followed by a 32-byte HMAC-SHA256 tag over the body (flag bit 0 says the tag is
//! there). Version 1:
//!
//! ```text
//! 0..4   magic "CSTR"      4 version = 1     5 kind: 1 = sample, 2 = command
//! 6..8   flags (u16, bit 0 = tag follows)    8..16 seq (u64)
//! sample : 16..24 plant_time_s (f64)  24..32 temperature_k (f64)  32..40 sent_unix_ns (u64)
//! command: 16..24 reply_to (u64)      24..32 u_cal_cm2_s_k (f64)  32 mode (u8)  33..40 zero
//! 40..72 HMAC-SHA256(key, bytes 0..40), only when flag bit 0 is set
//! ```
//!
//! Version 2 (byte 4 = 2) keeps bytes 0..40 as they are and adds, before the tag:
//!
//! ```text
//! sample : 40..48 applied_seq (u64)  48..56 u_now (f64)  56..64 u_since_s (f64)
//!          64..72 u_start (f64)      72 plant_mode (u8)  73..80 zero
//! command: 40..48 fail_safe_after_ns (u64)  48..80 zero
//! 80..112 HMAC-SHA256(key, bytes 0..80), only when flag bit 0 is set
//! ```
//!
//! [`version`] holds the receiver's choice between them (`protocol.version`: 1, 2 or auto).
//!
//! The full specification, written for someone implementing a peer in another language, is in
//! `docs/PROTOCOL.md`.
//!
//! Everything here is pure code on byte slices: no sockets, no allocation, and no panics on any
//! input, because [`decode`] sits directly behind `recv_from` and sees whatever the network sends.
//! [`decode`] only answers "is this a well-formed, authentic datagram?"; the session-level checks
//! (source address, plausibility, replay, staleness, the filter's innovation gate) belong to the
//! caller, which gets [`check_sample_plausible`], [`check_command`] (in [`reject`]) and
//! [`ReplayWindow`] (in [`replay`]) from here and counts every rejection in one
//! [`RejectCounts`] table.
//!
//! - this file: the codec (layout, [`encode`], [`decode`]);
//! - [`key`]: the HMAC-SHA256 key and key files;
//! - [`reject`]: why a datagram was not acted on, the counts, and the receivers' own checks;
//! - [`replay`]: the anti-replay window;
//! - [`version`]: which version to speak and accept.

#![forbid(unsafe_code)]

pub mod key;
pub mod reject;
pub mod replay;
pub mod version;

pub use key::{Key, KeyError, MAX_KEY_LEN};
pub use reject::{
    CommandLimits, PLANT_TIME_JUMP_FLOOR_S, PLANT_TIME_MAX_S, PLANT_TIME_SCALE_MAX, Plausibility,
    Reject, RejectCounts, check_command, check_sample_plausible, plant_time_jump_plausible,
};
pub use replay::ReplayWindow;
pub use version::{CONFIRM, Negotiation, PROBE_AFTER, ProtocolSpec, SETTLE, VersionSetting};

/// Length of a version-1 datagram without a tag.
pub const DATAGRAM_LEN: usize = 40;
/// Length of a version-1 datagram with the HMAC-SHA256 tag appended.
pub const TAGGED_LEN: usize = 72;
/// Length of a version-2 datagram without a tag.
pub const V2_LEN: usize = 80;
/// Length of a version-2 datagram with the tag.
pub const V2_TAGGED_LEN: usize = V2_LEN + TAG_LEN;
/// The largest datagram the protocol defines; receive buffers need one more byte to detect
/// oversize datagrams (a datagram longer than the buffer is silently truncated by the OS).
pub const MAX_DATAGRAM: usize = V2_TAGGED_LEN;
/// Length of the HMAC-SHA256 tag.
pub const TAG_LEN: usize = TAGGED_LEN - DATAGRAM_LEN;

/// Bytes 0..4 of every datagram.
pub const MAGIC: [u8; 4] = *b"CSTR";
/// Protocol version 1 (byte 4).
pub const VERSION: u8 = 1;
/// Protocol version 2: the sample carries the plant's read-back (byte 4).
pub const VERSION_2: u8 = 2;
/// `kind` byte of a sample (plant → controller).
pub const KIND_SAMPLE: u8 = 1;
/// `kind` byte of a command (controller → plant).
pub const KIND_COMMAND: u8 = 2;
/// Flag bit 0: a 32-byte HMAC-SHA256 tag over bytes 0..40 follows the body.
pub const FLAG_TAG: u16 = 1;

const MODE_NORMAL: u8 = 0;
const MODE_FAIL_SAFE: u8 = 1;

/// What the plant is doing with U, as its version-2 sample says (byte 72).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PlantState {
    /// 0: applying its initial U; no command applied yet.
    Initial,
    /// 1: following commands: U is the one of command `applied_seq`.
    Commanded,
    /// 2: its own fail-safe U, after no command for its command timeout.
    FailSafe,
    /// 3: holding the last commanded U after it lost the link (a plant that holds rather than
    /// going fail-safe; `cstrctl plant` does not).
    Held,
}

impl PlantState {
    /// The byte on the wire.
    pub const fn byte(self) -> u8 {
        match self {
            PlantState::Initial => 0,
            PlantState::Commanded => 1,
            PlantState::FailSafe => 2,
            PlantState::Held => 3,
        }
    }

    /// Its name in logs (`PLANT_MODE=`).
    pub const fn as_str(self) -> &'static str {
        match self {
            PlantState::Initial => "initial",
            PlantState::Commanded => "commanded",
            PlantState::FailSafe => "fail-safe",
            PlantState::Held => "held",
        }
    }

    fn from_byte(b: u8) -> Option<Self> {
        Some(match b {
            0 => PlantState::Initial,
            1 => PlantState::Commanded,
            2 => PlantState::FailSafe,
            3 => PlantState::Held,
            _ => return None,
        })
    }
}

/// What the plant applied over the interval that ends at a version-2 sample: from its previous
/// sample (plant time `t0`) to this one (`t1`) U was `u_start` until `u_since_s`, then `u_now`
/// (`u_since_s <= t0`: `u_now` throughout).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReadBack {
    /// `seq` of the command whose U is applied (0 with no command applied).
    pub applied_seq: u64,
    /// U applied at the sample, cal/(cm² s K); finite, not negative.
    pub u_cal_cm2_s_k: f64,
    /// Plant time since which `u_now` has been applied unchanged, s; finite, not after the
    /// sample.
    pub u_since_s: f64,
    /// U applied at the plant's previous sample (the start of the interval), cal/(cm² s K).
    pub u_start_cal_cm2_s_k: f64,
    /// Why that U.
    pub plant_state: PlantState,
}

/// A temperature measurement from the plant (kind 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The plant's sequence number, +1 per datagram it sends; restarts at 0 with the plant.
    pub seq: u64,
    /// Plant (simulation) time of the measurement, seconds; finite and not negative.
    pub plant_time_s: f64,
    /// Measured (noisy) reactor temperature, K; finite.
    pub temperature_k: f64,
    /// The plant's wall clock at send, ns since the Unix epoch; informational (latency only).
    pub sent_unix_ns: u64,
}

/// What the controller asks the plant to do with the command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    /// Normal closed-loop control: apply `u_cal_cm2_s_k`.
    Normal,
    /// The controller has lost confidence in its estimate and commands its fail-safe U.
    FailSafe,
}

/// A heat-transfer-coefficient command from the controller (kind 2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// The controller's sequence number, +1 per datagram it sends.
    pub seq: u64,
    /// `seq` of the newest sample this command is based on.
    pub reply_to: u64,
    /// Heat-transfer coefficient U, cal/(cm² s K); finite and not negative.
    pub u_cal_cm2_s_k: f64,
    /// Normal or fail-safe.
    pub mode: Mode,
}

/// Any decoded message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// A measurement from the plant.
    Sample(Sample),
    /// A command from the controller.
    Command(Command),
}

/// The body of either version: 80 bytes, of which version 1 uses the first 40.
type Body = [u8; V2_LEN];

fn header(version: u8, kind: u8, seq: u64) -> Body {
    let mut body = [0u8; V2_LEN];
    body[0..4].copy_from_slice(&MAGIC);
    body[4] = version;
    body[5] = kind;
    // Flags stay 0 here; `seal` sets the tag bit, because the tag covers the flags too.
    body[8..16].copy_from_slice(&seq.to_le_bytes());
    body
}

/// Writes the first `len` bytes of `body` (plus flag and tag when keyed) into `out` and returns
/// the datagram length.
fn seal(mut body: Body, len: usize, key: Option<&Key>, out: &mut [u8; MAX_DATAGRAM]) -> usize {
    // Zero the tail so that a caller who sends the whole buffer by mistake leaks nothing stale.
    out.fill(0);
    match key {
        None => {
            out[..len].copy_from_slice(&body[..len]);
            len
        }
        Some(key) => {
            body[6..8].copy_from_slice(&FLAG_TAG.to_le_bytes());
            out[..len].copy_from_slice(&body[..len]);
            out[len..len + TAG_LEN].copy_from_slice(&key.tag(&body[..len]));
            len + TAG_LEN
        }
    }
}

fn sample_body(version: u8, s: &Sample) -> Body {
    let mut body = header(version, KIND_SAMPLE, s.seq);
    body[16..24].copy_from_slice(&s.plant_time_s.to_le_bytes());
    body[24..32].copy_from_slice(&s.temperature_k.to_le_bytes());
    body[32..40].copy_from_slice(&s.sent_unix_ns.to_le_bytes());
    body
}

fn command_body(version: u8, c: &Command) -> Body {
    let mut body = header(version, KIND_COMMAND, c.seq);
    body[16..24].copy_from_slice(&c.reply_to.to_le_bytes());
    body[24..32].copy_from_slice(&c.u_cal_cm2_s_k.to_le_bytes());
    body[32] = match c.mode {
        Mode::Normal => MODE_NORMAL,
        Mode::FailSafe => MODE_FAIL_SAFE,
    };
    // Bytes 33..40 are reserved and stay zero.
    body
}

/// Encodes a sample into `out`, tagged when `key` is given; returns the datagram length (40 or 72).
///
/// The encoder does not validate: a non-finite or negative value is written as given and the
/// receiver will reject it. Validate with [`decode`]'s rules (or the caller's limits) before
/// sending if that matters.
pub fn encode_sample(s: &Sample, key: Option<&Key>, out: &mut [u8; MAX_DATAGRAM]) -> usize {
    seal(sample_body(VERSION, s), DATAGRAM_LEN, key, out)
}

/// Encodes a version-2 sample, with the plant's read-back; returns the datagram length (80 or
/// 112). Like [`encode_sample`], it does not validate.
pub fn encode_sample_v2(
    s: &Sample,
    rb: &ReadBack,
    key: Option<&Key>,
    out: &mut [u8; MAX_DATAGRAM],
) -> usize {
    let mut body = sample_body(VERSION_2, s);
    body[40..48].copy_from_slice(&rb.applied_seq.to_le_bytes());
    body[48..56].copy_from_slice(&rb.u_cal_cm2_s_k.to_le_bytes());
    body[56..64].copy_from_slice(&rb.u_since_s.to_le_bytes());
    body[64..72].copy_from_slice(&rb.u_start_cal_cm2_s_k.to_le_bytes());
    body[72] = rb.plant_state.byte();
    seal(body, V2_LEN, key, out)
}

/// Encodes a command into `out`, tagged when `key` is given; returns the datagram length (40 or
/// 72). Like [`encode_sample`], it does not validate; use [`check_command`] before sending.
pub fn encode_command(c: &Command, key: Option<&Key>, out: &mut [u8; MAX_DATAGRAM]) -> usize {
    seal(command_body(VERSION, c), DATAGRAM_LEN, key, out)
}

/// Encodes a version-2 command: the plant is to go to its fail-safe U if no further command
/// comes within `fail_safe_after_ns` of this one (0: its own command timeout alone). Returns
/// the datagram length (80 or 112).
pub fn encode_command_v2(
    c: &Command,
    fail_safe_after_ns: u64,
    key: Option<&Key>,
    out: &mut [u8; MAX_DATAGRAM],
) -> usize {
    let mut body = command_body(VERSION_2, c);
    body[40..48].copy_from_slice(&fail_safe_after_ns.to_le_bytes());
    seal(body, V2_LEN, key, out)
}

/// Encodes a command in `version` (1 or 2; anything else is 1).
pub fn encode_command_as(
    version: u8,
    c: &Command,
    fail_safe_after_ns: u64,
    key: Option<&Key>,
    out: &mut [u8; MAX_DATAGRAM],
) -> usize {
    if version == VERSION_2 {
        encode_command_v2(c, fail_safe_after_ns, key, out)
    } else {
        encode_command(c, key, out)
    }
}

/// Encodes either kind of message; see [`encode_sample`] and [`encode_command`].
pub fn encode(m: &Message, key: Option<&Key>, out: &mut [u8; MAX_DATAGRAM]) -> usize {
    match m {
        Message::Sample(s) => encode_sample(s, key, out),
        Message::Command(c) => encode_command(c, key, out),
    }
}

fn u64_at(body: &[u8], at: usize) -> u64 {
    let mut b = [0u8; 8];
    // Only called with constant offsets inside the body its version has (checked first).
    b.copy_from_slice(&body[at..at + 8]);
    u64::from_le_bytes(b)
}

fn f64_at(body: &[u8], at: usize) -> f64 {
    f64::from_bits(u64_at(body, at))
}

/// A decoded datagram with what its version adds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// Its version, 1 or 2.
    pub version: u8,
    /// The message.
    pub message: Message,
    /// A version-2 sample's read-back (None in version 1, and when it is refused).
    pub readback: Option<ReadBack>,
    /// Why a version-2 sample's read-back was refused ([`Reject::NonFinite`],
    /// [`Reject::OutOfRange`]): the sample itself is valid and used, its read-back not.
    pub readback_refused: Option<Reject>,
    /// A version-2 command's `fail_safe_after_ns` (0: none; always 0 in version 1).
    pub fail_safe_after_ns: u64,
}

/// Decodes and validates one datagram of either version, dropping what version 2 adds (see
/// [`decode_frame`]).
pub fn decode(buf: &[u8], key: Option<&Key>) -> Result<Message, Reject> {
    decode_frame(buf, key).map(|f| f.message)
}

/// Decodes and validates one datagram.
///
/// Checks run in this order, and the first failure is the reason returned, so that the reason is
/// the most specific one available:
///
/// 1. length is 40, 72, 80 or 112, else [`Reject::Length`];
/// 2. magic, version (1 or 2), kind ([`Reject::Magic`], [`Reject::Version`], [`Reject::Kind`]);
/// 3. no flag bit other than bit 0 ([`Reject::Flags`]);
/// 4. the length agrees with the version (40 or 72 for 1, 80 or 112 for 2) and flag bit 0 with
///    it, else [`Reject::Length`] — a datagram with a truncated tag or trailing junk is the wrong
///    length for the header it carries, so it is a length error, not an unknown flag;
/// 5. the tag: with a key, untagged is [`Reject::TagMissing`] and a tag that fails constant-time
///    verification is [`Reject::TagInvalid`]; without a key, tagged is [`Reject::TagUnexpected`].
///    The tag is checked before any field so that nothing from an unauthenticated datagram is
///    interpreted (and a forged datagram cannot probe the field checks);
/// 6. fields: for a command the reserved bytes ([`Reject::Reserved`]) and the mode
///    ([`Reject::Mode`]); for a version-2 sample its reserved bytes and its plant mode
///    ([`Reject::Mode`]); then for both kinds finiteness ([`Reject::NonFinite`]) and range
///    ([`Reject::OutOfRange`]: negative plant time or negative U; `-0.0` is not negative).
///
/// A version-2 sample's read-back (`u_now`, `u_since_s`, `u_start`) is checked the same way
/// (finite; U not negative, `u_since_s` not after the sample) but apart: a read-back that
/// fails is refused alone, its reason in [`Frame::readback_refused`], and the sample, whose
/// temperature is a measurement of its own, is decoded (docs/PROTOCOL.md, "Refused
/// read-backs").
///
/// `key` says what this receiver requires: `Some` means only correctly tagged datagrams are
/// accepted, `None` means only untagged ones are. Which versions a receiver accepts is its
/// own policy ([`Negotiation`]).
pub fn decode_frame(buf: &[u8], key: Option<&Key>) -> Result<Frame, Reject> {
    if ![DATAGRAM_LEN, TAGGED_LEN, V2_LEN, V2_TAGGED_LEN].contains(&buf.len()) {
        return Err(Reject::Length);
    }
    if buf[0..4] != MAGIC {
        return Err(Reject::Magic);
    }
    let version = buf[4];
    let body_len = match version {
        VERSION => DATAGRAM_LEN,
        VERSION_2 => V2_LEN,
        _ => return Err(Reject::Version),
    };
    let kind = buf[5];
    if kind != KIND_SAMPLE && kind != KIND_COMMAND {
        return Err(Reject::Kind);
    }
    let flags = u16::from_le_bytes([buf[6], buf[7]]);
    if flags & !FLAG_TAG != 0 {
        return Err(Reject::Flags);
    }
    let tagged = flags & FLAG_TAG != 0;
    if buf.len() != body_len + if tagged { TAG_LEN } else { 0 } {
        return Err(Reject::Length);
    }
    let (body, tag) = buf.split_at(body_len);
    match (key, tagged) {
        (Some(_), false) => return Err(Reject::TagMissing),
        (None, true) => return Err(Reject::TagUnexpected),
        (Some(key), true) => key.verify(body, tag)?,
        (None, false) => {}
    }

    let seq = u64_at(body, 8);
    let mut frame = Frame {
        version,
        message: Message::Sample(Sample {
            seq,
            plant_time_s: 0.0,
            temperature_k: 0.0,
            sent_unix_ns: 0,
        }),
        readback: None,
        readback_refused: None,
        fail_safe_after_ns: 0,
    };
    if kind == KIND_SAMPLE {
        let readback = if version == VERSION_2 {
            if body[73..80].iter().any(|&b| b != 0) {
                return Err(Reject::Reserved);
            }
            let Some(plant_state) = PlantState::from_byte(body[72]) else {
                return Err(Reject::Mode);
            };
            Some(ReadBack {
                applied_seq: u64_at(body, 40),
                u_cal_cm2_s_k: f64_at(body, 48),
                u_since_s: f64_at(body, 56),
                u_start_cal_cm2_s_k: f64_at(body, 64),
                plant_state,
            })
        } else {
            None
        };
        let plant_time_s = f64_at(body, 16);
        let temperature_k = f64_at(body, 24);
        if !plant_time_s.is_finite() || !temperature_k.is_finite() {
            return Err(Reject::NonFinite);
        }
        if plant_time_s < 0.0 {
            return Err(Reject::OutOfRange);
        }
        let finite = |r: &ReadBack| {
            r.u_cal_cm2_s_k.is_finite()
                && r.u_since_s.is_finite()
                && r.u_start_cal_cm2_s_k.is_finite()
        };
        // Written as positive tests: a NaN fails them.
        let in_range = |r: &ReadBack| {
            r.u_cal_cm2_s_k >= 0.0 && r.u_start_cal_cm2_s_k >= 0.0 && r.u_since_s <= plant_time_s
        };
        frame.readback_refused = match &readback {
            Some(r) if !finite(r) => Some(Reject::NonFinite),
            Some(r) if !in_range(r) => Some(Reject::OutOfRange),
            _ => None,
        };
        frame.message = Message::Sample(Sample {
            seq,
            plant_time_s,
            temperature_k,
            sent_unix_ns: u64_at(body, 32),
        });
        frame.readback = readback.filter(|_| frame.readback_refused.is_none());
    } else {
        if body[33..40].iter().any(|&b| b != 0)
            || (version == VERSION_2 && body[48..80].iter().any(|&b| b != 0))
        {
            return Err(Reject::Reserved);
        }
        let mode = match body[32] {
            MODE_NORMAL => Mode::Normal,
            MODE_FAIL_SAFE => Mode::FailSafe,
            _ => return Err(Reject::Mode),
        };
        let u_cal_cm2_s_k = f64_at(body, 24);
        if !u_cal_cm2_s_k.is_finite() {
            return Err(Reject::NonFinite);
        }
        if u_cal_cm2_s_k < 0.0 {
            return Err(Reject::OutOfRange);
        }
        frame.message =
            Message::Command(Command { seq, reply_to: u64_at(body, 16), u_cal_cm2_s_k, mode });
        if version == VERSION_2 {
            frame.fail_safe_after_ns = u64_at(body, 40);
        }
    }
    Ok(frame)
}

/// [`decode`] for a receiver of samples (the controller): a valid command is
/// [`Reject::WrongKind`]; an invalid one gets its own, more specific, reason.
pub fn decode_sample(buf: &[u8], key: Option<&Key>) -> Result<Sample, Reject> {
    match decode(buf, key)? {
        Message::Sample(s) => Ok(s),
        Message::Command(_) => Err(Reject::WrongKind),
    }
}

/// [`decode`] for a receiver of commands (the plant): a valid sample is [`Reject::WrongKind`].
pub fn decode_command(buf: &[u8], key: Option<&Key>) -> Result<Command, Reject> {
    match decode(buf, key)? {
        Message::Command(c) => Ok(c),
        Message::Sample(_) => Err(Reject::WrongKind),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hmac::{Hmac, Mac};
    use proptest::prelude::*;
    use sha2::Sha256;

    type HmacSha256 = Hmac<Sha256>;

    /// The key used by the test vectors and by the worked examples in docs/PROTOCOL.md.
    const KEY_HEX: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";

    fn key() -> Key {
        Key::from_file_contents(KEY_HEX.as_bytes()).expect("test key")
    }

    fn other_key() -> Key {
        Key::new(b"a different key entirely").expect("test key")
    }

    fn hex(s: &str) -> Vec<u8> {
        assert!(s.len() % 2 == 0);
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    fn sample() -> Sample {
        Sample {
            seq: 42,
            plant_time_s: 12.5,
            temperature_k: 350.25,
            sent_unix_ns: 1_700_000_000_123_456_789,
        }
    }

    fn command() -> Command {
        Command { seq: 7, reply_to: 42, u_cal_cm2_s_k: 0.0125, mode: Mode::Normal }
    }

    fn enc(m: &Message, key: Option<&Key>) -> Vec<u8> {
        let mut out = [0u8; MAX_DATAGRAM];
        let n = encode(m, key, &mut out);
        out[..n].to_vec()
    }

    /// Tags an arbitrary (possibly invalid) 40-byte body, setting flag bit 0, so that field
    /// checks behind the tag check can be reached with a key configured. Uses the hmac crate
    /// directly rather than `Key`, so it does not share code with the implementation under test.
    fn seal_raw(body: &[u8], raw_key: &[u8]) -> Vec<u8> {
        let mut b = body[..DATAGRAM_LEN].to_vec();
        b[6] |= 1;
        let mut mac = <HmacSha256 as Mac>::new_from_slice(raw_key).unwrap();
        mac.update(&b);
        b.extend_from_slice(&mac.finalize().into_bytes());
        b
    }

    fn raw_key() -> Vec<u8> {
        hex(KEY_HEX)
    }

    // Independent test vectors, computed with Python 3's struct and hmac modules, not with this
    // code:
    //   import struct, hmac, hashlib
    //   key = bytes(range(32))
    //   s = struct.pack('<4sBBHQddQ', b'CSTR', 1, 1, 0, 42, 12.5, 350.25, 1700000000123456789)
    //   st = struct.pack('<4sBBHQddQ', b'CSTR', 1, 1, 1, 42, 12.5, 350.25, 1700000000123456789)
    //   st += hmac.new(key, st, hashlib.sha256).digest()
    //   c = struct.pack('<4sBBHQQdB7s', b'CSTR', 1, 2, 1, 7, 42, 0.0125, 0, bytes(7))
    //   c += hmac.new(key, c, hashlib.sha256).digest()
    //   print(s.hex(), st.hex(), c.hex())
    const SAMPLE_UNTAGGED_HEX: &str = "43535452010100002a0000000000000000000000000029400000000000e4\
                                       754015cd853dfe9c9717";
    const SAMPLE_TAGGED_HEX: &str = "43535452010101002a0000000000000000000000000029400000000000e475\
                                     4015cd853dfe9c9717bc03fce8b8774a37e725320f76e99e4b32202e063a02\
                                     ed5d86a3aec82ee33be8";
    const COMMAND_TAGGED_HEX: &str = "435354520102010007000000000000002a000000000000009a9999999999\
                                      893f000000000000000065654e19975963c360d5b5dc967463ce1d9500c3\
                                      f3c989dda60d8e9d4724e6e6";

    #[test]
    fn test_vectors_match_python() {
        let k = key();
        assert_eq!(enc(&Message::Sample(sample()), None), hex(SAMPLE_UNTAGGED_HEX));
        assert_eq!(enc(&Message::Sample(sample()), Some(&k)), hex(SAMPLE_TAGGED_HEX));
        assert_eq!(enc(&Message::Command(command()), Some(&k)), hex(COMMAND_TAGGED_HEX));
        assert_eq!(decode(&hex(SAMPLE_UNTAGGED_HEX), None), Ok(Message::Sample(sample())));
        assert_eq!(decode(&hex(SAMPLE_TAGGED_HEX), Some(&k)), Ok(Message::Sample(sample())));
        assert_eq!(decode(&hex(COMMAND_TAGGED_HEX), Some(&k)), Ok(Message::Command(command())));
    }

    #[test]
    fn round_trip_with_and_without_key() {
        let k = key();
        let fs = Command { mode: Mode::FailSafe, u_cal_cm2_s_k: 0.0, ..command() };
        for m in [Message::Sample(sample()), Message::Command(command()), Message::Command(fs)] {
            let plain = enc(&m, None);
            assert_eq!(plain.len(), DATAGRAM_LEN);
            assert_eq!(decode(&plain, None), Ok(m));
            let tagged = enc(&m, Some(&k));
            assert_eq!(tagged.len(), TAGGED_LEN);
            assert_eq!(decode(&tagged, Some(&k)), Ok(m));
            // Same body apart from the flag bit.
            assert_eq!(tagged[..6], plain[..6]);
            assert_eq!(tagged[6], 1);
            assert_eq!(tagged[8..40], plain[8..40]);
        }
    }

    #[test]
    fn encode_zeroes_unused_tail() {
        let mut out = [0xAAu8; MAX_DATAGRAM];
        let n = encode_sample(&sample(), None, &mut out);
        assert_eq!(n, DATAGRAM_LEN);
        assert!(out[DATAGRAM_LEN..].iter().all(|&b| b == 0));
    }

    #[test]
    fn reject_length() {
        let good = enc(&Message::Sample(sample()), None);
        for n in [0, 1, 39, 41, 71, 73, 200] {
            let mut b = good.clone();
            b.resize(n, 0);
            assert_eq!(decode(&b, None), Err(Reject::Length), "len {n}");
            assert_eq!(decode(&b, Some(&key())), Err(Reject::Length), "len {n} keyed");
        }
        // 72 bytes but flag bit 0 clear: trailing junk, a length error.
        let mut b = good.clone();
        b.resize(TAGGED_LEN, 0);
        assert_eq!(decode(&b, None), Err(Reject::Length));
        assert_eq!(decode(&b, Some(&key())), Err(Reject::Length));
        // 40 bytes but flag bit 0 set: the tag was cut off.
        let tagged = enc(&Message::Sample(sample()), Some(&key()));
        assert_eq!(decode(&tagged[..DATAGRAM_LEN], Some(&key())), Err(Reject::Length));
        assert_eq!(decode(&tagged[..DATAGRAM_LEN], None), Err(Reject::Length));
    }

    #[test]
    fn reject_magic_version_kind_flags() {
        let good = enc(&Message::Command(command()), None);
        let cases: [(usize, u8, Reject); 8] = [
            (0, b'X', Reject::Magic),
            (3, b'r', Reject::Magic),
            (4, 0, Reject::Version),
            (4, 3, Reject::Version),
            (5, 0, Reject::Kind),
            (5, 3, Reject::Kind),
            (6, 0b10, Reject::Flags),
            (7, 0x80, Reject::Flags),
        ];
        for (at, v, want) in cases {
            let mut b = good.clone();
            b[at] = v;
            assert_eq!(decode(&b, None), Err(want), "byte {at} = {v}");
        }
    }

    #[test]
    fn header_checks_come_in_order() {
        let mut b = enc(&Message::Sample(sample()), None);
        b[0] = 0;
        b[4] = 9;
        b[5] = 9;
        b[6] = 0xFF;
        assert_eq!(decode(&b, None), Err(Reject::Magic));
        b[0] = b'C';
        assert_eq!(decode(&b, None), Err(Reject::Version));
        b[4] = VERSION;
        assert_eq!(decode(&b, None), Err(Reject::Kind));
        b[5] = KIND_SAMPLE;
        assert_eq!(decode(&b, Some(&key())), Err(Reject::Flags), "flags before tag");
        b[6] = 0;
        assert_eq!(decode(&b, Some(&key())), Err(Reject::TagMissing));
    }

    #[test]
    fn reject_reserved_and_mode() {
        let good = enc(&Message::Command(command()), None);
        for at in 33..40 {
            let mut b = good.clone();
            b[at] = 1;
            assert_eq!(decode(&b, None), Err(Reject::Reserved), "byte {at}");
        }
        for v in [2u8, 3, 0x80, 0xFF] {
            let mut b = good.clone();
            b[32] = v;
            assert_eq!(decode(&b, None), Err(Reject::Mode), "mode {v}");
        }
        // Reserved is checked before mode.
        let mut b = good.clone();
        b[32] = 7;
        b[39] = 7;
        assert_eq!(decode(&b, None), Err(Reject::Reserved));
    }

    #[test]
    fn reject_non_finite() {
        for v in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -f64::NAN] {
            let s = Message::Sample(Sample { plant_time_s: v, ..sample() });
            assert_eq!(decode(&enc(&s, None), None), Err(Reject::NonFinite), "time {v}");
            let s = Message::Sample(Sample { temperature_k: v, ..sample() });
            assert_eq!(decode(&enc(&s, None), None), Err(Reject::NonFinite), "temp {v}");
            let c = Message::Command(Command { u_cal_cm2_s_k: v, ..command() });
            assert_eq!(decode(&enc(&c, None), None), Err(Reject::NonFinite), "u {v}");
        }
    }

    #[test]
    fn reject_out_of_range() {
        for v in [-1.0, -f64::MIN_POSITIVE, -5e-324, f64::MIN] {
            let s = Message::Sample(Sample { plant_time_s: v, ..sample() });
            assert_eq!(decode(&enc(&s, None), None), Err(Reject::OutOfRange), "time {v}");
            let c = Message::Command(Command { u_cal_cm2_s_k: v, ..command() });
            assert_eq!(decode(&enc(&c, None), None), Err(Reject::OutOfRange), "u {v}");
        }
        // Zero (of either sign) is not negative; the temperature's sign is plausibility's job.
        let s = Sample { plant_time_s: -0.0, temperature_k: -3.0, ..sample() };
        assert_eq!(decode(&enc(&Message::Sample(s), None), None), Ok(Message::Sample(s)));
        let c = Command { u_cal_cm2_s_k: -0.0, ..command() };
        assert_eq!(decode(&enc(&Message::Command(c), None), None), Ok(Message::Command(c)));
    }

    #[test]
    fn reject_tag_missing_unexpected_invalid() {
        let k = key();
        let m = Message::Sample(sample());
        assert_eq!(decode(&enc(&m, None), Some(&k)), Err(Reject::TagMissing));
        assert_eq!(decode(&enc(&m, Some(&k)), None), Err(Reject::TagUnexpected));
        assert_eq!(decode(&enc(&m, Some(&other_key())), Some(&k)), Err(Reject::TagInvalid));
        assert_eq!(decode(&enc(&m, Some(&k)), Some(&other_key())), Err(Reject::TagInvalid));
        let mut b = enc(&m, Some(&k));
        b[40..].fill(0);
        assert_eq!(decode(&b, Some(&k)), Err(Reject::TagInvalid));
    }

    #[test]
    fn tag_is_checked_before_fields() {
        let rk = raw_key();
        let k = key();
        // A validly tagged command with a bad mode: the field reason is reached.
        let mut body = enc(&Message::Command(command()), None);
        body[32] = 9;
        let sealed = seal_raw(&body, &rk);
        assert_eq!(decode(&sealed, Some(&k)), Err(Reject::Mode));
        // The same with a wrong key: the tag fails first and the field is never looked at.
        let sealed = seal_raw(&body, b"wrong");
        assert_eq!(decode(&sealed, Some(&k)), Err(Reject::TagInvalid));
        // Validly tagged NaN and reserved byte likewise reach their field checks.
        let mut body = enc(&Message::Sample(sample()), None);
        body[24..32].copy_from_slice(&f64::NAN.to_le_bytes());
        assert_eq!(decode(&seal_raw(&body, &rk), Some(&k)), Err(Reject::NonFinite));
        let mut body = enc(&Message::Command(command()), None);
        body[35] = 1;
        assert_eq!(decode(&seal_raw(&body, &rk), Some(&k)), Err(Reject::Reserved));
    }

    #[test]
    fn wrong_kind() {
        let k = key();
        let s = enc(&Message::Sample(sample()), Some(&k));
        let c = enc(&Message::Command(command()), Some(&k));
        assert_eq!(decode_sample(&s, Some(&k)), Ok(sample()));
        assert_eq!(decode_command(&c, Some(&k)), Ok(command()));
        assert_eq!(decode_sample(&c, Some(&k)), Err(Reject::WrongKind));
        assert_eq!(decode_command(&s, Some(&k)), Err(Reject::WrongKind));
        // An invalid datagram of the other kind keeps its more specific reason.
        assert_eq!(decode_sample(&c, None), Err(Reject::TagUnexpected));
    }

    #[test]
    fn every_single_bit_flip_of_a_tagged_datagram_is_rejected() {
        let k = key();
        for m in [Message::Sample(sample()), Message::Command(command())] {
            let good = enc(&m, Some(&k));
            assert_eq!(decode(&good, Some(&k)), Ok(m));
            for byte in 0..TAGGED_LEN {
                for bit in 0..8 {
                    let mut b = good.clone();
                    b[byte] ^= 1 << bit;
                    let got = decode(&b, Some(&k));
                    let want = match byte {
                        0..4 => Reject::Magic,
                        4 => Reject::Version,
                        // 1 and 2 differ in two bits, so one flip never turns a sample into a
                        // command or back: it always gives an unknown kind (0, 3, or ≥ 4).
                        5 => Reject::Kind,
                        6 if bit == 0 => Reject::Length,
                        6 | 7 => Reject::Flags,
                        // Everything else is covered by the tag or is the tag.
                        _ => Reject::TagInvalid,
                    };
                    assert_eq!(got, Err(want), "byte {byte} bit {bit}");
                }
            }
        }
    }

    #[test]
    fn key_construction() {
        assert_eq!(Key::new(b"").err(), Some(KeyError::Empty));
        assert!(Key::new(&[7u8; MAX_KEY_LEN]).is_ok());
        assert_eq!(Key::new(&[7u8; MAX_KEY_LEN + 1]).err(), Some(KeyError::TooLong { len: 257 }));
        assert_eq!(Key::from_file_contents(b"").err(), Some(KeyError::Empty));
        assert_eq!(Key::from_file_contents(b" \n\t ").err(), Some(KeyError::Empty));
        assert_eq!(key().len(), 32);
        assert!(!key().is_empty());
        let long_hex = "ab".repeat(MAX_KEY_LEN + 1);
        assert_eq!(
            Key::from_file_contents(long_hex.as_bytes()).err(),
            Some(KeyError::TooLong { len: 257 })
        );
        assert_eq!(
            Key::from_file_contents("ab".repeat(MAX_KEY_LEN).as_bytes()).unwrap().len(),
            256
        );
    }

    /// Two keys are the same iff they tag the same datagram identically.
    fn same_key(a: &Key, b: &Key) -> bool {
        let m = Message::Sample(sample());
        enc(&m, Some(a)) == enc(&m, Some(b))
    }

    #[test]
    fn key_file_formats() {
        let raw = Key::new(&raw_key()).unwrap();
        let upper = KEY_HEX.to_uppercase();
        for contents in [
            KEY_HEX.to_string(),
            format!("{KEY_HEX}\n"),
            format!("  \t{KEY_HEX}\r\n"),
            upper.clone(),
            format!("{}{}", &KEY_HEX[..20], &upper[20..]),
        ] {
            let k = Key::from_file_contents(contents.as_bytes()).unwrap();
            assert!(same_key(&k, &raw), "{contents:?} should decode as hex");
        }
        // Short, odd-length or non-hex contents are raw bytes, used untrimmed.
        for contents in
            ["0123456789abcdef0123456789abcde", "0123456789abcdef0123456789abcdef0", "sec ret\n"]
        {
            let k = Key::from_file_contents(contents.as_bytes()).unwrap();
            assert!(same_key(&k, &Key::new(contents.as_bytes()).unwrap()), "{contents:?}");
            assert_eq!(k.len(), contents.len());
        }
        let with_nl = Key::from_file_contents(b"secret\n").unwrap();
        assert!(!same_key(&with_nl, &Key::new(b"secret").unwrap()));
        // Hex of the 16-byte minimum is decoded.
        let k16 = Key::from_file_contents(b"00112233445566778899aabbccddeeff").unwrap();
        assert_eq!(k16.len(), 16);
        assert!(same_key(&k16, &Key::new(&hex("00112233445566778899aabbccddeeff")).unwrap()));
    }

    #[test]
    fn key_debug_hides_the_key() {
        let k = Key::new(b"hunter2-hunter2-hunter2").unwrap();
        let dbg = format!("{k:?}");
        assert!(!dbg.contains("hunter2"), "{dbg}");
        assert!(!dbg.contains("68756e74"), "{dbg}"); // "hunt" in hex
        assert!(dbg.contains("len: 23"), "{dbg}");
        let dbg = format!("{:?}", key());
        assert!(!dbg.contains("0102"), "{dbg}");
        assert!(!dbg.contains("1, 2, 3"), "{dbg}");
    }

    #[test]
    fn plausibility_and_limits() {
        let p = Plausibility { temperature_min_k: 250.0, temperature_max_k: 500.0 };
        for (t, ok) in [(250.0, true), (500.0, true), (350.0, true), (249.9, false), (500.1, false)]
        {
            let s = Sample { temperature_k: t, ..sample() };
            assert_eq!(check_sample_plausible(&s, &p).is_ok(), ok, "{t}");
        }
        let s = Sample { temperature_k: f64::NAN, ..sample() };
        assert_eq!(check_sample_plausible(&s, &p), Err(Reject::Implausible));
        let nan_bounds = Plausibility { temperature_min_k: f64::NAN, temperature_max_k: 500.0 };
        assert_eq!(check_sample_plausible(&sample(), &nan_bounds), Err(Reject::Implausible));

        let l = CommandLimits { u_min: 0.0, u_max: 0.02 };
        for (u, ok) in [(0.0, true), (0.02, true), (0.0125, true), (0.0201, false), (-1e-9, false)]
        {
            let c = Command { u_cal_cm2_s_k: u, ..command() };
            assert_eq!(check_command(&c, &l).is_ok(), ok, "{u}");
        }
        let c = Command { u_cal_cm2_s_k: f64::NAN, ..command() };
        assert_eq!(check_command(&c, &l), Err(Reject::Implausible));
    }

    fn finite() -> impl Strategy<Value = f64> {
        any::<f64>().prop_filter("finite", |v| v.is_finite())
    }

    fn valid_message() -> impl Strategy<Value = Message> {
        let sample =
            (any::<u64>(), finite(), finite(), any::<u64>()).prop_map(|(seq, t, temp, ns)| {
                Message::Sample(Sample {
                    seq,
                    plant_time_s: t.abs(),
                    temperature_k: temp,
                    sent_unix_ns: ns,
                })
            });
        let command = (any::<u64>(), any::<u64>(), finite(), any::<bool>()).prop_map(
            |(seq, reply_to, u, fs)| {
                Message::Command(Command {
                    seq,
                    reply_to,
                    u_cal_cm2_s_k: u.abs(),
                    mode: if fs { Mode::FailSafe } else { Mode::Normal },
                })
            },
        );
        prop_oneof![sample, command]
    }

    fn key_bytes() -> impl Strategy<Value = Vec<u8>> {
        proptest::collection::vec(any::<u8>(), 1..=MAX_KEY_LEN)
    }

    fn well_formed(m: &Message) -> bool {
        match m {
            Message::Sample(s) => {
                s.plant_time_s.is_finite() && s.plant_time_s >= 0.0 && s.temperature_k.is_finite()
            }
            Message::Command(c) => c.u_cal_cm2_s_k.is_finite() && c.u_cal_cm2_s_k >= 0.0,
        }
    }

    /// Bit-exact float comparison, so a sign or payload lost in encoding cannot hide behind
    /// `0.0 == -0.0`.
    fn bits(m: &Message) -> [u64; 4] {
        match m {
            Message::Sample(s) => {
                [s.seq, s.plant_time_s.to_bits(), s.temperature_k.to_bits(), s.sent_unix_ns]
            }
            Message::Command(c) => {
                [c.seq, c.reply_to, c.u_cal_cm2_s_k.to_bits(), u64::from(c.mode == Mode::FailSafe)]
            }
        }
    }

    proptest! {
        #[test]
        fn prop_round_trip(m in valid_message(), kb in key_bytes()) {
            let k = Key::new(&kb).unwrap();
            for key in [None, Some(&k)] {
                let d = decode(&enc(&m, key), key);
                prop_assert_eq!(d, Ok(m));
                prop_assert_eq!(bits(&d.unwrap()), bits(&m));
            }
        }

        #[test]
        fn prop_arbitrary_bytes_never_panic(
            buf in proptest::collection::vec(any::<u8>(), 0..200),
            kb in key_bytes(),
        ) {
            let k = Key::new(&kb).unwrap();
            for key in [None, Some(&k)] {
                if let Ok(m) = decode(&buf, key) {
                    prop_assert!(well_formed(&m));
                    // Anything accepted re-encodes to exactly the bytes received.
                    prop_assert_eq!(enc(&m, key), buf.clone());
                }
                let _ = decode_sample(&buf, key);
                let _ = decode_command(&buf, key);
            }
        }

        #[test]
        fn prop_mutated_datagram(
            m in valid_message(),
            keyed in any::<bool>(),
            mutations in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
            new_len in prop_oneof![Just(None), (0usize..100).prop_map(Some)],
        ) {
            let k = key();
            let key = keyed.then_some(&k);
            let original = enc(&m, key);
            let mut b = original.clone();
            if let Some(n) = new_len {
                b.resize(n, 0x5A);
            }
            for (at, v) in mutations {
                if !b.is_empty() {
                    let i = at % b.len();
                    b[i] = v;
                }
            }
            match decode(&b, key) {
                Ok(d) => {
                    prop_assert!(well_formed(&d));
                    // With a key, no change at all may get through.
                    if keyed {
                        prop_assert_eq!(&b, &original);
                        prop_assert_eq!(d, m);
                    }
                }
                Err(_) => prop_assert!(b != original, "the unmodified datagram must decode"),
            }
        }

    }

    // Version 2, computed with Python 3's struct and hmac modules, not with this code:
    //   s = struct.pack('<4sBBHQddQQdddB7s', b'CSTR', 2, 1, 0, 42, 12.5, 350.25,
    //                   1700000000123456789, 7, 0.0125, 12.45, 0.0005, 1, bytes(7))
    //   (and with flags 1, + hmac.new(key, s, hashlib.sha256).digest())
    //   c = struct.pack('<4sBBHQQdB7sQ32s', b'CSTR', 2, 2, 1, 7, 42, 0.0125, 0, bytes(7),
    //                   250_000_000, bytes(32)); c += hmac.new(key, c, hashlib.sha256).digest()
    const V2_SAMPLE_UNTAGGED_HEX: &str = "43535452020100002a0000000000000000000000000029400000000000e4\
                                          754015cd853dfe9c971707000000000000009a9999999999893f666666\
                                          6666e62840fca9f1d24d62403f0100000000000000";
    const V2_SAMPLE_TAGGED_HEX: &str = "43535452020101002a0000000000000000000000000029400000000000e475\
                                        4015cd853dfe9c971707000000000000009a9999999999893f6666666666e6\
                                        2840fca9f1d24d62403f0100000000000000ed1eaa840deedf9ba3cf6121be\
                                        a2a06af2e910ca6fc9df93b90f1a685ea0f88f";
    const V2_COMMAND_TAGGED_HEX: &str = "435354520202010007000000000000002a000000000000009a99999999998\
                                         93f000000000000000080b2e60e0000000000000000000000000000000000\
                                         00000000000000000000000000000000000000c264237437b876b7f049a2b\
                                         8c48795450e66389fde538010abc6bd11b03bac4e";

    fn readback() -> ReadBack {
        ReadBack {
            applied_seq: 7,
            u_cal_cm2_s_k: 0.0125,
            u_since_s: 12.45,
            u_start_cal_cm2_s_k: 0.0005,
            plant_state: PlantState::Commanded,
        }
    }

    fn enc_v2_sample(key: Option<&Key>) -> Vec<u8> {
        let mut out = [0u8; MAX_DATAGRAM];
        let n = encode_sample_v2(&sample(), &readback(), key, &mut out);
        out[..n].to_vec()
    }

    fn enc_v2_command(key: Option<&Key>) -> Vec<u8> {
        let mut out = [0u8; MAX_DATAGRAM];
        let n = encode_command_v2(&command(), 250_000_000, key, &mut out);
        out[..n].to_vec()
    }

    #[test]
    fn v2_test_vectors_match_python() {
        let k = key();
        assert_eq!(enc_v2_sample(None), hex(V2_SAMPLE_UNTAGGED_HEX));
        assert_eq!(enc_v2_sample(Some(&k)), hex(V2_SAMPLE_TAGGED_HEX));
        assert_eq!(enc_v2_command(Some(&k)), hex(V2_COMMAND_TAGGED_HEX));
        let want = Frame {
            version: 2,
            message: Message::Sample(sample()),
            readback: Some(readback()),
            readback_refused: None,
            fail_safe_after_ns: 0,
        };
        assert_eq!(decode_frame(&hex(V2_SAMPLE_UNTAGGED_HEX), None), Ok(want));
        assert_eq!(decode_frame(&hex(V2_SAMPLE_TAGGED_HEX), Some(&k)), Ok(want));
        assert_eq!(
            decode_frame(&hex(V2_COMMAND_TAGGED_HEX), Some(&k)),
            Ok(Frame {
                version: 2,
                message: Message::Command(command()),
                readback: None,
                readback_refused: None,
                fail_safe_after_ns: 250_000_000,
            })
        );
        // Version 1 decodes to the same frame without what version 2 adds.
        assert_eq!(
            decode_frame(&hex(SAMPLE_UNTAGGED_HEX), None),
            Ok(Frame { version: 1, readback: None, ..want })
        );
        // The v1 bytes are the first 40 of the v2 body but for the version byte.
        let (v1, v2) = (hex(SAMPLE_UNTAGGED_HEX), hex(V2_SAMPLE_UNTAGGED_HEX));
        assert_eq!((&v1[..4], &v1[5..40]), (&v2[..4], &v2[5..40]));
    }

    #[test]
    fn v2_rejections_name_what_was_wrong() {
        let good = enc_v2_sample(None);
        let with = |at: usize, v: u8| {
            let mut b = good.clone();
            b[at] = v;
            decode_frame(&b, None)
        };
        assert_eq!(with(72, 4), Err(Reject::Mode), "plant mode 4");
        assert_eq!(with(79, 1), Err(Reject::Reserved));
        // A v2 header on a v1 length and the reverse: the wrong length for the version.
        assert_eq!(decode_frame(&good[..DATAGRAM_LEN], None), Err(Reject::Length));
        let mut v1_long = good.clone();
        v1_long[4] = 1;
        assert_eq!(decode_frame(&v1_long, None), Err(Reject::Length));
        for n in [41, 79, 81, 111, 113] {
            let mut b = good.clone();
            b.resize(n, 0);
            assert_eq!(decode_frame(&b, None), Err(Reject::Length), "len {n}");
        }
        let field = |at: usize, x: f64| {
            let mut b = good.clone();
            b[at..at + 8].copy_from_slice(&x.to_le_bytes());
            decode_frame(&b, None)
        };
        // A read-back that fails its checks is refused alone, by reason; the sample's
        // temperature is decoded and used.
        let sample = decode_frame(&good, None).unwrap().message;
        for (at, x, why) in [
            (48, f64::NAN, Reject::NonFinite),
            (56, f64::INFINITY, Reject::NonFinite),
            (64, f64::NEG_INFINITY, Reject::NonFinite),
            (64, -1e-3, Reject::OutOfRange),
            (48, -1e-3, Reject::OutOfRange),
            (56, 12.6, Reject::OutOfRange),
        ] {
            let f = field(at, x).unwrap();
            assert_eq!((f.readback, f.readback_refused), (None, Some(why)), "byte {at}: {x}");
            assert_eq!(f.message, sample, "byte {at}: {x}");
        }
        // The sample's own fields refuse the datagram, as in version 1.
        assert_eq!(field(24, f64::NAN), Err(Reject::NonFinite));
        assert_eq!(field(16, -0.5), Err(Reject::OutOfRange));
        assert_eq!(decode_frame(&good, None).unwrap().readback_refused, None);
        let cmd = enc_v2_command(None);
        let mut b = cmd.clone();
        b[60] = 1;
        assert_eq!(decode_frame(&b, None), Err(Reject::Reserved));
        // A tag over a v2 body covers all 80 bytes: any one changed fails.
        let k = key();
        let tagged = enc_v2_sample(Some(&k));
        for at in [8, 40, 72, 79] {
            let mut b = tagged.clone();
            b[at] ^= 1;
            assert_eq!(decode_frame(&b, Some(&k)), Err(Reject::TagInvalid), "byte {at}");
        }
    }

    proptest! {
        #[test]
        fn v2_round_trips_and_never_panics(
            seq: u64, t in 0.0..1e6f64, temp in 200.0..900.0f64, sent: u64, applied: u64,
            u in 0.0..1.0f64, back in 0.0..1e3f64, u0 in 0.0..1.0f64, m in 0u8..4,
            cut in 0usize..=MAX_DATAGRAM, flip in 0usize..MAX_DATAGRAM, keyed: bool,
        ) {
            let k = key();
            let key = keyed.then_some(&k);
            let s = Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns: sent };
            let rb = ReadBack {
                applied_seq: applied,
                u_cal_cm2_s_k: u,
                u_since_s: t - back,
                u_start_cal_cm2_s_k: u0,
                plant_state: PlantState::from_byte(m).unwrap(),
            };
            let mut out = [0u8; MAX_DATAGRAM];
            let n = encode_sample_v2(&s, &rb, key, &mut out);
            let f = decode_frame(&out[..n], key).unwrap();
            prop_assert_eq!(f.message, Message::Sample(s));
            prop_assert_eq!(f.readback, Some(rb));
            // Anything cut or flipped decodes or is refused, never panics.
            let mut b = out;
            b[flip] ^= 0x5a;
            let _ = decode_frame(&b[..cut.min(n)], key);
            let _ = decode_frame(&b[..n], key);
        }
    }
}
