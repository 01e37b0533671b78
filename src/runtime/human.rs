//! What an operator reads, for both daemons: figures rounded to meaningful digits, and the
//! warnings that say in words what a counter only hints at (a key on one side only, no
//! samples, a sample timeout shorter than the samples' period). The journal's structured
//! fields stay exact; these are the lines a person reads on stderr or in `journalctl -f`.
//!
//! Pure: time comes in as monotonic ns, counters as the cores report them.

use std::net::SocketAddr;

use crate::core::protocol::{Reject, RejectCounts};

/// `x` to `sig` significant digits, without a float's representation noise or trailing
/// zeros (`41.900000000000006` → `41.9`); `—` when `x` is not finite.
pub fn sig(x: f64, sig: usize) -> String {
    if !x.is_finite() {
        return "—".into();
    }
    if x == 0.0 {
        return "0".into();
    }
    let mag = x.abs().log10().floor() as i32;
    if !(-3..6).contains(&mag) {
        return format!("{:.*e}", sig.saturating_sub(1), x);
    }
    let decimals = (sig as i32 - 1 - mag).max(0) as usize;
    let s = format!("{x:.decimals$}");
    if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s }
}

/// `text` from a peer (a control-socket request, an HTTP request, a datagram), as a log line
/// may hold it: every control character (a newline, a carriage return, ESC, NUL, DEL, the C1
/// controls), the Unicode line and paragraph separators and the bidirectional overrides
/// written as `\n`, `\r`, `\t` or `\u{…}`, and a backslash as `\\`, so that what a peer
/// sends can neither start a log line of its own (forging an entry) nor move a terminal's
/// cursor, and the escaped text reads back unambiguously. The one helper for it: every
/// peer-supplied string that reaches a log goes through it. Borrowed when nothing needs it.
pub fn escape(text: &str) -> std::borrow::Cow<'_, str> {
    let needs = |c: char| {
        c.is_control()
            || c == '\\'
            || matches!(c, '\u{2028}' | '\u{2029}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
    };
    if !text.chars().any(needs) {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 16);
    for c in text.chars() {
        match c {
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            '\\' => out.push_str("\\\\"),
            c if needs(c) => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
            c => out.push(c),
        }
    }
    std::borrow::Cow::Owned(out)
}

/// `x` rounded to `decimals` places, for a structured field a person may read too
/// (`plant_time_s=41.9`, not `41.900000000000006`).
pub fn round_to(x: f64, decimals: i32) -> f64 {
    let f = 10f64.powi(decimals);
    (x * f).round() / f
}

/// A span of seconds in words: `38 s`, `3 min 12 s`, `1 h 05 min`.
pub fn duration_words(secs: f64) -> String {
    if !secs.is_finite() || secs < 0.0 {
        return "—".into();
    }
    let s = secs.round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {:02} s", s / 60, s % 60),
        _ => format!("{} h {:02} min", s / 3600, (s % 3600) / 60),
    }
}

/// Which daemon is speaking, for the wording of [`KeyNotice`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The controller: it receives samples from the plant.
    Controller,
    /// The plant: it receives commands from the controller.
    Plant,
}

/// Says once, per direction, that the two daemons disagree on the key: every datagram is
/// rejected as `tag_unexpected` (the peer signs, this side has no key) or `tag_missing` (this
/// side has a key, the peer does not sign), and the loop sits in fail-safe. Only while
/// nothing is accepted — from the start, or over two checks in a row: a forged datagram
/// among valid ones is an attack, counted, not a misconfiguration.
#[derive(Debug, Clone)]
pub struct KeyNotice {
    side: Side,
    said_unexpected: bool,
    said_missing: bool,
    /// (accepted, tag_unexpected, tag_missing) at the previous check.
    seen: (u64, u64, u64),
    /// Checks in a row that accepted nothing.
    quiet_checks: u32,
}

impl KeyNotice {
    /// For `side`.
    pub fn new(side: Side) -> Self {
        KeyNotice {
            side,
            said_unexpected: false,
            said_missing: false,
            seen: (0, 0, 0),
            quiet_checks: 0,
        }
    }

