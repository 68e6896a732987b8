//! Measuring one keyframe from its screened ORB matches: the same steps in
//! the pose stage (threaded appliance) and in the single-threaded chain
//! (`tiltcam eval`), so both measure alike.
//!
//! Without `[refine]`: RANSAC + LM on the matches, judged by `[pose]`.
//!
//! With it: RANSAC + LM give only the *seed*, held to looser limits
//! (`[refine] seed_*`: it only has to land LK within reach); the keyframe's
//! rectified image is then measured again against the reference with
//! sub-pixel LK (`refine/`), and the refined pairs' LM is the measurement,
//! judged by `[pose]` in full. When the refinement cannot be trusted (the
//! refined solve invalid, or far from the seed) the keyframe keeps its ORB
//! measurement, judged by `[pose]`; when it finds too little of the platform
//! where the seed puts it, the keyframe is invalid (`platform_hidden`).
//!
//! Also here: how the keyframe path is built from `VisionConfig` (the ORB
//! settings of a seed, the matcher guided by the motion envelope), for every
//! place that builds one.

use super::chain::{RefineReport, VisionConfig};
use super::direct::DirectAligner;
use super::matcher::Matcher;
use super::orb::OrbConfig;
use super::pose::{PoseConfig, PoseOutcome, PoseSolver};
use super::refine::{platform_coverage, KeyframeRefinement, RefineVerdict};
use crate::camera::CameraModel;
use crate::geometry::Se3;
use crate::measure::error::Result;
use crate::messages::Correspondence;
use crate::messages::InvalidReason;
use crate::messages::{MAX_CORRESPONDENCES, MAX_FEATURES};
use crate::reference::{PlanePose, ReferenceKeyframe};

/// How many of the refined points' σ the direct tilt may move from theirs
/// (beyond `[direct] max_change_deg`) and still replace it.
const CHANGE_SIGMAS: f64 = 4.0;

/// The ORB settings keyframes are extracted with (a seed needs fewer
/// features when the refinement does the accuracy).
pub fn orb_config(vision: &VisionConfig) -> OrbConfig {
    vision.refine.seed_orb(&vision.orb)
}

/// The keyframe matcher against `reference`, guided by the motion envelope
/// of `[refine]` when it has one. Its `search_bounds()` are where ORB needs to look.
pub fn matcher(vision: &VisionConfig, reference: &ReferenceKeyframe) -> Matcher {
    Matcher::new(&vision.matching, reference, MAX_FEATURES).with_envelope(vision.refine.envelope().as_ref(), reference)
}

/// The reference as keyframes are matched against it. With `[orb]
/// sensor_frames` and the reference's sensor image at hand, its features
/// are extracted from that image (keypoints undistorted), as the keyframes'
/// are: descriptors of the sensor image against descriptors of the rectified
/// one lose a fifth of the pairs where the lens stretches the patches (the
/// platform's corners). Else (a reference file, or rectified keyframes) the
/// reference as it is.
pub fn reference_for_keyframes(
    vision: &VisionConfig,
    cam: &CameraModel,
    reference: std::sync::Arc<ReferenceKeyframe>,
) -> Result<std::sync::Arc<ReferenceKeyframe>> {
    if !vision.orb.sensor_frames {
        return Ok(reference);
    }
    let mut orb = super::orb::OrbExtractor::for_reference(&vision.orb)?.on_sensor_frames(cam);
    Ok(super::reference::with_sensor_features(&reference, &mut orb)?.map_or(reference, std::sync::Arc::new))
}

/// One keyframe's measurement.
#[derive(Debug, Clone, Copy, Default)]
pub struct KeyframeResult {
    pub outcome: PoseOutcome,
    /// What the refinement did (`Off` without one).
    pub refine: RefineReport,
    /// CPU µs of this thread: RANSAC + LM on the matches, the refiner, the refined LM.
    pub seed_us: f64,
    /// On sensor frames: rectifying the windows the refinement reads.
    pub rectify_us: f64,
    pub refine_us: f64,
    pub refine_lm_us: f64,
    /// The direct alignment (`[direct]`), when it ran.
    pub direct_us: f64,
}

/// What the direct alignment did on a keyframe.
#[derive(Debug, Clone, Copy, Default)]
pub struct DirectReport {
    /// Its measurement replaced the refined points'.
    pub used: bool,
    pub iterations: u32,
    pub inlier_share: f64,
    pub sigma_gray: f64,
}

