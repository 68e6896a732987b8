//! The measurement chain run single-threaded on one image: what `tiltcam
//! eval`, the reference builder and the tests use. The same structs the stage
//! threads use, so both paths measure the same way.

use super::matcher::{MatchConfig, MatchStats, Matcher};
use super::messages::{Keypoint, MAX_CORRESPONDENCES, MAX_FEATURES};
use super::orb::{OrbConfig, OrbExtractor};
use super::pose::{PoseConfig, PoseOutcome, PoseSolver};
use super::undistort::Undistorter;
use crate::camera::CameraModel;
use crate::geometry::pnp::Correspondence;
use crate::reference::{PlanePose, ReferenceKeyframe};
use anyhow::Result;
use serde::Deserialize;
use std::sync::Arc;

/// The vision settings of rt-config: `[orb]`, `[matching]`, `[pose]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {
    pub orb: OrbConfig,
    pub matching: MatchConfig,
    pub pose: PoseConfig,
}

pub struct ChainResult {
    pub outcome: PoseOutcome,
    pub matches: MatchStats,
    pub features: usize,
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
        })
    }

    /// Measure one distorted gray image (as the camera delivers it).
    pub fn measure(&mut self, distorted: &[u8], seed: u64) -> Result<ChainResult> {
        self.undistorter.apply(distorted, &mut self.rect)?;
        let n = self.orb.extract(&self.rect, self.cam.width, self.cam.height, &mut self.kps, &mut self.desc)?;
        let stats = self.matcher.match_frame(&self.reference, &self.kps[..n], &self.desc[..n], &mut self.pairs);
        self.pairs_len = stats.screened;
        let outcome = self.solver.solve(&self.pairs[..stats.screened], false, seed);
        Ok(ChainResult { outcome, matches: stats, features: n })
    }

    /// The screened pairs of the last `measure`.
    pub fn last_pairs(&self) -> &[Correspondence] {
        &self.pairs[..self.pairs_len]
    }

    pub fn rectified(&self) -> &[u8] {
        &self.rect
    }
}
