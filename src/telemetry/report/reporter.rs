//! The [`Reporter`]: appends the intervals the stages hand over to the
//! interval log and rewrites the other files from their sum (periodic
//! reports), and at the end of a run logs what the cumulative histograms
//! hold beyond them, so the log always adds up to the final figures.

use super::error::{io, ReportError};
use super::files::write_files;
use super::{
    report_json, stage_rank, ReportJson, RunHistograms, Snapshot, StageHistograms, CPU_PREFIX, E2E_TAG, JSON_FILE,
    PLOT_FILE, TEXT_FILE, WAIT_SUFFIX,
};
use crate::messages::StageId;
use crate::telemetry::hlog::{self, HLOG_FILE};
use crate::telemetry::interval::{IntervalCollector, StageInterval};

type Result<T, E = ReportError> = std::result::Result<T, E>;
use hdrhistogram::{AdditionError, Histogram, SubtractionError};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

/// Why the interval log cannot be made to add up to a run's histograms.
#[derive(Debug, thiserror::Error)]
pub enum IntervalSumError {
    /// An interval handed over does not fit the sum of those logged before it.
    #[error("{tag}: an interval handed over does not fit the histogram of those logged before it")]
    Add {
        /// The series' tag in the interval log (`orb`, `orb.wait`, `e2e`).
        tag: String,
        #[source]
        source: AdditionError,
    },
    /// The final histogram lacks values that the intervals held.
    #[error("{tag}: the intervals handed over hold values the final histogram does not: whoever records {tag} must record every value into both")]
    NotInFinal {
        tag: String,
        #[source]
        source: SubtractionError,
    },
}

struct StageSeries {
    name: String,
    collector: Option<IntervalCollector<StageInterval>>,
    /// Everything already written to the interval log.
    logged: StageInterval,
    logged_until_ns: u64,
}

/// Writes a report directory every `every` and at the end of a run.
///
/// Periodic reports come from the interval histograms the stages hand over
/// ([`Reporter::add_stage`], [`Reporter::set_e2e`]); each tick appends one
/// interval per tag to the log and rewrites the other files from the sum so
/// far. The final report comes from the run's cumulative histograms; what
/// they hold beyond the logged intervals becomes the log's last interval, so
/// the log always adds up to the final figures — also when no stage hands
/// over intervals (then the log has one interval per tag: the whole run).
pub struct Reporter {
    dir: PathBuf,
    start_wall: SystemTime,
    start_ns: u64,
    every_ns: Option<u64>,
    next_due_ns: u64,
    stages: Vec<StageSeries>,
    e2e: Option<IntervalCollector<Histogram<u64>>>,
    e2e_logged: Histogram<u64>,
    e2e_logged_until_ns: u64,
    ticks: u64,
    /// The interval log's header, for each file it rotates into.
    head: String,
}

/// How long a tick waits for the stages to hand their intervals over (a
/// stage polls once per frame, and every 20 ms when idle).
const HANDOVER_WAIT: Duration = Duration::from_millis(100);

