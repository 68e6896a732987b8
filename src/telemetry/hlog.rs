//! HdrHistogram interval logs (`.hlog`), the format of the Java
//! `HistogramLogWriter` that HistogramLogAnalyzer and `HistogramLogProcessor`
//! read: a header (format version, StartTime, BaseTime, legend), then one line
//! per interval and tag, `Tag=orb,12.004,5.001,9.870,HISTF...` — start offset
//! from BaseTime (s), interval length (s), the interval's max (µs here,
//! `MaxValueDivisor` 1) and the histogram in V2 + deflate, base64.
//!
//! Values are microseconds. Tags: one per stage for service time
//! (`capture`, `undistort`, `orb`, `match`, `pose`, …), `STAGE.wait` for the
//! queue wait in front of it, `e2e` for capture → registers acknowledged by
//! the PLC.

use super::report::ReportError;
use base64::Engine as _;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, IntervalLogWriterBuilder, LogEntry, Tag};
use hdrhistogram::serialization::{Deserializer, V2DeflateSerializer};
use hdrhistogram::Histogram;
use std::collections::BTreeMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The interval log's file name inside a report directory.
pub const HLOG_FILE: &str = "report.hlog";

/// The legend line the Java writer puts under the header.
const LEGEND: &str = "\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"";

fn epoch_s(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// The header of a new log: interval timestamps are offsets from `start`
/// (StartTime = BaseTime = the start of the run).
pub fn header(start: SystemTime, comments: &[&str]) -> String {
    let t = epoch_s(start);
    let mut s = String::new();
    for c in comments {
        for l in c.split('\n') {
            s.push('#');
            s.push_str(l);
            s.push('\n');
        }
    }
    s.push_str("#[Histogram log format version 1.3]\n");
    s.push_str(&format!("#[StartTime: {t:.3} (seconds since epoch)]\n"));
    s.push_str(&format!("#[BaseTime: {t:.3} (seconds since epoch)]\n"));
    s.push_str(LEGEND);
    s.push('\n');
    s
}

/// Append one interval line for `tag` to `out`. `start` is the interval's
/// offset from the log's BaseTime.
pub fn append_interval(
    out: &mut Vec<u8>,
    tag: &str,
    h: &Histogram<u64>,
    start: Duration,
    length: Duration,
) -> Result<(), ReportError> {
    let tag = Tag::new(tag).ok_or_else(|| ReportError::Tag { tag: tag.to_string() })?;
    let mut ser = V2DeflateSerializer::new();
    // An empty builder writes no header lines: only the interval.
    let write = |detail: String| ReportError::HlogWrite { tag: tag.as_str().to_string(), detail };
    let mut w = IntervalLogWriterBuilder::new().begin_log_with(out, &mut ser).map_err(|e| write(e.to_string()))?;
    w.write_histogram(h, start, length, Some(tag)).map_err(|e| write(e.to_string()))?;
    Ok(())
}

/// One interval read back from a log.
#[derive(Debug, Clone)]
pub struct Interval {
    pub tag: Option<String>,
    /// Offset from BaseTime (or from the epoch when the log has none).
    pub start: Duration,
    pub length: Duration,
    pub histogram: Histogram<u64>,
}

/// A parsed interval log.
#[derive(Debug, Clone, Default)]
pub struct Hlog {
    pub start_time_s: Option<f64>,
    pub base_time_s: Option<f64>,
    pub intervals: Vec<Interval>,
}

impl Hlog {
    /// Parse and decode every interval (hdrhistogram's interval log iterator,
    /// then base64 and the V2 / V2+deflate deserializer).
    pub fn parse(bytes: &[u8]) -> Result<Hlog, ReportError> {
        let mut log = Hlog::default();
        let mut de = Deserializer::new();
        for (i, e) in IntervalLogIterator::new(bytes).enumerate() {
            match e.map_err(|e| ReportError::HlogEntry { at: format!("entry {}", i + 1), detail: format!("{e:?}") })? {
                LogEntry::StartTime(t) => log.start_time_s = Some(t.as_secs_f64()),
                LogEntry::BaseTime(t) => log.base_time_s = Some(t.as_secs_f64()),
                LogEntry::Interval(ilh) => {
                    let tag = ilh.tag().map(|t| t.as_str().to_string());
                    let at = format!("interval {} ({})", log.intervals.len() + 1, tag.as_deref().unwrap_or("untagged"));
                    let raw = base64::engine::general_purpose::STANDARD
                        .decode(ilh.encoded_histogram())
                        .map_err(|e| ReportError::HlogEntry { at: at.clone(), detail: format!("base64: {e}") })?;
                    let histogram: Histogram<u64> = de
                        .deserialize(&mut &raw[..])
                        .map_err(|e| ReportError::HlogEntry { at, detail: format!("histogram: {e:?}") })?;
                    log.intervals.push(Interval {
                        tag,
                        start: ilh.start_timestamp(),
                        length: ilh.duration(),
                        histogram,
                    });
                }
            }
        }
        Ok(log)
    }

    pub fn read(path: &std::path::Path) -> Result<Hlog, ReportError> {
        let bytes = std::fs::read(path).map_err(super::report::error::io("read the interval log", path))?;
        Self::parse(&bytes).map_err(|e| ReportError::HlogFile { path: path.to_path_buf(), source: Box::new(e) })
    }

    /// Every tag's intervals added together (untagged intervals under "").
    pub fn merged(&self) -> Result<BTreeMap<String, Histogram<u64>>, ReportError> {
        let mut out: BTreeMap<String, Histogram<u64>> = BTreeMap::new();
        for iv in &self.intervals {
            let key = iv.tag.clone().unwrap_or_default();
            let h = out.entry(key.clone()).or_insert_with(crate::telemetry::new_histogram);
            if let Err(e) = h.add(&iv.histogram) {
                return Err(ReportError::Range { tag: key, start_s: iv.start.as_secs_f64(), detail: format!("{e:?}") });
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::telemetry::histogram_of as hist;

    #[test]
    fn written_log_reads_back_with_the_crates_interval_log_reader() {
        let start = UNIX_EPOCH + Duration::from_millis(1_700_000_000_250);
        let mut out = header(start, &["tiltcam latency report", "values in microseconds"]).into_bytes();
        let a = hist([100, 200, 300, 12_000, 59_000_000]);
        let b = hist((1..=1000).map(|v| v * 7));
        append_interval(&mut out, "orb", &a, Duration::from_millis(0), Duration::from_millis(5000)).unwrap();
        append_interval(&mut out, "orb.wait", &b, Duration::from_millis(0), Duration::from_millis(5000)).unwrap();
        append_interval(&mut out, "orb", &b, Duration::from_millis(5000), Duration::from_millis(2500)).unwrap();
        let text = String::from_utf8(out.clone()).unwrap();
        assert!(
            text.starts_with("#tiltcam latency report\n#values in microseconds\n#[Histogram log format version 1.3]\n"),
            "{text}"
        );
        assert!(text.contains("\n\"StartTimestamp\",\"Interval_Length\""), "{text}");
        assert!(text.contains("\nTag=orb,5.000,2.500,"), "{text}");
        assert!(text.contains("\nTag=orb.wait,0.000,5.000,"), "{text}");

        let log = Hlog::parse(&out).unwrap();
        assert_eq!(log.start_time_s, Some(1_700_000_000.25));
        assert_eq!(log.base_time_s, Some(1_700_000_000.25));
        assert_eq!(log.intervals.len(), 3);
        let i0 = &log.intervals[0];
        assert_eq!(i0.tag.as_deref(), Some("orb"));
        assert_eq!((i0.start, i0.length), (Duration::ZERO, Duration::from_secs(5)));
        assert_eq!(i0.histogram, a, "the histogram survives V2+deflate+base64 exactly");
        assert_eq!(log.intervals[2].histogram, b);
        let m = log.merged().unwrap();
        assert_eq!(m.len(), 2);
        let mut both = a.clone();
        both.add(&b).unwrap();
        assert_eq!(m["orb"], both);
        assert_eq!(m["orb.wait"].len(), 1000);
    }

    #[test]
    fn bad_tags_and_bad_logs_are_errors() {
        let mut out = Vec::new();
        let e = append_interval(&mut out, "two words", &hist([1]), Duration::ZERO, Duration::ZERO).unwrap_err();
        assert!(e.to_string().contains("two words"), "{e}");
        let e = Hlog::parse(b"Tag=orb,0.000,1.000,2.000,not-base64!\n").unwrap_err();
        assert!(format!("{e:#}").contains("base64"), "{e:#}");
        let e = Hlog::parse(b"this is not a log\n").unwrap_err();
        assert!(format!("{e:#}").contains("entry 1"), "{e:#}");
    }
}
