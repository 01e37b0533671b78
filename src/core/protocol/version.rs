//! Which protocol version a receiver accepts and a sender speaks (`protocol.version` in both
//! daemons' configs; docs/PROTOCOL.md, "Versions and how peers agree").
//!
//! - `1`: speak version 1; a version-2 datagram is refused as `version` (as a receiver that
//!   knows only version 1 refuses it).
//! - `2`: speak version 2; a version-1 datagram is refused as `old_version`, never followed.
//! - `auto`: accept both; speak version 2 until the peer has been heard. A version-2 datagram
//!   of the peer settles version 2 at once; a version-1 datagram settles version 1, unless
//!   this side has sent version 1 itself (it was looking for a silent peer, below): then the
//!   peer may be an `auto` side answering in kind, so both go on for [`CONFIRM`] more
//!   datagrams, and version 1 is settled only if the peer never shows version 2. What was
//!   settled holds until the peer starts a new session, or (the plant) until its command
//!   timeout says the peer is gone ([`Negotiation::reset`]).
//!
//! Looking for a silent peer (the plant's side): a controller that only replies to samples
//! never speaks first, so a plant that spoke only version 2 would never hear a version-1
//! controller. After [`PROBE_AFTER`] of its datagrams with none of the peer's accepted, a
//! side that looks sends version 1 and 2 alternately until it hears the peer. The controller
//! does not look: a plant sends its samples whether it hears the controller or not.

use serde::{Deserialize, Serialize};

use super::{Reject, VERSION, VERSION_2};

/// Own datagrams sent with no datagram of the peer accepted, after which a side that looks
/// for a silent peer sends version 1 as well (alternating with 2): 5 samples, 0.5 s of plant
/// time at the shipped period, within the plant's shipped command timeout (1 s at ×1).
pub const PROBE_AFTER: u32 = 5;

/// Datagrams a side goes on sending in both versions after a version-1 answer to its own
/// version-1 datagrams, so that an `auto` peer, which answered in kind, can show it reads
/// version 2 (5 of each: a lost one or two do not decide).
pub const CONFIRM: u32 = 10;

/// Accepted datagrams of the peer the negotiated version must have held before it is reported
/// as the peer's (so that a side that heard a version-1 datagram of a looking `auto` peer
/// first, then its version 2, reports one version, not two).
pub const SETTLE: u32 = 3;

/// `protocol.version`: 1, 2 or `"auto"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VersionSetting {
    /// Version 1 only (the default of a config without the field: what it spoke before).
    #[default]
    V1,
    /// Version 2 only.
    V2,
    /// Follow the peer; version 2 first.
    Auto,
}

impl VersionSetting {
    /// As written in a config file.
    pub fn describe(self) -> &'static str {
        match self {
            VersionSetting::V1 => "1",
            VersionSetting::V2 => "2",
            VersionSetting::Auto => "auto",
        }
    }
}

impl Serialize for VersionSetting {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            VersionSetting::V1 => s.serialize_u8(1),
            VersionSetting::V2 => s.serialize_u8(2),
            VersionSetting::Auto => s.serialize_str("auto"),
        }
    }
}

impl<'de> Deserialize<'de> for VersionSetting {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            N(u64),
            S(String),
        }
        let bad = || serde::de::Error::custom("protocol.version must be 1, 2 or \"auto\"");
        match Raw::deserialize(d).map_err(|_: D::Error| bad())? {
            Raw::N(1) => Ok(VersionSetting::V1),
            Raw::N(2) => Ok(VersionSetting::V2),
            Raw::S(s) if s == "auto" => Ok(VersionSetting::Auto),
            _ => Err(bad()),
        }
    }
}

/// The protocol section of a daemon's config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProtocolSpec {
    /// 1, 2 or `"auto"` (absent: 1).
    pub version: VersionSetting,
}

