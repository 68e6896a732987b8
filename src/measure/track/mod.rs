//! The track stage: between keyframes, the pose is measured from pyramidal
//! Lucas–Kanade tracks instead of ORB + matching.
//!
//! Every track is tied to a reference feature's 3D point on the platform, so
//! the pose stage gets 2D–3D pairs exactly as from the matcher. Two ways to
//! find the points in the new frame (`[tracking] mode`):
//!
//! - `reference` (default, drift-free): the template is the *reference*
//!   image. With `prewarp`, the reference is warped into the frame by the
//!   predicted pose (the last pose: a plane homography), its gain and offset
//!   fitted to the frame, and LK refines each point from where the prediction
//!   puts it. The template never changes, so no error accumulates.
//! - `frame` (classic KLT, a baseline): the template is the previous frame,
//!   and each point starts where it was last found. Errors add up from frame
//!   to frame until the next keyframe re-seeds the tracks.
//!
//! With `warp_templates` each track's template is a tile of the reference
//! warped by the predicted motion, and the full-resolution passes run
//! tiltcam's own LK over those tiles (`crate::measure::lk`: their windows prepared
//! once per warp); with `rectify_windows` too, each track reads only its
//! own rectified box of the sensor frame. OpenCV's pyramidal LK is the
//! retry for motions beyond a window's reach.
//!
//! Both modes check each track forward–backward (or, with
//! `warp_templates`, by the relative patch error). The point set is seeded by every
//! valid keyframe (its refined pose and its LM inliers, spread over a grid,
//! at most `max_tracks`). The keyframe policy (when the next frame must be a
//! keyframe) is in [`TrackingConfig`]; the capture stage applies it.
//!
//! Where each part is:
//! - `config.rs`: `[tracking]` and the keyframe policy;
//! - `follower.rs`: what the track stage holds, the refiner or the tracker by `method`;
//! - `tracker.rs`: the `Tracker` (method = "tracks"), its state and buffers;
//! - `seed.rs`: which points a keyframe seeds, and where;
//! - `track_frame.rs`: one tracked frame, from the prediction to the 2D–3D pairs;
//! - `gain.rs`: the frame's gain and offset against the reference;
//! - `templates.rs`: `warp_templates`' tiles and `rectify_windows`' per-track boxes;
//! - `lk_passes.rs`: the LK passes (OpenCV's pyramidal LK, our LK over the tiles);
//! - `point_buf.rs`: the per-point buffers LK writes in place;
//! - `refusal.rs`: the tracks a frame refused and why (for the web page's overlay).

mod config;
mod follower;
mod gain;
mod lk_passes;
mod point_buf;
mod refusal;
mod seed;
mod templates;
mod track_frame;
mod tracker;

pub use config::{SeedPoints, TrackMethod, TrackMode, TrackingConfig};
pub use follower::{tracked_pose_config, tracked_refine_config, Follower, RefineFollower};
pub use refusal::{PointReason, Refusals, REFUSED_POINTS};
pub use track_frame::TrackStats;
pub use tracker::Tracker;

#[cfg(test)]
mod tests;
