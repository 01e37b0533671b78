//! The daemons' HTTP endpoint (config `http`, docs/OPERATING.md): `/metrics` in the
//! Prometheus text format, and what [`Router::route`] adds.
//!
//! HTTP/1.1 by hyper on the daemon's tokio runtime (the controller's; the plant, whose loop is
//! synchronous, runs one on a thread of its own), never on the real-time thread: a handler
//! reads only what the tokio side already drained ([`crate::runtime::controller::Published`],
//! [`crate::runtime::plant::PlantPublished`]), so a slow or flooding client costs this side's
//! time only.
//!
//! What any client gets: `GET` and `HEAD` of the known paths, anything else 405 (a method) or
//! 404 (a path) with a line of text; at most `max_connections` at once (one more is answered
//! 503 and closed, without waiting); a header must arrive within `header_timeout_s` and fit in
//! [`MAX_HEADER_BYTES`] (else 431); a connection on which nothing moves for `idle_timeout_s`
//! is closed, so a client that stops reading cannot hold one; keep-alive ends after
//! `max_requests_per_connection` requests.
//!
//! Adding a route: a handler `fn(&Req, &Source…) -> Reply` (in a file beside this one), and an
//! arm in [`Router::route`]'s `match`, at the marked place. A [`Reply`] is a whole body
//! ([`Reply::full`]) or a stream ([`Reply::stream`], e.g. `text/event-stream`), fed from an
//! `mpsc` channel by a task the handler spawns; the stream ends when the sender is dropped,
//! and the task learns the client went away when a send fails. A stream must send something
//! (an SSE comment line `:\n` will do) more often than `idle_timeout_s`, or the connection is
//! closed as idle.

mod io;
pub mod metrics;
pub mod trend;

use std::convert::Infallible;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use anyhow::{Context as _, Result};
use bytes::Bytes;
use hyper::body::{Body, Frame, Incoming, SizeHint};
use hyper::header::{ALLOW, CACHE_CONTROL, CONNECTION, CONTENT_TYPE, HeaderValue};
use hyper::{HeaderMap, Method, Request, Response, StatusCode};
use tokio::sync::mpsc;

use crate::runtime::controller::config::ControllerSetup;
use crate::runtime::controller::published::Published;
use crate::runtime::net::HttpSpec;
use crate::runtime::plant::{PlantConfig, PlantPublished};

/// The largest request header accepted, bytes (a scraper's or a browser's is under 2 KiB).
pub const MAX_HEADER_BYTES: usize = 16 * 1024;

/// The most header fields accepted in a request.
pub const MAX_HEADERS: usize = 64;

/// The content type of a line of text.
pub const TEXT: &str = "text/plain; charset=utf-8";

/// How long a client has to take a reply's due bytes ([`Reply::due_bytes`]: the trend ring's
/// shared blocks, 0.46 MB full) before its connection is closed: a slow link's 15 kB/s. So
/// the blocks held outside the ring are at most those the ring made in this time, however
/// slowly its clients read (docs/PERFORMANCE.md, section 12).
pub const TAKE_WITHIN: Duration = Duration::from_secs(30);

/// Each connection's kernel send buffer, bytes (the kernel doubles it). Autotuned, it grows
/// to megabytes, and an event stream nobody reads backed up only after minutes, holding one
/// of `max_connections` all the while; bounded, it backs up within seconds and the stream's
/// lag bound drops it (docs/PERFORMANCE.md, section 12). A larger reply is written as the
/// client takes it.
pub const SEND_BUFFER_BYTES: usize = 16 * 1024;

// ---------------------------------------------------------------------------------------
// Requests and replies.

/// A request as a handler sees it (its body, if any, is never read).
#[derive(Debug)]
pub struct Req<'a> {
    /// The path, without the query.
    pub path: &'a str,
    /// The query string, after `?`.
    pub query: Option<&'a str>,
    /// The header fields.
    pub headers: &'a HeaderMap,
    /// A `HEAD` request (hyper sends the reply's head only).
    pub head: bool,
}