/// One side's agreement with its peer: what it accepts and what it speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Negotiation {
    setting: VersionSetting,
    /// This side sends version 1 as well to a silent peer (the plant).
    looks: bool,
    /// The version the peer is taken to speak since the last reset (None: not heard).
    peer: Option<u8>,
    /// Own datagrams since the peer's last accepted one (or since the start).
    unanswered: u32,
    /// The version of this side's last datagram.
    last_sent: u8,
    /// This side has sent a version-1 datagram since the peer was last heard in version 2
    /// (kept over a reset: the peer that comes next may answer one of them in kind).
    sent_v1: bool,
    /// Datagrams still to send in both versions before a version-1 peer is settled.
    confirm_left: u32,
    /// Accepted datagrams of the peer since `peer` last changed.
    held: u32,
    /// The peer's version as last settled (kept over a reset: what it was found to speak).
    settled: Option<u8>,
    /// The peer was found by sending version 1 as well.
    looked: bool,
}

impl Negotiation {
    /// A side set to `setting` that has heard nothing yet and does not look for a silent
    /// peer (the controller).
    pub fn new(setting: VersionSetting) -> Self {
        Negotiation {
            setting,
            looks: false,
            peer: None,
            unanswered: 0,
            last_sent: VERSION_2,
            sent_v1: false,
            confirm_left: 0,
            held: 0,
            settled: None,
            looked: false,
        }
    }

    /// A side that looks for a silent peer (the plant; see the module's comment).
    pub fn looking(setting: VersionSetting) -> Self {
        Negotiation { looks: true, ..Negotiation::new(setting) }
    }

    /// Whether a well-formed datagram of `version` may be acted on.
    pub fn check(&self, version: u8) -> Result<(), Reject> {
        match (self.setting, version) {
            (VersionSetting::V1, VERSION) | (VersionSetting::V2, VERSION_2) => Ok(()),
            (VersionSetting::V1, _) => Err(Reject::Version),
            (VersionSetting::V2, _) => Err(Reject::OldVersion),
            (VersionSetting::Auto, _) => Ok(()),
        }
    }

    /// A datagram of `version` was accepted from the peer (it is authentic and of its
    /// session).
    pub fn accepted(&mut self, version: u8) {
        self.unanswered = 0;
        let before = self.peer;
        if version == VERSION_2 {
            self.peer = Some(VERSION_2);
            self.confirm_left = 0;
            // From here on this side speaks 2 only: a version-1 answer later is the peer's.
            self.sent_v1 = false;
        } else if self.peer.is_none() {
            self.peer = Some(VERSION);
            if self.setting == VersionSetting::Auto && self.sent_v1 {
                // Perhaps an `auto` peer answering this side's own version 1: give it the
                // chance to show version 2.
                self.confirm_left = CONFIRM;
                self.looked = true;
            }
        }
        // A version-1 datagram of a peer heard in version 2 is its own looking: no change.
        if self.peer != before {
            self.held = 0;
        }
        self.held = self.held.saturating_add(1);
        if self.held >= SETTLE && self.confirm_left == 0 && self.settled != self.peer {
            self.settled = self.peer;
            if self.peer == Some(VERSION_2) {
                self.looked = false;
            }
        }
    }

    /// The version of this side's next datagram.
    pub fn speak(&self) -> u8 {
        let both = if self.last_sent == VERSION_2 { VERSION } else { VERSION_2 };
        match (self.setting, self.peer) {
            (VersionSetting::V1, _) => VERSION,
            (VersionSetting::V2, _) => VERSION_2,
            (VersionSetting::Auto, Some(VERSION_2)) => VERSION_2,
            (VersionSetting::Auto, Some(_)) if self.confirm_left == 0 => VERSION,
            (VersionSetting::Auto, Some(_)) => both,
            (VersionSetting::Auto, None) if self.looks && self.unanswered >= PROBE_AFTER => both,
            (VersionSetting::Auto, None) => VERSION_2,
        }
    }

    /// This side sent a datagram of `version` (what [`Negotiation::speak`] said).
    pub fn sent(&mut self, version: u8) {
        self.unanswered = self.unanswered.saturating_add(1);
        self.confirm_left = self.confirm_left.saturating_sub(1);
        self.sent_v1 |= version == VERSION;
        self.last_sent = version;
    }

