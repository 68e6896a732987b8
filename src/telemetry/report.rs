//! Latency reports, the plant's acceptance material. A report directory holds:
//!
//! * `report.txt` — p50, p90, p99, p99.9, p99.99, max and count of every
//!   stage's service time and queue wait and of end to end (capture →
//!   registers acknowledged by the PLC), the frame accounting, best-effort;
//! * `report.json` — the same figures for machines (`frames`, `stages`,
//!   `queue_wait`, `e2e`, `best_effort`, `rt_grants`; see [`ReportJson`]);
//! * `report.hlog` — an HdrHistogram interval log, one tag per stage (see
//!   [`super::hlog`]), the histograms themselves;
//! * `report.svg` — latency by percentile, one line per stage and end to end.
//!
//! [`Reporter`] writes them every N seconds while a run goes on (from the
//! stages' interval histograms, [`super::interval`]) and at exit (from the
//! final, cumulative histograms). `tiltcam report DIR` re-renders the text
//! and the plot from `report.json` + `report.hlog` ([`rerender`]).
//!
//! This file holds report.json's shape and the histograms it is made from;
//! beside it in `report/`: the text (text.rs), the plot (plot.rs), the files
//! on disk (files.rs), the [`Reporter`] (reporter.rs) and the report thread
//! of a running pipeline (live.rs).

pub(crate) mod error;
mod files;
mod live;
mod plot;
mod reporter;
pub mod rotation;
mod text;

pub use error::ReportError;
pub use files::{load, load_json, rerender, write_files, LoadedReport, ReportJsonError};
pub use live::{LiveReport, ReportPlan, DEFAULT_REPORT_EVERY};
pub use plot::{fmt_us, render_svg};
pub use reporter::{write_final, IntervalSumError, Reporter};
pub use text::render_text;

use super::hlog::Hlog;
use super::Percentiles;
use crate::messages::StageId;
use crate::telemetry::FrameCounts;
use crate::telemetry::StageReport;
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::{SystemTime, UNIX_EPOCH};

pub const JSON_FILE: &str = "report.json";
pub const TEXT_FILE: &str = "report.txt";
pub const PLOT_FILE: &str = "report.svg";
/// The end-to-end series' tag in the interval log.
pub const E2E_TAG: &str = "e2e";
/// Queue-wait tags are `STAGE.wait`.
pub const WAIT_SUFFIX: &str = ".wait";
/// CPU per frame over all stages: tags `cpu.keyframe`, `cpu.tracked`.
pub const CPU_PREFIX: &str = "cpu.";
/// The frame kinds CPU per frame is reported for, by FRAME_KIND_*.
pub const FRAME_KIND_NAMES: [&str; 2] = ["keyframe", "tracked"];

/// One latency distribution in report.json, µs.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct LatencyJson {
    pub count: u64,
    pub p50_us: u64,
    pub p90_us: u64,
    pub p99_us: u64,
    pub p999_us: u64,
    pub p9999_us: u64,
    pub max_us: u64,
}

impl LatencyJson {
    pub fn of(h: &Histogram<u64>) -> Self {
        let p = Percentiles::of(h);
        LatencyJson {
            count: p.count,
            p50_us: p.p50,
            p90_us: p.p90,
            p99_us: p.p99,
            p999_us: p.p999,
            p9999_us: p.p9999,
            max_us: p.max,
        }
    }

    /// A figure by its report.json key (`p99_us`, …).
    pub fn get(&self, key: &str) -> Option<u64> {
        Some(match key {
            "count" => self.count,
            "p50_us" => self.p50_us,
            "p90_us" => self.p90_us,
            "p99_us" => self.p99_us,
            "p999_us" => self.p999_us,
            "p9999_us" => self.p9999_us,
            "max_us" => self.max_us,
            _ => return None,
        })
    }
}

