//! The controller core's cost per version-2 sample, for callgrind (instruction counts do not
//! depend on the load): the shipped configuration, `N` samples after 400 of warm-up, each
//! through `ControllerCore::handle_datagram` and the tick's `poll_command`, as
//! benches/readback.rs runs them. `agrees`: the read-back says what it was sent (one filter);
//! `disagrees`: it reports U 1e-3 throughout (two filters). The same file built on a commit
//! before issue 32 measures the core without the check and the bank. The cost per sample is
//! the difference of two runs' totals over the difference of their `N` (docs/PERFORMANCE.md,
//! section 5, "The second hypothesis"):
//!
//! ```sh
//! cargo build --release --example readback_cost
//! for n in 2000 12000; do valgrind --tool=callgrind --callgrind-out-file=/dev/null \
//!   target/release/examples/readback_cost disagrees $n 2>&1 | grep 'Collected'; done
//! ```

use std::hint::black_box;

use cstrctl::core::protocol::{self, MAX_DATAGRAM, PlantState, ReadBack, Sample};
use cstrctl::core::time::{MonoNs, UnixNs};
use cstrctl::runtime::controller::ControllerSetup;

fn main() {
    let mut args = std::env::args().skip(1);
    let lie = match args.next().as_deref() {
        Some("agrees") => None,
        Some("disagrees") => Some(1e-3),
        _ => panic!("usage: readback_cost agrees|disagrees N"),
    };
    let n: u64 = args.next().and_then(|s| s.parse().ok()).expect("N, a count of samples");
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/controller.json");
    let cfg = ControllerSetup::load(std::path::Path::new(path)).unwrap().into_config();
    let plant = cfg.plant;
    let mut core = ControllerSetup::in_process("cost", cfg).unwrap().core(None, 0);
    let mut buf = [0u8; MAX_DATAGRAM];
    let mut u_start = 5e-4;
    let mut sum = 0.0;
    for k in 0..400 + n {
        let now = k * 100_000_000;
        // A deterministic pseudo-noise about T^d, ±35 K (as in benches/readback.rs).
        let y = 460.91 + 35.0 * (((k.wrapping_mul(2654435761) >> 8) % 2001) as f64 / 1000.0 - 1.0);
        let s = Sample {
            seq: k,
            plant_time_s: k as f64 * 0.1,
            temperature_k: y,
            sent_unix_ns: 1_700_000_000_000_000_000 + now,
        };
        let u = lie.unwrap_or(core.u_in_force());
        let rb = ReadBack {
            applied_seq: core.counters().commands,
            u_cal_cm2_s_k: u,
            u_since_s: 0.0,
            u_start_cal_cm2_s_k: u_start,
            plant_state: if k == 0 { PlantState::Initial } else { PlantState::Commanded },
        };
        u_start = u;
        let len = protocol::encode_sample_v2(&s, &rb, None, &mut buf);
        let _ = core.handle_datagram(black_box(&buf[..len]), plant, now + 50_000);
        let c = core.poll_command(
            MonoNs(now + 60_000),
            UnixNs(1_700_000_000_000_000_000 + now + 60_000),
            0,
        );
        sum += c.u_cal_cm2_s_k;
    }
    let k = core.counters();
    println!("samples {n} u_sum {sum:e} accepted {}", k.samples_ok);
}
