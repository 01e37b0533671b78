//! The plant's tick, sans I/O: the sample schedule, the fault injector's releases, commands
//! in, the command timeout, the advance to each sample's plant time, the sample and its
//! encoding. Time comes in as arguments and datagrams go out through the caller's closure,
//! so the plant daemon (`runtime::plant::run`, on the OS's clock and a UDP socket) and the
//! in-memory closed loop (`runtime::closed_loop::Pair`, on its virtual clock and links) drive
//! the same code; each only moves bytes and reads its clock.
//!
//! The two drivers differ on purpose in two values this type takes, not in code:
//! - the [`PlantClock`] (how monotonic ns map to plant time between samples): the daemon's
//!   scaled wall clock, the pair's exact grid;
//! - the fault injector: the daemon's own (config `faults`, on the samples it sends); the pair
//!   has none here and injects on its uplink, where a fault and an outage hit the same
//!   datagram numbers.
//!
//! When a sample is stamped sent ([`PlantTick::mark_sent`]) is the driver's too: the daemon
//! reads its clock again after encoding, the pair sends at the sample's instant.

use std::net::SocketAddr;

use crate::core::faults::{Fate, FaultCounts, FaultQueue, Faults};
use crate::core::plant::{PlantCore, PlantMode};
use crate::core::protocol::{Key, MAX_DATAGRAM, Reject, Sample};

/// One datagram: a buffer of [`MAX_DATAGRAM`] bytes and its length (`Copy`, so the fault
/// injector and a link hold one without allocating).
#[derive(Debug, Clone, Copy)]
pub struct Datagram {
    pub(crate) len: usize,
    pub(crate) buf: [u8; MAX_DATAGRAM],
}

impl Datagram {
    /// An empty one, to encode into.
    pub fn empty() -> Datagram {
        Datagram { len: 0, buf: [0u8; MAX_DATAGRAM] }
    }

    /// Its bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }
}

/// The plant's sample grid: sample `k` is due at `start + k·period_ns` (monotonic) and made at
/// plant time `k·period_s`, exactly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleGrid {
    /// Plant time between samples, s.
    pub period_s: f64,
    /// Monotonic time between samples, ns (> 0).
    pub period_ns: u64,
    /// The last sample made is number `last_sample` (None: no end).
    pub last_sample: Option<u64>,
}

/// How monotonic time maps to plant time between the samples (a command's plant time).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlantClock {
    /// Wall seconds since the start times `scale` (plant seconds per wall second): the plant
    /// daemon, whose samples leave late by whatever its thread was late.
    Scaled {
        /// Plant seconds per wall second.
        scale: f64,
    },
    /// Exact on the sample grid, linear between its points: the closed loop, whose samples
    /// leave on the grid to the nanosecond.
    Grid,
}

/// A command the plant applied ([`PlantTick::handle_datagram`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    /// The round trip of the sample it answers, ns, if it is the first command answering it.
    pub round_trip_ns: Option<u64>,
    /// The plant followed no command before it (initial or fail-safe U until now).
    pub took_over: bool,
    /// The plant time it applies from, s.
    pub t_s: f64,
}

/// A sample the plant made ([`PlantTick::poll_sample`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Made {
    /// The sample (its datagram is in the caller's buffer).
    pub sample: Sample,
    /// Its plant time on the grid, s.
    pub t_s: f64,
    /// The command timeout went off just before it: the plant is at its fail-safe U.
    pub timed_out: bool,
    /// Made later than its slot by more than one period.
    pub late: bool,
}

/// The plant core on its sample grid, with its clock map and (optionally) its fault injector.
#[derive(Debug, Clone)]
pub struct PlantTick {
    core: PlantCore,
    /// Signs the samples.
    key: Option<Key>,
    start_ns: u64,
    grid: SampleGrid,
    clock: PlantClock,
    /// The next sample's number.
    next: u64,
    faults: Option<FaultQueue<Datagram>>,
    late: u64,
}

impl PlantTick {
    /// `core` on `grid` from monotonic `start_ns` (its sample 0), samples signed with `key`,
    /// plant time between samples by `clock`; `faults`: inject into the samples sent (None:
    /// send each as it is made).
    pub fn new(
        core: PlantCore,
        key: Option<Key>,
        start_ns: u64,
        grid: SampleGrid,
        clock: PlantClock,
        faults: Option<&Faults>,
    ) -> PlantTick {
        PlantTick {
            core,
            key,
            start_ns,
            grid,
            clock,
            next: 0,
            faults: faults.map(FaultQueue::new),
            late: 0,
        }
    }

    /// Plant time at monotonic `ns` (before the start: 0).
    pub fn plant_time_at(&self, ns: u64) -> f64 {
        let ns = ns.saturating_sub(self.start_ns);
        match self.clock {
            PlantClock::Scaled { scale } => ns as f64 * 1e-9 * scale,
            PlantClock::Grid => {
                let p = self.grid.period_ns;
                (ns / p) as f64 * self.grid.period_s
                    + (ns % p) as f64 * (self.grid.period_s / p as f64)
            }
        }
    }

