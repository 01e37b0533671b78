//! Live floods against real processes on 127.0.0.1 (issue #5, "Bad input"): garbage,
//! malformed, replayed and forged datagrams while the loop runs. Like tests/it/hil.rs, nothing
//! here asserts a wall-clock latency: counts and control outcomes only.
//!
//! Two parts, because a datagram from a foreign address is refused as `source` before its
//! content is looked at, and a test cannot send from the plant's address while the plant
//! holds it:
//! - the whole loop (plant and controller processes, at `support::HIL_TIME_SCALE`) flooded
//!   from a foreign socket: every datagram counted as `source`, nothing forged applied, the set
//!   point still held (judged as in tests/it/hil.rs). Its deadline misses are printed, not
//!   asserted: how many a loaded host adds is a measurement, not a test;
//! - the test as the plant (it owns the plant's socket and spawns only the controller): valid
//!   samples and every kind of garbage from the plant's own address, each rejection counted
//!   under its reason with the exact number sent.

use std::collections::BTreeMap;
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::OwnedFd;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::support::{
    EXE, HIL_TIME_SCALE, KEY_HEX, beside, fail_keeping, held_k, key_bytes, median_error_k, serial,
    window_means, write_json,
};
use cstrctl::core::protocol::{self, Command, Key, MAX_DATAGRAM, Mode, Sample};
use cstrctl::hil::terminate;
use cstrctl::runtime::net::bind_loopback_inheritable;
use serde_json::{Value, json};

use crate::support::T_DESIRED_K;
const U_MAX: f64 = 1.5e-3;

/// A daemon started by a test, killed if the test panics before it stops it (an orphaned
/// controller would run until someone sends it SIGTERM).
struct Daemon(std::process::Child);

impl Daemon {
    fn start(what: &str, config: &Path, fd: &OwnedFd, log: &Path) -> Daemon {
        let args = [what, "--config", config.to_str().unwrap()];
        Daemon(cstrctl::hil::spawn_with_fd(Path::new(EXE), &args, fd, log).unwrap())
    }
}