    /// The warning to log now, if the counters show a mismatch not yet reported (tag
    /// rejections since the previous check, and nothing `accepted`): the reason's name and the
    /// sentence.
    pub fn check(
        &mut self,
        rejected: &RejectCounts,
        accepted: u64,
    ) -> Option<(&'static str, &'static str)> {
        let now = (accepted, rejected.get(Reject::TagUnexpected), rejected.get(Reject::TagMissing));
        let before = std::mem::replace(&mut self.seen, now);
        self.quiet_checks = if now.0 == before.0 { self.quiet_checks + 1 } else { 0 };
        let quiet = accepted == 0 || self.quiet_checks >= 2;
        let (peer_signs, unsigned) = match self.side {
            Side::Controller => (
                "the plant sends authenticated samples but no key is configured here \
                 (key_file / credential cstrctl.key): every sample is rejected",
                "samples arrive without a tag but a key is configured here: the plant has no \
                 key (give it the same key_file), so every sample is rejected",
            ),
            Side::Plant => (
                "the controller sends authenticated commands but no key is configured here \
                 (key_file / credential cstrctl.key): every command is rejected",
                "commands arrive without a tag but a key is configured here: the controller \
                 has no key (give it the same key_file), so every command is rejected",
            ),
        };
        if !self.said_unexpected && quiet && now.1 > before.1 {
            self.said_unexpected = true;
            return Some((Reject::TagUnexpected.as_str(), peer_signs));
        }
        if !self.said_missing && quiet && now.2 > before.2 {
            self.said_missing = true;
            return Some((Reject::TagMissing.as_str(), unsigned));
        }
        None
    }
}

/// Why a session start was refused as `old_session`, in words, for the first one (later ones
/// are counted in the stats, `rejected_by_reason`).
pub fn old_session_notice(side: Side) -> &'static str {
    match side {
        Side::Controller => {
            "a sample that would start a new plant session is stamped (sent_unix_ns) no later \
             than the newest sample already accepted: refused as a replayed session start \
             (old_session). If the plant really restarted, its clock stepped back: restart \
             this controller to follow it (docs/SECURITY.md)"
        }
        Side::Plant => {
            "a command that would start a new controller session answers (reply_to) no newer \
             sample than the old session did: refused as a replayed session start \
             (old_session). A restarted controller is followed once it answers a sample sent \
             after its start, at the latest after command_timeout_ms (docs/SECURITY.md)"
        }
    }
}

/// A rate-limited "no sample from ADDR for N s" (the plant's: "no command …"): first after
/// [`Silence::FIRST_S`] without one, then every [`Silence::EVERY_S`] while none comes; a
/// sample starts it over.
#[derive(Debug, Clone)]
pub struct Silence {
    /// What does not come: "sample", "command".
    what: &'static str,
    from: SocketAddr,
    /// Since when there is no sample, monotonic ns.
    since_ns: u64,
    /// Any sample seen at all.
    ever: bool,
    next_warn_ns: u64,
}

impl Silence {
    /// Seconds without a sample before the first warning.
    pub const FIRST_S: u64 = 5;
    /// Seconds between repeated warnings.
    pub const EVERY_S: u64 = 60;

    /// Watching samples from `from`, started at `now_ns`.
    pub fn new(from: SocketAddr, now_ns: u64) -> Self {
        Self::of("sample", from, now_ns)
    }

    /// Watching `what` (a noun: "command") from `from`, started at `now_ns`.
    pub fn of(what: &'static str, from: SocketAddr, now_ns: u64) -> Self {
        let next_warn_ns = now_ns + Self::FIRST_S * NS;
        Silence { what, from, since_ns: now_ns, ever: false, next_warn_ns }
    }

    /// A sample arrived at `now_ns`.
    pub fn on_sample(&mut self, now_ns: u64) {
        self.ever = true;
        self.since_ns = now_ns;
        self.next_warn_ns = now_ns + Self::FIRST_S * NS;
    }

    /// Whole seconds without a sample at `now_ns`.
    pub fn silent_s(&self, now_ns: u64) -> u64 {
        now_ns.saturating_sub(self.since_ns) / NS
    }

