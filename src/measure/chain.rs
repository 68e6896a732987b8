//! The measurement chain run single-threaded on one image: what `tiltcam
//! eval`, the reference builder and the tests use. The same structs the stage
//! threads use, so both paths measure the same way.
//!
//! A keyframe: undistort → ORB (the seed's features, in the box where the
//! platform can be) → match/NMS in the motion envelope → RANSAC + LM (the
//! seed pose) → sub-pixel refinement against the reference (`refine/`,
//! `KeyframeRefinement::run`) → LM again on the refined pairs. The seed is
//! held to looser limits than a measurement (`[refine] seed_*`, any spread);
//! the refined measurement to `[pose]` in full. When too little of the
//! platform is found where the seed puts it (too few or too small a share of
//! the refinement points survive, or the untrusted seed's inliers cover too
//! little of the platform) the keyframe is invalid as `platform_hidden`.
//! When the refined solve is invalid or disagrees with the seed, the
//! keyframe keeps its ORB measurement, judged by `[pose]`.
//! `ChainResult::refine` says which. The keyframe's measurement is
//! `keyframe::KeyframeMeasurer` and a tracked frame's `track::Follower`, the
//! very code of the pose and track stages.

use super::keyframe::{self, KeyframeMeasurer};
use super::matcher::{MatchConfig, MatchStats, Matcher};
use super::orb::{OrbConfig, OrbExtractor};
use super::policy::{self, KeyframeAsks, KeyframePolicy};
use super::pose::{PoseConfig, PoseOutcome, PoseSolver};
use super::refine::{KeyframeRefinement, KeyframeRefiner, RefineConfig, RefineStats};
use super::track::{tracked_pose_config, Follower, TrackStats, TrackingConfig};
use super::undistort::Undistorter;
use crate::camera::CameraModel;
use crate::measure::error::Result;
use crate::messages::Correspondence;
use crate::messages::{Keypoint, MAX_CORRESPONDENCES, MAX_FEATURES};
use crate::reference::ReferenceKeyframe;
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
    pub direct: super::direct::DirectConfig,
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
    /// What the direct alignment did (None: it did not run).
    pub direct: Option<super::keyframe::DirectReport>,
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
    /// The direct (photometric) alignment, `[direct]`.
    pub direct_us: f64,
}

