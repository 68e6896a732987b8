//! What the pose stage produces for every frame it receives, and what the PLC
//! writer turns into registers. Plain `#[repr(C)]` data so it can travel through
//! shared memory (iceoryx2) and through a latest-value slot unchanged.

use bytemuck::Zeroable;
use iceoryx2::prelude::ZeroCopySend;

/// Why a measurement is not valid. The numeric code is what the PLC sees in
/// register `invalid_reason` (DESIGN.md §4), so codes never change meaning.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u16)]
pub enum InvalidReason {
    None = 0,
    /// Not enough features or matches to attempt a pose.
    NoFeatures = 1,
    TooFewInliers = 2,
    PoorSpread = 3,
    HighReprojection = 4,
    HighSigma = 5,
    ReferenceNotFound = 6,
    /// The robust solver or LM did not converge.
    NoPose = 7,
    /// A frame that was dropped before it was measured (stale, source error).
    Dropped = 8,
    /// Too little of the platform is visible where the pose puts it (an arm
    /// or a cover over most of it): its refinement points do not track or
    /// do not look like the reference.
    PlatformHidden = 9,
}

impl InvalidReason {
    pub const ALL: [InvalidReason; 10] = [
        InvalidReason::None,
        InvalidReason::NoFeatures,
        InvalidReason::TooFewInliers,
        InvalidReason::PoorSpread,
        InvalidReason::HighReprojection,
        InvalidReason::HighSigma,
        InvalidReason::ReferenceNotFound,
        InvalidReason::NoPose,
        InvalidReason::Dropped,
        InvalidReason::PlatformHidden,
    ];
    pub fn code(self) -> u16 {
        self as u16
    }
    pub fn from_code(code: u16) -> Option<Self> {
        Self::ALL.iter().copied().find(|r| r.code() == code)
    }
    /// snake_case name used in JSON reports (DATASET.md `invalid_reasons`).
    pub fn name(self) -> &'static str {
        match self {
            InvalidReason::None => "none",
            InvalidReason::NoFeatures => "no_features",
            InvalidReason::TooFewInliers => "too_few_inliers",
            InvalidReason::PoorSpread => "poor_spread",
            InvalidReason::HighReprojection => "high_reprojection",
            InvalidReason::HighSigma => "high_sigma",
            InvalidReason::ReferenceNotFound => "reference_not_found",
            InvalidReason::NoPose => "no_pose",
            InvalidReason::Dropped => "dropped",
            InvalidReason::PlatformHidden => "platform_hidden",
        }
    }
}

/// Ground truth that travels with a synthetic or replayed frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Zeroable)]
#[repr(C)]
pub struct Truth {
    /// 1 when the fields below are meaningful.
    pub known: u8,
    /// 1 when the frame should be refused (DATASET.md `expect=invalid`).
    pub expect_invalid: u8,
    /// 1 when the frame was measured against a reference taught on purpose
    /// away from the scene's level (the fault drill's `wrong_reference`):
    /// the tilt fields are still against the scene's level, so no report
    /// holds the measurement against them.
    pub reference_moved: u8,
    pub _pad: [u8; 5],
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub yaw_deg: f64,
}

/// One frame's measurement.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Zeroable)]
#[repr(C)]
pub struct Measurement {
    pub seq: u64,
    /// CLOCK_MONOTONIC nanoseconds when the frame was captured.
    pub t_capture_ns: u64,
    /// CLOCK_MONOTONIC nanoseconds when the pose stage finished.
    pub t_measured_ns: u64,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub yaw_deg: f64,
    /// One standard deviation of each tilt, from the LM normal equations.
    pub sigma_x_deg: f64,
    pub sigma_y_deg: f64,
    pub reproj_rms_px: f64,
    pub truth: Truth,
    pub inliers: u16,
    /// `InvalidReason` code; 0 when valid.
    pub invalid_reason: u16,
    /// 1 when the measurement may be used by the PLC.
    pub valid: u8,
    /// FRAME_KIND_KEYFRAME or FRAME_KIND_TRACKED (`frame.rs`).
    pub kind: u8,
    pub _pad: [u8; 2],
    /// The reference epoch it was measured against: 1 at start, +1 per
    /// re-reference (the level it is a tilt from).
    pub ref_epoch: u32,
}

impl Measurement {
    pub fn is_valid(&self) -> bool {
        self.valid != 0
    }
    pub fn reason(&self) -> InvalidReason {
        InvalidReason::from_code(self.invalid_reason).unwrap_or(InvalidReason::NoPose)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn reason_codes_round_trip() {
        for r in InvalidReason::ALL {
            assert_eq!(InvalidReason::from_code(r.code()), Some(r));
        }
        assert_eq!(InvalidReason::from_code(999), None);
    }
}
