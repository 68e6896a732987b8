//! The fault campaign's report: each fault as it happened held against what
//! the registers showed (the observer) and what the pipeline measured.
//!
//! Per fault: *onset* is when the first frame felt it (the camera wrapper
//! notes it) or, for the others, when it was injected; *visible* is the first
//! block after the onset that tells the PLC something is wrong (valid clear
//! or an alarm); *recovered* is the first healthy block (valid, no alarm)
//! after the fault cleared. Targets: visible within two frame periods, no
//! valid measurement of a spoilt frame, no valid block between visible and
//! cleared, recovered, and (PLC away) writes again within 1 s of its return.
//! A wrong reference (`wrong_reference`) is the exception: it is measured
//! validly by design, so shown means its own alarm 32, within the
//! cross-check's pace (`CrossCheckPace::visible_within`), valid blocks and all.

use super::observer::Seen;
use super::{FaultKind, FaultPlan};
use serde::Serialize;

/// One fault as it happened.
#[derive(Debug, Clone, Serialize)]
pub(super) struct Window {
    pub(super) fault: FaultKind,
    pub(super) injected_ns: u64,
    pub(super) onset_ns: u64,
    pub(super) cleared_ns: u64,
    /// PLC away: when the simulator listened again, and when the first write reached it.
    pub(super) plc_back_ns: u64,
    pub(super) plc_written_ns: u64,
    /// The visibility target: two frame periods, or the cross-check's own
    /// for wrong_reference (`CrossCheckPace::visible_within`).
    pub(super) visible_within_ns: u64,
    pub(super) skipped: Option<String>,
    /// What went wrong that the registers cannot show (e.g. a re-reference
    /// on black frames accepted): the fault fails.
    pub(super) problem: Option<String>,
}

/// One published measurement as the report needs it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Measured {
    /// The frame's sequence number, low 32 bits (as the block's frame_seq).
    pub(super) seq: u32,
    pub(super) t_capture_ns: u64,
    pub(super) valid: bool,
    /// A frame the fault spoilt (`expect_invalid`).
    pub(super) spoilt: bool,
}

/// One line of the report.
#[derive(Debug, Clone, Serialize)]
pub struct FaultRecord {
    pub fault: FaultKind,
    /// Seconds since the campaign started.
    pub injected_s: f64,
    pub lasted_s: f64,
    /// Onset → first block showing the fault, ms and frame periods.
    pub visible_after_ms: Option<f64>,
    pub visible_after_periods: Option<f64>,
    /// The target for `visible_after_ms`: two frame periods, or for
    /// wrong_reference the cross-check's streak at its rate plus one check.
    pub visible_within_ms: f64,
    /// Cleared → first healthy block, ms.
    pub recovered_after_ms: Option<f64>,
    /// Valid measurements of frames this fault spoilt (must be 0).
    pub valid_measurements_of_faulty_frames: u64,
    /// Blocks with valid set seen after the fault was visible and before it
    /// cleared, of frames captured after its onset (must be 0). A valid block
    /// of a frame captured before the onset is a good measurement of a good
    /// frame, still on its way when the alarm rose.
    pub valid_blocks_while_shown: u64,
    /// Measurements of frames captured during the fault, and the valid ones.
    pub measurements: u64,
    pub valid: u64,
    /// PLC away: its return → first write received, ms (target ≤ 1000).
    pub writes_resumed_after_ms: Option<f64>,
    pub skipped: Option<String>,
    /// What went wrong that the registers cannot show.
    pub problem: Option<String>,
    /// stage_error: the failure → the run's end, ms (target ≤ 1000; the
    /// appliance fills it in once it has ended).
    pub run_ended_after_ms: Option<f64>,
    pub ok: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct CampaignReport {
    pub plan: FaultPlan,
    pub frame_period_ms: f64,
    pub faults: Vec<FaultRecord>,
    /// Faults whose every target held / all that were injected.
    pub passed: usize,
    pub injected: usize,
    /// Of the faults whose target is two frame periods (not wrong_reference:
    /// its record holds its own target, `visible_within_ms`).
    pub worst_visible_periods: Option<f64>,
    pub worst_recovery_ms: Option<f64>,
    pub worst_writes_resumed_ms: Option<f64>,
    /// Resident memory at the first fault, at the end, and the most seen (kB).
    pub rss_kb_first: u64,
    pub rss_kb_last: u64,
    pub rss_kb_max: u64,
    /// Resident memory at every fault's start and at the end (kB): flat means no growth.
    pub rss_kb: Vec<u64>,
    pub register_blocks_seen: usize,
    /// Every alarm code and every status bit (by number) the registers
    /// showed during the run, ascending.
    pub alarm_codes_seen: Vec<u16>,
    pub status_bits_seen: Vec<u8>,
}

/// A stage failure must end the run within this (systemd then restarts it).
pub const RUN_END_AFTER_FAILURE_MS: f64 = 1000.0;

impl CampaignReport {
    /// The injected stage failure ended the run `ms` after it happened:
    /// stage_error passes only if that is within `RUN_END_AFTER_FAILURE_MS`.
    pub fn note_run_ended(&mut self, ms: f64) {
        for r in self.faults.iter_mut().filter(|r| r.fault == FaultKind::StageError && r.skipped.is_none()) {
            r.run_ended_after_ms = Some(ms);
            r.ok &= ms <= RUN_END_AFTER_FAILURE_MS;
        }
        self.passed = self.faults.iter().filter(|r| r.ok).count();
    }

