//! The watchdog: every few milliseconds it looks at each stage's heartbeat and
//! at the capture count, and decides the alarm the PLC sees. A stalled stage
//! (no heartbeat) or a silent camera (no frame) for `SILENT_PERIODS` raises
//! its alarm, so the PLC sees it within two frame periods; the
//! measurement then goes stale, and the PLC writer sends it invalid. When the
//! fault clears, the alarm clears by itself.

use crate::messages::AlarmCode;
use crate::messages::{StageId, STAGE_COUNT};
use crate::supervisor::health::{StageHealth, SOURCE_BAD_FRAME, SOURCE_DISCONNECTED};
use crate::telemetry::accounting::Accounting;
use std::sync::atomic::Ordering;

/// The watchdog's verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Health {
    pub alarm: AlarmCode,
    /// The stage that stalled, when `alarm` is StageStalled.
    pub stalled_stage: Option<StageId>,
}

impl Health {
    pub fn healthy(&self) -> bool {
        self.alarm == AlarmCode::None
    }
    pub fn describe(&self) -> String {
        match (self.alarm, self.stalled_stage) {
            (AlarmCode::None, _) => "healthy".into(),
            (AlarmCode::StageStalled, Some(s)) => format!("stage {s} stalled"),
            (AlarmCode::StageFailed, Some(s)) => format!("stage {s} failed"),
            (a, _) => a.name().replace('_', " "),
        }
    }
}

/// How long the camera may take to deliver its first frame.
pub const STARTUP_GRACE_NS: u64 = 2_000_000_000;

/// A stage without a heartbeat, or a camera without a frame, for this many
/// frame periods is at fault: half a period late is far beyond any camera's
/// jitter or a stage's loop, and it leaves room (the check tick, the block
/// write) to show the fault within two periods of its onset.
pub const SILENT_PERIODS: f64 = 1.5;

pub struct Watchdog {
    /// A stage or the camera silent for longer than this is a fault (ns).
    limit_ns: u64,
    last_captured: u64,
    last_capture_change_ns: u64,
    /// Stages that run in this pipeline (the others never beat).
    watched: [bool; STAGE_COUNT],
}

impl Watchdog {
    /// `period_ns`: the camera's frame period; faults are raised after
    /// `periods` of them (`SILENT_PERIODS` in the appliance), but never sooner than `floor_ns`
    /// (a stage's loop between beats). A stage waiting on an empty input
    /// (`Shared::waiting`) is never stalled.
    pub fn new(period_ns: u64, periods: f64, floor_ns: u64, watched: [bool; STAGE_COUNT], now_ns: u64) -> Self {
        Watchdog {
            limit_ns: ((period_ns as f64 * periods) as u64).max(floor_ns),
            last_captured: 0,
            last_capture_change_ns: now_ns,
            watched,
        }
    }

    pub fn limit_ns(&self) -> u64 {
        self.limit_ns
    }

