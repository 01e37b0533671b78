//! A virtual socket for [`RtLoop`](super::rt_loop::RtLoop), sharing its time with the
//! [`VirtualClock`] (`runtime::clock`): the daemon's own loop code on scripted time, so its
//! deadline accounting, phase alignment and per-tick allocations are tested exactly, on the
//! test's thread, in no wall time. A sleep or a wait moves the shared time, the other readings
//! do not. Timing faults come from the same wrappers the daemon's hooks use
//! (`runtime::clock::{Faulty, FaultySocket}`).

use std::cell::Cell;
use std::collections::VecDeque;
use std::io;
use std::net::SocketAddr;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::core::operator::OperatorCommand;
use crate::core::protocol::MAX_DATAGRAM;
use crate::core::time::MonoNs;
pub use crate::runtime::clock::VirtualClock;
use crate::runtime::net::Datagrams;

impl VirtualClock {
    /// A clock at monotonic `start_ns`, and the socket that shares its time, sending to nobody
    /// yet.
    pub fn with_socket(start_ns: u64) -> (VirtualClock, VirtualSocket) {
        let clock = VirtualClock::at(start_ns);
        let socket = VirtualSocket {
            now: clock.now.clone(),
            inbox: VecDeque::new(),
            sent: Vec::new(),
            sends: 0,
            stop_after: None,
            operator: None,
        };
        (clock, socket)
    }
}

/// A datagram on its way to the loop.
#[derive(Debug, Clone, Copy)]
struct Arrival {
    at_ns: u64,
    from: SocketAddr,
    len: usize,
    bytes: [u8; MAX_DATAGRAM],
}

/// A datagram the loop sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sent {
    /// When it left (virtual monotonic), ns.
    pub at_ns: u64,
    /// Where to.
    pub to: SocketAddr,
    /// Its length.
    pub len: usize,
    /// Its bytes (the first `len`).
    pub bytes: [u8; MAX_DATAGRAM],
}

/// A virtual socket: datagrams delivered at scripted times, sends recorded.
#[derive(Debug)]
pub struct VirtualSocket {
    now: Rc<Cell<u64>>,
    inbox: VecDeque<Arrival>,
    sent: Vec<Sent>,
    sends: u64,
    stop_after: Option<(u64, Arc<AtomicBool>)>,
    /// The control socket of a test: commands handed to the loop's queue once the time
    /// reaches theirs (looked at on each receive, so the loop applies one at the next tick).
    operator: Option<OperatorScript>,
}

/// The loop's operator queue and the commands still to hand it, by time (ns).
type OperatorScript = (rtrb::Producer<OperatorCommand>, VecDeque<(u64, OperatorCommand)>);

impl VirtualSocket {
    /// Deliver `bytes` from `from` at `at_ns` (the arrivals must come in time order).
    pub fn deliver(&mut self, at_ns: u64, from: SocketAddr, bytes: &[u8]) {
        assert!(self.inbox.back().is_none_or(|a| a.at_ns <= at_ns), "arrivals out of order");
        let mut a = Arrival { at_ns, from, len: bytes.len(), bytes: [0; MAX_DATAGRAM] };
        a.bytes[..bytes.len()].copy_from_slice(bytes);
        self.inbox.push_back(a);
    }

    /// The scripted plant of the loop's tests and benches: `n` samples from `from`, one per
    /// 1 ms, 300 µs after each start (seq k at plant time 0.1·k s, 460–466 K), stamped with
    /// `clock`'s Unix time and tagged with `key`.
    pub fn deliver_sample_stream(
        &mut self,
        clock: &VirtualClock,
        from: SocketAddr,
        key: Option<&crate::core::protocol::Key>,
        n: u64,
    ) {
        let mut buf = [0u8; MAX_DATAGRAM];
        for k in 0..n {
            let at = k * 1_000_000 + 300_000;
            let s = crate::core::protocol::Sample {
                seq: k,
                plant_time_s: k as f64 * 0.1,
                temperature_k: 460.0 + (k % 7) as f64,
                sent_unix_ns: clock.unix_at(at),
            };
            let len = crate::core::protocol::encode_sample(&s, key, &mut buf);
            self.deliver(at, from, &buf[..len]);
        }
    }

    /// Set `stop` once `n` datagrams are sent (the loop then runs `n` ticks), and keep room
    /// for all of them, so that recording them allocates nothing.
    pub fn stop_after(&mut self, n: u64, stop: Arc<AtomicBool>) {
        self.sent.reserve(n as usize + 1);
        self.stop_after = Some((n, stop));
    }

    /// Hand `cmds` ((time ns, command), in time order) to the loop's operator queue `tx` at
    /// their times, as a client of the control socket would.
    pub fn script_operator(
        &mut self,
        tx: rtrb::Producer<OperatorCommand>,
        cmds: impl IntoIterator<Item = (u64, OperatorCommand)>,
    ) {
        self.operator = Some((tx, cmds.into_iter().collect()));
    }

    /// The datagrams sent so far.
    pub fn sent(&self) -> &[Sent] {
        &self.sent
    }

    /// Datagrams not yet received.
    pub fn pending(&self) -> usize {
        self.inbox.len()
    }
}

impl Datagrams for VirtualSocket {
    fn recv_from(&mut self, buf: &mut [u8]) -> io::Result<(usize, SocketAddr)> {
        if let Some((tx, cmds)) = self.operator.as_mut() {
            // A full queue keeps the rest for a later receive, as a client would retry.
            while let Some(&(at, c)) = cmds.front() {
                if at > self.now.get() || tx.push(c).is_err() {
                    break;
                }
                cmds.pop_front();
            }
        }
        match self.inbox.front() {
            Some(a) if a.at_ns <= self.now.get() => {
                let a = self.inbox.pop_front().expect("a front");
                let n = a.len.min(buf.len());
                buf[..n].copy_from_slice(&a.bytes[..n]);
                Ok((n, a.from))
            }
            _ => Err(io::ErrorKind::WouldBlock.into()),
        }
    }

    fn wait_readable_until(&mut self, MonoNs(deadline_ns): MonoNs) -> bool {
        let now = self.now.get();
        match self.inbox.front() {
            Some(a) if a.at_ns <= deadline_ns => {
                self.now.set(now.max(a.at_ns));
                true
            }
            _ => {
                self.now.set(now.max(deadline_ns));
                false
            }
        }
    }

    fn send_to(&mut self, buf: &[u8], to: SocketAddr) -> io::Result<usize> {
        let mut s = Sent { at_ns: self.now.get(), to, len: buf.len(), bytes: [0; MAX_DATAGRAM] };
        s.bytes[..buf.len()].copy_from_slice(buf);
        self.sent.push(s);
        self.sends += 1;
        if let Some((n, stop)) = &self.stop_after {
            if self.sends >= *n {
                stop.store(true, Ordering::Relaxed);
            }
        }
        Ok(buf.len())
    }
}