/// A reply: status, content type and body.
#[derive(Debug)]
pub struct Reply {
    /// The status.
    pub status: StatusCode,
    /// The `Content-Type`.
    pub content_type: &'static str,
    /// The body.
    pub body: ReplyBody,
    /// `Cache-Control: no-store` (live data; off for a static asset).
    pub no_store: bool,
    /// The first bytes of the reply (its head counts too) the client must take within
    /// [`TAKE_WITHIN`], or its connection is closed: a reply that holds shared memory.
    pub due_bytes: Option<u64>,
}

/// A reply's body.
#[derive(Debug)]
pub enum ReplyBody {
    /// All of it at once.
    Full(Option<Bytes>),
    /// All of it, in pieces (shared `Bytes`, written as they are, never copied into one).
    Pieces(std::collections::VecDeque<Bytes>),
    /// Chunks as they come, until the sender is dropped.
    Stream(mpsc::Receiver<Bytes>),
}

impl Reply {
    /// 200 with `bytes` of `content_type`.
    pub fn full(content_type: &'static str, bytes: impl Into<Bytes>) -> Reply {
        Reply {
            status: StatusCode::OK,
            content_type,
            body: ReplyBody::Full(Some(bytes.into())),
            no_store: true,
            due_bytes: None,
        }
    }

    /// 200 with the concatenation of `pieces` of `content_type` (shared memory: all of it
    /// due within [`TAKE_WITHIN`]).
    pub fn pieces(content_type: &'static str, pieces: Vec<Bytes>) -> Reply {
        let len = pieces.iter().map(|b| b.len() as u64).sum();
        Reply {
            status: StatusCode::OK,
            content_type,
            body: ReplyBody::Pieces(pieces.into_iter().filter(|b| !b.is_empty()).collect()),
            no_store: true,
            due_bytes: Some(len),
        }
    }

    /// 200 streaming what `rx` receives, as `content_type`.
    pub fn stream(content_type: &'static str, rx: mpsc::Receiver<Bytes>) -> Reply {
        Reply {
            status: StatusCode::OK,
            content_type,
            body: ReplyBody::Stream(rx),
            no_store: true,
            due_bytes: None,
        }
    }

    /// `status` with a line of text.
    pub fn text(status: StatusCode, line: &str) -> Reply {
        Reply { status, ..Reply::full(TEXT, format!("{line}\n")) }
    }

    fn into_response(self) -> Response<ReplyBody> {
        let mut r = Response::new(self.body);
        *r.status_mut() = self.status;
        r.headers_mut().insert(CONTENT_TYPE, HeaderValue::from_static(self.content_type));
        if self.no_store {
            r.headers_mut().insert(CACHE_CONTROL, HeaderValue::from_static("no-store"));
        }
        r
    }
}

impl Body for ReplyBody {
    type Data = Bytes;
    type Error = Infallible;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Infallible>>> {
        match self.get_mut() {
            ReplyBody::Full(b) => Poll::Ready(b.take().map(|b| Ok(Frame::data(b)))),
            ReplyBody::Pieces(p) => Poll::Ready(p.pop_front().map(|b| Ok(Frame::data(b)))),
            ReplyBody::Stream(rx) => rx.poll_recv(cx).map(|c| c.map(|b| Ok(Frame::data(b)))),
        }
    }

    fn is_end_stream(&self) -> bool {
        match self {
            ReplyBody::Full(b) => b.is_none(),
            ReplyBody::Pieces(p) => p.is_empty(),
            ReplyBody::Stream(_) => false,
        }
    }

    fn size_hint(&self) -> SizeHint {
        match self {
            ReplyBody::Full(Some(b)) => SizeHint::with_exact(b.len() as u64),
            ReplyBody::Full(None) => SizeHint::with_exact(0),
            ReplyBody::Pieces(p) => SizeHint::with_exact(p.iter().map(|b| b.len() as u64).sum()),
            ReplyBody::Stream(_) => SizeHint::default(),
        }
    }
}

// ---------------------------------------------------------------------------------------
// What is served.

/// The controller's side of the endpoint.
#[derive(Debug)]
pub struct ControllerSource {
    /// What the tokio side drained: the board and the latency histograms.
    pub published: Published,
    /// The setup the daemon started with (the model, the estimated parameters' names).
    pub setup: ControllerSetup,
}

/// The plant's side of the endpoint.
#[derive(Debug)]
pub struct PlantSource {
    /// The newest state the plant pushed.
    pub published: PlantPublished,
    /// The plant's configuration.
    pub config: PlantConfig,
}

