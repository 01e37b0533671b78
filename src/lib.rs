//! `cstrctl`: a soft real-time controller for the nonlinear stochastic control scheme of
//! Seinfeld, "Optimal Stochastic Control of Nonlinear Systems": a nonlinear Kalman filter
//! estimates the unmeasured states and unknown parameters of a CSTR from noisy temperature
//! samples, and a bang-bang law on the switching function β picks the heat-transfer
//! coefficient that makes the estimated distance from the desired state fall fastest.
//!
//! # Layout
//! Four layers, each using only the ones below it (`tests/it/layers.rs` checks this):
//! - [`core`]: the pure code: model, integrators, filter, law, noise, the wire protocol,
//!   sessions, deadline bookkeeping, the settings' schema, the flight recorder's format, and
//!   the controller's and the plant's cores; the controller's tick is written once here
//!   (`core::tick`). No sockets, clocks, threads or files: time and datagrams come in as
//!   arguments.
//! - [`runtime`]: where the cores run: the two daemons (the controller's real-time loop that
//!   drives the tick, its validated config, stats and operator lines; the plant), the one clock
//!   seam (`runtime::clock`), sockets, the OS calls, logging and sd_notify, the flight
//!   recorder's queue and writer, and the in-memory closed loop that drives the same tick and
//!   the plant's core on one virtual clock.
//! - [`offline`]: the paper's studies on that closed loop (scenarios, one seed or many), their
//!   figures of merit, reports and plots; a recording replayed through a fresh core, and drawn.
//! - [`hil`]: the two daemons as processes, driven by a scenario case.
//!
//! `docs/ARCHITECTURE.md` draws the layers, follows one sample from socket to command and
//! says where a change goes.

pub mod core;
pub mod hil;
pub mod offline;
pub mod runtime;
