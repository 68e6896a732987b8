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
//! The pipeline helps with two one-shot hooks, both idle unless a snapshot is
//! asked for: the undistort stage copies the next keyframe's rectified image
//! into a buffer sized at start, and the pose stage writes that keyframe's
//! measured pose next to it. Everything else (ORB on the image, the new
//! keyframe, the stages' new state) is built on the caller's thread, never on
//! a stage's.

use crate::geometry::Se3;
use crossbeam::atomic::AtomicCell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

/// The snapshot of one keyframe: its rectified image and its measured pose.
#[derive(Default)]
pub struct Snapshot {
    /// Set by the requester; the undistort stage takes the next keyframe.
    wanted: AtomicBool,
    /// Seq of the keyframe whose image is in `image` (0: none yet).
    image_seq: AtomicU64,
    image: Mutex<Vec<u8>>,
    /// The pose stage's verdict on that keyframe: its seq, valid, and the pose.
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
        self.image_seq.store(0, Ordering::Release);
        self.pose.store(None);
        self.wanted.store(true, Ordering::Release);
    }

    /// Give up a request (the requester timed out).
    pub fn cancel(&self) {
        self.wanted.store(false, Ordering::Release);
    }

    /// Undistort stage, per keyframe: one atomic load unless a snapshot is
    /// wanted; then the copy into the buffer sized at start. Never blocks:
    /// if the requester holds the buffer, the next keyframe is taken.
    pub fn offer_image(&self, seq: u64, rectified: &[u8]) {
        if !self.wanted.load(Ordering::Acquire) {
            return;
        }
        let Ok(mut img) = self.image.try_lock() else { return };
        if img.capacity() < rectified.len() {
            return; // not reserved for this size: never allocate here
        }
        img.clear();
        img.extend_from_slice(rectified);
        drop(img);
        self.image_seq.store(seq, Ordering::Release);
        self.wanted.store(false, Ordering::Release);
    }

    /// Pose stage, per keyframe: one atomic load, and the pose when this is
    /// the snapshot's keyframe.
    pub fn offer_pose(&self, seq: u64, pose: Option<Se3>, tilt: (f64, f64)) {
        let s = self.image_seq.load(Ordering::Acquire);
        if s == 0 || s != seq {
            return;
        }
        self.pose.store(Some(SnapshotPose { seq, pose, tilt_x_deg: tilt.0, tilt_y_deg: tilt.1 }));
    }

    /// The snapshot, once both halves are in: the image copied out (on the
    /// requester's thread) and the pose.
    pub fn take(&self) -> Option<(Vec<u8>, SnapshotPose)> {
        let seq = self.image_seq.load(Ordering::Acquire);
        let pose = self.pose.load()?;
        if seq == 0 || pose.seq != seq {
            return None;
        }
        let img = self.image.lock().unwrap_or_else(|e| e.into_inner()).clone();
        Some((img, pose))
    }
}
