//! Levenberg–Marquardt refinement of the platform pose on SE(3), robust
//! (Huber, truncated), with the pose covariance from the normal equations;
//! and the tilt's standard deviation derived from it.
//!
//! **Perturbation convention: left.** A step `δ = [ω; ρ]` updates the pose as
//! `T ← exp(δ) · T`, so `δ` (and the covariance) lives in the *camera* frame:
//! for `P = R·X + t`, `∂P/∂ω = −[P]×`, `∂P/∂ρ = I`. The rotation block of
//! [`PoseEstimate::cov`] is therefore the covariance of `ω` in
//! `R_est = exp(ω)·R_true`, which is what [`tilt_with_sigma`] propagates.
//!
//! Everything is fixed-size (`Matrix6`, `Vector6`, 2×6 Jacobians): no heap.

use nalgebra::{Matrix2x6, Matrix3, Matrix6, Rotation3, SymmetricEigen, Vector2, Vector3, Vector6};

use super::homography::positive_finite;
use super::pnp::PointPair;
use super::se3::{so3_exp, so3_hat, Se3};
use super::tilt::{tilt_between, Tilt};
use crate::camera::Intrinsics;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LmParams {
    pub max_iterations: u32,
    /// Huber threshold on a point's 2D reprojection error, pixels: quadratic
    /// below, linear above (bounded influence for moderate outliers).
    pub huber_px: f64,
    /// A point with final reprojection error ≤ this is an inlier (mask, count, RMS).
    pub inlier_px: f64,
    /// Residuals above this (pixels) cost a constant and get zero weight
    /// (truncated Huber), so gross outliers do not pull at all. Must cover
    /// how far the initial pose may be off (tracking: motion since last frame).
    pub gate_px: f64,
    /// Initial Marquardt damping (relative to the diagonal of JᵀWJ).
    pub lambda_init: f64,
    /// Stop when the step's norm (rad and m mixed; both tiny near the optimum) is below this.
    pub min_step: f64,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub min_rel_cost_change: f64,
    /// Fewer weighted points than this → None (≥ 4 in any case).
    pub min_points: usize,
}

