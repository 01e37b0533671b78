//! The round-trip floor: a minimal UDP echo between two processes on 127.0.0.1, the way the
//! plant and the controller talk (40-byte datagrams, as the protocol's untagged ones), with
//! nothing else in the way: no filter, no tick grid, no HMAC.
//!
//! ```sh
//! cargo run --release --example udp_echo -- server 127.0.0.1:9200 --cpu 1 --fifo 80
//! cargo run --release --example udp_echo -- client 127.0.0.1:9200 --count 10000 --interval-us 1000 --cpu 0
//! ```
//!
//! The server prints `{"role":"server","listening":"IP:PORT"}` (port 0 binds a free one),
//! answers every datagram at once (blocking `recv_from`, then `send_to`), and exits
//! on a datagram starting with `quit` (the client sends one at the end unless `--keep-server`).
//! The client sends one datagram per `--interval-us` on absolute deadlines
//! (`clock_nanosleep(TIMER_ABSTIME)`), stamps `CLOCK_MONOTONIC` just before the send and just
//! after the reply is received (it waits in `ppoll`, as the plant does between samples), and
//! prints one JSON line with the percentiles of the round trip, µs:
//!
//! ```json
//! {"role":"client","count":10000,"lost":0,"p50_us":..,"p99_us":..,"p999_us":..,"max_us":..,"mean_us":..,"min_us":..}
//! ```
//!
//! Both ends take `--cpu C` (pin the process), `--fifo PRIO` (SCHED_FIFO),
//! `--timer-slack-ns N` and `--spin` (busy-poll the socket instead of sleeping in it: no
//! wakeup on that side; a spinning SCHED_FIFO server starves anything else on its CPU); the client also `--warmup N` (round trips before the timed ones,
//! default 100), `--size B` (payload bytes, default 40) and `--timeout-ms T` (a reply later
//! than this counts as lost, default 100).

use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::process::ExitCode;

use hdrhistogram::Histogram;

const USAGE: &str = "usage: udp_echo server ADDR [--cpu C] [--fifo PRIO] [--timer-slack-ns N] [--spin]\n       \
udp_echo client ADDR [--count N] [--interval-us U] [--cpu C] [--fifo PRIO] [--timer-slack-ns N] \
[--warmup N] [--size B] [--timeout-ms T] [--keep-server] [--spin]";

#[derive(Debug, Default)]
struct Opts {
    count: u64,
    interval_us: u64,
    cpu: Option<usize>,
    fifo: Option<i32>,
    timer_slack_ns: Option<u64>,
    warmup: u64,
    size: usize,
    timeout_ms: u64,
    keep_server: bool,
    spin: bool,
}

fn parse_opts(args: &[String]) -> Result<Opts, String> {
    let mut o = Opts {
        count: 10_000,
        interval_us: 1000,
        warmup: 100,
        size: 40,
        timeout_ms: 100,
        ..Opts::default()
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut val = || it.next().ok_or_else(|| format!("{a} needs a value"));
        let num = |s: &String| s.parse::<u64>().map_err(|_| format!("{a}: not a number: {s}"));
        match a.as_str() {
            "--count" => o.count = num(val()?)?,
            "--interval-us" => o.interval_us = num(val()?)?,
            "--cpu" => o.cpu = Some(num(val()?)? as usize),
            "--fifo" => o.fifo = Some(num(val()?)? as i32),
            "--timer-slack-ns" => o.timer_slack_ns = Some(num(val()?)?),
            "--warmup" => o.warmup = num(val()?)?,
            "--size" => o.size = num(val()?)? as usize,
            "--timeout-ms" => o.timeout_ms = num(val()?)?,
            "--keep-server" => o.keep_server = true,
            "--spin" => o.spin = true,
            _ => return Err(format!("unknown option {a}")),
        }
    }
    if o.size < 8 || o.size > 1400 {
        return Err("--size: 8..=1400 bytes".into());
    }
    Ok(o)
}

