//! The actuator-friendly law (issue 13, part 1): the paper's mode unchanged bit-for-bit, the
//! actuator limits honoured in a closed-loop run, and the shipped default's goal figure.

use cstrctl::scenario::Scenario;
use cstrctl::sim::{Record, run_case};

/// FNV-1a over the bits of every field of every record that the law and the filter decide.
fn digest(records: &[Record]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: f64| {
        for b in v.to_bits().to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for r in records {
        for v in [r.t_s, r.x[0], r.x[1], r.y_k, r.beta, r.u, r.estimate.x[0], r.estimate.x[1]] {
            eat(v);
        }
        for p in r.estimate.params.iter().chain(r.estimate.p_diag.iter()) {
            eat(*p);
        }
    }
    format!("{h:016x}")
}

const DIGESTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/paper-mode-digests.json");

/// Every case of the paper scenarios, at seeds 1 and 2: the same records, bit for bit, as
/// before the actuator limits existed (the digests in the data file were written by the
/// commit it names, with `PAPER_MODE_DIGESTS=write`).
#[test]
fn the_paper_mode_is_unchanged_bit_for_bit() {
    let mut got = serde_json::Map::new();
    for name in ["paper-control", "paper-estimation", "paper-parameter"] {
        let s = Scenario::load(name).unwrap();
        for seed in [1, 2] {
            for c in &s.cases {
                let mut c = c.clone();
                c.seed = seed;
                let run = run_case(&c).unwrap();
                got.insert(format!("{name}/{}/seed{seed}", c.name), digest(&run.records).into());
            }
        }
    }
    if std::env::var("PAPER_MODE_DIGESTS").as_deref() == Ok("write") {
        let doc = serde_json::json!({
            "source": "written by `PAPER_MODE_DIGESTS=write cargo test --release --test law the_paper_mode` at commit 6631a6d (before the actuator limits); FNV-1a over the bits of every sim record",
            "digests": got,
        });
        std::fs::write(DIGESTS, serde_json::to_string_pretty(&doc).unwrap() + "\n").unwrap();
        return;
    }
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(DIGESTS).expect("digest file")).unwrap();
    let want = want["digests"].as_object().expect("digests");
    assert_eq!(want.len(), got.len(), "cases: {:?} vs {:?}", want.keys(), got.keys());
    for (k, v) in want {
        assert_eq!(got.get(k), Some(v), "{k} changed");
    }
}