impl ChainTimes {
    /// Each step by name, in chain order (µs).
    pub fn steps(&self) -> [(&'static str, f64); 7] {
        [
            ("undistort", self.undistort_us),
            ("orb", self.orb_us),
            ("match", self.match_us),
            ("seed_pose", self.pose_us),
            ("refine", self.refine_us),
            ("refine_pose", self.refine_pose_us),
            ("direct", self.direct_us),
        ]
    }

    pub fn total_us(&self) -> f64 {
        self.steps().iter().map(|(_, us)| us).sum()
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
    /// Solves tracked frames and carries the pose on (as the pose stage's).
    solver: PoseSolver,
    /// Keyframes: the seed from ORB, the refinement, the verdict (as in the pose stage).
    keyframes: KeyframeMeasurer,
    rect: Vec<u8>,
    kps: Vec<Keypoint>,
    desc: Vec<[u8; 32]>,
    pairs: Vec<Correspondence>,
    pairs_len: usize,
    vision: VisionConfig,
    /// Built on first use of `measure_next` with tracking enabled.
    follower: Option<Follower>,
    /// Which frames of `measure_next` are keyframes: the appliance's policy.
    policy: KeyframePolicy,
    /// The open keyframe request, as the appliance's stages make it (the
    /// smallest seq that answers it; 0: none): measured one by one, the
    /// next frame always answers it.
    keyframe_wanted: u64,
    /// Seq of the last valid measurement of `measure_next` (0: none yet).
    last_valid_seq: u64,
}

impl Chain {
    /// The chain with `cfg.refine`.
    pub fn new(cam: &CameraModel, reference: Arc<ReferenceKeyframe>, cfg: &VisionConfig) -> Result<Self> {
        Self::with_refine(cam, reference, cfg, &cfg.refine)
    }

    /// The chain with the given `[refine]` in place of `cfg.refine`.
    pub fn with_refine(
        cam: &CameraModel,
        reference: Arc<ReferenceKeyframe>,
        cfg: &VisionConfig,
        refine: &RefineConfig,
    ) -> Result<Self> {
        let vision = VisionConfig { refine: refine.clone(), ..cfg.clone() };
        let reference = keyframe::reference_for_keyframes(&vision, cam, reference)?;
        let tracked_pose = tracked_pose_config(&vision.tracking, &vision.refine, &vision.pose);
        // With a motion envelope, ORB looks only where the platform's features can be.
        let matcher = keyframe::matcher(&vision, &reference);
        let mut orb = OrbExtractor::for_keyframes(&keyframe::orb_config(&vision), cam)?;
        orb.set_search_bounds(matcher.search_bounds());
        Ok(Chain {
            cam: *cam,
            undistorter: Undistorter::new(cam)?,
            orb,
            matcher,
            solver: PoseSolver::new(
                &tracked_pose,
                cam.intrinsics(),
                reference.plane.r_ref,
                cam.width,
                cam.height,
                MAX_CORRESPONDENCES,
            ),
            keyframes: KeyframeMeasurer::new(&reference, cam, &vision)?,
            reference,
            rect: vec![0; (cam.width * cam.height) as usize],
            kps: vec![Keypoint::default(); MAX_FEATURES],
            desc: vec![[0; 32]; MAX_FEATURES],
            pairs: vec![Correspondence::default(); MAX_CORRESPONDENCES],
            pairs_len: 0,
            vision,
            follower: None,
            policy: KeyframePolicy::new(&cfg.tracking),
            // Nothing is seeded at start: the first frame must be a keyframe.
            keyframe_wanted: 1,
            last_valid_seq: 0,
        })
    }

    /// Measure the next image of a sequence the way the appliance does:
    /// a keyframe (ORB + matching, RANSAC start) or a tracked frame (LK from
    /// the seeded tracks, LM from the last pose), by the keyframe policy
    /// (`policy.rs`). `force_keyframe` is the PLC's command; `seq` increases
    /// from frame to frame.
    pub fn measure_next(&mut self, distorted: &[u8], seq: u64, force_keyframe: bool) -> Result<ChainResult> {
        use crate::messages::{FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};
        let asks = KeyframeAsks {
            wanted: self.keyframe_wanted,
            forced: force_keyframe || self.solver.last_pose.is_none(),
            new_reference: false,
        };
        let cfg = &self.vision.tracking;
        if self.policy.decide(seq, asks) {
            // As the appliance: while tracking follows the platform, a
            // keyframe with a fresh prior pose (the last valid measurement at
            // most `prior_max_age_frames` old) is refined on `[refine] prior_points`.
            let m = &self.vision.matching;
            let near_prior = cfg.enabled
                && m.prior_radius_px > 0.0
                && super::prior::fresh(self.last_valid_seq, seq, m.prior_max_age_frames);
            let mut r = self.measure_keyframe(distorted, seq, near_prior)?;
            if r.outcome.valid {
                self.last_valid_seq = seq;
            }
            r.kind = FRAME_KIND_KEYFRAME;
            if self.vision.tracking.enabled {
                if self.follower.is_none() {
                    self.follower =
                        Some(Follower::new(&self.vision.tracking, &self.vision.refine, &self.reference, &self.cam)?);
                }
                let follower = self.follower.as_mut().expect("built above");
                match (r.outcome.valid, self.solver.last_pose) {
                    (true, Some(pose)) => {
                        if self.vision.orb.sensor_frames && self.vision.tracking.mode == super::track::TrackMode::Frame
                        {
                            // The frame-to-frame baseline starts from the keyframe's whole rectified image.
                            self.undistorter.apply(distorted, &mut self.rect)?;
                        }
                        let (pairs, mask) = self.keyframes.used(&self.pairs[..self.pairs_len]);
                        follower.seed(pairs, mask, &pose, Some(&self.rect))?;
                        let seeded = follower.is_seeded();
                        self.keyframe_wanted = if seeded { 0 } else { seq + 1 };
                    }
                    _ => {
                        follower.reset();
                        self.keyframe_wanted = seq + 1;
                    }
                }
            }
            return Ok(r);
        }
        let pred = self.solver.last_pose.expect("checked above");
        let follower = self.follower.as_mut().expect("a keyframe built it");
        let ts = if self.vision.tracking.sensor_frames {
            // The sensor image as it is: no full undistortion of the frame.
            follower.follow(distorted, &pred, &mut self.pairs)?
        } else {
            self.undistorter.apply(distorted, &mut self.rect)?;
            follower.follow(&self.rect, &pred, &mut self.pairs)?
        };
        self.pairs_len = ts.tracked;
        let outcome = self.solver.solve(&self.pairs[..ts.tracked], true, seq);
        let cfg = &self.vision.tracking;
        let degraded = policy::tracks_lost(cfg, &ts) || policy::pose_degraded(cfg, true, &outcome);
        self.keyframe_wanted = if degraded { seq + 1 } else { 0 };
        if outcome.valid {
            self.last_valid_seq = seq;
        }
        Ok(ChainResult {
            outcome,
            matches: MatchStats { raw: ts.attempted, screened: ts.tracked, ..Default::default() },
            features: 0,
            kind: FRAME_KIND_TRACKED,
            track: ts,
            refine: RefineReport::default(),
            times: ChainTimes::default(),
        })
    }

    /// Measure one distorted gray image (as the camera delivers it): a keyframe,
    /// measured exactly as the pose stage does (`keyframe.rs`). With `[orb]
    /// sensor_frames`, as the appliance: ORB on the sensor image, its
    /// keypoints undistorted, the refinement's windows rectified (that is
    /// `times.undistort_us` then).
    pub fn measure(&mut self, distorted: &[u8], seed: u64) -> Result<ChainResult> {
        self.measure_keyframe(distorted, seed, false)
    }

    /// `measure`; `near_prior`: refined as a keyframe with a fresh prior pose (`[refine] prior_points`).
    fn measure_keyframe(&mut self, distorted: &[u8], seed: u64, near_prior: bool) -> Result<ChainResult> {
        let mut times = ChainTimes::default();
        let mut t = cpu_now();
        let sensor = self.vision.orb.sensor_frames;
        if !sensor {
            self.undistorter.apply(distorted, &mut self.rect)?;
        }
        times.undistort_us = us_since(&mut t);
        let image: &[u8] = if sensor { distorted } else { &self.rect };
        let n = self.orb.extract(image, self.cam.width, self.cam.height, &mut self.kps, &mut self.desc)?;
        times.orb_us = us_since(&mut t);
        let stats = self.matcher.match_frame(&self.reference, &self.kps[..n], &self.desc[..n], &mut self.pairs);
        self.pairs_len = stats.screened;
        times.match_us = us_since(&mut t);
        let k =
            self.keyframes.measure(&mut self.solver, &self.pairs[..stats.screened], Some(image), seed, near_prior)?;
        times.undistort_us += k.rectify_us;
        times.pose_us = k.seed_us;
        times.refine_us = k.refine_us;
        times.refine_pose_us = k.refine_lm_us;
        times.direct_us = k.direct_us;
        Ok(ChainResult {
            outcome: k.outcome,
            matches: stats,
            features: n,
            kind: crate::messages::FRAME_KIND_KEYFRAME,
            track: TrackStats::default(),
            refine: k.refine,
            times,
        })
    }

    /// The screened ORB pairs of the last `measure` (tracked frames: the tracks).
    pub fn last_pairs(&self) -> &[Correspondence] {
        &self.pairs[..self.pairs_len]
    }

    /// The pairs the last measurement was solved from: the refined ones when
    /// the refinement was used, else `last_pairs`.
    pub fn solved_pairs(&self) -> &[Correspondence] {
        match self.keyframes.refinement() {
            Some(r) if self.keyframes.refined() => r.pairs(),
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
        self.keyframes.refinement().map(KeyframeRefinement::refiner)
    }

    /// The last keyframe's rectified image; with `[orb] sensor_frames` only
    /// the windows its refinement read are (the rest is stale): use
    /// `Undistorter` for a whole one.
    pub fn rectified(&self) -> &[u8] {
        self.keyframes.rectified_windows().unwrap_or(&self.rect)
    }
}
