//! The HTTP endpoint in-process (the fast tier's; tests/it/metrics.rs has it in the daemons,
//! scraped by a real Prometheus): `Router::route` fed a synthetic `Published` (a board, tallies
//! and recorder bytes of our own making, the board's snapshot and tick record from the
//! daemon's own loop run on a virtual clock), so that every series `/metrics` exports is
//! checked against the exact figure it mirrors; and the server itself (`http::bind`,
//! `http::serve`) on a port of its own in this process, against bad requests and clients that
//! never send, read slowly or flood it. As linkerd2-proxy tests its admin routes: the handler
//! and the server without the daemon around them.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::AtomicU64;

use cstrctl::core::controller::FailSafeReasons;
use cstrctl::core::plant::PlantMode;
use cstrctl::core::protocol::{self, MAX_DATAGRAM, Reject, Sample};
use cstrctl::runtime::controller::ctl::Board;
use cstrctl::runtime::controller::rt_loop::Snapshot;
use cstrctl::runtime::controller::virtual_rt::VirtualClock;
use cstrctl::runtime::controller::{ControllerSetup, Published, Tallies, build_loop};
use cstrctl::runtime::http::{self, Reply, ReplyBody, Req, Router};
use cstrctl::runtime::net::HttpSpec;
use cstrctl::runtime::plant::{PlantConfig, PlantView};
use cstrctl::runtime::stats::Buckets;
use hyper::HeaderMap;

use crate::metrics::{CONTROLLER_SERIES, PLANT_SERIES, check_refusals, get, value};

const MS: u64 = 1_000_000;
const REACTOR: &str = "in-process";

/// The controller's setup of these tests: the shipped config (the alarms, the consistency
/// monitor and the recorder on: their series are exported only then), this test's `reactor`
/// label.
fn setup() -> ControllerSetup {
    let shipped = crate::support::repo_file("config/controller.json");
    let mut cfg = ControllerSetup::load(&shipped).unwrap().into_config();
    assert!(cfg.alarms.enabled && cfg.recorder.enabled && cfg.filter.consistency.is_some());
    // Nothing is bound or written here: the loop runs on a virtual socket, the recorder's
    // queue is not attached, the router is called or served on a port of its own.
    cfg.http.reactor = REACTOR.into();
    ControllerSetup::new("c.json", cfg).unwrap()
}

/// What the daemon's loop left after `ticks` ticks on a virtual clock fed `samples` samples
/// (one per 1 ms, 460–466 K), a copy of every 100th (a replay) and every 250th datagram sent
/// from a stranger's address: the last snapshot, the last tick record, and the tallies of
/// every record (as the drain counts them); and the replays and strangers the loop read.
fn loop_run(ticks: u64, samples: u64) -> (Snapshot, Board, Tallies, u64, u64) {
    let setup = setup();
    let cfg = setup.config().clone();
    let (clock, mut socket) = VirtualClock::with_socket(0);
    let stranger: SocketAddr = ([127, 0, 0, 77], 4242).into();
    let mut buf = [0u8; MAX_DATAGRAM];
    let (mut replays, mut strangers) = (0, 0);
    for k in 0..samples {
        let at = k * MS + 300_000;
        let s = Sample {
            seq: k,
            plant_time_s: k as f64 * 0.1,
            temperature_k: 460.0 + (k % 7) as f64,
            sent_unix_ns: clock.unix_at(at),
        };
        let n = protocol::encode_sample(&s, None, &mut buf);
        socket.deliver(at, cfg.plant, &buf[..n]);
        // (Counted if they arrive before the last tick, at `ticks - 1` ms.)
        let read = at + 200_000 < (ticks - 1) * MS;
        if k % 100 == 50 {
            socket.deliver(at + 100_000, cfg.plant, &buf[..n]);
            replays += u64::from(read);
        }
        if k % 250 == 100 {
            socket.deliver(at + 200_000, stranger, &buf[..n]);
            strangers += u64::from(read);
        }
    }
    let core = setup.core(None, 0);
    let (mut rt_loop, mut ends) = build_loop(&setup, clock, socket, None, core);
    rt_loop.socket.stop_after(ticks, rt_loop.stop.clone());
    let exit = rt_loop.run();
    let mut tallies = Tallies::default();
    let mut last = None;
    while let Ok(r) = ends.records.pop() {
        tallies.wakeup.record(r.outcome.wakeup_latency_ns.max(1));
        tallies.exec.record(r.outcome.exec_ns.max(1));
        last = Some(r);
    }
    let s = exit.snapshot;
    let board = Board {
        snapshot: Some(s),
        record: last,
        snapshot_at_ns: 5 * MS,
        now_ns: 255 * MS,
        misses_last_minute: 0,
        misses_total: 0,
        save: Default::default(),
    };
    (s, board, tallies, replays, strangers)
}

