//! The whole loop in memory: the plant's and the controller's pure cores on one virtual
//! nanosecond clock, joined by two in-memory datagram links, through the real codec.
//!
//! Why: the daemons are thin shells around [`PlantCore`] and [`ControllerCore`], which take
//! time as arguments. Driving both here, the way `plant::run` and `RtLoop::run` drive them
//! (samples on the plant's grid, ticks of the daemon's own [`Tick`] with its schedule,
//! deadlines and phase alignment, every datagram encoded to bytes and decoded again, faults from the
//! same [`FaultQueue`] the plant daemon uses), gives one implementation of the loop for three
//! uses: `sim` (the paper's figures come from the daemon's code), fault and fail-safe tests
//! that are exact, fast and seeded instead of timed with real processes, and what-if runs of
//! stalls and overruns no real machine produces on demand. The design is quinn-proto's `Pair`.
//!
//! The plant's half is the daemon's own [`PlantTick`] (`core::plant_tick`), on the grid's
//! exact clock and without its fault injector: the uplink's faults stand in for it, so a
//! fault and an outage count the same datagrams.
//!
//! # The clock and the order of events
//!
//! One monotonic clock, in ns from 0, read by both sides; the wall clock of the send stamps
//! is [`UNIX_OFFSET_NS`] plus it. Sample `k` is made at `k·sample_period_ns` (plant time
//! `k·sample_period_s`, exactly); the controller's ticks start on its own grid from
//! `first_tick_ns`. At one instant events run in this order: commands arriving at the plant
//! (applied before a sample made at the same instant, as the plant daemon applies whatever
//! it received by its slot), the plant's sample, then the controller's tick, which drains
//! every datagram that has arrived by its wakeup. A command with no latency sent in that tick
//! reaches the plant at the same instant, so it applies from the sample's plant time on.
//!
//! # A tick
//!
//! The daemon's own tick ([`Tick`], `core::tick`), driven in the order its module docs give, as
//! `RtLoop::run` drives it: wake at the scheduled start (or at the end of a [`Stall`] covering
//! it, [`TimingFaults`]), hand it the operator's commands due ([`Pair::schedule_operator`]),
//! drain the uplink into `handle_datagram`; with alignment on, wait for the tick's own sample
//! (the tick resumes at the next arrival on the uplink or at the end of its wait, the other
//! events running meanwhile); add the tick's execution time ([`ExecDelay`]), poll the command
//! (the tick encodes it), send it, and finish the tick (deadline, missed cycles, a shift of the
//! grid). The spin wakeups of the real loop are not modelled.
//!
//! Either daemon can be restarted mid-run ([`Pair::restart_controller`],
//! [`Pair::restart_plant`]): a new core, as the daemon builds it at its start.

use std::collections::VecDeque;
use std::net::SocketAddr;

use crate::core::controller::{ControllerCore, CoreCounters, Reconfig};
use crate::core::deadline::{DeadlineStats, DeadlineTracker, Schedule};
use crate::core::estimator::Estimate;
pub use crate::core::faults::{ExecDelay, Stall};
use crate::core::faults::{Fate, FaultCounts, FaultQueue, Faults, TestHooks, TimingFaults};
use crate::core::operator::{Authority, OperatorCommand};
use crate::core::plant::{PlantCore, PlantCounters, PlantMode};
pub use crate::core::plant_tick::Datagram;
use crate::core::plant_tick::{Applied, PlantClock, PlantTick, SampleGrid};
use crate::core::protocol::{Command, Key, MAX_DATAGRAM};
use crate::core::tick::{Align, Tick, TickCounters, TickRecord};
use crate::core::time::{MonoNs, UnixNs};
use crate::runtime::controller::{ControllerConfig, ControllerSetup};
use crate::runtime::plant::{PlantConfig, PlantSetup};

/// The virtual wall clock (unix ns) at monotonic 0 (the virtual clock's own).
pub const UNIX_OFFSET_NS: u64 = crate::runtime::clock::VIRTUAL_UNIX_OFFSET_NS;

/// One direction of the network: a fixed latency, the seeded faults of [`FaultQueue`], and
/// outages (windows of send time in which every datagram is lost).
#[derive(Debug, Clone)]
pub struct Link {
    latency_ns: u64,
    faults: FaultQueue<Datagram>,
    outages: Vec<(u64, u64)>,
    /// (arrival, datagram), by arrival.
    in_flight: VecDeque<(u64, Datagram)>,
    offered: u64,
    lost_to_outages: u64,
    delivered: u64,
    /// The fault counts of earlier fault queues (a restarted sender's).
    faults_before: FaultCounts,
}

/// Counts of one link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounts {
    /// Faults injected (and datagrams offered to the injector).
    pub faults: FaultCounts,
    /// Datagrams lost to an outage (not offered to the injector).
    pub lost_to_outages: u64,
    /// Datagrams delivered to the receiver.
    pub delivered: u64,
}

