//! The prior pose: the newest valid measurement's pose, handed from the
//! pose stage back up the pipeline so that a periodic keyframe need not
//! search as if nothing were known about where the platform is.
//!
//! With a fresh prior (same reference epoch, at most
//! `[matching] prior_max_age_frames` old) a keyframe is
//! - rectified and searched by ORB only in the platform's box at the prior
//!   pose (`PriorPose::platform_box`, widened by `PLATFORM_BOX_MARGIN_PX`),
//!   not in the whole motion envelope;
//! - matched guided by the prior (`Matcher::match_frame_near`): each
//!   reference feature searched near where the prior projects it.
//!
//! A keyframe that fails with a prior blocks it (`PriorGate`) until a
//! keyframe measured without one succeeds, so a wrong prior (a step the
//! tracker missed) costs at most one keyframe and never sticks.

use crate::camera::Intrinsics;
use crate::geometry::se3::Se3;
use crate::reference::PlanePose;

/// Pixels around the platform's projection at the prior pose that a guided
/// keyframe still rectifies and searches: the motion since the prior and
/// its error (as `prior_radius_px`), and the LK windows of the refinement
/// at the platform's edge.
pub const PLATFORM_BOX_MARGIN_PX: f64 = 24.0;

/// The newest valid pose, for the keyframe stages upstream (`Shared::prior`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PriorPose {
    /// The frame it was measured on (0: none).
    pub seq: u64,
    pub ref_epoch: u32,
    /// false: do not use (none yet, or blocked after a failed guided keyframe).
    pub valid: bool,
    /// Camera-from-platform rotation (row-major) and translation.
    pub rot: [f64; 9],
    pub t: [f64; 3],
    /// Where the platform is in the image at this pose, widened by
    /// `PLATFORM_BOX_MARGIN_PX`: x0, y0, x1, y1 (exclusive ends).
    pub platform_box: [u32; 4],
}

impl PriorPose {
    pub fn new(seq: u64, ref_epoch: u32, pose: &Se3, platform_box: [u32; 4]) -> Self {
        let r = pose.rot.matrix();
        let mut rot = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                rot[i * 3 + j] = r[(i, j)];
            }
        }
        PriorPose { seq, ref_epoch, valid: true, rot, t: [pose.t.x, pose.t.y, pose.t.z], platform_box }
    }

    pub fn pose(&self) -> Se3 {
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_row_slice(&self.rot));
        Se3::new(r, nalgebra::Vector3::from_row_slice(&self.t))
    }

    /// May frame `seq` of reference epoch `epoch` be guided by this prior?
    pub fn usable_for(&self, seq: u64, epoch: u32, max_age_frames: u64) -> bool {
        self.valid && self.ref_epoch == epoch && fresh(self.seq, seq, max_age_frames)
    }
}

/// Is a measurement of frame `measured` (0: none) a fresh prior for frame
/// `seq`: earlier, and at most `max_age_frames` before it?
pub fn fresh(measured: u64, seq: u64, max_age_frames: u64) -> bool {
    measured != 0 && seq > measured && seq - measured <= max_age_frames
}

/// The platform's box in a `width` × `height` image at `pose`: its extent's
/// corners projected, widened by `margin` px, clipped to the image. None
/// without an extent (the platform is the whole view) or when a corner is
/// behind the camera.
pub fn platform_box(
    pose: &Se3,
    plane: &PlanePose,
    k: &Intrinsics,
    width: u32,
    height: u32,
    margin: f64,
) -> Option<[u32; 4]> {
    let [x0, x1, y0, y1] = plane.extent?;
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for (x, y) in [(x0, y0), (x1, y0), (x0, y1), (x1, y1)] {
        let q = k.project(&(pose.rot * nalgebra::Vector3::new(x, y, 0.0) + pose.t))?;
        lo = [lo[0].min(q.x), lo[1].min(q.y)];
        hi = [hi[0].max(q.x), hi[1].max(q.y)];
    }
    let clip = |v: f64, n: u32| v.clamp(0.0, n as f64) as u32;
    let b = [
        clip(lo[0] - margin, width),
        clip(lo[1] - margin, height),
        clip((hi[0] + margin).ceil(), width),
        clip((hi[1] + margin).ceil(), height),
    ];
    (b[2] > b[0] && b[3] > b[1]).then_some(b)
}

/// The pose stage's side: when to offer a prior.
#[derive(Debug, Default)]
pub struct PriorGate {
    /// A guided keyframe failed: no prior until an unguided keyframe is valid.
    blocked: bool,
}

impl PriorGate {
    /// A keyframe was measured: `guided` says whether it used a prior.
    pub fn keyframe(&mut self, guided: bool, valid: bool) {
        if guided && !valid {
            self.blocked = true;
        } else if !guided && valid {
            self.blocked = false;
        }
    }

    pub fn open(&self) -> bool {
        !self.blocked
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_prior_is_used_only_fresh_valid_and_of_the_same_reference() {
        let p = PriorPose::new(100, 2, &Se3::identity(), [0, 0, 10, 10]);
        assert!(p.usable_for(101, 2, 6) && p.usable_for(106, 2, 6));
        assert!(!p.usable_for(107, 2, 6), "too old");
        assert!(!p.usable_for(101, 3, 6), "another reference");
        assert!(!p.usable_for(100, 2, 6), "not after itself");
        assert!(!PriorPose { valid: false, ..p }.usable_for(101, 2, 6));
        assert!(!PriorPose::default().usable_for(1, 0, 6));
        let back = p.pose();
        assert!((back.rot.matrix() - nalgebra::Matrix3::identity()).norm() < 1e-12);
    }

    #[test]
    fn a_failed_guided_keyframe_blocks_priors_until_an_unguided_one_succeeds() {
        let mut g = PriorGate::default();
        assert!(g.open());
        g.keyframe(true, true);
        assert!(g.open());
        g.keyframe(true, false);
        assert!(!g.open());
        g.keyframe(false, false);
        assert!(!g.open(), "an unguided failure does not reopen");
        g.keyframe(false, true);
        assert!(g.open());
    }

    #[test]
    fn the_platform_box_is_the_projected_extent_plus_margin_clipped() {
        let k = Intrinsics { fx: 800.0, fy: 800.0, cx: 352.0, cy: 198.0 };
        let plane = PlanePose::from_rvec_tvec([0.0; 3], [0.0, 0.0, 1.0], [0.0; 3], Some([-0.1, 0.1, -0.05, 0.05]));
        let pose = Se3::new(plane.r_ref, plane.t_ref);
        // ±0.1 m at 1 m: ±80 px about the centre; ±0.05 m: ±40 px.
        assert_eq!(platform_box(&pose, &plane, &k, 704, 396, 10.0), Some([262, 148, 442, 248]));
        assert_eq!(platform_box(&pose, &plane, &k, 704, 396, 500.0), Some([0, 0, 704, 396]));
        assert_eq!(platform_box(&pose, &PlanePose { extent: None, ..plane }, &k, 704, 396, 10.0), None);
    }
}