/// A `Published` of our own: `board`, `tallies`, and 4096 bytes recorded.
fn published(board: Board, tallies: Tallies) -> Published {
    Published {
        board: tokio::sync::watch::channel(board).1,
        tallies: tokio::sync::watch::channel(tallies).1,
        recorder_bytes: Arc::new(AtomicU64::new(4096)),
        trend: cstrctl::runtime::trend::Trend::new(),
    }
}

/// A GET (or HEAD) of `path` with the header fields `headers`, answered by `router`.
fn route(router: &Router, path: &str, headers: &[(&'static str, &str)], head: bool) -> Reply {
    let mut h = HeaderMap::new();
    for (k, v) in headers {
        h.insert(*k, v.parse().unwrap());
    }
    router.route(&Req { path, query: None, headers: &h, head })
}

fn body(r: &Reply) -> String {
    match &r.body {
        ReplyBody::Full(Some(b)) => String::from_utf8(b.to_vec()).unwrap(),
        other => panic!("not a whole body: {other:?}"),
    }
}

/// Every sample line of a `/metrics` text carries the reactor's label, and none is NaN.
fn check_lines(text: &str) {
    for l in text.lines().filter(|l| !l.starts_with('#') && !l.is_empty()) {
        assert!(l.contains(&format!("reactor=\"{REACTOR}\"")), "{l}");
        assert!(!l.ends_with(" NaN"), "{l}");
    }
}

/// The value of `series`, which must be there.
fn v(text: &str, series: &str) -> f64 {
    value(text, series).unwrap_or_else(|| panic!("no {series} in:\n{text}"))
}

#[test]
fn the_controllers_metrics_are_the_figures_of_the_newest_snapshot_and_record() {
    let (s, board, tallies, replays, strangers) = loop_run(1500, 1600);
    let setup = setup();
    let model = setup.model();
    let router = Router::controller(published(board, tallies), setup);
    assert_eq!(router.reactor, REACTOR);
    let r = route(&router, "/metrics", &[], false);
    assert_eq!(r.status, 200);
    assert!(r.content_type.starts_with("text/plain; version=0.0.4"), "{}", r.content_type);
    assert!(r.no_store, "live data is not cached");
    let text = body(&r);
    check_lines(&text);
    for name in CONTROLLER_SERIES {
        assert!(value(&text, name).is_some(), "no {name} in:\n{text}");
    }
    let info = text.lines().find(|l| l.starts_with("cstrctl_build_info{")).unwrap();
    assert!(info.contains(&format!("version=\"{}\"", env!("CARGO_PKG_VERSION"))), "{info}");
    // The loop's counters, from the snapshot.
    let (c, d, l) = (&s.core, &s.lifetime, &s.looped);
    assert_eq!(v(&text, "cstrctl_ticks_total"), s.ticks as f64);
    assert_eq!(s.ticks, 1500);
    assert_eq!(v(&text, "cstrctl_deadline_misses_total"), d.deadline_misses as f64);
    assert_eq!(v(&text, "cstrctl_missed_cycles_total"), d.missed_cycles as f64);
    assert_eq!(v(&text, "cstrctl_longest_deadline_miss_run"), d.longest_miss_run as f64);
    assert_eq!(v(&text, "cstrctl_ticks_without_new_sample_total"), l.stale_ticks as f64);
    assert_eq!(v(&text, "cstrctl_samples_accepted_total"), c.samples_ok as f64);
    assert!(c.samples_ok > 1400, "{c:?}");
    // A series per reason, each the core's count: the replays and the stranger's datagrams
    // sent, exactly.
    for (reason, n) in c.rejected.iter() {
        let series = format!("cstrctl_samples_rejected_total{{reason=\"{reason}\"");
        assert_eq!(v(&text, &series), n as f64, "{reason}");
    }
    assert_eq!(
        (c.rejected.get(Reject::Replay), c.rejected.get(Reject::Source)),
        (replays, strangers)
    );
    assert!(replays > 0 && strangers > 0);
    for (m, n) in [
        ("cstrctl_filter_failures_total", c.filter_failures),
        ("cstrctl_filter_fail_safes_total", c.filter_fail_safes),
        ("cstrctl_filter_inflations_total", c.consistency_inflations),
        ("cstrctl_filter_gate_restarts_total", c.gate_restarts),
        ("cstrctl_filter_command_gap_restarts_total", c.command_gaps),
        ("cstrctl_filter_operator_resets_total", s.operator.filter_resets),
        ("cstrctl_u_changes_total", c.u_changes),
        ("cstrctl_commands_total", c.commands),
        ("cstrctl_send_errors_total", l.send_errors),
        ("cstrctl_receive_errors_total", l.recv_errors),
        ("cstrctl_tick_records_dropped_total", l.records_dropped),
        ("cstrctl_recorder_events_lost_total", l.recorder_events_lost),
    ] {
        assert_eq!(v(&text, m), n as f64, "{m}");
    }
    // A command per tick, and the final fail-safe one at the stop.
    assert_eq!(c.commands, 1501);
    assert_eq!(v(&text, "cstrctl_recorder_written_bytes_total"), 4096.0);
    assert_eq!(v(&text, "cstrctl_rt_thread_allocations"), 0.0);
    assert_eq!(l.allocations_after_first_tick, Some(0));
    assert_eq!(v(&text, "cstrctl_loop_running_seconds"), l.running_ns as f64 * 1e-9);
    assert_eq!(v(&text, "cstrctl_snapshot_age_seconds"), 0.25);
    // The histograms are the drain's tallies: a count per record, the sum in seconds, and
    // the buckets cumulative up to +Inf.
    for (name, b) in [("wakeup_latency", tallies.wakeup), ("exec_time", tallies.exec)] {
        let h = format!("cstrctl_{name}_seconds");
        assert_eq!(v(&text, &format!("{h}_count")), b.count as f64, "{h}");
        assert_eq!(v(&text, &format!("{h}_sum")), b.sum_ns as f64 * 1e-9, "{h}");
        assert_eq!(v(&text, &format!("{h}_bucket{{le=\"+Inf\"")), b.count as f64, "{h}");
        assert!(b.count > 1000, "{h}: {b:?}");
    }
    // The newest record's sample, estimate, U and β; the set point from the snapshot.
    let rec = board.record.unwrap();
    let sample = rec.sample.unwrap();
    assert_eq!(v(&text, "cstrctl_temperature_measured_kelvin"), sample.temperature_k);
    assert_eq!(v(&text, "cstrctl_last_sample_plant_time_seconds"), sample.plant_time_s);
    let t_hat = model.temperature(rec.estimate.x[1]);
    assert_eq!(v(&text, "cstrctl_temperature_estimate_kelvin"), t_hat);
    let c_hat = model.concentration(rec.estimate.x[0]) * http::metrics::MOL_PER_M3;
    assert_eq!(v(&text, "cstrctl_concentration_estimate_moles_per_cubic_meter"), c_hat);
    let u = rec.u_cal_cm2_s_k * http::metrics::W_PER_M2_K;
    assert_eq!(v(&text, "cstrctl_heat_transfer_coefficient_watts_per_square_meter_kelvin"), u);
    assert_eq!(v(&text, "cstrctl_beta"), rec.beta);
    let sp = s.operator.setpoint;
    assert_eq!(v(&text, "cstrctl_setpoint_temperature_kelvin"), sp.current_k);
    assert_eq!(v(&text, "cstrctl_setpoint_target_temperature_kelvin"), sp.target_k);
    assert_eq!(sp.current_k, crate::support::T_DESIRED_K);
    // One mode, the record's: samples every millisecond, so auto; no fail-safe reason holds;
    // the fail-safe entries are the core's (the start's no_samples).
    assert!(FailSafeReasons::from_bits(rec.reasons).is_empty(), "{rec:?}");
    for (mode, want) in [("auto", 1.0), ("manual", 0.0), ("fail-safe", 0.0)] {
        assert_eq!(v(&text, &format!("cstrctl_mode{{mode=\"{mode}\"")), want, "{mode}");
    }
    for (i, r) in cstrctl::core::controller::FailSafeReason::ALL.iter().enumerate() {
        let entries = format!("cstrctl_fail_safe_entries_total{{reason=\"{}\"", r.as_str());
        assert_eq!(v(&text, &entries), c.fail_safe_entries[i] as f64, "{entries}");
        assert_eq!(v(&text, &format!("cstrctl_fail_safe{{reason=\"{}\"", r.as_str())), 0.0);
    }
    assert_eq!(v(&text, "cstrctl_tripped"), 0.0);
    let alarms = text.lines().filter(|l| l.starts_with("cstrctl_alarm_active{")).count();
    assert_eq!(alarms, s.alarms.iter().count(), "a series per alarm");
    // HEAD: the same reply (hyper sends its head only); OpenMetrics when the scraper asks.
    let h = route(&router, "/metrics", &[], true);
    assert_eq!((h.status, h.content_type), (r.status, r.content_type));
    let om = route(
        &router,
        "/metrics",
        &[("accept", "application/openmetrics-text;version=1.0.0")],
        false,
    );
    assert_eq!(om.content_type, http::metrics::OPENMETRICS);
    let om = body(&om);
    assert!(om.ends_with("# EOF\n"), "{om}");
    assert_eq!(value(&om, "cstrctl_ticks_total"), Some(1500.0));
    // Not a route: 404 in words; the trend page is the controller's.
    let nf = route(&router, "/nothing-here", &[], false);
    assert_eq!((nf.status.as_u16(), body(&nf).as_str()), (404, "not found\n"));
    assert_eq!(route(&router, "/metrics/", &[], false).status, 404);
    assert_eq!(route(&router, "/trend", &[], false).status, 200);
}

#[test]
fn before_the_first_snapshot_only_the_build_is_exported_and_before_a_sample_no_estimate() {
    // Nothing drained yet: the build and nothing else.
    let router = Router::controller(published(Board::default(), Tallies::default()), setup());
    let text = body(&route(&router, "/metrics", &[], false));
    let series: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(series.len(), 1, "{text}");
    assert!(series[0].starts_with("cstrctl_build_info{"), "{text}");
    // A loop without a sample: fail-safe for no_samples, and no temperature, estimate or β
    // (the filter holds its prior, which is no estimate), nothing NaN.
    let (s, board, tallies, _, _) = loop_run(300, 0);
    assert_eq!(s.core.samples_ok, 0);
    let router = Router::controller(published(board, tallies), setup());
    let text = body(&route(&router, "/metrics", &[], false));
    check_lines(&text);
    for absent in [
        "cstrctl_temperature_measured_kelvin",
        "cstrctl_last_sample_plant_time_seconds",
        "cstrctl_temperature_estimate_kelvin",
        "cstrctl_concentration_estimate_moles_per_cubic_meter",
        "cstrctl_beta",
    ] {
        assert_eq!(value(&text, absent), None, "{absent} before a sample:\n{text}");
    }
    assert_eq!(v(&text, "cstrctl_mode{mode=\"fail-safe\""), 1.0);
    assert_eq!(v(&text, "cstrctl_fail_safe{reason=\"no_samples\""), 1.0);
    assert_eq!(v(&text, "cstrctl_ticks_total"), 300.0);
}

#[test]
fn the_plants_metrics_are_the_figures_of_its_newest_view() {
    let mut cfg = PlantConfig::default();
    cfg.http.reactor = REACTOR.into();
    let (mut tx, rx) = cstrctl::runtime::plant::publisher();
    let router = Router::plant(rx, cfg.clone());
    // Before the first sample: the build only.
    let text = body(&route(&router, "/metrics", &[], false));
    assert_eq!(text.lines().filter(|l| !l.starts_with('#')).count(), 1, "{text}");
    // A view from a plant core that took commands and refused some.
    let mut counters = *cfg.core(None, 0).counters();
    counters.commands_ok = 1234;
    counters.commands_fail_safe = 5;
    counters.timeouts = 2;
    counters.sessions = 3;
    for _ in 0..7 {
        counters.rejected.record(Reject::Source);
    }
    counters.rejected.record(Reject::TagInvalid);
    let mut round_trip = Buckets::default();
    for ns in [200_000, 300_000, 9_000_000] {
        round_trip.record(ns);
    }
    let view = |k: u64| PlantView {
        counters,
        samples: 2000 + k,
        datagrams_sent: 1990 + k,
        send_errors: 1,
        late_samples: 4,
        plant_time_s: 200.0 + k as f64 * 0.1,
        temperature_k: 461.5,
        c_mol_cm3: 1.5e-7,
        measured_temperature_k: 470.25,
        u_cal_cm2_s_k: 5e-4,
        mode: PlantMode::Commanded,
        round_trip,
    };
    // The newest of those pushed is what is scraped.
    for k in 0..3 {
        tx.publish(view(k));
    }
    let r = route(&router, "/metrics", &[], false);
    let text = body(&r);
    check_lines(&text);
    for name in PLANT_SERIES {
        assert!(value(&text, name).is_some(), "no {name} in:\n{text}");
    }
    let w = view(2);
    for (m, want) in [
        ("cstrctl_plant_samples_total", w.samples as f64),
        ("cstrctl_plant_datagrams_sent_total", w.datagrams_sent as f64),
        ("cstrctl_plant_send_errors_total", 1.0),
        ("cstrctl_plant_late_samples_total", 4.0),
        ("cstrctl_plant_commands_accepted_total", 1234.0),
        ("cstrctl_plant_commands_fail_safe_total", 5.0),
        ("cstrctl_plant_timeouts_total", 2.0),
        ("cstrctl_plant_controller_sessions_total", 3.0),
        ("cstrctl_plant_time_seconds", w.plant_time_s),
        ("cstrctl_plant_temperature_kelvin", 461.5),
        ("cstrctl_plant_temperature_measured_kelvin", 470.25),
        ("cstrctl_plant_concentration_moles_per_cubic_meter", 1.5e-7 * http::metrics::MOL_PER_M3),
        (
            "cstrctl_plant_heat_transfer_coefficient_watts_per_square_meter_kelvin",
            5e-4 * http::metrics::W_PER_M2_K,
        ),
        ("cstrctl_plant_mode{mode=\"commanded\"", 1.0),
        ("cstrctl_plant_mode{mode=\"initial\"", 0.0),
        ("cstrctl_plant_commands_rejected_total{reason=\"source\"", 7.0),
        ("cstrctl_plant_commands_rejected_total{reason=\"tag_invalid\"", 1.0),
        ("cstrctl_plant_round_trip_seconds_count", 3.0),
        ("cstrctl_plant_round_trip_seconds_sum", 9_500_000.0 * 1e-9),
    ] {
        assert_eq!(v(&text, m), want, "{m}");
    }
    let modes = text.lines().filter(|l| l.starts_with("cstrctl_plant_mode{")).count();
    assert_eq!(modes, 3, "{text}");
    // The trend page is the controller's only.
    assert_eq!(route(&router, "/trend", &[], false).status, 404);
}

/// `router` served on a port of its own in this process, on a tokio runtime of its own (as
/// the controller serves it), until the value is dropped.
struct Served {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Served {
    fn start(router: Router, spec: HttpSpec) -> Served {
        let bound = http::bind(&spec).unwrap().expect("an endpoint");
        let addr = bound.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            rt.block_on(async move {
                tokio::select! {
                    _ = http::serve(bound, Arc::new(router)) => {}
                    _ = stopped => {}
                }
            });
        });
        Served { addr, stop: Some(stop), thread: Some(thread) }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.stop.take().map(|s| s.send(()));
        let _ = self.thread.take().map(|t| t.join());
    }
}

/// The endpoint's spec of the served tests: port 0 (the kernel's choice), the bounds of the
/// real-process test (tests/it/metrics.rs) so that the same clients are used against both.
fn spec() -> HttpSpec {
    HttpSpec {
        listen: Some("127.0.0.1:0".parse().unwrap()),
        reactor: REACTOR.into(),
        max_connections: 8,
        header_timeout_s: 1.0,
        idle_timeout_s: 2.0,
        ..HttpSpec::default()
    }
}

#[test]
fn the_served_endpoint_refuses_bad_requests_and_outlasts_silent_slow_and_flooding_clients() {
    let (_, board, tallies, _, _) = loop_run(500, 600);
    let served = Served::start(Router::controller(published(board, tallies), setup()), spec());
    let addr = served.addr;
    // What is not a GET of a known path, too large a request, HEAD and OpenMetrics.
    check_refusals(addr);
    let r = get(addr, "/metrics");
    assert_eq!(r.status, 200, "{r:?}");
    assert!(r.head.contains("cache-control: no-store"), "{r:?}");
    assert_eq!(value(&r.body, "cstrctl_ticks_total"), Some(500.0));
    let (by_status, sent, replies) = crate::metrics::outlast_silent_slow_and_flooding_clients(addr);
    eprintln!("in-process flood: {by_status:?}; slow client: {replies} replies of {sent} sent");
    // And it still serves.
    assert_eq!(get(addr, "/metrics").status, 200);
    drop(served);
    // Dropped: nothing listens any more.
    assert!(std::net::TcpStream::connect(addr).is_err(), "still served after the drop");
}

#[test]
fn the_plants_endpoint_serves_its_views_and_refuses_alike() {
    let mut cfg = PlantConfig::default();
    cfg.http.reactor = REACTOR.into();
    let (mut tx, rx) = cstrctl::runtime::plant::publisher();
    let served = Served::start(Router::plant(rx, cfg), spec());
    check_refusals(served.addr);
    let r = get(served.addr, "/metrics");
    assert_eq!(value(&r.body, "cstrctl_plant_samples_total"), None, "no view yet: {}", r.body);
    let view = PlantView {
        counters: Default::default(),
        samples: 10,
        datagrams_sent: 10,
        send_errors: 0,
        late_samples: 0,
        plant_time_s: 1.0,
        temperature_k: 460.0,
        c_mol_cm3: 1.5e-7,
        measured_temperature_k: 460.5,
        u_cal_cm2_s_k: 5e-4,
        mode: PlantMode::Initial,
        round_trip: Buckets::default(),
    };
    tx.publish(view);
    // The server takes the plant's views every 50 ms, so the newest is at most that old.
    let t0 = std::time::Instant::now();
    let body = loop {
        let r = get(served.addr, "/metrics");
        if value(&r.body, "cstrctl_plant_samples_total").is_some() {
            break r.body;
        }
        assert!(t0.elapsed().as_secs() < 10, "the view never showed: {}", r.body);
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    assert_eq!(value(&body, "cstrctl_plant_mode{mode=\"initial\""), Some(1.0));
}