/// The settings of one link.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LinkSpec {
    /// From send to arrival, ns.
    pub latency_ns: u64,
    /// Faults injected; datagram `k` is the k-th sent on the link.
    pub faults: Faults,
    /// Send-time windows `[from, until)` in which every datagram is lost.
    pub outages: Vec<(u64, u64)>,
}

impl Link {
    /// A link with these settings.
    pub fn new(spec: &LinkSpec) -> Self {
        Link {
            latency_ns: spec.latency_ns,
            faults: FaultQueue::new(&spec.faults),
            outages: spec.outages.clone(),
            in_flight: VecDeque::new(),
            offered: 0,
            lost_to_outages: 0,
            delivered: 0,
            faults_before: FaultCounts::default(),
        }
    }

    /// The sender restarted: its fault injector starts over (`faults`, datagram 0 the next
    /// sent), and what it still held back (delayed or reordered datagrams, in the dead
    /// process's memory) is lost; datagrams already on the wire arrive.
    pub fn restart_sender(&mut self, faults: &Faults) {
        self.faults_before = add_counts(self.faults_before, self.faults.counts());
        self.faults = FaultQueue::new(faults);
        self.offered = 0;
    }

    fn arrive(in_flight: &mut VecDeque<(u64, Datagram)>, at: u64, d: Datagram) {
        // Stable: equal arrivals keep their order of sending.
        let i = in_flight.partition_point(|(a, _)| *a <= at);
        in_flight.insert(i, (at, d));
    }

    fn release(&mut self, now_ns: u64) {
        let (lat, in_flight) = (self.latency_ns, &mut self.in_flight);
        while let Some(due) = self.faults.next_due().filter(|&d| d <= now_ns) {
            self.faults.release_due(due, |d| Link::arrive(in_flight, due.saturating_add(lat), d));
        }
    }

    /// Send `d` at `now_ns`; its fate (None: lost to an outage).
    pub fn send(&mut self, now_ns: u64, d: Datagram) -> Option<Fate> {
        self.release(now_ns);
        if self.outages.iter().any(|&(a, b)| (a..b).contains(&now_ns)) {
            self.lost_to_outages += 1;
            return None;
        }
        let k = self.offered;
        self.offered += 1;
        let (at, in_flight) = (now_ns.saturating_add(self.latency_ns), &mut self.in_flight);
        Some(self.faults.offer(k, now_ns, d, |d| Link::arrive(in_flight, at, d)))
    }

    /// The next datagram arrived by `now_ns`, if any.
    pub fn recv(&mut self, now_ns: u64) -> Option<Datagram> {
        self.release(now_ns);
        match self.in_flight.front() {
            Some(&(at, d)) if at <= now_ns => {
                self.in_flight.pop_front();
                self.delivered += 1;
                Some(d)
            }
            _ => None,
        }
    }

    /// When the next datagram arrives (delayed ones included), if any is on its way.
    pub fn next_arrival(&self) -> Option<u64> {
        let delayed = self.faults.next_due().map(|d| d.saturating_add(self.latency_ns));
        match (self.in_flight.front().map(|(a, _)| *a), delayed) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Its counts.
    pub fn counts(&self) -> LinkCounts {
        LinkCounts {
            faults: add_counts(self.faults_before, self.faults.counts()),
            lost_to_outages: self.lost_to_outages,
            delivered: self.delivered,
        }
    }
}

fn add_counts(a: FaultCounts, b: FaultCounts) -> FaultCounts {
    FaultCounts {
        offered: a.offered + b.offered,
        sent: a.sent + b.sent,
        dropped: a.dropped + b.dropped,
        duplicated: a.duplicated + b.duplicated,
        reordered: a.reordered + b.reordered,
        delayed: a.delayed + b.delayed,
    }
}

/// How the loop runs: the two grids, the links and the injected timing faults.
#[derive(Debug, Clone)]
pub struct PairSpec {
    /// Plant time between samples, s.
    pub sample_period_s: f64,
    /// Wall (virtual) time between samples, ns (> 0).
    pub sample_period_ns: u64,
    /// The last sample made is number `last_sample` (None: no end).
    pub last_sample: Option<u64>,
    /// The controller's period, ns (> 0).
    pub controller_period_ns: u64,
    /// Its deadline after each scheduled start, ns.
    pub deadline_ns: u64,
    /// Its first tick's start, ns.
    pub first_tick_ns: u64,
    /// Execution time of every tick, ns (from wakeup to send).
    pub exec_ns: u64,
    /// Extra execution time of some ticks.
    pub exec_delays: Vec<ExecDelay>,
    /// Stalls of the controller, on its grid (0 is the first tick's start, `first_tick_ns`).
    pub stalls: Vec<Stall>,
    /// Phase alignment of the controller's ticks to the samples (None: a free-running grid).
    pub align: Option<Align>,
    /// Plant → controller.
    pub uplink: LinkSpec,
    /// Controller → plant.
    pub downlink: LinkSpec,
    /// The plant's address (the source of samples the controller accepts).
    pub plant_addr: SocketAddr,
    /// The controller's address (the source of commands the plant accepts).
    pub controller_addr: SocketAddr,
    /// The key both sides sign with; None: unauthenticated.
    pub key: Option<Key>,
    /// The plant's send stamp (`sent_unix_ns`) of a sample made at monotonic `ns`: by default
    /// the virtual wall clock, [`unix_stamp`]; a test scripts a wrong one (a monotonic clock,
    /// a clock wrong for a while).
    pub plant_stamp: fn(u64) -> u64,
}

/// The plant's send stamp on the virtual wall clock: [`UNIX_OFFSET_NS`] plus monotonic ns.
pub fn unix_stamp(ns: u64) -> u64 {
    UNIX_OFFSET_NS + ns
}

impl PairSpec {
    /// What the two daemons' configurations describe: `plant`'s sample grid and faults (on
    /// the uplink), `controller`'s period and deadline; both sides use `key`; no latency; the
    /// controller's first tick comes at the first sample.
    pub fn from_configs(
        plant: &PlantConfig,
        controller: &ControllerConfig,
        key: Option<Key>,
    ) -> PairSpec {
        PairSpec::of(&PlantSetup::in_process(plant.clone()), controller, key)
    }

