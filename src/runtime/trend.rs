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

/// The last [`WINDOW_NS`] of points, at most [`CAPACITY`].
#[derive(Debug, Default)]
pub struct Ring {
    points: VecDeque<Point>,
}

impl Ring {
    /// Add the newest point, dropping what fell out of the window.
    pub fn push(&mut self, p: Point) {
        if self.points.len() == CAPACITY {
            self.points.pop_front();
        }
        let oldest = p.unix_ms - (WINDOW_NS / 1_000_000) as i64;
        while self.points.front().is_some_and(|q| q.unix_ms <= oldest) {
            self.points.pop_front();
        }
        self.points.push_back(p);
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

/// The JSON of an event: `{"points": [...], "status": {...}}`, with the column names and the
/// window first in a `reset`. `status` is JSON already (ours: serde's output).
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

#[derive(Debug)]
struct Inner {
    ring: Ring,
    /// The newest status, as JSON (`null` before the first).
    status: String,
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
        let inner = Inner { ring: Ring::default(), status: "null".into() };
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
            let json = frame_json(false, points.iter(), status.as_deref());
            let _ = self.tx.send(Bytes::from(event("points", &json)));
        }
        if let Some(s) = status {
            inner.status = s;
        }
    }

    /// The whole ring and the newest status, as the JSON of a `reset` event (and of
    /// `/trend/data`).
    pub fn reset_json(&self) -> String {
        self.reset_of(&self.lock())
    }

    fn reset_of(&self, inner: &Inner) -> String {
        let mut json = frame_json(true, inner.ring.points(), Some(&inner.status));
        // The event streams open, for an operator (and a test) to see that stuck ones go.
        json.insert_str(1, &format!(r#""clients":{},"#, self.tx.receiver_count()));
        json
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
        let inner = self.lock();
        let rx = self.tx.subscribe();
        let first = format!("retry: 2000\n{}", event("reset", &self.reset_of(&inner)));
        Subscription { first: Some(first), rx, ended: false, keepalive: keepalive.min(KEEPALIVE) }
    }
}

/// One page's stream of events.
#[derive(Debug)]
pub struct Subscription {
    first: Option<String>,
    rx: broadcast::Receiver<Bytes>,
    ended: bool,
    keepalive: Duration,
}

/// What a subscription's stream gives next.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Next {
    /// Bytes to send.
    Send(Bytes),
    /// The stream ends: the loop stopped, or this client fell [`CHANNEL`] frames behind and
    /// is dropped (its page reconnects and resyncs).
    End,
}

impl Subscription {
    /// The next bytes for the client: its reset first, then every frame; a keepalive comment
    /// when none came for the keepalive time.
    pub async fn next(&mut self) -> Next {
        if let Some(f) = self.first.take() {
            return Next::Send(Bytes::from(f));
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
        let Next::Send(first) = s.next().await else { panic!("no reset") };
        let first = String::from_utf8(first.to_vec()).unwrap();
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
        let _ = slow.next().await;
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
        let Next::Send(first) = again.next().await else { panic!() };
        let first = String::from_utf8(first.to_vec()).unwrap();
        assert!(first.contains(&format!("[{},", 10 + CHANNEL as i64 + 9)));
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_quiet_stream_sends_keepalives() {
        let t = Trend::new();
        let mut s = t.subscribe(Duration::from_millis(10));
        assert!(matches!(s.next().await, Next::Send(_)), "the reset");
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
