//! Sockets: the one home of socket options (socket2). A daemon binds `listen`, which is
//! either an address (`127.0.0.1:9100`) or an inherited descriptor (`fd:3`, as a supervisor
//! such as `cstrctl hil` or systemd socket activation hands it over, race-free).

use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use socket2::{Domain, Protocol, Socket, Type};

use crate::core::time::MonoNs;

/// Where a daemon's socket comes from (config `listen`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Endpoint {
    /// Bind this address.
    Addr(SocketAddr),
    /// Use the datagram socket inherited as this descriptor.
    Fd(RawFd),
}

impl FromStr for Endpoint {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(n) = s.strip_prefix("fd:") {
            return n
                .parse::<RawFd>()
                .ok()
                .filter(|&fd| fd >= 3)
                .map(Endpoint::Fd)
                .ok_or_else(|| format!("{s:?}: fd:N needs a descriptor number ≥ 3"));
        }
        s.parse::<SocketAddr>()
            .map(Endpoint::Addr)
            .map_err(|_| format!("{s:?}: not an IP:port address nor fd:N"))
    }
}

impl TryFrom<String> for Endpoint {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<Endpoint> for String {
    fn from(e: Endpoint) -> String {
        e.to_string()
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::Addr(a) => write!(f, "{a}"),
            Endpoint::Fd(n) => write!(f, "fd:{n}"),
        }
    }
}

/// Config `http` of either daemon: the HTTP endpoint (`runtime::http`: `/metrics`, and the
/// routes added there). Off unless `listen` is set (docs/CONFIG.md says why).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HttpSpec {
    /// `IP:port` to serve on; null: no endpoint.
    pub listen: Option<SocketAddr>,
    /// The `reactor` label of every metric: which reactor this daemon belongs to.
    pub reactor: String,
    /// Connections served at once; one more is closed at once with a 503.
    pub max_connections: usize,
    /// A request's header must have arrived this long after its first byte, or after the
    /// connection opened, s.
    pub header_timeout_s: f64,
    /// A connection on which nothing could be read or written for this long is closed, s:
    /// an idle keep-alive, a client that does not read its reply, a stream that stalls.
    pub idle_timeout_s: f64,
    /// Requests on one connection before it is closed (keep-alive bounded).
    pub max_requests_per_connection: u64,
}

impl Default for HttpSpec {
    fn default() -> Self {
        HttpSpec {
            listen: None,
            reactor: "default".into(),
            max_connections: 16,
            header_timeout_s: 5.0,
            idle_timeout_s: 30.0,
            max_requests_per_connection: 1000,
        }
    }
}

impl HttpSpec {
    /// Check the fields.
    pub fn validate(&self, v: &mut crate::core::config::Validator) {
        if let Some(a) = self.listen
            && a.port() == 0
            && !a.ip().is_loopback()
        {
            v.fail("http.listen", a, "an IP:port with a port (0 only on a loopback address)");
        }
        let r = &self.reactor;
        if r.is_empty()
            || r.len() > 64
            || !r.chars().all(|c| c.is_ascii_alphanumeric() || "-_.@".contains(c))
        {
            v.fail("http.reactor", r, "1 to 64 characters of A-Z, a-z, 0-9, -, _, . and @");
        }
        v.int_range("http.max_connections", self.max_connections as u64, 1, 1024);
        v.range("http.header_timeout_s", self.header_timeout_s, 0.1, 60.0);
        v.range("http.idle_timeout_s", self.idle_timeout_s, 0.1, 3600.0);
        v.int_range(
            "http.max_requests_per_connection",
            self.max_requests_per_connection,
            1,
            1_000_000,
        );
    }
}