/// Everything a keyframe's measurement needs besides the solver that carries
/// the pose on to tracked frames. Sized once: measuring allocates nothing.
pub struct KeyframeMeasurer {
    /// RANSAC + LM on the ORB matches: with refinement the seed's solver
    /// (looser limits), else the measurement's (`[pose]`).
    seed_solver: PoseSolver,
    /// `[pose]`: what an ORB measurement is held to.
    strict: PoseConfig,
    refinement: Option<KeyframeRefinement>,
    /// `[refine] prior_points`: the lighter refinement of keyframes near a
    /// fresh prior pose (None: those take `refinement` too).
    near_prior: Option<KeyframeRefinement>,
    /// The last `measure` used `near_prior`.
    light: bool,
    plane: PlanePose,
    /// The rectified camera, for the platform's box at a pose.
    k: crate::camera::Intrinsics,
    size: (u32, u32),
    /// The last measurement came from the refined pairs.
    refined: bool,
    /// `[orb] sensor_frames`: keyframes come as the sensor delivered them,
    /// and only the refinement's windows are rectified, around where the
    /// seed pose puts its points.
    sensor: Option<super::undistort::WindowRectifier>,
    /// `[direct]`: the photometric alignment after the refined points.
    direct: Option<DirectAligner>,
}

/// Pixels beyond the LK window's half that a keyframe's rectified window
/// covers around the seed pose's prediction: LK's steps (a valid ORB seed
/// puts the points within a few tenths of a pixel: a degree of tilt moves
/// the platform ~1.2 px here) and the bilinear sample's neighbour. 2 px
/// rectify a third fewer pixels than the refiner's tracked frames' 4
/// (`BOX_MARGIN_PX` in track/follower.rs).
pub const KEYFRAME_BOX_MARGIN_PX: i32 = 2;

impl KeyframeMeasurer {
    pub fn new(reference: &ReferenceKeyframe, cam: &CameraModel, vision: &VisionConfig) -> Result<Self> {
        let refine = &vision.refine;
        let refinement =
            if refine.enabled { Some(KeyframeRefinement::new(reference, cam, refine, &vision.pose)?) } else { None };
        let near_prior = match refine.prior_refine() {
            Some(light) if refine.enabled => Some(KeyframeRefinement::new(reference, cam, &light, &vision.pose)?),
            _ => None,
        };
        let seed_cfg = PoseConfig {
            max_sigma_deg: refine.seed_max_sigma_deg.max(vision.pose.max_sigma_deg),
            min_inliers: refine.seed_min_inliers.min(vision.pose.min_inliers),
            min_spread: 0.0,
            ..vision.pose.clone()
        };
        let seed_solver = PoseSolver::new(
            if refine.enabled { &seed_cfg } else { &vision.pose },
            cam.intrinsics(),
            reference.plane.r_ref,
            cam.width,
            cam.height,
            MAX_CORRESPONDENCES,
        );
        let sensor = match (vision.orb.sensor_frames, &refinement) {
            (true, Some(_)) => {
                Some(super::undistort::WindowRectifier::new(cam, refine.window_px / 2 + KEYFRAME_BOX_MARGIN_PX)?)
            }
            _ => None,
        };
        Ok(KeyframeMeasurer {
            seed_solver,
            strict: vision.pose.clone(),
            refinement,
            plane: reference.plane,
            k: cam.intrinsics(),
            size: (cam.width, cam.height),
            refined: false,
            sensor,
            near_prior,
            light: false,
            direct: if vision.direct.enabled && refine.enabled {
                Some(DirectAligner::new(reference, cam, &vision.direct, vision.orb.sensor_frames)?)
            } else {
                None
            },
        })
    }

    /// `pose`, measured on frame `seq` against reference `epoch`, as the
    /// prior for the keyframes upstream (with the platform's box at it).
    pub fn prior(&self, seq: u64, epoch: u32, pose: &crate::geometry::se3::Se3) -> super::prior::PriorPose {
        let (w, h) = self.size;
        let b = super::prior::platform_box(pose, &self.plane, &self.k, w, h, super::prior::PLATFORM_BOX_MARGIN_PX)
            .unwrap_or([0, 0, w, h]);
        super::prior::PriorPose::new(seq, epoch, pose, b)
    }

