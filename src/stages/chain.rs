//! The measurement chain run single-threaded on one image: what `tiltcam
//! eval`, the reference builder and the tests use. The same structs the stage
//! threads use, so both paths measure the same way.

use super::matcher::{MatchConfig, MatchStats, Matcher};
use super::messages::{Keypoint, MAX_CORRESPONDENCES, MAX_FEATURES};
use super::orb::{OrbConfig, OrbExtractor};
use super::pose::{PoseConfig, PoseOutcome, PoseSolver};
use super::track::{TrackStats, Tracker, TrackingConfig};
use super::undistort::Undistorter;
use crate::camera::CameraModel;
use crate::geometry::pnp::Correspondence;
use crate::reference::{PlanePose, ReferenceKeyframe};
use anyhow::Result;
use serde::Deserialize;
use std::sync::Arc;

/// The vision settings of rt-config: `[orb]`, `[matching]`, `[pose]`, `[tracking]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {
    pub orb: OrbConfig,
    pub matching: MatchConfig,
    pub pose: PoseConfig,
    pub tracking: TrackingConfig,
}

pub struct ChainResult {
    pub outcome: PoseOutcome,
    pub matches: MatchStats,
    pub features: usize,
    /// FRAME_KIND_KEYFRAME or FRAME_KIND_TRACKED.
    pub kind: u8,
    /// Tracked frames: what the tracker found.
    pub track: TrackStats,
}

pub struct Chain {
    pub cam: CameraModel,
    pub reference: Arc<ReferenceKeyframe>,
    undistorter: Undistorter,
    orb: OrbExtractor,
    matcher: Matcher,
    solver: PoseSolver,
    rect: Vec<u8>,
    kps: Vec<Keypoint>,
    desc: Vec<[u8; 32]>,
    pairs: Vec<Correspondence>,
    pairs_len: usize,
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
    pub fn new(cam: &CameraModel, reference: Arc<ReferenceKeyframe>, cfg: &VisionConfig) -> Result<Self> {
        Ok(Chain {
            cam: *cam,
            undistorter: Undistorter::new(cam)?,
            orb: OrbExtractor::new(&cfg.orb)?,
            matcher: Matcher::new(&cfg.matching, &reference, MAX_FEATURES),
            solver: PoseSolver::new(&cfg.pose, cam.intrinsics(), reference.plane.r_ref, cam.width, cam.height, MAX_CORRESPONDENCES),
            reference,
            rect: vec![0; (cam.width * cam.height) as usize],
            kps: vec![Keypoint::default(); MAX_FEATURES],
            desc: vec![[0; 32]; MAX_FEATURES],
            pairs: vec![Correspondence::default(); MAX_CORRESPONDENCES],
            pairs_len: 0,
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
                        let n = self.pairs_len;
                        tracker.seed(&self.pairs[..n], &self.solver.inlier_mask()[..n], &pose, Some(&self.rect))?;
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
        let outcome = self.solver.solve(&self.pairs[..ts.tracked], true, seq);
        self.want_key = ts.lost || ts.tracked < self.tracking.min_tracks || self.tracking.degraded(&outcome);
        Ok(ChainResult { outcome, matches: MatchStats { raw: ts.attempted, screened: ts.tracked }, features: 0, kind: FRAME_KIND_TRACKED, track: ts })
    }

    /// Measure one distorted gray image (as the camera delivers it).
    pub fn measure(&mut self, distorted: &[u8], seed: u64) -> Result<ChainResult> {
        self.undistorter.apply(distorted, &mut self.rect)?;
        let n = self.orb.extract(&self.rect, self.cam.width, self.cam.height, &mut self.kps, &mut self.desc)?;
        let stats = self.matcher.match_frame(&self.reference, &self.kps[..n], &self.desc[..n], &mut self.pairs);
        self.pairs_len = stats.screened;
        let outcome = self.solver.solve(&self.pairs[..stats.screened], false, seed);
        Ok(ChainResult { outcome, matches: stats, features: n, kind: crate::measurement::FRAME_KIND_KEYFRAME, track: TrackStats::default() })
    }

    /// The screened pairs of the last `measure`.
    pub fn last_pairs(&self) -> &[Correspondence] {
        &self.pairs[..self.pairs_len]
    }

    pub fn rectified(&self) -> &[u8] {
        &self.rect
    }
}