    /// What the two daemons' setups describe (as [`PairSpec::from_configs`]).
    pub fn from_setups(
        plant: &PlantSetup,
        controller: &ControllerSetup,
        key: Option<Key>,
    ) -> PairSpec {
        PairSpec::of(plant, controller.config(), key)
    }

    fn of(plant: &PlantSetup, controller: &ControllerConfig, key: Option<Key>) -> PairSpec {
        let grid = plant.grid();
        PairSpec {
            sample_period_s: grid.period_s,
            sample_period_ns: grid.period_ns,
            last_sample: grid.last_sample,
            controller_period_ns: controller.period_us * 1000,
            deadline_ns: controller.deadline_us() * 1000,
            first_tick_ns: 0,
            exec_ns: 0,
            exec_delays: Vec::new(),
            stalls: Vec::new(),
            align: controller.align.enabled.then(|| {
                Align::from_micros(controller.align.lead_us, controller.align.max_wait_us)
            }),
            uplink: LinkSpec { faults: plant.faults().clone(), ..LinkSpec::default() },
            downlink: LinkSpec::default(),
            plant_addr: controller.plant,
            controller_addr: plant.config().controller,
            key,
            plant_stamp: unix_stamp,
        }
    }

    /// With the timing faults of the daemon's [`TestHooks`]: their delay becomes an
    /// [`ExecDelay`]; their stall, which holds the loop's wakeup, a [`Stall`] from that tick's
    /// start on the unbroken grid: the same misses and missed cycles.
    pub fn with_hooks(mut self, h: &TestHooks) -> PairSpec {
        let f = h.timing(self.controller_period_ns);
        self.exec_delays.extend(f.delays);
        self.stalls.extend(f.stalls);
        self
    }
}

/// Why a pair cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum PairError {
    /// A period of 0 ns.
    #[error("{0} must be > 0 ns")]
    ZeroPeriod(&'static str),
    /// The controller's filter settings.
    #[error(transparent)]
    Filter(#[from] crate::core::config::ConfigError),
}

/// One sample, as the plant made it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleRecord {
    /// Sequence number.
    pub seq: u64,
    /// When it was made and sent, ns.
    pub sent_ns: u64,
    /// Plant time, s.
    pub t_s: f64,
    /// True dimensionless state.
    pub x: [f64; 2],
    /// The temperature sent (with noise), K.
    pub measured_k: f64,
    /// U the plant applied when it was made.
    pub u_cal_cm2_s_k: f64,
    /// Why that U.
    pub plant_mode: PlantMode,
    /// What the uplink did with it (None: lost to an outage).
    pub fate: Option<Fate>,
}

/// One sample the controller accepted, as it left the core.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AcceptedRecord {
    /// The tick that drained it.
    pub tick: u64,
    /// Its sequence number.
    pub seq: u64,
    /// Its plant time, s.
    pub t_s: f64,
    /// The filter's estimate after it.
    pub estimate: Estimate,
    /// β of the law at it (NaN in open loop).
    pub beta: f64,
    /// u of the law at it (dimensionless; sent at the next command unless fail-safe).
    pub u_law: f64,
    /// The filter failed on it (and was re-initialised).
    pub filter_failed: bool,
    /// The set point the law used at it, K.
    pub setpoint_k: f64,
    /// Its x^d (dimensionless).
    pub x_desired: [f64; 2],
    /// U was the operator's (manual) when it came.
    pub manual: bool,
}

/// An operator's command the pair applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatedRecord {
    /// The tick at whose start it was applied.
    pub tick: u64,
    /// The plant time then, s.
    pub t_s: f64,
    /// The command.
    pub command: OperatorCommand,
}

