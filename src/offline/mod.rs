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

pub mod metrics;
pub mod plot;
pub mod report;
pub mod scenario;
pub mod sim;
pub mod sweep;
