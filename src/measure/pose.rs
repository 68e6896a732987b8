//! The pose stage: planar PnP on the screened 2D–3D pairs — a robust start
//! (RANSAC over 4-point homographies) refined by Levenberg–Marquardt on SE(3)
//! with a robust kernel — then the tilt by the DATASET.md convention, its
//! standard deviation, and the verdict: valid, or invalid with a reason.

use crate::camera::Intrinsics;
use crate::geometry::{ransac_planar_pose, refine_lm, tilt_with_sigma, LmParams, RansacParams, Se3};
use crate::messages::Correspondence;
use crate::messages::{InvalidReason, Measurement};
use nalgebra::Rotation3;
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseConfig {
    /// Fewer inliers than this: invalid (too_few_inliers).
    pub min_inliers: usize,
    /// Inlier reprojection RMS above this (pixels): invalid (high_reprojection).
    pub max_rms_px: f64,
    /// Tilt standard deviation above this on either axis (degrees): invalid (high_sigma).
    pub max_sigma_deg: f64,
    /// Share of the 4x4 image grid cells with inliers below this: invalid (poor_spread).
    pub min_spread: f64,
    /// RANSAC inlier threshold (pixels).
    pub ransac_threshold_px: f64,
    pub ransac_iterations: u32,
    /// Huber kernel width for LM (pixels).
    pub huber_px: f64,
    /// A pair counts as an LM inlier under this residual (pixels).
    pub inlier_px: f64,
    /// The temporal filter's window (seconds; 0 = off): the published tilt
    /// is the mean of the last `filter_window_s` of valid measurements, at a
    /// lag of half the window (`filter.rs`). Off for step-response tests.
    pub filter_window_s: f64,
    /// The Huber width in robust standard deviations of the solution's own
    /// residuals (re-estimated until it settles, `huber_px` the widest);
    /// 0: `huber_px` as it is. Set by `[refine] huber_sigmas` for the
    /// refined pairs, not a `[pose]` key.
    #[serde(skip)]
    pub huber_sigmas: f64,
}

impl PoseConfig {
    /// The verdict on a solved pose by these limits: the first one it
    /// misses (inliers, spread, reprojection RMS, σ), or None.
    pub fn verdict(&self, o: &PoseOutcome) -> InvalidReason {
        let (sx, sy) = (o.sigma_x_deg, o.sigma_y_deg);
        if o.inliers < self.min_inliers {
            InvalidReason::TooFewInliers
        } else if o.spread < self.min_spread {
            InvalidReason::PoorSpread
        } else if o.rms_px > self.max_rms_px {
            InvalidReason::HighReprojection
        } else if !(sx.is_finite() && sy.is_finite()) || sx.max(sy) > self.max_sigma_deg {
            InvalidReason::HighSigma
        } else {
            InvalidReason::None
        }
    }
}

impl PoseConfig {
    /// Set `o`'s validity and reason by these limits (`verdict`).
    pub fn judge(&self, o: &mut PoseOutcome) {
        let reason = self.verdict(o);
        o.valid = reason == InvalidReason::None;
        o.reason = reason.code();
    }
}

impl Default for PoseConfig {
    fn default() -> Self {
        PoseConfig {
            min_inliers: 30,
            max_rms_px: 1.5,
            max_sigma_deg: 0.1,
            min_spread: 0.3,
            ransac_threshold_px: 3.0,
            ransac_iterations: 300,
            huber_px: 1.5,
            inlier_px: 3.0,
            filter_window_s: 0.0,
            huber_sigmas: 0.0,
        }
    }
}

pub struct PoseSolver {
    cfg: PoseConfig,
    k: Intrinsics,
    r_ref: Rotation3<f64>,
    width: f64,
    height: f64,
    mask: Vec<bool>,
    /// Scratch for the residuals' median (`huber_sigmas`).
    residuals: Vec<f64>,
    /// Last good pose, the start for the next solve when RANSAC is not needed.
    pub last_pose: Option<Se3>,
}

/// The solver's verdict on one frame, before the stage stamps it.
#[derive(Debug, Clone, Copy, Default)]
pub struct PoseOutcome {
    pub valid: bool,
    pub reason: u16,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub yaw_deg: f64,
    pub sigma_x_deg: f64,
    pub sigma_y_deg: f64,
    pub rms_px: f64,
    pub inliers: usize,
    /// Share of the 4x4 image grid cells holding inliers.
    pub spread: f64,
}

