//! The live trend page's routes (issue 24, part 3; docs/OPERATING.md, "The trend page"): the
//! page at `/` and `/trend`, its embedded files under `/trend/assets/`, the ring as JSON at
//! `/trend/data`, and its server-sent events at `/trend/events`. The data is
//! [`crate::runtime::trend`]'s, fed by the controller's drain.

use std::time::Duration;

use bytes::Bytes;
use hyper::StatusCode;
use tokio::sync::mpsc;

use super::{ControllerSource, Reply, Req};
use crate::runtime::trend::Next;

/// The content type of the events.
pub const EVENT_STREAM: &str = "text/event-stream";

/// Frames a client's connection may hold unsent beyond its socket's buffers before the
/// client is dropped as too slow (1.6 s of points; the ring resyncs it when it reconnects).
pub const CLIENT_FRAMES: usize = 16;

/// The page (at `/` and `/trend`).
pub const PAGE: &str = include_str!("assets/trend.html");

/// The page's other files, under `/trend/assets/`: (name, content type, bytes). Embedded, so
/// the binary serves the page alone, with no CDN and nothing to build.
pub const ASSETS: [(&str, &str, &str); 4] = [
    ("trend.js", "text/javascript; charset=utf-8", include_str!("assets/trend.js")),
    ("trend.css", "text/css; charset=utf-8", include_str!("assets/trend.css")),
    (
        "dygraph.min.js",
        "text/javascript; charset=utf-8",
        include_str!("assets/vendor/dygraph.min.js"),
    ),
    ("dygraph.min.css", "text/css; charset=utf-8", include_str!("assets/vendor/dygraph.min.css")),
];

/// The asset at `path` (`/trend/assets/NAME`): its content type and bytes.
pub fn asset(path: &str) -> Option<(&'static str, &'static str)> {
    let name = path.strip_prefix("/trend/assets/")?;
    ASSETS.iter().find(|(n, _, _)| *n == name).map(|(_, t, b)| (*t, *b))
}

/// The page.
pub fn page() -> Reply {
    Reply { no_store: false, ..Reply::full("text/html; charset=utf-8", PAGE) }
}

/// A file of the page, or 404.
pub fn file(req: &Req) -> Reply {
    match asset(req.path) {
        Some((t, b)) => Reply { no_store: false, ..Reply::full(t, b) },
        None => Reply::text(StatusCode::NOT_FOUND, "not found"),
    }
}

/// The ring and the newest status, as the `reset` event's JSON: the ring's shared blocks,
/// not a copy (a client that does not read it holds no more than its head).
pub fn data(c: &ControllerSource) -> Reply {
    Reply::pieces("application/json", c.published.trend.reset_pieces())
}

/// The events: the ring first, then each update, on a task of this client's own that ends
/// when the client goes away, falls behind or the loop stops.
pub fn events(req: &Req, c: &ControllerSource) -> Reply {
    if req.head {
        return Reply::full(EVENT_STREAM, Bytes::new());
    }
    // Something goes out well within the server's idle bound, or it closes the stream.
    let idle = Duration::from_secs_f64(c.setup.config().http.idle_timeout_s);
    let mut sub = c.published.trend.subscribe(idle / 3);
    let reset_bytes = sub.reset_bytes();
    let (tx, rx) = mpsc::channel::<Bytes>(CLIENT_FRAMES);
    tokio::spawn(async move {
        loop {
            let frame = match sub.next().await {
                // The ring it starts from, piece by piece as the connection takes them:
                // shared blocks, so a client that takes none holds no copy (its idle bound
                // closes it, and one that takes them too slowly, `TAKE_WITHIN`).
                Next::Reset(piece) => {
                    if tx.send(piece).await.is_err() {
                        break;
                    }
                    continue;
                }
                Next::Send(frame) => frame,
                Next::End => break,
            };
            match tx.try_send(frame) {
                Ok(()) => {}
                Err(mpsc::error::TrySendError::Full(_)) => {
                    tracing::info!(
                        "trend page: a client does not read its events; dropped (its page \
                         reconnects and starts again from the ring)"
                    );
                    break;
                }
                Err(mpsc::error::TrySendError::Closed(_)) => break,
            }
        }
    });
    // Its reset is shared memory: taken within the bound, or the connection closes.
    Reply { due_bytes: Some(reset_bytes), ..Reply::stream(EVENT_STREAM, rx) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_names_only_assets_it_is_served_with() {
        for r in [
            "trend/assets/trend.js",
            "trend/assets/dygraph.min.js",
            "trend/assets/trend.css",
            "trend/assets/dygraph.min.css",
        ] {
            assert!(PAGE.contains(&format!("\"{r}\"")), "the page does not load {r}");
            assert!(asset(&format!("/{r}")).is_some(), "{r} is not served");
        }
        assert!(PAGE.contains("\"trend/events\"") || ASSETS[0].2.contains("\"trend/events\""));
        assert!(!PAGE.contains("http://") && !PAGE.contains("https://"), "nothing from elsewhere");
        assert_eq!(asset("/trend/assets/../mod.rs"), None);
        assert_eq!(asset("/trend/assets/"), None);
        assert!(asset("/trend/assets/dygraph.min.js").unwrap().1.starts_with("/*! @license"));
    }
}
