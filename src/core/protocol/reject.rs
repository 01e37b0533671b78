//! Why a datagram was not acted on: the reasons of [`decode`](super::decode) and of the
//! receivers' own checks (plausibility, command limits, replay, staleness, the innovation
//! gate), one counter table for all of them, and the two checks that need nothing but the
//! message.

use super::{Command, Sample};

/// Why a datagram was not acted on.
///
/// The first block is returned by [`decode`](super::decode); the rest are for the caller's own
/// checks, so that every drop is counted in the same [`RejectCounts`] table under one set of
/// names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, thiserror::Error)]
pub enum Reject {
    /// Not one of the lengths of docs/PROTOCOL.md (40 or 72 bytes in version 1, 80 or 112
    /// in version 2), or the length disagrees with the version or flag bit 0.
    #[error(
        "datagram length is not 40, 72, 80 or 112 bytes or disagrees with the version or the tag flag"
    )]
    Length,
    /// Bytes 0..4 are not `CSTR`.
    #[error("bad magic")]
    Magic,
    /// Unsupported protocol version.
    #[error("unsupported protocol version")]
    Version,
    /// The kind byte is neither 1 (sample) nor 2 (command).
    #[error("unknown message kind")]
    Kind,
    /// A flag bit other than bit 0 is set.
    #[error("unknown flag bits set")]
    Flags,
    /// A reserved byte of a command is not zero.
    #[error("reserved bytes are not zero")]
    Reserved,
    /// The command's mode byte is neither 0 nor 1.
    #[error("unknown command mode")]
    Mode,
    /// A floating-point field is NaN or infinite.
    #[error("non-finite value")]
    NonFinite,
    /// A negative plant time or a negative U (basic sanity, not plausibility).
    #[error("value out of range")]
    OutOfRange,
    /// A key is configured but the datagram carries no tag.
    #[error("authentication tag missing")]
    TagMissing,
    /// The datagram carries a tag but no key is configured.
    #[error("unexpected authentication tag")]
    TagUnexpected,
    /// The tag does not verify with the configured key.
    #[error("authentication tag invalid")]
    TagInvalid,
    /// A valid message of the kind this receiver does not accept.
    #[error("wrong message kind for this receiver")]
    WrongKind,
    /// The datagram came from an address other than the configured peer.
    #[error("datagram from an unexpected source address")]
    Source,
    /// A value outside the configured plausibility range.
    #[error("implausible value")]
    Implausible,
    /// The measurement failed the filter's innovation gate.
    #[error("innovation gate failed")]
    Innovation,
    /// The sequence number is a duplicate or older than the anti-replay window.
    #[error("replayed or too old sequence number")]
    Replay,
    /// Older than the newest message already applied.
    #[error("stale message")]
    Stale,
    /// A version-1 datagram while the receiver is configured for version 2 only
    /// (`protocol.version: 2`): never silently downgraded.
    #[error("protocol version 1 refused (protocol.version is 2)")]
    OldVersion,
    /// It would open a new session, but its anchor (a sample's `sent_unix_ns`, a command's
    /// `reply_to`) is not after the newest one accepted: a replayed session start, or a
    /// restarted peer whose clock stepped back (`core::session`, docs/SECURITY.md).
    #[error("session start older than the newest datagram accepted")]
    OldSession,
}

impl Reject {
    /// Number of variants.
    pub const COUNT: usize = 20;

    /// Every variant, in declaration order, so that `ALL[r.index()] == r`.
    pub const ALL: [Reject; Reject::COUNT] = [
        Reject::Length,
        Reject::Magic,
        Reject::Version,
        Reject::Kind,
        Reject::Flags,
        Reject::Reserved,
        Reject::Mode,
        Reject::NonFinite,
        Reject::OutOfRange,
        Reject::TagMissing,
        Reject::TagUnexpected,
        Reject::TagInvalid,
        Reject::WrongKind,
        Reject::Source,
        Reject::Implausible,
        Reject::Innovation,
        Reject::Replay,
        Reject::Stale,
        Reject::OldVersion,
        Reject::OldSession,
    ];

    /// Position in [`Reject::ALL`], for table lookups.
    pub const fn index(self) -> usize {
        // A fieldless enum's discriminants are its declaration order; a test checks ALL matches.
        self as usize
    }

    /// Stable snake_case name, used as a JSON key and log field; never change an existing one.
    pub const fn as_str(self) -> &'static str {
        match self {
            Reject::Length => "length",
            Reject::Magic => "magic",
            Reject::Version => "version",
            Reject::Kind => "kind",
            Reject::Flags => "flags",
            Reject::Reserved => "reserved",
            Reject::Mode => "mode",
            Reject::NonFinite => "non_finite",
            Reject::OutOfRange => "out_of_range",
            Reject::TagMissing => "tag_missing",
            Reject::TagUnexpected => "tag_unexpected",
            Reject::TagInvalid => "tag_invalid",
            Reject::WrongKind => "wrong_kind",
            Reject::Source => "source",
            Reject::Implausible => "implausible",
            Reject::Innovation => "innovation",
            Reject::Replay => "replay",
            Reject::Stale => "stale",
            Reject::OldVersion => "old_version",
            Reject::OldSession => "old_session",
        }
    }
}

/// One counter per [`Reject`] reason.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct RejectCounts([u64; Reject::COUNT]);

impl RejectCounts {
    /// All counters at zero.
    pub const fn new() -> Self {
        Self([0; Reject::COUNT])
    }

