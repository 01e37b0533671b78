//! The HTTP endpoint and its metrics against the real thing (issue 24): a HIL pair serving
//! `/metrics`, scraped by a real Prometheus (Debian's `prometheus`, started here on loopback
//! with a generated config), whose API is queried for every metric, the counters' monotonicity,
//! the shipped Grafana dashboard's queries, and the values against the daemons' own stats
//! files at stop; and the endpoint under silent, slow and flooding clients and bad requests,
//! with the loop running. Outcomes only: every wait is a bound for something to happen at all;
//! deadline misses are printed, never asserted.
//!
//! Comparing with the stats file at stop: a scrape is older than the stop, so the plant is
//! stopped first. The counters that samples drive (accepted, rejected by reason, the filter's
//! events, changes of U) then stop moving; once Prometheus has scraped the loop in fail-safe
//! for 3 s its newest values are final and must equal the stats file's. The counters the
//! loop keeps moving while it runs (ticks, misses, commands, the histograms' counts, the
//! recorder's bytes) can only be ≤ the stats file's, and are checked so.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use cstrctl::hil::terminate;
use cstrctl::runtime::net::bind_loopback_inheritable;
use serde_json::{Value, json};

use crate::support::{
    Daemon, HIL_TIME_SCALE, cannot_run, repo_json, serial, shipped_controller, write_json,
};

const PROMETHEUS: &str = "/usr/bin/prometheus";
const REACTOR: &str = "it";

// ---------------------------------------------------------------------------------------
// A plain HTTP client: enough for these requests, and it can misbehave on purpose.

/// A reply: status, head (lower-cased), body.
#[derive(Debug)]
pub(crate) struct Http {
    pub(crate) status: u16,
    pub(crate) head: String,
    pub(crate) body: String,
}

/// Send `raw` to `addr` and read the reply to the end (the request asks to close).
pub(crate) fn exchange(addr: SocketAddr, raw: &[u8]) -> std::io::Result<Http> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
    s.set_read_timeout(Some(Duration::from_secs(20)))?;
    s.write_all(raw)?;
    let mut bytes = Vec::new();
    // A reset after the reply (a server that closes with our request unread: the 503 to one
    // connection too many) still leaves the reply read.
    let end = s.read_to_end(&mut bytes);
    if bytes.is_empty() {
        end?;
    }
    let text = String::from_utf8_lossy(&bytes).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head.split(' ').nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    Ok(Http { status, head: head.to_ascii_lowercase(), body: body.to_string() })
}

pub(crate) fn get(addr: SocketAddr, path: &str) -> Http {
    let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    exchange(addr, req.as_bytes()).unwrap_or_else(|e| panic!("GET {path} from {addr}: {e}"))
}

/// The value of the series `name{…labels}` (labels as written in the text, without the
/// `reactor` one) in a `/metrics` text.
pub(crate) fn value(text: &str, series: &str) -> Option<f64> {
    let (name, labels) = series.split_once('{').unwrap_or((series, ""));
    let labels = labels.trim_end_matches('}');
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        let (s, v) = l.rsplit_once(' ')?;
        let (n, ls) = s.split_once('{').unwrap_or((s, ""));
        (n == name && (labels.is_empty() || ls.contains(labels))).then(|| v.parse().ok())?
    })
}

