//! The live trend page's data (issue 24, part 3; the page and its routes: `runtime::http::trend`):
//! a ring of the last ten minutes of the loop, fed on the tokio side from the same drain of the
//! real-time queues that feeds the control socket's board, and the server-sent events that
//! carry it to the page.
//!
//! The loop sends a tick record every tick (1 kHz); a person's trend needs far fewer points.
//! Records are grouped into buckets of [`BUCKET_NS`] of wall time (at most 10 points per
//! second, whatever the plant's time scale) and each bucket becomes one [`Point`]: the last
//! value of T̂, U, β's sign and the set point in it, the last *new* sample's temperature (none
//! when no sample arrived in it), and the sum of its deadline misses, so that no miss is lost
//! to the downsampling. The flight recorder keeps every tick; this is a view.
//!
//! Bounded everywhere: the ring holds at most [`CAPACITY`] points, the page's clients share
//! one `tokio::sync::broadcast` channel of [`CHANNEL`] frames, and a client that falls that
//! far behind is dropped; its `EventSource` reconnects and starts again from the ring (a
//! resync), so nothing is ever buffered per client without bound.
//!
//! Shared, not copied: the ring's JSON is kept in blocks of [`BLOCK`] points, each made once
//! when it fills and reference-counted (`bytes::Bytes`), so a client's `reset` (and
//! `/trend/data`) is a list of the same blocks every client holds, the points not yet in a
//! block (made once per new point, shared too) and a head of its own of a hundred bytes.
//! Before (issue 34), each client's reset was a copy of the whole ring (0.42 MB full): 1,000
//! stalled clients held 0.42 GB.
//!
//! Nothing here runs on the real-time thread; this module sees only what the drain has
//! already taken off the queues. It uses only core types, so that both the controller's drain
//! (which feeds it) and the HTTP server (which serves it, and uses the controller's module)
//! can use it without a cycle.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bytes::Bytes;
use serde::Serialize;
use tokio::sync::broadcast;

use crate::core::model::cstr::Cstr;
use crate::core::tick::TickRecord;

/// The wall time a page shows, ns: ten minutes.
pub const WINDOW_NS: u64 = 600_000_000_000;
/// One point per this much wall time, ns: 10 points per second.
pub const BUCKET_NS: u64 = 100_000_000;
/// The ring's capacity: the window's buckets.
pub const CAPACITY: usize = (WINDOW_NS / BUCKET_NS) as usize;
/// Frames a client may fall behind before it is dropped: 6.4 s of points at 10 per second.
pub const CHANNEL: usize = 64;
/// Points per shared block of the ring's JSON: 10 s of points, about 7 kB.
pub const BLOCK: usize = 100;
/// How often the status fields go out with the points, ns.
pub const STATUS_EVERY_NS: u64 = 500_000_000;
/// A comment line at least this often when nothing else went out, so a stopped loop still
/// shows the page it is connected, a dead connection is noticed, and the server's idle bound
/// does not close a live one.
pub const KEEPALIVE: Duration = Duration::from_secs(15);

/// The columns of a point as the page receives it, in order.
pub const COLUMNS: [&str; 7] =
    ["unix_ms", "t_measured_k", "t_hat_k", "setpoint_k", "u_cal_cm2_s_k", "beta_sign", "misses"];

/// One bucket of the trend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// Wall time of the bucket's last tick, ms since the Unix epoch.
    pub unix_ms: i64,
    /// The temperature of the last sample that arrived in the bucket, K (None: none did).
    pub t_measured_k: Option<f64>,
    /// T̂ at the bucket's last tick, K (None before the first sample: a prior, no estimate).
    pub t_hat_k: Option<f64>,
    /// The law's set point, K (the newest snapshot's: snapshots carry it, records do not).
    pub setpoint_k: f64,
    /// U in force at the bucket's last tick, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// The sign of β at the bucket's last tick (None: β not defined, before a sample and in
    /// open loop).
    pub beta_sign: Option<i8>,
    /// Deadline misses in the bucket.
    pub misses: u32,
}

impl Serialize for Point {
    /// As a JSON array in the order of [`COLUMNS`]: a tenth of the bytes of an object, and
    /// what the chart takes.
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        (
            self.unix_ms,
            self.t_measured_k,
            self.t_hat_k,
            self.setpoint_k,
            self.u_cal_cm2_s_k,
            self.beta_sign,
            self.misses,
        )
            .serialize(s)
    }
}