    /// One look at the pipeline.
    pub fn check(&mut self, health: &StageHealth, accounting: &Accounting, now_ns: u64) -> Health {
        if let Some(stage) = health.failed_stage() {
            return Health { alarm: AlarmCode::StageFailed, stalled_stage: Some(stage) };
        }
        let captured = accounting.snapshot_captured();
        if captured != self.last_captured {
            self.last_captured = captured;
            self.last_capture_change_ns = now_ns;
        }
        for s in StageId::ALL {
            if !self.watched[s]
                || s == StageId::Capture
                || s == StageId::Writer
                || health.done[s].load(Ordering::Acquire)
            {
                continue;
            }
            // A stage blocked on an empty input is idle: its beat may be old.
            if health.waiting[s].load(Ordering::Acquire) {
                continue;
            }
            let beat = health.heartbeat_ns[s].load(Ordering::Relaxed);
            if beat != 0 && now_ns.saturating_sub(beat) > self.limit_ns {
                return Health { alarm: AlarmCode::StageStalled, stalled_stage: Some(s) };
            }
        }
        // Before the first frame the camera gets a start-up grace (a camera
        // takes a moment to stream); after it, the same limit as the stages.
        let camera_limit = if captured == 0 { self.limit_ns.max(STARTUP_GRACE_NS) } else { self.limit_ns };
        if now_ns.saturating_sub(self.last_capture_change_ns) > camera_limit {
            let gone = health.source_state.load(Ordering::Relaxed) == SOURCE_DISCONNECTED;
            return Health {
                alarm: if gone { AlarmCode::CameraLost } else { AlarmCode::CameraStalled },
                stalled_stage: None,
            };
        }
        // Frames come, but the newest one was unusable.
        if health.source_state.load(Ordering::Relaxed) == SOURCE_BAD_FRAME {
            return Health { alarm: AlarmCode::CameraBadFrames, stalled_stage: None };
        }
        Health { alarm: AlarmCode::None, stalled_stage: None }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What the watchdog reads, as the stages and telemetry fill it.
    #[derive(Default)]
    struct Shared {
        health: StageHealth,
        accounting: Accounting,
    }

    const MS: u64 = 1_000_000;

    fn watched() -> [bool; STAGE_COUNT] {
        let mut w = [false; STAGE_COUNT];
        for s in [StageId::Capture, StageId::Undistort, StageId::Orb, StageId::Match, StageId::Pose] {
            w[s] = true;
        }
        w
    }

    fn beat_all(sh: &Shared, t: u64) {
        for s in 0..STAGE_COUNT {
            sh.health.heartbeat_ns[s].store(t, Ordering::Relaxed);
        }
    }

    #[test]
    fn a_stalled_stage_is_named_within_two_periods_and_clears_by_itself() {
        let sh = Shared::default();
        let t0 = 1_000 * MS;
        let mut w = Watchdog::new(33 * MS, 2.0, 25 * MS, watched(), t0);
        assert_eq!(w.limit_ns(), 66 * MS);
        let mut t = t0;
        for _ in 0..10 {
            t += 33 * MS;
            sh.accounting.captured();
            beat_all(&sh, t);
            assert!(w.check(&sh.health, &sh.accounting, t).healthy());
        }
        // ORB stops beating; everything else goes on.
        let stuck = t;
        for k in 1..=3u64 {
            t += 33 * MS;
            sh.accounting.captured();
            beat_all(&sh, t);
            sh.health.heartbeat_ns[StageId::Orb].store(stuck, Ordering::Relaxed);
            let h = w.check(&sh.health, &sh.accounting, t);
            if k < 3 {
                assert!(h.healthy(), "after {k} periods: {h:?}");
            } else {
                assert_eq!(h, Health { alarm: AlarmCode::StageStalled, stalled_stage: Some(StageId::Orb) });
                assert_eq!(h.describe(), "stage orb stalled");
            }
        }
        t += 33 * MS;
        sh.accounting.captured();
        beat_all(&sh, t);
        assert!(w.check(&sh.health, &sh.accounting, t).healthy(), "recovers when the stage beats again");
    }

    #[test]
    fn a_silent_camera_raises_camera_stalled_and_recovers() {
        let sh = Shared::default();
        let t0 = 5 * MS;
        let mut w = Watchdog::new(33 * MS, 2.0, 25 * MS, watched(), t0);
        let mut t = t0;
        sh.accounting.captured();
        beat_all(&sh, t);
        assert!(w.check(&sh.health, &sh.accounting, t).healthy());
        for _ in 0..3 {
            t += 33 * MS;
            beat_all(&sh, t); // stages idle but alive; no new frame
        }
        assert_eq!(w.check(&sh.health, &sh.accounting, t).alarm, AlarmCode::CameraStalled);
        sh.accounting.captured();
        assert!(w.check(&sh.health, &sh.accounting, t + MS).healthy());
    }

    #[test]
    fn the_camera_gets_a_start_up_grace_before_its_first_frame() {
        let sh = Shared::default();
        let mut w = Watchdog::new(33 * MS, 2.0, 25 * MS, watched(), 0);
        beat_all(&sh, 500 * MS);
        assert!(
            w.check(&sh.health, &sh.accounting, 500 * MS).healthy(),
            "no alarm while the first frame is on its way"
        );
        beat_all(&sh, STARTUP_GRACE_NS + MS);
        assert_eq!(w.check(&sh.health, &sh.accounting, STARTUP_GRACE_NS + MS).alarm, AlarmCode::CameraStalled);
    }

    #[test]
    fn a_corrupt_frame_raises_camera_bad_frames_until_a_good_one_comes() {
        let sh = Shared::default();
        let mut w = Watchdog::new(33 * MS, 2.0, 25 * MS, watched(), 0);
        sh.accounting.captured();
        beat_all(&sh, 10 * MS);
        sh.health.source_state.store(SOURCE_BAD_FRAME, Ordering::Relaxed);
        assert_eq!(w.check(&sh.health, &sh.accounting, 10 * MS).alarm, AlarmCode::CameraBadFrames);
        sh.health.source_state.store(crate::supervisor::health::SOURCE_OK, Ordering::Relaxed);
        assert!(w.check(&sh.health, &sh.accounting, 11 * MS).healthy());
    }

    #[test]
    fn a_stage_waiting_on_an_empty_input_is_idle_not_stalled() {
        let sh = Shared::default();
        let mut w = Watchdog::new(33 * MS, 2.0, 25 * MS, watched(), 0);
        sh.accounting.captured();
        beat_all(&sh, 100 * MS);
        // ORB's last beat is 90 ms old, but it is blocked on its input: healthy.
        sh.health.heartbeat_ns[StageId::Orb].store(10 * MS, Ordering::Relaxed);
        sh.health.waiting[StageId::Orb].store(true, Ordering::Release);
        assert!(w.check(&sh.health, &sh.accounting, 100 * MS).healthy());
        // The same old beat while it works (not waiting): stalled.
        sh.health.waiting[StageId::Orb].store(false, Ordering::Release);
        assert_eq!(w.check(&sh.health, &sh.accounting, 100 * MS).stalled_stage, Some(StageId::Orb));
    }

    #[test]
    fn finished_stages_and_unused_ones_are_not_watched() {
        let sh = Shared::default();
        let mut w = Watchdog::new(33 * MS, 2.0, 25 * MS, watched(), 0);
        sh.accounting.captured();
        beat_all(&sh, 100 * MS);
        sh.health.heartbeat_ns[StageId::Pose].store(1, Ordering::Relaxed);
        sh.health.done[StageId::Pose].store(true, Ordering::Release);
        sh.health.heartbeat_ns[StageId::Track].store(1, Ordering::Relaxed);
        assert!(w.check(&sh.health, &sh.accounting, 110 * MS).healthy());
    }
}
