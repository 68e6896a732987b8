//! A latest-value handoff between one writer thread and one reader: the writer
//! never waits (it overwrites), the reader always gets the newest value and
//! knows how many it missed. Used between the pose stage and the PLC writer so
//! a slow or dead PLC link can never stall the pipeline.

use crossbeam::atomic::AtomicCell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

pub struct Latest<T: Copy> {
    value: AtomicCell<T>,
    /// Number of values published so far; 0 = nothing yet.
    version: AtomicU64,
    wake: tokio::sync::Notify,
}

impl<T: Copy + Default> Default for Latest<T> {
    fn default() -> Self {
        Self::new(T::default())
    }
}

impl<T: Copy> Latest<T> {
    pub fn new(initial: T) -> Self {
        Latest { value: AtomicCell::new(initial), version: AtomicU64::new(0), wake: tokio::sync::Notify::new() }
    }

    /// Publish a new value. Never blocks, never allocates.
    pub fn publish(&self, v: T) {
        self.value.store(v);
        self.version.fetch_add(1, Ordering::Release);
        self.wake.notify_one();
    }

    /// How many values have been published.
    pub fn version(&self) -> u64 {
        self.version.load(Ordering::Acquire)
    }

    /// The newest value if it is newer than `seen` (a version returned
    /// earlier, 0 at first), with its version.
    pub fn newer_than(&self, seen: u64) -> Option<(u64, T)> {
        let v = self.version.load(Ordering::Acquire);
        if v == seen {
            return None;
        }
        Some((v, self.value.load()))
    }

    /// Async wait (for the tokio-based PLC writer) until a value newer than
    /// `seen` is published or `timeout` passes.
    pub async fn wait_newer(&self, seen: u64, timeout: Duration) -> Option<(u64, T)> {
        if let Some(x) = self.newer_than(seen) {
            return Some(x);
        }
        let notified = self.wake.notified();
        if let Some(x) = self.newer_than(seen) {
            return Some(x);
        }
        let _ = tokio::time::timeout(timeout, notified).await;
        self.newer_than(seen)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn reader_sees_newest_and_skips() {
        let l = Latest::new(0u32);
        assert!(l.newer_than(0).is_none());
        l.publish(1);
        l.publish(2);
        let (v, x) = l.newer_than(0).unwrap();
        assert_eq!((v, x), (2, 2));
        assert!(l.newer_than(v).is_none());
    }

    #[test]
    fn async_reader_wakes_on_publish_from_another_thread() {
        let l = Arc::new(Latest::new(0u64));
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build().unwrap();
        let l2 = l.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            l2.publish(42);
        });
        let got = rt.block_on(l.wait_newer(0, Duration::from_secs(5)));
        t.join().unwrap();
        assert_eq!(got, Some((1, 42)));
    }
}
