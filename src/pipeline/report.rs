//! The latency report of a running appliance (`tiltcam run/demo --report
//! DIR`): the report thread's start with the collectors of the stages that
//! run, and the end-of-run report with the run's final figures.

use crate::telemetry::interval::{IntervalCollector, StageInterval};
use crate::telemetry::report::ReportError;
use crate::telemetry::report::{self, LiveReport, ReportJson, ReportPlan, RunHistograms, Snapshot};
use crate::telemetry::summary::Summary;
use hdrhistogram::Histogram;
use std::path::Path;

/// Start the periodic reports of `tiltcam run/demo --report DIR` for a
/// pipeline whose stages have started: the directory is created now, a
/// report is written every `plan.every` (from the interval histograms the
/// collectors receive: `RunIntervals::take_stage_collectors` and
/// `take_e2e_collector`), and
/// [`finish_live_report`] writes the last one at exit. `snapshot()` says
/// what a report holds besides the histograms (source, the frame
/// accounting of the moment, real-time grants); it runs on the report thread.
pub fn start_live_report(
    plan: &ReportPlan,
    stages: Vec<(crate::messages::StageId, IntervalCollector<StageInterval>)>,
    e2e: Option<IntervalCollector<Histogram<u64>>>,
    snapshot: impl Fn() -> Snapshot + Send + 'static,
) -> Result<LiveReport, ReportError> {
    let mut reporter = report::Reporter::create(
        &plan.dir,
        std::time::SystemTime::now(),
        crate::rt::clock::monotonic_ns(),
        plan.every,
    )?;
    reporter.add_collectors(stages, e2e);
    LiveReport::start(reporter, snapshot)
}

fn written(dir: &Path) {
    eprintln!(
        "latency report written to {} ({}, {}, {}, {})",
        dir.display(),
        report::TEXT_FILE,
        report::JSON_FILE,
        crate::telemetry::hlog::HLOG_FILE,
        report::PLOT_FILE
    );
}

/// The end-of-run report after periodic ones ([`start_live_report`]): the
/// interval log goes on, the other files get the run's final figures.
pub fn finish_live_report(
    live: LiveReport,
    snap: &Snapshot,
    histograms: &RunHistograms,
) -> Result<ReportJson, ReportError> {
    let dir = live.dir().to_path_buf();
    let r = live.finish(snap, histograms)?;
    written(&dir);
    Ok(r)
}

/// The end-of-run report of a run without periodic reports: one interval
/// per tag covering the whole run.
pub fn write_run_report(dir: &Path, s: &Summary) -> Result<(), ReportError> {
    let h: &RunHistograms = &s.histograms;
    report::write_final(dir, &s.snapshot(), h, s.seconds)?;
    written(dir);
    Ok(())
}
