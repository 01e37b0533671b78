//! The plant's per-sample record (`record_path`): [`RecordRow`] and [`read_record`].

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::core::plant::PlantMode;

/// One row of the plant's record (`record_path`): what the plant wrote, as `hil` and the
/// tests read it back, by column name.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RecordRow {
    /// Plant time of the sample, s.
    pub t_s: f64,
    /// True concentration, mol/cm³.
    pub c_mol_cm3: f64,
    /// True temperature, K.
    pub temperature_k: f64,
    /// The temperature sent (with its noise), K.
    pub measured_temperature_k: f64,
    /// U applied, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// Why that U.
    pub plant_mode: PlantMode,
    /// The newest command applied (empty: none yet).
    pub last_command_seq: Option<u64>,
    /// 1 when the sample left at once, 0 when the fault injector dropped or held it.
    pub sent: u8,
}

/// Read a plant record written by [`run`](super::run). A last row without its line end (a plant killed
/// while writing it, or a full disk) is left out.
pub fn read_record(path: &Path) -> Result<Vec<RecordRow>> {
    let mut bytes =
        std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let whole = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    bytes.truncate(whole);
    let mut r = csv::Reader::from_reader(bytes.as_slice());
    r.deserialize()
        .enumerate()
        .map(|(i, row)| row.with_context(|| format!("{}: row {}", path.display(), i + 1)))
        .collect()
}

/// The record being written: a CSV file whose every row goes out whole as it is made.
pub(super) struct Writer(csv::Writer<std::fs::File>);

impl Writer {
    /// Create the record at `path` (a previous run's kept as NAME.1).
    pub(super) fn create(path: &Path) -> Result<Writer> {
        let f = crate::runtime::files::create_run_output(path)
            .with_context(|| format!("record_path {}: cannot create", path.display()))?;
        Ok(Writer(csv::Writer::from_writer(f)))
    }

    /// Write `row`.
    pub(super) fn write(&mut self, row: &RecordRow) -> Result<()> {
        let w = &mut self.0;
        w.serialize(row)
            // Each row goes out whole, in one write, as it is made: a killed plant leaves
            // every row before it complete.
            .and_then(|()| w.flush().map_err(csv::Error::from))
            .context("writing the plant record")
    }

    /// Flush what is left.
    pub(super) fn finish(mut self) -> Result<()> {
        self.0.flush().context("writing the plant record")
    }
}