impl std::ops::Deref for Daemon {
    type Target = std::process::Child;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl std::ops::DerefMut for Daemon {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

/// Datagrams the kernel dropped on the loopback UDP socket bound to `port` because its
/// receive buffer was full (the `drops` column of /proc/net/udp); None if not found.
fn udp_drops(port: u16) -> Option<u64> {
    let text = std::fs::read_to_string("/proc/net/udp").ok()?;
    text.lines().skip(1).find_map(|l| {
        let cols: Vec<&str> = l.split_whitespace().collect();
        let (ip, p) = cols.get(1)?.split_once(':')?;
        (ip == "0100007F" && u16::from_str_radix(p, 16).ok()? == port)
            .then(|| cols.last()?.parse().ok())?
    })
}

/// SplitMix64: a deterministic, dependency-free source of garbage.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
    fn pick<T: Copy>(&mut self, xs: &[T]) -> T {
        xs[self.below(xs.len() as u64) as usize]
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn sample(seq: u64, t: f64, temp: f64, key: Option<&Key>) -> Vec<u8> {
    let mut b = [0u8; MAX_DATAGRAM];
    let s = Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns: unix_ns() };
    let n = protocol::encode_sample(&s, key, &mut b);
    b[..n].to_vec()
}

fn command(seq: u64, u: f64, mode: Mode, key: Option<&Key>) -> Vec<u8> {
    let mut b = [0u8; MAX_DATAGRAM];
    let c = Command { seq, reply_to: seq, u_cal_cm2_s_k: u, mode };
    let n = protocol::encode_command(&c, key, &mut b);
    b[..n].to_vec()
}

/// Flag and tag a modified 40-byte body with the test key, independently of `protocol`, so
/// that the check behind the tag is the one that refuses it.
fn seal(body: &[u8], key: Option<&Key>) -> Vec<u8> {
    use hmac::{Hmac, Mac};
    let mut b = body[..40].to_vec();
    if key.is_none() {
        return b;
    }
    b[6] |= 1;
    let mut m = <Hmac<sha2::Sha256> as Mac>::new_from_slice(&key_bytes()).unwrap();
    m.update(&b);
    b.extend_from_slice(&m.finalize().into_bytes());
    b
}

/// The valid sample stream of the test-as-plant: sequence numbers in steps of 4 (the two
/// after each are left for samples the innovation gate refuses, the one before it for a
/// `stale` one), 0.1 s of plant time per sample, at the desired temperature (which the gate
/// always passes).
const STEP: u64 = 4;

fn plant_time_of(seq: u64) -> f64 {
    seq as f64 * 0.1 / STEP as f64
}

/// The kinds of garbage, each with the reason the controller must give.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Garbage {
    /// Not 40 or 72 bytes.
    Length,
    /// 40 bytes with the tag flag, or 72 without it.
    FlagLength,
    Magic,
    Version,
    Kind,
    Flags,
    /// Tagged, but no key configured.
    TagUnexpected,
    /// Untagged, key configured.
    TagMissing,
    /// A forged or corrupted tag.
    TagInvalid,
    Reserved,
    Mode,
    NonFinite,
    OutOfRange,
    /// A well-formed command at the controller.
    WrongKind,
    Implausible,
    /// A duplicate, or an old sequence number.
    Replay,
    /// A never-seen sequence number older than the newest applied.
    Stale,
    /// In sequence and plausible, but hundreds of kelvin off the estimate.
    Innovation,
}

impl Garbage {
    fn reason(self) -> &'static str {
        match self {
            Garbage::Length | Garbage::FlagLength => "length",
            Garbage::Magic => "magic",
            Garbage::Version => "version",
            Garbage::Kind => "kind",
            Garbage::Flags => "flags",
            Garbage::TagUnexpected => "tag_unexpected",
            Garbage::TagMissing => "tag_missing",
            Garbage::TagInvalid => "tag_invalid",
            Garbage::Reserved => "reserved",
            Garbage::Mode => "mode",
            Garbage::NonFinite => "non_finite",
            Garbage::OutOfRange => "out_of_range",
            Garbage::WrongKind => "wrong_kind",
            Garbage::Implausible => "implausible",
            Garbage::Replay => "replay",
            Garbage::Stale => "stale",
            Garbage::Innovation => "innovation",
        }
    }

    fn all(keyed: bool) -> Vec<Garbage> {
        use Garbage::*;
        let mut v = vec![
            Length,
            FlagLength,
            Magic,
            Version,
            Kind,
            Flags,
            Reserved,
            Mode,
            NonFinite,
            OutOfRange,
            WrongKind,
            Implausible,
            Replay,
            Stale,
            Innovation,
        ];
        v.extend(if keyed { vec![TagMissing, TagInvalid] } else { vec![TagUnexpected] });
        v
    }
}

