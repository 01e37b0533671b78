//! Where the cores run. On the OS: the two daemons ([`controller`], [`plant`]), the
//! controller's real-time loop, the OS calls of a real-time thread ([`os`]), sockets
//! ([`net`]), logging and sd_notify ([`service`]). In memory: [`closed_loop`], both cores on
//! one virtual clock joined by links through the real codec (and the controller's own loop on
//! a scripted clock and socket, `controller::virtual_rt`). Uses [`crate::core`] only.
//!
//! - [`os`]: scheduling, memory locking, clocks and sleeping of the real-time thread.
//! - [`clock`]: the loop's clock seam: the OS's clock, the virtual clock, and the wrappers
//!   that inject stalls and delays.
//! - [`net`]: endpoints (`IP:port` or an inherited descriptor) and the datagram socket.
//! - [`service`]: journald/stderr logging, sd_notify and the watchdog.
//! - [`files`]: configuration text, HMAC keys (file or systemd credential), output files.
//! - [`human`]: what an operator reads: rounded figures, warnings in words.
//! - [`stats`]: the latency histogram and percentiles both daemons report.
//! - [`alloc_count`]: the counting allocator that shows the loop allocates nothing.
//! - [`controller`]: the controller daemon: config, real-time loop, stats.
//! - [`plant`]: the plant simulator daemon.
//! - [`http`]: both daemons' HTTP endpoint (`/metrics`), off the real-time thread.
//! - [`closed_loop`]: the plant's and the controller's cores on one virtual clock.
//! - [`trend`]: the last ten minutes of the controller's loop for the trend page, downsampled
//!   on the tokio side, and its server-sent events (the page itself: `http::trend`).
//! - [`recorder`]: the flight recorder: the real-time end (a wait-free queue), the writer
//!   thread and the files (names, listing, reading); the format itself is
//!   `core::recording`.

pub mod alloc_count;
pub mod clock;
pub mod closed_loop;
pub mod controller;
pub mod files;
pub mod http;
pub mod human;
pub mod net;
pub mod os;
pub mod plant;
pub mod recorder;
pub mod service;
pub mod stats;
pub mod trend;