    /// The refinement the last `measure` used (the lighter one for a
    /// keyframe near a prior pose), or the full one before any.
    pub fn refinement(&self) -> Option<&KeyframeRefinement> {
        if self.light {
            self.near_prior.as_ref()
        } else {
            self.refinement.as_ref()
        }
    }

    /// Measure a keyframe: `pairs` its screened ORB matches, `rect` its
    /// image (None: not at hand, measured from ORB alone) — rectified, or as
    /// the sensor delivered it with `[orb] sensor_frames`, `seq`
    /// its number. `solver` is the one that carries the pose on to tracked
    /// frames (it does not solve here): its `last_pose` is the keyframe's
    /// pose afterwards (None when invalid). `near_prior`: the keyframe came
    /// with a fresh prior pose (`FrameHeader::prior_seq`): a periodic
    /// keyframe while the platform is followed, refined with `[refine]
    /// prior_points`.
    pub fn measure(
        &mut self,
        solver: &mut PoseSolver,
        pairs: &[Correspondence],
        rect: Option<&[u8]>,
        seq: u64,
        near_prior: bool,
    ) -> Result<KeyframeResult> {
        let clock = crate::rt::thread::current_thread_cpu_time_ns;
        let t0 = clock();
        self.refined = false;
        let seed_solver = &mut self.seed_solver;
        let seed = seed_solver.solve(pairs, false, seq);
        let seed_pose = seed_solver.last_pose;
        self.light = near_prior && self.near_prior.is_some();
        let refinement = if self.light { self.near_prior.as_mut() } else { self.refinement.as_mut() };
        let Some(refinement) = refinement else {
            solver.last_pose = seed_pose;
            return Ok(KeyframeResult {
                outcome: seed,
                refine: RefineReport { seed, ..Default::default() },
                seed_us: us(t0, clock()),
                ..Default::default()
            });
        };
        let seed_us = us(t0, clock());
        // The seed solver relaxed the inlier count, the spread and the σ
        // limit: the ORB measurement's own verdict is by `[pose]`.
        let mut orb = seed;
        if seed.valid {
            self.strict.judge(&mut orb);
        }
        let mut result = KeyframeResult {
            outcome: orb,
            refine: RefineReport { seed: orb, ..Default::default() },
            seed_us,
            ..Default::default()
        };
        let (true, Some(orb_pose)) = (seed.valid, seed_pose) else {
            result.refine.verdict = RefineVerdict::NoSeed;
            solver.last_pose = None;
            // A pose was solved but not trusted (too few inliers, poor spread,
            // high σ): if its inliers lie on a small part of the platform, the
            // rest of it is not seen, and that is the reason to give.
            let solved = [
                InvalidReason::TooFewInliers,
                InvalidReason::PoorSpread,
                InvalidReason::HighReprojection,
                InvalidReason::HighSigma,
            ]
            .map(InvalidReason::code)
            .contains(&orb.reason);
            if solved {
                let mask = &seed_solver.inlier_mask()[..pairs.len().min(MAX_CORRESPONDENCES)];
                if platform_coverage(pairs, mask, &self.plane)
                    .is_some_and(|c| c < refinement.refiner().config().min_coverage)
                {
                    result.outcome.reason = InvalidReason::PlatformHidden.code();
                }
            }
            return Ok(result);
        };
        let Some(rect) = rect else {
            // No image to refine on: the ORB measurement, judged by `[pose]`.
            solver.last_pose = orb.valid.then_some(orb_pose);
            return Ok(result);
        };
        let frame = rect;
        let rect = match &mut self.sensor {
            None => rect,
            Some(windows) => {
                // Only the windows the refiner reads, around where the seed puts its points.
                let t = clock();
                let r = windows.around(rect, &orb_pose, refinement.refiner().reference_points().map(|(_, p)| p));
                result.rectify_us = us(t, clock());
                r
            }
        };
        let r = refinement.run(rect, &orb_pose, (seed.tilt_x_deg, seed.tilt_y_deg), seq)?;
        result.refine_us = r.refine_us;
        result.refine_lm_us = r.lm_us;
        result.refine.verdict = r.verdict;
        result.refine.stats = r.stats;
        match r.outcome {
            Some((o, pose)) => {
                self.refined = true;
                solver.last_pose = Some(pose);
                result.outcome = o;
                if self.direct.as_ref().is_some_and(|d| !near_prior || d.config().with_prior) {
                    let t = clock();
                    let (report, aligned) = self.align_direct(frame, &pose, &o, (r.stats.gain, r.stats.offset));
                    if let Some((out, pose)) = aligned {
                        result.outcome = out;
                        solver.last_pose = Some(pose);
                    }
                    result.refine.direct = Some(report);
                    result.direct_us = us(t, clock());
                }
            }
            None if r.verdict.platform_hidden() => {
                // Too little of the platform is where the seed pose puts it:
                // not a measurement, whatever ORB's few matches say.
                solver.last_pose = None;
                result.outcome = PoseOutcome { valid: false, reason: InvalidReason::PlatformHidden.code(), ..orb };
            }
            None => {
                solver.last_pose = orb.valid.then_some(orb_pose);
            }
        }
        Ok(result)
    }

