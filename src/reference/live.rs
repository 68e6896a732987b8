//! Teaching the level reference from the running appliance: "the platform is
//! level now" (PLC command 1, or `tiltcam ctl re-reference`).
//!
//! The platform is a rigid body, and the reference's 3D points are in its own
//! frame. So the platform as the camera sees it *now* can become the new
//! level reference without a chessboard: the plane pose of the new level is
//! the pose measured on a keyframe, and that keyframe's own ORB features,
//! back-projected through that pose, are the new reference features — in the
//! same platform frame as before, so the old and new references agree about
//! every point and only the level (the rotation tilt is measured from)
//! changes.
//!
//! The pipeline helps with one one-shot hook, idle unless a snapshot is
//! asked for: the pose stage, which reads each keyframe's image from shared
//! memory (rectified, or as the sensor delivered it with `[orb]
//! sensor_frames`: then the teach step rectifies it, off the stage threads),
//! copies the next keyframe's image and its measured pose
//! into a buffer sized at start. Everything else (ORB on the image, the new
//! keyframe, the stages' new state) is built on the caller's thread, never on
//! a stage's.

use crate::geometry::Se3;
use crossbeam::atomic::AtomicCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// The snapshot of one keyframe: its rectified image and its measured pose.
#[derive(Default)]
pub struct Snapshot {
    /// Set by the requester; the pose stage takes the next keyframe.
    wanted: AtomicBool,
    /// Set by the pose stage once `image` and `pose` hold the keyframe.
    ready: AtomicBool,
    image: Mutex<Vec<u8>>,
    pose: AtomicCell<Option<SnapshotPose>>,
}

#[derive(Debug, Clone, Copy)]
pub struct SnapshotPose {
    pub seq: u64,
    /// The measured pose; None when the keyframe was not measured validly.
    pub pose: Option<Se3>,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
}

impl Snapshot {
    /// Size the image buffer once, at pipeline start, so that the stage's
    /// copy never allocates.
    pub fn reserve(&self, len: usize) {
        let mut img = self.image.lock().unwrap_or_else(|e| e.into_inner());
        img.clear();
        img.reserve_exact(len);
    }

    /// Ask for the next keyframe's image and pose.
    pub fn request(&self) {
        self.ready.store(false, Ordering::Release);
        self.pose.store(None);
        self.wanted.store(true, Ordering::Release);
    }

    /// Give up a request (the requester timed out).
    pub fn cancel(&self) {
        self.wanted.store(false, Ordering::Release);
    }

    /// Pose stage, per keyframe: is a snapshot wanted? (One atomic load.)
    pub fn wanted(&self) -> bool {
        self.wanted.load(Ordering::Acquire)
    }

    /// Pose stage: keyframe `seq`, its rectified image (None: not at hand)
    /// and its pose (None: not measured validly). The copy goes into the
    /// buffer sized at start; never blocks (if the requester holds the
    /// buffer, the next keyframe is taken).
    pub fn offer(&self, seq: u64, image: Option<&[u8]>, pose: Option<Se3>, tilt: (f64, f64)) {
        if !self.wanted() {
            return;
        }
        let Ok(mut buf) = self.image.try_lock() else { return };
        let pose = match image {
            Some(img) if buf.capacity() >= img.len() => {
                buf.clear();
                buf.extend_from_slice(img);
                pose
            }
            _ => None, // no image to teach from (or not reserved for its size: never allocate here)
        };
        drop(buf);
        self.pose.store(Some(SnapshotPose { seq, pose, tilt_x_deg: tilt.0, tilt_y_deg: tilt.1 }));
        self.wanted.store(false, Ordering::Release);
        self.ready.store(true, Ordering::Release);
    }

    /// The snapshot once the pose stage has offered it: the image copied out
    /// (on the requester's thread) and the pose.
    pub fn take(&self) -> Option<(Vec<u8>, SnapshotPose)> {
        if !self.ready.load(Ordering::Acquire) {
            return None;
        }
        let pose = self.pose.load()?;
        let img = self.image.lock().unwrap_or_else(|e| e.into_inner()).clone();
        Some((img, pose))
    }
}
