//! The measurement chain run single-threaded on one image: what `tiltcam
//! eval`, the reference builder and the tests use. The same structs the stage
//! threads use, so both paths measure the same way.
//!
//! A keyframe: undistort → ORB (the seed's features, in the box where the
//! platform can be) → match/NMS in the motion envelope → RANSAC + LM (the
//! seed pose) → sub-pixel refinement against the reference (`refine.rs`,
//! `KeyframeRefinement::run`) → LM again on the refined pairs. The seed is
//! held to looser limits than a measurement (`[refine] seed_*`, any spread);
//! the refined measurement to `[pose]` in full. When too little of the
//! platform is found where the seed puts it (too few or too small a share of
//! the refinement points survive, or the untrusted seed's inliers cover too
//! little of the platform) the keyframe is invalid as `platform_hidden`.
//! When the refined solve is invalid or disagrees with the seed, the
//! keyframe keeps its ORB measurement, judged by `[pose]`.
//! `ChainResult::refine` says which.

use super::matcher::{MatchConfig, MatchStats, Matcher};
use super::messages::{Keypoint, MAX_CORRESPONDENCES, MAX_FEATURES};
use super::orb::{OrbConfig, OrbExtractor};
use super::pose::{PoseConfig, PoseOutcome, PoseSolver};
use super::refine::{platform_coverage, KeyframeRefinement, KeyframeRefiner, RefineConfig, RefineStats};
use super::track::{TrackStats, Tracker, TrackingConfig};
use super::undistort::Undistorter;
use crate::camera::CameraModel;
use crate::geometry::pnp::Correspondence;
use crate::reference::{PlanePose, ReferenceKeyframe};
use anyhow::Result;
use serde::Deserialize;
use std::sync::Arc;

/// The vision settings of rt-config: `[orb]`, `[matching]`, `[pose]`,
/// `[tracking]`, `[refine]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {
    pub orb: OrbConfig,
    pub matching: MatchConfig,
    pub pose: PoseConfig,
    pub tracking: TrackingConfig,
    pub refine: RefineConfig,
}

pub struct ChainResult {
    pub outcome: PoseOutcome,
    pub matches: MatchStats,
    pub features: usize,
    /// FRAME_KIND_KEYFRAME or FRAME_KIND_TRACKED.
    pub kind: u8,
    /// Tracked frames: what the tracker found.
    pub track: TrackStats,
    /// Keyframes: what the sub-pixel refinement did.
    pub refine: RefineReport,
    /// Time spent in each step of this frame.
    pub times: ChainTimes,
}

pub use super::refine::RefineVerdict;

#[derive(Debug, Clone, Copy, Default)]
pub struct RefineReport {
    pub verdict: RefineVerdict,
    /// The last refinement pass's counts and photometry.
    pub stats: RefineStats,
    /// The ORB measurement the refinement started from (equal to `outcome`
    /// unless the verdict is `Refined`).
    pub seed: PoseOutcome,
}

/// CPU time of the calling thread in each step of one `measure`,
/// microseconds (OpenCV on one thread, as in the stage threads; with more,
/// its workers' share is not counted).
#[derive(Debug, Clone, Copy, Default)]
pub struct ChainTimes {
    pub undistort_us: f64,
    pub orb_us: f64,
    pub match_us: f64,
    /// RANSAC + LM on the ORB matches.
    pub pose_us: f64,
    /// Warp, gain fit, LK (and the backward check when it runs), all passes.
    pub refine_us: f64,
    /// LM on the refined pairs (all passes).
    pub refine_pose_us: f64,
}

impl ChainTimes {
    pub fn total_us(&self) -> f64 {
        self.undistort_us + self.orb_us + self.match_us + self.pose_us + self.refine_us + self.refine_pose_us
    }
}

/// CPU µs of this thread since `*t`; moves `*t` to now.
fn us_since(t: &mut u64) -> f64 {
    let now = crate::rt::thread::current_thread_cpu_time_ns();
    let us = now.saturating_sub(*t) as f64 / 1e3;
    *t = now;
    us
}

fn cpu_now() -> u64 {
    crate::rt::thread::current_thread_cpu_time_ns()
}

