//! What the keyframe stages and the tracker hand on: ORB features, and the
//! screened 2D–3D pairs the pose is solved from. Plain `#[repr(C)]` data of
//! fixed capacity, sent through shared memory as it is: arrays with a
//! count rather than `heapless::Vec`, because iceoryx2 sends only
//! `#[repr(C)]` types that are `ZeroCopySend`, which heapless's are not.

use super::frame::FrameHeader;
use bytemuck::Zeroable;
use iceoryx2::prelude::ZeroCopySend;

/// Most ORB features one frame carries.
pub const MAX_FEATURES: usize = 1024;
/// Most screened 2D–3D pairs that reach the pose stage.
pub const MAX_CORRESPONDENCES: usize = 512;

/// One ORB keypoint in the undistorted image.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, Zeroable)]
#[repr(C)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub response: f32,
    pub octave: i32,
}

/// orb → match: keypoints and their 256-bit descriptors.
#[derive(Debug, ZeroCopySend, Zeroable)]
#[repr(C)]
pub struct Features {
    pub hdr: FrameHeader,
    pub count: u32,
    pub _pad: u32,
    pub keypoints: [Keypoint; MAX_FEATURES],
    pub descriptors: [[u8; 32]; MAX_FEATURES],
}

/// One 2D–3D pair. u,v: pixel in the UNDISTORTED image (pinhole, camera matrix = Intrinsics);
/// x,y,z: the reference feature's point in the platform frame, metres (z = 0 on the platform plane).
/// `score` is the producer's quality figure (match distance, LK error…); the
/// solvers here do not read it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend, Zeroable)]
pub struct Correspondence {
    pub u: f32,
    pub v: f32,
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub score: f32,
}

/// match → pose: the screened 2D–3D pairs.
#[derive(Debug, ZeroCopySend, Zeroable)]
#[repr(C)]
pub struct MatchSet {
    pub hdr: FrameHeader,
    /// Pairs in `pairs` (after screening).
    pub count: u32,
    /// Matches that passed brute force + ratio test, before NMS screening.
    pub raw_matches: u32,
    pub features: u32,
    pub _pad: u32,
    pub pairs: [Correspondence; MAX_CORRESPONDENCES],
}

/// pose → track: after every valid measurement, its pose (the track stage's
/// prediction for the next frame); after a valid keyframe also its LM inliers
/// at their refined positions with their 3D points (the new tracks).
#[derive(Debug, ZeroCopySend, Zeroable)]
#[repr(C)]
pub struct Seed {
    pub seq: u64,
    /// FRAME_KIND_* of the measured frame.
    pub kind: u8,
    pub _pad: [u8; 3],
    /// Pairs in `pairs` (0: the pose only, keep the tracks).
    pub count: u32,
    /// The reference epoch of the measured frame (its 3D points and pose belong to it).
    pub ref_epoch: u32,
    pub _pad2: u32,
    /// Platform → camera: rotation (row-major) and translation.
    pub rot: [f64; 9],
    pub t: [f64; 3],
    pub pairs: [Correspondence; MAX_CORRESPONDENCES],
}
