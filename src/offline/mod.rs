//! Offline runs of the paper's studies on the in-memory closed loop
//! ([`crate::runtime::closed_loop`]): one seed or many, their figures of merit, reports and
//! plots. Uses [`crate::core`] and [`crate::runtime`].
//!
//! - [`scenario`]: named lists of cases (the paper's studies are built in).
//! - [`sim`]: one case in simulated time, and its figures.
//! - [`sweep`]: a case over many seeds.
//! - [`metrics`]: ISE, settling and the other figures of merit.
//! - [`report`]: CSV, JSON and the tables.
//! - [`plot`]: SVG figures.
//! - [`replay`]: a flight recording fed through a fresh controller core, command by command.
//! - [`run_plot`]: the figures of a daemon run, from its recording or its telemetry.

pub mod metrics;
pub mod plot;
pub mod replay;
pub mod report;
pub mod run_plot;
pub mod scenario;
pub mod sim;
pub mod sweep;
