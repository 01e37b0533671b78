//! The recorder's real-time side: a preallocated wait-free queue (rtrb) of fixed-size
//! events from the loop to the writer. A push never allocates, locks or makes a system call;
//! a full queue loses the event and counts it. Each event gets a sequence number, so the
//! writer sees a loss as a gap and records it (`Record::Lost`): a replay knows where it cannot
//! be exact.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use crate::core::recording::{EventKind, RecEvent};

/// The real-time side of the recorder: a wait-free push that never blocks.
#[derive(Debug)]
pub struct RecorderTx {
    tx: rtrb::Producer<RecEvent>,
    next_seq: u64,
    lost: u64,
    /// `next_seq`, published for the writer: losses at the very end leave no gap before a
    /// later event, so the writer compares its count with this one when it closes.
    pushed: Arc<AtomicU64>,
    /// Events the writer took from the queue but could not write (a full disk), published by
    /// it: with `lost`, every event that is in no file.
    dropped: Arc<AtomicU64>,
}

/// The writer's end of the queue.
#[derive(Debug)]
pub struct RecorderRx {
    rx: rtrb::Consumer<RecEvent>,
    pushed: Arc<AtomicU64>,
    dropped: Arc<AtomicU64>,
}

impl RecorderTx {
    /// Push `ev` (numbered here); a full queue loses it and counts it.
    #[inline]
    pub fn push(&mut self, mut ev: RecEvent) {
        ev.seq = self.next_seq;
        self.next_seq += 1;
        if self.tx.push(ev).is_err() {
            self.lost += 1;
        }
        self.pushed.store(self.next_seq, Ordering::Release);
    }

    /// Record a datagram handed to the core at `now_ns` in `tick`.
    #[inline]
    pub fn datagram(&mut self, tick: u64, now_ns: u64, src: SocketAddr, bytes: &[u8]) {
        let mut ev = RecEvent::new(EventKind::Datagram, tick);
        ev.now_ns = now_ns;
        ev.src = src;
        ev.set_bytes(bytes);
        self.push(ev);
    }

    /// Events in no file: lost to a full queue, or taken by the writer and not written (the
    /// figure of the writer's report, `events_lost`, once it has seen them all).
    pub fn lost(&self) -> u64 {
        self.lost + self.dropped.load(Ordering::Relaxed)
    }
}

impl RecorderRx {
    /// Events waiting.
    pub fn len(&self) -> usize {
        self.rx.slots()
    }

    /// No event waiting.
    pub fn is_empty(&self) -> bool {
        self.rx.is_empty()
    }

    /// The oldest event waiting.
    pub fn pop(&mut self) -> Option<RecEvent> {
        self.rx.pop().ok()
    }

    /// Events pushed so far, lost ones included.
    pub(super) fn pushed(&self) -> u64 {
        self.pushed.load(Ordering::Acquire)
    }

    /// `n` events taken and not written.
    pub(super) fn count_dropped(&self, n: u64) {
        self.dropped.fetch_add(n, Ordering::Relaxed);
    }
}

/// A queue of `capacity` events: the real-time end and the writer's.
pub fn queue(capacity: usize) -> (RecorderTx, RecorderRx) {
    let (tx, rx) = rtrb::RingBuffer::new(capacity);
    let pushed = Arc::new(AtomicU64::new(0));
    let dropped = Arc::new(AtomicU64::new(0));
    (
        RecorderTx { tx, next_seq: 0, lost: 0, pushed: pushed.clone(), dropped: dropped.clone() },
        RecorderRx { rx, pushed, dropped },
    )
}
