//! Sub-pixel correspondences on keyframes. ORB's keypoints are off by up to a
//! pixel, and a pixel of independent noise costs ~0.1° of tilt here, so ORB +
//! matching + RANSAC + LM only *seed* the pose; this step measures the
//! platform again with Lucas–Kanade, against the reference itself.
//!
//! Once, from the reference keyframe: a grid of good-to-track points on the
//! platform (per cell the strongest minimum-eigenvalue corner, kept away from
//! the platform's edges so no LK window sees the floor), each with its point
//! on the plane.
//!
//! Per keyframe, from the initial pose:
//! 1. warp the reference into the frame by the plane homography the pose
//!    induces, so template and frame differ by a sub-pixel shift only (LK's
//!    translation-only model then has no perspective left to absorb). Only
//!    the pixels LK reads are warped: one small tile per point, side by side
//!    in a frame-sized mosaic (LK wants both images of one size), a third of
//!    the cost of warping the whole reference;
//! 2. fit the frame's gain and offset to the reference (LK has no brightness
//!    model: an unfitted gain biases it more than ORB is off) — per point
//!    from its own window by default, which also follows glare and uneven
//!    light; optionally high-pass reference and frame first;
//! 3. LK from the warped reference into the frame at full resolution (the
//!    prior is within a pixel or two), and, always or when the caller's LM
//!    finds the tracks contaminated (`fb_check`), back again: a point whose
//!    backward track misses its start is dropped;
//! 4. drop the points whose patch, where LK ended, does not look like the
//!    reference's (`patch_error_factor` times the frame's median difference:
//!    a window an arm or a glare covers in part converges, but biased), and
//!    write every surviving point as a 2D–3D pair for the LM solver.
//!
//! `KeyframeRefinement::run` is the whole step for a stage to call: the
//! passes above, the share of the platform's points that survive (too few:
//! the platform is hidden, `RefineVerdict::platform_hidden`), and the LM on
//! the refined pairs.
//!
//! Every buffer is allocated at construction or on the first call (OpenCV
//! reuses a Mat whose size and type do not change), so a stage thread can own
//! one refiner and call it per keyframe without touching the heap.
//!
//! Where each part is:
//! - `config.rs`: `[refine]`, checked at start-up;
//! - `points.rs`: the grid of good-to-track points picked on the reference;
//! - `refiner.rs`: `KeyframeRefiner`, its points and buffers;
//! - `warp.rs`: step 1, the template tiles (and the row sampler the tracker shares);
//! - `photometry.rs`: step 2;
//! - `passes.rs`: steps 3 and 4, one keyframe's LK passes and the screening;
//! - `refinement.rs`: `KeyframeRefinement`, the refiner and the LM together.

mod config;
mod passes;
mod photometry;
mod points;
mod refinement;
mod refiner;
mod warp;

pub use config::{FbCheck, RefineConfig};
pub use refinement::{platform_coverage, KeyframeRefinement, RefineVerdict, RefinedKeyframe};
pub use refiner::{KeyframeRefiner, RefineStats};

pub(crate) use points::pick_points;
pub(crate) use warp::{plane_homography, sample_row_clamped, sample_row_fixed};
