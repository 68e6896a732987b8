//! Ending the appliance's parts, each within its time
//! (`ThreadEntry::end_within`): a part is ended by its own stop call (it
//! sets its stop flag and joins its thread), run on a short-lived thread of
//! its own while this one waits at most that long. A part that does not end
//! in time, or that panics while ending, is named in the run's error; a hung
//! one is left to the process's exit.

use super::error::PipelineError;
use super::table::ThreadEntry;
use crossbeam::channel::RecvTimeoutError;
use std::sync::{Arc, Mutex};

#[derive(Default)]
pub(super) struct Shutdown {
    /// Parts that did not end, or failed while ending.
    problems: Vec<String>,
}

impl Shutdown {
    /// End a part: run `end` and wait for its result at most `row.end_within`.
    pub(super) fn within<T, F>(&mut self, row: &ThreadEntry, end: F) -> Option<T>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        let (tx, rx) = crossbeam::channel::bounded(1);
        let job = Arc::new(Mutex::new(Some(end)));
        let theirs = job.clone();
        let spawned = std::thread::Builder::new().name(format!("end-{}", row.name)).spawn(move || {
            if let Some(end) = theirs.lock().unwrap_or_else(|e| e.into_inner()).take() {
                let _ = tx.send(end());
            }
        });
        if let Err(e) = spawned {
            // No thread to wait on (out of memory or threads): end it here, unbounded.
            tracing::warn!("ending {} on this thread (no thread to bound it: {e})", row.name);
            let end = job.lock().unwrap_or_else(|e| e.into_inner()).take();
            return end.map(|end| end());
        }
        match rx.recv_timeout(row.end_within) {
            Ok(v) => Some(v),
            Err(RecvTimeoutError::Timeout) => {
                self.problems.push(format!("{} did not end within {:.1} s", row.name, row.end_within.as_secs_f64()));
                None
            }
            Err(RecvTimeoutError::Disconnected) => {
                self.problems.push(format!("{} panicked while ending", row.name));
                None
            }
        }
    }

    /// Note a part that ended with an error.
    pub(super) fn failed(&mut self, what: String) {
        self.problems.push(what);
    }

    /// Ok when every part ended in time and cleanly; else the error names each that did not.
    pub(super) fn finish(self) -> Result<(), PipelineError> {
        if self.problems.is_empty() {
            return Ok(());
        }
        Err(PipelineError::Unclean { problems: self.problems })
    }
}

#[cfg(test)]
mod tests {
    use super::super::table::Part;
    use super::*;
    use std::time::Duration;

    fn row(within_ms: u64) -> ThreadEntry {
        ThreadEntry {
            part: Part::Server,
            name: "plc-serve",
            thread: Default::default(),
            end_within: Duration::from_millis(within_ms),
        }
    }

    #[test]
    fn a_part_that_ends_in_time_gives_its_result() {
        let mut s = Shutdown::default();
        assert_eq!(s.within(&row(1000), || 42), Some(42));
        assert!(s.finish().is_ok());
    }

    #[test]
    fn a_part_that_hangs_or_panics_is_named() {
        let mut s = Shutdown::default();
        let (_hold, hang) = crossbeam::channel::bounded::<()>(0);
        assert_eq!(s.within(&row(100), move || hang.recv().is_ok()), None);
        // A panic is told at once, however long the part may take (the
        // panic's backtrace alone can take seconds on a loaded host).
        assert_eq!(s.within(&row(60_000), || -> u32 { panic!("stuck") }), None);
        let e = s.finish().unwrap_err().to_string();
        assert!(e.contains("plc-serve did not end within 0.1 s"), "{e}");
        assert!(e.contains("plc-serve panicked while ending"), "{e}");
    }
}