/// The bucket being filled.
#[derive(Debug, Clone, Copy)]
struct Open {
    bucket: u64,
    point: Point,
}

/// The downsampler: tick records in, closed points out. Pure: it takes every time as an
/// argument.
#[derive(Debug)]
pub struct Buckets {
    model: Cstr,
    /// Unix time minus monotonic time, ns, read once: points carry wall time for the page's
    /// axis, records carry monotonic time.
    mono_to_unix_ns: i128,
    setpoint_k: f64,
    open: Option<Open>,
}

impl Buckets {
    /// For the loop's `model`, its configured set point `setpoint_k`, and the clocks' offset
    /// `mono_to_unix_ns` (Unix time − monotonic time).
    pub fn new(model: Cstr, setpoint_k: f64, mono_to_unix_ns: i128) -> Buckets {
        Buckets { model, mono_to_unix_ns, setpoint_k, open: None }
    }

    /// The set point now (from a snapshot), for the points from here on.
    pub fn handle_setpoint(&mut self, setpoint_k: f64) {
        if setpoint_k.is_finite() {
            self.setpoint_k = setpoint_k;
            if let Some(o) = &mut self.open {
                o.point.setpoint_k = setpoint_k;
            }
        }
    }

    /// Take a tick record; the bucket it closed, if it is the first of a new one.
    pub fn handle_record(&mut self, r: &TickRecord) -> Option<Point> {
        let woke = r.timing.woke_ns;
        let bucket = woke / BUCKET_NS;
        let closed = match self.open {
            Some(o) if o.bucket != bucket => self.open.take().map(|o| o.point),
            _ => None,
        };
        let sample = r.sample;
        let fresh = r.new_samples > 0;
        let unix_ms = ((woke as i128 + self.mono_to_unix_ns) / 1_000_000) as i64;
        let est = sample.map(|_| self.model.temperature(r.estimate.x[1]));
        let sign = r.beta.is_finite().then_some(if r.beta > 0.0 {
            1
        } else if r.beta < 0.0 {
            -1
        } else {
            0
        });
        let setpoint_k = self.setpoint_k;
        let o = self.open.get_or_insert(Open {
            bucket,
            point: Point {
                unix_ms,
                t_measured_k: None,
                t_hat_k: None,
                setpoint_k,
                u_cal_cm2_s_k: r.u_cal_cm2_s_k,
                beta_sign: None,
                misses: 0,
            },
        });
        let p = &mut o.point;
        p.unix_ms = unix_ms;
        if fresh && let Some(s) = sample {
            p.t_measured_k = Some(s.temperature_k);
        }
        p.t_hat_k = est.filter(|t| t.is_finite());
        p.u_cal_cm2_s_k = r.u_cal_cm2_s_k;
        p.beta_sign = sign;
        p.misses += u32::from(r.outcome.missed);
        closed
    }
}

/// A closed block of the ring: the JSON of [`BLOCK`] points, made once.
#[derive(Debug, Clone)]
struct Block {
    /// The points' JSON arrays, each followed by a comma.
    json: Bytes,
    /// Where each point's JSON starts in `json`.
    starts: Vec<u32>,
    /// Points dropped from its front (out of the window).
    dropped: usize,
}

/// The last [`WINDOW_NS`] of points, at most [`CAPACITY`], with their JSON in shared blocks.
#[derive(Debug, Default)]
pub struct Ring {
    points: VecDeque<Point>,
    /// The oldest points' JSON, [`BLOCK`] to a block (less the dropped ones of the first).
    blocks: VecDeque<Block>,
    /// Points covered by `blocks`; the rest (fewer than [`BLOCK`]) are open.
    covered: usize,
    /// The open points' JSON, made once after each push (None: not made yet).
    open_json: Option<Bytes>,
}

impl Ring {
    /// Add the newest point, dropping what fell out of the window.
    pub fn push(&mut self, p: Point) {
        if self.points.len() == CAPACITY {
            self.pop_front();
        }
        let oldest = p.unix_ms - (WINDOW_NS / 1_000_000) as i64;
        while self.points.front().is_some_and(|q| q.unix_ms <= oldest) {
            self.pop_front();
        }
        self.points.push_back(p);
        self.open_json = None;
        if self.points.len() - self.covered == BLOCK {
            let mut json = Vec::with_capacity(BLOCK * 72);
            let mut starts = Vec::with_capacity(BLOCK);
            for q in self.points.range(self.covered..) {
                starts.push(json.len() as u32);
                let _ = serde_json::to_writer(&mut json, q);
                json.push(b',');
            }
            self.blocks.push_back(Block { json: Bytes::from(json), starts, dropped: 0 });
            self.covered += BLOCK;
        }
    }

