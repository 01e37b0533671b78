//! The receiver's sequence policy of docs/PROTOCOL.md ("Sequence numbers and sessions"), one
//! home for both directions: the controller applies it to samples, the plant to commands.
//!
//! On top of the anti-replay window: a sender that starts over (a small sequence number after
//! a large one) opens a new session; a straggler of the old session, far ahead of the new
//! count, is refused until the new session reaches the old range; and a datagram older than
//! the one in force is `Stale` (recorded, so a second copy is a `Replay`).

use crate::core::protocol::Reject;

/// Sequence numbers below this, after a highest of at least [`SESSION_MIN_HIGHEST`], mean the
/// sender started over.
pub const SESSION_RESTART_BELOW: u64 = 16;
/// See [`SESSION_RESTART_BELOW`].
pub const SESSION_MIN_HIGHEST: u64 = 64;

/// Far-ahead datagrams in a row, counting up like a live stream with nothing of the new session
/// between them, after which the old stream is taken to be the live one.
pub const MAX_STRAGGLERS: u32 = 8;

/// Sequence state of one peer.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SessionWindow {
    window: ReplayWindow,
    /// After a restart: the old session's range starts here.
    old_floor: Option<u64>,
    /// The sequence number of the datagram in force.
    in_force: Option<u64>,
    /// Far-ahead datagrams in a row since the restart, each following the last (a live
    /// stream), with no datagram of the new session between them.
    stragglers: u32,
    /// The last of them.
    last_straggler: Option<u64>,
    sessions: u64,
}

impl SessionWindow {
    /// A window that has seen nothing: the first datagram opens the first session.
    pub fn new() -> Self {
        SessionWindow::default()
    }

    /// Check `seq`. `older` says the caller knows by other means (its time stamp) that the
    /// datagram is older than the one in force. Ok(true): it opens a new session.
    pub fn check(&mut self, seq: u64, older: bool) -> Result<bool, Reject> {
        let mut new_session = false;
        match self.window.highest() {
            Some(h) if seq < SESSION_RESTART_BELOW && h >= SESSION_MIN_HIGHEST => {
                self.window.reset();
                self.in_force = None;
                self.old_floor = Some(h.saturating_sub(ReplayWindow::WIDTH));
                self.stragglers = 0;
                self.last_straggler = None;
                new_session = true;
            }
            Some(_) => {}
            None => new_session = true,
        }
        if let Some(floor) = self.old_floor {
            // The new session counts up from 0 with small gaps (loss); a straggler of the old
            // one jumps far ahead of it. (One within the window of the new count cannot be
            // told apart by its number: docs/SECURITY.md.)
            // But a live stream of them, with nothing of the new session in between, means
            // the "restart" was itself a late or replayed early datagram: follow the old
            // stream as a session of its own (the refusal must not lock the genuine stream
            // out). A burst of real stragglers is short, and the new session's own datagrams
            // interleave with it and reset the count.
            let highest = self.window.highest().unwrap_or(0);
            if highest >= floor {
                self.old_floor = None;
            } else if seq > highest + ReplayWindow::WIDTH {
                let follows = self.last_straggler.is_some_and(|l| seq > l && seq <= l + 4);
                self.stragglers = if follows { self.stragglers + 1 } else { 1 };
                self.last_straggler = Some(seq);
                if self.stragglers < MAX_STRAGGLERS {
                    return Err(Reject::Replay);
                }
                self.window.reset();
                self.in_force = None;
                self.old_floor = None;
                new_session = true;
            } else {
                self.stragglers = 0;
                self.last_straggler = None;
            }
        }
        if !new_session && (older || self.in_force.is_some_and(|last| seq < last)) {
            return self.window.check_and_update(seq).and(Err(Reject::Stale));
        }
        self.window.check_and_update(seq)?;
        self.in_force = Some(seq);
        if new_session {
            self.sessions += 1;
        }
        Ok(new_session)
    }

    /// Forget the peer (e.g. after a timeout): whatever comes next opens a new session, with
    /// no old range to guard (the sender may simply have been stalled).
    pub fn reset(&mut self) {
        self.window.reset();
        self.in_force = None;
        self.old_floor = None;
    }

    /// Sessions opened so far.
    pub fn sessions(&self) -> u64 {
        self.sessions
    }
}

/// Sliding anti-replay window over one peer's sequence numbers, as in IPsec/DTLS.
///
/// It remembers the highest sequence number accepted and a 64-bit bitmap of the 64 numbers
/// below it (bit `i` set = `highest - 1 - i` was accepted). A number above the highest is
/// accepted and slides the window; one inside the window is accepted once; a duplicate, or
/// anything more than 64 below the highest, is [`Reject::Replay`]. So up to 64 datagrams of
/// reordering are tolerated while every datagram is accepted at most once.
///
/// Call it only after [`decode`](crate::core::protocol::decode) has verified the tag: otherwise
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
    fn in_order_duplicates_late_restart_and_stragglers() {
        let mut w = SessionWindow::new();
        assert_eq!(w.check(0, false), Ok(true));
        for s in 1..100 {
            assert_eq!(w.check(s, false), Ok(false));
        }
        assert_eq!(w.check(99, false), Err(Reject::Replay));
        assert_eq!(w.check(98, false), Err(Reject::Replay));
        assert_eq!(w.check(101, false), Ok(false));
        assert_eq!(w.check(100, false), Err(Reject::Stale), "older than the one in force");
        assert_eq!(w.check(100, false), Err(Reject::Replay), "and a second copy is a replay");
        assert_eq!(w.check(102, true), Err(Reject::Stale), "older by the caller's clock");
        // The sender starts over.
        assert_eq!(w.check(0, false), Ok(true));
        assert_eq!(w.sessions(), 2);
        assert_eq!(w.check(95, false), Err(Reject::Replay), "a straggler of the old session");
        for s in 1..200 {
            assert_eq!(w.check(s, false), Ok(false), "the new session climbs through {s}");
        }
        w.reset();
        assert_eq!(w.check(5000, false), Ok(true), "after a reset anything opens a session");
        assert_eq!(w.sessions(), 3);
        // A late copy of an early datagram poses as a restart; the live stream goes on and,
        // after MAX_STRAGGLERS refusals, is followed again.
        for s in 5001..5100 {
            w.check(s, false).unwrap();
        }
        assert_eq!(w.check(3, false), Ok(true));
        for s in 5100..5107 {
            assert_eq!(w.check(s, false), Err(Reject::Replay));
        }
        assert_eq!(w.check(5107, false), Ok(true));
        assert_eq!(w.check(5108, false), Ok(false));
    }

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
