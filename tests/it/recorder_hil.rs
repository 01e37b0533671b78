//! The flight recorder on real processes: `cstrctl hil` (plant and controller daemons, HMAC
//! on, loss, duplication and reordering injected by the plant, a stalled loop and late
//! commands injected into the controller) records its run, and `cstrctl replay` replays it
//! bit for bit; `cstrctl plot` draws the recording and the telemetry.

use std::path::Path;
use std::process::{Command, Output};

use crate::support::EXE;
use serde_json::json;

fn run(args: &[&str]) -> Output {
    Command::new(EXE).args(args).output().unwrap()
}

fn text(o: &Output) -> String {
    format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
#[ignore = "full tier: a hil run as processes at ×100 and its replays"]
fn a_hil_run_with_faults_is_recorded_and_replays_bit_for_bit() {
    let _serial = crate::support::serial();
    let dir = tempfile::tempdir().unwrap();
    let scenario = dir.path().join("scenario.json");
    let s = json!({ "name": "recorded", "cases": [{
        "name": "faults", "mode": "filtered", "duration_s": 120,
        "hil": {
            "key": true,
            "faults": { "drop_every_n": 7, "duplicate_every_n": 11, "reorder_every_n": 13 }
        }
    }]});
    std::fs::write(&scenario, serde_json::to_string_pretty(&s).unwrap()).unwrap();
    let out = dir.path().join("out");
    let o = Command::new(EXE)
        .args(["hil", "--scenario", p(&scenario), "--out", p(&out)])
        // Late commands now and then: deadline misses in the recording too.
        .env(
            "CSTRCTL_TEST_HOOKS",
            r#"{"inject_delay_every_n_ticks": 500, "inject_delay_us": 3000}"#,
        )
        .output()
        .unwrap();
    assert!(o.status.success(), "hil failed: {}", text(&o));
    let case = out.join("faults");
    // hil itself replayed the recording (and would have failed on a difference).
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let replay = &summary["cases"][0]["replay"];
    assert_eq!(replay["exact"], true, "{replay}");
    // (How many of the 1200 ticks a loaded host serves varies; replay checks each one.)
    assert!(replay["commands"].as_u64().unwrap() > 100, "{replay}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(case.join("controller-stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats["recorder_events_lost"], 0, "{stats}");
    let rec = &stats["recorder"];
    assert!(rec["bytes_written"].as_u64().unwrap() > 10_000 && rec["error"].is_null(), "{rec}");
    assert!(stats["samples_duplicate"].as_u64().unwrap() > 0, "{stats}");
    assert!(stats["deadline_misses"].as_u64().unwrap() > 0, "{stats}");
    // The recording's key is the case's key file, named in the recorded config.
    let recording = case.join("recording");
    let o = run(&["replay", p(&recording)]);
    let t = text(&o);
    assert!(o.status.success(), "replay failed: {t}");
    assert!(t.contains("exact: every command bit-for-bit the same"), "{t}");
    let commands = stats["commands"].as_u64().unwrap();
    assert!(t.contains(&format!("{commands} commands compared, {commands} identical")), "{t}");
    // A byte flipped in the middle: an error naming the file and the offset, a non-zero exit,
    // the comparison up to it reported.
    let file = std::fs::read_dir(&recording).unwrap().next().unwrap().unwrap().path();
    let mut bytes = std::fs::read(&file).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 1;
    let damaged = dir.path().join("damaged.cstrrec");
    std::fs::write(&damaged, &bytes).unwrap();
    let o = run(&["replay", p(&damaged), "--key", p(&case.join("hmac.key"))]);
    let t = text(&o);
    assert!(!o.status.success(), "{t}");
    assert!(t.contains("STOPPED") && t.contains(p(&damaged)) && t.contains("at byte"), "{t}");
    assert!(t.contains("identical"), "{t}");
    // The open-loop comparison with the paper's law.
    let other = dir.path().join("paper-law.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(case.join("controller.json")).unwrap())
            .unwrap();
    cfg["control"]["singular_epsilon"] = json!(0.0);
    cfg["control"]["min_dwell_s"] = json!(0.0);
    std::fs::write(&other, cfg.to_string()).unwrap();
    let o = run(&["replay", p(&recording), "--config", p(&other)]);
    let t = text(&o);
    assert!(o.status.success() && t.contains("OPEN LOOP") && t.contains("changes of U"), "{t}");
    // Figures from the recording and from the telemetry.
    for (input, extra) in [
        (recording.clone(), vec![]),
        (case.join("telemetry.csv"), vec!["--config", p(&case.join("controller.json"))]),
    ] {
        let plots =
            dir.path().join(format!("plot-{}", input.file_name().unwrap().to_string_lossy()));
        let mut args = vec!["plot", p(&input), "--out", p(&plots)];
        args.extend(extra);
        let o = run(&args);
        assert!(o.status.success(), "plot failed: {}", text(&o));
        for f in ["control.svg", "estimator.svg", "timing.svg"] {
            let svg = std::fs::read_to_string(plots.join(f)).unwrap();
            assert!(svg.contains("<svg"), "{f}");
        }
    }
}
