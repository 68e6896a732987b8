//! The study's baselines, on the same screened matches as tiltcam's PnP
//! (`tiltcam eval --method`, `--no-screening`): the plane homography and
//! its pose, and the essential matrix with recoverPose.

use crate::camera::CameraModel;
use crate::geometry::{epipolar, ransac_planar_pose, tilt_between, RansacParams};
use crate::measure::chain::VisionConfig;
use crate::measure::error::Result;
use crate::messages::Correspondence;
use crate::reference::PlanePose;
use serde::Serialize;

/// How the pose is computed from the screened matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// RANSAC planar start + Levenberg–Marquardt against the known plane (tiltcam's).
    Pnp,
    /// Essential matrix between reference and frame + recoverPose (the study's baseline).
    Epipolar,
    /// Plane-induced homography (RANSAC, DLT on the inliers) and its pose, no LM.
    Homography,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "pnp" => Ok(Method::Pnp),
            "epipolar" => Ok(Method::Epipolar),
            "homography" => Ok(Method::Homography),
            _ => Err(format!("unknown method '{s}' (use pnp, epipolar or homography)")),
        }
    }
}

/// Matching without screening: brute force (no motion envelope) with one
/// frame feature per reference feature (like a cross-check), no ratio test,
/// no NMS, no cap below the message capacity.
pub fn unscreened(v: &VisionConfig) -> VisionConfig {
    let mut u = v.clone();
    u.matching.ratio = 1.01;
    u.matching.max_distance = 256;
    u.matching.nms_cell_px = 1.0;
    u.matching.max_pairs = crate::messages::MAX_CORRESPONDENCES;
    u.refine.envelope_tilt_deg = 0.0;
    u
}

/// The baselines' verdict on one frame: tilt from the same screened pairs
/// (None: no pose). `mask`: room for one inlier flag per pair.
pub fn baseline_tilt(
    method: Method,
    pairs: &[Correspondence],
    cam: &CameraModel,
    plane: &PlanePose,
    min_inliers: usize,
    mask: &mut [bool],
) -> Result<Option<(f64, f64)>> {
    let k = cam.intrinsics();
    let r = match method {
        Method::Pnp => unreachable!("pnp is the chain's own result"),
        Method::Homography => {
            let p = RansacParams { threshold_px: 3.0, ..RansacParams::default() };
            match ransac_planar_pose(pairs, &k, &p, &mut mask[..pairs.len()]) {
                Some((pose, n)) if n >= min_inliers => Some(pose.rot),
                _ => None,
            }
        }
        Method::Epipolar => {
            // The reference pixel of each pair: its plane point seen in the level pose.
            let mut ref_px = Vec::with_capacity(pairs.len());
            let mut frame_px = Vec::with_capacity(pairs.len());
            for c in pairs {
                let x = plane.r_ref * nalgebra::Vector3::new(c.x as f64, c.y as f64, c.z as f64) + plane.t_ref;
                if let Some(px) = k.project(&x) {
                    ref_px.push([px.x as f32, px.y as f32]);
                    frame_px.push([c.u, c.v]);
                }
            }
            match epipolar::relative_rotation(&ref_px, &frame_px, &k, 1.0)? {
                // X_t = R_c X_ref + t  and  X_ref = R_ref X_p + t_ref  give  R_t = R_c R_ref.
                Some((r_c, n)) if n >= min_inliers => Some(r_c * plane.r_ref),
                _ => None,
            }
        }
    };
    Ok(r.map(|r_t| {
        let t = tilt_between(&plane.r_ref, &r_t);
        (t.tilt_x_deg, t.tilt_y_deg)
    }))
}