/// A socket could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// Binding the address failed. (The causes here are part of the messages, not also a
    /// `source()`, so that a chain printed with `{:#}` says them once.)
    #[error("cannot bind UDP {addr}: {cause}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// Why.
        cause: io::Error,
    },
    /// The inherited descriptor is not a usable datagram socket.
    #[error("fd:{fd} is not an inherited UDP socket: {reason}")]
    Inherited {
        /// The descriptor.
        fd: RawFd,
        /// Why.
        reason: String,
    },
    /// A socket option was refused.
    #[error("socket option {option} refused: {cause}")]
    Option {
        /// Which.
        option: &'static str,
        /// Why.
        cause: io::Error,
    },
}

/// Open the daemon's UDP socket, non-blocking, with a receive buffer of at least `rcvbuf`
/// bytes (0: the system default).
pub fn open_udp(listen: Endpoint, rcvbuf: usize) -> Result<UdpSocket, NetError> {
    let socket = match listen {
        Endpoint::Addr(addr) => {
            let s = Socket::new(Domain::for_address(addr), Type::DGRAM, Some(Protocol::UDP))
                .map_err(|cause| NetError::Bind { addr, cause })?;
            s.bind(&addr.into()).map_err(|cause| NetError::Bind { addr, cause })?;
            s
        }
        Endpoint::Fd(fd) => {
            // SAFETY: fcntl(F_GETFD) on any integer is safe; it only tells whether it is open.
            if unsafe { libc::fcntl(fd, libc::F_GETFD) } < 0 {
                return Err(NetError::Inherited {
                    fd,
                    reason: io::Error::last_os_error().to_string(),
                });
            }
            // SAFETY: the descriptor is open (checked above) and the config hands it to us to
            // own; nothing else in this process uses it.
            let s = Socket::from(unsafe { OwnedFd::from_raw_fd(fd) });
            match s.r#type() {
                Ok(Type::DGRAM) => {}
                Ok(t) => {
                    return Err(NetError::Inherited { fd, reason: format!("socket type {t:?}") });
                }
                Err(e) => return Err(NetError::Inherited { fd, reason: e.to_string() }),
            }
            if s.local_addr().ok().and_then(|a| a.as_socket()).is_none() {
                return Err(NetError::Inherited { fd, reason: "not a bound IP socket".into() });
            }
            s
        }
    };
    if rcvbuf > 0 {
        socket
            .set_recv_buffer_size(rcvbuf)
            .map_err(|cause| NetError::Option { option: "SO_RCVBUF", cause })?;
    }
    socket
        .set_nonblocking(true)
        .map_err(|cause| NetError::Option { option: "O_NONBLOCK", cause })?;
    Ok(socket.into())
}

/// Wait until `socket` is readable or the monotonic clock reaches `deadline_ns` (ppoll, ns
/// resolution); true when readable. EINTR counts as a timeout: callers loop on their clock.
pub fn wait_readable_until(socket: &UdpSocket, deadline_ns: u64) -> bool {
    let now = crate::runtime::os::monotonic_now_ns();
    let rem = deadline_ns.saturating_sub(now);
    let ts = libc::timespec {
        tv_sec: (rem / 1_000_000_000) as libc::time_t,
        tv_nsec: (rem % 1_000_000_000) as libc::c_long,
    };
    let mut pfd = libc::pollfd { fd: socket.as_raw_fd(), events: libc::POLLIN, revents: 0 };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
    let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    rc > 0 && (pfd.revents & libc::POLLIN) != 0
}

/// The datagram endpoint of the real-time loop: the daemon's non-blocking UDP socket, or a
/// virtual one in tests (`controller::virtual_rt`), which delivers scripted datagrams on a
/// virtual clock. Called on the per-tick path: no allocation, lock or log.
pub trait Datagrams {
    /// Receive one datagram without blocking (`WouldBlock` when none is waiting).
    fn recv_from(&mut self, buf: &mut [u8]) -> io::Result<(usize, SocketAddr)>;
    /// Wait until a datagram is waiting or the monotonic clock reaches `deadline`; true when
    /// one is (false may also be an interruption: callers loop on their clock).
    fn wait_readable_until(&mut self, deadline: MonoNs) -> bool;
    /// Send one datagram to `to`.
    fn send_to(&mut self, buf: &[u8], to: SocketAddr) -> io::Result<usize>;
}

