//! report.svg: latency by percentile, log–log, HdrHistogram style; one line
//! per stage's service time and one for end to end.

use super::{LatencyJson, ReportJson, RunHistograms};
use hdrhistogram::Histogram;
use std::fmt::Write as _;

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

#[cfg(test)]
mod tests {
    use super::*;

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
