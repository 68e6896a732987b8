//! What travels between the stages, in shared memory (iceoryx2). All plain
//! `#[repr(C)]` data of fixed capacity: a stage loans a sample, writes it in
//! place and sends it; the next stage reads the same memory.

use crate::geometry::pnp::Correspondence;
use crate::measurement::Truth;
use iceoryx2::prelude::ZeroCopySend;

/// Stage indices into `Stamps` (and names for reports).
pub const STAGE_CAPTURE: usize = 0;
pub const STAGE_UNDISTORT: usize = 1;
pub const STAGE_ORB: usize = 2;
pub const STAGE_MATCH: usize = 3;
pub const STAGE_POSE: usize = 4;
pub const STAGE_TRACK: usize = 5;
pub const STAGE_WRITER: usize = 6;
pub const STAGE_COUNT: usize = 7;
pub const STAGE_NAMES: [&str; STAGE_COUNT] = ["capture", "undistort", "orb", "match", "pose", "track", "plc_writer"];

/// Most ORB features one frame carries.
pub const MAX_FEATURES: usize = 1024;
/// Most screened 2D–3D pairs that reach the pose stage.
pub const MAX_CORRESPONDENCES: usize = 512;

/// Why a frame was dropped before it was measured. The stage that drops a
/// frame sends the pose stage a marker (`stages::forward_drop`), which counts
/// it (crate::supervisor::Accounting) and publishes an invalid measurement;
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
    pub fn invalid_reason(self) -> crate::measurement::InvalidReason {
        use crate::measurement::InvalidReason;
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
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
pub struct Stamps {
    pub t_in: [u64; STAGE_COUNT],
    pub t_out: [u64; STAGE_COUNT],
}

/// Header of every message.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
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
    /// FRAME_KIND_KEYFRAME or FRAME_KIND_TRACKED (crate::measurement).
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

/// One ORB keypoint in the undistorted image.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub response: f32,
    pub octave: i32,
}

/// orb → match: keypoints and their 256-bit descriptors.
#[derive(Debug, ZeroCopySend)]
#[repr(C)]
pub struct Features {
    pub hdr: FrameHeader,
    pub count: u32,
    pub _pad: u32,
    pub keypoints: [Keypoint; MAX_FEATURES],
    pub descriptors: [[u8; 32]; MAX_FEATURES],
}

/// `Correspondence` lives in geometry (no shared-memory concerns there); it is
/// plain `#[repr(C)]` f32 data, so it is safe to send as it is.
// SAFETY: Correspondence is #[repr(C)], Copy, holds only f32 fields: no pointers, no
// process-local state, identical layout in every process of this binary.
unsafe impl ZeroCopySend for Correspondence {}

/// match → pose: the screened 2D–3D pairs.
#[derive(Debug, ZeroCopySend)]
#[repr(C)]
pub struct MatchSet {
    pub hdr: FrameHeader,
    /// Pairs in `pairs` (after screening).
    pub count: u32,
    /// Matches that passed brute force + ratio test, before NMS screening.
    pub raw_matches: u32,
    pub features: u32,
    pub _pad: u32,
    pub pairs: [Correspondence; MAX_CORRESPONDENCES],
}

/// pose → track: after every valid measurement, its pose (the track stage's
/// prediction for the next frame); after a valid keyframe also its LM inliers
/// at their refined positions with their 3D points (the new tracks).
#[derive(Debug, ZeroCopySend)]
#[repr(C)]
pub struct Seed {
    pub seq: u64,
    /// FRAME_KIND_* of the measured frame.
    pub kind: u8,
    pub _pad: [u8; 3],
    /// Pairs in `pairs` (0: the pose only, keep the tracks).
    pub count: u32,
    /// The reference epoch of the measured frame (its 3D points and pose belong to it).
    pub ref_epoch: u32,
    pub _pad2: u32,
    /// Platform → camera: rotation (row-major) and translation.
    pub rot: [f64; 9],
    pub t: [f64; 3],
    pub pairs: [Correspondence; MAX_CORRESPONDENCES],
}

// SAFETY: all are #[repr(C)] structs of integers, floats and arrays of them.
unsafe impl crate::rt::channel::ZeroValid for Features {}
unsafe impl crate::rt::channel::ZeroValid for MatchSet {}
unsafe impl crate::rt::channel::ZeroValid for Seed {}
