//! The server's open connections: each counts itself in and out, ends itself
//! when its peer stays silent past the idle timeout, and can be told to end
//! when a new connection needs its slot (the one idle longest goes).

use crate::rt::clock::monotonic_ns;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::Duration;

/// One open connection, as the registry sees it.
#[derive(Default)]
struct Slot {
    /// Monotonic ns of its last request (or of its connect).
    last_active_ns: AtomicU64,
    /// Told to end (its slot went to a new connection).
    evicted: AtomicBool,
    /// Woken when evicted: its task may be waiting for the peer to send.
    waker: Mutex<Option<Waker>>,
}

/// Every open connection.
#[derive(Default)]
pub(super) struct Slots {
    open: Mutex<Vec<Arc<Slot>>>,
    evicted: AtomicU64,
}

impl Slots {
    /// Connections open and not told to end.
    pub(super) fn open(&self) -> usize {
        let open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        open.iter().filter(|s| !s.evicted.load(Ordering::Acquire)).count()
    }

    /// End the connection idle longest, to make room for one from `peer`.
    pub(super) fn evict_longest_idle(&self, peer: &SocketAddr) {
        let open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        let victim = open
            .iter()
            .filter(|s| !s.evicted.load(Ordering::Acquire))
            .min_by_key(|s| s.last_active_ns.load(Ordering::Acquire));
        if let Some(v) = victim {
            let idle_ms = monotonic_ns().saturating_sub(v.last_active_ns.load(Ordering::Acquire)) / 1_000_000;
            v.evicted.store(true, Ordering::Release);
            if let Some(w) = v.waker.lock().unwrap_or_else(|e| e.into_inner()).take() {
                w.wake();
            }
            self.evicted.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(%peer, "modbus connection limit: closing the connection idle longest ({idle_ms} ms) for a new one");
        }
    }

    pub(super) fn evicted(&self) -> u64 {
        self.evicted.load(Ordering::Relaxed)
    }

    fn add(&self) -> Arc<Slot> {
        let slot = Arc::new(Slot::default());
        slot.last_active_ns.store(monotonic_ns(), Ordering::Release);
        self.open.lock().unwrap_or_else(|e| e.into_inner()).push(slot.clone());
        slot
    }

    fn remove(&self, slot: &Arc<Slot>) {
        self.open.lock().unwrap_or_else(|e| e.into_inner()).retain(|s| !Arc::ptr_eq(s, slot));
    }
}

/// A served TCP stream that counts itself out of the active connections when
/// it ends, ends itself when the peer stays silent past the idle timeout, and
/// when it is evicted.
pub(super) struct GuardedStream {
    inner: tokio::net::TcpStream,
    active: Arc<AtomicU64>,
    slots: Arc<Slots>,
    slot: Arc<Slot>,
    idle: Option<(Duration, Pin<Box<tokio::time::Sleep>>)>,
}

impl GuardedStream {
    pub(super) fn new(
        inner: tokio::net::TcpStream,
        slots: &Arc<Slots>,
        active: &Arc<AtomicU64>,
        idle_timeout: Option<Duration>,
    ) -> Self {
        active.fetch_add(1, Ordering::AcqRel);
        GuardedStream {
            inner,
            active: active.clone(),
            slots: slots.clone(),
            slot: slots.add(),
            idle: idle_timeout.map(|d| (d, Box::pin(tokio::time::sleep(d)))),
        }
    }
}

impl Drop for GuardedStream {
    fn drop(&mut self) {
        self.slots.remove(&self.slot);
        self.active.fetch_sub(1, Ordering::AcqRel);
    }
}

impl tokio::io::AsyncRead for GuardedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        if self.slot.evicted.load(Ordering::Acquire) {
            return Poll::Ready(Err(io::Error::new(
                io::ErrorKind::ConnectionAborted,
                "closed for a new connection: the longest idle at the connection limit",
            )));
        }
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                if buf.filled().len() > before {
                    self.slot.last_active_ns.store(monotonic_ns(), Ordering::Release);
                    if let Some((d, sleep)) = self.idle.as_mut() {
                        let d = *d;
                        sleep.as_mut().reset(tokio::time::Instant::now() + d);
                    }
                }
                Poll::Ready(r)
            }
            Poll::Pending => {
                *self.slot.waker.lock().unwrap_or_else(|e| e.into_inner()) = Some(cx.waker().clone());
                // Evicted between the check above and the waker being stored: end now.
                if self.slot.evicted.load(Ordering::Acquire) {
                    return Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::ConnectionAborted,
                        "closed for a new connection",
                    )));
                }
                let expired = match self.idle.as_mut() {
                    Some((_, sleep)) => std::future::Future::poll(sleep.as_mut(), cx).is_ready(),
                    None => false,
                };
                if expired {
                    Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "modbus client idle past the timeout")))
                } else {
                    Poll::Pending
                }
            }
        }
    }
}

impl tokio::io::AsyncWrite for GuardedStream {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}
