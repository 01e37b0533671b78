//! An honest plant's loop, bit for bit: the shipped configs on the in-memory loop (protocol
//! auto: version 2, the read-back checked), seeds 1..=N (default 200), both error models,
//! 500 s of plant time; one line per run with a digest of every command (U and mode) and every
//! accepted estimate (ĉ, T̂, β). The same file built on another commit gives the same lines
//! when the change leaves an honest plant's loop as it was (issue 32: docs/PERFORMANCE.md,
//! section 5, "The second hypothesis"):
//!
//! ```sh
//! cargo run --release --example honest_digest -- 200 > after.txt   # and on the other build
//! ```
use cstrctl::core::noise::NoiseModel;
use cstrctl::runtime::closed_loop::Pair;
use cstrctl::runtime::controller::ControllerSetup;
use cstrctl::runtime::plant::PlantConfig;
use std::hash::{Hash, Hasher};

fn main() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let n: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(200);
    for model in ["I", "II"] {
        for seed in 1..=n {
            let mut p = PlantConfig::load(&root.join("config/plant.json")).unwrap();
            (p.time_scale, p.duration_s, p.seed) = (100.0, Some(500.0), seed);
            if model == "II" {
                p.noise = NoiseModel::ModelII { sigma: 0.5 };
            }
            let c =
                ControllerSetup::load(&root.join("config/controller.json")).unwrap().into_config();
            let mut pair = Pair::from_configs(&p, &c, None).unwrap();
            pair.run_to_end();
            let mut h = std::collections::hash_map::DefaultHasher::new();
            for t in pair.ticks() {
                t.command.u_cal_cm2_s_k.to_bits().hash(&mut h);
                (t.command.mode as u8).hash(&mut h);
            }
            for a in pair.accepted() {
                a.estimate.x[0].to_bits().hash(&mut h);
                a.estimate.x[1].to_bits().hash(&mut h);
                a.beta.to_bits().hash(&mut h);
            }
            let k = pair.controller().counters();
            println!("{model} {seed} {:016x} samples {}", h.finish(), k.samples_ok);
        }
    }
}
