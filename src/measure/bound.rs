//! The tilt's Cramér–Rao bound: the smallest standard deviation of tilt x
//! and y an unbiased estimator can reach from given image measurements.
//!
//! Each measurement is a point of the level platform seen at a pixel, with
//! the information it carries about that pixel's position (a 2×2 matrix,
//! 1/px²): `∇I ∇Iᵀ / σ²` for one pixel of brightness, `Σ ∇I ∇Iᵀ / σ²` over
//! an LK window, `I / σ_px²` for a point located with isotropic noise. The
//! pose's Fisher information is `Σ Jᵀ A J`, `J` the Jacobian of the pixel
//! with respect to the pose; its inverse is the bound on the pose's
//! covariance. The pose is perturbed as the solver does it
//! (`geometry::lm`: left, camera frame, `[ω; ρ]`), and the tilt's σ comes
//! out of that covariance through `geometry::lm::tilt_with_sigma`, the
//! code's own tilt convention (DATASET.md).

use crate::camera::CameraModel;
use crate::geometry::lm::{tilt_with_sigma, PoseEstimate};
use crate::geometry::se3::{so3_hat, Se3};
use crate::reference::PlanePose;
use nalgebra::{Matrix2, Matrix2x3, Matrix2x6, Matrix6, Vector3};

/// Where the pixels of the measurements are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelSpace {
    /// As the sensor delivers them, through the lens' distortion.
    Sensor,
    /// Rectified (the pinhole part of the camera only).
    Rectified,
}

/// The pose's Fisher information, summed over measurements of the level
/// platform at `plane`.
pub struct Fisher {
    cam: CameraModel,
    space: PixelSpace,
    plane: PlanePose,
    info: Matrix6<f64>,
    samples: usize,
}

impl Fisher {
    pub fn new(cam: &CameraModel, space: PixelSpace, plane: &PlanePose) -> Self {
        Fisher { cam: *cam, space, plane: *plane, info: Matrix6::zeros(), samples: 0 }
    }

    /// The 2×6 Jacobian of the pixel of platform point `xy` (metres, z = 0)
    /// with respect to the pose's left perturbation `[ω; ρ]`. None behind the camera.
    pub fn pixel_jacobian(&self, xy: [f64; 2]) -> Option<Matrix2x6<f64>> {
        let p = self.plane.r_ref * Vector3::new(xy[0], xy[1], 0.0) + self.plane.t_ref;
        if p.z <= 1e-9 {
            return None;
        }
        let (x, y) = (p.x / p.z, p.y / p.z);
        // ∂(x, y)/∂P, then the lens, then the focal lengths.
        let dn = Matrix2x3::new(1.0 / p.z, 0.0, -x / p.z, 0.0, 1.0 / p.z, -y / p.z);
        let lens = match self.space {
            PixelSpace::Sensor => Matrix2::from_row_slice(&self.cam.distortion_jacobian(x, y)),
            PixelSpace::Rectified => Matrix2::identity(),
        };
        let dpx = Matrix2::new(self.cam.fx, 0.0, 0.0, self.cam.fy) * lens * dn;
        let mut j = Matrix2x6::zeros();
        j.fixed_view_mut::<2, 3>(0, 0).copy_from(&(dpx * -so3_hat(&p)));
        j.fixed_view_mut::<2, 3>(0, 3).copy_from(&dpx);
        Some(j)
    }

    /// Add one measurement: platform point `xy` with `info`, the
    /// information about its pixel position (1/px²).
    pub fn add(&mut self, xy: [f64; 2], info: &Matrix2<f64>) {
        if let Some(j) = self.pixel_jacobian(xy) {
            self.info += j.transpose() * info * j;
            self.samples += 1;
        }
    }

    /// Add a whole Fisher matrix of the same pose (measurements summed elsewhere).
    pub fn add_information(&mut self, info: &Matrix6<f64>, samples: usize) {
        self.info += info;
        self.samples += samples;
    }

    pub fn information(&self) -> &Matrix6<f64> {
        &self.info
    }

    pub fn samples(&self) -> usize {
        self.samples
    }

