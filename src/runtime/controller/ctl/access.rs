//! Who may use the control socket: the peer's credentials (SO_PEERCRED) against root, the
//! service's own user and `control_socket.group`.

use std::ffi::CString;

use anyhow::{Result, anyhow, bail};
use nix::unistd::{Gid, Group, Uid, User, getgrouplist};

/// The connecting process, from SO_PEERCRED (in this process's user namespace).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Peer {
    /// Its effective uid.
    pub uid: u32,
    /// Its effective gid.
    pub gid: u32,
    /// Its pid (0: not known).
    pub pid: u32,
}

/// Who may use the socket besides root.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Access {
    /// The service's own uid.
    pub own_uid: u32,
    /// `control_socket.group` and its gid.
    pub group: Option<(String, u32)>,
    /// This process runs in a user namespace that maps only some ids (systemd's
    /// `PrivateUsers=`): a peer whose uid it does not map shows as `overflow_uid`.
    pub namespaced: bool,
    /// The kernel's overflow uid (`/proc/sys/kernel/overflowuid`, 65534).
    pub overflow_uid: u32,
}

impl Access {
    /// The access of this process for `group`; an error names the field when the group does
    /// not exist.
    pub fn of_this_process(group: Option<&str>) -> Result<Access> {
        let group = match group {
            None => None,
            Some(g) => Some((
                g.to_string(),
                gid_of(g)?.ok_or_else(|| {
                    anyhow!("control_socket.group: no group {g:?} on this system")
                })?,
            )),
        };
        let uid_map = std::fs::read_to_string("/proc/self/uid_map").unwrap_or_default();
        let namespaced = !uid_map
            .lines()
            .any(|l| l.split_whitespace().collect::<Vec<_>>() == ["0", "0", "4294967295"]);
        let overflow_uid = std::fs::read_to_string("/proc/sys/kernel/overflowuid")
            .ok()
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(65534);
        let own_uid = nix::unistd::geteuid().as_raw();
        Ok(Access { own_uid, group, namespaced, overflow_uid })
    }
}

/// May `peer` use the socket? The role it has (for the journal), or the reason it may not.
/// `groups_of` gives a uid's supplementary groups (getgrouplist).
pub fn authorize(
    peer: &Peer,
    a: &Access,
    groups_of: impl Fn(u32, u32) -> Vec<u32>,
) -> Result<String, String> {
    if peer.uid == 0 {
        return Ok("root".into());
    }
    if peer.uid == a.own_uid {
        return Ok("the service's user".into());
    }
    if let Some((name, gid)) = &a.group {
        if peer.gid == *gid || groups_of(peer.uid, peer.gid).contains(gid) {
            return Ok(format!("group {name}"));
        }
        // Under PrivateUsers= the sandbox hides every uid but root's and the service's: the
        // socket file's group (checked by the kernel at connect, outside the namespace) is
        // then the only test of the peer there is.
        if a.namespaced && peer.uid == a.overflow_uid {
            return Ok(format!(
                "group {name} (checked by the socket's permissions; uid not visible in the \
                 service's user namespace)"
            ));
        }
    }
    let allowed = match &a.group {
        Some((name, _)) => format!("root, the service's user and the group {name}"),
        None => "root and the service's user (control_socket.group not set)".into(),
    };
    Err(format!(
        "uid {} (pid {}) may not use the control socket: only {allowed} may",
        peer.uid, peer.pid
    ))
}

fn gid_of(name: &str) -> Result<Option<u32>> {
    // nix reads a name with a NUL as no group; the config's check refuses one before this.
    if name.contains('\0') {
        bail!("group name {name:?}");
    }
    match Group::from_name(name) {
        Ok(g) => Ok(g.map(|g| g.gid.as_raw())),
        Err(e) => bail!("control_socket.group {name:?}: {}", std::io::Error::from(e)),
    }
}

/// The supplementary groups of `uid` (primary `gid`) in the group database; empty when the
/// uid has no name.
pub fn groups_of(uid: u32, gid: u32) -> Vec<u32> {
    let Ok(Some(user)) = User::from_uid(Uid::from_raw(uid)) else {
        return Vec::new();
    };
    let Ok(name) = CString::new(user.name) else {
        return Vec::new();
    };
    match getgrouplist(&name, Gid::from_raw(gid)) {
        Ok(groups) => groups.into_iter().map(Gid::as_raw).collect(),
        Err(_) => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn access(group: Option<u32>, namespaced: bool) -> Access {
        Access {
            own_uid: 900,
            group: group.map(|g| ("ops".to_string(), g)),
            namespaced,
            overflow_uid: 65534,
        }
    }

    fn peer(uid: u32, gid: u32) -> Peer {
        Peer { uid, gid, pid: 42 }
    }

    #[test]
    fn root_the_service_user_and_the_group_may_use_the_socket_and_no_one_else() {
        let none = |_, _| Vec::new();
        let a = access(Some(50), false);
        assert_eq!(authorize(&peer(0, 0), &a, none).unwrap(), "root");
        assert_eq!(authorize(&peer(900, 900), &a, none).unwrap(), "the service's user");
        assert_eq!(authorize(&peer(1000, 50), &a, none).unwrap(), "group ops");
        // A supplementary group counts.
        assert_eq!(authorize(&peer(1000, 1000), &a, |_, _| vec![1000, 50]).unwrap(), "group ops");
        let e = authorize(&peer(1001, 1001), &a, none).unwrap_err();
        assert!(e.contains("uid 1001 (pid 42) may not use") && e.contains("group ops"), "{e}");
        // Without a group, only root and the service's user; the overflow uid is nobody then.
        let solo = access(None, true);
        assert!(authorize(&peer(1000, 50), &solo, none).is_err());
        let e = authorize(&peer(65534, 65534), &solo, none).unwrap_err();
        assert!(e.contains("control_socket.group not set"), "{e}");
        // In a user namespace that hides uids, the group's members show as the overflow uid.
        assert!(authorize(&peer(65534, 65534), &a, none).is_err());
        let ns = access(Some(50), true);
        assert!(authorize(&peer(65534, 65534), &ns, none).unwrap().contains("permissions"));
    }

    /// Against this machine's group database: every Linux system has root's group, 0.
    #[test]
    fn groups_are_looked_up_in_the_systems_database() {
        assert_eq!(gid_of("root").unwrap(), Some(0));
        assert_eq!(gid_of("cstrctl-no-such-group").unwrap(), None);
        assert_eq!(gid_of("a\0b").unwrap_err().to_string(), "group name \"a\\0b\"");
        assert!(groups_of(0, 0).contains(&0));
        // A uid without a name has no supplementary groups.
        assert!(groups_of(4_000_000_000, 4_000_000_000).is_empty());
    }
}
