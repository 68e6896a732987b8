//! Sub-pixel correspondences on keyframes. ORB's keypoints are off by up to a
//! pixel, and a pixel of independent noise costs ~0.1° of tilt here, so ORB +
//! matching + RANSAC + LM only *seed* the pose; this step measures the
//! platform again with Lucas–Kanade, against the reference itself.
//!
//! Once, from the reference keyframe: a grid of good-to-track points on the
//! platform (per cell the strongest minimum-eigenvalue corner, kept away from
//! the platform's edges so no LK window sees the floor), each with its point
//! on the plane.
//!
//! Per keyframe, from the initial pose:
//! 1. warp the reference into the frame by the plane homography the pose
//!    induces, so template and frame differ by a sub-pixel shift only (LK's
//!    translation-only model then has no perspective left to absorb). Only
//!    the pixels LK reads are warped: one small tile per point, side by side
//!    in a frame-sized mosaic (LK wants both images of one size), a third of
//!    the cost of warping the whole reference;
//! 2. fit the frame's gain and offset to the reference (LK has no brightness
//!    model: an unfitted gain biases it more than ORB is off) — per point
//!    from its own window by default, which also follows glare and uneven
//!    light; optionally high-pass reference and frame first;
//! 3. LK from the warped reference into the frame at full resolution (the
//!    prior is within a pixel or two), and, always or when the caller's LM
//!    finds the tracks contaminated (`fb_check`), back again: a point whose
//!    backward track misses its start is dropped;
//! 4. drop the points whose patch, where LK ended, does not look like the
//!    reference's (`patch_error_factor` times the frame's median difference:
//!    a window an arm or a glare covers in part converges, but biased), and
//!    write every surviving point as a 2D–3D pair for the LM solver.
//!
//! `KeyframeRefinement::run` is the whole step for a stage to call: the
//! passes above, the share of the platform's points that survive (too few:
//! the platform is hidden, `RefineVerdict::platform_hidden`), and the LM on
//! the refined pairs.
//!
//! Every buffer is allocated at construction or on the first call (OpenCV
//! reuses a Mat whose size and type do not change), so a stage thread can own
//! one refiner and call it per keyframe without touching the heap.

use crate::camera::CameraModel;
use crate::geometry::Se3;
use crate::measure::matcher::MotionEnvelope;
use crate::measure::orb::OrbConfig;
use crate::messages::Correspondence;
use crate::messages::MAX_CORRESPONDENCES;
use crate::reference::ReferenceKeyframe;
use anyhow::{ensure, Context, Result};
use nalgebra::{Matrix3, Vector3};
use opencv::core::{self, Mat, Point, Point2f, Scalar, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{imgproc, video};
use serde::Deserialize;

/// When the forward–backward check runs (`[refine] fb_check`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FbCheck {
    Always,
    Never,
    /// When the forward tracks look contaminated (decided by the caller after its LM: `KeyframeRefiner::check_backward`).
    Auto,
}

/// `[refine]`: the sub-pixel refinement of keyframes.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineConfig {
    /// false: keyframes are measured from the ORB matches alone.
    pub enabled: bool,
    /// Good-to-track points to pick on the reference platform, as a grid (at
    /// most 512; weak cells are left out, so a few less are picked).
    pub points: usize,
    /// A cell's best corner is taken only if its minimum eigenvalue is at
    /// least this share of the strongest cell's (weak texture tracks poorly).
    pub min_quality: f64,
    /// LK window, pixels (odd).
    pub window_px: i32,
    /// LK pyramid levels above full resolution. The ORB seed is within a
    /// pixel or two, inside a full-resolution window's reach: 0. Each level
    /// doubles the template tiles (fewer fit the frame-sized mosaic).
    pub levels: i32,
    pub max_iterations: i32,
    pub epsilon_px: f64,
    /// Forward–backward check: every point is tracked back from the frame
    /// into the template too, and dropped if it does not come back within
    /// `fb_max_px`. Against occluders and glare (the LM's robust kernel
    /// handles the few outliers of a clean view without it); it doubles the
    /// LK cost. `auto`: only when the LM on the forward tracks finds fewer
    /// than `fb_auto_inlier_share` of them inliers (or no valid pose).
    pub fb_check: FbCheck,
    pub fb_auto_inlier_share: f64,
    /// Forward–backward disagreement above this (px): the point is dropped.
    pub fb_max_px: f32,
    /// Mean absolute patch difference (gray levels, after the gain fit) above
    /// this: dropped. 0 = no absolute limit.
    pub max_patch_error: f32,
    /// The per-track photometric check: a point whose final patch difference
    /// (as above) exceeds this many times the frame's median over its points
    /// is dropped. A window the arm or a glare covers in part still
    /// converges somewhere, pulled by the occluder's edge: it is these biased
    /// tracks the check removes (the LM's robust kernel cannot tell a 0.2 px
    /// bias from noise). Relative to the median, so the frame's own noise
    /// and blur set the scale. 0 = off (LK then skips computing the error,
    /// unless `max_patch_error` is set).
    pub patch_error_factor: f32,
    /// Box size (px, odd) of the high-pass against glare and vignetting: the
    /// local mean is subtracted from reference and frame; 0 = off.
    pub highpass_px: i32,
    /// Fit gain and offset per point (its window's moments) instead of one
    /// pair for the frame: follows glare and uneven light that a global fit
    /// leaves in the windows; a window too flat for its own fit uses the frame's.
    pub local_photometry: bool,
    /// Fewer surviving points than this: the platform is hidden (the keyframe
    /// is invalid, `platform_hidden`).
    pub min_points: usize,
    /// Fewer than this share of the attempted points surviving (the rest of
    /// the platform hidden or unrecognisable): the platform is hidden (the
    /// keyframe is invalid, `platform_hidden`). The hard set's arms hide up
    /// to half the platform and leave ≥ 0.58; `occluded_60` leaves ≤ 0.37.
    pub min_coverage: f64,
    /// The frame's gain against the reference outside this range: the view is
    /// not the platform, nothing is refined.
    pub min_gain: f64,
    pub max_gain: f64,
    /// LM on the refined pairs: Huber width and inlier limit (px), in place of
    /// `[pose] huber_px` / `inlier_px`, which are sized for ORB's pixel-level
    /// noise; LK's is a few hundredths of a pixel.
    pub huber_px: f64,
    pub inlier_px: f64,
    /// The refined tilt differing from ORB's by more than this (degrees, either
    /// axis) means one of them is wrong: the ORB measurement is kept.
    pub max_change_deg: f64,
    /// Refinement passes: each warps the reference by the previous pass's pose.
    pub passes: u32,
    /// The ORB seed may have a tilt σ up to this (degrees) and as few
    /// inliers as this and still be refined: it only has to land LK within
    /// its reach. The refined measurement is held to `[pose]` as always, and
    /// so is the ORB measurement when the refinement is not used.
    pub seed_max_sigma_deg: f64,
    pub seed_min_inliers: usize,
    /// ORB features per keyframe when refining; 0 = `[orb] max_features`.
    /// A seed needs fewer than a measurement would: 300 (against 600)
    /// refine to within a few 0.0001° of the same RMS and save ~0.6 ms of
    /// ORB and matching.
    pub seed_features: usize,
    /// Refinement points of a keyframe that comes with a fresh prior pose
    /// (`[matching] prior_*`: a periodic keyframe while tracking follows the
    /// platform, the tracked frames carrying the accuracy between keyframes);
    /// 0 = `points`. Keyframes without a prior (the first, after a lost
    /// platform or a failed keyframe, every image of `tiltcam eval`) take
    /// `points`.
    pub prior_points: usize,
    /// ORB's FAST threshold for the seed when refining (stronger corners
    /// only: fewer candidates to score); 0 = `[orb] fast_threshold`.
    pub seed_fast_threshold: i32,
    /// ORB's candidates per seed feature before grid spreading (ORB orients
    /// every candidate); 0 = `[orb] oversample`.
    pub seed_oversample: usize,
    /// Keyframe matching guided by the platform's range of motion
    /// (`matcher::MotionEnvelope`): tilt up to this about either axis
    /// (degrees), yaw up to `envelope_yaw_deg`, widened by
    /// `envelope_margin_px`. Cheaper than brute force and fewer wrong
    /// matches; a tilt beyond it is refused (too few matches), never
    /// measured wrong. 0 = brute force. Applies with or without `enabled`.
    pub envelope_tilt_deg: f64,
    pub envelope_yaw_deg: f64,
    pub envelope_margin_px: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            enabled: true,
            points: 280,
            min_quality: 0.02,
            window_px: 15,
            levels: 0,
            max_iterations: 10,
            epsilon_px: 0.02,
            fb_check: FbCheck::Auto,
            fb_auto_inlier_share: 0.95,
            fb_max_px: 0.25,
            max_patch_error: 0.0,
            patch_error_factor: 2.0,
            highpass_px: 0,
            local_photometry: true,
            min_points: 60,
            min_coverage: 0.45,
            min_gain: 0.5,
            max_gain: 2.0,
            huber_px: 0.3,
            inlier_px: 0.75,
            max_change_deg: 0.5,
            passes: 1,
            seed_max_sigma_deg: 0.5,
            seed_min_inliers: 12,
            seed_features: 300,
            prior_points: 140,
            seed_fast_threshold: 20,
            seed_oversample: 2,
            envelope_tilt_deg: 12.0,
            envelope_yaw_deg: 3.0,
            envelope_margin_px: 12.0,
        }
    }
}