    /// Counts one rejection. Saturates rather than wrapping or panicking: a counter that has
    /// reached `u64::MAX` is already telling the operator everything it can.
    pub fn record(&mut self, reason: Reject) {
        let c = &mut self.0[reason.index()];
        *c = c.saturating_add(1);
    }

    /// The count for one reason.
    pub fn get(&self, reason: Reject) -> u64 {
        self.0[reason.index()]
    }

    /// Sum over all reasons (saturating).
    pub fn total(&self) -> u64 {
        self.0.iter().fold(0u64, |acc, &c| acc.saturating_add(c))
    }

    /// `(name, count)` for every reason in [`Reject::ALL`] order, zeros included, so that a
    /// serialised table always has the same keys.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, u64)> + use<> {
        let counts = self.0;
        Reject::ALL.into_iter().map(move |r| (r.as_str(), counts[r.index()]))
    }
}

/// The range of temperatures a receiver is prepared to believe, K (inclusive at both ends).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plausibility {
    /// Lowest plausible temperature, K.
    pub temperature_min_k: f64,
    /// Highest plausible temperature, K.
    pub temperature_max_k: f64,
}

/// The latest plant time a sample may carry, s (about 31.7 years): beyond it no plant has run,
/// and a filter's or a law's sums over time would be ruled by one absurd value.
pub const PLANT_TIME_MAX_S: f64 = 1e9;

/// The fastest plant: plant seconds per wall second (the plant's `time_scale` is at most this).
pub const PLANT_TIME_SCALE_MAX: f64 = 1e4;

/// The plant time a sample may lie ahead of the last one used, s, beyond what the fastest
/// plant runs in the receiver's own time since then: the sender's stalls and the receiver's
/// scheduling are well inside it.
pub const PLANT_TIME_JUMP_FLOOR_S: f64 = 60.0;

/// Whether plant time `t_s` can follow `last_s`, `elapsed_ns` of the receiver's monotonic clock
/// after it was used: no further ahead than the fastest plant runs in that time, plus
/// [`PLANT_TIME_JUMP_FLOOR_S`]. A sample beyond is [`Reject::Implausible`]; the receiver's own
/// clock bounds it, no clock of the sender's.
pub fn plant_time_jump_plausible(last_s: f64, t_s: f64, elapsed_ns: u64) -> bool {
    t_s - last_s <= PLANT_TIME_JUMP_FLOOR_S + elapsed_ns as f64 * 1e-9 * PLANT_TIME_SCALE_MAX
}

/// [`Reject::Implausible`] unless `temperature_min_k <= temperature_k <= temperature_max_k`
/// and `plant_time_s <= PLANT_TIME_MAX_S`.
///
/// Written as a positive test so that a NaN anywhere (value or bounds) is rejected, never passed.
pub fn check_sample_plausible(s: &Sample, p: &Plausibility) -> Result<(), Reject> {
    if s.temperature_k >= p.temperature_min_k
        && s.temperature_k <= p.temperature_max_k
        && s.plant_time_s <= PLANT_TIME_MAX_S
    {
        Ok(())
    } else {
        Err(Reject::Implausible)
    }
}

/// The range of U a plant is prepared to apply, cal/(cm² s K) (inclusive at both ends).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandLimits {
    /// Smallest acceptable U.
    pub u_min: f64,
    /// Largest acceptable U.
    pub u_max: f64,
}

/// [`Reject::Implausible`] unless `u_min <= u_cal_cm2_s_k <= u_max`, for either mode (NaN-safe
/// like [`check_sample_plausible`]). The controller can run it before sending, too.
pub fn check_command(c: &Command, limits: &CommandLimits) -> Result<(), Reject> {
    if c.u_cal_cm2_s_k >= limits.u_min && c.u_cal_cm2_s_k <= limits.u_max {
        Ok(())
    } else {
        Err(Reject::Implausible)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reject_names_and_indices() {
        let mut seen = std::collections::HashSet::new();
        for (i, r) in Reject::ALL.into_iter().enumerate() {
            assert_eq!(r.index(), i);
            let name = r.as_str();
            assert!(seen.insert(name), "duplicate name {name}");
            assert!(!name.is_empty());
            assert!(name.bytes().all(|b| b.is_ascii_lowercase() || b == b'_'), "{name}");
            assert!(!r.to_string().is_empty());
        }
        assert_eq!(Reject::TagInvalid.as_str(), "tag_invalid");
        assert_eq!(Reject::NonFinite.as_str(), "non_finite");
    }

    #[test]
    fn reject_counts() {
        let mut c = RejectCounts::new();
        assert_eq!(c, RejectCounts::default());
        assert_eq!(c.total(), 0);
        c.record(Reject::Replay);
        c.record(Reject::Replay);
        c.record(Reject::Length);
        assert_eq!(c.get(Reject::Replay), 2);
        assert_eq!(c.get(Reject::Length), 1);
        assert_eq!(c.get(Reject::Stale), 0);
        assert_eq!(c.total(), 3);
        let items: Vec<_> = c.iter().collect();
        assert_eq!(items.len(), Reject::COUNT);
        assert_eq!(items[0], ("length", 1));
        assert!(items.contains(&("replay", 2)));
        assert_eq!(items.iter().map(|(_, n)| n).sum::<u64>(), 3);
        // Saturation instead of overflow.
        let mut full = RejectCounts([u64::MAX; Reject::COUNT]);
        full.record(Reject::Magic);
        assert_eq!(full.get(Reject::Magic), u64::MAX);
        assert_eq!(full.total(), u64::MAX);
    }
}