    fn due(&self, k: u64) -> u64 {
        self.start_ns.saturating_add(k.saturating_mul(self.grid.period_ns))
    }

    /// When the next sample is due (None: the last one has been made).
    pub fn sample_due(&self) -> Option<u64> {
        let k = self.next;
        if self.grid.last_sample.is_some_and(|n| k > n) {
            return None;
        }
        Some(self.due(k))
    }

    /// When the last sample is due (None: no end).
    pub fn last_sample_due(&self) -> Option<u64> {
        self.grid.last_sample.map(|n| self.due(n))
    }

    /// When the plant has something to do next: the next sample, or a delayed datagram's
    /// release if that comes first.
    pub fn next_wakeup(&self) -> Option<u64> {
        let release = self.faults.as_ref().and_then(FaultQueue::next_due);
        match (self.sample_due(), release) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// A datagram from `src` received at monotonic `now_ns`: a command applies from its plant
    /// time on, which is capped at the next sample's (a command that came before the slot
    /// applies before the sample, however late the sample is made).
    pub fn handle_datagram(
        &mut self,
        buf: &[u8],
        src: SocketAddr,
        now_ns: u64,
    ) -> Result<Applied, Reject> {
        let t_s = self.plant_time_at(now_ns).min(self.next as f64 * self.grid.period_s);
        let was = self.core.mode();
        let round_trip_ns = self.core.handle_datagram(buf, src, now_ns, t_s)?;
        Ok(Applied { round_trip_ns, took_over: was != PlantMode::Commanded, t_s })
    }

    /// Send (through `out`) the delayed samples due by `now_ns`.
    pub fn poll_release(&mut self, now_ns: u64, mut out: impl FnMut(&[u8])) {
        if let Some(q) = &mut self.faults {
            q.release_due(now_ns, |d| out(d.bytes()));
        }
    }

    /// Make the next sample at monotonic `now_ns` (its send stamp `unix_ns`): the command
    /// timeout checked, the plant advanced to the sample's plant time, the sample encoded
    /// into `out`. Then the driver stamps it sent ([`PlantTick::mark_sent`]) and sends it
    /// ([`PlantTick::send_sample`], or its own link).
    pub fn poll_sample(&mut self, now_ns: u64, unix_ns: u64, out: &mut Datagram) -> Made {
        let k = self.next;
        let late = now_ns > self.due(k).saturating_add(self.grid.period_ns);
        self.late += u64::from(late);
        let t_s = k as f64 * self.grid.period_s;
        let timed_out = self.core.poll_timeout(now_ns, t_s.min(self.plant_time_at(now_ns)));
        self.core.advance_to(t_s);
        let sample = self.core.make_sample(now_ns, unix_ns);
        out.len = self.core.encode_sample(&sample, self.key.as_ref(), &mut out.buf);
        self.next += 1;
        Made { sample, t_s, timed_out, late }
    }

    /// Sample `seq` left at monotonic `sent_ns` (its round trip starts then).
    pub fn mark_sent(&mut self, seq: u64, sent_ns: u64) {
        self.core.mark_sent(seq, sent_ns);
    }

    /// Send the sample just made, `d`, at `now_ns` through the fault injector (`out` gets
    /// every datagram that goes out now); without one, `d` goes out as it is. Its fate.
    pub fn send_sample(&mut self, now_ns: u64, d: Datagram, mut out: impl FnMut(&[u8])) -> Fate {
        let k = self.next.saturating_sub(1);
        match &mut self.faults {
            Some(q) => q.offer(k, now_ns, d, |d| out(d.bytes())),
            None => {
                out(d.bytes());
                Fate::Sent { duplicated: false }
            }
        }
    }

    /// The plant core.
    pub fn core(&self) -> &PlantCore {
        &self.core
    }

    /// Monotonic ns of sample 0.
    pub fn start_ns(&self) -> u64 {
        self.start_ns
    }

    /// Samples made.
    pub fn samples(&self) -> u64 {
        self.next
    }

    /// Samples made later than their slot by more than one period.
    pub fn late_samples(&self) -> u64 {
        self.late
    }

    /// The fault injector's counts (zero without one).
    pub fn fault_counts(&self) -> FaultCounts {
        self.faults.as_ref().map(FaultQueue::counts).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::protocol::{Command, Mode, decode_frame, encode_command};

    const CTRL: ([u8; 4], u16) = ([127, 0, 0, 1], 7000);
    const GRID: SampleGrid =
        SampleGrid { period_s: 0.1, period_ns: 1_000_000, last_sample: Some(3) };

    fn tick(start_ns: u64, clock: PlantClock, faults: Option<&Faults>) -> PlantTick {
        // The plant core's own test plant: a 1 s command timeout, started at 0.
        PlantTick::new(crate::core::plant::tests::plant(), None, start_ns, GRID, clock, faults)
    }

    fn command(seq: u64, reply_to: u64, u: f64) -> Datagram {
        let mut d = Datagram::empty();
        let c = Command { seq, reply_to, u_cal_cm2_s_k: u, mode: Mode::Normal };
        d.len = encode_command(&c, None, &mut d.buf);
        d
    }

    #[test]
    fn the_two_clocks_map_monotonic_time_to_plant_time() {
        let grid = tick(1_000, PlantClock::Grid, None);
        assert_eq!(grid.plant_time_at(0), 0.0, "before the start");
        assert_eq!(grid.plant_time_at(1_000 + 3_000_000), 3.0 * 0.1, "exact on the grid");
        assert_eq!(grid.plant_time_at(1_000 + 500_000), 500_000.0 * (0.1 / 1e6));
        // ×100: 1 ms of wall time is 0.1 plant seconds.
        let scaled = tick(1_000, PlantClock::Scaled { scale: 100.0 }, None);
        assert_eq!(scaled.plant_time_at(1_000 + 3_000_000), 3_000_000.0 * 1e-9 * 100.0);
    }

    #[test]
    fn samples_follow_the_grid_to_the_last_and_a_late_one_is_counted() {
        let mut t = tick(0, PlantClock::Grid, None);
        let mut d = Datagram::empty();
        let mut made = Vec::new();
        while let Some(due) = t.sample_due() {
            // Sample 2 made 2.5 periods after its slot.
            let now = if due == 2_000_000 { 4_500_000 } else { due };
            made.push(t.poll_sample(now, 7, &mut d));
        }
        let seen: Vec<_> = made.iter().map(|m| (m.sample.seq, m.t_s, m.late)).collect();
        assert_eq!(
            seen,
            vec![(0, 0.0, false), (1, 0.1, false), (2, 0.2, true), (3, 3.0 * 0.1, false)]
        );
        assert_eq!((t.samples(), t.late_samples(), t.last_sample_due()), (4, 1, Some(3_000_000)));
        let f = decode_frame(d.bytes(), None).unwrap();
        assert!(matches!(f.message, crate::core::protocol::Message::Sample(s) if s.seq == 3));
    }

    #[test]
    fn a_command_applies_from_its_plant_time_capped_at_the_next_sample() {
        let mut t = tick(0, PlantClock::Grid, None);
        let mut d = Datagram::empty();
        t.poll_sample(0, 0, &mut d);
        t.mark_sent(0, 100);
        let a = t.handle_datagram(command(1, 0, 1e-3).bytes(), CTRL.into(), 400_000).unwrap();
        assert_eq!(a, Applied { round_trip_ns: Some(399_900), took_over: true, t_s: 0.04 });
        // Sample 1 is due at 1 ms; a command received at 1.7 ms, before it is made, applies
        // at its plant time, 0.1 s.
        let a = t.handle_datagram(command(2, 0, 0.0).bytes(), CTRL.into(), 1_700_000).unwrap();
        assert_eq!((a.round_trip_ns, a.took_over, a.t_s), (None, false, 0.1));
        let from = ([10, 0, 0, 1], 7000).into();
        assert_eq!(
            t.handle_datagram(command(3, 0, 0.0).bytes(), from, 1).unwrap_err(),
            Reject::Source
        );
        // No command for the timeout (1 s after the last): fail-safe, said by the sample.
        assert!(!t.poll_sample(1_001_700_000, 0, &mut d).timed_out);
        assert!(t.poll_sample(1_001_700_001, 0, &mut d).timed_out);
        assert_eq!(t.core().mode(), PlantMode::TimedOut);
    }

    #[test]
    fn the_fault_injector_holds_and_releases_what_the_faults_say() {
        let faults = Faults { delay_rate: 1.0, delay_ms: 0.5, ..Faults::default() };
        let mut t = tick(0, PlantClock::Grid, Some(&faults));
        let mut d = Datagram::empty();
        let mut out = Vec::new();
        t.poll_sample(0, 0, &mut d);
        let fate = t.send_sample(0, d, |b| out.push(b.len()));
        assert_eq!(fate, Fate::Delayed { due_ns: 500_000 });
        assert_eq!(t.next_wakeup(), Some(500_000), "the release comes before sample 1");
        t.poll_release(499_999, |b| out.push(b.len()));
        assert!(out.is_empty());
        t.poll_release(500_000, |b| out.push(b.len()));
        assert_eq!(out, vec![d.len]);
        assert_eq!(t.next_wakeup(), Some(1_000_000));
        assert_eq!((t.fault_counts().delayed, t.fault_counts().sent), (1, 1));
        // Without an injector a sample goes out as it is.
        let mut t = tick(0, PlantClock::Grid, None);
        t.poll_sample(0, 0, &mut d);
        assert_eq!(t.send_sample(0, d, |b| out.push(b.len())), Fate::Sent { duplicated: false });
        assert_eq!(out.len(), 2);
    }
}
