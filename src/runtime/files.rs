//! The files the daemons (and the offline tools) read and write: configuration text, HMAC keys
//! (a key file, or the systemd credential), and output files with their directories. The core
//! parses what is read here; it never opens a file itself.

use std::path::Path;

use anyhow::{Context, Result, anyhow};

use crate::core::config::ConfigError;
use crate::core::protocol::Key;

/// The most bytes a configuration file may have: the shipped ones are a few KiB.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Read a configuration file to a string, naming it on error. Only a regular file of at most
/// [`MAX_CONFIG_BYTES`] is read: a FIFO would block the reader until someone writes to it, and
/// `/dev/zero` would fill memory. It is opened without blocking, so neither can hold it up.
pub fn read_file(path: &Path) -> Result<String, ConfigError> {
    read_capped(path, MAX_CONFIG_BYTES)
        .map_err(|cause| ConfigError::Io { file: path.display().to_string(), cause })
}

fn read_capped(path: &Path, cap: u64) -> std::io::Result<String> {
    use std::io::{Error, ErrorKind, Read as _};
    use std::os::unix::fs::{FileTypeExt as _, OpenOptionsExt as _};
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(path)?;
    let meta = f.metadata()?;
    let t = meta.file_type();
    if !t.is_file() {
        let kind = if t.is_dir() {
            "a directory"
        } else if t.is_fifo() {
            "a FIFO"
        } else if t.is_char_device() || t.is_block_device() {
            "a device"
        } else if t.is_socket() {
            "a socket"
        } else {
            "not a file"
        };
        return Err(Error::new(
            ErrorKind::InvalidInput,
            format!("{kind}: only a regular file is read as a configuration"),
        ));
    }
    let too_big = |n: u64| {
        Error::new(
            ErrorKind::InvalidData,
            format!("{n} bytes or more: a configuration may have at most {cap} bytes"),
        )
    };
    if meta.len() > cap {
        return Err(too_big(meta.len()));
    }
    let mut text = String::new();
    // One byte past the cap tells a file that grew while it was read.
    f.take(cap + 1).read_to_string(&mut text)?;
    if text.len() as u64 > cap {
        return Err(too_big(cap + 1));
    }
    Ok(text)
}

/// Create `path` for writing, and its parent directories first: the shipped configs write to
/// `out/...` relative to the working directory, which need not exist yet.
pub fn create_output(path: &Path) -> std::io::Result<std::fs::File> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    std::fs::File::create(path)
}

/// Create the directory `dir` (and its parents) for a socket: one it makes is the user's
/// alone (0700), one that exists is left as it is.
pub fn create_private_dir(dir: &Path) -> std::io::Result<()> {
    if dir.is_dir() {
        return Ok(());
    }
    std::fs::create_dir_all(dir)?;
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
}

/// Where [`create_run_output`] keeps the previous run's file at `path`: `path.1`.
pub fn previous_run(path: &Path) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".1");
    name.into()
}

/// Create a daemon's output file for this run, at its start (so that a path that cannot be
/// written is found before the run, not after it): its directories first, and a previous
/// run's file at `path`, if not empty, kept as [`previous_run`] (one generation: an older one
/// there goes). A restarted daemon never overwrites the record of the run before it.
pub fn create_run_output(path: &Path) -> std::io::Result<std::fs::File> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    if std::fs::symlink_metadata(path).is_ok_and(|m| m.is_file() && m.len() > 0) {
        std::fs::rename(path, previous_run(path))?;
    }
    std::fs::File::create(path)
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
