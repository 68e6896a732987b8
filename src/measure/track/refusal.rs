//! Why the tracker refused a track on a frame, point by point, for the web
//! page's overlay: kept in a fixed-size list the tracker fills on every
//! tracked frame (no allocation), which the track stage hands to the page
//! when the frame's image is watched.

/// What became of a point the live image draws.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum PointReason {
    /// The pose fit kept it.
    #[default]
    Kept = 0,
    /// The pose fit refused it as an outlier (its residual over the inlier limit).
    FitOutlier = 1,
    /// LK did not find it going forward (too flat, or the window left the image).
    LostByLk = 2,
    /// Tracked back, it did not come home (the forward–backward check, `fb_max_px`).
    ForwardBackward = 3,
    /// Its patch differs too much from the template (`max_patch_error`, `patch_error_factor`).
    PatchDiffers = 4,
    /// It ended too near the image's edge for its LK window.
    LeftImage = 5,
}

impl PointReason {
    pub const ALL: [PointReason; 6] = [
        PointReason::Kept,
        PointReason::FitOutlier,
        PointReason::LostByLk,
        PointReason::ForwardBackward,
        PointReason::PatchDiffers,
        PointReason::LeftImage,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PointReason::Kept => "kept",
            PointReason::FitOutlier => "fit outlier",
            PointReason::LostByLk => "lost by LK",
            PointReason::ForwardBackward => "forward-backward",
            PointReason::PatchDiffers => "patch differs",
            PointReason::LeftImage => "left the image",
        }
    }
}

/// Points a frame's refusals hold (more are counted, not kept).
pub const REFUSED_POINTS: usize = 256;

/// The tracks one frame refused: where each was predicted (undistorted
/// pixels) and why, and how many for each reason.
#[derive(Debug, Default, Clone)]
pub struct Refusals {
    pub points: heapless::Vec<([f32; 2], PointReason), REFUSED_POINTS>,
    /// Per `PointReason` (by its code), every refused track of the frame.
    pub counts: [u32; 6],
}

impl Refusals {
    pub fn clear(&mut self) {
        self.points.clear();
        self.counts = [0; 6];
    }

    pub fn push(&mut self, at: [f32; 2], why: PointReason) {
        self.counts[why as usize] += 1;
        let _ = self.points.push((at, why)); // full: counted only
    }
}
