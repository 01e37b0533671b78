//! `cstrctl`: a soft real-time controller for the nonlinear stochastic control scheme of
//! Seinfeld, "Optimal Stochastic Control of Nonlinear Systems": a nonlinear Kalman filter
//! estimates the unmeasured states and unknown parameters of a CSTR from noisy temperature
//! samples, and a bang-bang law on the switching function β picks the heat-transfer
//! coefficient that makes the estimated distance from the desired state fall fastest.
//!
//! # Layout
//! Four layers, each using only the ones below it (`tests/it/layers.rs` checks this):
//! - [`core`]: the pure code: model, integrators, filter, law, noise, deadline bookkeeping,
//!   sessions, the wire protocol, the settings' schema, and the controller's and the plant's
//!   cores. No sockets, clocks, threads or files.
//! - [`runtime`]: where the cores run: the OS interface, sockets, logging and sd_notify, the
//!   two daemons, the controller's real-time loop and its stats, and the in-memory closed loop
//!   that joins both cores on one virtual clock.
//! - [`offline`]: the paper's studies on that closed loop (scenarios, one seed or many), their
//!   figures of merit, reports and plots.
//! - [`hil`]: the two daemons as processes, driven by a scenario case.
//!
//! `docs/ARCHITECTURE.md` draws the layers and follows one sample from socket to command.

pub mod core;
pub mod hil;
pub mod offline;
pub mod runtime;
