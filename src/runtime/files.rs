//! The files the daemons (and the offline tools) read and write: configuration text, HMAC keys
//! (a key file, or the systemd credential), and output files with their directories. The core
//! parses what is read here; it never opens a file itself.

use std::path::Path;

use anyhow::{Context, Result, anyhow};

use crate::core::config::ConfigError;
use crate::core::protocol::Key;

/// Read a file to a string, naming it on error.
pub fn read_file(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path)
        .map_err(|cause| ConfigError::Io { file: path.display().to_string(), cause })
}

/// Create `path` for writing, and its parent directories first: the shipped configs write to
/// `out/...` relative to the working directory, which need not exist yet.
pub fn create_output(path: &Path) -> std::io::Result<std::fs::File> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    std::fs::File::create(path)
}

/// Write `contents` to `path` as [`create_output`] creates it.
pub fn write_output(path: &Path, contents: &str) -> std::io::Result<()> {
    use std::io::Write as _;
    create_output(path)?.write_all(contents.as_bytes())
}

/// Read a key file (raw bytes or hex), naming the file on error.
pub fn load_key(path: &Path) -> Result<Key> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read key file {}", path.display()))?;
    Key::from_file_contents(&bytes).map_err(|e| anyhow!("key file {}: {e}", path.display()))
}

/// The key to use: `key_file` if configured, else the systemd credential `cstrctl.key`
/// (`$CREDENTIALS_DIRECTORY/cstrctl.key`; an empty or blank credential means none), else
/// none — and then a warning, once, that `what` is unauthenticated.
pub fn resolve_key(key_file: Option<&Path>, what: &str) -> Result<Option<Key>> {
    if let Some(p) = key_file {
        return load_key(p).map(Some);
    }
    if let Some(dir) = std::env::var_os("CREDENTIALS_DIRECTORY") {
        let p = Path::new(&dir).join("cstrctl.key");
        if let Ok(bytes) = std::fs::read(&p) {
            if !bytes.iter().all(u8::is_ascii_whitespace) {
                return Key::from_file_contents(&bytes)
                    .map(Some)
                    .map_err(|e| anyhow!("credential {}: {e}", p.display()));
            }
        }
    }
    tracing::warn!(
        "no key configured (key_file, or the cstrctl.key credential): {what} are not authenticated"
    );
    Ok(None)
}