    fn pop_front(&mut self) {
        if self.points.pop_front().is_none() {
            return;
        }
        match self.blocks.front_mut() {
            Some(b) => {
                b.dropped += 1;
                self.covered -= 1;
                if b.dropped == BLOCK {
                    self.blocks.pop_front();
                }
            }
            None => self.open_json = None,
        }
    }

    /// The JSON of every point, oldest first, comma-separated (without the brackets): the
    /// shared blocks (sliced, never copied) and the open points' JSON (made once per push).
    pub fn json_pieces(&mut self) -> Vec<Bytes> {
        let open = match &self.open_json {
            Some(j) => j.clone(),
            None => {
                let mut json = Vec::with_capacity((self.points.len() - self.covered) * 72);
                for (i, q) in self.points.range(self.covered..).enumerate() {
                    if i > 0 {
                        json.push(b',');
                    }
                    let _ = serde_json::to_writer(&mut json, q);
                }
                let j = Bytes::from(json);
                self.open_json = Some(j.clone());
                j
            }
        };
        let mut pieces = Vec::with_capacity(self.blocks.len() + 1);
        let n = self.blocks.len();
        for (i, b) in self.blocks.iter().enumerate() {
            let from = b.starts[b.dropped] as usize;
            // The last block's trailing comma only when open points follow it.
            let to = if i + 1 == n && open.is_empty() { b.json.len() - 1 } else { b.json.len() };
            pieces.push(b.json.slice(from..to));
        }
        if !open.is_empty() {
            pieces.push(open);
        }
        pieces
    }

    /// The points, oldest first.
    pub fn points(&self) -> impl ExactSizeIterator<Item = &Point> {
        self.points.iter()
    }

