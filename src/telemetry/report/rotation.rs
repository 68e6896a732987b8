//! `report.hlog` rotates by size, so a run of a year under the unit's
//! `--report` keeps a bounded log: when the next append would take it past
//! [`HLOG_MAX_BYTES`], it becomes `report.hlog.1` (the older ones move up
//! by one, the oldest beyond [`HLOG_KEEP`] goes) and a new `report.hlog`
//! starts with the same header. The intervals keep their offsets from the
//! run's start, so the set read oldest first ([`read_set`]) is one log.
//! report.json holds the run's totals; a report rendered again from the set
//! covers the intervals it still holds.

use super::error::{io, ReportError};
use crate::telemetry::hlog::{Hlog, HLOG_FILE};
use std::path::{Path, PathBuf};

/// The size at which `report.hlog` rotates (the demo writes a few hundred
/// kB an hour).
pub const HLOG_MAX_BYTES: u64 = 8 << 20;

/// Rotated files kept besides `report.hlog`: `report.hlog.1` (the newest)
/// to `report.hlog.HLOG_KEEP`.
pub const HLOG_KEEP: usize = 4;

/// `report.hlog.k`.
pub fn rotated(dir: &Path, k: usize) -> PathBuf {
    dir.join(format!("{HLOG_FILE}.{k}"))
}

/// Remove the rotated files of an earlier run (a new run starts a new log).
pub fn remove_rotated(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let prefix = format!("{HLOG_FILE}.");
    for e in entries.flatten() {
        let name = e.file_name();
        let rest = name.to_str().and_then(|n| n.strip_prefix(&prefix));
        if rest.is_some_and(|k| !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit())) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Before appending `incoming` bytes: rotate if they would take
/// `report.hlog` past `max_bytes`, keeping `keep` rotated files; the new
/// log starts with `header`. True if it rotated.
pub fn rotate_if_full(
    dir: &Path,
    incoming: usize,
    header: &str,
    max_bytes: u64,
    keep: usize,
) -> Result<bool, ReportError> {
    let current = dir.join(HLOG_FILE);
    let size = std::fs::metadata(&current).map(|m| m.len()).unwrap_or(0);
    if size <= header.len() as u64 || size + incoming as u64 <= max_bytes {
        return Ok(false);
    }
    let gone = |r: std::io::Result<()>| match r {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
        _ => Ok(()),
    };
    let oldest = rotated(dir, keep.max(1));
    gone(std::fs::remove_file(&oldest)).map_err(io("remove", &oldest))?;
    for k in (1..keep.max(1)).rev() {
        let (from, to) = (rotated(dir, k), rotated(dir, k + 1));
        gone(std::fs::rename(&from, &to)).map_err(io("rename", &from))?;
    }
    let newest = rotated(dir, 1);
    std::fs::rename(&current, &newest).map_err(io("rename", &current))?;
    crate::rt::files::write_atomic(&current, header.as_bytes())
        .map_err(io("start the next interval log in", &current))?;
    Ok(true)
}

/// The interval log of a report directory: the rotated files, oldest first,
/// then `report.hlog`, as one log (the start and base time of the oldest).
pub fn read_set(dir: &Path) -> Result<Hlog, ReportError> {
    let mut files: Vec<PathBuf> = (1..=HLOG_KEEP).rev().map(|k| rotated(dir, k)).filter(|p| p.exists()).collect();
    files.push(dir.join(HLOG_FILE));
    let mut set = Hlog::default();
    for p in files {
        let log = Hlog::read(&p)?;
        set.start_time_s = set.start_time_s.or(log.start_time_s);
        set.base_time_s = set.base_time_s.or(log.base_time_s);
        set.intervals.extend(log.intervals);
    }
    Ok(set)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telemetry::hlog::{append_interval, header};
    use std::time::{Duration, SystemTime};

    fn one_interval(tag: &str, value: u64, start_s: u64) -> Vec<u8> {
        let mut h = crate::telemetry::new_histogram();
        h.record(value).unwrap();
        let mut out = Vec::new();
        append_interval(&mut out, tag, &h, Duration::from_secs(start_s), Duration::from_secs(10)).unwrap();
        out
    }

    #[test]
    fn the_log_rotates_by_size_keeps_the_newest_files_and_reads_back_as_one() {
        let dir = std::env::temp_dir().join(format!("tiltcam-hlog-rotation-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let head = header(SystemTime::now(), &["test"]);
        std::fs::write(dir.join(HLOG_FILE), &head).unwrap();
        let line = one_interval("orb", 500, 0);
        // Room for three intervals a file; 20 appended; 2 rotated files kept.
        let max = (head.len() + 3 * line.len() + 10) as u64;
        let mut rotations = 0;
        for i in 0..20u64 {
            let bytes = one_interval("orb", 100 + i, 10 * i);
            rotations += rotate_if_full(&dir, bytes.len(), &head, max, 2).unwrap() as usize;
            let mut f = std::fs::OpenOptions::new().append(true).open(dir.join(HLOG_FILE)).unwrap();
            std::io::Write::write_all(&mut f, &bytes).unwrap();
        }
        assert_eq!(rotations, 6, "a new file after every three intervals");
        assert!(rotated(&dir, 1).exists() && rotated(&dir, 2).exists() && !rotated(&dir, 3).exists());
        for p in [dir.join(HLOG_FILE), rotated(&dir, 1), rotated(&dir, 2)] {
            assert!(std::fs::metadata(&p).unwrap().len() <= max, "{}", p.display());
        }
        // read_set looks for HLOG_KEEP files: the two kept, oldest first, then the current one.
        let set = read_set(&dir).unwrap();
        let starts: Vec<u64> = set.intervals.iter().map(|iv| iv.start.as_secs()).collect();
        assert_eq!(starts, (12..20).map(|i| 10 * i).collect::<Vec<_>>(), "the newest 8 intervals, in order");
        let merged = set.merged().unwrap();
        assert_eq!(merged["orb"].len(), 8);
        assert_eq!(merged["orb"].max(), 119);
        // A new run removes the rotated files of the old one.
        remove_rotated(&dir);
        assert!(!rotated(&dir, 1).exists() && dir.join(HLOG_FILE).exists());
        std::fs::remove_dir_all(&dir).ok();
    }
}