/// One tick of the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickLog {
    /// What `RtLoop` records of a tick.
    pub record: TickRecord,
    /// The command sent.
    pub command: Command,
    /// The core's counters after it.
    pub counters: CoreCounters,
}

/// A restart of the plant ([`Pair::restart_plant`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantRestart {
    /// When the old plant stopped, ns.
    pub stopped_ns: u64,
    /// When the new one started (its sample 0 made, at plant time 0), ns.
    pub started_ns: u64,
    /// The new plant's first sample in [`Pair::samples`] (those before are the old plants').
    pub first_sample: usize,
    /// The first of [`Pair::accepted`] drained after the new plant's first sample was made
    /// (the old plant's that were still on their way when it stopped come before).
    pub first_accepted: usize,
    /// The old plant's counters when it stopped.
    pub counters: PlantCounters,
    /// Commands that arrived while no plant ran (lost, as at a closed port).
    pub commands_lost: u64,
}

/// The plant and the controller on one virtual clock. A clone continues exactly as the
/// original would (everything in it is state, none of it shared): runs that share a start are
/// simulated once to their parting (tests/it/limits.rs).
#[derive(Debug, Clone)]
pub struct Pair {
    spec: PairSpec,
    /// The plant on the exact sample grid from its start (0 until a restart), its faults on
    /// the uplink.
    plant: PlantTick,
    restarts: Vec<PlantRestart>,
    tick: Tick,
    /// The controller's stalls and execution delays, on its grid from `first_tick_ns`.
    timing: TimingFaults,
    /// The tick in progress waits for its sample until then (alignment).
    waiting: Option<u64>,
    uplink: Link,
    downlink: Link,
    now_ns: u64,
    samples: Vec<SampleRecord>,
    accepted: Vec<AcceptedRecord>,
    ticks: Vec<TickLog>,
    round_trips_ns: Vec<u64>,
    /// Operator commands still to apply, by plant time.
    operator: VecDeque<(f64, OperatorCommand)>,
    operated: Vec<OperatedRecord>,
}

enum Event {
    Command,
    Sample,
    Tick,
}

impl Pair {
    /// A pair of these cores (both started at monotonic 0), joined as `spec` says.
    pub fn new(
        plant: PlantCore,
        controller: ControllerCore,
        spec: PairSpec,
    ) -> Result<Pair, PairError> {
        if spec.sample_period_ns == 0 {
            return Err(PairError::ZeroPeriod("sample_period_ns"));
        }
        if spec.controller_period_ns == 0 {
            return Err(PairError::ZeroPeriod("controller_period_ns"));
        }
        let cap = spec.last_sample.map_or(0, |n| n as usize + 1).min(1 << 24);
        let ticks_cap = spec.last_sample.map_or(0, |n| {
            ((n + 1).saturating_mul(spec.sample_period_ns) / spec.controller_period_ns + 1) as usize
        });
        Ok(Pair {
            tick: Tick::new(
                controller,
                Schedule::new(spec.first_tick_ns, spec.controller_period_ns),
                DeadlineTracker::new(spec.controller_period_ns, Some(spec.deadline_ns)),
                spec.align,
                spec.key.clone(),
            ),
            timing: TimingFaults { stalls: spec.stalls.clone(), delays: spec.exec_delays.clone() },
            waiting: None,
            uplink: Link::new(&spec.uplink),
            downlink: Link::new(&spec.downlink),
            plant: Pair::plant_tick(&spec, plant, 0),
            restarts: Vec::new(),
            now_ns: 0,
            samples: Vec::with_capacity(cap),
            accepted: Vec::with_capacity(cap),
            ticks: Vec::with_capacity(ticks_cap.min(1 << 24)),
            round_trips_ns: Vec::with_capacity(cap),
            operator: VecDeque::new(),
            operated: Vec::new(),
            spec,
        })
    }

    /// The pair the two daemons' configurations describe (see [`PairSpec::from_configs`]),
    /// its cores built the way the daemons build theirs.
    pub fn from_configs(
        plant: &PlantConfig,
        controller: &ControllerConfig,
        key: Option<Key>,
    ) -> Result<Pair, PairError> {
        let spec = PairSpec::from_configs(plant, controller, key.clone());
        let core =
            ControllerSetup::in_process("controller", controller.clone())?.core(key.clone(), 0);
        Pair::new(plant.core(key, 0), core, spec)
    }

    /// `plant` on the spec's grid from `start_ns`, on the grid's exact clock, its samples
    /// signed with the spec's key; no fault injector (the uplink's faults stand in for it).
    fn plant_tick(spec: &PairSpec, plant: PlantCore, start_ns: u64) -> PlantTick {
        let grid = SampleGrid {
            period_s: spec.sample_period_s,
            period_ns: spec.sample_period_ns,
            last_sample: spec.last_sample,
        };
        PlantTick::new(plant, spec.key.clone(), start_ns, grid, PlantClock::Grid, None)
    }