fn os_err(what: &str) -> String {
    format!("{what}: {}", std::io::Error::last_os_error())
}

/// Pin, timer slack and SCHED_FIFO for the whole process (it has one thread).
fn apply_rt(o: &Opts) -> Result<(), String> {
    if let Some(cpu) = o.cpu {
        // SAFETY: an all-zero cpu_set_t is the empty set; CPU_SET stays inside it for
        // cpu < CPU_SETSIZE, checked first; pid 0 is this thread.
        unsafe {
            if cpu >= libc::CPU_SETSIZE as usize {
                return Err(format!("--cpu {cpu}: out of range"));
            }
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(os_err(&format!("sched_setaffinity({cpu})")));
            }
        }
    }
    if let Some(ns) = o.timer_slack_ns {
        // SAFETY: PR_SET_TIMERSLACK takes one integer and touches no memory.
        if unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) } != 0 {
            return Err(os_err("prctl(PR_SET_TIMERSLACK)"));
        }
    }
    if let Some(prio) = o.fifo {
        let p = libc::sched_param { sched_priority: prio };
        // SAFETY: a valid sched_param for pid 0 (this thread).
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } != 0 {
            return Err(os_err(&format!("sched_setscheduler(SCHED_FIFO, {prio})")));
        }
    }
    Ok(())
}

fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid timespec out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn sleep_until(ns: u64) {
    let ts = libc::timespec {
        tv_sec: (ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (ns % 1_000_000_000) as _,
    };
    // SAFETY: a valid timespec; the remainder pointer may be null with TIMER_ABSTIME.
    while unsafe {
        libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut())
    } == libc::EINTR
    {}
}

