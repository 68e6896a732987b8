//! The epipolar baseline the study compares against: the essential matrix
//! between the reference view and the frame (RANSAC), decomposed with the
//! cheirality check (OpenCV `findEssentialMat` + `recoverPose`), giving the
//! rotation between the two views. On a planar scene with a fixed camera
//! the translation between the "views" is tiny and the points are coplanar,
//! so this is badly conditioned — which is why PnP against the known plane
//! wins; it stays here to measure by how much.

use crate::camera::Intrinsics;
use nalgebra::{Matrix3, Rotation3};
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Vector};
use opencv::prelude::*;

/// OpenCV failed inside the essential-matrix fit, or would not run on this thread only.
#[derive(Debug, thiserror::Error)]
pub enum EpipolarError {
    #[error(transparent)]
    Pool(#[from] crate::rt::opencv::PoolError),
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
}

/// Rotation `R_c` taking reference-camera coordinates to frame-camera
/// coordinates (`X_t = R_c X_ref + t_c`) from pixel pairs of the undistorted
/// images, and the number of pairs that passed the cheirality check.
pub fn relative_rotation(
    reference_px: &[[f32; 2]],
    frame_px: &[[f32; 2]],
    k: &Intrinsics,
    threshold_px: f64,
) -> Result<Option<(Rotation3<f64>, usize)>, EpipolarError> {
    crate::rt::opencv::single_threaded()?;
    if reference_px.len() < 5 || reference_px.len() != frame_px.len() {
        return Ok(None);
    }
    let p1: Vector<Point2f> = reference_px.iter().map(|p| Point2f::new(p[0], p[1])).collect();
    let p2: Vector<Point2f> = frame_px.iter().map(|p| Point2f::new(p[0], p[1])).collect();
    let km = Mat::from_slice_2d(&[[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])?;
    let mut mask = Mat::default();
    let e = calib3d::find_essential_mat(&p1, &p2, &km, calib3d::RANSAC, 0.999, threshold_px, 1000, &mut mask)?;
    if e.rows() != 3 || e.cols() != 3 {
        return Ok(None); // several solutions or none: degenerate
    }
    let (mut r, mut t) = (Mat::default(), Mat::default());
    let inliers = calib3d::recover_pose_estimated(&e, &p1, &p2, &km, &mut r, &mut t, &mut mask)?;
    let mut m = Matrix3::zeros();
    for i in 0..3 {
        for j in 0..3 {
            m[(i, j)] = *r.at_2d::<f64>(i as i32, j as i32)?;
        }
    }
    Ok(Some((Rotation3::from_matrix(&m), inliers.max(0) as usize)))
}