    /// Plant time at monotonic `ns`: exact on the sample grid, linear between its points.
    fn plant_time_at(&self, ns: u64) -> f64 {
        self.plant.plant_time_at(ns)
    }

    fn sample_due(&self) -> Option<u64> {
        self.plant.sample_due()
    }

    /// When the tick runs next: the next one's wakeup (its start, or the end of a stall that
    /// covers it), or for one waiting for its sample, the next arrival or the end of its wait.
    fn tick_due(&self) -> u64 {
        match self.waiting {
            Some(until) => self.uplink.next_arrival().map_or(until, |a| a.min(until)),
            None => {
                let first = self.spec.first_tick_ns;
                let start = self.tick.next_wakeup().0;
                first + self.timing.wake_ns(start.saturating_sub(first))
            }
        }
    }

    /// Run every event up to and including `end_ns`.
    pub fn run_to(&mut self, end_ns: u64) {
        loop {
            let mut next = (self.tick_due(), Event::Tick);
            if let Some(t) = self.sample_due().filter(|&t| t <= next.0) {
                next = (t, Event::Sample);
            }
            if let Some(t) = self.downlink.next_arrival().filter(|&t| t <= next.0) {
                next = (t, Event::Command);
            }
            let (t, event) = next;
            if t > end_ns {
                break;
            }
            self.now_ns = self.now_ns.max(t);
            match event {
                Event::Command => self.deliver_commands(t),
                Event::Sample => self.make_sample(t),
                Event::Tick => self.run_tick(t),
            }
        }
        self.now_ns = self.now_ns.max(end_ns);
    }

    /// Run until the last sample has been made and the tick at or after it has run (with no
    /// last sample: return at once; use [`Pair::run_to`]).
    pub fn run_to_end(&mut self) {
        if let Some(last) = self.plant.last_sample_due() {
            while self.sample_due().is_some() || self.tick.next_wakeup().0 <= last {
                let end = self.tick_due();
                self.run_to(end);
            }
        }
    }

    fn deliver_commands(&mut self, t: u64) {
        if t < self.plant.start_ns() {
            // No plant runs: nobody reads the port.
            while self.downlink.recv(t).is_some() {
                if let Some(r) = self.restarts.last_mut() {
                    r.commands_lost += 1;
                }
            }
            return;
        }
        while let Some(d) = self.downlink.recv(t) {
            if let Ok(Applied { round_trip_ns: Some(rtt), .. }) =
                self.plant.handle_datagram(d.bytes(), self.spec.controller_addr, t)
            {
                self.round_trips_ns.push(rtt);
            }
        }
    }

    fn make_sample(&mut self, t: u64) {
        if self.plant.samples() == 0
            && let Some(r) = self.restarts.last_mut()
        {
            r.first_accepted = self.accepted.len();
        }
        let mut d = Datagram::empty();
        let made = self.plant.poll_sample(t, (self.spec.plant_stamp)(t), &mut d);
        self.plant.mark_sent(made.sample.seq, t);
        let fate = self.uplink.send(t, d);
        let p = self.plant.core();
        let x = p.state();
        self.samples.push(SampleRecord {
            seq: made.sample.seq,
            sent_ns: t,
            t_s: made.t_s,
            x: [x[0], x[1]],
            measured_k: made.sample.temperature_k,
            u_cal_cm2_s_k: p.u(),
            plant_mode: p.mode(),
            fate,
        });
    }

    /// The tick's part at `t`: its start, or its resumption while it waits for its sample.
    fn run_tick(&mut self, t: u64) {
        match self.waiting.take() {
            None => {
                self.tick.begin(MonoNs(t));
                self.apply_operator(t);
            }
            // The wait ended without a datagram: on to the command, as the real loop does.
            Some(until) if self.uplink.next_arrival().is_none_or(|a| a > until) => {
                return self.send_command(t);
            }
            Some(_) => {}
        }
        self.drain(t);
        match self.tick.alignment_wait(MonoNs(t), UnixNs(UNIX_OFFSET_NS + t)) {
            Some(until) => self.waiting = Some(until.0),
            None => self.send_command(t),
        }
    }

    /// Every operator command due by the plant time at `t`, applied between ticks as the
    /// daemon's loop applies what its queue holds.
    fn apply_operator(&mut self, t: u64) {
        let t_s = self.plant_time_at(t);
        while let Some(&(at_s, command)) = self.operator.front().filter(|(at, _)| *at <= t_s) {
            self.operator.pop_front();
            self.operate_at(t, at_s, command);
        }
    }

    /// `command`, for plant time `t_s`, to the tick at `t`.
    fn operate_at(&mut self, t: u64, t_s: f64, command: OperatorCommand) {
        self.tick.handle_operator(&command, MonoNs(t));
        self.operated.push(OperatedRecord { tick: self.tick.ticks(), t_s, command });
    }

