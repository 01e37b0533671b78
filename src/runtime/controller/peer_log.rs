//! The rate of the journal lines a peer can drive (issue 32): a plant that flips its mode,
//! sends read-backs that are refused, or feeds the filter steps it refuses would otherwise
//! write a line per sample (3,000 "filter step refused" warnings in 12 s were seen), and the
//! alarm lines an operator needs would be lost among them. Each kind of line gets a token
//! bucket: [`BURST`] lines at once, then one per [`REFILL_NS`]; what is held back is counted,
//! said in the next line of its kind ("… and 2,998 more since …") and, if no line of its kind
//! comes, in a summary at most [`REFILL_NS`] after the first held back. Alarm lines are not
//! limited (each is one change of an alarm's state, and there are a few alarms).
//!
//! On the tokio side, from the counters the real-time thread hands over in its snapshots
//! (the real-time thread never logs); every time is an argument, so this is tested without a
//! clock.

/// A kind of line a peer drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerLine {
    /// The plant's reported mode changed (protocol version 2).
    PlantMode,
    /// A read-back was refused (non-finite, negative, outside the bounds of U).
    ReadbackRefused,
    /// The read-back began to disagree with the commands; the other hypothesis took over.
    Readback,
    /// The filter refused a step and restarted.
    FilterRestart,
}

impl PeerLine {
    /// Every kind.
    pub const ALL: [PeerLine; 4] = [
        PeerLine::PlantMode,
        PeerLine::ReadbackRefused,
        PeerLine::Readback,
        PeerLine::FilterRestart,
    ];

    /// What is held back, in words ("3 more {what}").
    pub fn what(self) -> &'static str {
        match self {
            PeerLine::PlantMode => "changes of the plant's mode",
            PeerLine::ReadbackRefused => "refused read-backs",
            PeerLine::Readback => "read-back events",
            PeerLine::FilterRestart => "refused filter steps",
        }
    }

    /// Its name in the journal (`SUPPRESSED_KIND=`).
    pub fn as_str(self) -> &'static str {
        match self {
            PeerLine::PlantMode => "plant_mode",
            PeerLine::ReadbackRefused => "readback_refused",
            PeerLine::Readback => "readback",
            PeerLine::FilterRestart => "filter_restart",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Lines of one kind at once.
pub const BURST: u32 = 5;
/// Then one line of that kind per this much monotonic time, ns (10 s).
pub const REFILL_NS: u64 = 10_000_000_000;

/// One kind's bucket.
#[derive(Debug, Clone, Copy, Default)]
struct Bucket {
    /// Lines that may go out now (up to [`BURST`]).
    tokens: u32,
    /// When the next token comes.
    refill_at_ns: u64,
    /// Events held back since the last line of this kind (or summary).
    held: u64,
    /// When the first of them was held back.
    held_since_ns: u64,
    /// Events held back so far in all.
    held_total: u64,
}

/// What to do with a line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admit {
    /// Write it; `held` events of its kind were held back since the last one, the first at
    /// `since_ns` (0 held: none).
    Write {
        /// Held back since the last line of this kind.
        held: u64,
        /// When the first of them was.
        since_ns: u64,
    },
    /// Hold it back (counted).
    Hold,
}

/// The buckets of every kind.
#[derive(Debug, Clone)]
pub struct PeerLog {
    buckets: [Bucket; PeerLine::ALL.len()],
}

impl Default for PeerLog {
    fn default() -> Self {
        PeerLog::new()
    }
}

impl PeerLog {
    /// Full buckets.
    pub fn new() -> Self {
        PeerLog { buckets: [Bucket { tokens: BURST, ..Bucket::default() }; PeerLine::ALL.len()] }
    }

    fn refill(b: &mut Bucket, now_ns: u64) {
        while b.tokens < BURST && now_ns >= b.refill_at_ns {
            b.tokens += 1;
            b.refill_at_ns = b.refill_at_ns.saturating_add(REFILL_NS);
        }
        if b.tokens == BURST {
            b.refill_at_ns = now_ns.saturating_add(REFILL_NS);
        }
    }

    /// `events` new events of `kind` at `now_ns` (one line would say them all).
    pub fn admit(&mut self, kind: PeerLine, events: u64, now_ns: u64) -> Admit {
        let b = &mut self.buckets[kind.index()];
        Self::refill(b, now_ns);
        if b.tokens > 0 {
            b.tokens -= 1;
            if b.tokens == BURST - 1 {
                b.refill_at_ns = now_ns.saturating_add(REFILL_NS);
            }
            let (held, since_ns) = (b.held, b.held_since_ns);
            b.held = 0;
            return Admit::Write { held, since_ns };
        }
        if b.held == 0 {
            b.held_since_ns = now_ns;
        }
        b.held = b.held.saturating_add(events);
        b.held_total = b.held_total.saturating_add(events);
        Admit::Hold
    }