impl Reporter {
    /// Create (or empty) `dir` and start the interval log. `start_ns`: the
    /// run's start on the monotonic clock, `start_wall` the same instant on the
    /// wall clock; `every`: period of the periodic reports (None: only at exit).
    pub fn create(
        dir: &Path,
        start_wall: SystemTime,
        start_ns: u64,
        every: Option<Duration>,
    ) -> Result<Reporter, ReportError> {
        std::fs::create_dir_all(dir).map_err(io("create the report directory", dir))?;
        for f in [JSON_FILE, TEXT_FILE, PLOT_FILE] {
            let _ = std::fs::remove_file(dir.join(f));
        }
        let head = hlog::header(start_wall, &[&format!("tiltcam {} latency report: one tag per stage (service time), STAGE.wait (queue wait), e2e (capture -> PLC ack); values in microseconds", env!("CARGO_PKG_VERSION"))]);
        let log = dir.join(HLOG_FILE);
        std::fs::write(&log, &head).map_err(io("write", &log))?;
        super::rotation::remove_rotated(dir);
        let every_ns = every.filter(|d| !d.is_zero()).map(|d| d.as_nanos() as u64);
        Ok(Reporter {
            dir: dir.to_path_buf(),
            start_wall,
            start_ns,
            every_ns,
            next_due_ns: start_ns + every_ns.unwrap_or(0),
            stages: Vec::new(),
            e2e: None,
            e2e_logged: crate::telemetry::new_histogram(),
            e2e_logged_until_ns: start_ns,
            ticks: 0,
            head,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// A stage whose intervals this reporter collects (`None`: a stage known
    /// only from its final histograms).
    pub fn add_stage(&mut self, name: &str, collector: Option<IntervalCollector<StageInterval>>) {
        self.stages.push(StageSeries {
            name: name.to_string(),
            collector,
            logged: StageInterval::new(),
            logged_until_ns: self.start_ns,
        });
    }

    /// The end-to-end intervals (the PLC writer's side).
    pub fn set_e2e(&mut self, collector: IntervalCollector<Histogram<u64>>) {
        self.e2e = Some(collector);
    }

    /// What `RunIntervals::take_stage_collectors` / `take_e2e_collector`
    /// handed out: each stage by its pipeline name, and end to end.
    pub fn add_collectors(
        &mut self,
        stages: Vec<(StageId, IntervalCollector<StageInterval>)>,
        e2e: Option<IntervalCollector<Histogram<u64>>>,
    ) {
        for (stage, c) in stages {
            self.add_stage(stage.name(), Some(c));
        }
        if let Some(c) = e2e {
            self.set_e2e(c);
        }
    }

    /// Periodic reports written so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Is a periodic report due?
    pub fn due(&self, now_ns: u64) -> bool {
        self.every_ns.is_some() && now_ns >= self.next_due_ns
    }

    /// Write a periodic report if one is due.
    pub fn tick_if_due(&mut self, now_ns: u64, snap: &Snapshot) -> Result<bool> {
        if !self.due(now_ns) {
            return Ok(false);
        }
        self.tick(now_ns, snap)?;
        Ok(true)
    }

    fn offset(&self, ns: u64) -> Duration {
        Duration::from_nanos(ns.saturating_sub(self.start_ns))
    }

    fn append(&self, bytes: &[u8]) -> Result<()> {
        use super::rotation::{rotate_if_full, HLOG_KEEP, HLOG_MAX_BYTES};
        rotate_if_full(&self.dir, bytes.len(), &self.head, HLOG_MAX_BYTES, HLOG_KEEP)?;
        let p = self.dir.join(HLOG_FILE);
        let mut f = std::fs::OpenOptions::new().append(true).open(&p).map_err(io("append to", &p))?;
        f.write_all(bytes).map_err(io("append to", &p))?;
        Ok(())
    }

    /// Collect the intervals the stages handed over into the log.
    fn collect(&mut self, out: &mut Vec<u8>, wait: bool) -> Result<()> {
        if wait {
            for s in &self.stages {
                if let Some(c) = &s.collector {
                    c.request();
                }
            }
            if let Some(c) = &self.e2e {
                c.request();
            }
            let t0 = std::time::Instant::now();
            let all_ready = |r: &Reporter| {
                r.stages.iter().all(|s| s.collector.as_ref().is_none_or(|c| c.is_ready()))
                    && r.e2e.as_ref().is_none_or(|c| c.is_ready())
            };
            while !all_ready(self) && t0.elapsed() < HANDOVER_WAIT {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        let start_ns = self.start_ns;
        for s in &mut self.stages {
            let Some(c) = &s.collector else { continue };
            let logged = &mut s.logged;
            let name = &s.name;
            let r = c.take(|d, t0, t1| -> Result<u64> {
                // An interval begun before the reporter (the pipeline starts first) is logged from the report's start.
                let t0 = t0.max(start_ns);
                let (a, len) = (Duration::from_nanos(t0 - start_ns), Duration::from_nanos(t1.saturating_sub(t0)));
                if !d.service_us.is_empty() {
                    hlog::append_interval(out, name, &d.service_us, a, len)?;
                }
                if !d.wait_us.is_empty() {
                    hlog::append_interval(out, &format!("{name}{WAIT_SUFFIX}"), &d.wait_us, a, len)?;
                }
                logged
                    .service_us
                    .add(&d.service_us)
                    .map_err(|source| IntervalSumError::Add { tag: name.clone(), source })?;
                logged
                    .wait_us
                    .add(&d.wait_us)
                    .map_err(|source| IntervalSumError::Add { tag: format!("{name}{WAIT_SUFFIX}"), source })?;
                logged.frames += d.frames;
                Ok(t1)
            });
            if let Some(r) = r {
                s.logged_until_ns = r?;
            }
        }
        if let Some(c) = &self.e2e {
            let logged = &mut self.e2e_logged;
            let r = c.take(|d, t0, t1| -> Result<u64> {
                if !d.is_empty() {
                    let t0 = t0.max(start_ns);
                    hlog::append_interval(
                        out,
                        E2E_TAG,
                        d,
                        Duration::from_nanos(t0 - start_ns),
                        Duration::from_nanos(t1.saturating_sub(t0)),
                    )?;
                }
                logged.add(d).map_err(|source| IntervalSumError::Add { tag: E2E_TAG.to_string(), source })?;
                Ok(t1)
            });
            if let Some(r) = r {
                self.e2e_logged_until_ns = r?;
            }
        }
        Ok(())
    }

    /// The sum of the logged intervals.
    fn logged(&self) -> RunHistograms {
        let mut h = RunHistograms::default();
        for s in &self.stages {
            h.stages.push(StageHistograms {
                name: s.name.clone(),
                service_us: s.logged.service_us.clone(),
                wait_us: s.logged.wait_us.clone(),
            });
        }
        h.stages.sort_by_key(|s| stage_rank(&s.name));
        h.e2e_us = self.e2e.as_ref().map(|_| self.e2e_logged.clone());
        h
    }

    /// Write a periodic report now: ask every stage for its interval, log
    /// what arrived, rewrite the files from the sum so far.
    pub fn tick(&mut self, now_ns: u64, snap: &Snapshot) -> Result<()> {
        let mut out = Vec::new();
        self.collect(&mut out, true)?;
        self.append(&out)?;
        let h = self.logged();
        let meta = report_json(snap, &h, false, self.offset(now_ns).as_secs_f64(), self.start_wall);
        write_files(&self.dir, &meta, &h)?;
        self.ticks += 1;
        if let Some(e) = self.every_ns {
            while self.next_due_ns <= now_ns {
                self.next_due_ns += e;
            }
        }
        Ok(())
    }

    /// The end-of-run report from the run's cumulative histograms (they must
    /// contain everything the intervals held: a stage records into both).
    pub fn finish(mut self, now_ns: u64, snap: &Snapshot, fin: &RunHistograms) -> Result<ReportJson> {
        let mut out = Vec::new();
        self.collect(&mut out, false)?;
        for st in &fin.stages {
            let i = match self.stages.iter().position(|s| s.name == st.name) {
                Some(i) => i,
                None => {
                    self.add_stage(&st.name, None);
                    self.stages.len() - 1
                }
            };
            let s = &self.stages[i];
            let (a, len) =
                (self.offset(s.logged_until_ns), Duration::from_nanos(now_ns.saturating_sub(s.logged_until_ns)));
            for (tag, total, logged) in [
                (st.name.clone(), &st.service_us, &s.logged.service_us),
                (format!("{}{WAIT_SUFFIX}", st.name), &st.wait_us, &s.logged.wait_us),
            ] {
                let mut rest = total.clone();
                rest.subtract(logged).map_err(|source| IntervalSumError::NotInFinal { tag: tag.clone(), source })?;
                if !rest.is_empty() {
                    hlog::append_interval(&mut out, &tag, &rest, a, len)?;
                }
            }
        }
        if let Some(total) = fin.e2e_us.as_ref() {
            let mut rest = total.clone();
            rest.subtract(&self.e2e_logged)
                .map_err(|source| IntervalSumError::NotInFinal { tag: E2E_TAG.to_string(), source })?;
            if !rest.is_empty() {
                let a = self.offset(self.e2e_logged_until_ns);
                hlog::append_interval(
                    &mut out,
                    E2E_TAG,
                    &rest,
                    a,
                    Duration::from_nanos(now_ns.saturating_sub(self.e2e_logged_until_ns)),
                )?;
            }
        }
        // CPU per frame goes into the log once, over the whole run (only the final report has it).
        for (kind, h) in &fin.frame_cpu_us {
            hlog::append_interval(
                &mut out,
                &format!("{CPU_PREFIX}{kind}"),
                h,
                Duration::ZERO,
                Duration::from_nanos(now_ns.saturating_sub(self.start_ns)),
            )?;
        }
        self.append(&out)?;
        let meta = report_json(snap, fin, true, self.offset(now_ns).as_secs_f64(), self.start_wall);
        write_files(&self.dir, &meta, fin)?;
        Ok(meta)
    }
}

/// The end-of-run report of a run that handed over no intervals: one
/// interval per tag covering `seconds`, which ended now.
pub fn write_final(dir: &Path, snap: &Snapshot, fin: &RunHistograms, seconds: f64) -> Result<ReportJson> {
    let len = Duration::from_secs_f64(seconds.max(0.0));
    let now_wall = SystemTime::now();
    let start_wall = now_wall.checked_sub(len).unwrap_or(now_wall);
    let now_ns = crate::rt::clock::monotonic_ns();
    let start_ns = now_ns.saturating_sub(len.as_nanos() as u64);
    Reporter::create(dir, start_wall, start_ns, None)?.finish(now_ns, snap, fin)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telemetry::interval::stage_interval_pair;

    #[test]
    fn a_final_histogram_missing_logged_values_is_an_error_naming_the_series() {
        let dir = std::env::temp_dir().join(format!("tiltcam-report-sum-{}", std::process::id()));
        let start_ns = crate::rt::clock::monotonic_ns();
        let (mut recorder, collector) = stage_interval_pair(start_ns);
        // The stage hands over one interval holding a 500 µs service time...
        collector.request();
        recorder.record_service(500, start_ns + 1_000_000);
        let mut reporter = Reporter::create(&dir, SystemTime::now(), start_ns, None).unwrap();
        reporter.add_stage("orb", Some(collector));
        // ...that its final histogram does not hold.
        let fin = RunHistograms {
            stages: vec![StageHistograms {
                name: "orb".into(),
                service_us: crate::telemetry::new_histogram(),
                wait_us: crate::telemetry::new_histogram(),
            }],
            ..Default::default()
        };
        let err = reporter.finish(start_ns + 2_000_000, &Snapshot::default(), &fin).unwrap_err();
        match &err {
            ReportError::Sum(IntervalSumError::NotInFinal { tag, .. }) => assert_eq!(tag, "orb"),
            other => panic!("expected NotInFinal for orb, got {other:?}"),
        }
        let text = crate::rt::error_chain::chain(&err);
        assert!(text.contains("must record every value into both") && text.contains("The other histogram"), "{text}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
