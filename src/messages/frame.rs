//! The header every message between the stages carries, and why a frame
//! can end without a measurement.

use super::measurement::Truth;
use super::stage::{StageId, STAGE_COUNT};
use bytemuck::Zeroable;
use iceoryx2::prelude::ZeroCopySend;

/// Keyframe (registered by ORB + matching) or tracked (LK between keyframes).
pub const FRAME_KIND_KEYFRAME: u8 = 0;
pub const FRAME_KIND_TRACKED: u8 = 1;

/// Why a frame was dropped before it was measured. The stage that drops a
/// frame sends the pose stage a marker (`stages::forward_drop`), which counts
/// it (crate::telemetry::Accounting) and publishes an invalid measurement;
/// a marker that cannot be delivered is counted by its sender. So every
/// captured frame is accounted exactly once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DropReason {
    None = 0,
    /// Older than its budget when a stage received it.
    Stale = 1,
    /// The source delivered a frame that cannot be used.
    SourceError = 2,
    /// The next stage's queue was full (it is behind), so the frame reached nobody.
    Overrun = 3,
    NoFeatures = 4,
    TooFewMatches = 5,
    /// Measured against a reference that was replaced while the frame was in
    /// flight (a re-reference): its tilt would be against the old level.
    ReferenceSwap = 6,
}

impl DropReason {
    pub const ALL: [DropReason; 7] = [
        DropReason::None,
        DropReason::Stale,
        DropReason::SourceError,
        DropReason::Overrun,
        DropReason::NoFeatures,
        DropReason::TooFewMatches,
        DropReason::ReferenceSwap,
    ];
    pub fn from_u8(v: u8) -> DropReason {
        Self::ALL.get(v as usize).copied().unwrap_or(DropReason::SourceError)
    }
    /// What the PLC is told (`invalid_reason`) about a frame dropped for this reason.
    pub fn invalid_reason(self) -> crate::messages::InvalidReason {
        use crate::messages::InvalidReason;
        match self {
            DropReason::NoFeatures | DropReason::TooFewMatches => InvalidReason::NoFeatures,
            _ => InvalidReason::Dropped,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            DropReason::None => "none",
            DropReason::Stale => "stale",
            DropReason::SourceError => "source_error",
            DropReason::Overrun => "overrun",
            DropReason::NoFeatures => "no_features",
            DropReason::TooFewMatches => "too_few_matches",
            DropReason::ReferenceSwap => "reference_swap",
        }
    }
}

/// When each stage received (`t_in`) and finished with (`t_out`) the frame,
/// CLOCK_MONOTONIC ns; 0 = the frame did not pass that stage.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, Zeroable)]
#[repr(C)]
pub struct Stamps {
    pub t_in: [u64; STAGE_COUNT],
    pub t_out: [u64; STAGE_COUNT],
}

impl Stamps {
    /// When `stage` received the frame (0: it did not).
    pub fn received(&self, stage: StageId) -> u64 {
        self.t_in[stage.index()]
    }
    /// When `stage` was done with the frame (0: it did not pass it).
    pub fn sent(&self, stage: StageId) -> u64 {
        self.t_out[stage.index()]
    }
}

/// Header of every message.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, Zeroable)]
#[repr(C)]
pub struct FrameHeader {
    /// Pipeline sequence number, +1 per captured frame, never reused.
    pub seq: u64,
    pub t_capture_ns: u64,
    pub truth: Truth,
    pub stamps: Stamps,
    pub width: u32,
    pub height: u32,
    /// The newest keyframe the capture stage had issued when it took this
    /// frame (a keyframe's own seq): a tracked frame whose tracks are not yet
    /// seeded from it knows a keyframe is on its way.
    pub key_seq: u64,
    /// FRAME_KIND_KEYFRAME or FRAME_KIND_TRACKED (above).
    pub kind: u8,
    /// `DropReason` of a frame a stage could not pass on: the stage sends
    /// the pose stage an empty set marked with it, so the PLC sees an invalid
    /// measurement for that frame at once (not the previous value).
    pub drop_reason: u8,
    pub _pad: [u8; 2],
    /// The reference epoch the frame is measured against (`Shared::reference_epoch`
    /// when it was captured): a re-reference takes effect from one frame on,
    /// in every stage alike.
    pub ref_epoch: u32,
    /// Thread CPU time (ns) the stages have spent on this frame so far, added
    /// by each stage as the frame departs (`StageReport::depart`): the pose
    /// stage records the sum per frame kind (median CPU per keyframe / tracked frame).
    pub cpu_ns: u64,
    /// A keyframe guided by a prior pose (`prior.rs`): the prior's frame
    /// (0: not guided), and the box (x0, y0, x1, y1) the undistort stage
    /// rectified and ORB searches: the platform at the prior pose.
    pub prior_seq: u64,
    pub search_box: [u16; 4],
}

impl FrameHeader {
    /// The guided keyframe's search box, if it has one.
    pub fn search_box(&self) -> Option<[u32; 4]> {
        let [x0, y0, x1, y1] = self.search_box.map(u32::from);
        (self.prior_seq != 0 && x1 > x0 && y1 > y0).then_some([x0, y0, x1, y1])
    }

    pub fn dropped(&self) -> Option<DropReason> {
        (self.drop_reason != 0).then(|| DropReason::from_u8(self.drop_reason))
    }
}