/// Frame accounting in report.json: captured = measured + Σ dropped.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct FramesJson {
    pub captured: u64,
    pub measured: u64,
    /// By reason (stage drops and the pose stage's invalid verdicts).
    pub dropped: BTreeMap<String, u64>,
    pub dropped_total: u64,
    /// captured == measured + dropped_total.
    pub accounting_exact: bool,
}

impl From<&FrameCounts> for FramesJson {
    fn from(f: &FrameCounts) -> Self {
        FramesJson {
            captured: f.captured,
            measured: f.measured,
            dropped: f.dropped.clone(),
            dropped_total: f.dropped_total(),
            accounting_exact: f.balanced(),
        }
    }
}

/// report.json.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct ReportJson {
    /// Version of the tiltcam that wrote it.
    pub tiltcam: String,
    pub source: String,
    /// true: written at the end of the run; false: a periodic report of a run still going.
    pub complete: bool,
    /// Seconds since the start of the run.
    pub seconds: f64,
    /// Start of the run, seconds since the epoch (the interval log's StartTime).
    pub start_unix_s: f64,
    pub frames: FramesJson,
    /// Some real-time request (pinning, SCHED_FIFO, mlockall) was refused and the run went on.
    pub best_effort: bool,
    /// What each thread was granted, in words.
    pub rt_grants: BTreeMap<String, String>,
    /// Service time per stage (in → out).
    pub stages: BTreeMap<String, LatencyJson>,
    /// Queue wait in front of each stage (previous stage out → this stage in).
    pub queue_wait: BTreeMap<String, LatencyJson>,
    /// Capture → registers acknowledged by the PLC (count 0 without a PLC link).
    pub e2e: LatencyJson,
    /// Thread CPU time of each measured frame over every stage, µs, by frame
    /// kind (`keyframe`, `tracked`). In the end-of-run report only.
    #[serde(default)]
    pub cpu_per_frame: BTreeMap<String, LatencyJson>,
}

/// What a report says besides the histograms.
#[derive(Debug, Clone, Default)]
pub struct Snapshot {
    pub source: String,
    pub frames: FrameCounts,
    pub best_effort: bool,
    pub rt_grants: BTreeMap<String, String>,
}

/// One stage's histograms, µs.
#[derive(Debug, Clone)]
pub struct StageHistograms {
    pub name: String,
    pub service_us: Histogram<u64>,
    pub wait_us: Histogram<u64>,
}

/// A run's histograms, stages in pipeline order.
#[derive(Debug, Clone, Default)]
pub struct RunHistograms {
    pub stages: Vec<StageHistograms>,
    pub e2e_us: Option<Histogram<u64>>,
    /// CPU per measured frame over all stages (µs), by frame kind name.
    pub frame_cpu_us: BTreeMap<String, Histogram<u64>>,
}

/// Pipeline position of a stage name (unknown names after the known ones).
fn stage_rank(name: &str) -> (usize, String) {
    (StageId::from_name(name).map_or(StageId::ALL.len(), StageId::index), name.to_string())
}

impl RunHistograms {
    /// From the pipeline's final reports and the PLC writer's end-to-end histogram.
    pub fn from_stage_reports(reports: &[StageReport], e2e_us: Option<&Histogram<u64>>) -> Self {
        let mut stages: Vec<StageHistograms> = reports
            .iter()
            .map(|r| StageHistograms {
                name: r.stage.name().to_string(),
                service_us: r.service_us.clone(),
                wait_us: r.wait_us.clone(),
            })
            .collect();
        stages.sort_by_key(|s| stage_rank(&s.name));
        let mut frame_cpu_us = BTreeMap::new();
        for h in reports.iter().filter_map(|r| r.frame_cpu_us.as_ref()) {
            for (name, h) in FRAME_KIND_NAMES.iter().zip(h).filter(|(_, h)| !h.is_empty()) {
                frame_cpu_us.insert(name.to_string(), h.clone());
            }
        }
        RunHistograms { stages, e2e_us: e2e_us.cloned(), frame_cpu_us }
    }