impl RefineConfig {
    /// The `[orb]` settings keyframes are seeded with: `orb` with
    /// `seed_features`, `seed_fast_threshold` and `seed_oversample` when refining (the
    /// reference keeps `orb`'s). The threaded pipeline's ORB stage must be
    /// built with the same, so both paths measure alike.
    pub fn seed_orb(&self, orb: &OrbConfig) -> OrbConfig {
        let mut o = orb.clone();
        if self.enabled {
            if self.seed_features > 0 {
                o.max_features = self.seed_features;
            }
            if self.seed_fast_threshold > 0 {
                o.fast_threshold = self.seed_fast_threshold;
            }
            if self.seed_oversample > 0 {
                o.oversample = self.seed_oversample;
            }
        }
        o
    }

    /// The refinement of keyframes near a prior pose (`prior_points`), if lighter than `points`.
    pub fn prior_refine(&self) -> Option<RefineConfig> {
        (self.prior_points > 0 && self.prior_points < self.points).then(|| RefineConfig {
            points: self.prior_points,
            min_points: self.min_points.min(self.prior_points / 2).max(8),
            ..self.clone()
        })
    }

    /// The motion envelope keyframe matching is guided by (None: brute force).
    /// The threaded pipeline's match stage must use the same
    /// (`Matcher::with_envelope`), so both paths match alike.
    pub fn envelope(&self) -> Option<MotionEnvelope> {
        (self.envelope_tilt_deg > 0.0).then_some(MotionEnvelope {
            tilt_deg: self.envelope_tilt_deg,
            yaw_deg: self.envelope_yaw_deg,
            margin_px: self.envelope_margin_px,
        })
    }

    // `!(x > 0.0)` on purpose: a NaN must fail the checks too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.points < 8 || self.points > MAX_CORRESPONDENCES {
            return Err(format!("refine.points = {}: use 8..={MAX_CORRESPONDENCES}", self.points));
        }
        if self.window_px < 5 || self.window_px % 2 == 0 {
            return Err(format!("refine.window_px = {}: use an odd size of at least 5", self.window_px));
        }
        if !(0..=4).contains(&self.levels) {
            return Err(format!("refine.levels = {}: use 0..=4", self.levels));
        }
        if self.highpass_px != 0 && (self.highpass_px < 3 || self.highpass_px % 2 == 0) {
            return Err(format!("refine.highpass_px = {}: use 0 (off) or an odd size of at least 3", self.highpass_px));
        }
        if self.min_points < 8 {
            return Err(format!("refine.min_points = {}: use at least 8 (the pose has 6 unknowns)", self.min_points));
        }
        if !(0.0..=1.0).contains(&self.min_coverage) {
            return Err(format!("refine.min_coverage = {}: a share, 0..=1", self.min_coverage));
        }
        if !(self.min_gain > 0.0 && self.min_gain < self.max_gain) {
            return Err(format!(
                "refine: min_gain = {} must be positive and below max_gain = {}",
                self.min_gain, self.max_gain
            ));
        }
        if !(1..=3).contains(&self.passes) {
            return Err(format!("refine.passes = {}: use 1..=3", self.passes));
        }
        if !(self.huber_px > 0.0 && self.inlier_px >= self.huber_px) {
            return Err(format!(
                "refine: huber_px = {} must be positive and inlier_px = {} at least as large",
                self.huber_px, self.inlier_px
            ));
        }
        if !(self.seed_max_sigma_deg > 0.0) {
            return Err(format!("refine.seed_max_sigma_deg = {}: must be positive", self.seed_max_sigma_deg));
        }
        if self.seed_min_inliers < 8 {
            return Err(format!(
                "refine.seed_min_inliers = {}: use at least 8 (a homography seed needs a margin over its 4 points)",
                self.seed_min_inliers
            ));
        }
        if !(0..=100).contains(&self.seed_fast_threshold) {
            return Err(format!(
                "refine.seed_fast_threshold = {}: use 0 ([orb] fast_threshold) or 1..=100",
                self.seed_fast_threshold
            ));
        }
        if self.seed_oversample > 10 {
            return Err(format!(
                "refine.seed_oversample = {}: use 0 ([orb] oversample) or 1..=10",
                self.seed_oversample
            ));
        }
        if self.prior_points != 0 && self.prior_points < 16 {
            return Err(format!("refine.prior_points = {}: use 0 (refine.points) or at least 16", self.prior_points));
        }
        if self.seed_features != 0 && self.seed_features < 50 {
            return Err(format!(
                "refine.seed_features = {}: use 0 ([orb] max_features) or at least 50",
                self.seed_features
            ));
        }
        if !(0.0..=45.0).contains(&self.envelope_tilt_deg)
            || !(0.0..=45.0).contains(&self.envelope_yaw_deg)
            || !(0.0..=200.0).contains(&self.envelope_margin_px)
        {
            return Err(format!(
                "refine: envelope_tilt_deg = {}, envelope_yaw_deg = {} (use 0..=45, tilt 0 = brute-force matching) and envelope_margin_px = {} (use 0..=200)",
                self.envelope_tilt_deg, self.envelope_yaw_deg, self.envelope_margin_px
            ));
        }
        if !(self.patch_error_factor == 0.0 || self.patch_error_factor >= 1.0) || !(self.max_patch_error >= 0.0) {
            return Err(format!(
                "refine: patch_error_factor = {} (use 0 = off, or at least 1) and max_patch_error = {} (0 = off) ",
                self.patch_error_factor, self.max_patch_error
            ));
        }
        if !(0.0..=1.0).contains(&self.fb_auto_inlier_share) {
            return Err(format!("refine.fb_auto_inlier_share = {}: a share, 0..=1", self.fb_auto_inlier_share));
        }
        if !(self.fb_max_px > 0.0) || !(self.epsilon_px > 0.0) || self.max_iterations < 1 {
            return Err("refine: fb_max_px and epsilon_px must be positive, max_iterations at least 1".into());
        }
        Ok(())
    }
}

/// What one `refine` call found.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RefineStats {
    /// Points the initial pose puts inside the frame (tried).
    pub attempted: usize,
    /// Points written out.
    pub tracked: usize,
    /// The forward–backward check ran, and what it dropped.
    pub fb_checked: bool,
    pub fb_rejected: usize,
    /// Dropped by the photometric check (`patch_error_factor`, `max_patch_error`).
    pub patch_rejected: usize,
    /// The frame's median patch difference over its tracked points (gray levels; 0 when not computed).
    pub median_patch_error: f32,
    /// The frame's photometry against the warped reference: frame ≈ gain·ref + offset.
    pub gain: f64,
    pub offset: f64,
    /// The view does not look like the platform (flat, or an implausible gain): nothing tracked.
    pub lost: bool,
}