impl PoseSolver {
    pub fn new(
        cfg: &PoseConfig,
        k: Intrinsics,
        r_ref: Rotation3<f64>,
        width: u32,
        height: u32,
        max_pairs: usize,
    ) -> Self {
        PoseSolver {
            cfg: cfg.clone(),
            k,
            r_ref,
            width: width as f64,
            height: height as f64,
            mask: vec![false; max_pairs],
            residuals: Vec::with_capacity(max_pairs),
            last_pose: None,
        }
    }

    /// A new level (re-reference): tilt is measured from `r_ref` from now on,
    /// and the last pose no longer serves as a prior.
    pub fn set_level(&mut self, r_ref: Rotation3<f64>) {
        self.r_ref = r_ref;
        self.last_pose = None;
    }

    /// The LM inlier mask of the last `solve` (one flag per pair given).
    pub fn inlier_mask(&self) -> &[bool] {
        &self.mask
    }

    /// Solve one keyframe's pairs (RANSAC start) or a tracked frame's (start
    /// from `last_pose` when `use_prior`).
    pub fn solve(&mut self, pairs: &[Correspondence], use_prior: bool, seed: u64) -> PoseOutcome {
        let mut out = PoseOutcome::default();
        let n = pairs.len().min(self.mask.len());
        let pairs = &pairs[..n];
        let mask = &mut self.mask[..n];
        if n < 4 {
            out.reason = InvalidReason::NoFeatures.code();
            return out;
        }
        let init = match (use_prior, self.last_pose) {
            (true, Some(p)) => Some(p),
            _ => {
                let rp = RansacParams {
                    max_iterations: self.cfg.ransac_iterations,
                    threshold_px: self.cfg.ransac_threshold_px,
                    min_inliers: 4,
                    seed,
                    ..RansacParams::default()
                };
                ransac_planar_pose(pairs, &self.k, &rp, mask).map(|(p, _)| p)
            }
        };
        let Some(init) = init else {
            out.reason = InvalidReason::NoPose.code();
            return out;
        };
        let lp = LmParams {
            huber_px: self.cfg.huber_px,
            inlier_px: self.cfg.inlier_px,
            min_step: LM_MIN_STEP,
            min_rel_cost_change: LM_MIN_REL_COST_CHANGE,
            ..LmParams::default()
        };
        let Some(mut est) = refine_lm(pairs, &self.k, &init, &lp, mask) else {
            out.reason = InvalidReason::NoPose.code();
            return out;
        };
        if self.cfg.huber_sigmas > 0.0 {
            // Sub-pixel pairs have a noise of a few hundredths of a pixel and
            // heavy tails (a window that locked onto the wrong texture): a
            // kernel sized to this frame's own spread lets the tails go
            // where a fixed width would weigh them in fully.
            let mut lp = lp;
            for _ in 0..SCALE_ROUNDS {
                let sigma = robust_sigma_px(pairs, &self.k, &est.pose, &mut self.residuals);
                let k = (self.cfg.huber_sigmas * sigma).clamp(MIN_HUBER_PX, self.cfg.huber_px);
                if (k - lp.huber_px).abs() <= 0.1 * lp.huber_px {
                    break;
                }
                lp.huber_px = k;
                match refine_lm(pairs, &self.k, &est.pose, &lp, mask) {
                    Some(e) => est = e,
                    None => break,
                }
            }
        }
        let (tilt, sx, sy) = tilt_with_sigma(&self.r_ref, &est);
        out.tilt_x_deg = tilt.tilt_x_deg;
        out.tilt_y_deg = tilt.tilt_y_deg;
        out.yaw_deg = tilt.yaw_deg;
        out.sigma_x_deg = sx;
        out.sigma_y_deg = sy;
        out.rms_px = est.rms_px;
        out.inliers = est.inliers;
        out.spread = grid_spread(pairs, mask, self.width, self.height);
        self.cfg.judge(&mut out);
        self.last_pose = if out.valid { Some(est.pose) } else { None };
        out
    }
}

/// The pose stage's LM stops at a step below LM_MIN_STEP (rad and m: 1e-6
/// rad is 0.00006° of tilt, fifty times below the demo's RMS error) or an
/// accepted step that lowers the cost by less than a millionth. The
/// solver's own defaults (1e-10, 1e-12) run on where nothing measurable
/// changes, and cost LM iterations on every tracked frame.
const LM_MIN_STEP: f64 = 1e-6;
/// `huber_sigmas`: re-estimations of the width at most, and its floor (px).
const SCALE_ROUNDS: usize = 4;
const MIN_HUBER_PX: f64 = 0.01;

