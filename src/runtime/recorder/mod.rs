//! The flight recorder: every input of the controller core and every command it produced, in
//! a compact, versioned, append-only file, so that `cstrctl replay` can run a fresh core
//! through the same inputs and check its commands bit for bit.
//!
//! What the core's outputs depend on, and so what is recorded:
//! - the configuration it was built with (the whole controller config as JSON), the monotonic
//!   time it was built at (`core_start_ns`: the sample timeout counts from it) and which HMAC
//!   key it verifies with (a fingerprint, never the key);
//! - every datagram handed to `handle_datagram`: bytes (up to `MAX_DATAGRAM + 1`, the
//!   receive buffer: an oversized datagram arrives truncated to that and is refused as such),
//!   source address and the receive time it was handed;
//! - every `poll_command`: its three arguments (monotonic now, the wall clock, consecutive
//!   misses) and the command's bytes as sent; beside them the tick's timing for figures;
//! - every run-time change (SIGHUP reload): the tick and the new configuration;
//! - the final fail-safe command on exit.
//!
//! The core reads no clock, random number or environment of its own (time comes in as
//! arguments: `controller::core`), so nothing else enters.
//!
//! # Layout
//! - `core::recording` (re-exported here): the format, pure bytes — the [`RecEvent`] the loop
//!   pushes and a replay reads back, the records of a file, their encoding and CRC framing.
//! - [`queue`]: the real-time side, a preallocated wait-free queue of events.
//! - [`files`]: file names, listing a directory in run order, reading a file.
//! - [`writer`]: the thread that drains the queue into files, rotating and pruning them.
//!
//! # Rotation
//! A file grows to at most `recorder.max_file_bytes`, then the next one of the run starts
//! (index + 1, a header of its own); the oldest files beyond `recorder.max_files` are
//! deleted. The core's state is not checkpointed: a file that does not start its run (an index
//! above 0) replays exactly only after the files before it. `cstrctl replay` says so, and refuses
//! a set whose first file is not the run's first.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::core::config::Validator;

pub mod files;
pub mod queue;
pub mod writer;

pub use crate::core::recording::{
    EventKind, FILE_PREAMBLE_LEN, FORMAT_VERSION, FRAME_LEN, Header, MAGIC, MAX_BYTES,
    MAX_RECORD_LEN, RecEvent, Record, key_fingerprint,
};
pub use files::{
    EXTENSION, FileRecords, ReadError, file_name, list_files, new_run_id, parse_file_name,
    read_file,
};
pub use queue::{RecorderRx, RecorderTx, queue};
pub use writer::{WriterReport, WriterSetup, spawn_writer, spawn_writer_counted};

/// The recorder's configuration (config `recorder`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderSpec {
    /// Record.
    pub enabled: bool,
    /// Directory of the files (created if needed); relative: to the working directory.
    pub dir: PathBuf,
    /// A file is closed and the next started before it would pass this size, bytes.
    pub max_file_bytes: u64,
    /// Files kept in `dir` (the oldest beyond are deleted).
    pub max_files: u32,
    /// Capacity of the queue from the real-time thread, events (each at most 248 bytes).
    pub queue_capacity: usize,
}

impl Default for RecorderSpec {
    fn default() -> Self {
        RecorderSpec {
            enabled: false,
            dir: PathBuf::from("out/recordings"),
            max_file_bytes: 64 << 20,
            max_files: 16,
            queue_capacity: 1 << 14,
        }
    }
}

impl RecorderSpec {
    /// Check every field (named `recorder.…`).
    pub fn validate(&self, v: &mut Validator) {
        if self.dir.as_os_str().is_empty() {
            v.fail("recorder.dir", "\"\"", "a directory path");
        } else {
            v.path("recorder.dir", Some(&self.dir));
        }
        v.int_range("recorder.max_file_bytes", self.max_file_bytes, 1 << 16, 1 << 40);
        v.int_range("recorder.max_files", u64::from(self.max_files), 1, 100_000);
        v.int_range("recorder.queue_capacity", self.queue_capacity as u64, 64, 1 << 22);
    }
}
