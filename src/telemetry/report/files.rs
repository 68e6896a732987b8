//! The report directory on disk: writing report.json, report.txt and
//! report.svg so a reader never sees half a file, reading a report back,
//! and `tiltcam report DIR`'s re-rendering.

use super::error::{io, ReportError};
use super::{render_svg, render_text, ReportJson, RunHistograms, JSON_FILE, PLOT_FILE, TEXT_FILE};
use std::path::{Path, PathBuf};

/// Write `bytes` to `dir/name` whole (`rt::files::write_atomic`), so a
/// reader never sees half a report.
pub(super) fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), ReportError> {
    let p = dir.join(name);
    crate::rt::files::write_atomic(&p, bytes).map_err(io("write", &p))
}

/// Write report.json, report.txt and report.svg (not the interval log).
pub fn write_files(dir: &Path, meta: &ReportJson, h: &RunHistograms) -> Result<(), ReportError> {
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

/// A report.json that does not parse.
#[derive(Debug, thiserror::Error)]
#[error("{}:{line}: not a report.json this tiltcam can read", path.display())]
pub struct ReportJsonError {
    pub path: PathBuf,
    pub line: usize,
    #[source]
    pub source: serde_json::Error,
}

pub fn load_json(dir: &Path) -> Result<ReportJson, ReportError> {
    let p = dir.join(JSON_FILE);
    let text = std::fs::read_to_string(&p).map_err(|source| ReportError::NotAReport {
        path: p.clone(),
        dir: dir.to_path_buf(),
        source,
    })?;
    Ok(serde_json::from_str(&text).map_err(|source| ReportJsonError { line: source.line(), path: p, source })?)
}

pub fn load(dir: &Path) -> Result<LoadedReport, ReportError> {
    let meta = load_json(dir)?;
    let log = super::rotation::read_set(dir)?;
    Ok(LoadedReport { meta, histograms: RunHistograms::from_hlog(&log)? })
}

/// `tiltcam report DIR`: render report.txt and report.svg again from
/// report.json and report.hlog; returns the text.
pub fn rerender(dir: &Path) -> Result<String, ReportError> {
    let r = load(dir)?;
    let text = render_text(&r.meta, &r.histograms);
    write_atomic(dir, TEXT_FILE, text.as_bytes())?;
    write_atomic(dir, PLOT_FILE, render_svg(&r.meta, &r.histograms).as_bytes())?;
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unreadable_report_json_names_file_and_line_and_keeps_the_parse_error() {
        let dir = std::env::temp_dir().join(format!("tiltcam-report-badjson-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(JSON_FILE), "{\n  \"tiltcam\": \"0.1.0\",\n  \"frames\": 7\n}\n").unwrap();
        let err = load_json(&dir).unwrap_err();
        let ReportError::Json(e) = &err else { panic!("expected a ReportJsonError, got {err:?}") };
        assert_eq!((e.path.as_path(), e.line), (dir.join(JSON_FILE).as_path(), 3));
        assert!(e.source.is_data(), "{:?}", e.source);
        let text = crate::rt::error_chain::chain(&err);
        assert!(
            text.starts_with(&format!("{}:3: ", dir.join(JSON_FILE).display())) && text.contains("FramesJson"),
            "{text}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
