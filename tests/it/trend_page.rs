//! The live trend page (issue 24, part 3) in a real browser against a running HIL pair: headless
//! Chromium opens the page, lets its script take the server-sent events, and the DOM it leaves
//! (the chart container's data-* attributes) is read twice, seconds apart: more points, a newer
//! last point, a measured temperature the plant really sent and an estimate near the plant's
//! true temperature; and each chart's drawn layout (its own data-*: plot area, ranges, ticks),
//! for the scales and the shared time axis of issue 34; and the status table's rows as the
//! operator reads them: a plant whose read-back lies shows the `actuator` row and alarm
//! (issue 32), an honest one a read-back that agrees. And the must-hold of the endpoint for the page's stream: beside clients that
//! never read their events the loop keeps ticking and the endpoint keeps serving.
//! Outcomes only: every wait is a bound for something to happen at all.
//!
//! Needs Debian's `chromium` (skipped loudly without it, except under CI, where `.ci/run`
//! installs it). The page's chart library is embedded in the binary, so nothing else.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cstrctl::runtime::net::bind_loopback_inheritable;
use serde_json::{Value, json};

use crate::support::{
    Daemon, HIL_TIME_SCALE, beside, cannot_run, serial, shipped_filter, write_json,
};

/// A plant and its controller in `dir`, the controller's HTTP endpoint on a free loopback
/// port.
struct Pair {
    ctrl: Daemon,
    plant: Daemon,
    http: SocketAddr,
    dir: PathBuf,
}

/// `base` with the fields of `extra` (an object) set over it.
fn with(mut base: Value, extra: &Value) -> Value {
    for (k, v) in extra.as_object().unwrap() {
        base[k] = v.clone();
    }
    base
}

impl Pair {
    /// `http`: fields of the controller's `http` section; `plant`, `controller`: fields of
    /// their configs, over the test's own.
    fn start(dir: &Path, http: Value, plant: Value, controller: Value) -> Pair {
        let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
        let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
        let plant_cfg = write_json(
            &dir.join("plant.json"),
            &with(
                json!({ "listen": "fd:3", "controller": ctrl_addr.to_string(),
                        "time_scale": HIL_TIME_SCALE, "record_path": dir.join("plant.csv") }),
                &plant,
            ),
        );
        let h = with(json!({ "listen": "127.0.0.1:0" }), &http);
        let ctrl_cfg = write_json(
            &dir.join("controller.json"),
            &with(
                json!({ "listen": "fd:3", "plant": plant_addr.to_string(),
                        "stats_interval_s": 1, "stats_path": dir.join("stats.json"), "http": h,
                        "telemetry_path": dir.join("telemetry.csv"),
                        "filter": shipped_filter() }),
                &controller,
            ),
        );
        let log = dir.join("controller.log");
        let ctrl = Daemon::start("controller", &ctrl_cfg, &ctrl_fd, &log);
        let plant = Daemon::start("plant", &plant_cfg, &plant_fd, &dir.join("plant.log"));
        let http = wait_for("the endpoint's address in the log", Duration::from_secs(30), || {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let line = text.lines().find(|l| l.contains("http endpoint listening"))?;
            let addr = line.split("listen=").nth(1)?.split_whitespace().next()?;
            addr.parse().ok()
        });
        Pair { ctrl, plant, http, dir: dir.to_path_buf() }
    }

    /// `/trend/data`: the ring and the status.
    fn data(&self) -> Value {
        let (status, body) = get(self.http, "/trend/data");
        assert_eq!(status, 200, "{body}");
        serde_json::from_str(&body).unwrap_or_else(|e| panic!("{e}: {body}"))
    }

    fn stop(self) -> (Value, String) {
        self.plant.stop();
        self.ctrl.stop();
        let stats = std::fs::read_to_string(self.dir.join("stats.json")).unwrap();
        let log = std::fs::read_to_string(self.dir.join("controller.log")).unwrap_or_default();
        (serde_json::from_str(&stats).unwrap(), log)
    }
}