    /// The kinds whose held-back events are due to be said in a summary at `now_ns` (held for
    /// [`REFILL_NS`] with no line of their kind since): (kind, held, since); said, they are
    /// cleared.
    pub fn due(&mut self, now_ns: u64) -> impl Iterator<Item = (PeerLine, u64, u64)> + use<> {
        let mut out = [None; PeerLine::ALL.len()];
        for (i, b) in self.buckets.iter_mut().enumerate() {
            if b.held > 0 && now_ns.saturating_sub(b.held_since_ns) >= REFILL_NS {
                out[i] = Some((PeerLine::ALL[i], b.held, b.held_since_ns));
                b.held = 0;
            }
        }
        out.into_iter().flatten()
    }

    /// Every kind's held-back events, due or not (the daemon stops: nothing held is left
    /// unsaid); cleared.
    pub fn flush(&mut self) -> impl Iterator<Item = (PeerLine, u64, u64)> + use<> {
        self.due(u64::MAX)
    }

    /// Events of `kind` held back so far in all.
    pub fn held_total(&self, kind: PeerLine) -> u64 {
        self.buckets[kind.index()].held_total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    /// A flood of 3,000 events in 12 s (one per 4 ms): five lines at once, then one per 10 s,
    /// each saying how many were held back; nothing is lost from the count.
    #[test]
    fn a_flood_gets_a_burst_then_a_line_per_refill_with_what_was_held() {
        let mut log = PeerLog::new();
        let mut written = Vec::new();
        let mut held_said = 0;
        for k in 0..3000u64 {
            let now = k * 4_000_000;
            if let Admit::Write { held, .. } = log.admit(PeerLine::FilterRestart, 1, now) {
                written.push(now);
                held_said += held;
            }
        }
        assert_eq!(written.len(), 6, "{written:?}");
        assert_eq!(&written[..5], &[0, 4_000_000, 8_000_000, 12_000_000, 16_000_000]);
        assert_eq!(written[5], 10 * S, "the refill after the first line");
        // The rest wait for their summary, due 10 s after the first held back.
        assert!(log.due(12 * S).next().is_none());
        let d: Vec<_> = log.due(30 * S).collect();
        assert_eq!(d.len(), 1);
        assert_eq!(held_said + d[0].1, 3000 - 6);
        assert_eq!(log.held_total(PeerLine::FilterRestart), 3000 - 6);
        assert!(log.due(40 * S).next().is_none(), "said once");
        // 28 s of quiet gave the bucket tokens back (one per 10 s): lines again, none held.
        let again = log.admit(PeerLine::FilterRestart, 1, 40 * S);
        assert!(matches!(again, Admit::Write { held: 0, .. }), "{again:?}");
        // Until they are spent; what is held back then is said at the stop.
        while log.admit(PeerLine::FilterRestart, 1, 40 * S) != Admit::Hold {}
        assert_eq!(log.admit(PeerLine::FilterRestart, 6, 40 * S), Admit::Hold);
        assert_eq!(log.flush().collect::<Vec<_>>(), [(PeerLine::FilterRestart, 7, 40 * S)]);
        // The kinds are apart: another kind still has its burst.
        assert!(matches!(log.admit(PeerLine::PlantMode, 1, 12 * S), Admit::Write { held: 0, .. }));
    }

    #[test]
    fn a_quiet_kind_refills_its_burst() {
        let mut log = PeerLog::new();
        for k in 0..5 {
            assert!(matches!(log.admit(PeerLine::PlantMode, 1, k), Admit::Write { .. }));
        }
        assert_eq!(log.admit(PeerLine::PlantMode, 4, 5), Admit::Hold);
        // 50 s later the bucket is full again; the first line says the 4 held.
        assert_eq!(
            log.admit(PeerLine::PlantMode, 1, 50 * S),
            Admit::Write { held: 4, since_ns: 5 }
        );
        for k in 1..5 {
            assert!(matches!(log.admit(PeerLine::PlantMode, 1, 50 * S + k), Admit::Write { .. }));
        }
        assert_eq!(log.admit(PeerLine::PlantMode, 1, 50 * S + 9), Admit::Hold);
    }
}