    /// The direct alignment of `frame` from the refined `pose` and its
    /// measurement `refined` (photometry `(gain, offset)`): what it did, and
    /// its measurement and pose when they replace the refined ones — it
    /// kept enough of its pixels, stayed near the refined tilt (within
    /// `max_change_deg`, or within CHANGE_SIGMAS of the points' own σ when
    /// that is wider) and is valid by `[pose]`. An alignment that ran out of
    /// iterations still counts: its σ and `[pose]` judge it.
    fn align_direct(
        &mut self,
        frame: &[u8],
        pose: &Se3,
        refined: &PoseOutcome,
        (gain, offset): (f64, f64),
    ) -> (DirectReport, Option<(PoseOutcome, Se3)>) {
        let Some(direct) = self.direct.as_mut() else { return (DirectReport::default(), None) };
        let Some(d) = direct.align(frame, pose, gain, offset) else { return (DirectReport::default(), None) };
        let mut report = DirectReport {
            used: false,
            iterations: d.iterations,
            inlier_share: d.inlier_share,
            sigma_gray: d.sigma_gray,
        };
        let est = crate::geometry::PoseEstimate {
            pose: d.pose,
            rms_px: refined.rms_px,
            inliers: refined.inliers,
            cov: d.cov,
            iterations: d.iterations,
            converged: d.converged,
        };
        let (tilt, sx, sy) = crate::geometry::tilt_with_sigma(&self.plane.r_ref, &est);
        let cfg = direct.config();
        // The points' tilt is itself only known to its σ: a direct tilt
        // within a few of them is no sign that either is wrong.
        let near = (tilt.tilt_x_deg - refined.tilt_x_deg).abs()
            <= cfg.max_change_deg.max(CHANGE_SIGMAS * refined.sigma_x_deg)
            && (tilt.tilt_y_deg - refined.tilt_y_deg).abs()
                <= cfg.max_change_deg.max(CHANGE_SIGMAS * refined.sigma_y_deg);
        if !near || d.inlier_share < cfg.min_inlier_share {
            return (report, None);
        }
        let mut out = PoseOutcome {
            tilt_x_deg: tilt.tilt_x_deg,
            tilt_y_deg: tilt.tilt_y_deg,
            yaw_deg: tilt.yaw_deg,
            sigma_x_deg: sx,
            sigma_y_deg: sy,
            ..*refined
        };
        self.strict.judge(&mut out);
        report.used = out.valid;
        (report, out.valid.then_some((out, d.pose)))
    }

    /// Did the last measurement come from the refined pairs?
    pub fn refined(&self) -> bool {
        self.refined
    }

    /// With `[orb] sensor_frames`: the last refined keyframe's rectified
    /// windows (the rest of the buffer is stale). None on rectified frames.
    pub fn rectified_windows(&self) -> Option<&[u8]> {
        self.sensor.as_ref().map(|w| w.rectified())
    }

    /// The pairs the last measurement was solved from and their LM inlier
    /// mask (the new tracks come from these): the refined pairs when the
    /// refinement was used, else the ORB `pairs` given to `measure`.
    pub fn used<'a>(&'a self, pairs: &'a [Correspondence]) -> (&'a [Correspondence], &'a [bool]) {
        let n = pairs.len().min(MAX_CORRESPONDENCES);
        match self.refinement() {
            Some(r) if self.refined => (r.pairs(), r.inlier_mask()),
            _ => (&pairs[..n], &self.seed_solver.inlier_mask()[..n]),
        }
    }
}

fn us(t0: u64, t1: u64) -> f64 {
    t1.saturating_sub(t0) as f64 / 1e3
}
