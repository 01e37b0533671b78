//! The controller daemon: configuration, and the runtime that wires the pure core to a socket,
//! a real-time thread and the tokio side (signals, logging, stats, telemetry).
//!
//! The pure core it wires is [`crate::core::controller`]: datagrams and ticks in, commands
//! out; tested in simulated time.
//!
//! - [`config`]: the configuration file and the setup validated from it, once.
//! - [`run`]: the daemon's run (start, serve the events, finish), and a reload.
//! - [`spawn`]: the loop a setup describes, the other ends of its queues, and its thread.
//! - `drain`: the drain of the loop's queues on the tokio side; `journal`: its lines.
//! - [`published`]: what observers off the loop read (the board, the tallies, the trend feed).
//! - `recording`: the flight recorder's writer, started and closed with the run.
//! - [`ctl`]: the operator's control socket (server and client) and its wire format.
//! - [`rt_loop`]: the periodic thread (absolute deadlines, no allocation, lock or log).
//! - [`operator`]: the lines for a person: the rounded stats line, STATUS=, warnings in words.
//! - [`peer_log`]: the rate of the lines a peer drives, and what was held back.
//! - [`stats`]: histograms, telemetry CSV and the report, on the non-real-time side.
//! - [`virtual_rt`]: a virtual socket, to run the loop on scripted time in tests (with the
//!   virtual clock of `runtime::clock`).

pub mod config;
pub mod ctl;
mod drain;
mod journal;
pub mod operator;
pub mod peer_log;
pub mod published;
mod recording;
pub mod rt_loop;
pub mod run;
pub mod spawn;
pub mod state;
pub mod stats;
pub mod virtual_rt;

pub use self::config::{
    AlignSpec, ControllerConfig, ControllerSetup, GateSpec, PlausibilitySpec, RELOADABLE,
    ReloadError,
};
pub use self::published::{Published, Publisher, Tallies};
pub use self::run::{Event, run};
pub use self::spawn::{LoopEnds, build_loop};
pub use crate::core::faults::TestHooks;
pub use crate::runtime::os::RtSpec;
