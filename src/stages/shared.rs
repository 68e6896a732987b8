//! What the stage threads share, by concern: the run's control flags and
//! the keyframe requests (`Control`), the stages' signs of life for the
//! supervisor (`StageHealth`), the frame accounting and interval histograms
//! for telemetry, the alarm the application latched, and what the pose
//! stage hands on (`Handoffs`). Only atomics and lock-free structures: no
//! stage ever waits on another through this.

use crate::measure::policy::KeyframeAsks;
use crate::measure::prior::PriorPose;
use crate::messages::{FrameHeader, Measurement, STAGE_COUNT};
use crate::rt::clock::monotonic_ns;
use crate::rt::handoff::Handoff;
use crate::rt::latest::Latest;
use crate::supervisor::health::{LatchedAlarm, StageHealth};
use crate::telemetry::accounting::Accounting;
use crate::telemetry::interval::RunIntervals;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;

/// Frame-age budgets: a frame older than `stale_after_us[stage]` (capture →
/// arrival at that stage) is dropped as stale instead of processed late.
#[derive(Debug, Clone, Copy)]
pub struct Budgets {
    pub stale_after_us: [u64; STAGE_COUNT],
    /// Capture → measurement: a measurement later than this missed its
    /// deadline (alarm 21 when too many of them do).
    pub deadline_us: u64,
}

impl Default for Budgets {
    fn default() -> Self {
        Budgets { stale_after_us: [200_000; STAGE_COUNT], deadline_us: 100_000 }
    }
}

/// The run's control: stop, the keyframe requests, the reference epochs.
pub struct Control {
    /// Set to stop the capture stage; the others drain and stop after it.
    pub stop: AtomicBool,
    /// Keyframe policy feedback: 0 = tracking may go on; otherwise the
    /// smallest frame seq a keyframe must have to satisfy the request (set by
    /// the track and pose stages when tracks degrade, cleared by the pose
    /// stage on a valid keyframe). The capture stage reads it per frame.
    keyframe_wanted: AtomicU64,
    /// One-shot request (PLC command 3): the next captured frame is a keyframe.
    force_keyframe: AtomicBool,
    /// The reference epoch new frames are measured against: +1 per
    /// re-reference, published after every stage's new state is on offer
    /// (`pipeline::ReferenceControl::install`). The capture stage stamps it
    /// on each frame; the first frame of a new epoch is a keyframe.
    pub reference_epoch: AtomicU32,
    /// The newest reference epoch the pose stage has measured validly: a
    /// re-reference is done when this reaches its epoch.
    pub measured_epoch: AtomicU32,
}

impl Default for Control {
    fn default() -> Self {
        Control {
            stop: AtomicBool::new(false),
            // Nothing is seeded at start: the first frame must be a keyframe.
            keyframe_wanted: AtomicU64::new(1),
            force_keyframe: AtomicBool::new(false),
            reference_epoch: AtomicU32::new(1),
            measured_epoch: AtomicU32::new(0),
        }
    }
}

