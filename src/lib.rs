//! `cstrctl`: a soft real-time controller for the nonlinear stochastic control scheme of
//! Seinfeld, "Optimal Stochastic Control of Nonlinear Systems": a nonlinear Kalman filter
//! estimates the unmeasured states and unknown parameters of a CSTR from noisy temperature
//! samples, and a bang-bang law on the switching function β picks the heat-transfer
//! coefficient that makes the estimated distance from the desired state fall fastest.
//!
//! # Layout
//! - [`model`]: the process model trait; the CSTR of Eqs. (27)–(31); state augmentation for
//!   parameter estimation, Eqs. (18)–(19).
//! - [`integrate`]: allocation-free RK4 and Kutta–Merson integrators.
//! - [`filter`]: the nonlinear filter, Eqs. (16)–(17), and the continuous-discrete EKF, in
//!   square-root form.
//! - [`consistency`]: the NIS and innovation-mean tests that tell a filter that is wrong.
//! - [`control`]: the instantaneous-optimal law, Eqs. (25)–(26).
//! - [`estimator`]: the CSTR filter at the dimension a configuration picks.
//! - [`noise`]: the paper's measurement error models, Eqs. (32)–(33).
//! - [`config`]: configuration structs and their validation.
//! - [`faults`]: seeded loss, duplication, reordering and delay of a datagram stream.
//! - [`closed_loop`]: the plant's and the controller's cores on one virtual clock, joined by
//!   in-memory links through the real codec.
//! - [`scenario`], [`sim`], [`sweep`], [`metrics`], [`plot`]: offline simulation of the
//!   paper's studies on that closed loop (one seed or many), its figures of merit and plots.

pub mod alloc_count;
pub mod closed_loop;
pub mod config;
pub mod consistency;
pub mod control;
pub mod controller;
pub mod deadline;
pub mod estimator;
pub mod faults;
pub mod filter;
pub mod hil;
pub mod integrate;
pub mod metrics;
pub mod model;
pub mod net;
pub mod noise;
pub mod plant;
pub mod plot;
pub mod protocol;
pub mod recorder;
pub mod replay;
pub mod report;
pub mod rt;
pub mod run_plot;
pub mod scenario;
pub mod service;
pub mod session;
pub mod sim;
pub mod sweep;
