//! The receiver's sequence policy of docs/PROTOCOL.md ("Sequence numbers and sessions"), one
//! home for both directions: the controller applies it to samples, the plant to commands.
//!
//! On top of the anti-replay window: a sender that starts over (a small sequence number after
//! a large one) opens a new session; a straggler of the old session, far ahead of the new
//! count, is refused until the new session reaches the old range; and a datagram older than
//! the one in force is `Stale` (recorded, so a second copy is a `Replay`).
//!
//! Session starts are anchored (issue 22, docs/SECURITY.md): every datagram carries a value
//! under its tag that only grows while the sender lives (a sample's `sent_unix_ns`; a
//! command's `reply_to`, the plant's own count). A datagram that would open a new session must
//! carry one later than the newest accepted so far, so a captured session start, replayed, is
//! refused (`OldSession`) instead of restarting the receiver's state.

use crate::core::protocol::{Reject, ReplayWindow};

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
    /// The newest anchor stamp accepted, over all sessions (kept across [`Self::reset`]).
    newest_stamp: Option<u64>,
    /// The stamp of the datagram that opened the session in force.
    session_stamp: Option<u64>,
    /// The highest sequence number accepted, over all sessions.
    seq_max: Option<u64>,
    /// While the session's highest is below this (the earlier sessions' highest + the window),
    /// a datagram of theirs may still fall in the window: one stamped before the session's
    /// start is refused as theirs.
    guard_below: Option<u64>,
}

impl SessionWindow {
    /// A window that has seen nothing: the first datagram opens the first session.
    pub fn new() -> Self {
        SessionWindow::default()
    }

    /// Check `seq`. `older` says the caller knows by other means (its time stamp) that the
    /// datagram is older than the one in force. `stamp` is its anchor (see the module's doc;
    /// None: it carries none that means anything to this receiver). Ok(true): it opens a new
    /// session. A datagram that would open one with a stamp not after the newest accepted is
    /// [`Reject::OldSession`] and changes nothing; the very first session needs no anchor. So
    /// is, until the session's count has passed the earlier sessions' range, one stamped
    /// before the session started (a datagram of an earlier session whose number falls in
    /// this one's window).
    pub fn check(&mut self, seq: u64, older: bool, stamp: Option<u64>) -> Result<bool, Reject> {
        let mut next = *self;
        let r = next.check_seq(seq, older);
        let opens = r == Ok(true);
        if opens {
            if let Some(newest) = self.newest_stamp
                && stamp.is_none_or(|s| s <= newest)
            {
                return Err(Reject::OldSession);
            }
        } else if let (Some(first), Some(below), Some(s)) =
            (self.session_stamp, self.guard_below, stamp)
            && s < first
            && self.window.highest().is_some_and(|h| h < below)
        {
            return Err(Reject::OldSession);
        }
        *self = next;
        if opens {
            self.session_stamp = stamp;
            self.guard_below = self.seq_max.map(|m| m.saturating_add(ReplayWindow::WIDTH));
        }
        if r.is_ok() {
            self.newest_stamp = self.newest_stamp.max(stamp);
            self.seq_max = self.seq_max.max(Some(seq));
        }
        r
    }

    fn check_seq(&mut self, seq: u64, older: bool) -> Result<bool, Reject> {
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
    /// no old range to guard (the sender may simply have been stalled). The anchor stays: the
    /// next session too must start after everything accepted so far.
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_order_duplicates_late_restart_and_stragglers() {
        let mut w = SessionWindow::new();
        assert_eq!(w.check_seq(0, false), Ok(true));
        for s in 1..100 {
            assert_eq!(w.check_seq(s, false), Ok(false));
        }
        assert_eq!(w.check_seq(99, false), Err(Reject::Replay));
        assert_eq!(w.check_seq(98, false), Err(Reject::Replay));
        assert_eq!(w.check_seq(101, false), Ok(false));
        assert_eq!(w.check_seq(100, false), Err(Reject::Stale), "older than the one in force");
        assert_eq!(w.check_seq(100, false), Err(Reject::Replay), "and a second copy is a replay");
        assert_eq!(w.check_seq(102, true), Err(Reject::Stale), "older by the caller's clock");
        // The sender starts over.
        assert_eq!(w.check_seq(0, false), Ok(true));
        assert_eq!(w.sessions(), 2);
        assert_eq!(w.check_seq(95, false), Err(Reject::Replay), "a straggler of the old session");
        for s in 1..200 {
            assert_eq!(w.check_seq(s, false), Ok(false), "the new session climbs through {s}");
        }
        w.reset();
        assert_eq!(w.check_seq(5000, false), Ok(true), "after a reset anything opens a session");
        assert_eq!(w.sessions(), 3);
        // A late copy of an early datagram poses as a restart; the live stream goes on and,
        // after MAX_STRAGGLERS refusals, is followed again.
        for s in 5001..5100 {
            w.check_seq(s, false).unwrap();
        }
        assert_eq!(w.check_seq(3, false), Ok(true));
        for s in 5100..5107 {
            assert_eq!(w.check_seq(s, false), Err(Reject::Replay));
        }
        assert_eq!(w.check_seq(5107, false), Ok(true));
        assert_eq!(w.check_seq(5108, false), Ok(false));
    }
    /// Issue 22, point 2: a session start is anchored. One whose stamp is not after the newest
    /// accepted is refused and leaves everything as it was; a later one opens the session;
    /// the anchor outlives a reset (the plant's command timeout).
    #[test]
    fn a_session_start_older_than_the_newest_accepted_is_refused() {
        let mut w = SessionWindow::new();
        assert_eq!(w.check(3, false, Some(100)), Ok(true), "the first session needs no anchor");
        for s in 4..100 {
            assert_eq!(w.check(s, false, Some(100 + s)), Ok(false));
        }
        let before = w;
        assert_eq!(w.check(3, false, Some(100)), Err(Reject::OldSession), "the first, replayed");
        assert_eq!(w.check(0, false, Some(199)), Err(Reject::OldSession), "equal to the newest");
        assert_eq!(w.check(0, false, None), Err(Reject::OldSession), "no anchor at all");
        assert_eq!(w, before, "a refused start changes nothing");
        assert_eq!(w.check(100, false, Some(200)), Ok(false), "the live stream goes on");
        assert_eq!(w.check(0, false, Some(300)), Ok(true), "a genuine restart");
        assert_eq!(w.sessions(), 2);
        w.reset();
        assert_eq!(w.check(50, false, Some(250)), Err(Reject::OldSession), "kept across a reset");
        assert_eq!(w.check(50, false, Some(301)), Ok(true));
        // Within the session, a datagram of an earlier one that falls in its window: refused
        // by its stamp, and its number left free for the session's own.
        assert_eq!(w.check(52, false, Some(120)), Err(Reject::OldSession));
        assert_eq!(w.check(52, false, Some(302)), Ok(false));
        // Once the count has passed the earlier range (+ the window), stamps are not checked
        // in a session: a clock stepped back within it does not lock its own stream out.
        for s in 53..170 {
            assert_eq!(w.check(s, false, Some(400 + s)), Ok(false));
        }
        assert_eq!(w.check(170, false, Some(7)), Ok(false));
    }
}
