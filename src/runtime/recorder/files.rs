//! Recording files on disk: their names (`cstrctl-RUN-INDEX.cstrrec`), listing a directory in
//! run order, and reading a file into records (the bytes are decoded by
//! `core::recording::decode_file`).

use std::path::{Path, PathBuf};

use crate::core::recording::{self, Record};

/// The extension of recording files.
pub const EXTENSION: &str = "cstrrec";

/// A recording file that cannot be read on from some point.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}: at byte {offset}: {message}")]
pub struct ReadError {
    /// The file.
    pub file: String,
    /// Where the bad record (or the short read) starts.
    pub offset: u64,
    /// What is wrong.
    pub message: String,
}

/// The records of one file up to the first that cannot be read, and that error (None: the
/// whole file read).
#[derive(Debug)]
pub struct FileRecords {
    /// The file.
    pub path: PathBuf,
    /// Its records, each with its byte offset.
    pub records: Vec<(u64, Record)>,
    /// The first error; the records before it are good.
    pub error: Option<ReadError>,
    /// Bytes of the file.
    pub len: u64,
}

/// Read a recording file: every record up to the first bad one (a bad CRC or length, an
/// undecodable record, or the end of the file inside a record).
pub fn read_file(path: &Path) -> std::io::Result<FileRecords> {
    let data = std::fs::read(path)?;
    let (records, error) = recording::decode_file(&data);
    let error = error.map(|e| ReadError {
        file: path.display().to_string(),
        offset: e.offset,
        message: e.message,
    });
    Ok(FileRecords { path: path.to_path_buf(), records, error, len: data.len() as u64 })
}

/// The file name of file `index` of run `run_id`.
pub fn file_name(run_id: &str, index: u32) -> String {
    format!("cstrctl-{run_id}-{index:05}.{EXTENSION}")
}

/// A run id from the wall clock: sortable, unique per start.
pub fn new_run_id() -> String {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{ns:020}")
}

/// The recording files in `dir`, oldest first (by name: run id, then index).
pub fn list_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == EXTENSION)
                && p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("cstrctl-"))
        })
        .collect();
    // By the numbers in the name, not the text: an index past 99999 would sort first.
    v.sort_by_key(|p| (file_order(p), p.clone()));
    Ok(v)
}

/// (run id, file index) of a recording file's name `cstrctl-RUN-INDEX.cstrrec`; None for a
/// name of another shape (sorted first, so it is never taken for the newest).
fn file_order(p: &Path) -> Option<(u128, u64)> {
    let stem = p.file_stem()?.to_str()?.strip_prefix("cstrctl-")?;
    let (run, index) = stem.rsplit_once('-')?;
    Some((run.parse().ok()?, index.parse().ok()?))
}

/// The run id and index of a recording file, from its name.
pub fn parse_file_name(path: &Path) -> Option<(String, u32)> {
    let stem = path.file_stem()?.to_str()?.strip_prefix("cstrctl-")?;
    let (run, index) = stem.rsplit_once('-')?;
    Some((run.to_string(), index.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_parse_back() {
        let n = file_name("00000000000000000042", 3);
        assert_eq!(parse_file_name(Path::new(&n)), Some(("00000000000000000042".into(), 3)));
    }
}