pub struct Chain {
    pub cam: CameraModel,
    pub reference: Arc<ReferenceKeyframe>,
    undistorter: Undistorter,
    orb: OrbExtractor,
    matcher: Matcher,
    solver: PoseSolver,
    /// Refining: solves the ORB seed, with `[refine] seed_max_sigma_deg` and
    /// `seed_min_inliers` instead of `[pose] max_sigma_deg` and `min_inliers`,
    /// and any spread (the refinement judges how much of the platform is seen).
    seed_solver: Option<PoseSolver>,
    /// `[pose]`: what the ORB measurement is held to when the refinement is not used.
    strict: PoseConfig,
    rect: Vec<u8>,
    kps: Vec<Keypoint>,
    desc: Vec<[u8; 32]>,
    pairs: Vec<Correspondence>,
    pairs_len: usize,
    /// Built at construction when `[refine] enabled`.
    refinement: Option<KeyframeRefinement>,
    /// The last keyframe's measurement came from the refined pairs (else from `pairs`).
    used_refined: bool,
    /// The LM inlier mask of the pairs the last keyframe's measurement used
    /// (the solver's own mask is overwritten when a refined solve is refused).
    used_mask: Vec<bool>,
    tracking: TrackingConfig,
    /// Built on first use of `measure_next` with tracking enabled.
    tracker: Option<Tracker>,
    /// Frames since the last keyframe, and whether the next one must be a keyframe.
    since_key: u32,
    want_key: bool,
}

/// Commissioning on the synthetic cell: the level platform rendered under
/// nominal light without noise, and its reference keyframe.
pub fn synthetic_reference(renderer: &crate::source::synthetic::render::Renderer, orb: &OrbConfig) -> Result<ReferenceKeyframe> {
    use crate::geometry::tilt::Tilt;
    use crate::source::synthetic::render::FrameParams;
    let cam = renderer.camera();
    let mut level = vec![0u8; (cam.width * cam.height) as usize];
    renderer.render(&FrameParams::clean(Tilt::default()), &mut level);
    build_reference(cam, &level, PlanePose::of_scene(renderer.scene()), orb)
}

/// Undistort the level platform's image and build the reference keyframe.
pub fn build_reference(cam: &CameraModel, distorted: &[u8], plane: PlanePose, orb: &OrbConfig) -> Result<ReferenceKeyframe> {
    let und = Undistorter::new(cam)?;
    let mut rect = vec![0u8; und.pixels()];
    und.apply(distorted, &mut rect)?;
    let mut ex = OrbExtractor::for_reference(orb)?;
    ReferenceKeyframe::build(&rect, cam.width, cam.height, &cam.intrinsics(), plane, &mut ex)
}

impl Chain {
    /// The chain with `cfg.refine`.
    pub fn new(cam: &CameraModel, reference: Arc<ReferenceKeyframe>, cfg: &VisionConfig) -> Result<Self> {
        Self::with_refine(cam, reference, cfg, &cfg.refine)
    }

    /// The chain with the given `[refine]` in place of `cfg.refine`.
    pub fn with_refine(cam: &CameraModel, reference: Arc<ReferenceKeyframe>, cfg: &VisionConfig, refine: &RefineConfig) -> Result<Self> {
        let refinement = if refine.enabled { Some(KeyframeRefinement::new(&reference, cam, refine, &cfg.pose)?) } else { None };
        let new_solver = |pose: &PoseConfig| PoseSolver::new(pose, cam.intrinsics(), reference.plane.r_ref, cam.width, cam.height, MAX_CORRESPONDENCES);
        let seed_pose = PoseConfig {
            max_sigma_deg: refine.seed_max_sigma_deg.max(cfg.pose.max_sigma_deg),
            min_inliers: refine.seed_min_inliers.min(cfg.pose.min_inliers),
            min_spread: 0.0,
            ..cfg.pose.clone()
        };
        let seed_solver = refine.enabled.then(|| new_solver(&seed_pose));
        // With a motion envelope, ORB looks only where the platform's features can be.
        let matcher = Matcher::new(&cfg.matching, &reference, MAX_FEATURES).with_envelope(refine.envelope().as_ref(), &reference);
        let mut orb = OrbExtractor::new(&refine.seed_orb(&cfg.orb))?;
        orb.set_search_bounds(matcher.search_bounds());
        Ok(Chain {
            cam: *cam,
            undistorter: Undistorter::new(cam)?,
            orb,
            matcher,
            solver: new_solver(&cfg.pose),
            seed_solver,
            strict: cfg.pose.clone(),
            reference,
            rect: vec![0; (cam.width * cam.height) as usize],
            kps: vec![Keypoint::default(); MAX_FEATURES],
            desc: vec![[0; 32]; MAX_FEATURES],
            pairs: vec![Correspondence::default(); MAX_CORRESPONDENCES],
            pairs_len: 0,
            refinement,
            used_refined: false,
            used_mask: vec![false; MAX_CORRESPONDENCES],
            tracking: cfg.tracking.clone(),
            tracker: None,
            since_key: 0,
            want_key: true,
        })
    }

