//! `ReportError`: what can go wrong writing or reading a report directory
//! and its interval logs, with the file and what to do.

use super::{IntervalSumError, ReportJsonError};
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// `doing`: create the report directory, write, append, remove, rename, ...
    #[error("{}: cannot {doing}", path.display())]
    Io {
        doing: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: cannot read (is {} a report directory from `tiltcam run --report`?)", path.display(), dir.display())]
    NotAReport {
        path: PathBuf,
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Json(#[from] ReportJsonError),
    #[error("cannot put report.json into words")]
    Serialize(#[from] serde_json::Error),
    #[error(transparent)]
    Sum(#[from] IntervalSumError),
    #[error("{tag:?} cannot be an interval-log tag (no ',', ' ', CR or LF)")]
    Tag { tag: String },
    /// hdrhistogram's interval-log writer (its errors carry no `Error` impl).
    #[error("writing the {tag} interval: {detail}")]
    HlogWrite { tag: String, detail: String },
    /// Where in the log, and what the decoder said.
    #[error("{at}: {detail}")]
    HlogEntry { at: String, detail: String },
    #[error("{}: not a readable HdrHistogram interval log", path.display())]
    HlogFile {
        path: PathBuf,
        #[source]
        source: Box<ReportError>,
    },
    #[error("tag {tag:?}: interval at {start_s:.3} s does not fit the report's histogram range: {detail}")]
    Range { tag: String, start_s: f64, detail: String },
    #[error("starting the report thread")]
    Thread(#[source] std::io::Error),
    #[error("the report thread panicked")]
    Panicked,
}

/// `map_err` for an io error on `path`: `.map_err(io("append", &p))`.
pub(crate) fn io<'a>(
    doing: &'static str,
    path: &'a std::path::Path,
) -> impl FnOnce(std::io::Error) -> ReportError + 'a {
    move |source| ReportError::Io { doing, path: path.to_path_buf(), source }
}