/// Wait until `sock` is readable or `deadline_ns` passes (ppoll, as the plant waits).
fn wait_readable(sock: &UdpSocket, deadline_ns: u64) -> bool {
    loop {
        let rem = deadline_ns.saturating_sub(now_ns());
        if rem == 0 {
            return false;
        }
        let ts = libc::timespec {
            tv_sec: (rem / 1_000_000_000) as libc::time_t,
            tv_nsec: (rem % 1_000_000_000) as _,
        };
        let mut pfd = libc::pollfd { fd: sock.as_raw_fd(), events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd and a valid timespec; no signal mask change.
        let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if rc > 0 {
            return pfd.revents & libc::POLLIN != 0;
        }
        if rc == 0 {
            return false;
        }
        if std::io::Error::last_os_error().kind() != std::io::ErrorKind::Interrupted {
            return false;
        }
    }
}

fn server(addr: SocketAddr, o: &Opts) -> Result<(), String> {
    let sock = UdpSocket::bind(addr).map_err(|e| format!("bind {addr}: {e}"))?;
    apply_rt(o)?;
    let local = sock.local_addr().map_err(|e| format!("local_addr: {e}"))?;
    // The address actually bound (port 0 picks one), for a script to read.
    println!("{}", serde_json::json!({ "role": "server", "listening": local.to_string() }));
    use std::io::Write as _;
    let _ = std::io::stdout().flush();
    if o.spin {
        sock.set_nonblocking(true).map_err(|e| format!("nonblocking: {e}"))?;
    }
    let mut buf = [0u8; 2048];
    let mut echoed = 0u64;
    loop {
        let (n, src) = match sock.recv_from(&mut buf) {
            Ok(x) => x,
            Err(e)
                if e.kind() == std::io::ErrorKind::Interrupted
                    || e.kind() == std::io::ErrorKind::WouldBlock =>
            {
                continue;
            }
            Err(e) => return Err(format!("recv: {e}")),
        };
        if buf[..n].starts_with(b"quit") {
            break;
        }
        let _ = sock.send_to(&buf[..n], src);
        echoed += 1;
    }
    println!("{}", serde_json::json!({ "role": "server", "echoed": echoed }));
    Ok(())
}

fn client(addr: SocketAddr, o: &Opts) -> Result<(), String> {
    let sock = UdpSocket::bind("127.0.0.1:0").map_err(|e| format!("bind: {e}"))?;
    sock.set_nonblocking(true).map_err(|e| format!("nonblocking: {e}"))?;
    apply_rt(o)?;
    let mut hist = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)
        .map_err(|e| format!("histogram: {e}"))?;
    let (mut lost, mut late_replies) = (0u64, 0u64);
    let mut out = vec![0u8; o.size];
    let mut buf = [0u8; 2048];
    let period = o.interval_us.max(1) * 1000;
    let timeout = o.timeout_ms.max(1) * 1_000_000;
    let mut next = now_ns() + period;
    let t_start = now_ns();
    for seq in 0..o.warmup + o.count {
        sleep_until(next);
        next += period;
        out[..8].copy_from_slice(&seq.to_le_bytes());
        let sent = now_ns();
        if sock.send_to(&out, addr).is_err() {
            lost += u64::from(seq >= o.warmup);
            continue;
        }
        let mut got = None;
        // --spin: poll the socket without sleeping (no wakeup on either side: the transport
        // alone); otherwise sleep in ppoll until the reply comes, as the plant does.
        let ready = |s: &UdpSocket| {
            if o.spin { now_ns() < sent + timeout } else { wait_readable(s, sent + timeout) }
        };
        while got.is_none() && ready(&sock) {
            while let Ok((n, _)) = sock.recv_from(&mut buf) {
                let at = now_ns();
                if n >= 8 && buf[..8] == seq.to_le_bytes() {
                    got = Some(at);
                } else {
                    late_replies += 1;
                }
            }
        }
        match got {
            Some(at) if seq >= o.warmup => hist.saturating_record((at - sent).max(1)),
            Some(_) => {}
            None => lost += u64::from(seq >= o.warmup),
        }
        // Never fall behind by more than one period after a stall: like the loops measured.
        let now = now_ns();
        if next < now {
            next = now + period - (now - next) % period;
        }
    }
    let wall_s = (now_ns() - t_start) as f64 * 1e-9;
    if !o.keep_server {
        let _ = sock.send_to(b"quit", addr);
    }
    let us = |ns: u64| ns as f64 / 1000.0;
    let q = |p: f64| if hist.is_empty() { 0.0 } else { us(hist.value_at_quantile(p)) };
    println!(
        "{}",
        serde_json::json!({
            "role": "client",
            "count": hist.len(),
            "lost": lost,
            "late_replies": late_replies,
            "interval_us": o.interval_us,
            "size_bytes": o.size,
            "cpu": o.cpu,
            "fifo": o.fifo,
            "spin": o.spin,
            "p50_us": q(0.5),
            "p90_us": q(0.9),
            "p99_us": q(0.99),
            "p999_us": q(0.999),
            "max_us": if hist.is_empty() { 0.0 } else { us(hist.max()) },
            "min_us": if hist.is_empty() { 0.0 } else { us(hist.min()) },
            "mean_us": if hist.is_empty() { 0.0 } else { hist.mean() / 1000.0 },
            "wall_s": wall_s,
        })
    );
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let run = || -> Result<(), String> {
        let (role, rest) = args.split_first().ok_or(USAGE)?;
        let (addr, rest) = rest.split_first().ok_or(USAGE)?;
        let addr: SocketAddr = addr.parse().map_err(|_| format!("{addr}: not an IP:port"))?;
        if !addr.ip().is_loopback() {
            return Err(format!("{addr}: loopback addresses only"));
        }
        let o = parse_opts(rest)?;
        match role.as_str() {
            "server" => server(addr, &o),
            "client" => client(addr, &o),
            _ => Err(USAGE.into()),
        }
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("udp_echo: {e}");
            ExitCode::FAILURE
        }
    }
}
