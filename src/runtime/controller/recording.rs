//! The non-real-time side of a recording: the writer thread, started with the run and
//! closed at its end.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use anyhow::{Context, Result, anyhow};

use crate::core::protocol::Key;

use super::config::ControllerConfig;

/// The non-real-time side of a recording: the writer thread and its inputs.
pub(super) struct Recording {
    /// The real-time end, until the loop takes it.
    pub(super) tx: Option<crate::runtime::recorder::RecorderTx>,
    pub(super) reconfigs: std::sync::mpsc::Sender<serde_json::Value>,
    pub(super) stop: Arc<AtomicBool>,
    pub(super) thread: std::thread::JoinHandle<crate::runtime::recorder::WriterReport>,
}

/// Start the recorder's writer if `cfg.recorder` is enabled, its first file written (so that
/// a directory it cannot write is an error at start-up). The core was built at `core_start_ns`.
pub(super) fn start_recorder(
    cfg: &ControllerConfig,
    key: Option<&Key>,
    core_start_ns: u64,
    restored: Option<crate::core::persisted::Restored>,
    bytes: Arc<AtomicU64>,
) -> Result<Option<Recording>> {
    if !cfg.recorder.enabled {
        return Ok(None);
    }
    let config = serde_json::to_value(cfg)?;
    // Replay rebuilds the core from this JSON: it must give back this very configuration.
    let back: ControllerConfig = serde_json::from_value(config.clone())?;
    if &back != cfg {
        return Err(anyhow!("recorder: the configuration does not read back from JSON unchanged"));
    }
    let (tx, rx) = crate::runtime::recorder::queue(cfg.recorder.queue_capacity);
    let (reconf_tx, reconf_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let setup = crate::runtime::recorder::WriterSetup {
        spec: cfg.recorder.clone(),
        run_id: crate::runtime::recorder::new_run_id(),
        core_start_ns,
        key_fingerprint: key.map(crate::runtime::recorder::key_fingerprint),
        config,
        restored,
    };
    let dir = cfg.recorder.dir.display().to_string();
    let thread =
        crate::runtime::recorder::spawn_writer_counted(setup, rx, reconf_rx, stop.clone(), bytes)
            .with_context(|| format!("recorder.dir {dir}: cannot start recording"))?;
    tracing::info!(
        dir,
        max_file_bytes = cfg.recorder.max_file_bytes,
        max_files = cfg.recorder.max_files,
        "recording"
    );
    Ok(Some(Recording { tx: Some(tx), reconfigs: reconf_tx, stop, thread }))
}
/// Stop the recorder's writer and wait for its report.
pub(super) async fn close_recorder(
    rec: Recording,
) -> Result<crate::runtime::recorder::WriterReport> {
    rec.stop.store(true, Ordering::Release);
    let w = tokio::task::spawn_blocking(move || rec.thread.join())
        .await
        .map_err(|e| anyhow!("joining the recorder: {e}"))?
        .map_err(|_| anyhow!("the recorder thread panicked"))?;
    if let Some(e) = &w.error {
        tracing::error!(error = %e, "recording incomplete");
    }
    tracing::info!(
        records = w.records_written,
        bytes = w.bytes_written,
        files = w.files_started,
        events_lost = w.events_lost,
        first_file = %w.first_file.as_deref().map_or("".into(), |p| p.display().to_string()),
        "recording closed"
    );
    Ok(w)
}