    /// The warning due at `now_ns`, if one is.
    pub fn poll(&mut self, now_ns: u64) -> Option<String> {
        if now_ns < self.next_warn_ns {
            return None;
        }
        self.next_warn_ns = now_ns + Self::EVERY_S * NS;
        Some(self.describe(now_ns))
    }

    /// "no sample from ADDR for N s" (and whether there ever was one).
    pub fn describe(&self, now_ns: u64) -> String {
        format!(
            "no {} from {} for {} s{}",
            self.what,
            self.from,
            self.silent_s(now_ns),
            if self.ever { "" } else { " (none since start)" }
        )
    }
}

const NS: u64 = 1_000_000_000;

/// Says once that samples come further apart than `sample_timeout_ms`: the loop then goes
/// fail-safe between every two samples and back at the next (the wall period of the samples
/// is the plant's `sample_period_s / time_scale`, which the controller's config cannot know).
#[derive(Debug, Clone)]
pub struct SampleCadence {
    timeout_ns: u64,
    last_ns: Option<u64>,
    /// Consecutive intervals longer than the timeout (but not an outage).
    over: u32,
    said: bool,
}

impl SampleCadence {
    /// Consecutive intervals over the timeout before it is a cadence, not a hiccup.
    pub const RUN: u32 = 5;

    /// For a timeout of `timeout_ms`.
    pub fn new(timeout_ms: u64) -> Self {
        SampleCadence { timeout_ns: timeout_ms * 1_000_000, last_ns: None, over: 0, said: false }
    }