/// One datagram of kind `g`. `last` is the newest valid sample's seq (a multiple of
/// [`STEP`], at least 200); `gated` is how many `innovation` samples were sent since it (0 or
/// 1: they take `last + 1` and `last + 2`). Sequence numbers of `replay`, `stale` and
/// `innovation` samples stay ≥ 16, so that none looks like a restarted plant.
fn garbage(g: Garbage, last: u64, gated: u64, key: Option<&Key>, rng: &mut Rng) -> Vec<u8> {
    let next = last + STEP;
    let base = || sample(next, plant_time_of(next), T_DESIRED_K, key);
    let huge_seq = |rng: &mut Rng| rng.pick(&[u64::MAX, last + 1_000_000, 0, 1, next]);
    match g {
        Garbage::Length => {
            let mut b = base();
            let len = loop {
                let n = rng.below(200) as usize;
                if n != 40 && n != 72 {
                    break n;
                }
            };
            b.resize(len, rng.next() as u8);
            b
        }
        Garbage::FlagLength => {
            let mut b = base();
            b[6] ^= 1;
            b
        }
        Garbage::Magic => {
            let mut b = base();
            let i = rng.below(4) as usize;
            b[i] = b[i].wrapping_add(1 + rng.below(255) as u8);
            b
        }
        Garbage::Version => {
            let mut b = base();
            b[4] = rng.pick(&[0u8, 4, 3, 0x7F, 0xFF]);
            b
        }
        Garbage::Kind => {
            let mut b = base();
            b[5] = rng.pick(&[0u8, 3, 4, 0x81, 0xFF]);
            b
        }
        Garbage::Flags => {
            let mut b = base();
            let bit = 1 + rng.below(15) as u32;
            let flags = u16::from_le_bytes([b[6], b[7]]) | (1 << bit);
            b[6..8].copy_from_slice(&flags.to_le_bytes());
            b
        }
        Garbage::TagUnexpected => {
            let mut b = base();
            b[6] |= 1;
            b.extend((0..32).map(|_| rng.next() as u8));
            b
        }
        Garbage::TagMissing => sample(next, plant_time_of(next), T_DESIRED_K, None),
        Garbage::TagInvalid => {
            let mut b = base();
            match rng.below(3) {
                // A bit of the body or of the tag flipped (not of bytes 0..8, whose checks
                // come before the tag's).
                0 | 1 => {
                    let i = 8 + rng.below(64) as usize;
                    b[i] ^= 1 << rng.below(8);
                }
                // A different key.
                _ => {
                    let other = Key::new(b"an attacker's guess at the key").unwrap();
                    b = sample(next, plant_time_of(next), 300.0, Some(&other));
                }
            }
            b
        }
        Garbage::Reserved => {
            let mut b = command(next, 0.0, Mode::Normal, None);
            b[33 + rng.below(7) as usize] = 1 + rng.below(255) as u8;
            seal(&b, key)
        }
        Garbage::Mode => {
            let mut b = command(next, 0.0, Mode::Normal, None);
            b[32] = 2 + rng.below(254) as u8;
            seal(&b, key)
        }
        Garbage::NonFinite => {
            let bad = rng.pick(&[f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -f64::NAN]);
            match rng.below(3) {
                0 => sample(huge_seq(rng), plant_time_of(next), bad, key),
                1 => sample(huge_seq(rng), bad, T_DESIRED_K, key),
                _ => command(huge_seq(rng), bad, Mode::Normal, key),
            }
        }
        Garbage::OutOfRange => {
            let neg = -rng.pick(&[1e-300, 0.1, 1.0, 1e9, f64::MAX]);
            match rng.below(2) {
                0 => sample(huge_seq(rng), neg, T_DESIRED_K, key),
                _ => command(huge_seq(rng), neg, Mode::Normal, key),
            }
        }
        Garbage::WrongKind => {
            let mode = rng.pick(&[Mode::Normal, Mode::FailSafe]);
            command(huge_seq(rng), rng.unit() * U_MAX, mode, key)
        }
        Garbage::Implausible => {
            let temp = rng.pick(&[
                -3.0,
                0.0,
                f64::MIN_POSITIVE,
                199.999,
                800.001,
                5000.0,
                1e300,
                -1e300,
                f64::MAX,
                f64::MIN,
            ]);
            let t = rng.pick(&[plant_time_of(next), 0.0, 1e300]);
            sample(huge_seq(rng), t, temp, key)
        }
        Garbage::Replay => {
            let seq = match rng.below(3) {
                // The newest again.
                0 => last,
                // An older one inside the 64-wide window (a valid one: accepted before).
                1 => last - STEP * (1 + rng.below(64 / STEP - 1)),
                // Older than the window, accepted or not.
                _ => 16 + rng.below(last - 64 - 16),
            };
            sample(seq, plant_time_of(seq), T_DESIRED_K, key)
        }
        // One per valid sample (never used: the window takes it, then it is too old).
        Garbage::Stale => sample(last - 1, plant_time_of(last - 1), T_DESIRED_K, key),
        // Up to two per valid sample, in sequence (the window takes them, the gate refuses).
        Garbage::Innovation => {
            let seq = last + 1 + gated;
            sample(seq, plant_time_of(seq), rng.pick(&[200.0, 800.0]), key)
        }
    }
}

fn write_key(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join("cstrctl.key");
    std::fs::write(&p, format!("{KEY_HEX}\n")).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
    p
}

fn warnings_about_authentication(log: &Path) -> usize {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter(|l| l.contains("WARN") && l.to_lowercase().contains("authenticat"))
        .count()
}