/// What became of a keyframe's sub-pixel refinement.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum RefineVerdict {
    /// Refinement is off (or the frame was tracked, not a keyframe).
    #[default]
    Off,
    /// The ORB measurement was invalid: there was no pose to refine from.
    NoSeed,
    /// The measurement comes from the refined pairs.
    Refined,
    /// Where the seed pose puts the platform, the view does not look like it
    /// (flat, implausible gain): the platform is hidden.
    Lost,
    /// Fewer points than `refine.min_points` survived: the platform is hidden.
    TooFewPoints,
    /// Fewer than `refine.min_coverage` of the attempted points survived
    /// (much of the platform hidden or unrecognisable).
    LowCoverage,
    /// The refined solve was invalid: ORB's measurement kept.
    SolveInvalid,
    /// The refined tilt moved more than `refine.max_change_deg` from ORB's: ORB's kept.
    Disagrees,
}

impl RefineVerdict {
    /// The verdicts that say too little of the platform is visible where
    /// the seed pose puts it: the keyframe is invalid
    /// (`InvalidReason::PlatformHidden`), not measured from ORB alone.
    pub fn platform_hidden(self) -> bool {
        matches!(self, RefineVerdict::Lost | RefineVerdict::TooFewPoints | RefineVerdict::LowCoverage)
    }
}

/// One keyframe's refinement from its seed (`KeyframeRefinement::run`).
#[derive(Debug, Clone, Copy)]
pub struct RefinedKeyframe {
    pub verdict: RefineVerdict,
    /// The last refinement pass's counts and photometry.
    pub stats: RefineStats,
    /// With `Refined`: the refined measurement (held to `[pose]` with the
    /// refined pairs' Huber width) and its pose.
    pub outcome: Option<(crate::measure::pose::PoseOutcome, Se3)>,
    /// CPU time of this thread in the refiner (warp, gain fit, LK) and in the LM, µs.
    pub refine_us: f64,
    pub lm_us: f64,
}

/// The whole keyframe refinement for a stage to own: the refiner, the LM on
/// the refined pairs, and their buffers. One call per keyframe (`run`):
/// rectified frame and seed pose in, refined pairs and measurement out.
pub struct KeyframeRefinement {
    refiner: KeyframeRefiner,
    solver: crate::measure::pose::PoseSolver,
    /// The pairs of the last good pass, and the spare a later pass writes
    /// into (a failed pass must not spoil the good one's pairs).
    pairs: Vec<Correspondence>,
    spare: Vec<Correspondence>,
    len: usize,
    mask: Vec<bool>,
}

impl KeyframeRefinement {
    /// `pose` is the `[pose]` the refined measurement is held to (its Huber
    /// width and inlier limit replaced by `cfg`'s).
    pub fn new(
        reference: &ReferenceKeyframe,
        cam: &CameraModel,
        cfg: &RefineConfig,
        pose: &crate::measure::pose::PoseConfig,
    ) -> Result<Self> {
        let refiner = KeyframeRefiner::new(reference, cam, cfg)?;
        let pc = crate::measure::pose::PoseConfig { huber_px: cfg.huber_px, inlier_px: cfg.inlier_px, ..pose.clone() };
        let solver = crate::measure::pose::PoseSolver::new(
            &pc,
            cam.intrinsics(),
            reference.plane.r_ref,
            cam.width,
            cam.height,
            MAX_CORRESPONDENCES,
        );
        Ok(KeyframeRefinement {
            refiner,
            solver,
            pairs: vec![Correspondence::default(); MAX_CORRESPONDENCES],
            spare: vec![Correspondence::default(); MAX_CORRESPONDENCES],
            len: 0,
            mask: vec![false; MAX_CORRESPONDENCES],
        })
    }

    pub fn refiner(&self) -> &KeyframeRefiner {
        &self.refiner
    }

    /// Refine one keyframe: `rect` the rectified frame, `seed` its pose from
    /// ORB (RANSAC + LM), `seed_tilt` that pose's tilt (degrees, x and y; a
    /// refined tilt farther than `max_change_deg` from it is refused), `seq`
    /// the frame's number. Each pass: LK from the reference warped by the
    /// pose → enough of the platform left? → LM from the pose on the
    /// refined pairs (and, with `fb_check = "auto"`, when they look
    /// contaminated: the backward check, then LM again). With `Refined`,
    /// `pairs()` and `inlier_mask()` are the measurement's; otherwise they
    /// are empty.
    pub fn run(&mut self, rect: &[u8], seed: &Se3, seed_tilt: (f64, f64), seq: u64) -> Result<RefinedKeyframe> {
        let cfg = &self.refiner.cfg;
        let (passes, max_change, min_points, min_coverage) =
            (cfg.passes, cfg.max_change_deg, cfg.min_points, cfg.min_coverage);
        let auto_fb = (cfg.fb_check == FbCheck::Auto).then_some(cfg.fb_auto_inlier_share);
        // Enough of the platform's points survived to trust the pairs?
        let hidden = |st: &RefineStats| {
            if st.lost || st.tracked < min_points {
                Some(if st.lost { RefineVerdict::Lost } else { RefineVerdict::TooFewPoints })
            } else if (st.tracked as f64) < min_coverage * st.attempted as f64 {
                Some(RefineVerdict::LowCoverage)
            } else {
                None
            }
        };
        self.len = 0;
        let mut result = RefinedKeyframe {
            verdict: RefineVerdict::Refined,
            stats: RefineStats::default(),
            outcome: None,
            refine_us: 0.0,
            lm_us: 0.0,
        };
        let clock = crate::rt::thread::current_thread_cpu_time_ns;
        let mut t = clock();
        // CPU µs since `t` into `acc`; `t` moves to now.
        let lap = |t: &mut u64, acc: &mut f64| {
            let now = clock();
            *acc += now.saturating_sub(*t) as f64 / 1e3;
            *t = now;
        };
        let mut pose = *seed;
        for _ in 0..passes {
            let mut st = self.refiner.refine(rect, &pose, &mut self.spare)?;
            lap(&mut t, &mut result.refine_us);
            result.stats = st;
            if let Some(v) = hidden(&st) {
                result.verdict = v;
                break;
            }
            // LM starts from the pose the template was warped with.
            self.solver.last_pose = Some(pose);
            let mut o = self.solver.solve(&self.spare[..st.tracked], true, seq);
            lap(&mut t, &mut result.lm_us);
            if let Some(share) = auto_fb {
                if !o.valid || (o.inliers as f64) < share * st.tracked as f64 {
                    // The forward tracks look contaminated (an occluder, glare): check them backward.
                    st = self.refiner.check_backward(rect, &mut self.spare)?;
                    lap(&mut t, &mut result.refine_us);
                    result.stats = st;
                    if let Some(v) = hidden(&st) {
                        result.verdict = v;
                        break;
                    }
                    self.solver.last_pose = Some(pose);
                    o = self.solver.solve(&self.spare[..st.tracked], true, seq);
                    lap(&mut t, &mut result.lm_us);
                }
            }
            if !o.valid {
                result.verdict = RefineVerdict::SolveInvalid;
                break;
            }
            if (o.tilt_x_deg - seed_tilt.0).abs() > max_change || (o.tilt_y_deg - seed_tilt.1).abs() > max_change {
                result.verdict = RefineVerdict::Disagrees;
                break;
            }
            pose = self.solver.last_pose.expect("a valid solve sets the pose");
            std::mem::swap(&mut self.pairs, &mut self.spare);
            self.len = st.tracked;
            self.mask[..st.tracked].copy_from_slice(&self.solver.inlier_mask()[..st.tracked]);
            result.outcome = Some((o, pose));
        }
        // A later pass that failed falls back to the last good one.
        if result.outcome.is_some() {
            result.verdict = RefineVerdict::Refined;
        }
        Ok(result)
    }

