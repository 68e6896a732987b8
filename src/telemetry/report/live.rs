//! `--report DIR` while a run goes on: the plan (where, how often) and the
//! report thread that writes the periodic reports and, at the end, the
//! end-of-run one.

use super::ReportError;
use super::{ReportJson, Reporter, RunHistograms, Snapshot};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// `--report DIR` while a run goes on: where, and how often.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportPlan {
    pub dir: PathBuf,
    /// Period of the periodic reports (None or zero: only the one at exit).
    pub every: Option<Duration>,
}

/// The default period of `--report`'s periodic reports.
pub const DEFAULT_REPORT_EVERY: Duration = Duration::from_secs(10);

/// The periodic reports of a running pipeline, written by a thread of
/// their own (ordinary priority, unpinned: file I/O and rendering never run
/// on a stage thread): every `every` it asks the stages for their interval
/// histograms (they hand them over at their next frame, without waiting or
/// allocating), appends them to `report.hlog` and rewrites the other files
/// from everything logged so far, with the frame accounting of that moment.
/// [`LiveReport::finish`] stops it and writes the end-of-run report.
pub struct LiveReport {
    dir: PathBuf,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<Reporter>,
}

impl LiveReport {
    /// Create the report directory and start the thread. `reporter` has its
    /// collectors added; `snapshot()` gives what a report says besides the
    /// histograms (called on the report thread at each tick).
    pub fn start(
        reporter: Reporter,
        snapshot: impl Fn() -> Snapshot + Send + 'static,
    ) -> Result<LiveReport, ReportError> {
        use std::sync::atomic::Ordering;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (s2, dir) = (stop.clone(), reporter.dir().to_path_buf());
        let thread = std::thread::Builder::new()
            .name("report".into())
            .spawn(move || {
                let mut reporter = reporter;
                let mut warned = false;
                while !s2.load(Ordering::Acquire) {
                    let now = crate::rt::clock::monotonic_ns();
                    if reporter.due(now) {
                        // A report that cannot be written (disk full) must not stop the appliance: say so once, try again next time.
                        if let Err(e) = reporter.tick(now, &snapshot()) {
                            if !warned {
                                tracing::warn!(
                                    "periodic latency report in {}: {}",
                                    reporter.dir().display(),
                                    crate::rt::error_chain::chain(&e)
                                );
                                warned = true;
                            }
                        }
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
                reporter
            })
            .map_err(ReportError::Thread)?;
        Ok(LiveReport { dir, stop, thread })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Stop the thread (after the tick it may be writing) and write the
    /// end-of-run report from the run's cumulative histograms.
    pub fn finish(self, snap: &Snapshot, fin: &RunHistograms) -> Result<ReportJson, ReportError> {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        let reporter = self.thread.join().map_err(|_| ReportError::Panicked)?;
        reporter.finish(crate::rt::clock::monotonic_ns(), snap, fin)
    }
}
