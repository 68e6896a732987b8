//! The reference keyframe: the level platform as the camera saw it at
//! commissioning — its ORB features, each back-projected onto the platform
//! plane so it carries a known 3D point. Every frame is registered against it,
//! so there is no drift, no triangulation and no scale ambiguity.

pub mod file;
pub mod live;
pub mod teach;

use crate::camera::Intrinsics;
use nalgebra::{Rotation3, Vector3};

/// Pose of the level platform plane (platform → camera) and its extent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanePose {
    pub r_ref: Rotation3<f64>,
    pub t_ref: Vector3<f64>,
    pub pivot: Vector3<f64>,
    /// xmin, xmax, ymin, ymax on the plane (metres); None = whole image.
    pub extent: Option<[f64; 4]>,
}

impl PlanePose {
    pub fn from_rvec_tvec(rvec: [f64; 3], tvec: [f64; 3], pivot: [f64; 3], extent: Option<[f64; 4]>) -> Self {
        PlanePose {
            r_ref: Rotation3::new(Vector3::from(rvec)),
            t_ref: Vector3::from(tvec),
            pivot: Vector3::from(pivot),
            extent,
        }
    }

    /// Intersect the ray of an undistorted pixel with the level plane; the
    /// point in the platform frame (z = 0), or None if the ray misses it.
    pub fn back_project(&self, k: &Intrinsics, u: f64, v: f64) -> Option<Vector3<f64>> {
        let d = Vector3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
        let n = self.r_ref * Vector3::z();
        let denom = n.dot(&d);
        if denom.abs() < 1e-12 {
            return None;
        }
        let s = n.dot(&self.t_ref) / denom;
        if s <= 0.0 {
            return None;
        }
        let p = self.r_ref.transpose() * (d * s - self.t_ref);
        Some(Vector3::new(p.x, p.y, 0.0))
    }

    pub fn inside(&self, p: &Vector3<f64>) -> bool {
        match self.extent {
            None => true,
            Some([x0, x1, y0, y1]) => p.x >= x0 && p.x <= x1 && p.y >= y0 && p.y <= y1,
        }
    }
}

#[derive(Clone)]
pub struct ReferenceKeyframe {
    pub plane: PlanePose,
    pub intrinsics: Intrinsics,
    pub width: u32,
    pub height: u32,
    /// Undistorted pixel of each feature in the reference image.
    pub pixels: Vec<[f32; 2]>,
    /// Platform-frame point of each feature (z = 0).
    pub points: Vec<[f32; 3]>,
    pub descriptors: Vec<[u8; 32]>,
    /// The undistorted reference image itself (`width*height` gray bytes):
    /// the template the track stage follows the platform with.
    pub image: Vec<u8>,
    /// The same image as the sensor delivered it (lens distortion in it),
    /// when it is at hand (empty otherwise): the template for tracking sensor
    /// frames. Rectifying and distorting back would resample it twice, and the
    /// remap table's 1/32-pixel steps would not cancel against a raw frame.
    pub sensor_image: Vec<u8>,
    /// The accuracy this reference's texture allows (`tiltcam reference`
    /// computes it; None for references made otherwise or read from older files).
    pub texture: Option<TextureBound>,
}

/// The tilt's Cramér–Rao bound for a reference: the smallest standard
/// deviation of tilt x and y an unbiased measurement can reach with this
/// texture, this geometry and this sensor noise (`measure::bound`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TextureBound {
    /// One frame's sensor noise, gray levels (1σ).
    pub noise_sigma: f64,
    /// Frames the reference image is the mean of; with 1 the noise was
    /// estimated from that one image, with more from their spread per pixel.
    pub frames: u32,
    /// Over the refined points' windows (the keyframe point grid), degrees (x, y).
    pub points_deg: [f64; 2],
    /// Over every textured pixel of the platform: what any method measuring
    /// against this reference could reach, degrees (x, y).
    pub platform_deg: [f64; 2],
    /// `platform_deg` were the platform covered with the synthetic cell's
    /// rendered random texture (a speckle label), same geometry and noise.
    pub speckle_deg: Option<[f64; 2]>,
}

/// At least this many platform features make a usable reference.
pub const MIN_REFERENCE_FEATURES: usize = 40;

impl ReferenceKeyframe {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn back_projection_lands_on_the_plane_and_reprojects() {
        let k = crate::camera::CameraModel::study().intrinsics();
        let plane = PlanePose::from_rvec_tvec([2.6, 0.0, 0.0], [0.0, 0.02, 0.8], [0.0; 3], None);
        for &(u, v) in &[(100.0, 80.0), (352.0, 198.0), (650.0, 350.0)] {
            let p = plane.back_project(&k, u, v).expect("ray hits the plane");
            let c = plane.r_ref * p + plane.t_ref;
            let px = k.project(&c).unwrap();
            assert!((px.x - u).abs() < 1e-9 && (px.y - v).abs() < 1e-9);
        }
    }
}