    /// The refined pairs of the last `run` that was `Refined` (else empty).
    pub fn pairs(&self) -> &[Correspondence] {
        &self.pairs[..self.len]
    }

    /// The LM inlier mask of `pairs()`.
    pub fn inlier_mask(&self) -> &[bool] {
        &self.mask[..self.len]
    }
}

/// Share of the platform where `pairs` (those of `mask`) have their points:
/// the platform extent cut into 3 x 3 cells, the share of cells holding at
/// least one. None without a platform extent. For a seed pose that was
/// solved but not trusted: below `min_coverage` the keyframe is
/// `platform_hidden` rather than, say, `high_sigma`.
pub fn platform_coverage(pairs: &[Correspondence], mask: &[bool], plane: &crate::reference::PlanePose) -> Option<f64> {
    let [x0, x1, y0, y1] = plane.extent?;
    const N: usize = 3;
    let mut cells = [false; N * N];
    for (p, _) in pairs.iter().zip(mask).filter(|(_, &m)| m) {
        let cx = (((p.x as f64 - x0) / (x1 - x0) * N as f64).floor() as isize).clamp(0, N as isize - 1) as usize;
        let cy = (((p.y as f64 - y0) / (y1 - y0) * N as f64).floor() as isize).clamp(0, N as isize - 1) as usize;
        cells[cy * N + cx] = true;
    }
    Some(cells.iter().filter(|&&c| c).count() as f64 / (N * N) as f64)
}

/// Pixels around each tile's LK window: the template's derivatives, and the
/// backward pass's reads while it is within a pixel of home, stay inside the
/// tile (a backward track that wanders farther fails the check anyway).
const TILE_PAD: i32 = 1;

/// Pyramid borders (as OpenCV's LK defaults).
const PYR_BORDER: i32 = core::BORDER_REFLECT_101;
const DERIV_BORDER: i32 = core::BORDER_CONSTANT;

/// The refiner: the reference's good-to-track points and every buffer one
/// keyframe needs. Owns copies of what it needs from the reference, so it
/// can live in a stage thread of its own.
///
/// The template is not the whole reference warped into the frame but a
/// mosaic of small tiles, one per point, each holding the reference warped by
/// the pose's homography around where the pose puts the point: the same
/// pixels LK reads of a whole warped image, at a third of the cost.
pub struct KeyframeRefiner {
    cfg: RefineConfig,
    k_mat: Matrix3<f64>,
    /// Reference pixel → level-plane coordinates (inverse plane homography).
    h_ref_inv: Matrix3<f64>,
    width: i32,
    height: i32,
    /// What the tiles are sampled from: the rectified reference, high-passed when configured.
    reference: Vec<u8>,
    /// Reference pixel and platform point of each picked point.
    ref_px: Vec<[f64; 2]>,
    points: Vec<[f32; 3]>,
    /// Per point: pixel count, sum and sum of squares of its LK window in
    /// the reference (every other pixel), for the gain fit.
    ref_moments: Vec<[f64; 3]>,
    /// Tile side (px) and tiles per mosaic row.
    tile: i32,
    tiles_per_row: i32,
    /// The template: one tile per attempted point, frame-sized (LK wants both
    /// images of one size); levels > 0 only (levels = 0: `tmpl_full.img`).
    mosaic: Mat,
    /// The frame high-passed (only with `highpass_px`), and the blur it needs.
    frame_hp: Mat,
    frame_lo: Mat,
    tmpl_pyr: Vector<Mat>,
    /// levels = 0: the mosaic in a bordered buffer and its Scharr
    /// derivatives computed only in the windows LK reads (`[img, deriv]`
    /// as LK's one-level template pyramid), instead of a pyramid built
    /// with the derivatives of the whole frame-sized mosaic (0.34 ms a keyframe).
    tmpl_full: Option<crate::measure::lk_frame::FullRes>,
    frame_pyr: Vector<Mat>,
    /// The last `refine`'s stats, while its forward tracks may still be checked backward.
    last: Option<RefineStats>,
    /// Index into `points` of each LK point of the current call.
    idx: Vec<u16>,
    /// Gain and offset of each attempted point's tile, and the scratch of their fit.
    photometry: Vec<(f32, f32)>,
    windows: Vec<[f32; 3]>,
    scratch: Vec<f32>,
    /// Tile centres (template points), predicted and tracked frame points, backward results.
    centre: Vector<Point2f>,
    pred: Vec<Point2f>,
    p1: Vector<Point2f>,
    pb: Vector<Point2f>,
    st: Vector<u8>,
    stb: Vector<u8>,
    er: Vector<f32>,
}

fn plane_homography(k: &Matrix3<f64>, pose: &Se3) -> Matrix3<f64> {
    let r = pose.rot.matrix();
    k * Matrix3::from_columns(&[r.column(0).into_owned(), r.column(1).into_owned(), pose.t])
}

/// `img − box_blur(img) + 128` into `dst` (8-bit, saturated).
fn highpass(img: &impl core::ToInputArray, lo: &mut Mat, dst: &mut Mat, size: i32) -> Result<()> {
    imgproc::blur(img, lo, Size::new(size, size), Point::new(-1, -1), core::BORDER_REPLICATE)?;
    core::add_weighted(img, 1.0, lo, -1.0, 128.0, dst, core::CV_8U)?;
    Ok(())
}

impl KeyframeRefiner {
    /// Pick the points on the reference platform and allocate every buffer.
    /// `cam` is the camera the keyframes are rectified with: it must be the
    /// reference's.
    pub fn new(reference: &ReferenceKeyframe, cam: &CameraModel, cfg: &RefineConfig) -> Result<Self> {
        cfg.check().map_err(|e| anyhow::anyhow!("{e}"))?;
        let (w, h) = (reference.width as i32, reference.height as i32);
        ensure!(
            reference.image.len() == (w * h) as usize,
            "the reference keyframe carries no image to refine against: build it again with `tiltcam reference`"
        );
        ensure!(
            cam.width == reference.width && cam.height == reference.height,
            "refine: the camera is {}x{} but the reference image {}x{}: teach the reference again with this camera",
            cam.width,
            cam.height,
            reference.width,
            reference.height
        );
        let k = reference.intrinsics;
        let ki = cam.intrinsics();
        ensure!(
            (k.fx - ki.fx).abs() < 1e-6 * k.fx && (k.fy - ki.fy).abs() < 1e-6 * k.fy && (k.cx - ki.cx).abs() < 1e-6 && (k.cy - ki.cy).abs() < 1e-6,
            "refine: the reference was taught with other intrinsics than the camera's: teach the reference again with this camera.yaml"
        );
        let k_mat = k.matrix();
        let ref_pose = Se3::new(reference.plane.r_ref, reference.plane.t_ref);
        let h_ref_inv =
            plane_homography(&k_mat, &ref_pose).try_inverse().context("the reference plane is seen edge-on")?;
        let rect = Mat::new_rows_cols_with_data::<u8>(h, w, &reference.image)?.try_clone()?;
        let (ref_px, points) =
            pick_points(&rect, reference, cfg.points, cfg.window_px / 2 + 3 + cfg.highpass_px / 2, cfg.min_quality)?;
        ensure!(
            ref_px.len() >= cfg.min_points,
            "refine: only {} good-to-track points on the reference platform (need {}): check the platform extent, the lighting and the focus, or lower refine.min_points (refine.enabled = false measures from ORB alone)",
            ref_px.len(),
            cfg.min_points
        );
        let source = if cfg.highpass_px > 0 {
            // High-passed once, in the reference's own geometry; the warp
            // barely changes scale, so it matches the high-passed frame.
            let (mut lo, mut hp) = (Mat::default(), Mat::default());
            highpass(&rect, &mut lo, &mut hp, cfg.highpass_px)?;
            hp.data_bytes()?.to_vec()
        } else {
            reference.image.clone()
        };
        let r = cfg.window_px / 2;
        let ref_moments = ref_px
            .iter()
            .map(|p| {
                let (mut m, (x, y)) = ([0f64; 3], (p[0] as i32, p[1] as i32));
                for dy in (-r..=r).step_by(2) {
                    for dx in (-r..=r).step_by(2) {
                        // Points are picked a window and more inside the image.
                        let t = source[((y + dy) * w + x + dx) as usize] as f64;
                        m[0] += 1.0;
                        m[1] += t;
                        m[2] += t * t;
                    }
                }
                m
            })
            .collect();
        let n = ref_px.len();
        // Coarser pyramid levels halve the tile: it must still hold the window there.
        let tile = (cfg.window_px + 2 * TILE_PAD) << cfg.levels;
        // LK wants template and frame of one size: the mosaic is frame-sized.
        let tiles_per_row = w / tile;
        let capacity = (tiles_per_row * (h / tile)).max(0) as usize;
        ensure!(
            n <= capacity,
            "refine: {n} points of {tile}x{tile} px tiles do not fit a {w}x{h} template mosaic ({capacity} do): lower refine.points, refine.window_px or refine.levels"
        );
        Ok(KeyframeRefiner {
            cfg: cfg.clone(),
            k_mat,
            h_ref_inv,
            width: w,
            height: h,
            reference: source,
            ref_px,
            points,
            tile,
            tiles_per_row,
            ref_moments,
            // levels = 0 warps into `tmpl_full` instead.
            mosaic: if cfg.levels == 0 {
                Mat::default()
            } else {
                Mat::new_rows_cols_with_default(h, w, core::CV_8U, Scalar::all(0.0))?
            },
            frame_hp: Mat::new_rows_cols_with_default(h, w, core::CV_8U, Scalar::all(0.0))?,
            frame_lo: Mat::new_rows_cols_with_default(h, w, core::CV_8U, Scalar::all(0.0))?,
            tmpl_pyr: Vector::new(),
            tmpl_full: if cfg.levels == 0 {
                Some(crate::measure::lk_frame::FullRes::new(w, h, cfg.window_px + 1)?)
            } else {
                None
            },
            frame_pyr: Vector::new(),
            last: None,
            idx: Vec::with_capacity(n),
            photometry: Vec::with_capacity(n),
            windows: Vec::with_capacity(n),
            scratch: Vec::with_capacity(n),
            centre: Vector::with_capacity(n),
            pred: Vec::with_capacity(n),
            p1: Vector::with_capacity(n),
            pb: Vector::with_capacity(n),
            st: Vector::with_capacity(n),
            stb: Vector::with_capacity(n),
            er: Vector::with_capacity(n),
        })
    }

