//! The pure core: everything that decides, none of it touching the OS. Time comes in as
//! arguments (nanoseconds), datagrams as byte slices; nothing here opens a socket or a file,
//! reads a clock, sleeps, spawns or logs, so all of it runs the same on the real-time thread,
//! in the in-memory closed loop and in unit tests. It uses nothing of the layers above it.
//!
//! - [`alarms`]: limit alarms on T and T̂, the filter's health alarms, the actuator alarm
//!   and the high-high trip, with ISA-18.2's states.
//! - [`actuator`]: the plant's read-back (protocol v2) judged against the commands.
//! - [`bank`]: the second hypothesis of U, filtered beside the first while they disagree.
//! - [`model`]: the process model trait; the CSTR of Eqs. (27)–(31); state augmentation for
//!   parameter estimation, Eqs. (18)–(19).
//! - [`integrate`]: allocation-free RK4 and Kutta–Merson integrators.
//! - [`filter`]: the nonlinear filter, Eqs. (16)–(17), and the continuous-discrete EKF, in
//!   square-root form.
//! - [`consistency`]: the NIS and innovation-mean tests that tell a filter that is wrong.
//! - [`estimator`]: the CSTR filter at the dimension a configuration picks.
//! - [`control`]: the instantaneous-optimal law, Eqs. (25)–(26), and the actuator limits.
//! - [`noise`]: the paper's measurement error models, Eqs. (32)–(33).
//! - [`config`]: the settings' schema (filter, law, plant) and their validation.
//! - [`deadline`]: the loop's schedule and deadline bookkeeping.
//! - [`protocol`]: the UDP wire format, HMAC keys, the rejection reasons, the replay window.
//! - [`recording`]: the flight recorder's format on byte slices (events, records, framing).
//! - [`session`]: a peer's sessions (a restarted peer, on top of the replay window).
//! - [`faults`]: seeded loss, duplication, reordering and delay of a datagram stream, and
//!   scripted timing faults (stalls, execution delays).
//! - [`controller`]: the controller's core: datagrams and ticks in, commands out.
//! - [`tick`]: the controller's tick (the core, its schedule, deadlines and phase
//!   alignment), which the daemon's loop and the closed loop both drive.
//! - [`time`]: monotonic and Unix instants as distinct types.
//! - [`plant`]: the plant simulator's core: commands in, samples out.
//! - [`plant_tick`]: the plant's tick (its core on the sample grid, the fault injector),
//!   which the plant daemon and the closed loop both drive.

pub mod actuator;
pub mod alarms;
pub mod bank;
pub mod caution;
pub mod config;
pub mod consistency;
pub mod control;
pub mod controller;
pub mod deadline;
pub mod estimator;
pub mod faults;
pub mod filter;
pub mod integrate;
pub mod model;
pub mod noise;
pub mod operator;
pub mod persisted;
pub mod plant;
pub mod plant_tick;
pub mod protocol;
pub mod recording;
pub mod session;
pub mod tick;
pub mod time;