    pub fn all_passed(&self) -> bool {
        self.passed == self.injected
    }

    pub fn print(&self) {
        println!(
            "fault injection ({} faults, one every {:.1} s, {:.1} s each):",
            self.injected,
            self.plan.every.as_secs_f64(),
            self.plan.duration.as_secs_f64()
        );
        println!(
            "  {:<17} {:>8} {:>18} {:>13} {:>11} {:>10} {:>6}",
            "fault", "at_s", "visible_ms (per.)", "recovered_ms", "valid_bad", "resumed_ms", "ok"
        );
        let ms = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
        for r in &self.faults {
            let vis = match (r.visible_after_ms, r.visible_after_periods) {
                (Some(m), Some(p)) => format!("{m:.1} ({p:.2})"),
                _ => "-".into(),
            };
            let ok = if r.skipped.is_some() {
                "skip"
            } else if r.ok {
                "yes"
            } else {
                "NO"
            };
            println!(
                "  {:<17} {:>8.1} {:>18} {:>13} {:>11} {:>10} {:>6}",
                r.fault.name(),
                r.injected_s,
                vis,
                ms(r.recovered_after_ms),
                r.valid_measurements_of_faulty_frames + r.valid_blocks_while_shown,
                ms(r.writes_resumed_after_ms),
                ok
            );
            if let Some(why) = &r.skipped {
                println!("      skipped: {why}");
            }
            if let Some(what) = &r.problem {
                println!("      failed: {what}");
            }
            if let Some(ms) = r.run_ended_after_ms {
                println!("      the run ended {ms:.0} ms after the stage failed");
            }
        }
        println!("  alarm codes seen: {:?}; status bits seen: {:?}", self.alarm_codes_seen, self.status_bits_seen);
        println!(
            "  passed {}/{}; worst visible {} periods, worst recovery {} ms, PLC writes resumed after {} ms; RSS {} kB at the first fault, {} kB at the end (max {} kB)",
            self.passed,
            self.injected,
            self.worst_visible_periods.map(|p| format!("{p:.2}")).unwrap_or_else(|| "-".into()),
            ms(self.worst_recovery_ms),
            ms(self.worst_writes_resumed_ms),
            self.rss_kb_first,
            self.rss_kb_last,
            self.rss_kb_max
        );
    }
}

pub(super) fn alarm_codes_seen(seen: &[Seen]) -> Vec<u16> {
    let codes: std::collections::BTreeSet<u16> =
        seen.iter().filter(|s| s.reachable && s.alarm != 0).map(|s| s.alarm).collect();
    codes.into_iter().collect()
}

pub(super) fn status_bits_seen(seen: &[Seen]) -> Vec<u8> {
    let all = seen.iter().filter(|s| s.reachable).fold(0u16, |acc, s| acc | s.status);
    (0..16).filter(|b| all & (1 << b) != 0).collect()
}

/// Hold one fault against the registers and the measurements.
pub(super) fn judge(w: &Window, seen: &[Seen], measured: &[Measured], period_ns: u64, t0_ns: u64) -> FaultRecord {
    let ms = |ns: u64| ns as f64 / 1e6;
    let shows_this = |s: &Seen| match w.fault.own_alarm() {
        Some(a) => s.reachable && s.alarm == a.code(),
        None => s.shows_fault(),
    };
    let visible =
        w.fault.must_be_visible().then(|| seen.iter().find(|s| s.t_ns >= w.onset_ns && shows_this(s))).flatten();
    let visible_after = visible.map(|v| v.t_ns.saturating_sub(w.onset_ns));
    // Recovery: the first healthy block after the fault cleared.
    let recovered = seen.iter().find(|s| s.t_ns >= w.cleared_ns && s.healthy()).map(|s| s.t_ns - w.cleared_ns);
    // A block's frame captured before the onset was a good frame. A frame
    // not found among those captured from a second before: counted against the fault.
    let near: Vec<&Measured> = measured
        .iter()
        .filter(|m| m.t_capture_ns + 1_000_000_000 >= w.onset_ns && m.t_capture_ns < w.cleared_ns)
        .collect();
    let captured_before_onset =
        |seq: u32| near.iter().rev().find(|m| m.seq == seq).is_some_and(|m| m.t_capture_ns < w.onset_ns);
    // Measured validly by design (rt_lost, wrong_reference): nothing to hold against the blocks.
    let valid_blocks_while_shown = match visible.filter(|_| !w.fault.measurement_stays_valid()) {
        Some(v) => seen
            .iter()
            .filter(|s| s.t_ns > v.t_ns && s.t_ns < w.cleared_ns && s.reachable && s.valid)
            .filter(|s| !captured_before_onset(s.frame_seq))
            .count() as u64,
        None => 0,
    };
    let during: Vec<&Measured> =
        measured.iter().filter(|m| m.t_capture_ns >= w.onset_ns && m.t_capture_ns < w.cleared_ns).collect();
    let valid_bad = during.iter().filter(|m| m.valid && m.spoilt).count() as u64;
    let writes_resumed = (w.fault == FaultKind::PlcAway && w.plc_written_ns != 0)
        .then(|| ms(w.plc_written_ns.saturating_sub(w.plc_back_ns)));
    // A failed stage ends the run: it is judged on its end instead (`note_run_ended`).
    let recovered_ok = recovered.is_some() || w.fault == FaultKind::StageError;
    let visible_ok = !w.fault.must_be_visible() || visible_after.is_some_and(|v| v <= w.visible_within_ns);
    let resumed_ok = w.fault != FaultKind::PlcAway || writes_resumed.is_some_and(|m| m <= 1000.0);
    FaultRecord {
        fault: w.fault,
        injected_s: (w.injected_ns.saturating_sub(t0_ns)) as f64 / 1e9,
        lasted_s: (w.cleared_ns.saturating_sub(w.injected_ns)) as f64 / 1e9,
        visible_after_ms: visible_after.map(ms),
        visible_after_periods: visible_after.map(|v| v as f64 / period_ns as f64),
        visible_within_ms: ms(w.visible_within_ns),
        recovered_after_ms: recovered.map(ms),
        valid_measurements_of_faulty_frames: valid_bad,
        valid_blocks_while_shown,
        measurements: during.len() as u64,
        valid: during.iter().filter(|m| m.valid).count() as u64,
        writes_resumed_after_ms: writes_resumed,
        ok: w.skipped.is_none()
            && w.problem.is_none()
            && visible_ok
            && resumed_ok
            && recovered_ok
            && valid_bad == 0
            && valid_blocks_while_shown == 0,
        skipped: w.skipped.clone(),
        problem: w.problem.clone(),
        run_ended_after_ms: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn block(t_ms: u64, valid: bool, alarm: u16) -> Seen {
        Seen {
            t_ns: t_ms * MS,
            reachable: true,
            valid,
            alarm,
            status: valid as u16,
            reason: if valid { 0 } else { 8 },
            heartbeat: t_ms as u16,
            frame_seq: t_ms as u32,
        }
    }

    fn window(fault: FaultKind, onset_ms: u64, cleared_ms: u64) -> Window {
        Window {
            fault,
            injected_ns: onset_ms * MS,
            onset_ns: onset_ms * MS,
            cleared_ns: cleared_ms * MS,
            plc_back_ns: 0,
            plc_written_ns: 0,
            visible_within_ns: 66 * MS,
            skipped: None,
            problem: None,
        }
    }

    #[test]
    fn a_fault_shown_in_time_and_recovered_passes_and_a_late_or_lying_one_fails() {
        let seen = [block(1000, true, 0), block(1040, false, 10), block(2000, false, 10), block(2030, true, 0)];
        let r = judge(&window(FaultKind::CameraStall, 1000, 2000), &seen, &[], 33 * MS, 0);
        assert_eq!(r.visible_after_ms, Some(40.0));
        assert_eq!(r.recovered_after_ms, Some(30.0));
        assert!(r.ok, "{r:?}");
        // Shown only after 3 periods: fails.
        let late = [block(1000, true, 0), block(1100, false, 10), block(2030, true, 0)];
        assert!(!judge(&window(FaultKind::CameraStall, 1000, 2000), &late, &[], 33 * MS, 0).ok);
        // A valid block while the fault is shown: fails.
        let lying = [block(1040, false, 10), block(1500, true, 0), block(1510, false, 10), block(2030, true, 0)];
        let r = judge(&window(FaultKind::BlackFrames, 1000, 2000), &lying, &[], 33 * MS, 0);
        assert_eq!(r.valid_blocks_while_shown, 1);
        assert!(!r.ok);
        // A valid measurement of a spoilt frame: fails.
        let r = judge(
            &window(FaultKind::BlackFrames, 1000, 2000),
            &seen,
            &[measured(1500, 1500, true, true), measured(1600, 1600, false, true)],
            33 * MS,
            0,
        );
        assert_eq!((r.valid_measurements_of_faulty_frames, r.measurements, r.valid), (1, 2, 1));
        assert!(!r.ok);
    }

    /// A measurement of frame `seq` captured at `t_ms`.
    fn measured(seq: u32, t_ms: u64, valid: bool, spoilt: bool) -> Measured {
        Measured { seq, t_capture_ns: t_ms * MS, valid, spoilt }
    }

    /// The block of a measurement: valid, no alarm, its frame number.
    fn of_frame(t_ms: u64, seq: u32) -> Seen {
        Seen { frame_seq: seq, ..block(t_ms, true, 0) }
    }

    #[test]
    fn another_alarm_at_the_onset_is_not_the_fault_and_a_frame_from_before_it_is_no_lie() {
        // A late camera has camera_stalled up when ORB stalls; tracked frames
        // stay valid until the watchdog names the stall (alarm 20) after 45 ms.
        let seen = [
            block(1002, false, 10),
            of_frame(1010, 90),
            of_frame(1030, 91),
            block(1045, false, 20),
            block(2030, true, 0),
        ];
        let frames = [measured(90, 995, true, false), measured(91, 1020, true, false)];
        let r = judge(&window(FaultKind::StageStall, 1000, 2000), &seen, &frames, 33 * MS, 0);
        assert_eq!(r.visible_after_ms, Some(45.0));
        assert_eq!(r.valid_blocks_while_shown, 0);
        assert!(r.ok, "{r:?}");
        // A camera stall shown at once (the camera was already late): the
        // valid block of the frame captured just before the stall is no lie...
        let seen = [block(1001, false, 10), of_frame(1010, 90), block(1060, false, 10), block(2030, true, 0)];
        let r = judge(&window(FaultKind::CameraStall, 1000, 2000), &seen, &frames, 33 * MS, 0);
        assert_eq!((r.visible_after_ms, r.valid_blocks_while_shown), (Some(1.0), 0));
        assert!(r.ok, "{r:?}");
        // ...but one of a frame captured during the fault is.
        let seen = [block(1001, false, 10), of_frame(1030, 91), block(1060, false, 10), block(2030, true, 0)];
        let r = judge(&window(FaultKind::CameraStall, 1000, 2000), &seen, &frames, 33 * MS, 0);
        assert_eq!(r.valid_blocks_while_shown, 1);
        assert!(!r.ok);
        // A stall that only ever shows someone else's alarm is not visible.
        let seen = [block(1002, false, 10), block(1500, false, 10), block(2030, true, 0)];
        let r = judge(&window(FaultKind::StageStall, 1000, 2000), &seen, &frames, 33 * MS, 0);
        assert_eq!(r.visible_after_ms, None);
        assert!(!r.ok);
    }

    #[test]
    fn a_wrong_reference_is_judged_on_alarm_32_within_the_cross_checks_pace_and_stays_valid() {
        let a32 = crate::messages::AlarmCode::ClassifierDisagrees.code();
        let status_32 = |t_ms| Seen { status: 1 | 1 << 9 | 1 << 15, ..block(t_ms, true, a32) };
        let seen = [block(1000, true, 0), block(2000, true, 0), status_32(2900), status_32(4000), block(5500, true, 0)];
        let mut w = window(FaultKind::WrongReference, 1000, 4500);
        w.visible_within_ns = 1000 * MS;
        let r = judge(&w, &seen, &[], 33 * MS, 0);
        assert_eq!((r.visible_after_ms, r.valid_blocks_while_shown, r.visible_within_ms), (Some(1900.0), 0, 1000.0));
        assert!(!r.ok, "shown after 1.9 s, the target 1 s: {r:?}");
        w.visible_within_ns = 2000 * MS;
        let r = judge(&w, &seen, &[], 33 * MS, 0);
        assert!(r.ok, "{r:?}");
        assert_eq!(alarm_codes_seen(&seen), [a32]);
        assert_eq!(status_bits_seen(&seen), [0, 9, 15]);
    }

    #[test]
    fn plc_away_is_judged_on_the_writes_resuming() {
        let seen = [block(1000, true, 0), block(7000, true, 0)];
        let mut w = window(FaultKind::PlcAway, 1000, 6000);
        w.plc_back_ns = 6000 * MS;
        w.plc_written_ns = 6300 * MS;
        let r = judge(&w, &seen, &[], 33 * MS, 0);
        assert_eq!(r.writes_resumed_after_ms, Some(300.0));
        assert!(r.ok, "{r:?}");
        w.plc_written_ns = 7500 * MS;
        assert!(!judge(&w, &seen, &[], 33 * MS, 0).ok);
    }
}