    pub fn config(&self) -> &RefineConfig {
        &self.cfg
    }

    /// Points picked on the reference platform.
    pub fn point_count(&self) -> usize {
        self.points.len()
    }

    /// Reference pixel and platform point (metres, z = 0) of each picked point.
    pub fn reference_points(&self) -> impl Iterator<Item = ([f64; 2], [f32; 3])> + '_ {
        self.ref_px.iter().copied().zip(self.points.iter().copied())
    }

    fn win(&self) -> Size {
        Size::new(self.cfg.window_px, self.cfg.window_px)
    }

    /// Where tile `j`'s template point is in the mosaic.
    fn tile_centre(&self, j: usize) -> Point2f {
        let (tx, ty) = (j as i32 % self.tiles_per_row, j as i32 / self.tiles_per_row);
        let half = self.tile / 2;
        Point2f::new((tx * self.tile + half) as f32, (ty * self.tile + half) as f32)
    }

    /// Refine one keyframe: `rect_frame` is the rectified frame
    /// (`width*height` gray bytes), `initial` the pose to start from
    /// (platform → camera, e.g. ORB + RANSAC + LM). Writes the surviving
    /// points as 2D–3D pairs into `out` (the first `tracked` of them).
    pub fn refine(&mut self, rect_frame: &[u8], initial: &Se3, out: &mut [Correspondence]) -> Result<RefineStats> {
        ensure!(
            rect_frame.len() == (self.width * self.height) as usize,
            "refine: the frame has {} bytes, expected {}x{}",
            rect_frame.len(),
            self.width,
            self.height
        );
        let mut stats = RefineStats { gain: 1.0, ..Default::default() };
        self.last = None;
        // Reference pixel → frame pixel, as the initial pose sees the plane.
        let hm = plane_homography(&self.k_mat, initial) * self.h_ref_inv;
        let Some(frame_to_ref) = hm.try_inverse() else {
            stats.lost = true;
            return Ok(stats);
        };
        self.idx.clear();
        self.pred.clear();
        let m = (self.cfg.window_px / 2 + 2) as f64;
        let (wf, hf) = (self.width as f64, self.height as f64);
        for (i, r) in self.ref_px.iter().enumerate() {
            let q = hm * Vector3::new(r[0], r[1], 1.0);
            if q.z <= 1e-12 {
                continue;
            }
            let (u, v) = (q.x / q.z, q.y / q.z);
            if !(u >= m && v >= m && u < wf - m && v < hf - m) {
                continue;
            }
            self.idx.push(i as u16);
            self.pred.push(Point2f::new(u as f32, v as f32));
        }
        stats.attempted = self.idx.len();
        if stats.attempted < self.cfg.min_points {
            stats.lost = stats.attempted == 0;
            return Ok(stats);
        }
        let frame_raw = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, rect_frame)?;
        let highpassed = self.cfg.highpass_px > 0;
        let (win_px, local) = (self.cfg.window_px, self.cfg.local_photometry);
        let (gain, offset, flat) = if highpassed {
            highpass(&frame_raw, &mut self.frame_lo, &mut self.frame_hp, self.cfg.highpass_px)?;
            fit_photometry(
                &self.frame_hp,
                &self.idx,
                &self.pred,
                &self.ref_moments,
                win_px,
                local,
                &mut self.windows,
                &mut self.scratch,
                &mut self.photometry,
            )?
        } else {
            fit_photometry(
                &frame_raw,
                &self.idx,
                &self.pred,
                &self.ref_moments,
                win_px,
                local,
                &mut self.windows,
                &mut self.scratch,
                &mut self.photometry,
            )?
        };
        stats.gain = gain;
        stats.offset = offset;
        if flat || !(self.cfg.min_gain..=self.cfg.max_gain).contains(&gain) {
            stats.lost = true;
            return Ok(stats);
        }
        self.warp_tiles(&frame_to_ref)?;
        let win = self.win();
        let levels = self.cfg.levels;
        // With derivatives wherever a pyramid is LK's first image: LK then
        // uses them instead of computing them into a buffer of its own.
        let fb = self.cfg.fb_check == FbCheck::Always;
        if self.tmpl_full.is_none() {
            video::build_optical_flow_pyramid(
                &self.mosaic,
                &mut self.tmpl_pyr,
                win,
                levels,
                true,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        }
        if highpassed {
            video::build_optical_flow_pyramid(
                &self.frame_hp,
                &mut self.frame_pyr,
                win,
                levels,
                fb,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        } else {
            video::build_optical_flow_pyramid(
                &frame_raw,
                &mut self.frame_pyr,
                win,
                levels,
                fb,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        }
        self.centre.clear();
        self.p1.clear();
        for j in 0..self.idx.len() {
            let c = self.tile_centre(j);
            self.centre.push(c);
            self.p1.push(self.pred[j]);
        }
        if let Some(full) = &mut self.tmpl_full {
            crate::measure::lk_frame::scharr_windows(
                &full.img,
                &mut full.deriv,
                self.centre.as_slice(),
                self.cfg.window_px,
            )?;
        }
        let tmpl = self.tmpl_full.as_ref().map_or(&self.tmpl_pyr, |f| &f.prev);
        let crit = self.criteria()?;
        if self.patch_errors() {
            video::calc_optical_flow_pyr_lk(
                tmpl,
                &self.frame_pyr,
                &self.centre,
                &mut self.p1,
                &mut self.st,
                &mut self.er,
                win,
                levels,
                crit,
                video::OPTFLOW_USE_INITIAL_FLOW,
                1e-4,
            )?;
        } else {
            video::calc_optical_flow_pyr_lk(
                tmpl,
                &self.frame_pyr,
                &self.centre,
                &mut self.p1,
                &mut self.st,
                &mut core::no_array(),
                win,
                levels,
                crit,
                video::OPTFLOW_USE_INITIAL_FLOW,
                1e-4,
            )?;
        }
        if fb {
            self.track_backward()?;
        }
        stats.fb_checked = fb;
        self.write_pairs(&mut stats, out)?;
        self.last = Some(stats);
        Ok(stats)
    }

    /// The forward–backward check after the fact (`fb_check = "auto"`, or
    /// whenever the caller doubts the tracks): tracks the last `refine`'s
    /// points back from `rect_frame` (the same frame) and writes the ones
    /// that come home into `out` again. Returns that call's stats, updated.
    pub fn check_backward(&mut self, rect_frame: &[u8], out: &mut [Correspondence]) -> Result<RefineStats> {
        let Some(mut stats) = self.last.filter(|s| !s.fb_checked && !s.lost && s.attempted > 0) else {
            anyhow::bail!("refine: check_backward needs a refine call whose forward tracks were not checked yet");
        };
        ensure!(
            rect_frame.len() == (self.width * self.height) as usize,
            "refine: check_backward got a frame of another size than refine's"
        );
        // The frame's pyramid again, now with the derivatives the backward pass needs.
        let (win, levels) = (self.win(), self.cfg.levels);
        if self.cfg.highpass_px > 0 {
            video::build_optical_flow_pyramid(
                &self.frame_hp,
                &mut self.frame_pyr,
                win,
                levels,
                true,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        } else {
            let frame = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, rect_frame)?;
            video::build_optical_flow_pyramid(
                &frame,
                &mut self.frame_pyr,
                win,
                levels,
                true,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        }
        self.track_backward()?;
        stats.fb_checked = true;
        stats.fb_rejected = 0;
        self.write_pairs(&mut stats, out)?;
        self.last = Some(stats);
        Ok(stats)
    }

    /// LK reports each point's final patch difference (for the photometric check).
    fn patch_errors(&self) -> bool {
        self.cfg.max_patch_error > 0.0 || self.cfg.patch_error_factor > 0.0
    }

    fn criteria(&self) -> Result<TermCriteria> {
        Ok(TermCriteria::new(
            core::TermCriteria_COUNT + core::TermCriteria_EPS,
            self.cfg.max_iterations,
            self.cfg.epsilon_px,
        )?)
    }

    /// Backward LK from where the forward pass ended (moved into the
    /// mosaic): a good track comes home to its tile centre.
    fn track_backward(&mut self) -> Result<()> {
        self.pb.clear();
        for j in 0..self.idx.len() {
            let (c, q, b) = (self.centre.get(j)?, self.pred[j], self.p1.get(j)?);
            self.pb.push(Point2f::new(c.x + b.x - q.x, c.y + b.y - q.y));
        }
        let (win, levels, crit) = (self.win(), self.cfg.levels, self.criteria()?);
        let tmpl = self.tmpl_full.as_ref().map_or(&self.tmpl_pyr, |f| &f.prev);
        video::calc_optical_flow_pyr_lk(
            &self.frame_pyr,
            tmpl,
            &self.p1,
            &mut self.pb,
            &mut self.stb,
            &mut core::no_array(),
            win,
            levels,
            crit,
            video::OPTFLOW_USE_INITIAL_FLOW,
            1e-4,
        )?;
        Ok(())
    }

    /// The surviving tracks of the last LK passes as 2D–3D pairs into `out`;
    /// sets `stats.tracked` (and `fb_rejected` when checked).
    fn write_pairs(&mut self, stats: &mut RefineStats, out: &mut [Correspondence]) -> Result<()> {
        let fb = stats.fb_checked;
        let check_error = self.patch_errors();
        // The photometric limit: the absolute one, and the factor times the median over the tracked points.
        let mut max_err = if self.cfg.max_patch_error > 0.0 { self.cfg.max_patch_error } else { f32::INFINITY };
        stats.patch_rejected = 0;
        stats.median_patch_error = 0.0;
        if check_error && self.cfg.patch_error_factor > 0.0 {
            self.scratch.clear();
            for j in 0..self.idx.len() {
                if self.st.get(j)? == 1 {
                    self.scratch.push(self.er.get(j)?);
                }
            }
            if !self.scratch.is_empty() {
                let med = median(&mut self.scratch);
                stats.median_patch_error = med;
                max_err = max_err.min(self.cfg.patch_error_factor * med.max(0.5));
            }
        }
        let fb2 = self.cfg.fb_max_px * self.cfg.fb_max_px;
        let m = (self.cfg.window_px / 2 + 2) as f32;
        let (wf, hf) = (self.width as f32, self.height as f32);
        let mut n = 0usize;
        for j in 0..self.idx.len() {
            if self.st.get(j)? != 1 {
                continue;
            }
            if fb {
                let (a, c) = (self.centre.get(j)?, self.pb.get(j)?);
                if self.stb.get(j)? != 1 || (c.x - a.x).powi(2) + (c.y - a.y).powi(2) > fb2 {
                    stats.fb_rejected += 1;
                    continue;
                }
            }
            let b = self.p1.get(j)?;
            let err = if check_error { self.er.get(j)? } else { 0.0 };
            if !(b.x >= m && b.y >= m && b.x < wf - m && b.y < hf - m) {
                continue;
            }
            if err > max_err {
                stats.patch_rejected += 1;
                continue;
            }
            if n < out.len() {
                let p = self.points[self.idx[j] as usize];
                out[n] = Correspondence { u: b.x, v: b.y, x: p[0], y: p[1], z: p[2], score: err };
                n += 1;
            }
        }
        stats.tracked = n;
        Ok(())
    }

    /// The template mosaic: for every attempted point, its tile holds the
    /// reference sampled through `frame_to_ref` (bilinear) in the frame's
    /// photometry (`photometry`): tile pixel (x, y) is frame pixel
    /// `pred + (x, y) − tile/2`. The template takes the frame's photometry
    /// rather than the other way round: the frame's noise stays as it is.
    fn warp_tiles(&mut self, frame_to_ref: &Matrix3<f64>) -> Result<()> {
        let g = frame_to_ref.map(|v| v as f32);
        let (g00, g01, g02, g10, g11, g12, g20, g21, g22) =
            (g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 0)], g[(1, 1)], g[(1, 2)], g[(2, 0)], g[(2, 1)], g[(2, 2)]);
        let t = self.tile as usize;
        let half = (self.tile / 2) as f32;
        let (w, h) = (self.width as usize, self.height as usize);
        // Bilinear reads (u, v) .. (u+1, v+1): keep u, v below these.
        let (umax, vmax) = ((w - 2) as f32 + 0.999, (h - 2) as f32 + 0.999);
        let img = &self.reference[..];
        let per_row = self.tiles_per_row as usize;
        let target = match &mut self.tmpl_full {
            Some(full) => &mut full.img,
            None => &mut self.mosaic,
        };
        let (bytes, step) = crate::measure::lk_frame::view_rows_mut(target, w, h)?;
        let to_ref = |x: f32, y: f32| {
            let iz = 1.0 / (g20 * x + g21 * y + g22);
            ((g00 * x + g01 * y + g02) * iz, (g10 * x + g11 * y + g12) * iz)
        };
        for (j, (q, &(gain, offset))) in self.pred.iter().zip(&self.photometry).enumerate() {
            let (x0, y0) = (q.x - half, q.y - half);
            let x1 = x0 + (t - 1) as f32;
            let y1 = y0 + (t - 1) as f32;
            // The denominator is affine: positive at the corners, positive on
            // the tile; then the tile maps into the convex hull of its corners.
            let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)];
            let in_front = corners.iter().all(|&(x, y)| g20 * x + g21 * y + g22 > 1e-9);
            let inside = in_front
                && corners.iter().all(|&(x, y)| {
                    let (u, v) = to_ref(x, y);
                    u >= 0.0 && v >= 0.0 && u <= umax && v <= vmax
                });
            let (ox, oy) = ((j % per_row) * t, (j / per_row) * t);
            for y in 0..t {
                let fy = y0 + y as f32;
                let dst = &mut bytes[(oy + y) * step + ox..(oy + y) * step + ox + t];
                // Exact at both ends of the row, linear between: over a tile
                // the perspective's curvature moves a sample by < 0.001 px.
                let (ua, va) = to_ref(x0, fy);
                let (ub, vb) = to_ref(x1, fy);
                if !(inside && sample_row_fixed(img, w, dst, (ua, va), (ub, vb), gain, offset)) {
                    sample_row_clamped(img, w, dst, (ua, va), (ub, vb), (umax, vmax), gain, offset);
                }
            }
        }
        Ok(())
    }
}

