//! What the track stage holds: a `Follower` measures each tracked frame from
//! the predicted pose, with the keyframe refiner (`method = "refine"`) or
//! the `Tracker` (`"tracks"`); and the `[refine]` and `[pose]` settings a
//! tracked frame is measured and solved with.

use super::{TrackMethod, TrackStats, Tracker, TrackingConfig};
use crate::camera::CameraModel;
use crate::geometry::Se3;
use crate::measure::error::Result;
use crate::measure::pose::PoseConfig;
use crate::messages::Correspondence;
use crate::reference::ReferenceKeyframe;

/// What measures the track stage's frames, by `[tracking] method`; built
/// from a reference (again on re-reference, off the stage's thread).
pub enum Follower {
    Refine(Box<RefineFollower>),
    Tracks(Box<Tracker>),
}

/// method = "refine": the refiner, and (with `sensor_frames`) the rectifier
/// of just the windows it reads, into a frame-sized buffer of its own.
pub struct RefineFollower {
    refiner: crate::measure::refine::KeyframeRefiner,
    /// The boxes rectified around each point's prediction: the LK window,
    /// its derivatives' border, and room to move.
    sensor: Option<crate::measure::undistort::WindowRectifier>,
}

/// Pixels beyond the LK window's half that a point's box covers: LK's
/// steps from the prediction (a tracked frame starts within a pixel or two)
/// and the bilinear sample's neighbour. Remapping only these boxes, not
/// the whole frame, is what makes a tracked frame cheap.
const BOX_MARGIN_PX: i32 = 4;

impl Follower {
    /// `refine`: the `[refine]` settings (its grid size replaced by `refine_points`).
    pub fn new(
        cfg: &TrackingConfig,
        refine: &crate::measure::refine::RefineConfig,
        reference: &ReferenceKeyframe,
        cam: &CameraModel,
    ) -> Result<Self> {
        Ok(match cfg.method {
            TrackMethod::Refine => {
                let rc = tracked_refine_config(cfg, refine);
                let sensor = match cfg.sensor_frames {
                    true => {
                        Some(crate::measure::undistort::WindowRectifier::new(cam, rc.window_px / 2 + BOX_MARGIN_PX)?)
                    }
                    false => None,
                };
                let refiner = crate::measure::refine::KeyframeRefiner::new(reference, cam, &rc)?;
                Follower::Refine(Box::new(RefineFollower { refiner, sensor }))
            }
            TrackMethod::Tracks => Follower::Tracks(Box::new(Tracker::new(cfg, reference, cam)?)),
        })
    }

    /// A keyframe's seed: its pairs, their LM inlier mask, its pose and (frame
    /// mode) its rectified image. Only the tracks method keeps the points.
    pub fn seed(&mut self, pairs: &[Correspondence], inliers: &[bool], pose: &Se3, image: Option<&[u8]>) -> Result<()> {
        match self {
            Follower::Tracks(t) => t.seed(pairs, inliers, pose, image),
            Follower::Refine(_) => Ok(()),
        }
    }

    /// Forget the keyframe's points (tracks method).
    pub fn reset(&mut self) {
        if let Follower::Tracks(t) = self {
            t.reset();
        }
    }

    /// The tracks the last frame refused, and why (the tracks method; the refiner keeps none).
    pub fn refused(&self) -> Option<&super::Refusals> {
        match self {
            Follower::Tracks(t) => Some(t.refused()),
            Follower::Refine(_) => None,
        }
    }

    /// Is there something to follow the platform with? (The refiner always has its grid.)
    pub fn is_seeded(&self) -> bool {
        match self {
            Follower::Refine(_) => true,
            Follower::Tracks(t) => t.is_seeded(),
        }
    }

    /// Measure `frame` from the predicted pose: 2D–3D pairs into `out`.
    pub fn follow(&mut self, frame: &[u8], pred: &Se3, out: &mut [Correspondence]) -> Result<TrackStats> {
        match self {
            Follower::Tracks(t) => t.track(frame, pred, out),
            Follower::Refine(f) => {
                let rect: &[u8] = match &mut f.sensor {
                    None => frame,
                    // Only the windows the refiner reads, around where the prediction puts its points.
                    Some(windows) => windows.around(frame, pred, f.refiner.reference_points().map(|(_, p)| p)),
                };
                let r = &mut f.refiner;
                let st = r.refine(rect, pred, out)?;
                let cfg = r.config();
                // Too little of the platform where the prediction puts it: lost (a keyframe must find it).
                let hidden =
                    st.tracked < cfg.min_points || (st.tracked as f64) < cfg.min_coverage * st.attempted as f64;
                Ok(TrackStats {
                    attempted: st.attempted,
                    tracked: if st.lost || hidden { 0 } else { st.tracked },
                    gain: st.gain,
                    offset: st.offset,
                    lost: st.lost || hidden,
                    retried: false,
                    boxes_moved: 0,
                })
            }
        }
    }
}

/// The refiner's settings for tracked frames: `[refine]` with `refine_points`
/// points and no backward check on its own (the pose stage's robust LM and
/// the photometric check stand in; "auto" needs an LM in the loop).
pub fn tracked_refine_config(
    cfg: &TrackingConfig,
    refine: &crate::measure::refine::RefineConfig,
) -> crate::measure::refine::RefineConfig {
    let mut r = refine.clone();
    r.points = cfg.refine_points;
    r.min_points = r.min_points.min(cfg.refine_points / 2).max(8);
    if r.fb_check == crate::measure::refine::FbCheck::Auto {
        r.fb_check = crate::measure::refine::FbCheck::Never;
    }
    r
}

/// The pose stage's `[pose]` for tracked frames: with method = "refine" the
/// pairs are LK-precise, so the refinement's tight Huber kernel and inlier
/// limit replace `[pose]`'s (sized for ORB's pixel-level noise).
pub fn tracked_pose_config(
    cfg: &TrackingConfig,
    refine: &crate::measure::refine::RefineConfig,
    pose: &PoseConfig,
) -> PoseConfig {
    match cfg.method {
        TrackMethod::Refine => PoseConfig {
            huber_px: refine.huber_px,
            inlier_px: refine.inlier_px,
            huber_sigmas: refine.huber_sigmas,
            ..pose.clone()
        },
        TrackMethod::Tracks => pose.clone(),
    }
}
