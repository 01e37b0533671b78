//! One sample of the controller's core with a version-2 read-back, as the shipped
//! configuration runs it: the codec, the read-back check, the estimator and the law
//! (`ControllerCore::handle_datagram`), then the tick's command (`poll_command`). Two
//! read-backs: one that agrees with the commands (one filter) and one that reports a constant
//! U the law does not command (issue 32: two filters side by side, the second hypothesis of
//! U; docs/PERFORMANCE.md, section 5, "The second hypothesis"). The same file built on a
//! commit before issue 32 measures the core without the check and the bank (the read-back
//! integrated as it comes), so the two builds can take turns.
//!
//! Run: `cargo bench --bench readback`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use cstrctl::core::controller::ControllerCore;
use cstrctl::core::protocol::{self, MAX_DATAGRAM, PlantState, ReadBack, Sample};
use cstrctl::core::time::{MonoNs, UnixNs};
use cstrctl::runtime::controller::ControllerSetup;

/// The shipped controller's core at monotonic 0.
fn core() -> (ControllerCore, std::net::SocketAddr) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/controller.json");
    let cfg = ControllerSetup::load(std::path::Path::new(path)).unwrap().into_config();
    let plant = cfg.plant;
    (ControllerSetup::in_process("bench", cfg).unwrap().core(None, 0), plant)
}

/// A plant at real time (a sample every 0.1 s) whose read-back reports `lie` (None: what it
/// was sent), and the core answering it.
struct Loop {
    core: ControllerCore,
    plant: std::net::SocketAddr,
    k: u64,
    lie: Option<f64>,
    u_start: f64,
    buf: [u8; MAX_DATAGRAM],
}

impl Loop {
    fn new(lie: Option<f64>) -> Loop {
        let (core, plant) = core();
        let mut l = Loop { core, plant, k: 0, lie, u_start: 5e-4, buf: [0u8; MAX_DATAGRAM] };
        // Past the adaptive R's window and the monitor's: the steady path.
        for _ in 0..400 {
            l.sample();
        }
        l
    }

    /// One sample and the command after it.
    fn sample(&mut self) -> f64 {
        let k = self.k;
        self.k += 1;
        let now = k * 100_000_000;
        let t = k as f64 * 0.1;
        // A deterministic pseudo-noise about T^d, ±35 K.
        let y = 460.91 + 35.0 * (((k.wrapping_mul(2654435761) >> 8) % 2001) as f64 / 1000.0 - 1.0);
        let s = Sample {
            seq: k,
            plant_time_s: t,
            temperature_k: y,
            sent_unix_ns: 1_700_000_000_000_000_000 + now,
        };
        let sent = self.core.u_in_force();
        let u = self.lie.unwrap_or(sent);
        let rb = ReadBack {
            applied_seq: self.core.counters().commands,
            u_cal_cm2_s_k: u,
            u_since_s: 0.0,
            u_start_cal_cm2_s_k: self.u_start,
            plant_state: if k == 0 { PlantState::Initial } else { PlantState::Commanded },
        };
        self.u_start = u;
        let n = protocol::encode_sample_v2(&s, &rb, None, &mut self.buf);
        let _ = self.core.handle_datagram(black_box(&self.buf[..n]), self.plant, now + 50_000);
        let c = self.core.poll_command(
            MonoNs(now + 60_000),
            UnixNs(1_700_000_000_000_000_000 + now + 60_000),
            0,
        );
        c.u_cal_cm2_s_k
    }
}

fn bench(c: &mut Criterion) {
    for (name, lie) in
        [("core sample readback agrees", None), ("core sample readback disagrees", Some(1e-3))]
    {
        let mut l = Loop::new(lie);
        c.bench_function(name, |b| b.iter(|| black_box(l.sample())));
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
