//! The one clock seam of the real-time loop: the [`Clock`] trait, the OS's clock, the virtual
//! clock of the in-process tests, and the fault wrappers ([`Faulty`], [`FaultySocket`]) that
//! apply every injected stall and delay, as `core::faults::TimingFaults` decides them, to
//! either clock.
//!
//! The loop (`controller::rt_loop`) sees only [`Clock`] and `net::Datagrams`; a real-process
//! test's hooks (`core::faults::TestHooks`, read by `main`) and an in-process test's script
//! become the same wrappers around the OS's or the virtual clock.

use std::cell::Cell;
use std::net::SocketAddr;
use std::rc::Rc;

use crate::core::faults::TimingFaults;
use crate::core::time::{MonoNs, UnixNs};
use crate::runtime::net::Datagrams;
use crate::runtime::os;

/// The clocks and the sleep of the real-time loop, behind one small type so that a test can
/// hand the loop a virtual clock instead: the loop's deadline accounting then runs on exact,
/// scripted times. Every method is called on the per-tick path: an implementation must not
/// allocate, lock or log.
pub trait Clock {
    /// Now on the monotonic clock of all deadlines.
    fn monotonic(&self) -> MonoNs;
    /// Now on the wall clock (Unix epoch): for send stamps only.
    fn unix(&self) -> UnixNs;
    /// Sleep until monotonic `deadline`, waking `spin_ns` early and busy-waiting the rest;
    /// false when the early wakeup came at or after the deadline (see
    /// [`os::sleep_until_ns_spinning`]).
    fn sleep_until(&mut self, deadline: MonoNs, spin_ns: u64) -> bool;
    /// CPU time the loop's thread has used, ns (read for snapshots, not every tick).
    fn thread_cpu_ns(&self) -> u64;
}

/// The OS's clocks: `CLOCK_MONOTONIC`, `CLOCK_REALTIME`, `clock_nanosleep` and
/// `CLOCK_THREAD_CPUTIME_ID` of the calling thread.
#[derive(Debug, Clone, Copy, Default)]
pub struct OsClock;

impl Clock for OsClock {
    fn monotonic(&self) -> MonoNs {
        MonoNs(os::monotonic_now_ns())
    }
    fn unix(&self) -> UnixNs {
        UnixNs(os::realtime_now_unix_ns())
    }
    fn sleep_until(&mut self, deadline: MonoNs, spin_ns: u64) -> bool {
        os::sleep_until_ns_spinning(deadline.0, spin_ns)
    }
    fn thread_cpu_ns(&self) -> u64 {
        os::thread_cpu_time_ns()
    }
}

/// The virtual wall clock (Unix ns) at virtual monotonic 0: late 2023, so stamps look like
/// real ones. The one offset between the two virtual clocks, of [`VirtualClock`] and of the
/// closed loop (`closed_loop::UNIX_OFFSET_NS`).
pub const VIRTUAL_UNIX_OFFSET_NS: u64 = 1_700_000_000_000_000_000;

/// A virtual clock: monotonic time from a cell it shares with a virtual socket
/// (`controller::virtual_rt::VirtualSocket`, built with it by `VirtualClock::with_socket`),
/// Unix time at [`VIRTUAL_UNIX_OFFSET_NS`] from it. A sleep moves the time; the other
/// readings do not (a tick computes in no time unless a fault wrapper says otherwise).
#[derive(Debug, Clone)]
pub struct VirtualClock {
    pub(crate) now: Rc<Cell<u64>>,
}

impl VirtualClock {
    /// A clock at monotonic `start_ns` sharing its time with no socket.
    pub fn at(start_ns: u64) -> VirtualClock {
        VirtualClock { now: Rc::new(Cell::new(start_ns)) }
    }

    /// Unix time at monotonic `mono_ns` on this clock.
    pub fn unix_at(&self, mono_ns: u64) -> u64 {
        VIRTUAL_UNIX_OFFSET_NS + mono_ns
    }
}

impl Clock for VirtualClock {
    fn monotonic(&self) -> MonoNs {
        MonoNs(self.now.get())
    }
    fn unix(&self) -> UnixNs {
        UnixNs(self.unix_at(self.now.get()))
    }
    fn sleep_until(&mut self, deadline: MonoNs, _spin_ns: u64) -> bool {
        self.now.set(self.now.get().max(deadline.0));
        true
    }
    fn thread_cpu_ns(&self) -> u64 {
        // Busy whenever awake, and only then: the loop's time, which is all a test can know.
        self.now.get()
    }
}

/// A clock whose wakeups the stalls of `faults` hold: a wakeup inside a stall comes at its
/// end. The faults' times count from the first deadline slept to (tick 0's start).
#[derive(Debug, Clone)]
pub struct Faulty<C: Clock> {
    inner: C,
    faults: TimingFaults,
    origin_ns: Option<u64>,
}