impl Default for LmParams {
    fn default() -> Self {
        // huber 1.5 px: ≥ 3σ of sub-pixel (LK/ORB) noise, so clean points are
        // all in the quadratic zone and the covariance formula holds.
        LmParams {
            max_iterations: 30,
            huber_px: 1.5,
            inlier_px: 3.0,
            gate_px: 12.0,
            lambda_init: 1e-3,
            min_step: 1e-10,
            min_rel_cost_change: 1e-12,
            min_points: 6,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseEstimate {
    /// Platform → camera.
    pub pose: Se3,
    /// RMS reprojection error over the final inliers, pixels.
    pub rms_px: f64,
    pub inliers: usize,
    /// Covariance of the left perturbation `[ω; ρ]` (rad, m), camera frame.
    pub cov: Matrix6<f64>,
    pub iterations: u32,
    /// True when stopped by the step/cost criteria, false at `max_iterations`.
    pub converged: bool,
}

/// Residual (projection − observation, px) and its 2×6 Jacobian w.r.t. the
/// left perturbation. None when the point is (nearly) behind the camera.
#[inline]
fn residual_and_jacobian<C: PointPair>(c: &C, k: &Intrinsics, pose: &Se3) -> Option<(Vector2<f64>, Matrix2x6<f64>)> {
    let p = pose.transform(&c.point());
    if p.z <= 1e-6 {
        return None;
    }
    let iz = 1.0 / p.z;
    let (xn, yn) = (p.x * iz, p.y * iz);
    let obs = c.pixel();
    let r = Vector2::new(k.fx * xn + k.cx - obs.x, k.fy * yn + k.cy - obs.y);
    // ∂π/∂P, 2×3.
    let (a, b) = (k.fx * iz, k.fy * iz);
    let dpi = nalgebra::Matrix2x3::new(a, 0.0, -a * xn, 0.0, b, -b * yn);
    let mut j = Matrix2x6::zeros();
    j.fixed_view_mut::<2, 3>(0, 0).copy_from(&(dpi * (-so3_hat(&p))));
    j.fixed_view_mut::<2, 3>(0, 3).copy_from(&dpi);
    Some((r, j))
}

/// Truncated Huber: cost ρ(s) of a residual norm s and its IRLS weight ρ'(s)/s.
#[inline]
fn robust(s: f64, k: f64, gate: f64) -> (f64, f64) {
    if s <= k {
        (0.5 * s * s, 1.0)
    } else if s <= gate {
        (k * s - 0.5 * k * k, k / s)
    } else {
        (k * gate - 0.5 * k * k, 0.0)
    }
}

/// Robust cost of a pose; points behind the camera cost as much as a gated one.
fn total_cost<C: PointPair>(corrs: &[C], k: &Intrinsics, pose: &Se3, p: &LmParams) -> f64 {
    let cap = robust(f64::INFINITY, p.huber_px, p.gate_px).0;
    corrs
        .iter()
        .map(|c| match k.project(&pose.transform(&c.point())) {
            Some(q) => robust((q - c.pixel()).norm(), p.huber_px, p.gate_px).0,
            None => cap,
        })
        .sum()
}

/// Normal equations at `pose`: (JᵀWJ, JᵀWr, Σ w|r|², points with w > 0).
fn normal_equations<C: PointPair>(
    corrs: &[C],
    k: &Intrinsics,
    pose: &Se3,
    p: &LmParams,
) -> (Matrix6<f64>, Vector6<f64>, f64, usize) {
    let mut h = Matrix6::zeros();
    let mut g = Vector6::zeros();
    let (mut wr2, mut n) = (0.0, 0usize);
    for c in corrs {
        let Some((r, j)) = residual_and_jacobian(c, k, pose) else {
            continue;
        };
        let (_, w) = robust(r.norm(), p.huber_px, p.gate_px);
        if w <= 0.0 {
            continue;
        }
        h += j.transpose() * j * w;
        g += j.transpose() * r * w;
        wr2 += w * r.norm_squared();
        n += 1;
    }
    (h, g, wr2, n)
}

/// True when JᵀWJ, once scaled to unit diagonal, is far from singular: the
/// points constrain all six degrees of freedom (not collinear, not one point).
fn well_conditioned(h: &Matrix6<f64>) -> bool {
    let mut d = Vector6::zeros();
    for i in 0..6 {
        if !positive_finite(h[(i, i)]) {
            return false;
        }
        d[i] = 1.0 / h[(i, i)].sqrt();
    }
    let hs = Matrix6::from_fn(|i, j| h[(i, j)] * d[i] * d[j]);
    let eig = SymmetricEigen::new(hs);
    let (mn, mx) = eig.eigenvalues.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &l| (a.min(l), b.max(l)));
    mn > 1e-12 * mx
}

/// Robust LM refinement of `init` (platform → camera) on all pairs; pairs
/// may have any z (3D reprojection). The final mask (error ≤ `inlier_px`)
/// goes to `inliers` (length ≥ `corrs.len()`).
///
/// Each iteration: IRLS weights at the current pose, normal equations
/// `(JᵀWJ + λ·diag) δ = −JᵀWr`, step `T ← exp(δ)·T` accepted if the robust
/// cost drops (damping by Nielsen's gain-ratio rule), else λ raised.
/// Covariance = σ̂²·(JᵀWJ)⁻¹ at the solution with σ̂² = Σ w|r|² / (2n − 6)
/// (n weighted points). Near the optimum clean points have w = 1, so this
/// is the usual Gauss–Newton covariance; it is an approximation for points
/// in the Huber zone. None: too few usable points, or a degenerate
/// configuration (e.g. collinear), or a non-finite result.
pub fn refine_lm<C: PointPair>(
    corrs: &[C],
    k: &Intrinsics,
    init: &Se3,
    p: &LmParams,
    inliers: &mut [bool],
) -> Option<PoseEstimate> {
    let n_all = corrs.len();
    if inliers.len() < n_all {
        return None;
    }
    let inliers = &mut inliers[..n_all];
    inliers.fill(false);
    let min_pts = p.min_points.max(4);
    if n_all < min_pts {
        return None;
    }
    let mut pose = *init;
    let mut cost = total_cost(corrs, k, &pose, p);
    if !cost.is_finite() {
        return None;
    }
    let mut lambda = p.lambda_init;
    let mut nu = 2.0;
    let mut converged = false;
    let mut iterations = 0;
    'outer: while iterations < p.max_iterations {
        iterations += 1;
        let (h, g, _, n) = normal_equations(corrs, k, &pose, p);
        if n < min_pts {
            return None;
        }
        if g.amax() <= 1e-15 * (1.0 + cost) {
            converged = true;
            break;
        }
        let dmax = (0..6).map(|i| h[(i, i)]).fold(0.0f64, f64::max);
        loop {
            let mut a = h;
            for i in 0..6 {
                a[(i, i)] += lambda * (h[(i, i)] + 1e-12 * dmax);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= nu;
                nu *= 2.0;
                if lambda > 1e12 {
                    break 'outer;
                }
                continue;
            };
            let delta = -chol.solve(&g);
            if delta.norm() < p.min_step {
                converged = true;
                // Take it if it does not hurt: it is below resolution anyway.
                let cand = Se3::exp(&delta) * pose;
                let c2 = total_cost(corrs, k, &cand, p);
                if c2 <= cost {
                    pose = cand;
                }
                break 'outer;
            }
            let cand = Se3::exp(&delta) * pose;
            let new_cost = total_cost(corrs, k, &cand, p);
            // Predicted decrease of the quadratic model: −(δᵀg + ½ δᵀHδ).
            let predicted = -(delta.dot(&g) + 0.5 * delta.dot(&(h * delta)));
            let actual = cost - new_cost;
            if new_cost.is_finite() && actual > 0.0 {
                let rho = if predicted > 0.0 { actual / predicted } else { 1.0 };
                lambda *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
                lambda = lambda.max(1e-15);
                nu = 2.0;
                let rel = actual / cost.max(1e-300);
                pose = cand;
                cost = new_cost;
                if rel < p.min_rel_cost_change {
                    converged = true;
                    break 'outer;
                }
                break;
            }
            if predicted <= 1e-14 * cost {
                // The model promises nothing measurable: at the minimum to
                // within rounding, no point ramping the damping up.
                converged = true;
                break 'outer;
            }
            lambda *= nu;
            nu *= 2.0;
            if lambda > 1e12 {
                // No descent left at any damping: we are at the minimum to
                // within rounding.
                converged = true;
                break 'outer;
            }
        }
    }
    // Keep the rotation exactly orthonormal after many left-multiplications.
    pose = pose.renormalized();
    let (h, _, wr2, n) = normal_equations(corrs, k, &pose, p);
    if n < min_pts || 2 * n <= 6 || !well_conditioned(&h) {
        return None;
    }
    let h_inv = h.cholesky()?.inverse();
    let sigma2 = wr2 / (2 * n - 6) as f64;
    let cov = h_inv * sigma2;
    let lim2 = p.inlier_px * p.inlier_px;
    let (mut s, mut cnt) = (0.0, 0usize);
    for (i, c) in corrs.iter().enumerate() {
        let e2 = super::pnp::reprojection_error_sq(c, k, &pose);
        if e2 <= lim2 {
            inliers[i] = true;
            s += e2;
            cnt += 1;
        }
    }
    let rms_px = if cnt > 0 { (s / cnt as f64).sqrt() } else { f64::INFINITY };
    if !cov.iter().all(|v| v.is_finite()) || !pose.t.iter().all(|v| v.is_finite()) {
        inliers.fill(false);
        return None;
    }
    Some(PoseEstimate { pose, rms_px, inliers: cnt, cov, iterations, converged })
}

/// Tilt of the estimate against the level reference `r_ref` (DATASET.md
/// convention, via `tilt::tilt_between`) and its 1-σ on each axis, degrees:
/// `σ² = diag(J Σ_ωω Jᵀ)`, `J = ∂tilt/∂ω` by central differences under the
/// same left perturbation `R ← exp(ω)·R` as the covariance.
pub fn tilt_with_sigma(r_ref: &Rotation3<f64>, est: &PoseEstimate) -> (Tilt, f64, f64) {
    let r = est.pose.rot;
    let tilt = tilt_between(r_ref, &r);
    // 1e-6 rad: central-difference error ~h²·θ''' ≈ 1e-12, rounding ~1e-10 relative.
    let h = 1e-6;
    let mut j = nalgebra::Matrix2x3::zeros();
    for a in 0..3 {
        let mut d = Vector3::zeros();
        d[a] = h;
        let tp = tilt_between(r_ref, &(so3_exp(&d) * r));
        let tm = tilt_between(r_ref, &(so3_exp(&-d) * r));
        j[(0, a)] = (tp.tilt_x_deg - tm.tilt_x_deg) / (2.0 * h);
        j[(1, a)] = (tp.tilt_y_deg - tm.tilt_y_deg) / (2.0 * h);
    }
    let s_rot: Matrix3<f64> = est.cov.fixed_view::<3, 3>(0, 0).into_owned();
    let c = j * s_rot * j.transpose();
    (tilt, c[(0, 0)].max(0.0).sqrt(), c[(1, 1)].max(0.0).sqrt())
}