    /// The peer is gone or started over (a new session; the plant's command timeout): what
    /// it speaks is found again. What it was found to speak is still reported until then.
    pub fn reset(&mut self) {
        self.peer = None;
        self.confirm_left = 0;
        self.held = 0;
    }

    /// The version the peer is taken to speak now (None: not heard since the last reset).
    pub fn peer(&self) -> Option<u8> {
        self.peer
    }

    /// Whether what the peer speaks is known: heard, and no longer being confirmed.
    pub fn knows_peer(&self) -> bool {
        self.peer.is_some() && self.confirm_left == 0
    }

    /// The version the peer was found to speak (None: not yet), once it has held for
    /// [`SETTLE`] of its datagrams: what a daemon reports.
    pub fn settled(&self) -> Option<u8> {
        self.settled
    }

    /// The settled version 1 was found by sending version 1 as well (the peer was silent to
    /// version 2).
    pub fn looked(&self) -> bool {
        self.looked
    }

    /// The setting.
    pub fn setting(&self) -> VersionSetting {
        self.setting
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Send `n` datagrams as `neg` says; the versions sent.
    fn send(neg: &mut Negotiation, n: usize) -> Vec<u8> {
        (0..n)
            .map(|_| {
                let v = neg.speak();
                neg.sent(v);
                v
            })
            .collect()
    }

    #[test]
    fn each_setting_accepts_and_speaks_as_documented() {
        let one = Negotiation::new(VersionSetting::V1);
        assert_eq!((one.check(1), one.check(2), one.speak()), (Ok(()), Err(Reject::Version), 1));
        let two = Negotiation::new(VersionSetting::V2);
        assert_eq!((two.check(1), two.check(2), two.speak()), (Err(Reject::OldVersion), Ok(()), 2));
        let mut auto = Negotiation::new(VersionSetting::Auto);
        assert_eq!((auto.check(1), auto.check(2), auto.speak()), (Ok(()), Ok(()), 2));
        // A side that does not look: version 2 to a silent peer, however long.
        assert_eq!(send(&mut auto, 100), vec![2; 100]);
        auto.accepted(1);
        assert_eq!((auto.speak(), auto.peer()), (1, Some(1)));
        assert_eq!(auto.settled(), None, "reported after {SETTLE} datagrams");
        auto.accepted(1);
        auto.accepted(1);
        assert_eq!((auto.settled(), auto.looked()), (Some(1), false));
        // A version-2 datagram: the peer speaks 2 (it was replaced within its session, or it
        // was looking itself).
        auto.accepted(2);
        assert_eq!(auto.speak(), 2);
        // And a version-1 datagram of it does not take this side back.
        auto.accepted(1);
        auto.accepted(1);
        assert_eq!((auto.speak(), auto.peer()), (2, Some(2)));
        assert_eq!(auto.settled(), Some(2));
    }

    /// Issue 34, point 1: a controller that only replies, in version 1, never spoke to an
    /// `auto` plant, which sent only version 2. Now the plant sends both after PROBE_AFTER
    /// unanswered samples, hears the answer to its version 1, sends both for CONFIRM more,
    /// and settles version 1.
    #[test]
    fn a_looking_side_finds_a_peer_that_only_answers_version_1() {
        let mut plant = Negotiation::looking(VersionSetting::Auto);
        let first = send(&mut plant, PROBE_AFTER as usize + 4);
        assert_eq!(first, [2, 2, 2, 2, 2, 1, 2, 1, 2], "version 2, then both alternately");
        // The version-1 peer answers the version-1 sample (the last but one).
        plant.accepted(1);
        assert!(!plant.knows_peer(), "still confirming");
        let confirming = send(&mut plant, CONFIRM as usize);
        assert_eq!(confirming, [1, 2, 1, 2, 1, 2, 1, 2, 1, 2]);
        plant.accepted(1);
        plant.accepted(1);
        assert!(plant.knows_peer());
        assert_eq!((plant.settled(), plant.looked()), (Some(1), true));
        assert_eq!(send(&mut plant, 5), [1; 5], "version 1 from then on");
        // The peer goes (the plant's command timeout): looked for again, as at the start.
        plant.reset();
        assert_eq!(plant.settled(), Some(1), "reported as found until found again");
        assert_eq!(send(&mut plant, 3)[..2], [2, 1]);
        // A controller that comes next and answers in version 1 may be an `auto` one
        // answering in kind: confirmed again.
        plant.accepted(1);
        assert!(!plant.knows_peer());
        assert_eq!(send(&mut plant, 2), [1, 2]);
    }

    /// Two `auto` sides where the one that looks (the plant, started first) sent version 1
    /// before the other came up: the other hears that version 1 first and answers in kind;
    /// the looking side goes on sending both, the other hears version 2 and both settle 2.
    #[test]
    fn two_auto_sides_settle_version_2_even_when_the_first_datagram_heard_was_version_1() {
        let mut plant = Negotiation::looking(VersionSetting::Auto);
        let mut ctl = Negotiation::new(VersionSetting::Auto);
        let _ = send(&mut plant, PROBE_AFTER as usize);
        // The plant's next sample is version 1; the controller, just up, hears it.
        let v = plant.speak();
        plant.sent(v);
        assert_eq!(v, 1);
        ctl.accepted(v);
        // The controller answers in version 1 (several commands per sample).
        for _ in 0..3 {
            let c = ctl.speak();
            ctl.sent(c);
            assert_eq!(c, 1);
            plant.accepted(c);
        }
        assert!(!plant.knows_peer());
        // The plant's next sample is version 2: the controller takes version 2 ...
        let v = plant.speak();
        plant.sent(v);
        assert_eq!(v, 2);
        ctl.accepted(v);
        let c = ctl.speak();
        assert_eq!(c, 2);
        // ... and so does the plant, at the controller's first version-2 command.
        for _ in 0..SETTLE {
            plant.accepted(c);
        }
        assert_eq!((plant.speak(), plant.settled(), plant.looked()), (2, Some(2), false));
        for _ in 0..SETTLE {
            let v = plant.speak();
            plant.sent(v);
            ctl.accepted(v);
        }
        assert_eq!(ctl.settled(), Some(2), "one version reported: version 2");
    }

    /// A new session of the peer (a v2 peer replaced by a v1 one that speaks first): what it
    /// speaks is found again.
    #[test]
    fn a_reset_finds_the_version_again() {
        let mut ctl = Negotiation::new(VersionSetting::Auto);
        for _ in 0..5 {
            ctl.accepted(2);
        }
        assert_eq!(ctl.speak(), 2);
        ctl.reset();
        assert_eq!((ctl.speak(), ctl.peer(), ctl.settled()), (2, None, Some(2)));
        for _ in 0..SETTLE {
            ctl.accepted(1);
        }
        assert_eq!((ctl.speak(), ctl.settled()), (1, Some(1)));
    }

    #[test]
    fn the_setting_reads_1_2_or_auto_and_nothing_else() {
        let p = |s: &str| serde_json::from_str::<ProtocolSpec>(s).map(|p| p.version);
        assert_eq!(p(r#"{"version": 1}"#).unwrap(), VersionSetting::V1);
        assert_eq!(p(r#"{"version": 2}"#).unwrap(), VersionSetting::V2);
        assert_eq!(p(r#"{"version": "auto"}"#).unwrap(), VersionSetting::Auto);
        assert_eq!(p("{}").unwrap(), VersionSetting::V1);
        for bad in [r#"{"version": 3}"#, r#"{"version": "2"}"#, r#"{"version": null}"#] {
            let e = p(bad).unwrap_err().to_string();
            assert!(e.contains("protocol.version must be 1, 2 or \"auto\""), "{bad}: {e}");
        }
        let back = serde_json::to_string(&ProtocolSpec { version: VersionSetting::Auto }).unwrap();
        assert_eq!(back, r#"{"version":"auto"}"#);
    }
}