    /// How many.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// None yet.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// One server-sent event: `event: NAME` and its JSON on one `data:` line (JSON has no raw
/// line breaks).
fn event(name: &str, json: &str) -> String {
    format!("event: {name}\ndata: {json}\n\n")
}

/// The JSON of a `points` event: `{"points": [...], "status": {...}}`. `status` is JSON
/// already (ours: serde's output).
fn frame_json<'a>(points: impl Iterator<Item = &'a Point>, status: Option<&str>) -> String {
    let mut out = String::with_capacity(64 + 64 * points.size_hint().0);
    out.push_str(r#"{"points":["#);
    for (i, p) in points.enumerate() {
        if i > 0 {
            out.push(',');
        }
        out.push_str(&serde_json::to_string(p).unwrap_or_default());
    }
    out.push(']');
    if let Some(s) = status {
        out.push_str(r#","status":"#);
        out.push_str(s);
    }
    out.push('}');
    out
}

#[derive(Debug)]
struct Inner {
    ring: Ring,
    /// The newest status, as JSON (`null` before the first): shared by every reset.
    status: Bytes,
}

/// What the drain and the page's routes share: the ring, the newest status, and the channel
/// of frames. Cloned into every route; the drain is its one writer.
#[derive(Debug, Clone)]
pub struct Trend {
    inner: Arc<Mutex<Inner>>,
    tx: broadcast::Sender<Bytes>,
}

impl Default for Trend {
    fn default() -> Self {
        Trend::new()
    }
}

impl Trend {
    /// An empty trend.
    pub fn new() -> Trend {
        let (tx, _) = broadcast::channel(CHANNEL);
        let inner = Inner { ring: Ring::default(), status: Bytes::from_static(b"null") };
        Trend { inner: Arc::new(Mutex::new(inner)), tx }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Add the closed `points` and, when given, the newest `status` (its JSON object), and
    /// send them to every client as one `points` event. Nothing goes out when both are empty.
    pub fn publish(&self, points: &[Point], status: Option<String>) {
        let status = status.filter(|s| s.starts_with('{') && s.ends_with('}'));
        if points.is_empty() && status.is_none() {
            return;
        }
        let mut inner = self.lock();
        for p in points {
            inner.ring.push(*p);
        }
        // Built and sent under the lock, so that a client subscribing meanwhile gets each
        // point exactly once: in its reset or in a frame after it.
        if self.tx.receiver_count() > 0 {
            let json = frame_json(points.iter(), status.as_deref());
            let _ = self.tx.send(Bytes::from(event("points", &json)));
        }
        if let Some(s) = status {
            inner.status = Bytes::from(s);
        }
    }

    /// The whole ring and the newest status, as the JSON of a `reset` event (and of
    /// `/trend/data`), in pieces: the ring's shared blocks between a head and a tail.
    pub fn reset_pieces(&self) -> Vec<Bytes> {
        self.reset_of(&mut self.lock(), "", "")
    }

    /// The same as one string (for tests and small rings).
    pub fn reset_json(&self) -> String {
        let pieces = self.reset_pieces();
        String::from_utf8_lossy(&pieces.concat()).into_owned()
    }

    /// The pieces of a reset, `before` and `after` around its JSON. The head is the only
    /// piece made for the caller alone: the event streams open (for an operator, and a test,
    /// to see that stuck ones go), the columns and the window.
    fn reset_of(&self, inner: &mut Inner, before: &str, after: &'static str) -> Vec<Bytes> {
        let head = format!(
            r#"{before}{{"clients":{},"columns":{},"window_s":{},"points":["#,
            self.tx.receiver_count(),
            serde_json::to_string(&COLUMNS).unwrap_or_default(),
            WINDOW_NS / 1_000_000_000
        );
        let mut pieces = vec![Bytes::from(head)];
        pieces.extend(inner.ring.json_pieces());
        pieces.push(Bytes::from_static(br#"],"status":"#));
        pieces.push(inner.status.clone());
        pieces.push(Bytes::from_static(b"}"));
        if !after.is_empty() {
            pieces.push(Bytes::from_static(after.as_bytes()));
        }
        pieces
    }

    /// Points in the ring now.
    pub fn len(&self) -> usize {
        self.lock().ring.len()
    }

    /// None yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Clients subscribed now.
    pub fn clients(&self) -> usize {
        self.tx.receiver_count()
    }

    /// A new client: its first event (the `reset`) and its subscription to what follows, a
    /// keepalive after `keepalive` (at most [`KEEPALIVE`]) without a frame.
    pub fn subscribe(&self, keepalive: Duration) -> Subscription {
        let mut inner = self.lock();
        let rx = self.tx.subscribe();
        let first = self.reset_of(&mut inner, "retry: 2000\nevent: reset\ndata: ", "\n\n");
        Subscription { first: first.into(), rx, ended: false, keepalive: keepalive.min(KEEPALIVE) }
    }
}

/// One page's stream of events.
#[derive(Debug)]
pub struct Subscription {
    /// The reset's pieces still to send.
    first: VecDeque<Bytes>,
    rx: broadcast::Receiver<Bytes>,
    ended: bool,
    keepalive: Duration,
}

/// What a subscription's stream gives next.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Next {
    /// A piece of the client's `reset`, the ring it starts from: sent as the client takes
    /// it (the pieces are shared; a client slow to take them holds no copy).
    Reset(Bytes),
    /// Bytes to send.
    Send(Bytes),
    /// The stream ends: the loop stopped, or this client fell [`CHANNEL`] frames behind and
    /// is dropped (its page reconnects and resyncs).
    End,
}

impl Subscription {
    /// Pieces of the reset are still to come.
    pub fn resetting(&self) -> bool {
        !self.first.is_empty()
    }

    /// The bytes of the reset still to come.
    pub fn reset_bytes(&self) -> u64 {
        self.first.iter().map(|b| b.len() as u64).sum()
    }

    /// The next bytes for the client: its reset first, then every frame; a keepalive comment
    /// when none came for the keepalive time.
    pub async fn next(&mut self) -> Next {
        if let Some(f) = self.first.pop_front() {
            return Next::Reset(f);
        }
        if self.ended {
            return Next::End;
        }
        match tokio::time::timeout(self.keepalive, self.rx.recv()).await {
            Ok(Ok(frame)) => Next::Send(frame),
            Ok(Err(broadcast::error::RecvError::Lagged(n))) => {
                tracing::info!(
                    frames_missed = n,
                    "trend page: a client fell behind the live events; dropped (it reconnects \
                     and starts again from the ring)"
                );
                self.ended = true;
                Next::End
            }
            Ok(Err(broadcast::error::RecvError::Closed)) => {
                self.ended = true;
                Next::End
            }
            Err(_) => Next::Send(Bytes::from_static(b": keepalive\n\n")),
        }
    }
}

/// Fill `trend`'s ring with `n` points, 0.1 s apart up to `now_unix_ms`, of the size real
/// ones have (full-precision temperatures): what ten minutes of running leave, for a test of
/// the endpoint with a full ring (`TestHooks::trend_prefill_points`).
pub fn prefill(trend: &Trend, n: usize, now_unix_ms: i64) {
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    let mut noise = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let points: Vec<Point> = (0..n)
        .map(|i| Point {
            unix_ms: now_unix_ms - (n - i) as i64 * (BUCKET_NS / 1_000_000) as i64,
            t_measured_k: Some(460.91 + 90.0 * noise()),
            t_hat_k: Some(460.91 + 2.0 * noise()),
            setpoint_k: 460.91,
            u_cal_cm2_s_k: if noise() > 0.0 { 0.0015 } else { 0.0 },
            beta_sign: Some(if noise() > 0.0 { 1 } else { -1 }),
            misses: 0,
        })
        .collect();
    trend.publish(&points, None);
}

/// The drain's end: the downsampler, and when the status goes out next.
#[derive(Debug)]
pub struct Feeder {
    buckets: Buckets,
    closed: Vec<Point>,
    trend: Trend,
    status_due_ns: u64,
}

impl Feeder {
    /// A feeder of `trend` from the loop's records.
    pub fn new(trend: Trend, buckets: Buckets) -> Feeder {
        Feeder { buckets, closed: Vec::with_capacity(16), trend, status_due_ns: 0 }
    }

    /// Take a tick record.
    pub fn handle_record(&mut self, r: &TickRecord) {
        if let Some(p) = self.buckets.handle_record(r) {
            self.closed.push(p);
        }
    }

    /// Take the set point of a snapshot.
    pub fn handle_setpoint(&mut self, setpoint_k: f64) {
        self.buckets.handle_setpoint(setpoint_k);
    }

    /// After a drain at monotonic `now_ns`: publish the points it closed, and the status
    /// (made by `status`, only when due) every [`STATUS_EVERY_NS`].
    pub fn publish(&mut self, now_ns: u64, status: impl FnOnce() -> String) {
        let status = (now_ns >= self.status_due_ns).then(|| {
            self.status_due_ns = now_ns + STATUS_EVERY_NS;
            status()
        });
        self.trend.publish(&self.closed, status);
        self.closed.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::controller::LastSample;
    use crate::core::deadline::{TickOutcome, TickTiming};
    use crate::core::estimator::Estimate;
    use crate::core::model::cstr::CstrPhysical;
    use crate::core::protocol::Mode;

    fn model() -> Cstr {
        CstrPhysical::default().groups()
    }

    fn record(
        tick: u64,
        woke_ns: u64,
        sample_k: Option<f64>,
        fresh: bool,
        missed: bool,
    ) -> TickRecord {
        let m = model();
        TickRecord {
            tick,
            timing: TickTiming {
                scheduled_ns: woke_ns,
                woke_ns,
                sent_ns: woke_ns,
                finished_ns: woke_ns,
            },
            outcome: TickOutcome { missed, ..TickOutcome::default() },
            skipped: 0,
            new_samples: u32::from(fresh),
            rejected: 0,
            sample: sample_k.map(|t| LastSample {
                seq: tick,
                plant_time_s: tick as f64 * 0.1,
                temperature_k: t,
                innovation_k: 0.0,
            }),
            estimate: Estimate {
                x: [0.0, m.x2_of_temperature(461.0)],
                params: [0.0; 3],
                n_params: 0,
                p_diag: Default::default(),
                measurement_sd_k: 1.0,
            },
            beta: -0.5,
            u_cal_cm2_s_k: 1e-3,
            mode: Mode::Normal,
            reasons: 0,
        }
    }

    #[test]
    fn a_bucket_is_one_point_of_its_last_values_and_the_sum_of_its_misses() {
        let mut b = Buckets::new(model(), 460.91, 1_000_000_000_000);
        // Ticks 1 ms apart from t = 10 s: the first 100 land in one bucket.
        let t0 = 10 * 1_000_000_000;
        let mut closed = vec![];
        for i in 0..250u64 {
            let fresh = i % 40 == 0;
            let r = record(i, t0 + i * 1_000_000, Some(400.0 + i as f64), fresh, i % 30 == 0);
            closed.extend(b.handle_record(&r));
        }
        assert_eq!(closed.len(), 2, "250 ms of ticks close two 100 ms buckets");
        let p = closed[0];
        // The last tick of the first bucket woke at 10.099 s; the offset moves it to Unix time.
        assert_eq!(p.unix_ms, 1_000_000 + 10_099);
        assert_eq!(p.t_measured_k, Some(480.0), "the last fresh sample in it: tick 80");
        assert!((p.t_hat_k.unwrap() - 461.0).abs() < 1e-9);
        assert_eq!((p.beta_sign, p.u_cal_cm2_s_k, p.setpoint_k), (Some(-1), 1e-3, 460.91));
        assert_eq!(p.misses, 4, "ticks 0, 30, 60, 90");
        assert_eq!(closed[1].misses, 3, "ticks 120, 150, 180");
        assert_eq!(closed[1].t_measured_k, Some(560.0), "tick 160");
    }

    #[test]
    fn no_sample_means_no_measured_point_and_no_estimate() {
        let mut b = Buckets::new(model(), 460.91, 0);
        b.handle_record(&record(0, 0, None, false, false));
        let mut r = record(1, BUCKET_NS, Some(470.0), false, false);
        r.beta = f64::NAN;
        let p = b.handle_record(&r).unwrap();
        assert_eq!((p.t_measured_k, p.t_hat_k), (None, None));
        b.handle_setpoint(450.0);
        let p = b.handle_record(&record(2, 2 * BUCKET_NS, None, false, false)).unwrap();
        assert_eq!(p.t_measured_k, None, "a sample seen before, none new in the bucket");
        assert!(p.t_hat_k.is_some());
        assert_eq!((p.beta_sign, p.setpoint_k), (None, 450.0));
    }

    fn point(unix_ms: i64) -> Point {
        Point {
            unix_ms,
            t_measured_k: None,
            t_hat_k: Some(460.0),
            setpoint_k: 460.91,
            u_cal_cm2_s_k: 5e-4,
            beta_sign: Some(1),
            misses: 0,
        }
    }

    #[test]
    fn the_ring_keeps_ten_minutes_and_never_more_than_its_capacity() {
        let mut r = Ring::default();
        for i in 0..(CAPACITY as i64 + 500) {
            r.push(point(i * 100));
        }
        assert_eq!(r.len(), CAPACITY);
        assert_eq!(r.points().next().unwrap().unix_ms, 500 * 100);
        // A jump of the clock by more than the window leaves the newest point alone.
        r.push(point(10_000_000));
        assert_eq!(r.len(), 1);
        // Ten points a second for longer than the window: the ring holds the window.
        let mut r = Ring::default();
        for i in 0..(2 * CAPACITY as i64) {
            r.push(point(i * 50));
        }
        let span = r.points().last().unwrap().unix_ms - r.points().next().unwrap().unix_ms;
        assert!(span < 600_000 && r.len() <= CAPACITY, "{span} {}", r.len());
    }

    #[test]
    fn a_point_is_an_array_in_the_order_of_the_columns() {
        let p = Point { t_measured_k: Some(455.5), ..point(1_700_000_000_123) };
        assert_eq!(
            serde_json::to_string(&p).unwrap(),
            "[1700000000123,455.5,460.0,460.91,0.0005,1,0]"
        );
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_client_gets_the_ring_then_each_point_once_and_a_laggard_is_dropped() {
        let t = Trend::new();
        t.publish(&[point(1), point(2)], Some(r#"{"mode":"auto"}"#.into()));
        let mut s = t.subscribe(KEEPALIVE);
        let first = reset(&mut s).await;
        assert!(
            first.starts_with("retry: 2000\nevent: reset\ndata: {\"clients\":1,\"columns\":["),
            "{first}"
        );
        assert!(
            first.contains(r#""points":[[1,"#) && first.contains(r#""status":{"mode":"auto"}"#)
        );
        assert!(first.ends_with("}\n\n"));
        t.publish(&[point(3)], None);
        let Next::Send(f) = s.next().await else { panic!("no frame") };
        assert_eq!(
            &f[..],
            b"event: points\ndata: {\"points\":[[3,null,460.0,460.91,0.0005,1,0]]}\n\n"
        );
        assert_eq!(t.len(), 3);
        // One that never reads falls more than the channel behind: dropped, not buffered.
        let mut slow = t.subscribe(KEEPALIVE);
        let _ = reset(&mut slow).await;
        for i in 0..(CHANNEL as i64 + 10) {
            t.publish(&[point(10 + i)], None);
        }
        assert_eq!(slow.next().await, Next::End);
        assert_eq!(slow.next().await, Next::End);
        assert_eq!(t.clients(), 2, "s and slow still hold receivers until dropped");
        drop(slow);
        assert_eq!(t.clients(), 1);
        // A new client after all that resyncs from the ring.
        let mut again = t.subscribe(KEEPALIVE);
        let first = reset(&mut again).await;
        assert!(first.contains(&format!("[{},", 10 + CHANNEL as i64 + 9)));
    }

    /// The ring and the reset as they were before issue 34 (831b5a0's `Ring::push`,
    /// `frame_json` and `reset_of`, verbatim but for their names): one copy of the whole
    /// ring's JSON per reset. The reference the shared blocks must equal byte for byte.
    mod before_issue_34 {
        use super::super::{CAPACITY, COLUMNS, Point, WINDOW_NS};
        use std::collections::VecDeque;

        pub fn push(points: &mut VecDeque<Point>, p: Point) {
            if points.len() == CAPACITY {
                points.pop_front();
            }
            let oldest = p.unix_ms - (WINDOW_NS / 1_000_000) as i64;
            while points.front().is_some_and(|q| q.unix_ms <= oldest) {
                points.pop_front();
            }
            points.push_back(p);
        }

        fn frame_json<'a>(
            reset: bool,
            points: impl Iterator<Item = &'a Point>,
            status: Option<&str>,
        ) -> String {
            let mut out = String::with_capacity(64 + 64 * points.size_hint().0);
            out.push('{');
            if reset {
                out.push_str(r#""columns":"#);
                out.push_str(&serde_json::to_string(&COLUMNS).unwrap_or_default());
                out.push_str(&format!(r#","window_s":{},"#, WINDOW_NS / 1_000_000_000));
            }
            out.push_str(r#""points":["#);
            for (i, p) in points.enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&serde_json::to_string(p).unwrap_or_default());
            }
            out.push(']');
            if let Some(s) = status {
                out.push_str(r#","status":"#);
                out.push_str(s);
            }
            out.push('}');
            out
        }

        pub fn reset_json(points: &VecDeque<Point>, status: &str, clients: usize) -> String {
            let mut json = frame_json(true, points.iter(), Some(status));
            json.insert_str(1, &format!(r#""clients":{clients},"#));
            json
        }
    }

    /// Issue 34, point 3: a reset made of the ring's shared blocks is the JSON the old copy
    /// was, byte for byte, through every way the ring changes: filling, a block closing, the
    /// window rolling on point by point, a gap that drops part of a block or several, one
    /// that drops everything; points of every shape (no sample, full-precision floats, no
    /// β); with and without a status. As `/trend/data` and as the events' first event.
    #[tokio::test(flavor = "current_thread")]
    async fn a_reset_of_shared_blocks_is_the_old_copys_json_byte_for_byte() {
        let t = Trend::new();
        let mut old = VecDeque::new();
        let mut status = "null".to_string();
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut noise = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut now = 1_766_620_800_000i64;
        let mut checked = 0;
        for i in 0..(CAPACITY + 3 * BLOCK + 450) {
            now += match i {
                // A gap of 4 min: the oldest 2,400 points go, whole blocks and part of one.
                7000 => 240_000 + 37,
                // One past the window: everything goes.
                7200 => 600_001,
                _ => 100,
            };
            let p = Point {
                unix_ms: now,
                t_measured_k: (i % 7 != 3).then(|| 460.91 + 90.0 * noise()),
                t_hat_k: (i > 5).then(|| 460.91 + 2.0 * noise()),
                setpoint_k: if i < 5000 { 460.91 } else { 470.0 + noise() },
                u_cal_cm2_s_k: if noise() > 0.0 { 0.0015 } else { 1.234_567_890_123e-4 },
                beta_sign: match i % 5 {
                    0 => None,
                    1 | 2 => Some(1),
                    _ => Some(-1),
                },
                misses: (i % 11 == 0) as u32 * 3,
            };
            let st = (i % 13 == 0).then(|| format!(r#"{{"mode":"auto","i":{i}}}"#));
            t.publish(&[p], st.clone());
            before_issue_34::push(&mut old, p);
            if let Some(s) = st {
                status = s;
            }
            let near_change = [BLOCK, CAPACITY, 7000, 7200].iter().any(|c| i.abs_diff(*c) < 3);
            if i < 2 * BLOCK + 5 || near_change || i % 97 == 0 {
                let want = before_issue_34::reset_json(&old, &status, 0);
                assert_eq!(t.reset_json(), want, "as /trend/data after {i} points");
                let mut s = t.subscribe(KEEPALIVE);
                let want = format!(
                    "retry: 2000\nevent: reset\ndata: {}\n\n",
                    before_issue_34::reset_json(&old, &status, 1)
                );
                assert_eq!(reset(&mut s).await, want, "as the first event after {i} points");
                checked += 1;
            }
        }
        assert_eq!(t.len(), old.len());
        assert!(checked > 250, "{checked}");
    }

    /// A subscription's reset, its pieces joined.
    async fn reset(s: &mut Subscription) -> String {
        let mut all = Vec::new();
        while s.resetting() {
            let Next::Reset(b) = s.next().await else { panic!("not a piece of the reset") };
            all.extend_from_slice(&b);
        }
        String::from_utf8(all).unwrap()
    }

    /// Issue 34, point 3: every stalled client held a copy of the whole ring (0.42 MB full).
    /// The ring's JSON is in shared blocks: each client's reset holds the same bytes, and
    /// says exactly the points of the ring, however many have fallen out of its window.
    #[tokio::test(flavor = "current_thread")]
    async fn every_reset_shares_the_rings_blocks_and_says_exactly_its_points() {
        let t = Trend::new();
        for n in [0usize, 1, BLOCK - 1, BLOCK, BLOCK + 1, 3 * BLOCK + 7] {
            let mut r = Ring::default();
            for i in 0..n {
                r.push(point(i as i64 * 100));
            }
            let want: Vec<String> = r.points().map(|p| serde_json::to_string(p).unwrap()).collect();
            assert_eq!(String::from_utf8(r.json_pieces().concat()).unwrap(), want.join(","), "{n}");
        }
        // A full ring that has rolled on: points dropped from the first block's front.
        let mut r = Ring::default();
        for i in 0..(CAPACITY + 2 * BLOCK + 37) as i64 {
            r.push(point(i * 100));
        }
        assert_eq!(r.len(), CAPACITY);
        let want: Vec<String> = r.points().map(|p| serde_json::to_string(p).unwrap()).collect();
        let pieces = r.json_pieces();
        assert_eq!(String::from_utf8(pieces.concat()).unwrap(), want.join(","));
        assert!(pieces.len() <= CAPACITY / BLOCK + 2, "{} pieces", pieces.len());
        // Two clients of a full ring: the same blocks, not copies.
        for i in 0..CAPACITY as i64 {
            t.publish(&[point(i * 100)], None);
        }
        let (mut a, mut b) = (t.subscribe(KEEPALIVE), t.subscribe(KEEPALIVE));
        let (mut pa, mut pb) = (Vec::new(), Vec::new());
        while a.resetting() {
            let (Next::Reset(x), Next::Reset(y)) = (a.next().await, b.next().await) else {
                panic!()
            };
            pa.push(x);
            pb.push(y);
        }
        let shared: usize = pa
            .iter()
            .zip(&pb)
            .filter(|(x, y)| x.as_ptr() == y.as_ptr())
            .map(|(x, _)| x.len())
            .sum();
        let all: usize = pa.iter().map(|x| x.len()).sum();
        assert!(all > 200_000, "a full ring: {all} bytes");
        assert!(all - shared < 300, "only the head is a client's own: {} of {all}", all - shared);
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_quiet_stream_sends_keepalives() {
        let t = Trend::new();
        let mut s = t.subscribe(Duration::from_millis(10));
        let _ = reset(&mut s).await;
        assert_eq!(s.next().await, Next::Send(Bytes::from_static(b": keepalive\n\n")));
    }

    #[test]
    fn nothing_is_built_for_no_clients_and_a_bad_status_is_left_out() {
        let t = Trend::new();
        t.publish(&[], None);
        assert!(t.is_empty());
        t.publish(&[point(5)], Some("not json".into()));
        let j = t.reset_json();
        assert!(j.contains(r#""status":null"#), "{j}");
        let v: serde_json::Value = serde_json::from_str(&j).unwrap();
        assert_eq!((v["window_s"].as_u64(), v["clients"].as_u64()), (Some(600), Some(0)));
        assert_eq!(v["columns"][0], "unix_ms");
        assert_eq!(v["points"][0][0], 5);
    }
}
