//! `DirectAligner`: Gauss–Newton on the platform's pose and the frame's
//! photometry over the reference's textured pixels, with robust weights and
//! the cluster-robust covariance. Every buffer is sized at construction: an
//! alignment allocates nothing.

use super::select::{select, Selection};
use super::DirectConfig;
use crate::camera::CameraModel;
use crate::geometry::Se3;
use crate::measure::error::{ensure, MeasureError, Result};
use crate::reference::ReferenceKeyframe;
use nalgebra::{Matrix6, SMatrix, SVector, Vector3, Vector6};
use opencv::core::{self, Size};
use opencv::prelude::*;

/// Parameters: the pose's left perturbation [ω; ρ] (6), gain, offset, and
/// the gain's field across the image: linear in x and y, quadratic in x², y², xy.
const NP: usize = 13;
/// The gain field's parameters (`gain_ramp`), at the end.
const FIELD: usize = 8;
type Mat = SMatrix<f64, NP, NP>;
type VecP = SVector<f64, NP>;

/// Huber's weights for this many iterations, Tukey's after (the biweight
/// needs a scale and a start near the answer to be safe).
const HUBER_ITERATIONS: u32 = 3;

/// JᵀWJ and the residuals' scale come from every SUBSAMPLE-th pixel: they
/// only shape the step, while the gradient JᵀWr, whose zero is the answer,
/// sums every pixel.
const SUBSAMPLE: usize = 4;

/// The first iterations, from afar, linearise every COARSE_STRIDE-th pixel
/// only; once their step is within COARSE_DONE_STEPS times the last one's
/// resolution (`min_step_rad`), every pixel.
const COARSE_STRIDE: usize = 4;
const COARSE_DONE_STEPS: f64 = 10.0;

/// The 1.4826·MAD estimate of a Gaussian σ.
const MAD_TO_SIGMA: f64 = 1.4826;

/// One keyframe's alignment (`DirectAligner::align`).
#[derive(Debug, Clone, Copy)]
pub struct DirectResult {
    /// Platform → camera.
    pub pose: Se3,
    /// Covariance of the pose's left perturbation [ω; ρ] (rad, m).
    pub cov: Matrix6<f64>,
    pub iterations: u32,
    pub converged: bool,
    /// The share of the pixels inside the frame that kept a weight.
    pub inlier_share: f64,
    /// The residuals' robust σ (gray levels).
    pub sigma_gray: f64,
}

/// The reference's textured pixels and every buffer an alignment needs.
pub struct DirectAligner {
    images: Images,
    fit: Fit,
}

/// An 8-bit image as floats, blurred by `sigma` (> 0) for the comparison.
struct Images {
    float: core::Mat,
    blurred: core::Mat,
    sigma: f64,
}

impl Images {
    fn new(w: i32, h: i32, sigma: f64) -> Result<Self> {
        let float = core::Mat::new_rows_cols_with_default(h, w, core::CV_32F, core::Scalar::all(0.0))?;
        Ok(Images { blurred: float.try_clone()?, float, sigma })
    }

    /// `src` (8-bit, this size) as the comparison reads it.
    fn load(&mut self, src: &impl MatTraitConst) -> Result<&[f32]> {
        src.convert_to(&mut self.float, core::CV_32F, 1.0, 0.0)?;
        if self.sigma > 0.0 {
            let s = self.sigma;
            opencv::imgproc::gaussian_blur(
                &self.float,
                &mut self.blurred,
                Size::new(0, 0),
                s,
                s,
                core::BORDER_REFLECT,
            )?;
            Ok(self.blurred.data_typed()?)
        } else {
            Ok(self.float.data_typed()?)
        }
    }
}

/// The Gauss–Newton: the pixels and the per-pixel buffers.
struct Fit {
    cfg: DirectConfig,
    cam: CameraModel,
    /// Frames come as the sensor delivered them (projected through the lens
    /// distortion), else rectified.
    sensor: bool,
    sel: Selection,
    residual: Vec<f32>,
    weight: Vec<f32>,
    jac: Vec<[f32; NP]>,
    scratch: Vec<f32>,
    /// This iteration linearises every `stride`-th pixel.
    stride: usize,
    cluster_sum: Vec<VecP>,
}