impl Control {
    /// The next captured frame is a keyframe (PLC command 3, `tiltcam ctl force-keyframe`).
    pub fn force_keyframe(&self) {
        self.force_keyframe.store(true, Ordering::Release);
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

    /// What asks for a keyframe at the frame being captured (for
    /// `KeyframePolicy::decide`): the open request of the policy feedback
    /// and the one-shot force command (taken: it asks once).
    /// `new_reference`: the frame is the first of a new reference epoch.
    pub fn keyframe_asks(&self, new_reference: bool) -> KeyframeAsks {
        KeyframeAsks {
            wanted: self.keyframe_wanted.load(Ordering::Acquire),
            forced: self.force_keyframe.swap(false, Ordering::AcqRel),
            new_reference,
        }
    }

    pub fn epoch(&self) -> u32 {
        self.reference_epoch.load(Ordering::Acquire)
    }
}

/// What the pose stage hands on without waiting: the newest measurement (the
/// PLC writer and every other outlet read it), a copy of each for the demo's
/// live view, the newest valid pose for the keyframe stages upstream, one
/// keyframe's image for teaching the reference live, and frames for the
/// web page and the classifier's cross-check.
pub struct Handoffs {
    pub latest: Arc<Latest<Measurement>>,
    /// Never blocks: `try_send`.
    pub tap: Option<crossbeam::channel::Sender<Measurement>>,
    pub prior: Latest<PriorPose>,
    pub snapshot: crate::reference::live::Snapshot,
    /// Frames and their overlays for the web page's live image (idle unless watched).
    pub view: Arc<crate::telemetry::view_frames::ViewFrames>,
    /// Frames for the classifier's cross-check (off unless `[classifier] model`).
    pub check: Arc<crate::telemetry::check_frames::CheckFrames>,
}

/// Everything the stage threads share.
pub struct Shared {
    pub control: Control,
    pub health: Arc<StageHealth>,
    pub accounting: Arc<Accounting>,
    /// Interval histograms for the periodic reports: each stage takes its
    /// recorder once (`StageReport::with_intervals`), the reporter the collectors.
    pub intervals: RunIntervals,
    pub alarms: Arc<LatchedAlarm>,
    pub handoffs: Handoffs,
    pub budgets: Budgets,
}

impl Shared {
    pub fn new(budgets: Budgets, tap: Option<crossbeam::channel::Sender<Measurement>>) -> Self {
        Shared {
            control: Control::default(),
            health: Default::default(),
            accounting: Default::default(),
            intervals: RunIntervals::new(monotonic_ns()),
            alarms: Default::default(),
            handoffs: Handoffs {
                latest: Arc::new(Latest::new(Measurement::default())),
                tap,
                prior: Latest::new(PriorPose::default()),
                snapshot: Default::default(),
                view: Default::default(),
                check: Default::default(),
            },
            budgets,
        }
    }

    /// The newest prior pose, if frame `hdr` may be guided by it (fresh:
    /// at most `max_age_frames` older, the same reference epoch).
    pub fn prior_for(&self, hdr: &FrameHeader, max_age_frames: u64) -> Option<PriorPose> {
        self.handoffs
            .prior
            .newer_than(0)
            .map(|(_, p)| p)
            .filter(|p| p.usable_for(hdr.seq, hdr.ref_epoch, max_age_frames))
    }

    pub fn should_stop(&self) -> bool {
        self.control.stop.load(Ordering::Relaxed) || self.health.has_failed()
    }
}

/// What the supervisor's command dispatcher may do to the running pipeline.
impl crate::supervisor::dispatch::PipelineControl for Shared {
    fn force_keyframe(&self) {
        self.control.force_keyframe();
    }

    fn reference_epoch(&self) -> u32 {
        self.control.epoch()
    }

    fn newest_measurement(&self) -> Option<Measurement> {
        self.handoffs.latest.newer_than(0).map(|(_, m)| m)
    }
}

/// Where the stages find their state for a new reference (re-reference while
/// running), built off their threads by `pipeline::ReferenceControl::install`:
/// each stage takes its part with the first frame of the new epoch.
#[derive(Default)]
pub struct ReferenceHandoffs {
    /// The match stage: the reference and a matcher over its descriptors.
    pub matcher: Handoff<(Arc<crate::reference::ReferenceKeyframe>, crate::measure::matcher::Matcher)>,
    /// The track stage: what follows the platform on the new reference.
    pub tracker: Handoff<crate::measure::track::Follower>,
    /// The pose stage: the level and the keyframe measurer (its refiner's grid).
    pub pose: Handoff<PoseReference>,
    /// The ORB stage: where keyframe features can match.
    pub orb_bounds: Handoff<Option<[u32; 4]>>,
}

/// What the pose stage holds of a reference.
pub struct PoseReference {
    /// The level rotation tilt is measured from.
    pub level: nalgebra::Rotation3<f64>,
    pub keyframes: crate::measure::keyframe::KeyframeMeasurer,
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
