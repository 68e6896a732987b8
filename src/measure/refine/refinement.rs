//! The keyframe refinement as a stage calls it: `KeyframeRefinement` owns a
//! refiner and an LM solver, runs the passes (LK, then LM on the refined
//! pairs, the backward check when they look contaminated) and says what came
//! of it (`RefineVerdict`: refined, platform hidden, or ORB's measurement kept).

use super::{FbCheck, KeyframeRefiner, RefineConfig, RefineStats};
use crate::camera::CameraModel;
use crate::geometry::Se3;
use crate::measure::error::Result;
use crate::messages::Correspondence;
use crate::messages::MAX_CORRESPONDENCES;
use crate::reference::ReferenceKeyframe;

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
        let pc = crate::measure::pose::PoseConfig {
            huber_px: cfg.huber_px,
            inlier_px: cfg.inlier_px,
            huber_sigmas: cfg.huber_sigmas,
            ..pose.clone()
        };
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