/// The robust standard deviation (px, per axis) of the pairs' residuals at
/// `pose`: the median residual norm over √(2 ln 2), the median of a 2-D
/// Gaussian's norm in units of its per-axis σ.
fn robust_sigma_px(pairs: &[Correspondence], k: &Intrinsics, pose: &Se3, scratch: &mut Vec<f64>) -> f64 {
    scratch.clear();
    scratch.extend(
        pairs.iter().map(|c| crate::geometry::reprojection_error_sq(c, k, pose).sqrt()).filter(|e| e.is_finite()),
    );
    if scratch.is_empty() {
        return f64::INFINITY;
    }
    let mid = scratch.len() / 2;
    let median = *scratch.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
    median / (2.0 * std::f64::consts::LN_2).sqrt()
}
const LM_MIN_REL_COST_CHANGE: f64 = 1e-6;

/// Share of the 4x4 image grid cells that hold at least one inlier.
pub fn grid_spread(pairs: &[Correspondence], mask: &[bool], width: f64, height: f64) -> f64 {
    let mut cells = 0u16;
    for (p, _) in pairs.iter().zip(mask).filter(|(_, &m)| m) {
        let cx = ((p.u as f64 / width * 4.0) as i32).clamp(0, 3);
        let cy = ((p.v as f64 / height * 4.0) as i32).clamp(0, 3);
        cells |= 1 << (cy * 4 + cx);
    }
    cells.count_ones() as f64 / 16.0
}

impl PoseOutcome {
    /// Fill the measurement fields this outcome decides.
    pub fn write_into(&self, m: &mut Measurement) {
        m.valid = self.valid as u8;
        m.invalid_reason = self.reason;
        m.tilt_x_deg = self.tilt_x_deg;
        m.tilt_y_deg = self.tilt_y_deg;
        m.yaw_deg = self.yaw_deg;
        m.sigma_x_deg = self.sigma_x_deg;
        m.sigma_y_deg = self.sigma_y_deg;
        m.reproj_rms_px = self.rms_px;
        m.inliers = self.inliers.min(u16::MAX as usize) as u16;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::SmallRng, Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    /// Refined pairs as LK gives them: 0.03 px of noise, and a tail — a
    /// tenth of the points, on one side of the platform, 0.6 px off (windows
    /// locked beside the texture). A fixed Huber of 0.3 px still gives each
    /// of them half a weight; the width scaled to the pairs' own spread
    /// (~0.1 px) bounds their pull three times tighter.
    #[test]
    fn a_huber_width_scaled_to_the_residuals_lets_a_biased_tail_go() {
        let k = Intrinsics { fx: 811.0, fy: 811.0, cx: 352.0, cy: 198.0 };
        let level = Rotation3::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let truth = Se3::new(level, nalgebra::Vector3::new(0.01, -0.008, 0.66));
        let mut rng = SmallRng::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.03).unwrap();
        let pairs: Vec<Correspondence> = (0..400)
            .map(|_| {
                let (x, y) = (rng.gen_range(-0.2..0.2), rng.gen_range(-0.15..0.15));
                let px = k.project(&truth.transform(&nalgebra::Vector3::new(x, y, 0.0))).unwrap();
                let tail = if x > 0.16 { 0.6 } else { 0.0 };
                Correspondence {
                    u: (px.x + tail + noise.sample(&mut rng)) as f32,
                    v: (px.y + noise.sample(&mut rng)) as f32,
                    x: x as f32,
                    y: y as f32,
                    ..Correspondence::default()
                }
            })
            .collect();
        let tilt_error = |huber_sigmas: f64| {
            let cfg = PoseConfig { huber_px: 0.3, inlier_px: 0.75, huber_sigmas, ..PoseConfig::default() };
            let mut solver = PoseSolver::new(&cfg, k, level, 704, 396, pairs.len());
            solver.last_pose = Some(truth);
            let o = solver.solve(&pairs, true, 1);
            assert!(o.valid, "{o:?}");
            o.tilt_x_deg.hypot(o.tilt_y_deg)
        };
        let (fixed, scaled) = (tilt_error(0.0), tilt_error(2.5));
        assert!(scaled < 0.5 * fixed, "tilt error with the scaled width {scaled:.5}°, with 0.3 px fixed {fixed:.5}°");
    }
}
