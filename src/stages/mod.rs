//! The pipeline's stages, one file each: capture → undistort → orb →
//! match/NMS → pose (→ PLC writer, in crate::plc). Each file holds the stage's
//! processing (plain structs, also used single-threaded by `tiltcam eval`) and
//! its thread loop. This file holds what the loops share.

pub mod capture;
pub mod chain;
pub mod filter;
pub mod keyframe;
pub mod lk;
pub mod lk_frame;
pub mod matcher;
pub mod orb;
pub mod pose;
pub mod prior;
pub mod refine;
pub mod track;
pub mod undistort;

use crate::messages::Measurement;
use crate::messages::{DropReason, FrameHeader, MatchSet, StageId, STAGE_COUNT};
use crate::rt::channel::{Receive, Rx};
use crate::rt::clock::monotonic_ns;
use crate::rt::latest::Latest;
use crate::supervisor::Accounting;
use anyhow::Result;
use hdrhistogram::Histogram;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use std::fmt::Debug;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Barrier;
use std::time::Duration;

/// How long a stage waits on its input before it looks at the stop flags
/// again. While it waits its `Shared::waiting` flag is up: an idle stage is
/// not a stalled one, so the watchdog does not need a heartbeat from it and
/// the wait can be long. (Waking every 5 ms to beat cost an idle stage ~3 ms
/// of CPU a second: the orb and match stages between keyframes, 30 fps demo.)
/// It bounds how long a stage takes to see that its upstream stopped.
pub const IDLE_WAIT: Duration = Duration::from_millis(100);

/// Frame-age budgets: a frame older than `stale_after_us[stage]` (capture →
/// arrival at that stage) is dropped as stale instead of processed late.
#[derive(Debug, Clone, Copy)]
pub struct Budgets {
    pub stale_after_us: [u64; STAGE_COUNT],
}

impl Default for Budgets {
    fn default() -> Self {
        Budgets { stale_after_us: [200_000; STAGE_COUNT] }
    }
}

/// What every stage thread can see. Only atomics and lock-free structures:
/// no stage ever waits on another through this.
pub struct Shared {
    /// Set to stop the capture stage; the others drain and stop after it.
    pub stop: AtomicBool,
    /// A stage sets its flag when it has sent its last message.
    pub done: [AtomicBool; STAGE_COUNT],
    /// A stage failed to start or died; the others stop.
    pub failed: AtomicBool,
    /// Last time (monotonic ns) each stage's loop came round.
    pub heartbeat_ns: [AtomicU64; STAGE_COUNT],
    /// The stage is blocked on an empty input (`next_input`): idle, not stalled.
    pub waiting: [AtomicBool; STAGE_COUNT],
    pub accounting: Accounting,
    /// Newest measurement, for the PLC writer.
    pub latest: std::sync::Arc<Latest<Measurement>>,
    /// Optional copy of every measurement for the demo's live view (never blocks: `try_send`).
    pub tap: Option<crossbeam::channel::Sender<Measurement>>,
    pub budgets: Budgets,
    /// Keyframe policy feedback: 0 = tracking may go on; otherwise the
    /// smallest frame seq a keyframe must have to satisfy the request (set by
    /// the track and pose stages when tracks degrade, cleared by the pose
    /// stage on a valid keyframe). The capture stage reads it per frame.
    pub keyframe_wanted: AtomicU64,
    /// One-shot request (PLC command 3): the next captured frame is a keyframe.
    pub force_keyframe: AtomicBool,
    /// Fault injection (`--inject-faults`): the stage stops, as if stuck,
    /// until this monotonic time (ns; 0 = never). One load per loop.
    pub stall_until_ns: [AtomicU64; STAGE_COUNT],
    /// What the camera last said (`SOURCE_*`): the watchdog tells a silent
    /// camera from one that is gone.
    pub source_state: std::sync::atomic::AtomicU8,
    /// The reference epoch new frames are measured against: +1 per
    /// re-reference, published after every stage's new state is on offer
    /// (`pipeline::Running::install_reference`). The capture stage stamps it
    /// on each frame; the first frame of a new epoch is a keyframe.
    pub reference_epoch: std::sync::atomic::AtomicU32,
    /// The newest reference epoch the pose stage has measured validly: a
    /// re-reference is done when this reaches its epoch.
    pub measured_epoch: std::sync::atomic::AtomicU32,
    /// One keyframe's image and pose, for teaching the reference live.
    pub snapshot: crate::reference::live::Snapshot,
    /// An alarm the application raised that stays until the PLC
    /// acknowledges alarms (command 2), e.g. a failed re-reference; the
    /// supervisor shows it while the watchdog has nothing worse. 0 = none.
    pub latched_alarm: std::sync::atomic::AtomicU16,
    /// Interval histograms for the periodic reports: each stage takes its
    /// recorder once (`StageReport::with_intervals`), the reporter the collectors.
    pub intervals: crate::telemetry::interval::RunIntervals,
    /// The newest valid pose, from the pose stage to the keyframe stages
    /// upstream (`prior.rs`): never waits, never allocates.
    pub prior: Latest<prior::PriorPose>,
}