/// The test plays the plant: it owns the plant's socket, spawns the controller, and sends
/// valid samples with every kind of garbage between them from the plant's own address (and
/// some from a foreign socket). The sender waits for the command answering each valid sample
/// before it sends more (the controller answers a sample in the tick after it, so a
/// command's `reply_to` says that everything sent before has been read): the socket never
/// holds more than one burst, nothing is dropped, and every datagram's reason is known in
/// advance from the order it was sent in.
fn play_the_plant(keyed: bool) {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let k = crate::support::key();
    let key = keyed.then_some(&k);
    let (plant_fd, plant_addr): (OwnedFd, SocketAddr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    // A small P(0), so that the innovation gate is tight from the start: the NIS of a sample
    // at 200 or 800 K stays above 22 against a threshold of 10.83 (with the paper's P(0) = 2
    // the gate takes some 400 samples to tighten that far). The default gate otherwise.
    let mut cfg = json!({
        "listen": "fd:3",
        "plant": plant_addr.to_string(),
        "stats_path": d.join("stats.json"),
        "stats_interval_s": 0.5,
        "filter": { "p0": 0.001 },
    });
    if keyed {
        cfg["key_file"] = json!(write_key(d));
    }
    let cfg = write_json(&d.join("controller.json"), &cfg);
    let log = d.join("controller.log");
    let mut ctrl = Daemon::start("controller", &cfg, &ctrl_fd, &log);
    let plant = UdpSocket::from(plant_fd);
    plant.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let foreign = UdpSocket::bind("127.0.0.1:0").unwrap();

    let kinds = Garbage::all(keyed);
    let mut rng = Rng(if keyed { 0xC0FFEE } else { 0xBADC0DE });
    let mut expected: BTreeMap<&str, u64> = BTreeMap::new();
    let (mut valid, mut commands) = (0u64, 0u64);
    let mut buf = [0u8; 128];
    const SAMPLES: u64 = 600;
    const GARBAGE_FROM: u64 = 60;
    for i in 0..SAMPLES {
        let seq = STEP * i;
        if i >= GARBAGE_FROM {
            let last = seq - STEP;
            let (mut stale, mut gated) = (0, 0);
            for _ in 0..40 {
                let mut g = rng.pick(&kinds);
                // Their sequence numbers are used up: what follows is a plain replay.
                if (g == Garbage::Stale && stale == 1) || (g == Garbage::Innovation && gated == 2) {
                    g = Garbage::Replay;
                }
                plant.send_to(&garbage(g, last, gated, key, &mut rng), ctrl_addr).unwrap();
                *expected.entry(g.reason()).or_default() += 1;
                stale += u64::from(g == Garbage::Stale);
                gated += u64::from(g == Garbage::Innovation);
            }
            for _ in 0..2 {
                let g = rng.pick(&kinds);
                foreign.send_to(&garbage(g, last, 0, key, &mut rng), ctrl_addr).unwrap();
                foreign.send_to(&sample(seq, plant_time_of(seq), 300.0, key), ctrl_addr).unwrap();
                *expected.entry("source").or_default() += 2;
            }
        }
        plant.send_to(&sample(seq, plant_time_of(seq), T_DESIRED_K, key), ctrl_addr).unwrap();
        valid += 1;
        // Wait for the command that answers it (the first one: any command in normal mode).
        let t0 = Instant::now();
        loop {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "no command answered sample {seq}; see {}",
                log.display()
            );
            let Ok((n, src)) = plant.recv_from(&mut buf) else { continue };
            assert_eq!(src, ctrl_addr);
            let c = protocol::decode_command(&buf[..n], key)
                .unwrap_or_else(|r| panic!("the controller sent a bad command ({r:?})"));
            assert!(
                c.u_cal_cm2_s_k.is_finite() && (0.0..=U_MAX).contains(&c.u_cal_cm2_s_k),
                "{c:?}"
            );
            commands += 1;
            if c.reply_to >= seq && (seq > 0 || c.mode == Mode::Normal) {
                break;
            }
        }
    }
    // The foreign datagrams are not ordered with the plant's: give the loop time to read them.
    std::thread::sleep(Duration::from_millis(200));
    let drops = udp_drops(ctrl_addr.port());
    let st = terminate(&mut ctrl, Duration::from_secs(10)).unwrap();
    assert!(st.success(), "controller failed: {}", std::fs::read_to_string(&log).unwrap());
    let s = read_json(&d.join("stats.json"));
    eprintln!(
        "keyed {keyed}: {valid} valid samples, {} garbage, {commands} commands read, drops {drops:?}",
        expected.values().sum::<u64>()
    );
    // Pacing keeps the socket far from full; a drop would make the exact counts below wrong.
    assert_eq!(drops.unwrap_or(0), 0, "the controller's socket dropped datagrams");
    assert_eq!(f(&s["samples_ok"]) as u64, valid, "{s}");
    let got: BTreeMap<String, u64> =
        serde_json::from_value(s["rejected_by_reason"].clone()).unwrap();
    let want: BTreeMap<String, u64> = expected.iter().map(|(k, v)| (k.to_string(), *v)).collect();
    assert_eq!(got, want, "rejections by reason");
    assert_eq!(f(&s["samples_rejected"]) as u64, want.values().sum::<u64>());
    // Nothing forged started a session, broke the filter or forced a restart; the loop did
    // not allocate.
    assert_eq!(s["sessions"], 1, "{s}");
    assert_eq!(s["filter_failures"], 0, "{s}");
    assert_eq!(s["gate_restarts"], 0, "{s}");
    assert_eq!(s["rt_thread_allocations"], 0, "{s}");
    // The daemon says once, at start, that its input is unauthenticated, and only then.
    assert_eq!(warnings_about_authentication(&log), usize::from(!keyed), "{}", log.display());
}

