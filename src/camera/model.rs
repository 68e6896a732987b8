//! The pinhole camera with OpenCV's distortion model (radial k1 k2 k3,
//! tangential p1 p2), as calibrated by Zhang's method.

use nalgebra::{Matrix3, Point2, Vector3};
use serde::{Deserialize, Serialize};

/// Intrinsics + distortion of one camera at one resolution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// OpenCV order: k1, k2, p1, p2, k3.
    pub dist: [f64; 5],
}

/// The pinhole part only: what the pipeline works with after the undistort
/// stage (the rectified image keeps the same camera matrix).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }
    /// Pixel of a camera-frame point (no distortion). None behind the camera.
    #[inline]
    pub fn project(&self, p: &Vector3<f64>) -> Option<Point2<f64>> {
        if p.z <= 1e-9 {
            return None;
        }
        Some(Point2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }
    /// Normalised image coordinates (x/z, y/z) of a pixel.
    #[inline]
    pub fn normalize(&self, px: &Point2<f64>) -> Point2<f64> {
        Point2::new((px.x - self.cx) / self.fx, (px.y - self.cy) / self.fy)
    }
}

impl CameraModel {
    /// The camera model of the doctoral study: 704x396, fx 811.17, fy 811.26,
    /// cx 352.18, cy 197.85, k1 -0.25, k2 3.84.
    pub fn study() -> Self {
        CameraModel {
            width: 704,
            height: 396,
            fx: 811.17,
            fy: 811.26,
            cx: 352.18,
            cy: 197.85,
            dist: [-0.25, 3.84, 0.0, 0.0, 0.0],
        }
    }

    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics { fx: self.fx, fy: self.fy, cx: self.cx, cy: self.cy }
    }

    /// Apply the distortion to normalised coordinates.
    #[inline]
    pub fn distort_normalized(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        (xd, yd)
    }

    /// The distortion's Jacobian at normalised (x, y): ∂(xd, yd)/∂(x, y), row-major.
    #[inline]
    pub fn distortion_jacobian(&self, x: f64, y: f64) -> [f64; 4] {
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        // d(radial)/d(r²)
        let dr = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3);
        let cross = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y;
        let dxx = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x;
        let dyy = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x;
        [dxx, cross, cross, dyy]
    }

    /// Invert the distortion (Newton iterations on the 2x2 Jacobian; converges
    /// in a few steps inside the region where the model is monotonic).
    pub fn undistort_normalized(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let (fx, fy) = self.distort_normalized(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex * ex + ey * ey < 1e-24 {
                break;
            }
            // Numerical Jacobian: cheap and exact enough for a 2x2 Newton step.
            let h = 1e-7;
            let (ax, ay) = self.distort_normalized(x + h, y);
            let (bx, by) = self.distort_normalized(x, y + h);
            let (j11, j21) = ((ax - fx) / h, (ay - fy) / h);
            let (j12, j22) = ((bx - fx) / h, (by - fy) / h);
            let det = j11 * j22 - j12 * j21;
            if det.abs() < 1e-12 {
                break;
            }
            x -= (j22 * ex - j12 * ey) / det;
            y -= (-j21 * ex + j11 * ey) / det;
        }
        (x, y)
    }

    /// Distorted pixel of a camera-frame point, as the sensor sees it.
    #[inline]
    pub fn project_distorted(&self, p: &Vector3<f64>) -> Option<Point2<f64>> {
        if p.z <= 1e-9 {
            return None;
        }
        let (xd, yd) = self.distort_normalized(p.x / p.z, p.y / p.z);
        Some(Point2::new(self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// Unit-depth ray (x, y, 1) of a distorted sensor pixel.
    pub fn ray_of_distorted_pixel(&self, u: f64, v: f64) -> Vector3<f64> {
        let (x, y) = self.undistort_normalized((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        Vector3::new(x, y, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_distortion_jacobian_is_the_derivative_of_the_distortion() {
        let cam = CameraModel { dist: [-0.25, 3.84, 0.001, -0.002, 0.5], ..CameraModel::study() };
        let h = 1e-7;
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.4, 0.25)] {
            let j = cam.distortion_jacobian(x, y);
            let (fx, fy) = cam.distort_normalized(x, y);
            let (ax, ay) = cam.distort_normalized(x + h, y);
            let (bx, by) = cam.distort_normalized(x, y + h);
            let numeric = [(ax - fx) / h, (bx - fx) / h, (ay - fy) / h, (by - fy) / h];
            for (a, n) in j.iter().zip(numeric) {
                assert!((a - n).abs() < 1e-5, "at ({x}, {y}): analytic {j:?}, numeric {numeric:?}");
            }
        }
    }

    #[test]
    fn distortion_round_trip_over_the_image() {
        let cam = CameraModel::study();
        for v in (0..cam.height).step_by(37) {
            for u in (0..cam.width).step_by(41) {
                let ray = cam.ray_of_distorted_pixel(u as f64, v as f64);
                let back = cam.project_distorted(&ray).unwrap();
                assert!(
                    (back.x - u as f64).abs() < 1e-6 && (back.y - v as f64).abs() < 1e-6,
                    "pixel ({u},{v}) came back as {back:?}"
                );
            }
        }
    }
}