/// Bilinear samples of an image around one point: fractions fixed,
/// integer offsets from the point's cell.
struct Around<'a> {
    img: &'a [f32],
    w: usize,
    base: usize,
    fx: f32,
    fy: f32,
}

impl Around<'_> {
    #[inline]
    fn at(&self, dx: isize, dy: isize) -> f32 {
        let i = (self.base as isize + dy * self.w as isize + dx) as usize;
        let (a, b) = (self.img[i], self.img[i + 1]);
        let (c, d) = (self.img[i + self.w], self.img[i + self.w + 1]);
        let top = a + self.fx * (b - a);
        let bottom = c + self.fx * (d - c);
        top + self.fy * (bottom - top)
    }
}

impl DirectAligner {
    /// Pick the reference's pixels and size the buffers. `cam` is the camera
    /// the keyframes come from; `sensor`: they come unrectified.
    pub fn new(reference: &ReferenceKeyframe, cam: &CameraModel, cfg: &DirectConfig, sensor: bool) -> Result<Self> {
        cfg.check().map_err(MeasureError::config("direct"))?;
        ensure!(
            cam.width == reference.width && cam.height == reference.height,
            MeasureError::CameraMismatch {
                part: "[direct]",
                camera: [cam.width, cam.height],
                reference: [reference.width, reference.height]
            }
        );
        let (w, h) = (cam.width as i32, cam.height as i32);
        // The rectified reference: its pixels' points on the plane are exact,
        // and the lens maps them into sensor frames.
        let source = &reference.image;
        ensure!(source.len() == (w * h) as usize, MeasureError::NoReferenceImage { purpose: "align with" });
        // The frames' buffers blur the reference first, as the frames will be.
        let mut images = Images::new(w, h, cfg.blur_sigma)?;
        let sel = select(reference, images.load(&core::Mat::new_rows_cols_with_data::<u8>(h, w, source)?)?, cfg)?;
        let n = sel.plane_xy.len();
        let fit = Fit {
            cfg: cfg.clone(),
            cam: *cam,
            sensor,
            residual: vec![0.0; n],
            weight: vec![0.0; n],
            jac: vec![[0.0; NP]; n],
            scratch: Vec::with_capacity(n),
            stride: 1,
            cluster_sum: vec![VecP::zeros(); sel.clusters],
            sel,
        };
        Ok(DirectAligner { images, fit })
    }

    pub fn config(&self) -> &DirectConfig {
        &self.fit.cfg
    }

    /// Align `frame` (the keyframe's image, `cam`'s size) from `start`, with
    /// the frame's photometry starting at `gain`, `offset`. None when too few
    /// pixels land in the frame or the normal equations are singular.
    pub fn align(&mut self, frame: &[u8], start: &Se3, gain: f64, offset: f64) -> Option<DirectResult> {
        let (w, h) = (self.fit.cam.width as usize, self.fit.cam.height as usize);
        if frame.len() < w * h {
            return None;
        }
        let src = core::Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &frame[..w * h]).ok()?;
        let image = self.images.load(&src).ok()?;
        self.fit.iterate(image, start, gain, offset)
    }
}

impl Fit {
    fn iterate(&mut self, frame: &[f32], start: &Se3, gain: f64, offset: f64) -> Option<DirectResult> {
        let mut pose = *start;
        let mut photo = [gain, offset, 0.0, 0.0, 0.0, 0.0, 0.0];
        let mut result = None;
        let mut last_a = None;
        self.stride = COARSE_STRIDE;
        for it in 0..self.cfg.max_iterations {
            let used = self.linearise(frame, &pose, &photo);
            if used < 100 {
                return None;
            }
            let sigma = self.robust_sigma();
            if sigma.is_nan() || sigma <= 0.0 {
                return None;
            }
            let tukey = it >= HUBER_ITERATIONS;
            let inliers = self.weigh(sigma, tukey);
            let (hm, g) = self.normal_equations();
            let chol = hm.cholesky()?;
            let delta = -chol.solve(&g);
            let step = Vector6::new(delta[0], delta[1], delta[2], delta[3], delta[4], delta[5]);
            pose = Se3::exp(&step) * pose;
            for (p, d) in photo.iter_mut().zip(delta.iter().skip(6)) {
                *p += d;
            }
            let rotation_step = Vector3::new(delta[0], delta[1], delta[2]).norm();
            let converged = tukey && self.stride == 1 && rotation_step < self.cfg.min_step_rad;
            if self.stride > 1
                && (rotation_step < COARSE_DONE_STEPS * self.cfg.min_step_rad || it + 3 >= self.cfg.max_iterations)
            {
                self.stride = 1;
            }
            last_a = Some(chol);
            result = Some(DirectResult {
                pose,
                cov: Matrix6::zeros(),
                iterations: it + 1,
                converged,
                inlier_share: inliers as f64 / used as f64,
                sigma_gray: sigma,
            });
            if converged {
                break;
            }
        }
        // The covariance of the last linearisation (its step is below what it resolves).
        let (mut r, chol) = (result?, last_a?);
        r.cov = self.covariance(&chol.inverse());
        Some(r)
    }