impl<C: Clock> Faulty<C> {
    /// `inner` with the stalls of `faults`.
    pub fn new(inner: C, faults: TimingFaults) -> Self {
        Faulty { inner, faults, origin_ns: None }
    }
}

impl<C: Clock> Clock for Faulty<C> {
    fn monotonic(&self) -> MonoNs {
        self.inner.monotonic()
    }
    fn unix(&self) -> UnixNs {
        self.inner.unix()
    }
    fn sleep_until(&mut self, deadline: MonoNs, spin_ns: u64) -> bool {
        let on_time = self.inner.sleep_until(deadline, spin_ns);
        let origin = *self.origin_ns.get_or_insert(deadline.0);
        let woke = self.inner.monotonic().0.saturating_sub(origin);
        let wake = self.faults.wake_ns(woke);
        if wake > woke {
            self.inner.sleep_until(MonoNs(origin.saturating_add(wake)), 0);
        }
        on_time
    }
    fn thread_cpu_ns(&self) -> u64 {
        self.inner.thread_cpu_ns()
    }
}

/// A socket whose sends the delays of `faults` hold up, on `clock`: send `k` (tick `k`'s
/// command) leaves after that tick's delay.
#[derive(Debug)]
pub struct FaultySocket<S: Datagrams, C: Clock> {
    /// The socket.
    pub inner: S,
    clock: C,
    faults: TimingFaults,
    sends: u64,
}

impl<S: Datagrams, C: Clock> FaultySocket<S, C> {
    /// `inner` with the delays of `faults`, waited out on `clock` (the loop's own, or one
    /// sharing its time).
    pub fn new(inner: S, clock: C, faults: TimingFaults) -> Self {
        FaultySocket { inner, clock, faults, sends: 0 }
    }
}

impl<S: Datagrams, C: Clock> std::ops::Deref for FaultySocket<S, C> {
    type Target = S;
    fn deref(&self) -> &S {
        &self.inner
    }
}

impl<S: Datagrams, C: Clock> std::ops::DerefMut for FaultySocket<S, C> {
    fn deref_mut(&mut self) -> &mut S {
        &mut self.inner
    }
}

impl<S: Datagrams, C: Clock> Datagrams for FaultySocket<S, C> {
    fn recv_from(&mut self, buf: &mut [u8]) -> std::io::Result<(usize, SocketAddr)> {
        self.inner.recv_from(buf)
    }
    fn wait_readable_until(&mut self, deadline: MonoNs) -> bool {
        self.inner.wait_readable_until(deadline)
    }
    fn send_to(&mut self, buf: &[u8], to: SocketAddr) -> std::io::Result<usize> {
        let delay = self.faults.delay_ns(self.sends);
        if delay > 0 {
            let until = self.clock.monotonic().0.saturating_add(delay);
            self.clock.sleep_until(MonoNs(until), 0);
        }
        self.sends += 1;
        self.inner.send_to(buf, to)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::faults::{ExecDelay, Stall};

    #[test]
    fn a_faulty_clock_holds_a_wakeup_in_a_stall_counted_from_its_first_deadline() {
        let stalls = vec![Stall { from_ns: 100, until_ns: 150 }];
        let mut c = Faulty::new(VirtualClock::at(0), TimingFaults { stalls, delays: vec![] });
        c.sleep_until(MonoNs(10), 0);
        c.sleep_until(MonoNs(60), 0);
        assert_eq!(c.monotonic(), MonoNs(60));
        // 100 after the first deadline: held until 150 after it.
        c.sleep_until(MonoNs(110), 0);
        assert_eq!(c.monotonic(), MonoNs(160));
        c.sleep_until(MonoNs(170), 0);
        assert_eq!(c.monotonic(), MonoNs(170));
    }

    #[test]
    fn a_faulty_socket_delays_the_sends_its_faults_name_on_the_shared_clock() {
        let (clock, socket) = VirtualClock::with_socket(0);
        let delays =
            vec![ExecDelay { first_tick: 0, last_tick: u64::MAX, every_n: 2, delay_ns: 7 }];
        let mut s =
            FaultySocket::new(socket, clock.clone(), TimingFaults { stalls: vec![], delays });
        let to: SocketAddr = ([127, 0, 0, 1], 1).into();
        for _ in 0..3 {
            s.send_to(&[1], to).unwrap();
        }
        let at: Vec<u64> = s.sent().iter().map(|d| d.at_ns).collect();
        assert_eq!(at, vec![7, 7, 14]);
        assert_eq!(clock.monotonic(), MonoNs(14));
    }
}