    /// A sample arrived at `now_ns`; the warning, once, when the cadence is too slow.
    pub fn on_sample(&mut self, now_ns: u64) -> Option<String> {
        let gap = self.last_ns.map(|l| now_ns.saturating_sub(l));
        self.last_ns = Some(now_ns);
        let gap = gap?;
        // An outage (the plant stopped, a stall) is not a cadence: ten timeouts and more.
        if gap > self.timeout_ns && gap < self.timeout_ns.saturating_mul(10) {
            self.over += 1;
        } else {
            self.over = 0;
        }
        if self.said || self.over < Self::RUN {
            return None;
        }
        self.said = true;
        Some(format!(
            "samples arrive every {} ms, longer than sample_timeout_ms = {}: the loop goes \
             fail-safe between samples; set sample_timeout_ms above the plant's wall sample \
             period (its sample_period_s / time_scale), e.g. three of them",
            sig(gap as f64 / 1e6, 3),
            self.timeout_ns / 1_000_000
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 34, point 2: a request quoting a newline forged a log line of its own; ESC and
    /// NUL went to the terminal raw.
    #[test]
    fn a_peers_text_cannot_start_a_line_or_reach_the_terminal_raw() {
        let forged = "x\n2026-12-25T00:00:00Z  INFO operator command setpoint peer_uid=1234";
        let e = escape(forged);
        assert!(!e.contains('\n') && e.contains("x\\n2026-12-25"), "{e}");
        assert_eq!(
            escape("a\u{1b}[31mb\0c\r\u{7f}\u{85}"),
            "a\\u{1b}[31mb\\u{0}c\\r\\u{7f}\\u{85}"
        );
        assert_eq!(escape("left\u{202e}right\u{2028}"), "left\\u{202e}right\\u{2028}");
        // Unambiguous: a backslash the peer sent is doubled.
        assert_eq!(escape(r"a\nb"), r"a\\nb");
        // Ordinary text, units and all, is left as it is (and not copied).
        let plain = "T̂ 460.9 K, ĉ 1.53e-7 mol/cm³ — ok";
        assert!(matches!(escape(plain), std::borrow::Cow::Borrowed(p) if p == plain));
    }

    #[test]
    fn sig_rounds_representation_noise_and_names_no_value() {
        assert_eq!(sig(41.900000000000006, 4), "41.9");
        assert_eq!(sig(41.900000000000006, 6), "41.9");
        assert_eq!(sig(10.0, 6), "10");
        assert_eq!(sig(0.0015, 3), "0.0015");
        assert_eq!(sig(460.91, 4), "460.9");
        assert_eq!(sig(1.531e-7, 3), "1.53e-7");
        assert_eq!(sig(-0.0012345, 2), "-0.0012");
        assert_eq!(sig(f64::NAN, 3), "—");
        assert_eq!(round_to(41.900000000000006, 3).to_string(), "41.9");
    }

    #[test]
    fn a_key_on_one_side_is_said_once_per_direction_in_words() {
        let mut n = KeyNotice::new(Side::Controller);
        let mut r = RejectCounts::new();
        assert_eq!(n.check(&r, 0), None);
        r.record(Reject::TagUnexpected);
        let (reason, says) = n.check(&r, 0).unwrap();
        assert_eq!(reason, "tag_unexpected");
        assert!(says.starts_with("the plant sends authenticated samples but no key is configured here (key_file / credential cstrctl.key)"), "{says}");
        r.record(Reject::TagUnexpected);
        assert_eq!(n.check(&r, 0), None, "once");
        r.record(Reject::TagMissing);
        assert!(
            n.check(&r, 0)
                .unwrap()
                .1
                .starts_with("samples arrive without a tag but a key is configured")
        );
        let mut p = KeyNotice::new(Side::Plant);
        let mut r = RejectCounts::new();
        r.record(Reject::TagUnexpected);
        assert!(
            p.check(&r, 0).unwrap().1.starts_with("the controller sends authenticated commands")
        );
    }

    #[test]
    fn forged_tags_among_accepted_datagrams_are_no_key_mismatch() {
        let mut n = KeyNotice::new(Side::Controller);
        let mut r = RejectCounts::new();
        r.record(Reject::TagUnexpected);
        assert_eq!(n.check(&r, 10), None);
        r.record(Reject::TagUnexpected);
        assert_eq!(n.check(&r, 20), None);
        // A check with only forged ones (the valid ones paused) is not yet a mismatch.
        r.record(Reject::TagUnexpected);
        assert_eq!(n.check(&r, 20), None);
        // Two in a row: now it is the configuration (the peer restarted with a key).
        r.record(Reject::TagUnexpected);
        assert_eq!(n.check(&r, 20).map(|w| w.0), Some("tag_unexpected"));
    }

    #[test]
    fn silence_warns_after_five_seconds_then_once_a_minute_until_a_sample() {
        let from: SocketAddr = "127.0.0.1:9101".parse().unwrap();
        let mut s = Silence::new(from, 0);
        assert_eq!(s.poll(4 * NS), None);
        assert_eq!(
            s.poll(5 * NS).as_deref(),
            Some("no sample from 127.0.0.1:9101 for 5 s (none since start)")
        );
        assert_eq!(s.poll(30 * NS), None, "rate-limited");
        assert_eq!(
            s.poll(65 * NS).as_deref(),
            Some("no sample from 127.0.0.1:9101 for 65 s (none since start)")
        );
        s.on_sample(70 * NS);
        assert_eq!(s.poll(74 * NS), None);
        assert_eq!(s.poll(75 * NS).as_deref(), Some("no sample from 127.0.0.1:9101 for 5 s"));
    }

    #[test]
    fn a_timeout_shorter_than_the_samples_period_is_said_once() {
        // 10 Hz samples against a 50 ms timeout: the issue's flip-flop.
        let mut c = SampleCadence::new(50);
        let said: Vec<String> = (0..20).filter_map(|k| c.on_sample(k * 100_000_000)).collect();
        assert_eq!(said.len(), 1, "{said:?}");
        assert!(
            said[0].starts_with("samples arrive every 100 ms, longer than sample_timeout_ms = 50"),
            "{}",
            said[0]
        );
        // 10 Hz against 500 ms, with one 2 s outage: nothing to say.
        let mut c = SampleCadence::new(500);
        let t = (0..20).map(|k| k * 100_000_000).chain((40..60).map(|k| k * 100_000_000));
        assert!(t.filter_map(|t| c.on_sample(t)).next().is_none());
    }
}
