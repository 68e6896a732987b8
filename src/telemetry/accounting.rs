//! Exact frame accounting: every captured frame ends as measured (valid) or
//! dropped with exactly one named reason — a stage-level drop (stale, overrun,
//! source error, ...) or the pose stage's verdict (too few inliers, poor
//! spread, ...). Counters are relaxed atomics: stages increment, nobody locks.

use crate::messages::DropReason;
use crate::messages::InvalidReason;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

#[derive(Default)]
pub struct Accounting {
    captured: AtomicU64,
    measured: AtomicU64,
    dropped: [AtomicU64; DropReason::ALL.len()],
    invalid: [AtomicU64; InvalidReason::ALL.len()],
    /// Frames measured (valid or not; not those dropped on the way), those
    /// of them later than the deadline, and how many published measurements
    /// in a row were invalid: what alarms 21 and 31 are judged on. Written
    /// by the pose stage only.
    timed: AtomicU64,
    late: AtomicU64,
    invalid_streak: AtomicU64,
    /// Frames that reached the pose stage, by FRAME_KIND_* (keyframe, tracked).
    by_kind: [AtomicU64; 2],
}

/// What the supervisor's rate alarms read (`supervisor::conditions`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Outcomes {
    pub captured: u64,
    /// Frames dropped because the pipeline was behind (stale or overrun).
    pub behind: u64,
    /// Frames measured (not dropped on the way).
    pub timed: u64,
    /// Of those, measured later than the deadline.
    pub late: u64,
    pub invalid_streak: u64,
}

/// A consistent-enough copy for reports (taken after the pipeline drained it
/// is exact).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct FrameCounts {
    pub captured: u64,
    pub measured: u64,
    pub dropped: BTreeMap<String, u64>,
}

impl FrameCounts {
    pub fn dropped_total(&self) -> u64 {
        self.dropped.values().sum()
    }
    /// captured = measured + Σ dropped.
    pub fn balanced(&self) -> bool {
        self.captured == self.measured + self.dropped_total()
    }
}

impl Accounting {
    pub fn captured(&self) {
        self.captured.fetch_add(1, Relaxed);
    }
    pub fn measured(&self) {
        self.measured.fetch_add(1, Relaxed);
    }
    pub fn dropped(&self, why: DropReason) {
        self.dropped[why as usize].fetch_add(1, Relaxed);
    }
    /// The pose stage refused the frame's measurement.
    pub fn invalid(&self, why: InvalidReason) {
        self.invalid[why.code() as usize].fetch_add(1, Relaxed);
    }

    /// A measurement went out: `valid`; `late`: None for a frame dropped
    /// on the way, else whether it was measured after the deadline. Only
    /// the pose stage calls this (the streak is its own count).
    pub fn published(&self, valid: bool, late: Option<bool>) {
        if let Some(late) = late {
            self.timed.fetch_add(1, Relaxed);
            if late {
                self.late.fetch_add(1, Relaxed);
            }
        }
        let streak = if valid { 0 } else { self.invalid_streak.load(Relaxed) + 1 };
        self.invalid_streak.store(streak, Relaxed);
    }

    pub fn outcomes(&self) -> Outcomes {
        Outcomes {
            captured: self.captured.load(Relaxed),
            behind: self.dropped[DropReason::Stale as usize].load(Relaxed)
                + self.dropped[DropReason::Overrun as usize].load(Relaxed),
            timed: self.timed.load(Relaxed),
            late: self.late.load(Relaxed),
            invalid_streak: self.invalid_streak.load(Relaxed),
        }
    }

    /// The pose stage published a measurement (valid or not) of a frame of `kind`.
    pub fn ended_as(&self, kind: u8) {
        self.by_kind[(kind as usize).min(1)].fetch_add(1, Relaxed);
    }

    /// Frames of each kind (FRAME_KIND_*) the pose stage published so far.
    pub fn by_kind(&self) -> [u64; 2] {
        [self.by_kind[0].load(Relaxed), self.by_kind[1].load(Relaxed)]
    }

    /// Frames dropped for `why` so far.
    pub fn dropped_for(&self, why: DropReason) -> u64 {
        self.dropped[why as usize].load(Relaxed)
    }

    /// Measurements refused for `why` so far.
    pub fn invalid_for(&self, why: InvalidReason) -> u64 {
        self.invalid[why.code() as usize].load(Relaxed)
    }

    /// Valid measurements so far.
    pub fn measured_count(&self) -> u64 {
        self.measured.load(Relaxed)
    }

    /// Frames captured so far (the watchdog watches it move).
    pub fn snapshot_captured(&self) -> u64 {
        self.captured.load(Relaxed)
    }

    pub fn snapshot(&self) -> FrameCounts {
        let mut dropped = BTreeMap::new();
        for r in DropReason::ALL.iter().skip(1) {
            let n = self.dropped[*r as usize].load(Relaxed);
            if n > 0 {
                dropped.insert(r.name().to_string(), n);
            }
        }
        for r in InvalidReason::ALL.iter().skip(1) {
            let n = self.invalid[r.code() as usize].load(Relaxed);
            if n > 0 {
                *dropped.entry(r.name().to_string()).or_insert(0) += n;
            }
        }
        FrameCounts { captured: self.captured.load(Relaxed), measured: self.measured.load(Relaxed), dropped }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn counts_balance() {
        let a = Accounting::default();
        for _ in 0..10 {
            a.captured();
        }
        for _ in 0..6 {
            a.measured();
        }
        a.dropped(DropReason::Stale);
        a.dropped(DropReason::Overrun);
        a.invalid(InvalidReason::TooFewInliers);
        a.invalid(InvalidReason::TooFewInliers);
        let s = a.snapshot();
        assert!(s.balanced(), "{s:?}");
        assert_eq!(s.dropped["too_few_inliers"], 2);
        assert_eq!(s.dropped["stale"], 1);
    }
}