impl Datagrams for UdpSocket {
    fn recv_from(&mut self, buf: &mut [u8]) -> io::Result<(usize, SocketAddr)> {
        UdpSocket::recv_from(self, buf)
    }
    fn wait_readable_until(&mut self, deadline: MonoNs) -> bool {
        wait_readable_until(self, deadline.0)
    }
    fn send_to(&mut self, buf: &[u8], to: SocketAddr) -> io::Result<usize> {
        UdpSocket::send_to(self, buf, to)
    }
}

/// A socket bound to 127.0.0.1 on a free port, for a supervisor to hand to a child as `fd:N`
/// (the port is known before the child starts, so nothing races for it).
pub fn bind_loopback_inheritable() -> io::Result<(OwnedFd, SocketAddr)> {
    let s = Socket::new(Domain::IPV4, Type::DGRAM, Some(Protocol::UDP))?;
    s.bind(&SocketAddr::from(([127, 0, 0, 1], 0)).into())?;
    let addr = s.local_addr()?.as_socket().ok_or_else(|| io::Error::other("no address"))?;
    Ok((s.into(), addr))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_http_section_out_of_range_is_refused_naming_the_field_and_the_range() {
        let check = |h: HttpSpec| {
            let mut v = crate::core::config::Validator::default();
            h.validate(&mut v);
            v.finish("c.json").err().map(|e| e.to_string())
        };
        assert_eq!(check(HttpSpec::default()), None);
        let on = HttpSpec { listen: Some(([127, 0, 0, 1], 0).into()), ..HttpSpec::default() };
        assert_eq!(check(on), None, "port 0 on loopback: the kernel's choice (tests)");
        let e = check(HttpSpec { listen: Some(([0, 0, 0, 0], 0).into()), ..HttpSpec::default() });
        assert!(e.unwrap().contains("http.listen"));
        let e = check(HttpSpec { reactor: "a b".into(), ..HttpSpec::default() }).unwrap();
        assert!(e.contains("http.reactor") && e.contains("1 to 64 characters"), "{e}");
        let e = check(HttpSpec { max_connections: 0, ..HttpSpec::default() }).unwrap();
        assert!(e.contains("http.max_connections") && e.contains("[1, 1024]"), "{e}");
        let e = check(HttpSpec { idle_timeout_s: f64::NAN, ..HttpSpec::default() }).unwrap();
        assert!(e.contains("http.idle_timeout_s") && e.contains("[0.1, 3600]"), "{e}");
        let e = check(HttpSpec { header_timeout_s: 0.0, ..HttpSpec::default() }).unwrap();
        assert!(e.contains("http.header_timeout_s"), "{e}");
    }

    #[test]
    fn endpoints_parse_and_print() {
        assert_eq!(
            "127.0.0.1:9".parse::<Endpoint>(),
            Ok(Endpoint::Addr(([127, 0, 0, 1], 9).into()))
        );
        assert_eq!("fd:3".parse::<Endpoint>(), Ok(Endpoint::Fd(3)));
        assert!("fd:1".parse::<Endpoint>().unwrap_err().contains("≥ 3"));
        assert!("localhost".parse::<Endpoint>().is_err());
        assert_eq!(Endpoint::Fd(4).to_string(), "fd:4");
    }

    #[test]
    fn binds_and_refuses_a_bad_descriptor() {
        let s = open_udp(Endpoint::Addr(([127, 0, 0, 1], 0).into()), 1 << 16).unwrap();
        assert!(s.local_addr().unwrap().port() > 0);
        let e = open_udp(Endpoint::Fd(999_999), 0).unwrap_err().to_string();
        assert!(e.contains("fd:999999"), "{e}");
        // readable wait times out on a quiet socket.
        assert!(!wait_readable_until(&s, crate::runtime::os::monotonic_now_ns() + 1_000_000));
    }
}
