//! Planar PnP: the 2D–3D pairs, a robust start (RANSAC over 4-point plane
//! homographies) and the reprojection helpers. The refinement is in `lm.rs`.
//!
//! Nothing here allocates: the caller owns the correspondences and the
//! inlier mask; hypotheses live on the stack.

use nalgebra::{Point2, Vector3};

use super::homography::{
    fit_homography_iter, homography_4pt, pose_from_plane_homography, quads_orientation_consistent,
};
use super::se3::Se3;
use crate::camera::Intrinsics;
use crate::messages::Correspondence;

/// What the solvers read of a 2D–3D pair. The solvers are generic over it so
/// that the f32 shared-memory [`Correspondence`] and the f64 [`Pair64`]
/// (offline evaluation, baselines, tests that must not see f32 rounding) go
/// through the same code. Monomorphised: no dynamic dispatch, no allocation.
pub trait PointPair {
    /// Undistorted pixel, as f64.
    fn pixel(&self) -> Point2<f64>;
    /// Platform-frame point, metres, as f64.
    fn point(&self) -> Vector3<f64>;
    #[inline]
    fn is_finite(&self) -> bool {
        let (p, x) = (self.pixel(), self.point());
        p.x.is_finite() && p.y.is_finite() && x.iter().all(|v| v.is_finite())
    }
}

impl Correspondence {
    #[inline]
    pub fn pixel(&self) -> Point2<f64> {
        Point2::new(self.u as f64, self.v as f64)
    }
    #[inline]
    pub fn point(&self) -> Vector3<f64> {
        Vector3::new(self.x as f64, self.y as f64, self.z as f64)
    }
}

impl PointPair for Correspondence {
    #[inline]
    fn pixel(&self) -> Point2<f64> {
        Correspondence::pixel(self)
    }
    #[inline]
    fn point(&self) -> Vector3<f64> {
        Correspondence::point(self)
    }
}

/// A 2D–3D pair in f64 (same meaning as [`Correspondence`]). f32 storage
/// rounds pixels to ~3·10⁻⁵ px, which alone leaves ~10⁻⁶° of tilt noise.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pair64 {
    pub pixel: Point2<f64>,
    pub point: Vector3<f64>,
}

impl PointPair for Pair64 {
    #[inline]
    fn pixel(&self) -> Point2<f64> {
        self.pixel
    }
    #[inline]
    fn point(&self) -> Vector3<f64> {
        self.point
    }
}

impl From<&Pair64> for Correspondence {
    fn from(p: &Pair64) -> Self {
        Correspondence {
            u: p.pixel.x as f32,
            v: p.pixel.y as f32,
            x: p.point.x as f32,
            y: p.point.y as f32,
            z: p.point.z as f32,
            score: 0.0,
        }
    }
}

#[inline]
fn on_plane<C: PointPair>(c: &C) -> bool {
    c.point().z.abs() <= PLANE_Z_TOL_M
}

/// Points farther than this from `z = 0` (metres) do not take part in the
/// homography hypotheses or the homography re-fit: the platform is planar, so
/// such a point is either a feature off the platform or an error. They are
/// still scored by full 3D reprojection (and `refine_lm` uses any z).
pub const PLANE_Z_TOL_M: f64 = 1e-4;

/// Squared reprojection error (px²) of one pair under `pose`; +∞ behind the camera.
#[inline]
pub fn reprojection_error_sq<C: PointPair>(c: &C, k: &Intrinsics, pose: &Se3) -> f64 {
    match k.project(&pose.transform(&c.point())) {
        Some(p) => (p - c.pixel()).norm_squared(),
        None => f64::INFINITY,
    }
}

/// RMS reprojection error (px) over the pairs where `mask` is true (all when
/// None). +∞ when no pair is selected, or a selected point is behind the camera.
pub fn reprojection_rms<C: PointPair>(corrs: &[C], k: &Intrinsics, pose: &Se3, mask: Option<&[bool]>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for (i, c) in corrs.iter().enumerate() {
        if mask.is_none_or(|m| m.get(i).copied().unwrap_or(false)) {
            s += reprojection_error_sq(c, k, pose);
            n += 1;
        }
    }
    if n == 0 {
        f64::INFINITY
    } else {
        (s / n as f64).sqrt()
    }
}

/// Least-squares plane homography (platform `(x, y)` → normalised image
/// coordinates) over the pairs on the plane where `mask` is true.
pub fn fit_plane_homography<C: PointPair>(
    corrs: &[C],
    k: &Intrinsics,
    mask: Option<&[bool]>,
) -> Option<nalgebra::Matrix3<f64>> {
    let it = corrs.iter().enumerate().map(move |(i, c)| {
        let on = mask.is_none_or(|m| m.get(i).copied().unwrap_or(false)) && on_plane(c);
        let x = c.point();
        (Point2::new(x.x, x.y), k.normalize(&c.pixel()), if on { 1.0 } else { 0.0 })
    });
    fit_homography_iter(it)
}