/// Gain and offset mapping the reference's photometry onto the frame's
/// (frame ≈ gain · reference + offset), from the mean and standard deviation
/// of every other pixel of each attempted point's LK window: the reference
/// side was summed once (`ref_moments`; the warp barely changes what a window
/// holds), the frame side is summed here, where the pose predicts the point.
/// Moments rather than a regression: they do not shrink the gain when the
/// prior is a pixel off. The frame's pair is the median over the textured
/// windows (an occluder or a glare spot moves a mean, not a median).
/// Writes each point's pair into `per_point`: its own window's with `local`
/// (the frame's when its window is flat or strays far from it), else the
/// frame's. Returns the frame's pair and `flat`: fewer than half of the
/// windows are textured in the frame (a covered lens, a blank view).
#[allow(clippy::too_many_arguments)]
fn fit_photometry(
    frame: &impl MatTraitConst,
    idx: &[u16],
    pred: &[Point2f],
    ref_moments: &[[f64; 3]],
    window_px: i32,
    local: bool,
    windows: &mut Vec<[f32; 3]>,
    scratch: &mut Vec<f32>,
    per_point: &mut Vec<(f32, f32)>,
) -> Result<(f64, f64, bool)> {
    // A textured platform has a standard deviation of tens of gray levels; sensor noise alone is ~2.
    const FLAT_STD: f64 = 4.0;
    let moments = |n: f64, s: f64, s2: f64| {
        let m = s / n;
        (m, (s2 / n - m * m).max(0.0))
    };
    let fb = frame.data_bytes()?;
    let fs = frame.step1(0)?;
    let r = window_px / 2;
    // Per window: reference mean, frame mean, own gain (NaN when flat).
    windows.clear();
    for (&i, q) in idx.iter().zip(pred) {
        let [tn, ts, ts2] = ref_moments[i as usize];
        // Inside: `refine` only attempts points a window and a margin away from the border.
        let (qx, qy) = (q.x.round() as i32, q.y.round() as i32);
        let (mut fsum, mut fsum2) = (0u64, 0u64);
        for dy in (-r..=r).step_by(2) {
            let row = &fb[(qy + dy) as usize * fs..];
            for dx in (-r..=r).step_by(2) {
                let f = row[(qx + dx) as usize] as u64;
                fsum += f;
                fsum2 += f * f;
            }
        }
        let ((mt, vt), (mf, vf)) = (moments(tn, ts, ts2), moments(tn, fsum as f64, fsum2 as f64));
        let gain = if vt.sqrt() >= FLAT_STD && vf.sqrt() >= FLAT_STD { (vf / vt).sqrt() as f32 } else { f32::NAN };
        windows.push([mt as f32, mf as f32, gain]);
    }
    scratch.clear();
    scratch.extend(windows.iter().map(|w| w[2]).filter(|g| g.is_finite()));
    let flat = scratch.is_empty() || scratch.len() * 2 < windows.len();
    let gain = if flat { 1.0 } else { median(scratch) };
    scratch.clear();
    scratch.extend(windows.iter().map(|w| w[1] - gain * w[0]));
    let offset = if scratch.is_empty() { 0.0 } else { median(scratch) };
    per_point.clear();
    let (lo, hi) = (0.5 * gain, 2.0 * gain);
    per_point.extend(windows.iter().map(|&[mt, mf, g]| {
        // A flat window, or one whose gain strays far from the frame's (an
        // occluder, a specular spot), takes the frame's pair.
        if local && g >= lo && g <= hi {
            (g, mf - g * mt)
        } else {
            (gain, offset)
        }
    }));
    Ok((gain as f64, offset as f64, flat))
}

