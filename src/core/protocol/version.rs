//! Which protocol version a receiver accepts and a sender speaks (`protocol.version` in both
//! daemons' configs; docs/PROTOCOL.md, "Versions and how peers agree").
//!
//! - `1`: speak version 1; a version-2 datagram is refused as `version` (as a receiver that
//!   knows only version 1 refuses it).
//! - `2`: speak version 2; a version-1 datagram is refused as `old_version`, never followed.
//! - `auto`: accept both; speak version 2 until a datagram of the peer has been accepted, then
//!   the version of the peer's last accepted datagram. Two `auto` peers speak 2 from the
//!   start; an `auto` peer of a version-1 peer speaks 2 until the first datagram of the peer
//!   (which the version-1 peer refused), then 1.

use serde::{Deserialize, Serialize};

use super::{Reject, VERSION, VERSION_2};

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

/// One receiver's agreement with its peer: what it accepts and what it speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Negotiation {
    setting: VersionSetting,
    /// The version of the peer's last accepted datagram.
    peer: Option<u8>,
}

impl Negotiation {
    /// A receiver set to `setting` that has heard nothing yet.
    pub fn new(setting: VersionSetting) -> Self {
        Negotiation { setting, peer: None }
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

    /// A datagram of `version` was accepted (it passed every check).
    pub fn accepted(&mut self, version: u8) {
        self.peer = Some(version);
    }

    /// The version to send in.
    pub fn speak(&self) -> u8 {
        match self.setting {
            VersionSetting::V1 => VERSION,
            VersionSetting::V2 => VERSION_2,
            VersionSetting::Auto => self.peer.unwrap_or(VERSION_2),
        }
    }

    /// The version of the peer's last accepted datagram (None: none yet).
    pub fn peer(&self) -> Option<u8> {
        self.peer
    }

    /// The setting.
    pub fn setting(&self) -> VersionSetting {
        self.setting
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_setting_accepts_and_speaks_as_documented() {
        let one = Negotiation::new(VersionSetting::V1);
        assert_eq!((one.check(1), one.check(2), one.speak()), (Ok(()), Err(Reject::Version), 1));
        let two = Negotiation::new(VersionSetting::V2);
        assert_eq!((two.check(1), two.check(2), two.speak()), (Err(Reject::OldVersion), Ok(()), 2));
        let mut auto = Negotiation::new(VersionSetting::Auto);
        assert_eq!((auto.check(1), auto.check(2), auto.speak()), (Ok(()), Ok(()), 2));
        auto.accepted(1);
        assert_eq!((auto.speak(), auto.peer()), (1, Some(1)));
        auto.accepted(2);
        assert_eq!(auto.speak(), 2);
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