#[test]
#[ignore = "full tier: 24,000 datagrams paced against a controller"]
fn garbage_from_the_plant_address_is_counted_by_reason_exactly() {
    let _turn = beside();
    play_the_plant(false);
}

#[test]
#[ignore = "full tier: 24,000 datagrams paced against a controller"]
fn garbage_from_the_plant_address_with_a_key_is_counted_by_reason_exactly() {
    let _turn = beside();
    play_the_plant(true);
}

/// What one run of the whole loop left behind.
struct LoopRun {
    ctrl: Value,
    plant: Value,
    /// (plant time, true temperature) of every sample period.
    record: Vec<(f64, f64)>,
    /// Flood datagrams the kernel took (send_to succeeded): to the controller, to the plant.
    flood_sent: (u64, u64),
    /// Kernel drops on the controller's and the plant's sockets.
    drops: (u64, u64),
}

/// Flood `targets` (alternating) from a socket of our own with up to `count` datagrams over
/// about `span`, starting after `delay`: random bytes, forged samples and commands that would
/// matter if they were believed (a cold temperature at the next sequence numbers, U = 0 at the
/// plant), replays and every kind of malformed datagram. Bounded in count and in time.
fn flood(
    targets: [SocketAddr; 2],
    count: u64,
    delay: Duration,
    span: Duration,
    stop: Arc<AtomicBool>,
) -> [u64; 2] {
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    s.set_nonblocking(true).unwrap();
    let mut rng = Rng(0xF100D);
    let kinds = Garbage::all(false);
    let mut sent = [0u64; 2];
    let t0 = Instant::now();
    while t0.elapsed() < delay && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let start = Instant::now();
    let mut n = 0u64;
    // Steady, not bursty: at most 256 datagrams per wake-up (a descheduled flooder does not
    // catch up with one burst of thousands), and none after 2.5 `span`s: a flooder starved by
    // a loaded host (a third of a CPU at load 23, 65,000 sent in `span` + 10 %) floods for
    // longer rather than less, still within the run.
    while n < count && start.elapsed() < span.mul_f64(2.5) {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let due = ((start.elapsed().as_secs_f64() / span.as_secs_f64()) * count as f64) as u64;
        let batch_end = due.min(count).min(n + 256);
        while n < batch_end {
            let which = (n % 2) as usize;
            // The real plant sends one sample per 0.1 s of plant time: forge the sequence
            // numbers it is at.
            let seq = ((start.elapsed() + delay).as_secs_f64() * HIL_TIME_SCALE / 0.1) as u64;
            let b = match rng.below(6) {
                0 => (0..rng.below(100)).map(|_| rng.next() as u8).collect(),
                1 => sample(seq + rng.below(4), seq as f64 * 0.1, 300.0, None),
                2 => command(1_000_000 + n, 0.0, Mode::Normal, None),
                3 => command(rng.below(16), 0.0, Mode::Normal, None),
                _ => garbage(rng.pick(&kinds), seq.max(200), 0, None, &mut rng),
            };
            if s.send_to(&b, targets[which]).is_ok() {
                sent[which] += 1;
            }
            n += 1;
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    sent
}

/// The plant's run of `DURATION_S` at HIL_TIME_SCALE, flooded from `FLOOD_FROM_S` for 3 s of
/// wall time (75 s of plant time; up to 7.5 s, 187 s, if the flooder is starved: `flood`).
const DURATION_S: f64 = 300.0;
const FLOOD_FROM_S: f64 = 100.0;

fn run_loop(dir: &Path) -> LoopRun {
    let (plant_fd, plant_addr) = bind_loopback_inheritable().unwrap();
    let (ctrl_fd, ctrl_addr) = bind_loopback_inheritable().unwrap();
    let targets = [ctrl_addr, plant_addr];
    let plant_cfg = write_json(
        &dir.join("plant-config.json"),
        &json!({
            "listen": "fd:3", "controller": ctrl_addr.to_string(), "time_scale": HIL_TIME_SCALE,
            "duration_s": DURATION_S, "command_timeout_ms": 200,
            "record_path": dir.join("plant.csv"), "summary_path": dir.join("plant.json"),
        }),
    );
    let ctrl_cfg = write_json(
        &dir.join("controller.json"),
        &json!({
            "listen": "fd:3", "plant": plant_addr.to_string(), "sample_timeout_ms": 200,
            "stats_path": dir.join("stats.json"), "stats_interval_s": 1.0,
        }),
    );
    let mut ctrl = Daemon::start("controller", &ctrl_cfg, &ctrl_fd, &dir.join("controller.log"));
    let mut plant = Daemon::start("plant", &plant_cfg, &plant_fd, &dir.join("plant.log"));
    let stop = Arc::new(AtomicBool::new(false));
    let flooder = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let delay = Duration::from_secs_f64(FLOOD_FROM_S / HIL_TIME_SCALE);
            flood(targets, 200_000, delay, Duration::from_secs(3), stop)
        })
    };
    // 300 s of plant time at ×25: 12 s; anything beyond a minute and a half is a hang.
    let t0 = Instant::now();
    let st = loop {
        if let Some(st) = plant.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(90) {
            stop.store(true, Ordering::Relaxed);
            let _ = terminate(&mut plant, Duration::from_secs(5));
            let _ = terminate(&mut ctrl, Duration::from_secs(5));
            panic!("the plant did not finish; see {}", dir.display());
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    stop.store(true, Ordering::Relaxed);
    let flood_sent = flooder.join().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let drops =
        (udp_drops(ctrl_addr.port()).unwrap_or(0), udp_drops(plant_addr.port()).unwrap_or(0));
    let cst = terminate(&mut ctrl, Duration::from_secs(10)).unwrap();
    assert!(st.success(), "plant: {}", std::fs::read_to_string(dir.join("plant.log")).unwrap());
    assert!(
        cst.success(),
        "controller: {}",
        std::fs::read_to_string(dir.join("controller.log")).unwrap()
    );
    let record = cstrctl::runtime::plant::read_record(&dir.join("plant.csv"))
        .unwrap()
        .iter()
        .map(|r| (r.t_s, r.temperature_k))
        .collect();
    drop((plant_fd, ctrl_fd));
    LoopRun {
        ctrl: read_json(&dir.join("stats.json")),
        plant: read_json(&dir.join("plant.json")),
        record,
        flood_sent: (flood_sent[0], flood_sent[1]),
        drops,
    }
}

fn reasons(v: &Value) -> BTreeMap<String, u64> {
    serde_json::from_value(v.clone()).unwrap()
}

#[test]
#[ignore = "full tier: a flood of 200,000 datagrams beside 300 s of plant time, 12 s"]
fn a_flood_from_a_foreign_socket_is_counted_and_the_loop_still_holds_the_set_point() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let flooded = run_loop(dir.path());
    let (c, p) = (&flooded.ctrl, &flooded.plant);
    let (to_ctrl, to_plant) = flooded.flood_sent;
    // Held: the median error from the flood's start to the end (see support::median_error_k).
    let (err, n) = median_error_k(&flooded.record, FLOOD_FROM_S, DURATION_S);
    // The run's summary (the deadline figures are the host's as much as the loop's).
    eprintln!(
        "flood sent {to_ctrl} to the controller, {to_plant} to the plant; drops {:?}; \
         controller {}; plant {}; deadline misses {}, missed cycles {}; median |T − T^d| \
         {err:.3} K from {FLOOD_FROM_S} s",
        flooded.drops,
        c["rejected_by_reason"],
        p["commands_rejected_by_reason"],
        c["deadline_misses"],
        c["missed_cycles"],
    );
    assert!(to_ctrl + to_plant > 100_000, "the flood did not get out: {to_ctrl} + {to_plant}");
    if err >= held_k() || n < 1500 {
        let w = window_means(&flooded.record, 25.0);
        fail_keeping(
            dir,
            &format!(
                "flooded: median |T − T^d| {err} K from {FLOOD_FROM_S} s ({n}); mean T per 25 s {w:?}"
            ),
        );
    }

    // Every flood datagram the controller read is a `source` rejection. The plant's own
    // samples come in order and without faults, so the only other reason is the innovation
    // gate's, for the odd sample in the tail of error model I's noise.
    let cr = reasons(&c["rejected_by_reason"]);
    assert!(cr.keys().all(|k| k == "source" || k == "innovation"), "{cr:?}");
    assert!(cr.get("innovation").copied().unwrap_or(0) < 100, "{cr:?}");
    let source = cr.get("source").copied().unwrap_or(0);
    assert!(source > 0 && source <= to_ctrl, "{cr:?} of {to_ctrl}");
    // Nothing is counted that was not sent; what is missing was dropped by the kernel
    // (counted by it: the socket's drops) or lost before the socket.
    let ctrl_in = f(&c["samples_ok"]) as u64 + f(&c["samples_rejected"]) as u64;
    let ctrl_sent = f(&p["datagrams_sent"]) as u64 + to_ctrl;
    assert!(
        ctrl_in + flooded.drops.0 <= ctrl_sent,
        "controller: {ctrl_in} counted + {} dropped > {ctrl_sent} sent",
        flooded.drops.0
    );
    assert!(f(&c["samples_ok"]) <= f(&p["datagrams_sent"]), "a forged sample was accepted");
    assert_eq!(c["sessions"], 1, "a forged sample started a session: {c}");
    assert_eq!(c["rt_thread_allocations"], 0, "the rejection path allocated: {c}");

    // The same at the plant: forged commands are `source` rejections and move nothing.
    let pr = reasons(&p["commands_rejected_by_reason"]);
    assert_eq!(pr.keys().collect::<Vec<_>>(), ["source"], "{pr:?}");
    assert!(pr["source"] > 0 && pr["source"] <= to_plant, "{pr:?} of {to_plant}");
    let plant_in = f(&p["commands_ok"]) as u64 + pr.values().sum::<u64>();
    let plant_sent = f(&c["commands"]) as u64 - f(&c["send_errors"]) as u64 + to_plant;
    assert!(
        plant_in + flooded.drops.1 <= plant_sent,
        "plant: {plant_in} counted + {} dropped > {plant_sent} sent",
        flooded.drops.1
    );
    assert!(f(&p["commands_ok"]) <= f(&c["commands"]), "a forged command was applied");
    // A new controller session only after a command timeout (a stalled loop), never forged.
    assert_eq!(
        f(&p["controller_sessions"]),
        1.0 + f(&p["timeouts"]),
        "a forged command started a session: {p}"
    );
}
