//! What the drill checks after each kill: every file the appliance writes
//! parses (or is absent), and which shared-memory files each run holds, so
//! that a later run can be checked to have freed them.

use crate::reference::file::read_keyframe;
use crate::telemetry::hlog::Hlog;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The files a run writes, found whole or absent after a kill.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct FileCheck {
    /// Files that were there and parsed.
    pub whole: usize,
    /// Files that were there and did not parse: `path: why`.
    pub broken: Vec<String>,
    /// Temporaries (`.NAME.partial`) a write cut short left beside them
    /// (never read: the next write of the file replaces them).
    pub partial_temporaries: usize,
}

impl FileCheck {
    fn check(&mut self, path: &Path, parse: impl FnOnce(&[u8]) -> Result<(), String>) {
        match std::fs::read(path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => self.broken.push(format!("{}: {e}", path.display())),
            Ok(b) => match parse(&b) {
                Ok(()) => self.whole += 1,
                Err(why) => self.broken.push(format!("{}: {why}", path.display())),
            },
        }
    }
}

/// The reference keyframe (and the one a re-reference kept beside it) and
/// the report directory's files.
pub fn check_files(reference: &Path, report_dir: &Path) -> FileCheck {
    let mut c = FileCheck::default();
    let keyframe = |p: &Path| read_keyframe(p).map(|_| ()).map_err(|e| e.to_string());
    c.check(reference, |_| keyframe(reference));
    let prev = PathBuf::from(format!("{}.prev", reference.display()));
    c.check(&prev, |_| keyframe(&prev));
    c.check(&report_dir.join("report.json"), |b| {
        serde_json::from_slice::<serde_json::Value>(b).map(|_| ()).map_err(|e| e.to_string())
    });
    c.check(&report_dir.join("report.txt"), |b| match std::str::from_utf8(b) {
        Ok(t) if t.ends_with('\n') && !t.trim().is_empty() => Ok(()),
        Ok(_) => Err("empty or cut short (no closing newline)".into()),
        Err(e) => Err(e.to_string()),
    });
    c.check(&report_dir.join("report.svg"), |b| match std::str::from_utf8(b) {
        Ok(t) if t.trim_end().ends_with("</svg>") => Ok(()),
        _ => Err("not a whole SVG (no closing </svg>)".into()),
    });
    c.check(&report_dir.join("report.hlog"), |b| {
        Hlog::parse(b).map(|_| ()).map_err(|e| crate::rt::error_chain::chain(&e))
    });
    for dir in [reference.parent(), Some(report_dir)].into_iter().flatten() {
        if let Ok(d) = std::fs::read_dir(dir) {
            c.partial_temporaries +=
                d.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().ends_with(".partial")).count();
        }
    }
    c
}

/// The /dev/shm files a process has mapped (iceoryx2's segments), from
/// /proc/PID/maps: this run's files only, whatever else runs on the machine.
///
/// Not iceoryx2's global management segment (`…node.<version>.global_mgmt`,
/// 16 bytes): the node counter every iceoryx2 process of that version on the
/// machine shares, kept on purpose across runs (iceoryx2 makes it without
/// ownership and may remove it only when no process uses the domain). It is
/// one file per machine, not a run's leftover.
pub fn mapped_shm(pid: u32) -> BTreeSet<String> {
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).unwrap_or_default();
    maps.lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .filter(|p| p.starts_with("/dev/shm/") && !p.ends_with(".global_mgmt"))
        .map(|p| p.trim_end_matches(" (deleted)").to_string())
        .collect()
}

/// Those of `files` that still exist.
pub fn still_there(files: &BTreeSet<String>) -> usize {
    left_of(files).len()
}

/// The names of those of `files` that still exist.
pub fn left_of(files: &BTreeSet<String>) -> Vec<&str> {
    files.iter().filter(|f| Path::new(f).exists()).map(String::as_str).collect()
}

/// Files (not folders) under `dir`, recursively.
pub fn count_files(dir: &Path) -> usize {
    let Ok(d) = std::fs::read_dir(dir) else { return 0 };
    d.filter_map(|e| e.ok())
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => count_files(&e.path()),
            Ok(_) => 1,
            Err(_) => 0,
        })
        .sum()
}