    /// Measure the next image of a sequence the way the appliance does:
    /// a keyframe (ORB + matching, RANSAC start) or a tracked frame (LK from
    /// the seeded tracks, LM from the last pose), by the keyframe policy of
    /// `[tracking]`. `force_keyframe` is the PLC's command.
    pub fn measure_next(&mut self, distorted: &[u8], seq: u64, force_keyframe: bool) -> Result<ChainResult> {
        use crate::measurement::{FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};
        let cfg = &self.tracking;
        let due = self.since_key + 1 >= cfg.max_interval_frames;
        let keyframe = !cfg.enabled || self.want_key || force_keyframe || due || self.solver.last_pose.is_none();
        if keyframe {
            let mut r = self.measure(distorted, seq)?;
            self.since_key = 0;
            r.kind = FRAME_KIND_KEYFRAME;
            if self.tracking.enabled {
                if self.tracker.is_none() {
                    self.tracker = Some(Tracker::new(&self.tracking, &self.reference, &self.cam)?);
                }
                let tracker = self.tracker.as_mut().expect("built above");
                match (r.outcome.valid, self.solver.last_pose) {
                    (true, Some(pose)) => {
                        let (pairs, mask) = match (&self.refinement, self.used_refined) {
                            (Some(r), true) => (r.pairs(), r.inlier_mask()),
                            _ => (&self.pairs[..self.pairs_len], &self.used_mask[..self.pairs_len]),
                        };
                        tracker.seed(pairs, mask, &pose, Some(&self.rect))?;
                        self.want_key = !tracker.is_seeded();
                    }
                    _ => {
                        tracker.reset();
                        self.want_key = true;
                    }
                }
            }
            return Ok(r);
        }
        self.since_key += 1;
        let pred = self.solver.last_pose.expect("checked above");
        let tracker = self.tracker.as_mut().expect("a keyframe seeded it");
        let ts = if self.tracking.sensor_frames {
            // Tracked in the sensor image as it is: no undistortion of the frame.
            tracker.track(distorted, &pred, &mut self.pairs)?
        } else {
            self.undistorter.apply(distorted, &mut self.rect)?;
            tracker.track(&self.rect, &pred, &mut self.pairs)?
        };
        self.pairs_len = ts.tracked;
        self.used_refined = false;
        let outcome = self.solver.solve(&self.pairs[..ts.tracked], true, seq);
        self.want_key = ts.lost || ts.tracked < self.tracking.min_tracks || self.tracking.degraded(&outcome);
        Ok(ChainResult {
            outcome,
            matches: MatchStats { raw: ts.attempted, screened: ts.tracked },
            features: 0,
            kind: FRAME_KIND_TRACKED,
            track: ts,
            refine: RefineReport::default(),
            times: ChainTimes::default(),
        })
    }

    /// Measure one distorted gray image (as the camera delivers it): a keyframe.
    pub fn measure(&mut self, distorted: &[u8], seed: u64) -> Result<ChainResult> {
        let mut times = ChainTimes::default();
        let mut t = cpu_now();
        self.undistorter.apply(distorted, &mut self.rect)?;
        times.undistort_us = us_since(&mut t);
        let n = self.orb.extract(&self.rect, self.cam.width, self.cam.height, &mut self.kps, &mut self.desc)?;
        times.orb_us = us_since(&mut t);
        let stats = self.matcher.match_frame(&self.reference, &self.kps[..n], &self.desc[..n], &mut self.pairs);
        self.pairs_len = stats.screened;
        times.match_us = us_since(&mut t);
        let pairs = &self.pairs[..stats.screened];
        let (seed_outcome, seed_pose, mask) = match self.seed_solver.as_mut() {
            Some(s) => {
                let o = s.solve(pairs, false, seed);
                (o, s.last_pose, s.inlier_mask())
            }
            None => {
                let o = self.solver.solve(pairs, false, seed);
                (o, self.solver.last_pose, self.solver.inlier_mask())
            }
        };
        times.pose_us = us_since(&mut t);
        self.used_refined = false;
        let np = self.pairs_len;
        self.used_mask[..np].copy_from_slice(&mask[..np]);
        let (outcome, refine) = self.refine_keyframe(seed_outcome, seed_pose, seed, &mut times)?;
        Ok(ChainResult { outcome, matches: stats, features: n, kind: crate::measurement::FRAME_KIND_KEYFRAME, track: TrackStats::default(), refine, times })
    }