/// Where the stages find their state for a new reference (re-reference while
/// running), built off their threads by `pipeline::Running::install_reference`:
/// each stage takes its part with the first frame of the new epoch.
#[derive(Default)]
pub struct ReferenceHandoffs {
    /// The match stage: the reference and a matcher over its descriptors.
    pub matcher: crate::rt::handoff::Handoff<(std::sync::Arc<crate::reference::ReferenceKeyframe>, matcher::Matcher)>,
    /// The track stage: what follows the platform on the new reference.
    pub tracker: crate::rt::handoff::Handoff<track::Follower>,
    /// The pose stage: the level and the keyframe measurer (its refiner's grid).
    pub pose: crate::rt::handoff::Handoff<PoseReference>,
    /// The ORB stage: where keyframe features can match.
    pub orb_bounds: crate::rt::handoff::Handoff<Option<[u32; 4]>>,
}

/// What the pose stage holds of a reference.
pub struct PoseReference {
    /// The level rotation tilt is measured from.
    pub level: nalgebra::Rotation3<f64>,
    pub keyframes: keyframe::KeyframeMeasurer,
}

impl ReferenceHandoffs {
    /// Is a swap still being taken up by some stage?
    pub fn pending(&self) -> bool {
        self.matcher.pending() || self.tracker.pending() || self.pose.pending() || self.orb_bounds.pending()
    }

    /// Drop what the stages retired (on the caller's thread).
    pub fn collect(&self) {
        self.matcher.collect();
        self.tracker.collect();
        self.pose.collect();
        self.orb_bounds.collect();
    }

    /// Take back offers no stage took (an abandoned swap).
    pub fn withdraw(&self) {
        self.matcher.withdraw();
        self.tracker.withdraw();
        self.pose.withdraw();
        self.orb_bounds.withdraw();
    }
}

/// `Shared::source_state`: frames arrive; the last call timed out; the device is gone.
pub const SOURCE_OK: u8 = 0;
pub const SOURCE_TIMEOUT: u8 = 1;
pub const SOURCE_DISCONNECTED: u8 = 2;

impl Shared {
    pub fn new(budgets: Budgets, tap: Option<crossbeam::channel::Sender<Measurement>>) -> Self {
        Shared {
            stop: AtomicBool::new(false),
            done: Default::default(),
            failed: AtomicBool::new(false),
            heartbeat_ns: Default::default(),
            waiting: Default::default(),
            accounting: Accounting::default(),
            latest: std::sync::Arc::new(Latest::new(Measurement::default())),
            tap,
            budgets,
            // Nothing is seeded at start: the first frame must be a keyframe.
            keyframe_wanted: AtomicU64::new(1),
            force_keyframe: AtomicBool::new(false),
            stall_until_ns: Default::default(),
            source_state: Default::default(),
            reference_epoch: std::sync::atomic::AtomicU32::new(1),
            measured_epoch: Default::default(),
            latched_alarm: Default::default(),
            snapshot: Default::default(),
            intervals: crate::telemetry::interval::RunIntervals::new(monotonic_ns()),
            prior: Latest::new(prior::PriorPose::default()),
        }
    }

    /// The newest prior pose, if frame `hdr` may be guided by it (fresh:
    /// at most `max_age_frames` older, the same reference epoch).
    pub fn prior_for(&self, hdr: &FrameHeader, max_age_frames: u64) -> Option<prior::PriorPose> {
        self.prior.newer_than(0).map(|(_, p)| p).filter(|p| p.usable_for(hdr.seq, hdr.ref_epoch, max_age_frames))
    }

    /// Tracking cannot go on after frame `seq`: a later frame must be a keyframe.
    pub fn want_keyframe_after(&self, seq: u64) {
        self.keyframe_wanted.fetch_max(seq + 1, Ordering::AcqRel);
    }