fn encode(q: &str) -> String {
    q.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

// ---------------------------------------------------------------------------------------
// The daemons.

/// A plant and its controller in `dir`, both serving HTTP on a port of their own choosing.
struct Pair {
    ctrl: Daemon,
    plant: Daemon,
    dir: PathBuf,
    ctrl_http: SocketAddr,
    plant_http: SocketAddr,
}

/// The address a daemon logged that its endpoint listens on (port 0 in the config: the
/// kernel's choice, so no two tests race for a port).
fn logged_http_addr(log: &Path) -> SocketAddr {
    let t0 = Instant::now();
    loop {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        if let Some(line) = text.lines().find(|l| l.contains("http endpoint listening")) {
            let at = line.find("listen=").expect("listen= in the line") + 7;
            let addr = line[at..].split_whitespace().next().unwrap();
            return addr.parse().unwrap_or_else(|e| panic!("{addr}: {e}"));
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "no endpoint in {}:\n{text}",
            log.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

impl Pair {
    fn start(dir: &Path, http: Value) -> Pair {
        let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
        let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
        let mut h = json!({ "listen": "127.0.0.1:0", "reactor": REACTOR });
        for (k, v) in http.as_object().unwrap() {
            h[k] = v.clone();
        }
        let plant_cfg = write_json(
            &dir.join("plant.cfg.json"),
            &json!({ "listen": "fd:3", "controller": ctrl_addr.to_string(),
                     "time_scale": HIL_TIME_SCALE, "summary_path": dir.join("plant-summary.json"),
                     "log": { "target": "stderr" }, "http": h }),
        );
        // The shipped settings (filter, law, alarms, recorder), on this test's addresses and
        // files: the series a service exports.
        let mut c = shipped_controller();
        let o = c.as_object_mut().unwrap();
        o.insert("listen".into(), json!("fd:3"));
        o.insert("plant".into(), json!(plant_addr.to_string()));
        o.insert("stats_path".into(), json!(dir.join("stats.json")));
        o.insert("recorder".into(), json!({ "enabled": true, "dir": dir.join("recordings") }));
        o.insert("control_socket".into(), json!({ "enabled": false }));
        o.insert("log".into(), json!({ "target": "stderr" }));
        o.insert("http".into(), h);
        let ctrl_cfg = write_json(&dir.join("controller.json"), &c);
        let ctrl_log = dir.join("controller.log");
        let plant_log = dir.join("plant.log");
        let ctrl = Daemon::start("controller", &ctrl_cfg, &ctrl_fd, &ctrl_log);
        let plant = Daemon::start("plant", &plant_cfg, &plant_fd, &plant_log);
        let ctrl_http = logged_http_addr(&ctrl_log);
        let plant_http = logged_http_addr(&plant_log);
        let pair = Pair { ctrl, plant, dir: dir.to_path_buf(), ctrl_http, plant_http };
        pair.wait_metric("the first sample", "cstrctl_samples_accepted_total", |v| v > 0.0);
        pair
    }

    fn metrics(&self) -> String {
        let r = get(self.ctrl_http, "/metrics");
        assert_eq!(r.status, 200, "{r:?}");
        r.body
    }

    /// Wait (bounded, for a hang) until the controller's `series` satisfies `ok`.
    fn wait_metric(&self, what: &str, series: &str, ok: impl Fn(f64) -> bool) -> f64 {
        let t0 = Instant::now();
        loop {
            if let Some(v) = value(&self.metrics(), series).filter(|v| ok(*v)) {
                return v;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "{what}: not within 60 s; {}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("controller.log")).unwrap_or_default()
    }
}

// ---------------------------------------------------------------------------------------
// Prometheus.

struct Prometheus {
    child: Child,
    addr: SocketAddr,
    dir: PathBuf,
}

impl Drop for Prometheus {
    fn drop(&mut self) {
        let _ = terminate(&mut self.child, Duration::from_secs(10));
    }
}

impl Prometheus {
    /// A Prometheus scraping `targets` (job, address) every second, its storage in `dir`.
    fn start(dir: &Path, targets: &[(&str, SocketAddr)]) -> Prometheus {
        let mut cfg = String::from(
            "global:\n  scrape_interval: 1s\n  scrape_timeout: 900ms\n  evaluation_interval: 1s\n\
             scrape_configs:\n",
        );
        for (job, addr) in targets {
            cfg +=
                &format!("  - job_name: {job}\n    static_configs:\n      - targets: ['{addr}']\n");
        }
        let config = dir.join("prometheus.yml");
        std::fs::write(&config, cfg).unwrap();
        // A free port, taken back just before Prometheus binds it (its flag needs a number).
        let addr = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
        let log = std::fs::File::create(dir.join("prometheus.log")).unwrap();
        let child = Command::new(PROMETHEUS)
            .arg(format!("--config.file={}", config.display()))
            .arg(format!("--storage.tsdb.path={}", dir.join("tsdb").display()))
            .arg(format!("--web.listen-address={addr}"))
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap();
        Prometheus { child, addr, dir: dir.to_path_buf() }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("prometheus.log")).unwrap_or_default()
    }

    /// The API's answer to an instant query, or why there is none.
    fn try_query(&self, q: &str) -> Result<Value, String> {
        let req = format!(
            "GET /api/v1/query?query={} HTTP/1.0\r\nHost: {}\r\n\r\n",
            encode(q),
            self.addr
        );
        let r = exchange(self.addr, req.as_bytes()).map_err(|e| e.to_string())?;
        let v: Value = serde_json::from_str(&r.body).map_err(|e| format!("{e}: {}", r.body))?;
        if v["status"] != "success" {
            return Err(format!("{q}: {v}"));
        }
        Ok(v["data"].clone())
    }

    /// The result of an instant query (it must parse and run).
    fn query(&self, q: &str) -> Vec<Value> {
        let d = self.try_query(q).unwrap_or_else(|e| panic!("{e}\n{}", self.log()));
        d["result"].as_array().cloned().unwrap_or_default()
    }

    /// The one value of a query's result.
    fn scalar(&self, q: &str) -> f64 {
        let r = self.query(q);
        assert_eq!(r.len(), 1, "{q}: {r:?}");
        r[0]["value"][1].as_str().unwrap().parse().unwrap()
    }

    /// Wait (bounded) until the query's result is a value satisfying `ok`.
    fn wait(&self, what: &str, q: &str, ok: impl Fn(f64) -> bool) {
        let t0 = Instant::now();
        loop {
            let r = self.try_query(q).ok().and_then(|d| {
                d["result"].as_array()?.first()?["value"][1].as_str()?.parse::<f64>().ok()
            });
            if r.is_some_and(&ok) {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(90),
                "{what}: not within 90 s\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }
}

/// Every series a controller exports (histograms by their parts), with the shipped settings.
pub(crate) const CONTROLLER_SERIES: [&str; 48] = [
    "cstrctl_build_info",
    "cstrctl_ticks_total",
    "cstrctl_deadline_misses_total",
    "cstrctl_missed_cycles_total",
    "cstrctl_longest_deadline_miss_run",
    "cstrctl_ticks_without_new_sample_total",
    "cstrctl_wakeup_latency_seconds_bucket",
    "cstrctl_wakeup_latency_seconds_sum",
    "cstrctl_wakeup_latency_seconds_count",
    "cstrctl_exec_time_seconds_bucket",
    "cstrctl_exec_time_seconds_sum",
    "cstrctl_exec_time_seconds_count",
    "cstrctl_samples_accepted_total",
    "cstrctl_samples_rejected_total",
    "cstrctl_fail_safe_entries_total",
    "cstrctl_fail_safe",
    "cstrctl_mode",
    "cstrctl_tripped",
    "cstrctl_alarm_active",
    "cstrctl_readback_refused_total",
    "cstrctl_readback_discrepant_total",
    "cstrctl_readback_discrepancy_seconds",
    "cstrctl_estimate_hypothesis",
    "cstrctl_estimate_two_filters",
    "cstrctl_estimate_hypothesis_switches_total",
    "cstrctl_filter_failures_total",
    "cstrctl_filter_fail_safes_total",
    "cstrctl_filter_inflations_total",
    "cstrctl_filter_gate_restarts_total",
    "cstrctl_filter_command_gap_restarts_total",
    "cstrctl_filter_operator_resets_total",
    "cstrctl_filter_nis_window_mean",
    "cstrctl_temperature_measured_kelvin",
    "cstrctl_last_sample_plant_time_seconds",
    "cstrctl_temperature_estimate_kelvin",
    "cstrctl_concentration_estimate_moles_per_cubic_meter",
    "cstrctl_heat_transfer_coefficient_watts_per_square_meter_kelvin",
    "cstrctl_beta",
    "cstrctl_setpoint_temperature_kelvin",
    "cstrctl_setpoint_target_temperature_kelvin",
    "cstrctl_u_changes_total",
    "cstrctl_commands_total",
    "cstrctl_send_errors_total",
    "cstrctl_receive_errors_total",
    "cstrctl_tick_records_dropped_total",
    "cstrctl_recorder_written_bytes_total",
    "cstrctl_recorder_events_lost_total",
    "cstrctl_loop_running_seconds",
];

/// Every series a plant simulator exports.
pub(crate) const PLANT_SERIES: [&str; 18] = [
    "cstrctl_plant_samples_total",
    "cstrctl_plant_datagrams_sent_total",
    "cstrctl_plant_send_errors_total",
    "cstrctl_plant_late_samples_total",
    "cstrctl_plant_commands_accepted_total",
    "cstrctl_plant_commands_fail_safe_total",
    "cstrctl_plant_commands_rejected_total",
    "cstrctl_plant_timeouts_total",
    "cstrctl_plant_controller_sessions_total",
    "cstrctl_plant_time_seconds",
    "cstrctl_plant_temperature_kelvin",
    "cstrctl_plant_temperature_measured_kelvin",
    "cstrctl_plant_concentration_moles_per_cubic_meter",
    "cstrctl_plant_heat_transfer_coefficient_watts_per_square_meter_kelvin",
    "cstrctl_plant_mode",
    "cstrctl_plant_round_trip_seconds_bucket",
    "cstrctl_plant_round_trip_seconds_sum",
    "cstrctl_plant_round_trip_seconds_count",
];

/// Every `expr` of the dashboard's panels, its variables put in for this test's reactor.
fn dashboard_queries() -> Vec<(String, String)> {
    let d = repo_json("contrib/grafana/cstrctl.json");
    let mut out = Vec::new();
    for p in d["panels"].as_array().expect("panels") {
        for t in p["targets"].as_array().expect("targets") {
            let expr = t["expr"].as_str().expect("an expr").to_string();
            let q = expr.replace("$__rate_interval", "15s").replace("$reactor", REACTOR);
            out.push((format!("{}: {expr}", p["title"].as_str().unwrap()), q));
        }
    }
    out
}

/// A pair of daemons in `dir` and a Prometheus scraping both; None (said, or failed on CI)
/// without Prometheus.
fn scraped_pair(dir: &Path, test: &str) -> Option<(Pair, Prometheus)> {
    if !Path::new(PROMETHEUS).exists() {
        let _ = cannot_run(
            test,
            "no /usr/bin/prometheus (Debian's package `prometheus`; .ci/run installs it)",
        );
        return None;
    }
    let pair = Pair::start(dir, json!({}));
    let prom_dir = dir.join("prometheus");
    std::fs::create_dir_all(&prom_dir).unwrap();
    let prom = Prometheus::start(
        &prom_dir,
        &[("cstrctl-controller", pair.ctrl_http), ("cstrctl-plant", pair.plant_http)],
    );
    prom.wait("both targets up", "sum(up)", |v| v == 2.0);
    Some((pair, prom))
}

/// Prometheus has every series of both daemons, each daemon's build, a series per reason of
/// rejection, one mode at a time and the estimate and U in range.
fn check_every_series(prom: &Prometheus) {
    for name in CONTROLLER_SERIES.iter().chain(PLANT_SERIES.iter()) {
        let r = prom.query(&format!("{name}{{reactor=\"{REACTOR}\"}}"));
        assert!(!r.is_empty(), "no series {name} in Prometheus");
    }
    let info = prom.query("cstrctl_build_info");
    assert_eq!(info.len(), 2, "one per daemon: {info:?}");
    assert!(info.iter().all(|s| s["metric"]["version"] == env!("CARGO_PKG_VERSION")), "{info:?}");
    let reasons = prom.query("cstrctl_samples_rejected_total").len();
    assert_eq!(reasons, cstrctl::core::protocol::Reject::COUNT, "a series per reason");
    assert_eq!(prom.scalar("sum(cstrctl_mode)"), 1.0, "one mode at a time");
    assert_eq!(prom.scalar("cstrctl_mode{mode=\"auto\"}"), 1.0);
    assert_eq!(prom.scalar("sum(cstrctl_plant_mode)"), 1.0);
    let t = prom.scalar("cstrctl_temperature_estimate_kelvin");
    assert!((350.0..600.0).contains(&t), "T̂ {t} K");
    let u = prom.scalar("cstrctl_heat_transfer_coefficient_watts_per_square_meter_kelvin");
    assert!((0.0..=0.0015 * 4.184e4 + 1e-9).contains(&u), "U {u} W/(m² K) within the bounds");
}

/// The fast tier's Prometheus scrape: a real Prometheus scrapes both daemons and has every
/// series the endpoint exports. What each series says is the in-process test's
/// (tests/it/http.rs); the full tier's test below adds monotonic counters, the dashboard's
/// queries and the values against the stats files.
#[test]
fn prometheus_scrapes_every_series_of_both_daemons() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let Some((pair, prom)) = scraped_pair(dir.path(), "metrics::prometheus_scrapes_every_series")
    else {
        return;
    };
    // Each series once it was scraped (the consistency window's mean, say, after its first
    // 300 samples).
    for name in CONTROLLER_SERIES.iter().chain(PLANT_SERIES.iter()) {
        let q = format!("count({name}{{reactor=\"{REACTOR}\"}})");
        prom.wait(&format!("a scrape with {name}"), &q, |v| v >= 1.0);
    }
    check_every_series(&prom);
    let Pair { ctrl, plant, .. } = pair;
    plant.stop();
    ctrl.stop();
}

#[test]
#[ignore = "full tier: a minute of Prometheus's scrapes beside the daemons, 13 s"]
fn prometheus_scrapes_every_metric_monotonic_and_as_the_stats_files_say() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let Some((pair, prom)) = scraped_pair(dir.path(), "metrics::prometheus_scrapes_every_metric")
    else {
        return;
    };
    // A few scrapes of both.
    for job in ["cstrctl_ticks_total", "cstrctl_plant_samples_total"] {
        let q = format!("count_over_time({job}{{reactor=\"{REACTOR}\"}}[1m])");
        prom.wait(&format!("5 scrapes of {job}"), &q, |v| v >= 5.0);
    }
    check_every_series(&prom);

    // Monotonic: every sample of every counter (and histogram count) in the last minute.
    for (sel, least) in
        [("{__name__=~\"cstrctl_.+_total\"}", 60), ("{__name__=~\"cstrctl_.+_count\"}", 3)]
    {
        let series = prom.query(&format!("{sel}[1m]"));
        assert!(series.len() >= least, "{sel}: {} series", series.len());
        for s in &series {
            let v: Vec<f64> = s["values"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p[1].as_str().unwrap().parse().unwrap())
                .collect();
            assert!(v.len() >= 5, "{}: {} scrapes", s["metric"], v.len());
            assert!(v.windows(2).all(|w| w[1] >= w[0]), "{} went down: {v:?}", s["metric"]);
        }
    }
    let ticks = prom.query("cstrctl_ticks_total[1m]");
    let first_last = |s: &Value| {
        let v = s["values"].as_array().unwrap();
        let f = |p: &Value| p[1].as_str().unwrap().parse::<f64>().unwrap();
        (f(&v[0]), f(&v[v.len() - 1]))
    };
    let (a, b) = first_last(&ticks[0]);
    assert!(b > a, "the loop ticked between scrapes: {a} → {b}");

    // The dashboard's queries: each parses and returns data.
    let queries = dashboard_queries();
    assert!(queries.len() >= 20, "{} queries", queries.len());
    for (what, q) in &queries {
        let r = prom.query(q);
        assert!(!r.is_empty(), "the dashboard's {what} returns nothing (as run: {q})");
    }

    // The stats files at stop. The plant first: the controller's sample-driven counters stop.
    let plant_last: Vec<(&str, f64)> = [
        "cstrctl_plant_samples_total",
        "cstrctl_plant_datagrams_sent_total",
        "cstrctl_plant_commands_accepted_total",
        "cstrctl_plant_timeouts_total",
    ]
    .iter()
    .map(|n| (*n, prom.scalar(n)))
    .collect();
    let Pair { ctrl, plant, .. } = pair;
    plant.stop();
    prom.wait(
        "3 s of scrapes of the controller in fail-safe",
        "min_over_time(cstrctl_fail_safe{reason=\"no_samples\"}[3s])",
        |v| v == 1.0,
    );
    prom.wait(
        "3 scrapes since",
        "count_over_time(cstrctl_fail_safe{reason=\"no_samples\"}[3s])",
        |v| v >= 3.0,
    );
    let scraped = |n: &str| prom.scalar(n);
    let equal = [
        ("cstrctl_samples_accepted_total", "samples_ok"),
        ("cstrctl_filter_failures_total", "filter_failures"),
        ("cstrctl_filter_fail_safes_total", "filter_fail_safes"),
        ("cstrctl_filter_inflations_total", "consistency_inflations"),
        ("cstrctl_filter_gate_restarts_total", "gate_restarts"),
        ("cstrctl_filter_command_gap_restarts_total", "command_gaps"),
        ("cstrctl_u_changes_total", "u_changes"),
    ]
    .map(|(m, f)| (m, f, scraped(m)));
    let at_most = [
        ("cstrctl_ticks_total", "/ticks"),
        ("cstrctl_deadline_misses_total", "/deadline_misses"),
        ("cstrctl_missed_cycles_total", "/missed_cycles"),
        ("cstrctl_commands_total", "/commands"),
        ("cstrctl_ticks_without_new_sample_total", "/ticks_without_new_sample"),
        ("cstrctl_wakeup_latency_seconds_count", "/wakeup_latency_us/count"),
        ("cstrctl_exec_time_seconds_count", "/exec_time_us/count"),
        ("cstrctl_recorder_written_bytes_total", "/recorder/bytes_written"),
        ("cstrctl_recorder_events_lost_total", "/recorder_events_lost"),
    ]
    .map(|(m, f)| (m, f, scraped(m)));
    let rejected: Vec<(String, f64)> = prom
        .query("cstrctl_samples_rejected_total")
        .iter()
        .map(|s| {
            let r = s["metric"]["reason"].as_str().unwrap().to_string();
            (r, s["value"][1].as_str().unwrap().parse().unwrap())
        })
        .collect();
    let entries = prom.scalar("cstrctl_fail_safe_entries_total{reason=\"no_samples\"}");
    ctrl.stop();
    let stats: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("stats.json")).unwrap())
            .unwrap();
    let plant_summary: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("plant-summary.json")).unwrap(),
    )
    .unwrap();
    for (m, f, v) in equal {
        assert_eq!(v, stats[f].as_f64().unwrap(), "{m} scraped vs the stats file's {f}");
    }
    for (m, f, v) in at_most {
        let s = stats.pointer(f).and_then(Value::as_f64).unwrap_or_else(|| panic!("{f}"));
        assert!(v <= s, "{m} scraped {v} > the stats file's {f} {s}");
        if !m.contains("miss") && !m.contains("lost") {
            assert!(v > 0.0, "{m} is 0");
        }
    }
    for (reason, v) in &rejected {
        let s = stats["rejected_by_reason"][reason].as_f64().unwrap_or(0.0);
        assert_eq!(*v, s, "samples rejected for {reason}");
    }
    assert!(entries >= 2.0, "the start's and the stop's no_samples: {entries}");
    for (m, v) in plant_last {
        let f = match m {
            "cstrctl_plant_samples_total" => "samples",
            "cstrctl_plant_datagrams_sent_total" => "datagrams_sent",
            "cstrctl_plant_commands_accepted_total" => "commands_ok",
            _ => "timeouts",
        };
        let s = plant_summary[f].as_f64().unwrap();
        assert!(v <= s, "{m} scraped {v} > the plant summary's {f} {s}");
    }
    eprintln!(
        "metrics: {} ticks, {} deadline misses; {} dashboard queries ran",
        stats["ticks"],
        stats["deadline_misses"],
        queries.len()
    );
}

/// Answer what is not a GET of a known path, and the request that is too large.
pub(crate) fn check_refusals(addr: SocketAddr) {
    for m in ["POST", "PUT", "DELETE", "PATCH"] {
        let raw = format!(
            "{m} /metrics HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        );
        let r = exchange(addr, raw.as_bytes()).unwrap();
        assert_eq!(r.status, 405, "{m}: {r:?}");
        assert!(r.head.contains("allow: get, head"), "{m}: {r:?}");
    }
    assert_eq!(get(addr, "/nothing-here").status, 404);
    assert_eq!(get(addr, "/metrics/").status, 404);
    let r = exchange(addr, b"this is not http\r\n\r\n").unwrap();
    assert_eq!(r.status, 400, "{r:?}");
    let big =
        format!("GET /metrics HTTP/1.1\r\nHost: x\r\nX-Pad: {}\r\n\r\n", "a".repeat(64 * 1024));
    let r = exchange(addr, big.as_bytes());
    // Refused: 431, or the connection reset while the rest was still being sent.
    assert!(r.as_ref().map_or(true, |r| r.status == 431), "{r:?}");
    let r =
        exchange(addr, b"HEAD /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
    assert_eq!((r.status, r.body.as_str()), (200, ""), "HEAD: the head only");
    assert!(r.head.contains("content-type: text/plain; version=0.0.4"), "{r:?}");
    let r = exchange(
        addr,
        b"GET /metrics HTTP/1.1\r\nHost: x\r\nAccept: application/openmetrics-text;version=1.0.0\r\nConnection: close\r\n\r\n",
    )
    .unwrap();
    assert!(
        r.head.contains("application/openmetrics-text") && r.body.ends_with("# EOF\n"),
        "{r:?}"
    );
}

/// An endpoint on `addr` with `max_connections` 8, `header_timeout_s` 1 and `idle_timeout_s` 2
/// outlasts clients that never send, one that reads a byte a second, and a flood: its answers
/// (the flood's count by status, the slow client's requests sent and replies read).
pub(crate) fn outlast_silent_slow_and_flooding_clients(
    addr: SocketAddr,
) -> (std::collections::BTreeMap<u16, u32>, u32, usize) {
    // Silent: all 8 slots taken by clients that never send; one more is told 503 at once; the
    // silent ones are closed after the header timeout, and the slots serve again.
    let silent: Vec<TcpStream> = (0..8).map(|_| TcpStream::connect(addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(300));
    let r = exchange(addr, b"").unwrap();
    assert_eq!(r.status, 503, "beyond max_connections: {r:?}");
    for mut s in silent {
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        let mut b = [0u8; 64];
        // 0 (closed) or a reset: not a timeout of this read.
        match s.read(&mut b) {
            Ok(n) => assert!(n == 0 || b.starts_with(b"HTTP/1.1 408"), "{:?}", &b[..n]),
            Err(e) => assert!(e.kind() != std::io::ErrorKind::WouldBlock, "{e}: not closed"),
        }
    }
    let t0 = Instant::now();
    while get(addr, "/metrics").status != 200 {
        assert!(t0.elapsed() < Duration::from_secs(10), "the slots never came back");
        std::thread::sleep(Duration::from_millis(100));
    }

    // Slow: a client that pipelines many requests and reads one byte a second. Its replies
    // fill the socket's buffers; the server's writes stall; it is closed after the idle
    // timeout, while others are served meanwhile.
    let slow = std::thread::spawn(move || {
        let s = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
        s.set_recv_buffer_size(4096).unwrap();
        s.connect(&addr.into()).unwrap();
        let mut s: TcpStream = s.into();
        let one = b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n";
        let n = 4000;
        s.set_write_timeout(Some(Duration::from_secs(5))).unwrap();
        // The server stops reading once it cannot write: the rest of the pipeline may not go.
        let mut sent = 0;
        for _ in 0..n {
            if s.write_all(one).is_err() {
                break;
            }
            sent += 1;
        }
        s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let mut got = Vec::new();
        let mut b = [0u8; 1];
        for _ in 0..4 {
            match s.read(&mut b) {
                Ok(1) => got.push(b[0]),
                _ => break,
            }
            std::thread::sleep(Duration::from_secs(1));
        }
        let mut rest = Vec::new();
        // Closed: the end, or a reset (the server closed with requests unread); a read that
        // times out means the server still held the connection.
        let closed = match s.read_to_end(&mut rest) {
            Ok(_) => true,
            Err(e) => {
                !matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut)
            }
        };
        got.extend(rest);
        let replies = String::from_utf8_lossy(&got).matches("HTTP/1.1 200").count();
        (sent, replies, closed)
    });
    std::thread::sleep(Duration::from_millis(500));
    for _ in 0..5 {
        assert_eq!(get(addr, "/metrics").status, 200, "served beside the slow client");
        std::thread::sleep(Duration::from_millis(200));
    }
    let (sent, replies, closed) = slow.join().unwrap();
    assert!(closed, "the slow client's connection was not closed");
    assert!(replies < 4000, "the slow client got all its {replies} replies of {sent}: never cut");

    // A flood: 4 clients, 250 requests each, one connection per request.
    let flood: Vec<_> = (0..4)
        .map(|_| {
            std::thread::spawn(move || {
                let mut by_status = std::collections::BTreeMap::<u16, u32>::new();
                for _ in 0..250 {
                    let req = b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n";
                    let s = exchange(addr, req).map_or(0, |r| r.status);
                    *by_status.entry(s).or_default() += 1;
                }
                by_status
            })
        })
        .collect();
    let mut by_status = std::collections::BTreeMap::<u16, u32>::new();
    for t in flood {
        for (s, n) in t.join().unwrap() {
            *by_status.entry(s).or_default() += n;
        }
    }
    assert!(by_status.keys().all(|s| [200, 503].contains(s)), "{by_status:?}");
    assert!(by_status.get(&200).copied().unwrap_or(0) >= 500, "{by_status:?}");

    (by_status, sent, replies)
}

#[test]
#[ignore = "full tier: floods and slow clients beside the daemons' loop, 6 s"]
fn the_endpoint_refuses_bad_requests_and_outlasts_silent_slow_and_flooding_clients() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let http = json!({ "max_connections": 8, "header_timeout_s": 1, "idle_timeout_s": 2 });
    let pair = Pair::start(dir.path(), http);
    let addr = pair.ctrl_http;
    check_refusals(addr);
    check_refusals(pair.plant_http);
    let before = pair.metrics();
    let ticks0 = value(&before, "cstrctl_ticks_total").unwrap();
    let samples0 = value(&before, "cstrctl_samples_accepted_total").unwrap();

    let (by_status, sent, replies) = outlast_silent_slow_and_flooding_clients(addr);

    // The loop kept ticking and answering samples all along.
    let after = pair.metrics();
    let ticks1 = value(&after, "cstrctl_ticks_total").unwrap();
    let samples1 = value(&after, "cstrctl_samples_accepted_total").unwrap();
    assert!(ticks1 > ticks0 && samples1 > samples0, "{ticks0} → {ticks1}, {samples0} → {samples1}");
    assert_eq!(value(&after, "cstrctl_rt_thread_allocations"), Some(0.0));
    let Pair { ctrl, plant, .. } = pair;
    plant.stop();
    ctrl.stop();
    let stats = Pair::read_stats(dir.path());
    assert_eq!(stats["rt_thread_allocations"], 0, "the real-time thread allocated");
    let ok = stats["samples_ok"].as_f64().unwrap();
    let rejected = stats["samples_rejected"].as_f64().unwrap();
    assert!(
        rejected <= 0.01 * ok,
        "{rejected} rejected of {ok}: {:?}",
        stats["rejected_by_reason"]
    );
    eprintln!(
        "metrics flood: {by_status:?}; slow client: {replies} replies of {sent} sent; loop: {} \
         ticks, {} deadline misses",
        stats["ticks"], stats["deadline_misses"]
    );
}

impl Pair {
    fn read_stats(dir: &Path) -> Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("stats.json")).unwrap()).unwrap()
    }
}
