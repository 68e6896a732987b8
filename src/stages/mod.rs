//! The stage threads, one short loop per file: capture → undistort → orb →
//! match/NMS → pose, and track between keyframes (the PLC writer is in
//! crate::plc). Each loop takes its input, calls the measurement library
//! (crate::measure) and sends its output on. This file holds what the loops
//! have in common: waiting for input, stamping and accounting frames.

pub mod capture;
pub mod error;
pub mod matcher;
pub mod orb;
pub mod pose;
pub mod shared;
pub mod track;
pub mod undistort;

pub use crate::telemetry::stage_report::StageReport;
pub use error::{StageError, StageFailed};
pub use shared::{Budgets, Control, PoseReference, ReferenceHandoffs, Shared};

use crate::messages::{DropReason, FrameHeader, MatchSet, StageId};
use crate::rt::channel::{Receive, Rx};
use crate::rt::clock::monotonic_ns;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use std::fmt::Debug;
use std::sync::atomic::Ordering;
use std::sync::Barrier;
use std::time::Duration;

/// A stage loop's result: `StageError` inside the loop, `StageFailed` (the stage named) out of `guarded`.
pub type Result<T, E = StageError> = std::result::Result<T, E>;

/// What every stage thread is started with: the state the stages share,
/// the channel names of this instance, the reference swaps on offer, and
/// the barrier they all meet at before the first frame.
#[derive(Clone)]
pub struct StageContext {
    pub shared: std::sync::Arc<Shared>,
    pub links: crate::rt::channel::Links,
    pub handoffs: std::sync::Arc<ReferenceHandoffs>,
    pub barrier: std::sync::Arc<Barrier>,
}

/// How long a stage waits on its input before it looks at the stop flags
/// again. While it waits its `Shared::waiting` flag is up: an idle stage is
/// not a stalled one, so the watchdog does not need a heartbeat from it and
/// the wait can be long (a stage waking every few ms to beat would spend CPU
/// for nothing: the orb and match stages idle between keyframes).
/// It bounds how long a stage takes to see that its upstream stopped.
pub const IDLE_WAIT: Duration = Duration::from_millis(100);

/// Why an image arriving at `stage` must be dropped, if it must: older than
/// the stage's budget, or not a whole frame of `want_len` bytes. The caller
/// counts the reason and moves on to the next frame.
pub fn unusable_image(
    shared: &Shared,
    stage: StageId,
    hdr: &FrameHeader,
    now_ns: u64,
    got_len: usize,
    want_len: usize,
) -> Option<DropReason> {
    if is_stale(shared, stage, hdr, now_ns) {
        Some(DropReason::Stale)
    } else if got_len != want_len {
        Some(DropReason::SourceError)
    } else {
        None
    }
}

/// A frame this stage cannot pass on (stale, no features, next queue full,
/// ...): sent to the pose stage as an empty set marked with `why` on `tx`
/// (a publisher on the merged "matches" link), so the PLC gets an invalid
/// measurement with the reason for this very frame instead of keeping the
/// previous value. The pose stage counts it; a marker that finds the pose
/// stage's queue full is counted here. A dropped keyframe asks for another.
pub fn forward_drop(
    tx: &crate::rt::channel::Tx<MatchSet, ()>,
    shared: &Shared,
    hdr: &FrameHeader,
    why: DropReason,
) -> Result<()> {
    if hdr.kind == crate::messages::FRAME_KIND_KEYFRAME {
        shared.control.want_keyframe_after(hdr.seq);
    }
    let mut out = tx.loan_zeroed()?;
    out.payload_mut().hdr = FrameHeader { drop_reason: why as u8, ..*hdr };
    if !tx.delivered(out.send())? {
        shared.accounting.dropped(why);
    }
    Ok(())
}

/// Is this frame already too old for `stage`? (Counted by the caller.)
pub fn is_stale(shared: &Shared, stage: StageId, hdr: &FrameHeader, now_ns: u64) -> bool {
    now_ns.saturating_sub(hdr.t_capture_ns) > shared.budgets.stale_after_us[stage] * 1000
}