    /// The bound on the tilt's standard deviation, degrees (x, y); None when
    /// the measurements do not determine the pose (information not positive definite).
    pub fn tilt_sigma_deg(&self) -> Option<[f64; 2]> {
        // Scale rotation (rad) and translation (m) alike before inverting.
        let d = self.info.diagonal().map(|v| if v > 0.0 { 1.0 / v.sqrt() } else { 0.0 });
        if d.iter().any(|&v| v == 0.0 || !v.is_finite()) {
            return None;
        }
        let s = Matrix6::from_diagonal(&d);
        let scaled = s * self.info * s;
        // A direction the measurements do not see (all points on one line, say).
        let eig = scaled.symmetric_eigenvalues();
        if eig.min() <= 1e-12 * eig.max() {
            return None;
        }
        let cov = s * scaled.cholesky()?.inverse() * s;
        let est = PoseEstimate {
            pose: Se3::new(self.plane.r_ref, self.plane.t_ref),
            rms_px: 0.0,
            inliers: self.samples,
            cov,
            iterations: 0,
            converged: true,
        };
        let (_, sx, sy) = tilt_with_sigma(&self.plane.r_ref, &est);
        Some([sx, sy])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::lm::{refine_lm, LmParams};
    use crate::geometry::tilt::{tilted_pose, Tilt};
    use crate::messages::Correspondence;
    use rand::rngs::SmallRng;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    fn plane() -> PlanePose {
        PlanePose::from_rvec_tvec([2.7, -0.01, -0.04], [0.0, 0.0, 0.9], [0.0, 0.0, -0.03], None)
    }

    /// Points of the platform on a grid, 0.5 m × 0.4 m.
    fn grid() -> Vec<[f64; 2]> {
        let mut v = Vec::new();
        for i in 0..20 {
            for j in 0..16 {
                v.push([-0.25 + 0.5 * i as f64 / 19.0, -0.2 + 0.4 * j as f64 / 15.0]);
            }
        }
        v
    }

    #[test]
    fn the_pixel_jacobian_is_the_derivative_of_the_projection() {
        let cam = CameraModel::study();
        let pl = plane();
        let f = Fisher::new(&cam, PixelSpace::Sensor, &pl);
        let xy = [0.12, -0.07];
        let j = f.pixel_jacobian(xy).unwrap();
        let px = |d: &nalgebra::Vector6<f64>| {
            let t = Se3::exp(d).compose(&Se3::new(pl.r_ref, pl.t_ref));
            cam.project_distorted(&t.transform(&Vector3::new(xy[0], xy[1], 0.0))).unwrap()
        };
        for a in 0..6 {
            let mut d = nalgebra::Vector6::zeros();
            d[a] = 1e-6;
            let (p, m) = (px(&d), px(&-d));
            let num = [(p.x - m.x) / 2e-6, (p.y - m.y) / 2e-6];
            for (r, n) in num.iter().enumerate() {
                assert!((j[(r, a)] - n).abs() < 1e-4 * (1.0 + n.abs()), "∂px{r}/∂δ{a}: {} vs {n}", j[(r, a)]);
            }
        }
    }

    /// Points located with isotropic Gaussian noise σ_px: the pose solver
    /// (LM, the maximum-likelihood estimate) reaches the bound, so the
    /// spread of its tilt over noise realisations must match it.
    #[test]
    fn the_solver_reaches_the_bound_on_noisy_points() {
        let cam = CameraModel::study();
        let pl = plane();
        let sigma_px = 0.3;
        let mut f = Fisher::new(&cam, PixelSpace::Rectified, &pl);
        let pts = grid();
        for &p in &pts {
            f.add(p, &(Matrix2::identity() / (sigma_px * sigma_px)));
        }
        let bound = f.tilt_sigma_deg().expect("a grid determines the pose");
        let k = cam.intrinsics();
        let truth = Tilt { tilt_x_deg: 0.0, tilt_y_deg: 0.0, yaw_deg: 0.0 };
        let (r, t) = tilted_pose(&pl.r_ref, &pl.t_ref, &pl.pivot, &truth);
        let noise = Normal::new(0.0, sigma_px).unwrap();
        let mut rng = SmallRng::seed_from_u64(7);
        let runs = 400;
        let (mut sx, mut sy) = (0.0, 0.0);
        for _ in 0..runs {
            let pairs: Vec<Correspondence> = pts
                .iter()
                .map(|p| {
                    let x = r * Vector3::new(p[0], p[1], 0.0) + t;
                    let px = k.project(&x).unwrap();
                    Correspondence {
                        u: (px.x + noise.sample(&mut rng)) as f32,
                        v: (px.y + noise.sample(&mut rng)) as f32,
                        x: p[0] as f32,
                        y: p[1] as f32,
                        z: 0.0,
                        ..Default::default()
                    }
                })
                .collect();
            // Start off the truth, as a seed pose would be.
            let jolt = Se3::exp(&nalgebra::Vector6::from_fn(|_, _| rng.gen_range(-1e-3..1e-3)));
            let start = jolt.compose(&Se3::new(r, t));
            let mut mask = vec![false; pairs.len()];
            let est = refine_lm(&pairs, &k, &start, &LmParams::default(), &mut mask).expect("LM converges");
            let (tilt, _, _) = tilt_with_sigma(&pl.r_ref, &est);
            sx += tilt.tilt_x_deg.powi(2);
            sy += tilt.tilt_y_deg.powi(2);
        }
        let (ex, ey) = ((sx / runs as f64).sqrt(), (sy / runs as f64).sqrt());
        // 400 runs: the RMS is within ±10 % of its expectation with ~95 % probability (±7 %, 2σ).
        for (e, b, axis) in [(ex, bound[0], "x"), (ey, bound[1], "y")] {
            assert!((e / b - 1.0).abs() < 0.1, "tilt {axis}: spread {e:.5}° against the bound {b:.5}°");
        }
    }

    #[test]
    fn information_adds_up_and_a_line_of_points_does_not_determine_the_pose() {
        let cam = CameraModel::study();
        let pl = plane();
        let mut one = Fisher::new(&cam, PixelSpace::Sensor, &pl);
        for &p in &grid() {
            one.add(p, &Matrix2::identity());
        }
        let b1 = one.tilt_sigma_deg().unwrap();
        // Four times the information: half the σ.
        let mut four = Fisher::new(&cam, PixelSpace::Sensor, &pl);
        four.add_information(&(one.information() * 4.0), one.samples() * 4);
        let b4 = four.tilt_sigma_deg().unwrap();
        assert!((b4[0] * 2.0 - b1[0]).abs() < 1e-12 && (b4[1] * 2.0 - b1[1]).abs() < 1e-12);
        let mut line = Fisher::new(&cam, PixelSpace::Sensor, &pl);
        for i in 0..50 {
            line.add([i as f64 * 0.01 - 0.25, 0.0], &Matrix2::identity());
        }
        assert_eq!(line.tilt_sigma_deg(), None);
    }
}