    /// Hand every datagram arrived by `t` to the tick.
    fn drain(&mut self, t: u64) {
        let tick = self.tick.ticks();
        while let Some(d) = self.uplink.recv(t) {
            let failures = self.tick.core().counters().filter_failures;
            if self.tick.handle_datagram(d.bytes(), self.spec.plant_addr, MonoNs(t)).is_ok() {
                let c = self.tick.core();
                let (beta, u_law) = c.law_output();
                let last = c.last_sample().unwrap_or_default();
                self.accepted.push(AcceptedRecord {
                    tick,
                    seq: last.seq,
                    t_s: last.plant_time_s,
                    estimate: c.estimate(),
                    beta,
                    u_law,
                    filter_failed: c.counters().filter_failures > failures,
                    setpoint_k: c.setpoint().temperature_k,
                    x_desired: [c.setpoint().x[0], c.setpoint().x[1]],
                    manual: c.operator_view().authority == Authority::Manual,
                });
            }
        }
    }

    /// The tick's command, after its execution time from `t`, and the end of the tick.
    fn send_command(&mut self, t: u64) {
        let extra = self.timing.delay_ns(self.tick.ticks());
        let sent = t.saturating_add(self.spec.exec_ns).saturating_add(extra);
        let mut d = Datagram { len: 0, buf: [0u8; MAX_DATAGRAM] };
        let (command, n) =
            self.tick.poll_command(MonoNs(sent), UnixNs(UNIX_OFFSET_NS + sent), &mut d.buf);
        d.len = n;
        self.downlink.send(sent, d);
        let done = self.tick.finish_tick(MonoNs(sent));
        let counters = *self.tick.core().counters();
        self.ticks.push(TickLog { record: done.record, command, counters });
    }

    /// Apply `cmds` ((plant time s, command), in time order) at the first tick at or after
    /// each one's plant time, through the tick's `handle_operator` (the commands validated, as
    /// the control socket validates a request).
    pub fn schedule_operator(&mut self, cmds: impl IntoIterator<Item = (f64, OperatorCommand)>) {
        self.operator.extend(cmds);
    }

    /// Apply `command` (validated) now, between events, as the daemon's loop applies one
    /// between ticks (an acknowledgement, say); recorded in [`Pair::operated`] at the plant
    /// time now.
    pub fn operate(&mut self, command: &OperatorCommand) {
        let t = self.now_ns;
        self.operate_at(t, self.plant_time_at(t), *command);
    }

    /// Apply a reload (SIGHUP: `ControllerSetup::reconfig`, checked by `check_reload`) now,
    /// between events, as the daemon's loop does at a tick's start.
    pub fn reconfigure(&mut self, r: &Reconfig) {
        self.tick.handle_reconfig(r);
    }

    /// The operator commands applied so far.
    pub fn operated(&self) -> &[OperatedRecord] {
        &self.operated
    }

    /// Replace the controller by `core` (a restarted daemon: its sequence numbers start over)
    /// from now on; the schedule and deadline counters start over with it, at the next start.
    pub fn restart_controller(&mut self, core: ControllerCore) {
        self.tick.restart_core(core, MonoNs(self.now_ns));
    }

    /// Restart the plant, as a restarted `cstrctl plant` (its process stopped, a new one run
    /// from the same configuration): the plant stops now (after every event at now) and a new
    /// one, `start(started_ns)`, starts `downtime_ns` later, at `started_ns`; build it as the
    /// daemon does at its start, `PlantConfig::core(key, started_ns)`: seq and plant time
    /// from 0, the reactor in the configuration's initial state, its start-up U, its noise
    /// seeded again. It makes its sample 0 at `started_ns` and runs `last_sample` samples of
    /// its own; its send stamps read the same wall clock, so later than the old plant's.
    /// Commands that arrive meanwhile are lost; the plant's fault injector starts over and
    /// what it held back is lost; samples already on the uplink arrive. The controller ticks
    /// on. [`Pair::plant`] is the new plant from now on, and plant time (that of
    /// [`Pair::schedule_operator`] too) its own; [`Pair::restarts`] records this.
    pub fn restart_plant(&mut self, downtime_ns: u64, start: impl FnOnce(u64) -> PlantCore) {
        let started_ns = self.now_ns.saturating_add(downtime_ns);
        let new = Pair::plant_tick(&self.spec, start(started_ns), started_ns);
        let old = std::mem::replace(&mut self.plant, new);
        self.restarts.push(PlantRestart {
            stopped_ns: self.now_ns,
            started_ns,
            first_sample: self.samples.len(),
            first_accepted: self.accepted.len(),
            counters: *old.core().counters(),
            commands_lost: 0,
        });
        self.uplink.restart_sender(&self.spec.uplink.faults);
    }

    /// The plant's restarts so far.
    pub fn restarts(&self) -> &[PlantRestart] {
        &self.restarts
    }

