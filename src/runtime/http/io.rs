//! A connection's socket with an idle bound: when neither a read nor a write has made progress
//! for the idle time while the connection waits on one of them, the next poll fails with
//! `TimedOut` and hyper closes the connection. It bounds an idle keep-alive, a client that
//! stops reading its reply (a write that stays pending) and a stream body nobody takes.
//!
//! And a reply's due bytes ([`Due`]): a client must take the first bytes of a reply that
//! holds shared memory (the trend ring's blocks) within a time, or the connection fails: one
//! that reads a byte now and then makes progress, and would otherwise keep blocks the ring
//! has long dropped for as long as it likes.

use std::io;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::time::{Instant, Sleep};

/// Bytes a connection must write by an instant (its service sets them for a reply; the
/// connection's socket counts them off as they are written).
#[derive(Debug, Clone, Default)]
pub struct Due(Arc<Mutex<Option<(Instant, u64)>>>);

impl Due {
    /// The next `bytes` written (the reply's head counts too) must be written by `by`.
    pub fn set(&self, by: Instant, bytes: u64) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = Some((by, bytes));
    }

    /// `n` more bytes written.
    fn wrote(&self, n: usize) {
        let mut due = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, left)) = due.as_mut() {
            *left = left.saturating_sub(n as u64);
            if *left == 0 {
                *due = None;
            }
        }
    }

    /// Bytes still due and the instant passed.
    fn overdue(&self) -> bool {
        let due = self.0.lock().unwrap_or_else(|e| e.into_inner());
        due.is_some_and(|(by, _)| Instant::now() >= by)
    }
}

/// `inner` with an idle bound and a reply's due bytes.
#[derive(Debug)]
pub struct Timed<S> {
    inner: S,
    idle: Duration,
    deadline: Pin<Box<Sleep>>,
    due: Due,
}

impl<S> Timed<S> {
    /// `inner`, closed after `idle` without progress, or when `due`'s bytes are late.
    pub fn new(inner: S, idle: Duration, due: Due) -> Timed<S> {
        Timed { inner, idle, deadline: Box::pin(tokio::time::sleep(idle)), due }
    }

    fn progressed(&mut self) {
        self.deadline.as_mut().reset(Instant::now() + self.idle);
    }

    /// Before a write: the error once due bytes are late. (No timer of its own: a write that
    /// stays pending meets the idle bound first or is polled again.)
    fn late(&self) -> Option<io::Error> {
        self.due
            .overdue()
            .then(|| io::Error::new(io::ErrorKind::TimedOut, "a reply's bytes not taken in time"))
    }

    /// After a pending poll: the error once the deadline has passed (its waker is registered,
    /// so the connection is polled again when it does).
    fn check(&mut self, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.deadline.as_mut().poll(cx) {
            Poll::Ready(()) => Poll::Ready(Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "no progress within the idle timeout",
            ))),
            Poll::Pending => Poll::Pending,
        }
    }
}

impl<S: AsyncRead + Unpin> AsyncRead for Timed<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                if buf.filled().len() > before {
                    self.progressed();
                }
                Poll::Ready(r)
            }
            Poll::Pending => self.check(cx),
        }
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Timed<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        if let Some(e) = self.late() {
            return Poll::Ready(Err(e));
        }
        match Pin::new(&mut self.inner).poll_write(cx, buf) {
            Poll::Ready(r) => {
                if let Ok(n @ 1..) = r {
                    self.progressed();
                    self.due.wrote(n);
                }
                Poll::Ready(r)
            }
            Poll::Pending => self.check(cx).map(|r| r.map(|()| 0)),
        }
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        if let Some(e) = self.late() {
            return Poll::Ready(Err(e));
        }
        match Pin::new(&mut self.inner).poll_write_vectored(cx, bufs) {
            Poll::Ready(r) => {
                if let Ok(n @ 1..) = r {
                    self.progressed();
                    self.due.wrote(n);
                }
                Poll::Ready(r)
            }
            Poll::Pending => self.check(cx).map(|r| r.map(|()| 0)),
        }
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match Pin::new(&mut self.inner).poll_flush(cx) {
            Poll::Ready(r) => Poll::Ready(r),
            Poll::Pending => self.check(cx),
        }
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match Pin::new(&mut self.inner).poll_shutdown(cx) {
            Poll::Ready(r) => Poll::Ready(r),
            Poll::Pending => self.check(cx),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncWriteExt;

    /// A reply's due bytes: counted off as written (its head too), then no bound; late, the
    /// next write fails and hyper closes the connection. (The instant is tokio's: a due
    /// already passed stands for one a slow reader let pass.)
    #[tokio::test(flavor = "current_thread")]
    async fn due_bytes_written_in_time_clear_and_late_ones_fail_the_write() {
        let (a, _b) = tokio::io::duplex(1024);
        let due = Due::default();
        let mut s = Timed::new(a, Duration::from_secs(3600), due.clone());
        due.set(Instant::now() + Duration::from_secs(3600), 5);
        s.write_all(b"abc").await.unwrap();
        assert!(due.0.lock().unwrap().is_some_and(|(_, left)| left == 2));
        s.write_all(b"de").await.unwrap();
        assert!(due.0.lock().unwrap().is_none(), "all written: no bound left");
        s.write_all(b"after").await.unwrap();
        // Due now, and not written yet.
        due.set(Instant::now(), 5);
        let e = s.write_all(b"fgh").await.unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::TimedOut, "{e}");
    }
}