/// Whose endpoint this is.
#[derive(Debug)]
pub enum Source {
    /// `cstrctl controller`'s (both boxed: large, and of unlike sizes).
    Controller(Box<ControllerSource>),
    /// `cstrctl plant`'s.
    Plant(Box<PlantSource>),
}

/// The paths of an endpoint and what answers them.
#[derive(Debug)]
pub struct Router {
    /// Whose endpoint.
    pub source: Source,
    /// The `reactor` label (config `http.reactor`).
    pub reactor: String,
}

impl Router {
    /// The controller's endpoint.
    pub fn controller(published: Published, setup: ControllerSetup) -> Router {
        let reactor = setup.config().http.reactor.clone();
        let source = Source::Controller(Box::new(ControllerSource { published, setup }));
        Router { source, reactor }
    }

    /// The plant's endpoint.
    pub fn plant(published: PlantPublished, config: PlantConfig) -> Router {
        let reactor = config.http.reactor.clone();
        Router { source: Source::Plant(Box::new(PlantSource { published, config })), reactor }
    }

    /// The reply to a `GET` (or `HEAD`) of `req.path`.
    pub fn route(&self, req: &Req) -> Reply {
        match (req.path, &self.source) {
            ("/metrics", _) => metrics::reply(self, req),
            // ---- Routes: add an arm here, e.g.
            // ("/trend", Source::Controller(c)) => trend::page(req, c),
            // The trend page (trend.rs), the controller's only.
            ("/" | "/trend", Source::Controller(_)) => trend::page(),
            ("/trend/data", Source::Controller(c)) => trend::data(c),
            ("/trend/events", Source::Controller(c)) => trend::events(req, c),
            (p, Source::Controller(_)) if p.starts_with("/trend/assets/") => trend::file(req),
            _ => Reply::text(StatusCode::NOT_FOUND, "not found"),
        }
    }

    /// Method and path: 405 for anything but GET and HEAD, else [`Router::route`].
    fn handle(&self, req: &Request<Incoming>) -> Reply {
        let head = req.method() == Method::HEAD;
        if req.method() != Method::GET && !head {
            let mut r =
                Reply::text(StatusCode::METHOD_NOT_ALLOWED, "method not allowed: GET or HEAD");
            r.no_store = false;
            return r;
        }
        let uri = req.uri();
        let req = Req { path: uri.path(), query: uri.query(), headers: req.headers(), head };
        self.route(&req)
    }
}

// ---------------------------------------------------------------------------------------
// The server.

/// Gives the allocator's free memory back to the system after many connections closed.
/// glibc's malloc keeps what a burst of connections freed in its heaps (their buffers and
/// tasks, tens of kB each, in pieces between live ones), so RSS stays at the burst's peak:
/// 1,000 stalled event streams that closed left 443 MB (issue 34). `malloc_trim(0)` returns
/// the free pages. Called when the connections open fell to half a peak of at least
/// [`GiveBack::PEAK`] since the last call; off the real-time thread (which allocates nothing,
/// so takes no allocator lock the trim holds).
#[derive(Debug, Default)]
struct GiveBack {
    peak: usize,
}

impl GiveBack {
    /// Connections open at a peak worth trimming after.
    const PEAK: usize = 64;

    fn open_now(&mut self, open: usize) {
        self.peak = self.peak.max(open);
        if self.peak >= Self::PEAK && open <= self.peak / 2 {
            self.peak = open;
            crate::runtime::os::give_free_memory_back();
        }
    }
}

/// A bound endpoint, not serving yet: binding happens at start-up, so that an address in use
/// stops the daemon's start, not a request later.
#[derive(Debug)]
pub struct Bound {
    listener: std::net::TcpListener,
    spec: HttpSpec,
}

impl Bound {
    /// The address it is bound to.
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }
}

/// Bind `spec.listen`; None when the endpoint is off.
pub fn bind(spec: &HttpSpec) -> Result<Option<Bound>> {
    let Some(addr) = spec.listen else { return Ok(None) };
    let listener = std::net::TcpListener::bind(addr)
        .with_context(|| format!("http.listen {addr}: cannot bind TCP"))?;
    listener.set_nonblocking(true).context("http.listen: O_NONBLOCK refused")?;
    Ok(Some(Bound { listener, spec: spec.clone() }))
}

