//! A latest-value slot for values too large to copy atomically (an image,
//! a set of points): three pre-allocated buffers, one the writer fills, one
//! the reader holds, and one between them, exchanged by one atomic swap.
//!
//! The writer (a real-time stage) never waits and never allocates: it fills
//! its own buffer in place and swaps it for the middle one. The reader gets
//! the newest value written, or nothing when nothing new came; readers take
//! turns through a mutex of their own, which the writer never touches.

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::Mutex;

/// Set in `middle` when the buffer there holds a value the reader has not taken.
const NEW: u8 = 0b100;
const INDEX: u8 = 0b011;

pub struct TripleBuffer<T> {
    bufs: [UnsafeCell<T>; 3],
    /// The middle buffer's index, with `NEW` when it was written since the last take.
    middle: AtomicU8,
    /// The writer's own buffer (only the writer changes it).
    writer: AtomicU8,
    /// The reader's own buffer, guarded: one reader at a time.
    reader: Mutex<u8>,
    /// Values written so far.
    written: AtomicU64,
}

// SAFETY: each buffer is touched by one side at a time: the writer's (index
// in `writer`) only by the single writer, the reader's (index behind the
// mutex) only by the reader holding it; the middle one by nobody until a
// swap hands it over, with AcqRel ordering on both sides.
unsafe impl<T: Send> Sync for TripleBuffer<T> {}

impl<T> TripleBuffer<T> {
    /// The three buffers, made by `make` now (allocate here, never later).
    pub fn new(mut make: impl FnMut() -> T) -> Self {
        TripleBuffer {
            bufs: [UnsafeCell::new(make()), UnsafeCell::new(make()), UnsafeCell::new(make())],
            middle: AtomicU8::new(1),
            writer: AtomicU8::new(0),
            reader: Mutex::new(2),
            written: AtomicU64::new(0),
        }
    }

    /// Writer side (one writer only): fill the writer's buffer in place with
    /// `fill`; when it returns true, publish it. Never blocks.
    pub fn write(&self, fill: impl FnOnce(&mut T) -> bool) {
        let i = self.writer.load(Ordering::Relaxed);
        // SAFETY: the writer's buffer belongs to the (single) writer.
        let buf = unsafe { &mut *self.bufs[i as usize].get() };
        if !fill(buf) {
            return;
        }
        let old_middle = self.middle.swap(i | NEW, Ordering::AcqRel);
        self.writer.store(old_middle & INDEX, Ordering::Relaxed);
        self.written.fetch_add(1, Ordering::Release);
    }

    /// Values published so far.
    pub fn written(&self) -> u64 {
        self.written.load(Ordering::Acquire)
    }

    /// Reader side: the newest value if one was published since the last
    /// read (`f` sees it, in the reader's own buffer), else None.
    pub fn read_new<R>(&self, f: impl FnOnce(&T) -> R) -> Option<R> {
        let mut mine = self.reader.lock().unwrap_or_else(|e| e.into_inner());
        if self.middle.load(Ordering::Acquire) & NEW == 0 {
            return None;
        }
        let old_middle = self.middle.swap(*mine, Ordering::AcqRel);
        *mine = old_middle & INDEX;
        // SAFETY: the reader's buffer belongs to whoever holds the mutex.
        Some(f(unsafe { &*self.bufs[*mine as usize].get() }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn the_reader_gets_the_newest_value_once() {
        let t = TripleBuffer::new(|| 0u64);
        assert_eq!(t.read_new(|v| *v), None);
        t.write(|v| {
            *v = 1;
            true
        });
        t.write(|v| {
            *v = 2;
            true
        });
        t.write(|_| false); // not published
        assert_eq!(t.read_new(|v| *v), Some(2));
        assert_eq!(t.read_new(|v| *v), None);
        assert_eq!(t.written(), 2);
    }

    #[test]
    fn a_value_is_never_torn_between_threads() {
        // Every value is a run of one number; a torn read would mix two.
        let t = Arc::new(TripleBuffer::new(|| vec![0u32; 4096]));
        let w = t.clone();
        let writer = std::thread::spawn(move || {
            for n in 1..=20_000u32 {
                w.write(|v| {
                    v.iter_mut().for_each(|x| *x = n);
                    true
                });
            }
        });
        let mut last = 0;
        let mut reads = 0;
        while !writer.is_finished() || reads == 0 {
            if let Some((first, whole)) = t.read_new(|v| (v[0], v.iter().all(|x| *x == v[0]))) {
                assert!(whole, "a torn value");
                assert!(first > last, "values come newest-first, never older: {first} after {last}");
                last = first;
                reads += 1;
            }
        }
        writer.join().unwrap();
    }
}