    /// A valid keyframe `seq` seeded the tracks: requests it satisfies are done.
    pub fn keyframe_done(&self, seq: u64) {
        let _ = self
            .keyframe_wanted
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |w| (w != 0 && w <= seq).then_some(0));
    }

    /// Must frame `seq` be a keyframe (policy feedback or the PLC's command),
    /// when the newest keyframe issued so far is `last_key`? A request that a
    /// keyframe in flight already answers waits for that keyframe's outcome:
    /// more keyframes while the first is still measured only add load (and a
    /// failed one asks again). After `KEYFRAME_REISSUE_FRAMES` without an
    /// answer the request is issued again, in case its answer was lost.
    pub fn keyframe_needed(&self, seq: u64, last_key: u64) -> bool {
        let forced = self.force_keyframe.swap(false, Ordering::AcqRel);
        let wanted = self.keyframe_wanted.load(Ordering::Acquire);
        forced || (wanted != 0 && (last_key < wanted || seq >= last_key + KEYFRAME_REISSUE_FRAMES))
    }

    /// Raise `alarm` until acknowledged.
    pub fn latch_alarm(&self, alarm: crate::messages::AlarmCode) {
        self.latched_alarm.store(alarm.code(), Ordering::Release);
    }

    /// Clear `alarm` if it is the one latched.
    pub fn clear_alarm(&self, alarm: crate::messages::AlarmCode) {
        let _ = self.latched_alarm.compare_exchange(alarm.code(), 0, Ordering::AcqRel, Ordering::Acquire);
    }

    /// PLC command 2.
    pub fn acknowledge_alarms(&self) {
        self.latched_alarm.store(0, Ordering::Release);
    }

    pub fn beat(&self, stage: StageId) {
        self.heartbeat_ns[stage].store(monotonic_ns(), Ordering::Relaxed);
    }

    pub fn should_stop(&self) -> bool {
        self.stop.load(Ordering::Relaxed) || self.failed.load(Ordering::Relaxed)
    }
}

/// Latency of one stage: service time (in → out) and queue wait (previous
/// stage out → this stage in), in µs. Histograms are created once; recording
/// never allocates (values beyond the range saturate).
pub struct StageReport {
    pub stage: StageId,
    pub service_us: Histogram<u64>,
    pub wait_us: Histogram<u64>,
    pub frames: u64,
    /// Process CPU time this thread spent in its loop, ns.
    pub cpu_ns: u64,
    /// Frames handled and thread CPU spent on them, by FRAME_KIND_* (keyframe, tracked).
    pub frames_by_kind: [u64; 2],
    pub cpu_by_kind_ns: [u64; 2],
    /// The same values for the periodic reports, handed over per interval.
    pub interval: Option<crate::telemetry::interval::IntervalRecorder<crate::telemetry::interval::StageInterval>>,
    /// Thread CPU time when the frame in hand arrived (`arrive`), ns.
    cpu_mark_ns: u64,
    /// The last stage only (`with_frame_cpu`): each measured frame's CPU
    /// time over every stage (µs), by FRAME_KIND_* — what a frame costs,
    /// where `cpu_by_kind_ns` / frames is only a mean.
    pub frame_cpu_us: Option<[Histogram<u64>; 2]>,
    /// The match stage: keyframes matched, and those matched near a prior pose.
    pub keyframes_measured: u64,
    pub keyframes_guided: u64,
}

pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000, 3).expect("valid histogram bounds")
}

impl StageReport {
    pub fn new(stage: StageId) -> Self {
        StageReport {
            stage,
            service_us: new_histogram(),
            wait_us: new_histogram(),
            frames: 0,
            cpu_ns: 0,
            frames_by_kind: [0; 2],
            cpu_by_kind_ns: [0; 2],
            interval: None,
            cpu_mark_ns: 0,
            frame_cpu_us: None,
            keyframes_measured: 0,
            keyframes_guided: 0,
        }
    }

    /// A keyframe matched (by the match stage); `guided`: near a prior pose.
    pub fn count_keyframe(&mut self, guided: bool) {
        self.keyframes_measured += 1;
        self.keyframes_guided += guided as u64;
    }

    /// Also record each frame's CPU over all stages (the pose stage, where frames end).
    pub fn with_frame_cpu(mut self) -> Self {
        self.frame_cpu_us = Some([new_histogram(), new_histogram()]);
        self
    }