/// Poll `f` every 100 ms until it gives a value; at most `limit` (a bound for a hang).
fn wait_for<T>(what: &str, limit: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(t0.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A GET of `path` on its own connection: the status and the body (whole replies have a
/// content-length; `Connection: close` ends the rest).
fn get(addr: SocketAddr, path: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    (status, body.to_string())
}

/// The browser, if installed.
fn chromium() -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join("chromium")).find(|p| p.is_file())
}

/// Open `url` in headless Chromium (a private profile in `profile`), let the page run, and
/// give back the data-* attributes of its chart container, each chart's (prefixed with its
/// id) and the status table's rows (`row.NAME`: the value shown; `row.NAME.bad`: "true"
/// when it is marked as bad). The page closes its stream after
/// the events its URL asks for (`?events=N`): a headless browser's virtual time stands still
/// while a stream is open, and `--dump-dom` waits for it.
fn dom_read(browser: &Path, url: &str, profile: &Path) -> HashMap<String, String> {
    let mut child = Command::new(browser)
        .args([
            "--headless=new",
            // Root in a container has no user namespace for the sandbox.
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-extensions",
            &format!("--user-data-dir={}", profile.display()),
            "--virtual-time-budget=10000",
            "--dump-dom",
            url,
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut out = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = out.read_to_string(&mut s);
        s
    });
    let t0 = Instant::now();
    while matches!(child.try_wait(), Ok(None)) {
        if t0.elapsed() > Duration::from_secs(90) {
            let _ = child.kill();
            panic!("chromium did not finish {url} within 90 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let dom = reader.join().unwrap();
    let mut attrs = tag_attrs(&dom, "<section id=\"trend\"", "")
        .unwrap_or_else(|| panic!("no chart in:\n{dom}"));
    // Each chart's drawn layout, as `chart-t.plot-x` etc.
    for chart in CHARTS {
        let prefix = format!("{chart}.");
        let found = tag_attrs(&dom, &format!("<div id=\"{chart}\""), &prefix);
        attrs.extend(found.unwrap_or_else(|| panic!("no {chart} in:\n{dom}")));
    }
    for (name, value, bad) in status_rows(&dom) {
        attrs.insert(format!("row.{name}.bad"), bad.to_string());
        attrs.insert(format!("row.{name}"), value);
    }
    attrs
}

/// The rows of the page's status table in `dom`: (name, value, marked bad). The page's script
/// fills it with text nodes (`textContent`), which the serialised DOM escapes.
fn status_rows(dom: &str) -> Vec<(String, String, bool)> {
    let Some(from) = dom.find("<table id=\"status\">") else { return Vec::new() };
    let table = &dom[from..from + dom[from..].find("</table>").unwrap_or(0)];
    let unescape = |t: &str| {
        t.replace("&lt;", "<")
            .replace("&gt;", ">")
            .replace("&nbsp;", "\u{a0}")
            .replace("&amp;", "&")
    };
    table
        .split("<tr>")
        .skip(1)
        .filter_map(|tr| {
            let mut cells = tr.split("<td").skip(1).map(|td| {
                let (attrs, rest) = td.split_once('>').unwrap_or(("", ""));
                let text = rest.split("</td>").next().unwrap_or("");
                (unescape(text), attrs.contains("class=\"bad\""))
            });
            let (name, _) = cells.next()?;
            let (value, bad) = cells.next()?;
            Some((name, value, bad))
        })
        .collect()
}

/// The page's charts, top to bottom: T̂ and the set point on their own scale, the
/// measurements (optional), U, the sign of β, the deadline misses.
const CHARTS: [&str; 5] = ["chart-t", "chart-y", "chart-u", "chart-b", "chart-m"];

/// The data-* attributes of the tag that starts with `start` in `dom`, their names prefixed.
fn tag_attrs(dom: &str, start: &str, prefix: &str) -> Option<HashMap<String, String>> {
    let from = dom.find(start)?;
    let tag = &dom[from..from + dom[from..].find('>')?];
    let mut attrs = HashMap::new();
    let mut rest = tag;
    while let Some(i) = rest.find(" data-") {
        rest = &rest[i + 6..];
        let (name, after) = rest.split_once("=\"")?;
        let (value, after) = after.split_once('"')?;
        attrs.insert(format!("{prefix}{name}"), value.to_string());
        rest = after;
    }
    Some(attrs)
}

/// Issue 34, point 4: what the charts' layout must show. T̂ and the set point on a scale of
/// their own (the measurements' ±50 K noise set it to 300–650 K, where T̂ against T^d at
/// 1–10 K was a few pixels): a chart of only those two whose range holds the last of each,
/// narrower than the measurements' (when shown; optional, `?measured=0` hides them). Every
/// chart shown on the same ten minutes, ending at the newest point, in a plot area of the
/// same left edge and width, the newest point at the same x (the β chart's was narrower, the
/// same instant at another x). β's axis labelled −, 0 and + (it had "0" only); U at least
/// four ticks (it had two).
fn check_layout(read: &HashMap<String, String>, measured: bool) {
    let at = |chart: &str, name: &str| num(read, &format!("{chart}.{name}"));
    let shown: Vec<&str> =
        CHARTS.into_iter().filter(|c| read[&format!("{c}.shown")] == "true").collect();
    let want: Vec<&str> = CHARTS.into_iter().filter(|c| measured || *c != "chart-y").collect();
    assert_eq!(shown, want, "{read:?}");
    assert_eq!(read["measured"], if measured { "shown" } else { "hidden" });
    let last = num(read, "last-time");
    for c in &shown {
        for name in ["plot-x", "plot-w", "x-of-last", "x-from", "x-to"] {
            assert_eq!(at(c, name), at("chart-t", name), "{c}'s {name}: {read:?}");
        }
        assert!(at(c, "plot-w") > 100.0, "{c}: {read:?}");
    }
    assert_eq!(at("chart-t", "x-to"), last, "the charts end at the newest point: {read:?}");
    assert_eq!(at("chart-t", "x-to") - at("chart-t", "x-from"), 600_000.0, "ten minutes");
    assert_eq!(read["chart-t.series"], "T̂|set point", "{read:?}");
    let (lo, hi) = (at("chart-t", "y-from"), at("chart-t", "y-to"));
    for v in [num(read, "last-t-hat"), num(read, "last-setpoint")] {
        assert!(lo < v && v < hi, "{v} K outside T̂'s scale {lo}–{hi} K");
    }
    assert!(read["chart-t.y-ticks"].split(' ').count() >= 4, "{read:?}");
    if measured {
        assert_eq!(read["chart-y.series"], "T measured|T̂", "{read:?}");
        let span = at("chart-y", "y-to") - at("chart-y", "y-from");
        assert!(
            hi - lo < span,
            "T̂'s scale {lo}–{hi} K no narrower than the measurements' {span} K"
        );
    }
    assert_eq!(read["chart-b.y-ticks"], "− 0 +", "{read:?}");
    assert_eq!(read["chart-b.series"], "sign of β");
    let u_ticks: Vec<&str> = read["chart-u.y-ticks"].split(' ').collect();
    assert!(u_ticks.len() >= 4, "U's ticks: {u_ticks:?}");
}

fn num(attrs: &HashMap<String, String>, name: &str) -> f64 {
    attrs.get(name).and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("{name}: {attrs:?}"))
}

/// How far T̂ may be from the plant's true T, K, as the median over a run: about ten times the
/// estimator's median RMS error under error model I (0.359 K over 50–500 s,
/// docs/PERFORMANCE.md), so that an estimate that does not follow the plant fails and the
/// filter's own error does not. (The controller runs the shipped filter for it: the paper's,
/// P faded, stays kelvins off after a host stall upset the plant.)
const ESTIMATE_NEAR_K: f64 = 3.0;

/// The browser, and the pair of daemons in `dir` past the filter's first 50 s of plant time
/// (2 s of wall at ×25), where its error is the transient's, not the estimator's; None (said,
/// or failed on CI) without a browser.
fn browser_and_pair(dir: &Path, plant: Value, controller: Value) -> Option<(PathBuf, Pair)> {
    let Some(browser) = chromium() else {
        if cannot_run("trend_page", "no chromium on PATH (apt-get install chromium)") {
            return None;
        }
        unreachable!()
    };
    let pair = Pair::start(dir, json!({}), plant, controller);
    wait_for("50 s of plant time on the page", Duration::from_secs(60), || {
        let d = pair.data();
        (d["status"]["plant_time_s"].as_f64()? > 50.0).then_some(())
    });
    Some((browser, pair))
}

/// What a read of the page must show after `events` events: it took them (one reset, then
/// updates), the set point, the last measured point a temperature the plant sent (its record,
/// exactly: the values go through JSON and JavaScript as shortest round-trip decimals), the
/// last T̂ one the controller computed (its telemetry, exactly), and U within the shipped
/// bounds. The row of the plant's record it showed.
fn check_read(
    read: &HashMap<String, String>,
    events: f64,
    record: &[cstrctl::runtime::plant::RecordRow],
    telemetry: &[cstrctl::runtime::controller::stats::TelemetryRow<'static>],
    log: &str,
) -> usize {
    assert_eq!(read["state"], "done", "the page took its events: {read:?}\n{log}");
    assert_eq!(read["resets"], "1", "one reset, then updates: {read:?}");
    assert!(num(read, "updates") >= events, "{read:?}");
    assert!(num(read, "last-setpoint") == crate::support::T_DESIRED_K, "{read:?}");
    let t = num(read, "last-t");
    let i = record
        .iter()
        .rposition(|r| r.measured_temperature_k == t)
        .unwrap_or_else(|| panic!("the page's last T {t} K is no sample the plant sent"));
    let t_hat = num(read, "last-t-hat");
    assert!(
        telemetry.iter().any(|r| r.temperature_hat_k == Some(t_hat)),
        "the page's last T̂ {t_hat} K is no estimate the controller made"
    );
    let u = num(read, "last-u");
    assert!((0.0..=0.0015).contains(&u), "U within the shipped bounds: {u}");
    i
}

/// The loop controlled while the page was read: the page says auto unless a host stall sent
/// the loop fail-safe for its deadline misses (its telemetry says so, and the page then
/// rightly shows it), and T̂ follows the plant: the median |T̂ − T| over the run past the
/// filter's first 50 s (every tick's T̂ in the telemetry against the plant's true T at its
/// sample) within ESTIMATE_NEAR_K. A median, as the HIL tests judge control: the T̂ of one
/// instant is kelvins off after a host stall upset the plant, and that is the host's.
fn check_control(
    read: &HashMap<String, String>,
    record: &[cstrctl::runtime::plant::RecordRow],
    telemetry: &[cstrctl::runtime::controller::stats::TelemetryRow<'static>],
) {
    let starved = telemetry.iter().any(|r| r.fail_safe_reasons.contains("deadline_misses"));
    assert!(read["mode"] == "auto" || starved, "{read:?}");
    let truth: HashMap<u64, f64> =
        record.iter().map(|r| (r.t_s.to_bits(), r.temperature_k)).collect();
    let mut err: Vec<f64> = telemetry
        .iter()
        .filter_map(|r| {
            let t = r.plant_time_s.filter(|t| *t >= 50.0)?;
            Some((r.temperature_hat_k? - truth.get(&t.to_bits())?).abs())
        })
        .collect();
    err.sort_by(f64::total_cmp);
    assert!(err.len() > 1000, "{} ticks with a sample past 50 s", err.len());
    let median = err[err.len() / 2];
    assert!(median < ESTIMATE_NEAR_K, "median |T̂ − T| {median} K over the run past 50 s");
}

/// The plant's record and the controller's telemetry, once both daemons stopped; and their
/// stats and the controller's log.
fn stop_and_read(
    pair: Pair,
) -> (
    Vec<cstrctl::runtime::plant::RecordRow>,
    Vec<cstrctl::runtime::controller::stats::TelemetryRow<'static>>,
    Value,
    String,
) {
    let dir = pair.dir.clone();
    let (stats, log) = pair.stop();
    let record = cstrctl::runtime::plant::read_record(&dir.join("plant.csv")).unwrap();
    let telemetry =
        cstrctl::runtime::controller::stats::read_telemetry(&dir.join("telemetry.csv")).unwrap();
    (record, telemetry, stats, log)
}

/// When the fast tier's lying read-back starts, plant s (the page is read past 50 s).
const LIE_FROM_S: f64 = 20.0;

/// The fast tier's Chromium read: the page, opened once in a real browser, takes its events
/// and shows what the plant and the controller did; the plant's read-back lies (protocol
/// version 2, a constant U of 1e-3 from 20 s of plant time on, while the law commands 0, U^d
/// or u_max: `actuator_fault`), so the status table shows the `actuator` row as the
/// operator reads it, the read-back disagreeing, the estimate on the commanded U and the
/// other hypothesis's T̂, marked bad, and the alarm standing. (A lie changes nothing the loop
/// does: tests/it/actuator.rs. Whether the loop held the set point meanwhile is the full
/// tier's test below and the HIL tests': a host loaded past what the loop can bear sends it
/// fail-safe, rightly, and the page then shows that.)
#[test]
fn the_page_in_a_browser_shows_the_plant_the_estimate_and_a_read_back_that_disagrees() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let plant = json!({ "protocol": { "version": 2 },
        "actuator_fault": { "kind": "report_constant", "from_s": LIE_FROM_S,
                            "u_cal_cm2_s_k": 1e-3 } });
    let controller = json!({ "protocol": { "version": 2 },
                             "alarms": crate::support::shipped_controller()["alarms"] });
    let Some((browser, pair)) = browser_and_pair(dir.path(), plant, controller) else { return };
    // The alarm stands before the page is opened (a bound for a hang).
    wait_for("the actuator alarm", Duration::from_secs(60), || {
        let alarms = pair.data()["status"]["alarms"].clone();
        alarms.as_array()?.iter().any(|a| a["name"] == "actuator").then_some(())
    });
    let url = format!("http://{}/trend?events=5", pair.http);
    let profile = tempfile::tempdir().unwrap();
    let read = dom_read(&browser, &url, profile.path());
    let (record, telemetry, stats, log) = stop_and_read(pair);
    check_read(&read, 5.0, &record, &telemetry, &log);
    check_layout(&read, true);
    assert!(["auto", "fail-safe"].contains(&read["mode"].as_str()), "{read:?}");
    let row = &read["row.actuator"];
    let prefix = "read-back disagrees (value); estimate on the commanded U, other T̂ ";
    let other: f64 = row
        .strip_prefix(prefix)
        .and_then(|r| r.strip_suffix(" K"))
        .and_then(|k| k.parse().ok())
        .unwrap_or_else(|| panic!("the actuator row: {row:?}: {read:?}"));
    assert!((300.0..700.0).contains(&other), "the other T̂ {other} K");
    assert_eq!(read["row.actuator.bad"], "true", "{read:?}");
    let alarms = &read["row.alarms"];
    assert!(alarms.split(", ").any(|a| a == "actuator UNACK"), "{alarms:?}: {read:?}");
    assert_eq!(read["row.alarms.bad"], "true");
    assert_eq!(stats["estimate_integrates"], "commanded", "{stats}");
    assert_eq!(stats["rt_thread_allocations"], 0, "{stats}");
}

/// Two reads seconds apart: the values move with the plant, and the loop controlled.
#[test]
#[ignore = "full tier: two browser reads of a running pair, 15 s"]
fn the_page_in_a_browser_plots_values_that_move_with_the_plant() {
    let _s = serial();
    let dir = tempfile::tempdir().unwrap();
    let honest = json!({ "protocol": { "version": 2 } });
    let Some((browser, pair)) = browser_and_pair(dir.path(), honest.clone(), honest) else {
        return;
    };
    let url = format!("http://{}/trend?events=10", pair.http);
    let profile = tempfile::tempdir().unwrap();
    let first = dom_read(&browser, &url, profile.path());
    std::thread::sleep(Duration::from_secs(3));
    // The second without the measurements' chart (the toggle's state from the URL).
    let second = dom_read(&browser, &format!("{url}&measured=0"), profile.path());
    let (record, telemetry, stats, log) = stop_and_read(pair);
    check_layout(&first, true);
    check_layout(&second, false);
    let a = check_read(&first, 10.0, &record, &telemetry, &log);
    let b = check_read(&second, 10.0, &record, &telemetry, &log);
    check_control(&first, &record, &telemetry);
    check_control(&second, &record, &telemetry);
    assert!(num(&second, "points") > num(&first, "points"), "more points: {first:?} {second:?}");
    assert!(num(&second, "last-time") > num(&first, "last-time"), "{first:?} {second:?}");
    // The second read's last sample is a later one.
    assert!(b > a, "the second read's last sample is later: rows {a} and {b}");
    assert_ne!(first["last-t"], second["last-t"]);
    // An honest plant's read-back (version 2) agrees, and no actuator alarm stands.
    for read in [&first, &second] {
        assert_eq!(read["row.actuator"], "read-back agrees with the commands", "{read:?}");
        assert_eq!(read["row.actuator.bad"], "false", "{read:?}");
        assert!(!read["row.alarms"].contains("actuator"), "{read:?}");
    }
    assert_eq!(stats["rt_thread_allocations"], 0, "{stats}");
}

#[test]
#[ignore = "full tier: 200 s of plant time beside twelve clients that never read, 10 s"]
fn beside_clients_that_never_read_their_events_the_loop_keeps_ticking_and_serving() {
    let _s = beside();
    let dir = tempfile::tempdir().unwrap();
    let pair = Pair::start(dir.path(), json!({ "max_connections": 16 }), json!({}), json!({}));
    wait_for("points in the ring", Duration::from_secs(30), || {
        (pair.data()["points"].as_array()?.len() > 20).then_some(())
    });
    let before = pair.data()["status"].clone();
    // Twelve clients that ask for the events and never read: a small receive buffer, so their
    // connections back up soon.
    let deaf: Vec<socket2::Socket> = (0..12)
        .map(|_| {
            let s =
                socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
            s.set_recv_buffer_size(2048).unwrap();
            s.connect(&pair.http.into()).unwrap();
            let req = format!("GET /trend/events HTTP/1.1\r\nHost: {}\r\n\r\n", pair.http);
            let mut w: &socket2::Socket = &s;
            w.write_all(req.as_bytes()).unwrap();
            s
        })
        .collect();
    // The endpoint keeps answering beside them and the loop keeps ticking and taking samples,
    // for 200 s of plant time (8 s of wall at ×25). (`clients` of /trend/data counts the
    // event streams open.) The kernel takes what they do not read, up to its bound on a
    // socket's send buffer; a stream whose connection then stands still is closed by the
    // server's idle bound, one that falls behind the channel is dropped (`runtime::trend`'s
    // tests); here they are stuck, and must cost the loop nothing.
    let clients = |d: &Value| d["clients"].as_u64().unwrap();
    let serving = || {
        let (code, metrics) = get(pair.http, "/metrics");
        assert_eq!(code, 200, "{metrics}");
        pair.data()
    };
    wait_for("the twelve streams open", Duration::from_secs(30), || {
        (clients(&serving()) >= 12).then_some(())
    });
    let plant_time = |s: &Value| s["plant_time_s"].as_f64().unwrap();
    let after = wait_for("200 s of plant time beside them", Duration::from_secs(120), || {
        let s = serving()["status"].clone();
        (plant_time(&s) > plant_time(&before) + 200.0).then_some(s)
    });
    let ticks = |s: &Value| s["ticks"].as_u64().unwrap();
    let ok = |s: &Value| s["samples_ok"].as_u64().unwrap();
    assert!(ticks(&after) > ticks(&before) && ok(&after) > ok(&before), "{before}\n{after}");
    assert!(clients(&serving()) >= 12, "still open");
    // Gone with their clients.
    drop(deaf);
    wait_for("the streams of the clients gone", Duration::from_secs(60), || {
        (clients(&serving()) == 0).then_some(())
    });
    // A reading client then gets its reset and its updates.
    let mut s = TcpStream::connect(pair.http).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET /trend/events HTTP/1.1\r\nHost: {}\r\n\r\n", pair.http).unwrap();
    let mut got = Vec::new();
    let mut buf = vec![0u8; 4096];
    while !String::from_utf8_lossy(&got).contains("event: points") {
        let n = s.read(&mut buf).unwrap();
        assert!(n > 0, "{}", String::from_utf8_lossy(&got));
        got.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&got);
    assert!(text.starts_with("HTTP/1.1 200") && text.contains("event: reset"), "{text}");
    assert!(text.to_ascii_lowercase().contains("content-type: text/event-stream"), "{text}");
    let (stats, log) = pair.stop();
    let ticks_total = stats["ticks"].as_u64().unwrap();
    assert!(ticks_total > ticks(&after), "{stats}");
    assert_eq!(stats["rt_thread_allocations"], 0, "{stats}");
    eprintln!(
        "trend_page: {} deadline misses in {} ticks beside 12 clients that never read \
         (printed, not asserted)",
        stats["deadline_misses"], ticks_total
    );
    assert!(!log.contains("panicked"), "{log}");
}

/// The controller's resident memory, MB (`VmRSS`).
fn rss_mb(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap();
    kb / 1024.0
}

/// Issue 34, point 3: each stalled `/trend/events` client held a copy of the ring (0.42 MB
/// full); 1,000 of them at `http.max_connections` 1024 took the controller from 38 to 461 MB
/// of RSS, and 443 MB stayed after they closed. Now the ring's blocks are shared: 1,000
/// stalled streams of a full ring (6,000 points, as ten minutes of running leave,
/// `TestHooks::trend_prefill_points`) stay under 64 MB, and memory goes back when they close.
/// Stalled: connected, the request sent, nothing ever read. (This process's open-files limit
/// is raised for its 1,000 sockets; the controller raises its own.)
#[test]
#[ignore = "full tier: 1,000 connections to a controller with a full ring, 10 s"]
fn a_thousand_stalled_event_streams_of_a_full_ring_stay_under_64_mb() {
    let _s = serial();
    cstrctl::runtime::os::raise_open_files_limit();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // No plant: the ring is filled at start; what matters is the endpoint's memory.
    let (_plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, _) = bind_loopback_inheritable().unwrap();
    let cfg = write_json(
        &d.join("controller.json"),
        &json!({ "listen": "fd:3", "plant": plant_addr.to_string(),
                 "stats_path": d.join("stats.json"), "log": { "target": "stderr" },
                 "http": { "listen": "127.0.0.1:0", "max_connections": 1024 } }),
    );
    let log = d.join("controller.log");
    let args = ["controller", "--config", cfg.to_str().unwrap()];
    let hooks = [("CSTRCTL_TEST_HOOKS", r#"{"trend_prefill_points": 6000}"#)];
    let ctrl = Daemon(
        cstrctl::hil::spawn_with_fd_env(
            Path::new(crate::support::EXE),
            &args,
            &ctrl_fd,
            &log,
            &hooks,
        )
        .unwrap(),
    );
    let pid = ctrl.0.id();
    let http: SocketAddr = wait_for("the endpoint's address", Duration::from_secs(30), || {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        let line = text.lines().find(|l| l.contains("http endpoint listening"))?;
        line.split("listen=").nth(1)?.split_whitespace().next()?.parse().ok()
    });
    let data = |want: Option<u64>| {
        wait_for("the ring and the clients", Duration::from_secs(60), || {
            let (status, body) = get(http, "/trend/data");
            let v: Value = serde_json::from_str(&body).ok()?;
            let full = status == 200 && v["points"].as_array()?.len() == 6000;
            (full && want.is_none_or(|n| v["clients"].as_u64() == Some(n))).then_some(v)
        })
    };
    data(None);
    let before = rss_mb(pid);
    // 1,000 clients that ask for the events and never read a byte (a small receive buffer,
    // so the server's writes back up at once).
    let stalled: Vec<TcpStream> = (0..1000)
        .map(|_| {
            let s =
                socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
            s.set_recv_buffer_size(4096).unwrap();
            s.connect(&http.into()).unwrap();
            let mut s: TcpStream = s.into();
            s.write_all(b"GET /trend/events HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
            s
        })
        .collect();
    data(Some(1000));
    // Every stream has had its reset's pieces queued (the server's writes block meanwhile).
    std::thread::sleep(Duration::from_secs(1));
    let open = rss_mb(pid);
    drop(stalled);
    data(Some(0));
    let after = wait_for("memory given back", Duration::from_secs(20), || {
        let r = rss_mb(pid);
        (r < open - 0.5 * (open - before)).then_some(r)
    });
    ctrl.stop();
    eprintln!(
        "controller RSS: {before:.1} MB with a full ring, {open:.1} MB with 1,000 stalled event \
         streams, {after:.1} MB after they closed"
    );
    assert!(open < 64.0, "{open:.1} MB with 1,000 stalled streams");
}
