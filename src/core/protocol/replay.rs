//! The anti-replay window of the wire protocol: each datagram from a peer accepted at most once,
//! with up to 64 of reordering. The session policy around it (a restarted peer) is
//! `core::session`'s.

use super::Reject;

/// Sliding anti-replay window over one peer's sequence numbers, as in IPsec/DTLS.
///
/// It remembers the highest sequence number accepted and a 64-bit bitmap of the 64 numbers
/// below it (bit `i` set = `highest - 1 - i` was accepted). A number above the highest is
/// accepted and slides the window; one inside the window is accepted once; a duplicate, or
/// anything more than 64 below the highest, is [`Reject::Replay`]. So up to 64 datagrams of
/// reordering are tolerated while every datagram is accepted at most once.
///
/// Call it only after [`decode`](super::decode) has verified the tag: otherwise
/// a forged datagram with a huge `seq` would slide the window and lock the real peer out.
/// Whether an accepted but older-than-newest message is still used is the caller's staleness policy ([`Reject::Stale`]), and
/// deciding that the peer restarted (a new session) and calling [`ReplayWindow::reset`] is the
/// caller's session policy; see `docs/PROTOCOL.md`.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ReplayWindow {
    highest: Option<u64>,
    bitmap: u64,
}

impl ReplayWindow {
    /// Width of the window below the highest sequence number.
    pub const WIDTH: u64 = 64;

    /// An empty window: the first sequence number seen is accepted, whatever it is.
    pub const fn new() -> Self {
        Self { highest: None, bitmap: 0 }
    }

    /// Forgets everything, for a new session (e.g. after the peer restarted at seq 0).
    pub fn reset(&mut self) {
        *self = Self::new();
    }

    /// The highest sequence number accepted since the last reset.
    pub fn highest(&self) -> Option<u64> {
        self.highest
    }

    /// Accepts and records `seq` if it is new, or returns [`Reject::Replay`] without changing
    /// anything if it is a duplicate or older than the window.
    pub fn check_and_update(&mut self, seq: u64) -> Result<(), Reject> {
        let Some(highest) = self.highest else {
            self.highest = Some(seq);
            self.bitmap = 0;
            return Ok(());
        };
        if seq > highest {
            let shift = seq - highest;
            // The old highest moves to bit `shift - 1`; everything shifted past bit 63 falls out.
            // `checked_shl` because a shift of 64 or more is an overflow for `<<` on u64.
            let shift32 = u32::try_from(shift).unwrap_or(u32::MAX);
            let moved = self.bitmap.checked_shl(shift32).unwrap_or(0);
            let old_highest = 1u64.checked_shl(shift32 - 1).unwrap_or(0);
            self.bitmap = moved | old_highest;
            self.highest = Some(seq);
            return Ok(());
        }
        let back = highest - seq;
        if back == 0 || back > Self::WIDTH {
            return Err(Reject::Replay);
        }
        let bit = 1u64 << (back - 1);
        if self.bitmap & bit != 0 {
            return Err(Reject::Replay);
        }
        self.bitmap |= bit;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn replay_in_order_and_duplicates() {
        let mut w = ReplayWindow::new();
        assert_eq!(w.highest(), None);
        for s in 0..200 {
            assert_eq!(w.check_and_update(s), Ok(()), "{s}");
            assert_eq!(w.check_and_update(s), Err(Reject::Replay), "dup {s}");
        }
        assert_eq!(w.highest(), Some(199));
        for s in 135..200 {
            assert_eq!(w.check_and_update(s), Err(Reject::Replay), "old dup {s}");
        }
        assert_eq!(w.check_and_update(0), Err(Reject::Replay));
    }

    #[test]
    fn replay_reordering_within_window() {
        let mut w = ReplayWindow::new();
        assert_eq!(w.check_and_update(100), Ok(()));
        for s in [105, 101, 104, 102, 103] {
            assert_eq!(w.check_and_update(s), Ok(()), "{s}");
        }
        assert_eq!(w.highest(), Some(105));
        for s in 100..=105 {
            assert_eq!(w.check_and_update(s), Err(Reject::Replay), "dup {s}");
        }
        // Never-seen numbers below the first one but inside the window are accepted once.
        assert_eq!(w.check_and_update(41), Ok(()), "105 - 64");
        assert_eq!(w.check_and_update(41), Err(Reject::Replay));
        assert_eq!(w.check_and_update(40), Err(Reject::Replay), "105 - 65 is outside");
        assert_eq!(w.check_and_update(99), Ok(()));
    }

    #[test]
    fn replay_far_old_and_large_jump() {
        let mut w = ReplayWindow::new();
        assert_eq!(w.check_and_update(0), Ok(()));
        // Jump of exactly 64: 0 is now at the edge of the window and must still be remembered.
        assert_eq!(w.check_and_update(64), Ok(()));
        assert_eq!(w.check_and_update(0), Err(Reject::Replay));
        assert_eq!(w.check_and_update(1), Ok(()), "1 was never seen");
        // Jump of 65: everything before falls out; 65 below is too old, 64 below is unseen.
        assert_eq!(w.check_and_update(129), Ok(()));
        assert_eq!(w.check_and_update(64), Err(Reject::Replay), "129 - 65");
        assert_eq!(w.check_and_update(65), Ok(()), "129 - 64, never seen");
        // Huge jump, bigger than any shift width.
        assert_eq!(w.check_and_update(1_000_000_000_000), Ok(()));
        assert_eq!(w.check_and_update(129), Err(Reject::Replay));
        assert_eq!(w.check_and_update(999_999_999_999), Ok(()));
        assert_eq!(w.check_and_update(u64::MAX), Ok(()));
        assert_eq!(w.check_and_update(u64::MAX), Err(Reject::Replay));
        assert_eq!(w.check_and_update(u64::MAX - 64), Ok(()));
        assert_eq!(w.check_and_update(u64::MAX - 65), Err(Reject::Replay));
        assert_eq!(w.check_and_update(0), Err(Reject::Replay));
        // A new session starts from scratch.
        w.reset();
        assert_eq!(w.highest(), None);
        assert_eq!(w.check_and_update(0), Ok(()));
        assert_eq!(w.highest(), Some(0));
    }

    proptest! {
        /// The window against a simple model: a seq is accepted iff it was never accepted
        /// before and is at most 64 below the highest accepted so far.
        #[test]
        fn prop_replay_window_matches_model(
            start in any::<u64>(),
            steps in proptest::collection::vec(0u64..200, 1..300),
        ) {
            let mut w = ReplayWindow::new();
            let mut accepted = std::collections::HashSet::new();
            let mut highest: Option<u64> = None;
            for s in steps {
                let seq = start.wrapping_add(s);
                let expect = !accepted.contains(&seq)
                    && highest.is_none_or(|h| seq > h || h - seq <= 64);
                prop_assert_eq!(w.check_and_update(seq).is_ok(), expect, "seq {}", seq);
                if expect {
                    accepted.insert(seq);
                    highest = Some(highest.map_or(seq, |h| h.max(seq)));
                }
                prop_assert_eq!(w.highest(), highest);
            }
        }
    }
}