/// Serve `bound` with `router` until the task is dropped (which drops every connection).
pub async fn serve(bound: Bound, router: Arc<Router>) {
    let Bound { listener, spec } = bound;
    let listener = match tokio::net::TcpListener::from_std(listener) {
        Ok(l) => l,
        Err(e) => {
            tracing::error!(error = %e, "http: cannot serve");
            return;
        }
    };
    let addr = listener.local_addr().map_or("?".into(), |a| a.to_string());
    tracing::info!(listen = %addr, reactor = router.reactor, "http endpoint listening");
    let slots = Arc::new(tokio::sync::Semaphore::new(spec.max_connections));
    let mut conns = tokio::task::JoinSet::new();
    if let Source::Plant(_) = &router.source {
        // The plant's queue holds a few views: taken often, so a push finds room and the
        // newest is at most this old.
        let router = router.clone();
        conns.spawn(async move {
            let mut every = tokio::time::interval(Duration::from_millis(50));
            loop {
                every.tick().await;
                if let Source::Plant(p) = &router.source {
                    p.published.newest();
                }
            }
        });
    }
    let idle = Duration::from_secs_f64(spec.idle_timeout_s);
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(hyper_util::rt::TokioTimer::new())
        .header_read_timeout(Duration::from_secs_f64(spec.header_timeout_s))
        .max_buf_size(MAX_HEADER_BYTES.max(8192))
        .max_headers(MAX_HEADERS)
        .keep_alive(true);
    let mut refused = 0u64;
    // Reaped at least once a second, so that the memory of closed connections is counted
    // (and given back) whether or not another comes.
    let mut reap = tokio::time::interval(Duration::from_secs(1));
    let mut memory = GiveBack::default();
    loop {
        // Finished connections are reaped here, so the set stays as large as what is open.
        while conns.try_join_next().is_some() {}
        memory.open_now(conns.len());
        let accepted = tokio::select! {
            a = listener.accept() => a,
            _ = reap.tick() => continue,
        };
        let stream = match accepted {
            Ok((s, _)) => s,
            Err(e) => {
                // Out of descriptors, mostly: wait rather than spin.
                tracing::warn!(error = %e, "http: accept failed");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let Ok(permit) = slots.clone().try_acquire_owned() else {
            // Said without waiting: a client that does not read it loses it.
            let _ = stream.try_write(
                b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain\r\n\
                  content-length: 21\r\nconnection: close\r\n\r\ntoo many connections\n",
            );
            refused += 1;
            if refused.is_power_of_two() {
                tracing::warn!(
                    refused,
                    max_connections = spec.max_connections,
                    "http: connection refused, too many open"
                );
            }
            continue;
        };
        let _ = stream.set_nodelay(true);
        let _ = socket2::SockRef::from(&stream).set_send_buffer_size(SEND_BUFFER_BYTES);
        let due = io::Due::default();
        let io = hyper_util::rt::TokioIo::new(io::Timed::new(stream, idle, due.clone()));
        let router = router.clone();
        let requests = Arc::new(AtomicU64::new(0));
        let max_requests = spec.max_requests_per_connection;
        let service = hyper::service::service_fn(move |req: Request<Incoming>| {
            let reply = router.handle(&req);
            if let Some(n) = reply.due_bytes.filter(|_| req.method() != Method::HEAD) {
                due.set(tokio::time::Instant::now() + TAKE_WITHIN, n);
            }
            let mut r = reply.into_response();
            if requests.fetch_add(1, Ordering::Relaxed) + 1 >= max_requests {
                r.headers_mut().insert(CONNECTION, HeaderValue::from_static("close"));
            }
            if r.status() == StatusCode::METHOD_NOT_ALLOWED {
                r.headers_mut().insert(ALLOW, HeaderValue::from_static("GET, HEAD"));
            }
            std::future::ready(Ok::<_, Infallible>(r))
        });
        let conn = builder.serve_connection(io, service);
        conns.spawn(async move {
            // A client that goes away, times out or sends garbage ends its connection; hyper
            // has answered what it could (400, 431) already.
            let _ = conn.await;
            drop(permit);
        });
    }
}
