//! Geometry we own: SO(3)/SE(3), planar PnP with a robust start and
//! Levenberg–Marquardt refinement, homographies, and the tilt convention.
//!
//! All per-frame functions (`ransac_planar_pose`, `refine_lm`,
//! `fit_homography*`, `tilt_with_sigma`) are f64, fixed-size nalgebra and
//! allocation-free.
pub mod epipolar;
pub mod homography;
pub mod lm;
pub mod pnp;
pub mod se3;
pub mod tilt;

#[cfg(test)]
mod pnp_tests;

pub use homography::{fit_homography, fit_homography_iter, homography_4pt, pose_from_plane_homography};
pub use lm::{refine_lm, tilt_with_sigma, LmParams, PoseEstimate};
pub use pnp::{
    fit_plane_homography, ransac_planar_pose, reprojection_error_sq, reprojection_rms, Pair64, PointPair, RansacParams,
    PLANE_Z_TOL_M,
};
pub use se3::{so3_exp, so3_hat, so3_log, Se3};
pub use tilt::{relative_rotation, tilt_between, tilt_of_relative, tilted_pose, Tilt};