/// The median of `v` (reordered), the upper one of an even count.
fn median(v: &mut [f32]) -> f32 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
}

/// The fixed-point sampler: coordinates carry 16 fractional bits (stepping
/// along a row then drifts < 0.0003 px), the bilinear weights the top 10 of
/// them (1/1024 px, far below what LK resolves).
const COORD_BITS: u32 = 16;
const WEIGHT_BITS: u32 = 10;
const W_ONE: i32 = 1 << WEIGHT_BITS;

/// Round to the nearest integer (half away from zero) without libm's `round`
/// (a call per use on baseline x86-64).
#[inline(always)]
fn round_i32(x: f64) -> i32 {
    if x >= 0.0 {
        (x + 0.5) as i32
    } else {
        (x - 0.5) as i32
    }
}

/// One tile row, bilinear from `img` (row stride `w`) along the segment
/// `a → b` (reference pixels), into `dst` as `gain · sample + offset`.
/// Integer arithmetic, no float conversion per sample. Returns false, and
/// writes nothing, when a sample's 2x2 neighbourhood would leave the image
/// (the caller then takes `sample_row_clamped`).
pub(crate) fn sample_row_fixed(
    img: &[u8],
    w: usize,
    dst: &mut [u8],
    a: (f32, f32),
    b: (f32, f32),
    gain: f32,
    offset: f32,
) -> bool {
    let scale = (1u32 << COORD_BITS) as f64;
    let n = dst.len();
    let steps = (n.max(2) - 1) as f64;
    let (u0, v0) = (round_i32(a.0 as f64 * scale), round_i32(a.1 as f64 * scale));
    let du = round_i32((b.0 - a.0) as f64 * scale / steps);
    let dv = round_i32((b.1 - a.1) as f64 * scale / steps);
    // The samples lie on a line: its two ends bound them all.
    let h = img.len() / w;
    let (u1, v1) = (u0 as i64 + du as i64 * (n as i64 - 1), v0 as i64 + dv as i64 * (n as i64 - 1));
    let ok = |c: i64, size: usize| c >= 0 && (c >> COORD_BITS) + 1 < size as i64;
    if !(ok(u0 as i64, w) && ok(u1, w) && ok(v0 as i64, h) && ok(v1, h)) {
        return false;
    }
    // out = (value·1024 · g + o) >> 20 with value·1024 < 2^18 and g < 2^12: fits i32.
    let g = round_i32((gain * W_ONE as f32) as f64);
    let o = round_i32(((offset + 0.5) * (1 << (2 * WEIGHT_BITS)) as f32) as f64);
    let frac = |c: i32| (c >> (COORD_BITS - WEIGHT_BITS)) & (W_ONE - 1);
    let (mut u, mut v) = (u0, v0);
    let px = img.as_ptr();
    for d in dst.iter_mut() {
        let (ui, vi) = ((u >> COORD_BITS) as usize, (v >> COORD_BITS) as usize);
        let (fu, fv) = (frac(u), frac(v));
        let k = vi * w + ui;
        // SAFETY: 0 <= ui, ui + 1 < w and 0 <= vi, vi + 1 < h for both ends of
        // the line, hence for every sample on it: k + w + 1 < img.len().
        let (p00, p01, p10, p11) =
            unsafe { (*px.add(k) as i32, *px.add(k + 1) as i32, *px.add(k + w) as i32, *px.add(k + w + 1) as i32) };
        // p00·(1−f) + p01·f written as p00 + (p01 − p00)·f: the same integers, half the multiplies.
        let top = (p00 << WEIGHT_BITS) + (p01 - p00) * fu;
        let bot = (p10 << WEIGHT_BITS) + (p11 - p10) * fu;
        let value = ((top << WEIGHT_BITS) + (bot - top) * fv) >> WEIGHT_BITS;
        *d = ((value * g + o) >> (2 * WEIGHT_BITS)).clamp(0, 255) as u8;
        u += du;
        v += dv;
    }
    true
}