    /// The virtual clock, ns.
    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// The plant.
    pub fn plant(&self) -> &PlantCore {
        self.plant.core()
    }

    /// The controller.
    pub fn controller(&self) -> &ControllerCore {
        self.tick.core()
    }

    /// The controller's tick counters (stale ticks, waits for a sample, shifts of the grid).
    pub fn tick_counters(&self) -> TickCounters {
        self.tick.counters()
    }

    /// The controller's deadline counters over its life.
    pub fn deadlines(&self) -> DeadlineStats {
        self.tick.deadlines().lifetime()
    }

    /// Plant → controller.
    pub fn uplink(&self) -> LinkCounts {
        self.uplink.counts()
    }

    /// Controller → plant.
    pub fn downlink(&self) -> LinkCounts {
        self.downlink.counts()
    }

    /// Every sample the plant made.
    pub fn samples(&self) -> &[SampleRecord] {
        &self.samples
    }

    /// Every sample the controller accepted.
    pub fn accepted(&self) -> &[AcceptedRecord] {
        &self.accepted
    }

    /// Every tick.
    pub fn ticks(&self) -> &[TickLog] {
        &self.ticks
    }

    /// Round trips the plant measured (sample sent → first command answering it), ns.
    pub fn round_trips_ns(&self) -> &[u64] {
        &self.round_trips_ns
    }

