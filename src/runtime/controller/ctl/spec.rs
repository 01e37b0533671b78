//! Config `control_socket`, and where the socket goes: a unit's runtime directory, the
//! configured path, or beside a controller run by hand.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::core::config::Validator;

/// The socket's file name in the runtime directory.
pub const SOCKET_NAME: &str = "control.sock";

/// The runtime directory of the shipped units (`RuntimeDirectory=`): the plain unit's, and a
/// template instance's with its name.
pub fn unit_runtime_dir(instance: Option<&str>) -> PathBuf {
    match instance {
        None => PathBuf::from("/run/cstrctl-controller"),
        Some(name) => PathBuf::from(format!("/run/cstrctl-controller@{name}")),
    }
}

/// Where a controller run by hand (no `control_socket.path`, no systemd runtime directory)
/// serves its socket, and where `cstrctl ctl` looks for one: `$XDG_RUNTIME_DIR/cstrctl` when
/// that is set (the user's own runtime directory, mode 0700, emptied at logout), else `out`
/// in the working directory, where the daemons write their other outputs.
pub fn hand_run_dir() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").filter(|d| !d.is_empty()) {
        Some(d) => PathBuf::from(d).join("cstrctl"),
        None => PathBuf::from("out"),
    }
}

/// The socket a controller run by hand on UDP port `port` serves in `dir`
/// (`control-PORT.sock`): two controllers cannot share a port, so never the same file, and
/// never a unit's (those are under /run/cstrctl-controller*).
pub fn hand_run_socket(dir: &Path, port: u16) -> PathBuf {
    dir.join(format!("control-{port}.sock"))
}

/// Config `control_socket`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlSocketSpec {
    /// Serve the control socket.
    pub enabled: bool,
    /// Its path; null: `$RUNTIME_DIRECTORY/control.sock` when systemd sets
    /// `RuntimeDirectory=`, else a hand-run controller's ([`hand_run_socket`]).
    pub path: Option<PathBuf>,
    /// A group whose members may use it besides root and the service's user (mode 0660 and
    /// this group; without it 0600).
    pub group: Option<String>,
    /// Connections served at once; more are refused with a reply.
    pub max_connections: usize,
    /// A connection that sends no request for this long, or does not take its reply within
    /// it, is closed, s.
    pub idle_timeout_s: f64,
}

impl Default for ControlSocketSpec {
    fn default() -> Self {
        ControlSocketSpec {
            enabled: true,
            path: None,
            group: None,
            max_connections: 16,
            idle_timeout_s: 30.0,
        }
    }
}

impl ControlSocketSpec {
    /// Check the fields.
    pub fn validate(&self, v: &mut Validator) {
        v.int_range("control_socket.max_connections", self.max_connections as u64, 1, 1024);
        v.range("control_socket.idle_timeout_s", self.idle_timeout_s, 0.1, 86_400.0);
        if let Some(p) = &self.path {
            // sockaddr_un's sun_path: 108 bytes with its NUL.
            let n = p.as_os_str().len();
            if n == 0 || n > 107 {
                v.fail(
                    "control_socket.path",
                    p.display(),
                    "a path of 1 to 107 bytes (the limit of a Unix socket's address)",
                );
            }
        }
        if let Some(g) = &self.group
            && (g.is_empty() || g.contains(['\0', ':', '\n']))
        {
            v.fail("control_socket.group", g, "a group name");
        }
    }

    /// Where the socket goes: `path`, else under `runtime_dir` (`$RUNTIME_DIRECTORY`), else,
    /// for a controller run by hand on UDP port `port`, [`hand_run_socket`] in `hand_dir`;
    /// None: not served.
    pub fn resolve(
        &self,
        runtime_dir: Option<&Path>,
        hand_dir: &Path,
        port: u16,
    ) -> Option<PathBuf> {
        if !self.enabled {
            return None;
        }
        let path = self.path.clone().or_else(|| runtime_dir.map(|d| d.join(SOCKET_NAME)));
        Some(path.unwrap_or_else(|| hand_run_socket(hand_dir, port)))
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_socket_goes_where_the_config_or_systemd_says_or_beside_a_hand_run_controller() {
        let s = ControlSocketSpec::default();
        let run = Path::new("/run/cstrctl-controller");
        let hand = Path::new("/run/user/1000/cstrctl");
        assert_eq!(s.resolve(Some(run), hand, 9100), Some(run.join("control.sock")));
        // Issue 34, point 2: by hand there was none, and `cstrctl ctl status` found nothing.
        assert_eq!(s.resolve(None, hand, 9100), Some(hand.join("control-9100.sock")));
        assert_eq!(
            s.resolve(None, Path::new("out"), 9102).unwrap(),
            Path::new("out/control-9102.sock")
        );
        let p = ControlSocketSpec { path: Some("/tmp/c.sock".into()), ..s.clone() };
        assert_eq!(p.resolve(Some(run), hand, 9100), Some(PathBuf::from("/tmp/c.sock")));
        assert_eq!(p.resolve(None, hand, 9100), Some(PathBuf::from("/tmp/c.sock")));
        let off = ControlSocketSpec { enabled: false, ..p };
        assert_eq!(off.resolve(Some(run), hand, 9100), None);
        assert_eq!(off.resolve(None, hand, 9100), None);
        assert_eq!(
            unit_runtime_dir(Some("reactor2")),
            Path::new("/run/cstrctl-controller@reactor2")
        );
    }
}