    /// Every tag of an interval log added up: `STAGE` service, `STAGE.wait`, `e2e`.
    pub fn from_hlog(log: &Hlog) -> Result<Self, ReportError> {
        let mut out = RunHistograms::default();
        for (tag, h) in log.merged()? {
            if tag == E2E_TAG {
                out.e2e_us = Some(h);
                continue;
            }
            if let Some(kind) = tag.strip_prefix(CPU_PREFIX) {
                out.frame_cpu_us.insert(kind.to_string(), h);
                continue;
            }
            let (name, wait) = match tag.strip_suffix(WAIT_SUFFIX) {
                Some(n) => (n.to_string(), true),
                None => (tag.clone(), false),
            };
            let s = out.stage_mut(&name);
            if wait {
                s.wait_us = h;
            } else {
                s.service_us = h;
            }
        }
        out.stages.sort_by_key(|s| stage_rank(&s.name));
        Ok(out)
    }

    fn stage_mut(&mut self, name: &str) -> &mut StageHistograms {
        if let Some(i) = self.stages.iter().position(|s| s.name == name) {
            return &mut self.stages[i];
        }
        self.stages.push(StageHistograms {
            name: name.to_string(),
            service_us: crate::telemetry::new_histogram(),
            wait_us: crate::telemetry::new_histogram(),
        });
        self.stages.last_mut().unwrap()
    }
}