/// Small, fast, deterministic generator (SplitMix64). Not for cryptography;
/// here so that RANSAC is reproducible from a seed and allocation-free.
#[derive(Clone, Debug)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }
    #[inline]
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `0..n` (multiply-shift; bias < n/2⁶⁴).
    #[inline]
    pub(crate) fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
    /// Uniform in [0, 1).
    #[inline]
    #[allow(dead_code)]
    pub(crate) fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Standard normal (Box–Muller; one of the pair is dropped, fine for tests).
    #[allow(dead_code)]
    pub(crate) fn gauss(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacParams {
    /// Hard cap on hypotheses (the adaptive count usually stops much earlier).
    pub max_iterations: u32,
    /// Inlier threshold on the reprojection error, pixels.
    pub threshold_px: f64,
    /// Probability of drawing at least one all-inlier sample, for the adaptive count.
    pub confidence: f64,
    /// Fewer inliers than this (and never fewer than 4) → None.
    pub min_inliers: usize,
    pub seed: u64,
}

impl Default for RansacParams {
    fn default() -> Self {
        // 3 px: several σ of ORB keypoint noise, yet well below the motion of
        // a wrong match on this geometry. 500 hypotheses cover 50 % outliers
        // at 0.999 (≈ 110 needed) with room to spare.
        RansacParams { max_iterations: 500, threshold_px: 3.0, confidence: 0.999, min_inliers: 12, seed: 0x7117_CA11 }
    }
}

/// Hypotheses needed so that one sample of 4 is all inliers with probability
/// `confidence`, at inlier ratio `w`.
fn adaptive_iterations(confidence: f64, w: f64, cap: u32) -> u32 {
    let p4 = w.powi(4);
    if p4 >= 1.0 - 1e-12 {
        return 1;
    }
    if p4 <= 1e-12 {
        return cap;
    }
    let n = (1.0 - confidence).ln() / (1.0 - p4).ln();
    if n.is_finite() && n < cap as f64 {
        n.ceil().max(1.0) as u32
    } else {
        cap
    }
}

/// Count pairs within `thr2` (px²) under `pose`; returns (count, MSAC cost,
/// count among plane points). Writes the mask when given.
fn score<C: PointPair>(
    corrs: &[C],
    k: &Intrinsics,
    pose: &Se3,
    thr2: f64,
    mut mask: Option<&mut [bool]>,
) -> (usize, f64, usize) {
    let (mut n, mut cost, mut n_plane) = (0usize, 0.0, 0usize);
    for (i, c) in corrs.iter().enumerate() {
        let e2 = reprojection_error_sq(c, k, pose);
        let inl = e2 < thr2;
        if inl {
            n += 1;
            cost += e2;
            if on_plane(c) {
                n_plane += 1;
            }
        } else {
            cost += thr2;
        }
        if let Some(m) = mask.as_deref_mut() {
            m[i] = inl;
        }
    }
    (n, cost, n_plane)
}

/// Robust initial pose of the (planar) platform: RANSAC over 4-point plane
/// homographies, each turned into a pose and scored by reprojection error in
/// pixels (MSAC: inlier count, ties broken by truncated squared error), with
/// the adaptive hypothesis count; then re-fitted on all inliers (DLT, twice,
/// re-scoring each time). Only pairs with `|z| ≤ PLANE_Z_TOL_M` are sampled
/// and used in the re-fit (the platform is planar); all are scored.
///
/// `inliers` (length ≥ `corrs.len()`) receives the final mask. Returns the
/// pose (platform → camera) and the inlier count, or None (degenerate
/// configuration, too few pairs, fewer than `min_inliers` inliers). The pose
/// is algebraic; `refine_lm` is meant to follow. Deterministic given `seed`.
pub fn ransac_planar_pose<C: PointPair>(
    corrs: &[C],
    k: &Intrinsics,
    p: &RansacParams,
    inliers: &mut [bool],
) -> Option<(Se3, usize)> {
    let n = corrs.len();
    if inliers.len() < n {
        return None;
    }
    let inliers = &mut inliers[..n];
    inliers.fill(false);
    let eligible = |c: &C| c.is_finite() && on_plane(c);
    let n_eligible = corrs.iter().filter(|c| eligible(c)).count();
    if n_eligible < 4 {
        return None;
    }
    let thr2 = p.threshold_px * p.threshold_px;
    let cap = p.max_iterations.max(1);
    let mut needed = cap;
    let mut rng = SplitMix64::new(p.seed);
    let mut best: Option<(Se3, usize, f64)> = None;
    let mut it = 0u32;
    while it < needed {
        it += 1;
        // Draw 4 distinct plane points (rejection sampling; bounded tries).
        let mut idx = [usize::MAX; 4];
        let mut got = 0;
        for _ in 0..64 {
            let j = rng.below(n);
            if eligible(&corrs[j]) && !idx[..got].contains(&j) {
                idx[got] = j;
                got += 1;
                if got == 4 {
                    break;
                }
            }
        }
        if got < 4 {
            continue;
        }
        let src = idx.map(|j| Point2::from(corrs[j].point().xy()));
        let dst = idx.map(|j| k.normalize(&corrs[j].pixel()));
        if !quads_orientation_consistent(&src, &dst) {
            continue;
        }
        let Some(pose) = homography_4pt(&src, &dst).and_then(|h| pose_from_plane_homography(&h)) else {
            continue;
        };
        let (cnt, cost, cnt_plane) = score(corrs, k, &pose, thr2, None);
        let better = match best {
            None => true,
            Some((_, bc, bcost)) => cnt > bc || (cnt == bc && cost < bcost),
        };
        if better {
            best = Some((pose, cnt, cost));
            needed = adaptive_iterations(p.confidence, cnt_plane as f64 / n_eligible as f64, cap);
        }
    }
    let (mut pose, _, _) = best?;
    let (mut count, _, _) = score(corrs, k, &pose, thr2, Some(inliers));
    // Re-fit on all inliers: the minimal-sample pose carries the noise of 4 points.
    for _ in 0..2 {
        let Some(refit) = fit_plane_homography(corrs, k, Some(inliers)).and_then(|h| pose_from_plane_homography(&h))
        else {
            break;
        };
        let (c2, _, _) = score(corrs, k, &refit, thr2, None);
        if c2 < count {
            break;
        }
        pose = refit;
        count = score(corrs, k, &pose, thr2, Some(inliers)).0;
    }
    if count < p.min_inliers.max(4) {
        inliers.fill(false);
        return None;
    }
    Some((pose, count))
}
