//! report.txt: the figures of report.json and the histograms in columns a
//! person reads, with the frame accounting and the real-time grants.

use super::{LatencyJson, ReportJson, RunHistograms, E2E_TAG, PLOT_FILE};
use crate::telemetry::hlog::HLOG_FILE;
use hdrhistogram::Histogram;
use std::fmt::Write as _;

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