    /// Record a finished frame's CPU over all stages (`FrameHeader::cpu_ns`).
    pub fn record_frame_cpu(&mut self, hdr: &FrameHeader) {
        if let Some(h) = &mut self.frame_cpu_us {
            h[(hdr.kind as usize).min(1)].saturating_record((hdr.cpu_ns / 1000).max(1));
        }
    }

    /// Also record into this run's interval histograms (periodic reports).
    pub fn with_intervals(mut self, shared: &Shared) -> Self {
        self.interval = shared.intervals.take_stage_recorder(self.stage);
        self
    }

    /// A frame's service time (µs), departing at `now_ns`.
    pub fn record_service(&mut self, us: u64, now_ns: u64) {
        self.service_us.saturating_record(us);
        self.frames += 1;
        if let Some(i) = &mut self.interval {
            i.record_service(us, now_ns);
        }
    }

    /// Attribute the thread CPU since `cpu0_ns` (`current_thread_cpu_time_ns()`
    /// taken when the frame arrived) to a frame of `kind`.
    pub fn charge(&mut self, kind: u8, cpu0_ns: u64) {
        let k = (kind as usize).min(1);
        self.frames_by_kind[k] += 1;
        self.cpu_by_kind_ns[k] += crate::rt::thread::current_thread_cpu_time_ns().saturating_sub(cpu0_ns);
    }

    /// The report at the end of the stage loop, with the thread's CPU time.
    pub fn closed(mut self) -> Self {
        self.cpu_ns = crate::rt::thread::current_thread_cpu_time_ns();
        self
    }

    /// Stamp arrival; returns the arrival time. `prev` = upstream stage index.
    pub fn arrive(&mut self, hdr: &mut FrameHeader, prev: StageId) -> u64 {
        self.cpu_mark_ns = crate::rt::thread::current_thread_cpu_time_ns();
        let now = monotonic_ns();
        hdr.stamps.t_in[self.stage] = now;
        let sent = hdr.stamps.t_out[prev];
        if sent != 0 {
            let us = now.saturating_sub(sent) / 1000;
            self.wait_us.saturating_record(us);
            if let Some(i) = &mut self.interval {
                i.record_wait(us);
            }
        }
        now
    }

    /// Stamp departure.
    pub fn depart(&mut self, hdr: &mut FrameHeader) {
        hdr.cpu_ns += crate::rt::thread::current_thread_cpu_time_ns().saturating_sub(self.cpu_mark_ns);
        let now = monotonic_ns();
        hdr.stamps.t_out[self.stage] = now;
        self.record_service(now.saturating_sub(hdr.stamps.t_in[self.stage]) / 1000, now);
    }
}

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

/// Frames after which a keyframe request still unanswered is issued again.
pub const KEYFRAME_REISSUE_FRAMES: u64 = 30;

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
        shared.want_keyframe_after(hdr.seq);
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
        shared.beat(stage);
        shared.waiting[stage].store(true, Ordering::Release);
        let got = rx.recv(IDLE_WAIT);
        // Beat before the flag drops: the watchdog never sees a busy stage with an old beat.
        shared.beat(stage);
        shared.waiting[stage].store(false, Ordering::Release);
        if let Some(s) = got? {
            return Ok(Some(s));
        }
        if upstreams.iter().all(|&u| shared.done[u].load(Ordering::Acquire)) || shared.failed.load(Ordering::Relaxed) {
            // The upstream stage sent its last sample before raising its flag.
            return Ok(rx.recv(Duration::ZERO)?);
        }
    }
}

/// A stall injected by `--inject-faults`: sleep (without a heartbeat) until it ends.
fn stall_if_injected(shared: &Shared, stage: StageId) {
    let until = shared.stall_until_ns[stage].load(Ordering::Relaxed);
    while until != 0 && monotonic_ns() < until && !shared.should_stop() {
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Create ports, then wait for every stage to be ready (so no early frame is
/// sent to a subscriber that does not exist yet). A stage that fails to set up
/// still meets the others at the barrier, then everyone stops.
pub fn start_together<T>(shared: &Shared, barrier: &Barrier, setup: impl FnOnce() -> Result<T>) -> Result<T> {
    let r = setup();
    if r.is_err() {
        shared.failed.store(true, Ordering::SeqCst);
    }
    barrier.wait();
    let v = r?;
    if shared.failed.load(Ordering::SeqCst) {
        anyhow::bail!("another stage failed to start");
    }
    Ok(v)
}

/// Mark the stage finished (its last sample is sent).
pub fn finish(shared: &Shared, stage: StageId) {
    shared.done[stage].store(true, Ordering::Release);
}
