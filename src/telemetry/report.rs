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

use super::hlog::{self, Hlog, HLOG_FILE};
use super::interval::{IntervalCollector, StageInterval};
use super::Percentiles;
use crate::messages::StageId;
use crate::telemetry::FrameCounts;
use crate::telemetry::StageReport;
use anyhow::{anyhow, Context, Result};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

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
    pub fn from_hlog(log: &Hlog) -> Result<Self> {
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

// ---------------------------------------------------------------------------
// report.txt
// ---------------------------------------------------------------------------

/// The human report. Depends only on what report.json and report.hlog hold,
/// so `tiltcam report DIR` renders the same text again.
pub fn render_text(meta: &ReportJson, h: &RunHistograms) -> String {
    let mut s = String::new();
    let f = &meta.frames;
    let _ = writeln!(
        s,
        "tiltcam latency report — {}",
        if meta.complete { "end of run" } else { "periodic (the run is still going)" }
    );
    let _ = writeln!(s, "source      {}", meta.source);
    let _ = writeln!(s, "duration    {:.1} s", meta.seconds);
    let _ = writeln!(
        s,
        "real-time   {}",
        if meta.best_effort {
            "BEST-EFFORT: some real-time request was refused (see the grants below)"
        } else {
            "granted as configured"
        }
    );
    let _ = writeln!(
        s,
        "frames      captured {}  measured {}  dropped {}  — accounting {}",
        f.captured,
        f.measured,
        f.dropped_total,
        if f.accounting_exact {
            "exact (captured = measured + Σ dropped)".to_string()
        } else if !meta.complete && f.captured >= f.measured + f.dropped_total {
            format!("{} in flight (the run is still going)", f.captured - f.measured - f.dropped_total)
        } else {
            "MISMATCH".to_string()
        }
    );
    for (why, n) in &f.dropped {
        let _ = writeln!(s, "            dropped {why}: {n}");
    }
    let _ = writeln!(s);
    let row = |s: &mut String, name: &str, h: &Histogram<u64>| {
        let p = LatencyJson::of(h);
        let _ = writeln!(
            s,
            "  {:<14} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}",
            name, p.count, p.p50_us, p.p90_us, p.p99_us, p.p999_us, p.p9999_us, p.max_us
        );
    };
    let _ = writeln!(s, "latency, µs        count      p50      p90      p99    p99.9   p99.99      max");
    let _ = writeln!(s, "service time (stage in → out)");
    for st in h.stages.iter().filter(|st| !st.service_us.is_empty()) {
        row(&mut s, &st.name, &st.service_us);
    }
    if h.stages.iter().any(|st| !st.wait_us.is_empty()) {
        let _ = writeln!(s, "queue wait (previous stage out → this stage in)");
        for st in h.stages.iter().filter(|st| !st.wait_us.is_empty()) {
            row(&mut s, &st.name, &st.wait_us);
        }
    }
    let _ = writeln!(s, "end to end (capture → registers acknowledged by the PLC)");
    match h.e2e_us.as_ref().filter(|e| !e.is_empty()) {
        Some(e) => row(&mut s, E2E_TAG, e),
        None => {
            let _ = writeln!(s, "  (no PLC acknowledgements: no PLC link in this run)");
        }
    }
    if !h.frame_cpu_us.is_empty() {
        let _ = writeln!(s, "CPU per frame, all stages (thread CPU time, µs)");
        for (kind, h) in &h.frame_cpu_us {
            row(&mut s, kind, h);
        }
    }
    if !meta.rt_grants.is_empty() {
        let _ = writeln!(s);
        let _ = writeln!(s, "real-time grants");
        for (name, g) in &meta.rt_grants {
            let _ = writeln!(s, "  {name:<11} {g}");
        }
    }
    let _ = writeln!(s);
    let _ = writeln!(s, "histograms: {HLOG_FILE} (HdrHistogram interval log, values in µs); plot: {PLOT_FILE}");
    s
}

// ---------------------------------------------------------------------------
// report.svg: latency by percentile, log–log, HdrHistogram style
// ---------------------------------------------------------------------------

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn pct_label(decade: u32) -> String {
    match decade {
        0 => "0%".into(),
        1 => "90%".into(),
        d => format!("99.{}%", "9".repeat(d as usize - 2)).replace("99.%", "99%"),
    }
}

fn us_label(decade: i32) -> String {
    match decade {
        d if d < 3 => format!("{} µs", 10u64.pow(d.max(0) as u32)),
        d if d < 6 => format!("{} ms", 10u64.pow((d - 3) as u32)),
        d => format!("{} s", 10u64.pow((d - 6) as u32)),
    }
}

/// A compact latency: "870 µs", "13.9 ms", "1.20 s".
pub fn fmt_us(v: u64) -> String {
    if v < 1000 {
        format!("{v} µs")
    } else if v < 1_000_000 {
        format!("{:.1} ms", v as f64 / 1000.0)
    } else {
        format!("{:.2} s", v as f64 / 1e6)
    }
}

const COLORS: [&str; 10] =
    ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];

