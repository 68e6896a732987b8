//! Swapping the reference of the running pipeline (re-reference), from any
//! non-real-time thread: every stage's state for the new reference is built
//! on the caller's thread and offered; the stages take it up with the first
//! frame of the new epoch, without stopping.

use crate::camera::CameraModel;
use crate::measure::chain::VisionConfig;
use crate::measure::keyframe;
use crate::reference::ReferenceKeyframe;
use crate::stages::{PoseReference, ReferenceHandoffs, Shared};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

/// The running pipeline's reference, and the way to swap it.
pub struct ReferenceControl {
    shared: Arc<Shared>,
    handoffs: Arc<ReferenceHandoffs>,
    /// What a new reference's stage state is built from.
    camera: CameraModel,
    vision: VisionConfig,
    /// The reference new frames are measured against (the newest installed).
    current: Mutex<Arc<ReferenceKeyframe>>,
    /// One swap at a time.
    swapping: Mutex<()>,
}

/// Why `ReferenceControl::install` did not install.
#[derive(Debug, thiserror::Error)]
pub enum InstallError {
    #[error("a re-reference is still being taken up by the stages: try again in a moment")]
    Busy,
    #[error("the new reference is for {got_w}x{got_h} images, the camera delivers {want_w}x{want_h}")]
    WrongSize { got_w: u32, got_h: u32, want_w: u32, want_h: u32 },
    #[error("building the stages' state for the new reference: {}", crate::rt::error_chain::chain(.0))]
    Build(crate::measure::MeasureError),
}

impl ReferenceControl {
    /// `current`: the reference the stages were built with.
    pub(super) fn new(
        shared: Arc<Shared>,
        handoffs: Arc<ReferenceHandoffs>,
        camera: CameraModel,
        vision: VisionConfig,
        current: Arc<ReferenceKeyframe>,
    ) -> Self {
        ReferenceControl { shared, handoffs, camera, vision, current: Mutex::new(current), swapping: Mutex::new(()) }
    }

    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    pub fn vision(&self) -> &VisionConfig {
        &self.vision
    }

    /// The reference new frames are measured against.
    pub fn current(&self) -> Arc<ReferenceKeyframe> {
        self.current.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Swap the reference without stopping: build every stage's state for
    /// `new` here (on the caller's thread: it allocates and takes a few ms),
    /// offer it, then publish the next epoch. Frames captured from then on
    /// are measured against `new`, each stage changing over with the epoch's
    /// first frame (a keyframe); frames already in flight finish against the
    /// old one. Returns the new epoch; `Shared::measured_epoch` reaching it
    /// says a valid measurement against `new` is out.
    pub fn install(&self, new: Arc<ReferenceKeyframe>) -> Result<u32, InstallError> {
        let _one_at_a_time = self.swapping.try_lock().map_err(|_| InstallError::Busy)?;
        self.handoffs.collect();
        if self.handoffs.pending() {
            return Err(InstallError::Busy);
        }
        if (new.width, new.height) != (self.camera.width, self.camera.height) {
            return Err(InstallError::WrongSize {
                got_w: new.width,
                got_h: new.height,
                want_w: self.camera.width,
                want_h: self.camera.height,
            });
        }
        let new = keyframe::reference_for_keyframes(&self.vision, &self.camera, new).map_err(InstallError::Build)?;
        let matcher = keyframe::matcher(&self.vision, &new);
        let bounds = matcher.search_bounds();
        let keyframes =
            keyframe::KeyframeMeasurer::new(&new, &self.camera, &self.vision).map_err(InstallError::Build)?;
        // Without tracking the track stage gets no frames and would never take its part.
        let tracker = match self.vision.tracking.enabled {
            true => Some(
                crate::measure::track::Follower::new(&self.vision.tracking, &self.vision.refine, &new, &self.camera)
                    .map_err(InstallError::Build)?,
            ),
            false => None,
        };
        let epoch = self.shared.control.reference_epoch.load(Ordering::Acquire) + 1;
        // The slots are empty (checked above, and only this thread offers).
        let offered = self.handoffs.pose.offer(epoch, PoseReference { level: new.plane.r_ref, keyframes }).is_ok()
            && self.handoffs.orb_bounds.offer(epoch, bounds).is_ok()
            && tracker.is_none_or(|t| self.handoffs.tracker.offer(epoch, t).is_ok())
            && self.handoffs.matcher.offer(epoch, (new.clone(), matcher)).is_ok();
        if !offered {
            self.handoffs.withdraw();
            return Err(InstallError::Busy);
        }
        *self.current.lock().unwrap_or_else(|e| e.into_inner()) = new;
        self.shared.control.reference_epoch.store(epoch, Ordering::Release);
        Ok(epoch)
    }

    /// Free the state the stages handed back after a swap.
    pub fn collect_retired(&self) {
        self.handoffs.collect();
    }
}