    /// Residual, Jacobian row and validity of every pixel at `pose` and
    /// `photo`; the number of pixels inside the frame. Outside: residual NaN.
    fn linearise(&mut self, frame: &[f32], pose: &Se3, photo: &[f64; NP - 6]) -> usize {
        let c = &self.cam;
        let (w, h) = (c.width as usize, c.height as usize);
        let (umax, vmax) = ((w - 3) as f64, (h - 3) as f64);
        let r = pose.rot.matrix();
        let (r00, r01, r10, r11, r20, r21) = (r[(0, 0)], r[(0, 1)], r[(1, 0)], r[(1, 1)], r[(2, 0)], r[(2, 1)]);
        let t = pose.t;
        let ramp = if self.cfg.gain_ramp { 1.0 } else { 0.0 };
        let (iw, ih) = (1.0 / w as f64, 1.0 / h as f64);
        let mut used = 0;
        for (i, xy) in self.sel.plane_xy.iter().enumerate() {
            self.residual[i] = f32::NAN;
            if i % self.stride != 0 {
                continue;
            }
            let pc = Vector3::new(
                r00 * xy[0] + r01 * xy[1] + t.x,
                r10 * xy[0] + r11 * xy[1] + t.y,
                r20 * xy[0] + r21 * xy[1] + t.z,
            );
            if pc.z <= 1e-6 {
                continue;
            }
            let iz = 1.0 / pc.z;
            let (xn, yn) = (pc.x * iz, pc.y * iz);
            // The lens: distorted coordinates and their 2x2 Jacobian (identity when rectified).
            let (xd, yd, d) = if self.sensor {
                let (xd, yd) = c.distort_normalized(xn, yn);
                (xd, yd, c.distortion_jacobian(xn, yn))
            } else {
                (xn, yn, [1.0, 0.0, 0.0, 1.0])
            };
            let (u, v) = (c.fx * xd + c.cx, c.fy * yd + c.cy);
            if !(u >= 1.0 && v >= 1.0 && u < umax && v < vmax) {
                continue;
            }
            let (x0, y0) = (u as usize, v as usize);
            let s = Around { img: frame, w, base: y0 * w + x0, fx: (u - x0 as f64) as f32, fy: (v - y0 as f64) as f32 };
            let value = s.at(0, 0);
            let gu = 0.5 * (s.at(1, 0) - s.at(-1, 0)) as f64;
            let gv = 0.5 * (s.at(0, 1) - s.at(0, -1)) as f64;
            // ∂I/∂(xd, yd) then through the lens to ∂I/∂(xn, yn).
            let (au, av) = (gu * c.fx, gv * c.fy);
            let (ax, ay) = (au * d[0] + av * d[2], au * d[1] + av * d[3]);
            // ∂I/∂Pc (camera frame), then the left perturbation: ∂Pc = ω × Pc + ρ.
            let b = Vector3::new(ax * iz, ay * iz, -(ax * xn + ay * yn) * iz);
            let jw = pc.cross(&b);
            let reference = self.sel.value[i] as f64;
            let (ux, uy) = (u * iw - 0.5, v * ih - 0.5);
            let field = [ux, uy, ux * ux, uy * uy, ux * uy];
            let gain = photo[0] + field.iter().zip(&photo[2..]).map(|(f, p)| f * p).sum::<f64>();
            self.residual[i] = (value as f64 - (gain * reference + photo[1])) as f32;
            self.jac[i] = [
                jw.x as f32,
                jw.y as f32,
                jw.z as f32,
                b.x as f32,
                b.y as f32,
                b.z as f32,
                -reference as f32,
                -1.0,
                (-reference * field[0] * ramp) as f32,
                (-reference * field[1] * ramp) as f32,
                (-reference * field[2] * ramp) as f32,
                (-reference * field[3] * ramp) as f32,
                (-reference * field[4] * ramp) as f32,
            ];
            used += 1;
        }
        used
    }