/// The percentile plot: x = percentile on the 1/(1−q) log scale (0 %, 90 %,
/// 99 %, 99.9 %, …), y = latency on a log scale; service time per stage and
/// end to end (thick black). Queue waits are in the text and the hlog.
pub fn render_svg(meta: &ReportJson, h: &RunHistograms) -> String {
    let (w, ht) = (1060.0f64, 540.0f64);
    let (ml, mr, mt, mb) = (80.0, 330.0, 64.0, 56.0);
    let (pw, ph) = (w - ml - mr, ht - mt - mb);
    let mut series: Vec<(String, &Histogram<u64>, bool)> =
        h.stages.iter().filter(|s| !s.service_us.is_empty()).map(|s| (s.name.clone(), &s.service_us, false)).collect();
    if let Some(e) = h.e2e_us.as_ref().filter(|e| !e.is_empty()) {
        series.push(("e2e (capture → PLC ack)".to_string(), e, true));
    }
    let max_count = series.iter().map(|s| s.1.len()).max().unwrap_or(0);
    // Percentiles beyond 1/count say nothing new: stop one decade after.
    let xmax = ((max_count.max(1) as f64).log10().ceil() as u32).clamp(2, 6);
    let vmin = series.iter().map(|s| s.1.min().max(1)).min().unwrap_or(1);
    let vmax = series.iter().map(|s| s.1.max().max(1)).max().unwrap_or(10);
    let ylo = (vmin as f64).log10().floor() as i32;
    let mut yhi = (vmax as f64).log10().ceil() as i32;
    if yhi <= ylo {
        yhi = ylo + 1;
    }
    let xp = |x: f64| ml + pw * x / xmax as f64;
    let yp = |v: f64| mt + ph * (1.0 - ((v.max(1.0)).log10() - ylo as f64) / (yhi - ylo) as f64);

    let mut s = String::new();
    let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{ht}" viewBox="0 0 {w} {ht}" font-family="DejaVu Sans, Arial, sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect x="0" y="0" width="{w}" height="{ht}" fill="white"/>"#);
    let title = format!(
        "tiltcam latency by percentile — {:.1} s, {} frames captured, {}{}",
        meta.seconds,
        meta.frames.captured,
        if meta.best_effort { "best-effort" } else { "real-time granted" },
        if meta.complete { "" } else { " (periodic)" }
    );
    let _ = writeln!(s, r#"<text x="{ml}" y="24" font-size="16" font-weight="bold">{}</text>"#, xml_escape(&title));
    let _ = writeln!(
        s,
        r##"<text x="{ml}" y="44" fill="#444">{}</text>"##,
        xml_escape(&format!("{} — service time per stage, end to end; both axes logarithmic", meta.source))
    );
    // grid and axes
    for d in 0..=xmax {
        let x = xp(d as f64);
        let _ = writeln!(s, r##"<line x1="{x:.1}" y1="{mt}" x2="{x:.1}" y2="{:.1}" stroke="#ddd"/>"##, mt + ph);
        let _ =
            writeln!(s, r#"<text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"#, mt + ph + 18.0, pct_label(d));
    }
    for d in ylo..=yhi {
        let y = yp(10f64.powi(d));
        let _ = writeln!(s, r##"<line x1="{ml}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#ddd"/>"##, ml + pw);
        let _ = writeln!(s, r#"<text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#, ml - 8.0, y + 4.0, us_label(d));
    }
    let _ = writeln!(s, r##"<rect x="{ml}" y="{mt}" width="{pw:.1}" height="{ph:.1}" fill="none" stroke="#333"/>"##);
    let _ =
        writeln!(s, r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">percentile</text>"#, ml + pw / 2.0, ht - 12.0);
    let _ = writeln!(
        s,
        r#"<text x="18" y="{:.1}" text-anchor="middle" transform="rotate(-90 18 {:.1})">latency</text>"#,
        mt + ph / 2.0,
        mt + ph / 2.0
    );
    if series.is_empty() {
        let _ = writeln!(
            s,
            r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" fill="#a00">no latency samples yet</text>"##,
            ml + pw / 2.0,
            mt + ph / 2.0
        );
    }
    // curves
    const STEPS: usize = 240;
    for (i, (name, hist, e2e)) in series.iter().enumerate() {
        let color = if *e2e { "#000" } else { COLORS[i % COLORS.len()] };
        let mut pts = String::new();
        for k in 0..=STEPS {
            let x = xmax as f64 * k as f64 / STEPS as f64;
            let q = 1.0 - 10f64.powf(-x);
            let v = hist.value_at_quantile(q) as f64;
            let _ = write!(pts, "{:.1},{:.1} ", xp(x), yp(v));
        }
        let _ = writeln!(
            s,
            r#"<polyline fill="none" stroke="{color}" stroke-width="{}" points="{}"><title>{}</title></polyline>"#,
            if *e2e { 3 } else { 2 },
            pts.trim_end(),
            xml_escape(name)
        );
        // legend
        let ly = mt + 10.0 + 34.0 * i as f64;
        let lx = ml + pw + 16.0;
        let p = LatencyJson::of(hist);
        let _ = writeln!(
            s,
            r#"<line x1="{lx:.1}" y1="{ly:.1}" x2="{:.1}" y2="{ly:.1}" stroke="{color}" stroke-width="{}"/>"#,
            lx + 24.0,
            if *e2e { 3 } else { 2 }
        );
        let _ = writeln!(s, r#"<text x="{:.1}" y="{:.1}">{}</text>"#, lx + 32.0, ly + 4.0, xml_escape(name));
        let _ = writeln!(
            s,
            r##"<text x="{:.1}" y="{:.1}" fill="#555" font-size="11">p50 {} · p99 {} · max {}</text>"##,
            lx + 32.0,
            ly + 18.0,
            fmt_us(p.p50_us),
            fmt_us(p.p99_us),
            fmt_us(p.max_us)
        );
    }
    let _ = writeln!(s, "</svg>");
    s
}

// ---------------------------------------------------------------------------
// Writing and re-rendering
// ---------------------------------------------------------------------------

/// Write `bytes` to `dir/name` through a temporary file and a rename, so a
/// reader never sees half a report.
fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<()> {
    let tmp = dir.join(format!(".{name}.tmp"));
    std::fs::write(&tmp, bytes).with_context(|| format!("{}: cannot write", tmp.display()))?;
    std::fs::rename(&tmp, dir.join(name)).with_context(|| format!("{}: cannot replace", dir.join(name).display()))?;
    Ok(())
}

/// Write report.json, report.txt and report.svg (not the interval log).
pub fn write_files(dir: &Path, meta: &ReportJson, h: &RunHistograms) -> Result<()> {
    write_atomic(dir, JSON_FILE, (serde_json::to_string_pretty(meta)? + "\n").as_bytes())?;
    write_atomic(dir, TEXT_FILE, render_text(meta, h).as_bytes())?;
    write_atomic(dir, PLOT_FILE, render_svg(meta, h).as_bytes())?;
    Ok(())
}

/// A report read back from its directory.
pub struct LoadedReport {
    pub meta: ReportJson,
    pub histograms: RunHistograms,
}

pub fn load_json(dir: &Path) -> Result<ReportJson> {
    let p = dir.join(JSON_FILE);
    let text = std::fs::read_to_string(&p).with_context(|| {
        format!("{}: cannot read (is {} a report directory from `tiltcam run --report`?)", p.display(), dir.display())
    })?;
    serde_json::from_str(&text).map_err(|e| anyhow!("{}:{}: {}", p.display(), e.line(), e))
}

pub fn load(dir: &Path) -> Result<LoadedReport> {
    let meta = load_json(dir)?;
    let log = Hlog::read(&dir.join(HLOG_FILE))?;
    Ok(LoadedReport { meta, histograms: RunHistograms::from_hlog(&log)? })
}

/// `tiltcam report DIR`: render report.txt and report.svg again from
/// report.json and report.hlog; returns the text.
pub fn rerender(dir: &Path) -> Result<String> {
    let r = load(dir)?;
    let text = render_text(&r.meta, &r.histograms);
    write_atomic(dir, TEXT_FILE, text.as_bytes())?;
    write_atomic(dir, PLOT_FILE, render_svg(&r.meta, &r.histograms).as_bytes())?;
    Ok(text)
}

// ---------------------------------------------------------------------------
// The reporter: periodic and final
// ---------------------------------------------------------------------------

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
}

/// How long a tick waits for the stages to hand their intervals over (a
/// stage polls once per frame, and every 20 ms when idle).
const HANDOVER_WAIT: Duration = Duration::from_millis(100);

impl Reporter {
    /// Create (or empty) `dir` and start the interval log. `start_ns`: the
    /// run's start on the monotonic clock, `start_wall` the same instant on the
    /// wall clock; `every`: period of the periodic reports (None: only at exit).
    pub fn create(dir: &Path, start_wall: SystemTime, start_ns: u64, every: Option<Duration>) -> Result<Reporter> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create the report directory", dir.display()))?;
        for f in [JSON_FILE, TEXT_FILE, PLOT_FILE] {
            let _ = std::fs::remove_file(dir.join(f));
        }
        let head = hlog::header(start_wall, &[&format!("tiltcam {} latency report: one tag per stage (service time), STAGE.wait (queue wait), e2e (capture -> PLC ack); values in microseconds", env!("CARGO_PKG_VERSION"))]);
        std::fs::write(dir.join(HLOG_FILE), head)
            .with_context(|| format!("{}: cannot write", dir.join(HLOG_FILE).display()))?;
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
        let p = self.dir.join(HLOG_FILE);
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&p)
            .with_context(|| format!("{}: cannot append", p.display()))?;
        f.write_all(bytes).with_context(|| format!("{}: cannot append", p.display()))?;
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
                logged.service_us.add(&d.service_us).map_err(|e| anyhow!("{name}: {e:?}"))?;
                logged.wait_us.add(&d.wait_us).map_err(|e| anyhow!("{name}: {e:?}"))?;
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
                logged.add(d).map_err(|e| anyhow!("e2e: {e:?}"))?;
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
                rest.subtract(logged).map_err(|e| {
                    anyhow!("{tag}: the intervals handed over hold values the final histogram does not ({e:?}): a stage must record into both")
                })?;
                if !rest.is_empty() {
                    hlog::append_interval(&mut out, &tag, &rest, a, len)?;
                }
            }
        }
        if let Some(total) = fin.e2e_us.as_ref() {
            let mut rest = total.clone();
            rest.subtract(&self.e2e_logged)
                .map_err(|e| anyhow!("e2e: the intervals hold values the final histogram does not ({e:?})"))?;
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
    pub fn start(reporter: Reporter, snapshot: impl Fn() -> Snapshot + Send + 'static) -> Result<LiveReport> {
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
                                tracing::warn!("periodic latency report in {}: {e:#}", reporter.dir().display());
                                warned = true;
                            }
                        }
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
                reporter
            })
            .context("starting the report thread")?;
        Ok(LiveReport { dir, stop, thread })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Stop the thread (after the tick it may be writing) and write the
    /// end-of-run report from the run's cumulative histograms.
    pub fn finish(self, snap: &Snapshot, fin: &RunHistograms) -> Result<ReportJson> {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        let reporter = self.thread.join().map_err(|_| anyhow!("the report thread panicked"))?;
        reporter.finish(crate::rt::clock::monotonic_ns(), snap, fin)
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

    use crate::telemetry::histogram_of as hist;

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

    #[test]
    fn labels() {
        assert_eq!(pct_label(2), "99%");
        assert_eq!(pct_label(4), "99.99%");
        assert_eq!(us_label(0), "1 µs");
        assert_eq!(us_label(4), "10 ms");
        assert_eq!(us_label(7), "10 s");
        assert_eq!(fmt_us(13_940), "13.9 ms");
    }
}
