//! The shipped configs write where README and docs/CONFIG.md say: under `out/` in the working
//! directory, created if missing, and git ignores it.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{EXE, repo};
use serde_json::{Value, json};

/// A shipped config with only its addresses rewritten (the tests run beside a running
/// installation, which holds the shipped ones): its UDP socket and its HTTP endpoint on ports
/// of the kernel's choosing, its peer the discard port; and `extra` set. (The controller's
/// control socket is off: the shipped config leaves its path to $RUNTIME_DIRECTORY, which a
/// test never has, `support::Turn`.)
fn shipped(name: &str, dir: &Path, extra: Value) -> std::path::PathBuf {
    let text = std::fs::read_to_string(repo().join("config").join(name)).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    v["listen"] = json!("127.0.0.1:0");
    let peer = if v.get("plant").is_some() { "plant" } else { "controller" };
    v[peer] = json!("127.0.0.1:9");
    assert!(v["http"]["listen"].is_string(), "{name}: the shipped endpoint moved: {v}");
    v["http"]["listen"] = json!("127.0.0.1:0");
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    let path = dir.join(name);
    std::fs::write(&path, v.to_string()).unwrap();
    path
}

#[test]
fn the_shipped_configs_write_under_out_in_the_working_directory() {
    let _turn = crate::support::beside();
    let cwd = tempfile::tempdir().unwrap();
    let etc = tempfile::tempdir().unwrap();
    let plant = shipped("plant.json", etc.path(), json!({ "duration_s": 2, "time_scale": 10 }));
    let out = Command::new(EXE)
        .args(["plant", "--config", plant.to_str().unwrap()])
        .current_dir(cwd.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["out/plant.csv", "out/plant-summary.json"] {
        assert!(cwd.path().join(f).is_file(), "the plant did not write {f}");
    }
    let ctl = shipped("controller.json", etc.path(), json!({ "log": { "target": "stderr" } }));
    let mut child = Command::new(EXE)
        .args(["controller", "--config", ctl.to_str().unwrap()])
        .current_dir(cwd.path())
        // Its control socket under out/ too, not in the user's runtime directory.
        .env_remove("XDG_RUNTIME_DIR")
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "the controller did not stop");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status}");
    let stats = cwd.path().join("out/controller-stats.json");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert!(report["ticks"].as_u64().unwrap() > 0, "{report}");
    // The flight recorder is on in the shipped config, under out/ too, and its recording of
    // this (sample-less) run replays exactly.
    let rec = cwd.path().join("out/recordings");
    let files: Vec<_> = std::fs::read_dir(&rec).unwrap().collect();
    assert_eq!(files.len(), 1, "{}", rec.display());
    let o = Command::new(EXE).args(["replay", rec.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && text.contains("exact"), "{text}");
}

#[test]
fn git_ignores_out() {
    let ignore = std::fs::read_to_string(repo().join(".gitignore")).unwrap();
    assert!(ignore.lines().any(|l| l.trim() == "/out/"), ".gitignore does not ignore /out/");
    for name in ["controller.json", "plant.json", "reactor2.json", "plant-reactor2.json"] {
        let v: Value = serde_json::from_str(
            &std::fs::read_to_string(repo().join("config").join(name)).unwrap(),
        )
        .unwrap();
        let recorder_dir = v.pointer("/recorder/dir").cloned();
        for (field, value) in ["stats_path", "telemetry_path", "record_path", "summary_path"]
            .map(|f| (f, v.get(f).cloned()))
            .into_iter()
            .chain([("recorder.dir", recorder_dir)])
        {
            if let Some(p) = value.as_ref().and_then(Value::as_str) {
                assert!(p.starts_with("out/"), "config/{name}: {field} = {p:?} is not under out/");
            }
        }
    }
}