fn epoch_s(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// report.json's content for these histograms.
pub fn report_json(snap: &Snapshot, h: &RunHistograms, complete: bool, seconds: f64, start: SystemTime) -> ReportJson {
    ReportJson {
        tiltcam: env!("CARGO_PKG_VERSION").to_string(),
        source: snap.source.clone(),
        complete,
        seconds,
        start_unix_s: epoch_s(start),
        frames: FramesJson::from(&snap.frames),
        best_effort: snap.best_effort,
        rt_grants: snap.rt_grants.clone(),
        stages: h.stages.iter().map(|s| (s.name.clone(), LatencyJson::of(&s.service_us))).collect(),
        queue_wait: h
            .stages
            .iter()
            .filter(|s| !s.wait_us.is_empty())
            .map(|s| (s.name.clone(), LatencyJson::of(&s.wait_us)))
            .collect(),
        e2e: h.e2e_us.as_ref().map(LatencyJson::of).unwrap_or_default(),
        cpu_per_frame: h.frame_cpu_us.iter().map(|(k, h)| (k.clone(), LatencyJson::of(h))).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telemetry::histogram_of as hist;
    use crate::telemetry::hlog::HLOG_FILE;
    use std::path::PathBuf;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tiltcam-report-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn snapshot() -> Snapshot {
        let mut frames = FrameCounts { captured: 1000, measured: 990, ..Default::default() };
        frames.dropped.insert("stale".into(), 4);
        frames.dropped.insert("too_few_inliers".into(), 6);
        Snapshot {
            source: "unit test".into(),
            frames,
            best_effort: true,
            rt_grants: [("orb".to_string(), "pinned to core 1".to_string())].into(),
        }
    }

    fn run() -> RunHistograms {
        RunHistograms {
            stages: vec![
                StageHistograms {
                    name: "capture".into(),
                    service_us: hist((0..1000).map(|i| 50 + i % 10)),
                    wait_us: crate::telemetry::new_histogram(),
                },
                StageHistograms {
                    name: "orb".into(),
                    service_us: hist((0..1000).map(|i| 8000 + i)),
                    wait_us: hist((0..1000).map(|i| 5 + i % 3)),
                },
            ],
            e2e_us: Some(hist((0..990).map(|i| 13_000 + 3 * i))),
            frame_cpu_us: [
                ("keyframe".to_string(), hist((0..90).map(|i| 4000 + i))),
                ("tracked".to_string(), hist((0..900).map(|i| 700 + i % 50))),
            ]
            .into(),
        }
    }

    #[test]
    fn final_report_files_hold_the_figures_and_rerender_identically() {
        let dir = tmpdir("final");
        let meta = write_final(&dir, &snapshot(), &run(), 33.3).unwrap();
        assert!(meta.complete && meta.best_effort);
        assert_eq!(meta.stages["orb"].count, 1000);
        assert_eq!(meta.stages["orb"].max_us, hist([8999]).max());
        assert_eq!(meta.e2e.count, 990);
        assert_eq!(meta.frames.dropped_total, 10);
        assert!(meta.frames.accounting_exact);
        // report.json has the documented keys
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(JSON_FILE)).unwrap()).unwrap();
        for k in ["p50_us", "p99_us", "p999_us", "max_us", "count"] {
            assert!(v["stages"]["orb"][k].is_u64(), "stages.orb.{k}: {v}");
        }
        for k in ["p50_us", "p99_us", "p999_us", "max_us"] {
            assert!(v["e2e"][k].is_u64(), "e2e.{k}: {v}");
        }
        assert_eq!(v["frames"]["dropped"]["stale"], 4);
        assert_eq!(v["best_effort"], true);
        // the interval log adds up to the final histograms
        let log = Hlog::read(&dir.join(HLOG_FILE)).unwrap();
        let back = RunHistograms::from_hlog(&log).unwrap();
        assert_eq!(back.stages.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(), ["capture", "orb"]);
        assert_eq!(back.stages[1].service_us, run().stages[1].service_us);
        assert_eq!(back.stages[1].wait_us, run().stages[1].wait_us);
        assert_eq!(back.e2e_us, run().e2e_us);
        assert_eq!(back.frame_cpu_us, run().frame_cpu_us);
        assert_eq!(v["cpu_per_frame"]["keyframe"]["count"], 90);
        assert_eq!(v["cpu_per_frame"]["tracked"]["p50_us"], hist([724]).value_at_quantile(0.5));
        assert!(
            log.intervals.iter().all(|i| (i.length.as_secs_f64() - 33.3).abs() < 0.01),
            "one whole-run interval each"
        );
        // text: every percentile column and the accounting
        let text = std::fs::read_to_string(dir.join(TEXT_FILE)).unwrap();
        assert!(
            text.contains("p99.99")
                && text.contains("accounting exact")
                && text.contains("BEST-EFFORT")
                && text.contains("dropped stale: 4"),
            "{text}"
        );
        let orb_row = text.lines().find(|l| l.trim_start().starts_with("orb ")).unwrap();
        assert!(
            text.contains("CPU per frame")
                && text.lines().any(|l| l.trim_start().starts_with("keyframe") && l.contains(" 90 ")),
            "{text}"
        );
        assert!(orb_row.split_whitespace().nth(1) == Some("1000"), "{orb_row}");
        // re-rendering from json + hlog gives the same files
        let svg = std::fs::read_to_string(dir.join(PLOT_FILE)).unwrap();
        std::fs::remove_file(dir.join(TEXT_FILE)).unwrap();
        std::fs::remove_file(dir.join(PLOT_FILE)).unwrap();
        assert_eq!(rerender(&dir).unwrap(), text);
        assert_eq!(std::fs::read_to_string(dir.join(TEXT_FILE)).unwrap(), text);
        assert_eq!(std::fs::read_to_string(dir.join(PLOT_FILE)).unwrap(), svg);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn svg_is_well_formed_with_one_curve_per_series() {
        let meta = report_json(&snapshot(), &run(), true, 1.0, UNIX_EPOCH);
        let svg = render_svg(&meta, &run());
        assert!(svg.starts_with("<?xml") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<polyline").count(), 3, "capture, orb, e2e");
        for label in ["0%", "90%", "99%", "99.9%", "1 ms", "10 ms", "10 µs"] {
            assert!(svg.contains(&format!(">{label}<")), "axis label {label} missing");
        }
        assert_eq!(svg.matches('<').count(), svg.matches('>').count());
        let empty = render_svg(&meta, &RunHistograms::default());
        assert!(empty.contains("no latency samples yet"));
    }
}