    /// The robust σ of the residuals inside the frame (1.4826·MAD about 0).
    fn robust_sigma(&mut self) -> f64 {
        self.scratch.clear();
        self.scratch.extend(self.residual.iter().step_by(SUBSAMPLE).filter(|r| r.is_finite()).map(|r| r.abs()));
        if self.scratch.is_empty() {
            return 0.0;
        }
        let mid = self.scratch.len() / 2;
        let median = *self.scratch.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
        MAD_TO_SIGMA * median as f64
    }

    /// IRLS weights at scale `sigma`: Huber's, or Tukey's biweight. The count with a weight.
    fn weigh(&mut self, sigma: f64, tukey: bool) -> usize {
        let huber = (self.cfg.huber_sigmas * sigma) as f32;
        let cut = (self.cfg.tukey_sigmas * sigma) as f32;
        let mut n = 0;
        for (w, &r) in self.weight.iter_mut().zip(&self.residual) {
            *w = if !r.is_finite() {
                0.0
            } else if tukey {
                let u = r / cut;
                if u.abs() < 1.0 {
                    (1.0 - u * u) * (1.0 - u * u)
                } else {
                    0.0
                }
            } else if r.abs() <= huber {
                1.0
            } else {
                huber / r.abs()
            };
            n += (*w > 0.0) as usize;
        }
        n
    }

    /// JᵀWJ and JᵀWr; the ramp's block made inert when it is not fitted.
    fn normal_equations(&self) -> (Mat, VecP) {
        let mut hm = [[0.0f64; NP]; NP];
        let mut g = [0.0f64; NP];
        for (i, ((j, &w), &r)) in self.jac.iter().zip(&self.weight).zip(&self.residual).enumerate() {
            if w <= 0.0 {
                continue;
            }
            let (w, r) = (w as f64, r as f64);
            for a in 0..NP {
                g[a] += w * r * j[a] as f64;
            }
            if i % SUBSAMPLE == 0 {
                for a in 0..NP {
                    let wa = w * j[a] as f64;
                    for b in a..NP {
                        hm[a][b] += wa * j[b] as f64;
                    }
                }
            }
        }
        let mut m = Mat::zeros();
        for a in 0..NP {
            for b in a..NP {
                m[(a, b)] = hm[a][b] * (SUBSAMPLE / self.stride) as f64;
                m[(b, a)] = m[(a, b)];
            }
        }
        if !self.cfg.gain_ramp {
            for a in FIELD..NP {
                m.row_mut(a).fill(0.0);
                m.column_mut(a).fill(0.0);
                m[(a, a)] = 1.0;
            }
        }
        (m, VecP::from_column_slice(&g))
    }

    /// The pose's covariance, robust to residuals correlated within a block
    /// of the reference: A·(Σ_blocks s sᵀ)·A with A = (JᵀWJ)⁻¹ and s a
    /// block's Σ w·J·r.
    fn covariance(&mut self, a: &Mat) -> Matrix6<f64> {
        self.cluster_sum.iter_mut().for_each(|s| s.fill(0.0));
        for (i, ((j, &w), &r)) in self.jac.iter().zip(&self.weight).zip(&self.residual).enumerate() {
            if w <= 0.0 {
                continue;
            }
            let s = &mut self.cluster_sum[self.sel.cluster[i] as usize];
            let wr = (w * r) as f64;
            for (k, jk) in j.iter().enumerate() {
                s[k] += wr * *jk as f64;
            }
        }
        let mut meat = Mat::zeros();
        for s in &self.cluster_sum {
            meat += s * s.transpose();
        }
        let cov = a * meat * a;
        cov.fixed_view::<6, 6>(0, 0).into_owned()
    }
}