    /// The settings.
    pub fn spec(&self) -> &PairSpec {
        &self.spec
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::protocol::Mode;

    fn datagram(tag: u8) -> Datagram {
        let mut d = Datagram { len: 1, buf: [0u8; MAX_DATAGRAM] };
        d.buf[0] = tag;
        d
    }

    fn drain(l: &mut Link, now: u64) -> Vec<u8> {
        std::iter::from_fn(|| l.recv(now)).map(|d| d.bytes()[0]).collect()
    }

    #[test]
    fn a_link_delivers_after_its_latency_in_order_and_loses_what_an_outage_covers() {
        let mut l = Link::new(&LinkSpec {
            latency_ns: 100,
            outages: vec![(20, 30)],
            ..LinkSpec::default()
        });
        for (t, tag) in [(0, 0), (10, 1), (20, 2), (29, 3), (30, 4)] {
            l.send(t, datagram(tag));
        }
        assert_eq!(l.next_arrival(), Some(100));
        assert_eq!(drain(&mut l, 109), vec![0]);
        assert_eq!(drain(&mut l, 130), vec![1, 4]);
        assert_eq!(l.next_arrival(), None);
        assert_eq!((l.counts().lost_to_outages, l.counts().delivered), (2, 3));
    }

    #[test]
    fn a_delayed_datagram_arrives_its_delay_plus_the_latency_after_it_was_sent() {
        let faults = Faults { delay_rate: 1.0, delay_ms: 1e-4, ..Faults::default() };
        let mut l = Link::new(&LinkSpec { latency_ns: 50, faults, ..LinkSpec::default() });
        l.send(0, datagram(7));
        // Delayed by 100 ns, then 50 ns on the wire.
        assert_eq!(l.next_arrival(), Some(150));
        assert_eq!(drain(&mut l, 149), Vec::<u8>::new());
        assert_eq!(drain(&mut l, 150), vec![7]);
    }

    /// A plant at ×100 (a sample every 1 ms of wall time) and a controller ticking every 1 ms,
    /// `duration_s` of plant time.
    fn configs(duration_s: f64) -> (PlantConfig, ControllerConfig) {
        let plant = PlantConfig {
            time_scale: 100.0,
            duration_s: Some(duration_s),
            ..PlantConfig::default()
        };
        (plant, ControllerConfig::default())
    }

    #[test]
    fn each_tick_answers_its_sample_and_the_plant_applies_it_from_the_samples_plant_time() {
        let (p, c) = configs(10.0);
        let mut pair = Pair::from_configs(&p, &c, None).unwrap();
        pair.run_to_end();
        assert_eq!(pair.samples().len(), 101);
        assert_eq!(pair.ticks().len(), 101);
        for (k, t) in pair.ticks().iter().enumerate() {
            assert_eq!(t.record.new_samples, 1, "tick {k}");
            assert_eq!(t.command.reply_to, k as u64);
            assert_eq!(t.command.mode, Mode::Normal, "the first sample came before tick 0");
            assert!(!t.record.outcome.missed);
        }
        // The command of tick k reached the plant at sample k's instant: sample k + 1 was made
        // with it.
        for (t, s) in pair.ticks().iter().zip(&pair.samples()[1..]) {
            assert_eq!(s.u_cal_cm2_s_k, t.command.u_cal_cm2_s_k, "sample {}", s.seq);
        }
        assert!(pair.round_trips_ns().iter().all(|&r| r == 0));
        assert_eq!(pair.uplink().delivered, 101);
        assert_eq!(pair.plant().counters().commands_ok, 101);
    }

    #[test]
    fn fail_safe_until_the_first_sample_arrives() {
        let (p, c) = configs(1.0);
        let mut spec = PairSpec::from_configs(&p, &c, None);
        // Samples take 1.5 ms: ticks 0 and 1 find none.
        spec.uplink.latency_ns = 1_500_000;
        let mut pair = Pair::new(
            p.core(None, 0),
            ControllerSetup::new("c.json", c).unwrap().core(None, 0),
            spec,
        )
        .unwrap();
        pair.run_to(3_000_000);
        let modes: Vec<_> =
            pair.ticks().iter().map(|t| (t.record.new_samples, t.command.mode)).collect();
        assert_eq!(
            modes,
            vec![(0, Mode::FailSafe), (0, Mode::FailSafe), (1, Mode::Normal), (1, Mode::Normal)]
        );
        let first =
            crate::core::controller::FailSafeReasons::from_bits(pair.ticks()[0].record.reasons);
        assert_eq!(first, crate::core::controller::FailSafeReason::NoSamples.into());
    }

    #[test]
    fn an_aligned_controller_waits_for_its_samples_and_shifts_its_grid_to_them() {
        // Samples leave every 1 ms on the whole ms; the ticks start 700 µs after them.
        let (p, c) = configs(5.0);
        let align =
            crate::runtime::controller::AlignSpec { enabled: true, lead_us: 50, max_wait_us: 300 };
        let run = |c: &ControllerConfig| {
            let mut spec = PairSpec::from_configs(&p, c, None);
            spec.first_tick_ns = 700_000;
            let mut pair = Pair::new(
                p.core(None, 0),
                ControllerSetup::in_process("c.json", c.clone()).unwrap().core(None, 0),
                spec,
            )
            .unwrap();
            pair.run_to_end();
            pair
        };
        let free = run(&c);
        assert!(free.round_trips_ns().iter().all(|&r| r == 700_000));
        assert_eq!(free.tick_counters().realignments, 0);
        let aligned = run(&ControllerConfig { align, ..c });
        // Tick 0 finds sample 0 (sent before its start: the previous period's) and waits for
        // 1: every command leaves at its sample's arrival. After three samples 250 µs early the
        // grid moves to 50 µs before them, and stays.
        assert!(aligned.round_trips_ns().iter().all(|&r| r == 0), "{:?}", aligned.round_trips_ns());
        let t = aligned.tick_counters();
        assert_eq!((t.realignments, t.stale_ticks), (1, 0));
        assert_eq!(t.waited_for_sample, aligned.ticks().len() as u64);
        for l in &aligned.ticks()[3..] {
            assert_eq!(l.record.timing.scheduled_ns % 1_000_000, 950_000, "tick {}", l.record.tick);
            assert_eq!(l.record.timing.sent_ns - l.record.timing.scheduled_ns, 50_000);
        }
        assert_eq!(aligned.deadlines().missed_cycles, 0);
    }

    #[test]
    fn a_restarted_plant_counts_from_0_after_its_downtime_and_loses_what_came_meanwhile() {
        // 101 samples before the restart: a new session is told from stragglers of the old
        // one by a seq at least 64 below the highest (`core::session`).
        let (p, c) = configs(10.0);
        let mut pair = Pair::from_configs(&p, &c, None).unwrap();
        pair.run_to(100_000_000);
        pair.restart_plant(3_000_000, |at| p.core(None, at));
        pair.run_to_end();
        let r = pair.restarts()[0];
        assert_eq!((r.stopped_ns, r.started_ns, r.first_sample), (100_000_000, 103_000_000, 101));
        assert_eq!(r.counters.commands_ok, 101);
        // The ticks at 101 and 102 ms found no plant; the one at 100 ms reached the old one.
        assert_eq!(r.commands_lost, 2);
        let new = &pair.samples()[r.first_sample..];
        assert_eq!(new.len(), 101, "its own 10 s");
        for (k, s) in new.iter().enumerate() {
            assert_eq!(
                (s.seq, s.sent_ns, s.t_s),
                (k as u64, 103_000_000 + k as u64 * 1_000_000, k as f64 * 0.1)
            );
        }
        assert_eq!(new[0].x, pair.samples()[0].x, "from the initial state");
        assert_eq!(new[0].plant_mode, PlantMode::Initial);
        assert_eq!(pair.plant().counters().commands_ok, 101);
        assert_eq!(pair.controller().counters().sessions, 2);
        assert_eq!(pair.accepted()[r.first_accepted].seq, 0);
    }

    #[test]
    fn a_zero_period_is_refused() {
        let (p, c) = configs(1.0);
        let mut spec = PairSpec::from_configs(&p, &c, None);
        spec.controller_period_ns = 0;
        let e = Pair::new(
            p.core(None, 0),
            ControllerSetup::new("c.json", c).unwrap().core(None, 0),
            spec,
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "controller_period_ns must be > 0 ns");
    }
}
