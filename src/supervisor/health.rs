//! What the stages tell the supervisor about themselves, and the alarm the
//! application latched: atomics only, written by the stage threads without
//! waiting, read by the watchdog.

use crate::messages::{AlarmCode, StageId, STAGE_COUNT};
use crate::rt::clock::monotonic_ns;
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU64, AtomicU8, Ordering};

/// What the camera last said (`StageHealth::source_state`).
pub const SOURCE_OK: u8 = 0;
/// The last read timed out.
pub const SOURCE_TIMEOUT: u8 = 1;
/// The device is gone.
pub const SOURCE_DISCONNECTED: u8 = 2;
/// The last frame it delivered was corrupt (alarm 12 until a good one comes).
pub const SOURCE_BAD_FRAME: u8 = 3;

/// Each stage's signs of life.
#[derive(Default)]
pub struct StageHealth {
    /// Last time (monotonic ns) each stage's loop came round.
    pub heartbeat_ns: [AtomicU64; STAGE_COUNT],
    /// The stage is blocked on an empty input: idle, not stalled.
    pub waiting: [AtomicBool; STAGE_COUNT],
    /// The stage has sent its last message and ended.
    pub done: [AtomicBool; STAGE_COUNT],
    /// A stage failed to start or died; the others stop.
    pub failed: AtomicBool,
    /// Fault injection (`--inject-faults`): the stage stops, as if stuck,
    /// until this monotonic time (ns; 0 = never). One load per loop.
    pub stall_until_ns: [AtomicU64; STAGE_COUNT],
    /// What the camera last said (`SOURCE_*`): the watchdog tells a silent
    /// camera from one that is gone.
    pub source_state: AtomicU8,
    /// The first stage whose loop failed (an error or a panic), as
    /// `StageId::index() + 1`; 0: none.
    failed_stage: AtomicU8,
    /// When (monotonic ns) the first stage failed; 0: none did.
    failed_at_ns: AtomicU64,
    /// Fault injection (`stage_error`): the stage's next turn fails with an error.
    pub inject_error: [AtomicBool; STAGE_COUNT],
    /// Fault injection (`slow_stage`): until this monotonic time (ns; 0 =
    /// never) the stage takes `slow_by_ns` longer per frame, beating.
    pub slow_until_ns: [AtomicU64; STAGE_COUNT],
    pub slow_by_ns: AtomicU64,
}

impl StageHealth {
    pub fn beat(&self, stage: StageId) {
        self.heartbeat_ns[stage].store(monotonic_ns(), Ordering::Relaxed);
    }

    pub fn finished(&self, stage: StageId) -> bool {
        self.done[stage].load(Ordering::Acquire)
    }

    pub fn has_failed(&self) -> bool {
        self.failed.load(Ordering::Relaxed)
    }

    /// `stage` failed while running: every stage stops, the watchdog raises
    /// stage_failed naming the first stage that failed.
    pub fn fail(&self, stage: StageId) {
        let first = self.failed_stage.compare_exchange(0, stage.index() as u8 + 1, Ordering::AcqRel, Ordering::Acquire);
        if first.is_ok() {
            self.failed_at_ns.store(monotonic_ns(), Ordering::Release);
        }
        self.failed.store(true, Ordering::SeqCst);
    }

    /// When the first stage failed (monotonic ns), if one did.
    pub fn failed_at_ns(&self) -> Option<u64> {
        Some(self.failed_at_ns.load(Ordering::Acquire)).filter(|&t| t != 0)
    }

    /// The first stage that failed while running, if one did.
    pub fn failed_stage(&self) -> Option<StageId> {
        let v = self.failed_stage.load(Ordering::Acquire) as usize;
        v.checked_sub(1).map(|i| StageId::ALL[i])
    }
}

/// An alarm the application raised that stays until the PLC acknowledges
/// alarms (command 2), e.g. a failed re-reference. The supervisor shows it
/// while the watchdog has nothing worse.
#[derive(Default)]
pub struct LatchedAlarm(AtomicU16);

impl LatchedAlarm {
    /// Raise `alarm` until acknowledged.
    pub fn latch(&self, alarm: AlarmCode) {
        self.0.store(alarm.code(), Ordering::Release);
    }

    /// Clear `alarm` if it is the one latched.
    pub fn clear(&self, alarm: AlarmCode) {
        let _ = self.0.compare_exchange(alarm.code(), 0, Ordering::AcqRel, Ordering::Acquire);
    }

    /// PLC command 2.
    pub fn acknowledge(&self) {
        self.0.store(0, Ordering::Release);
    }

    /// The alarm latched now (`AlarmCode::None`: none).
    pub fn current(&self) -> AlarmCode {
        AlarmCode::from_code(self.0.load(Ordering::Acquire)).unwrap_or(AlarmCode::None)
    }
}