    /// Refine the keyframe just solved from ORB's matches (`self.rect`,
    /// `seed_pose`; `refine.rs`, `KeyframeRefinement::run`). A platform the
    /// refinement finds mostly hidden makes the keyframe invalid
    /// (`platform_hidden`); any other failure keeps ORB's measurement (judged
    /// by `[pose]` in full), pose and inlier mask.
    fn refine_keyframe(&mut self, seed_outcome: PoseOutcome, seed_pose: Option<crate::geometry::Se3>, seed: u64, times: &mut ChainTimes) -> Result<(PoseOutcome, RefineReport)> {
        use crate::measurement::InvalidReason;
        let Some(refinement) = self.refinement.as_mut() else {
            return Ok((seed_outcome, RefineReport { seed: seed_outcome, ..RefineReport::default() }));
        };
        // The seed solver relaxed the inlier count, the spread and the σ
        // limit: the ORB measurement's own verdict on those.
        let mut orb_outcome = seed_outcome;
        if seed_outcome.valid {
            let sigma = seed_outcome.sigma_x_deg.max(seed_outcome.sigma_y_deg);
            let reason = if seed_outcome.inliers < self.strict.min_inliers {
                InvalidReason::TooFewInliers
            } else if seed_outcome.spread < self.strict.min_spread {
                InvalidReason::PoorSpread
            } else if !(sigma.is_finite() && sigma <= self.strict.max_sigma_deg) {
                InvalidReason::HighSigma
            } else {
                InvalidReason::None
            };
            orb_outcome.valid = reason == InvalidReason::None;
            orb_outcome.reason = reason.code();
        }
        let mut report = RefineReport { seed: orb_outcome, ..RefineReport::default() };
        let (true, Some(orb_pose)) = (seed_outcome.valid, seed_pose) else {
            report.verdict = RefineVerdict::NoSeed;
            self.solver.last_pose = None;
            // A pose was solved but not trusted (too few inliers, poor spread,
            // high σ): if its inliers lie on a small part of the platform, the
            // rest of it is not seen, and that is the reason to give.
            let solved = [InvalidReason::TooFewInliers, InvalidReason::PoorSpread, InvalidReason::HighReprojection, InvalidReason::HighSigma].map(InvalidReason::code).contains(&orb_outcome.reason);
            if solved {
                let min_coverage = refinement.refiner().config().min_coverage;
                let mask = &self.used_mask[..self.pairs_len];
                if let Some(c) = platform_coverage(&self.pairs[..self.pairs_len], mask, &self.reference.plane) {
                    if c < min_coverage {
                        orb_outcome.reason = InvalidReason::PlatformHidden.code();
                    }
                }
            }
            return Ok((orb_outcome, report));
        };
        let r = refinement.run(&self.rect, &orb_pose, (seed_outcome.tilt_x_deg, seed_outcome.tilt_y_deg), seed)?;
        times.refine_us = r.refine_us;
        times.refine_pose_us = r.lm_us;
        report.verdict = r.verdict;
        report.stats = r.stats;
        // The chain's own solver carries the pose on (tracked frames start from it).
        let outcome = match r.outcome {
            Some((o, pose)) => {
                self.used_refined = true;
                self.solver.last_pose = Some(pose);
                o
            }
            None if r.verdict.platform_hidden() => {
                // Too little of the platform is where the seed pose puts it:
                // not a measurement, whatever ORB's few matches say.
                self.solver.last_pose = None;
                PoseOutcome { valid: false, reason: InvalidReason::PlatformHidden.code(), ..orb_outcome }
            }
            None => {
                // `used_mask` still holds ORB's mask.
                self.solver.last_pose = orb_outcome.valid.then_some(orb_pose);
                orb_outcome
            }
        };
        Ok((outcome, report))
    }

    /// The screened ORB pairs of the last `measure` (tracked frames: the tracks).
    pub fn last_pairs(&self) -> &[Correspondence] {
        &self.pairs[..self.pairs_len]
    }

    /// The pairs the last measurement was solved from: the refined ones when
    /// the refinement was used, else `last_pairs`.
    pub fn solved_pairs(&self) -> &[Correspondence] {
        match (&self.refinement, self.used_refined) {
            (Some(r), true) => r.pairs(),
            _ => self.last_pairs(),
        }
    }

    /// The pose of the last valid measurement (platform → camera).
    pub fn last_pose(&self) -> Option<crate::geometry::Se3> {
        self.solver.last_pose
    }

    /// Where keyframe features can find a partner (the motion envelope's box), if guided.
    pub fn search_bounds(&self) -> Option<[u32; 4]> {
        self.matcher.search_bounds()
    }

    /// The sub-pixel refiner, when `[refine] enabled`.
    pub fn refiner(&self) -> Option<&KeyframeRefiner> {
        self.refinement.as_ref().map(KeyframeRefinement::refiner)
    }

    pub fn rectified(&self) -> &[u8] {
        &self.rect
    }
}