/// `sample_row_fixed` for a row that leaves the reference (or had a
/// non-finite end): every sample clamped into it, as a replicated border.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sample_row_clamped(
    img: &[u8],
    w: usize,
    dst: &mut [u8],
    a: (f32, f32),
    b: (f32, f32),
    max: (f32, f32),
    gain: f32,
    offset: f32,
) {
    let steps = (dst.len().max(2) - 1) as f32;
    for (i, d) in dst.iter_mut().enumerate() {
        let f = i as f32 / steps;
        let (u, v) = (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1));
        let u = if u.is_finite() { u.clamp(0.0, max.0) } else { 0.0 };
        let v = if v.is_finite() { v.clamp(0.0, max.1) } else { 0.0 };
        let (ui, vi) = (u as usize, v as usize);
        let (fu, fv) = (u - ui as f32, v - vi as f32);
        let k = vi * w + ui;
        let (p00, p01, p10, p11) = (img[k] as f32, img[k + 1] as f32, img[k + w] as f32, img[k + w + 1] as f32);
        let top = p00 + fu * (p01 - p00);
        let bot = p10 + fu * (p11 - p10);
        *d = (gain * (top + fv * (bot - top)) + offset + 0.5).clamp(0.0, 255.0) as u8;
    }
}

/// Reference pixels and platform points of the picked points.
pub(crate) type PickedPoints = (Vec<[f64; 2]>, Vec<[f32; 3]>);

/// The good-to-track points of the reference platform (`rect`, its rectified
/// image): the image is cut into square cells about as many as `points` over
/// the platform, and each cell gives its strongest minimum-eigenvalue corner,
/// if at least `min_quality` of the strongest cell's. Only pixels at least
/// `margin` px inside the platform are candidates (an LK window's half and
/// a margin), so no window straddles the platform's edge.
pub(crate) fn pick_points(
    rect: &Mat,
    reference: &ReferenceKeyframe,
    points: usize,
    margin: i32,
    min_quality: f64,
) -> Result<PickedPoints> {
    let (w, h) = (rect.cols(), rect.rows());
    let k = reference.intrinsics;
    let plane = &reference.plane;
    let mut on_platform = Mat::new_rows_cols_with_default(h, w, core::CV_8U, Scalar::all(0.0))?;
    for v in 0..h {
        for u in 0..w {
            if plane.back_project(&k, u as f64, v as f64).is_some_and(|p| plane.inside(&p)) {
                *on_platform.at_2d_mut::<u8>(v, u)? = 255;
            }
        }
    }
    // (With the high-pass, the caller's margin keeps a window's local mean
    // off the floor too: the floor does not move with the platform.)
    let kernel = imgproc::get_structuring_element(
        imgproc::MORPH_RECT,
        Size::new(2 * margin + 1, 2 * margin + 1),
        Point::new(-1, -1),
    )?;
    let mut mask = Mat::default();
    // Constant 0 border: the image edge counts as off the platform.
    imgproc::erode(&on_platform, &mut mask, &kernel, Point::new(-1, -1), 1, core::BORDER_CONSTANT, Scalar::all(0.0))?;
    let area = core::count_non_zero(&mask)? as f64;
    ensure!(area > 0.0, "refine: no part of the reference image is on the platform far enough from its edges: check platform_extent in reference.yaml");
    let mut eig = Mat::default();
    imgproc::corner_min_eigen_val(rect, &mut eig, 5, 3, core::BORDER_REFLECT_101)?;
    let mb = mask.data_bytes()?;
    let eb = eig.data_typed::<f32>()?;
    let (wu, hu) = (w as usize, h as usize);
    // Grow the cell until the cells touching the platform are no more than asked for.
    let mut cell = (area / points as f64).sqrt().max(4.0);
    let mut best: Vec<(f32, usize)>;
    loop {
        let c = cell.ceil() as usize;
        let (gx, gy) = (wu.div_ceil(c), hu.div_ceil(c));
        best = vec![(0.0, usize::MAX); gx * gy];
        for v in 0..hu {
            for u in 0..wu {
                let i = v * wu + u;
                if mb[i] == 0 {
                    continue;
                }
                let b = &mut best[(v / c) * gx + u / c];
                if b.1 == usize::MAX || eb[i] > b.0 {
                    *b = (eb[i], i);
                }
            }
        }
        if best.iter().filter(|b| b.1 != usize::MAX).count() <= points {
            break;
        }
        cell *= 1.01;
    }
    let strongest = best.iter().filter(|b| b.1 != usize::MAX).map(|b| b.0).fold(0.0f32, f32::max);
    let floor = strongest * min_quality as f32;
    let (mut px, mut pts) = (Vec::new(), Vec::new());
    for &(e, i) in &best {
        if i == usize::MAX || e < floor || e <= 0.0 {
            continue;
        }
        let (u, v) = ((i % wu) as f64, (i / wu) as f64);
        let Some(p) = plane.back_project(&k, u, v) else { continue };
        px.push([u, v]);
        pts.push([p.x as f32, p.y as f32, 0.0]);
    }
    Ok((px, pts))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_checks_name_the_bad_key() {
        let bad = RefineConfig { window_px: 10, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("refine.window_px"));
        let bad = RefineConfig { points: 2000, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("refine.points"));
        let bad = RefineConfig { patch_error_factor: 0.5, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("patch_error_factor"));
        let bad = RefineConfig { envelope_tilt_deg: 90.0, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("envelope_tilt_deg"));
        let bad = RefineConfig { seed_oversample: 50, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("refine.seed_oversample"));
        let bad = RefineConfig { prior_points: 4, ..RefineConfig::default() };
        assert!(bad.check().unwrap_err().contains("refine.prior_points"));
        assert!(RefineConfig::default().check().is_ok());
        // Keyframes near a prior: fewer points, the hidden-platform floor scaled with them.
        let light = RefineConfig::default().prior_refine().expect("lighter by default");
        assert_eq!((light.points, light.min_points), (140, 60));
        assert!(RefineConfig { prior_points: 0, ..RefineConfig::default() }.prior_refine().is_none());
        assert!(RefineConfig { prior_points: 400, ..RefineConfig::default() }.prior_refine().is_none());
        // 0 turns the envelope off: brute-force matching.
        assert!(RefineConfig { envelope_tilt_deg: 0.0, ..RefineConfig::default() }.envelope().is_none());
    }

    #[test]
    fn platform_coverage_counts_the_cells_of_the_extent_holding_inliers() {
        use crate::reference::PlanePose;
        let plane = PlanePose::from_rvec_tvec([0.0; 3], [0.0, 0.0, 1.0], [0.0; 3], Some([-0.3, 0.3, -0.3, 0.3]));
        let at = |x: f32, y: f32| Correspondence { x, y, ..Correspondence::default() };
        // Two points in the left column's middle and top cells, one outlier in the right column.
        let pairs = [at(-0.25, 0.0), at(-0.25, 0.25), at(0.25, 0.0)];
        assert_eq!(platform_coverage(&pairs, &[true, true, false], &plane), Some(2.0 / 9.0));
        assert_eq!(platform_coverage(&pairs, &[true, true, true], &plane), Some(3.0 / 9.0));
        let whole = PlanePose { extent: None, ..plane };
        assert_eq!(platform_coverage(&pairs, &[true; 3], &whole), None);
    }

    #[test]
    fn the_config_parses_with_defaults_and_refuses_typos() {
        let c: RefineConfig = toml::from_str("points = 300\n").unwrap();
        assert_eq!(c.points, 300);
        assert!(c.enabled);
        assert!(toml::from_str::<RefineConfig>("pionts = 300\n").is_err());
    }
}