/// The next input sample, or None when the upstream stage is done and its
/// queue is empty (time for this stage to finish). Beats the heartbeat.
pub fn next_input<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static>(
    rx: &Rx<P, H>,
    shared: &Shared,
    stage: StageId,
    upstream: StageId,
) -> Result<Option<Sample<ipc::Service, P, H>>>
where
    Subscriber<ipc::Service, P, H>: Receive<P, H>,
{
    next_input_from(rx, shared, stage, &[upstream])
}

/// `next_input` for a link several upstream stages publish into: None only
/// when all of them are done and the queue is empty.
pub fn next_input_from<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static>(
    rx: &Rx<P, H>,
    shared: &Shared,
    stage: StageId,
    upstreams: &[StageId],
) -> Result<Option<Sample<ipc::Service, P, H>>>
where
    Subscriber<ipc::Service, P, H>: Receive<P, H>,
{
    loop {
        stall_if_injected(shared, stage);
        if shared.health.inject_error[stage].swap(false, Ordering::AcqRel) {
            return Err(StageError::Injected);
        }
        shared.health.beat(stage);
        shared.health.waiting[stage].store(true, Ordering::Release);
        let got = rx.recv(IDLE_WAIT);
        // Beat before the flag drops: the watchdog never sees a busy stage with an old beat.
        shared.health.beat(stage);
        shared.health.waiting[stage].store(false, Ordering::Release);
        if let Some(s) = got? {
            slow_if_injected(shared, stage);
            return Ok(Some(s));
        }
        if upstreams.iter().all(|&u| shared.health.finished(u)) || shared.health.has_failed() {
            // The upstream stage sent its last sample before raising its flag.
            return Ok(rx.recv(Duration::ZERO)?);
        }
    }
}

/// Runs a stage's loop so that its failure is loud and stops the run: an
/// error or a panic is logged once with the stage, marks it failed (the
/// watchdog raises stage_failed, every other stage stops after what it has
/// in hand) and ends it as finished, so no stage waits on it.
pub fn guarded<T>(shared: &Shared, stage: StageId, body: impl FnOnce() -> Result<T>) -> Result<T, StageFailed> {
    let error = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(body)) {
        Ok(Ok(v)) => return Ok(v),
        Ok(Err(e)) => e,
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic without a message".into());
            StageError::Panicked { message: what }
        }
    };
    // A stage that only stops because another one failed is not the cause.
    if !shared.health.has_failed() {
        shared.health.fail(stage);
        tracing::error!("the {} stage failed: {}", stage.name(), error::chain(&error));
    }
    finish(shared, stage);
    Err(StageFailed { stage, source: error })
}

/// A stall injected by `--inject-faults`: sleep (without a heartbeat) until it ends.
fn stall_if_injected(shared: &Shared, stage: StageId) {
    let until = shared.health.stall_until_ns[stage].load(Ordering::Relaxed);
    while until != 0 && monotonic_ns() < until && !shared.should_stop() {
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// A slow stage injected by `--inject-faults slow_stage`: the frame in hand
/// takes `slow_by_ns` longer, with heartbeats (slow, not stuck).
fn slow_if_injected(shared: &Shared, stage: StageId) {
    let until = shared.health.slow_until_ns[stage].load(Ordering::Relaxed);
    if until == 0 || monotonic_ns() >= until {
        return;
    }
    let done = monotonic_ns() + shared.health.slow_by_ns.load(Ordering::Relaxed);
    while monotonic_ns() < done && !shared.should_stop() {
        shared.health.beat(stage);
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Create ports, then wait for every stage to be ready (so no early frame is
/// sent to a subscriber that does not exist yet). A stage that fails to set up
/// still meets the others at the barrier, then everyone stops.
pub fn start_together<T>(shared: &Shared, barrier: &Barrier, setup: impl FnOnce() -> Result<T>) -> Result<T> {
    let r = setup();
    if r.is_err() {
        shared.health.failed.store(true, Ordering::SeqCst);
    }
    barrier.wait();
    let v = r?;
    if shared.health.failed.load(Ordering::SeqCst) {
        return Err(StageError::PeerFailedToStart);
    }
    Ok(v)
}

/// Mark the stage finished (its last sample is sent).
pub fn finish(shared: &Shared, stage: StageId) {
    shared.health.done[stage].store(true, Ordering::Release);
}
