//! `[tracking]` of rt-config: how the track stage measures the frames between
//! keyframes (`method`, `mode`, the LK settings and the checks on its tracks)
//! and the keyframe policy the capture stage applies (`TrackingConfig::degraded`,
//! `max_interval_frames`). Checked once at start-up.

use crate::measure::pose::PoseOutcome;
use crate::messages::MAX_CORRESPONDENCES;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackMode {
    /// LK from the reference image (drift-free).
    Reference,
    /// LK from the previous frame (accumulates error until the next keyframe).
    Frame,
}

/// Which platform points the tracks follow (`[tracking] seed_points`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SeedPoints {
    /// The tracker's own grid of good-to-track reference points
    /// (minimum-eigenvalue corners, one per cell over the platform, clear of
    /// its edges: `GRID_*`), picked once per reference; each keyframe's pose
    /// places them, and `max_tracks` of them are spread over the image. As
    /// many tracks as asked for, whatever the keyframe refined: a periodic
    /// keyframe near a prior refines only `[refine] prior_points`.
    Grid,
    /// The keyframe's pairs that its LM kept (refined ones when refined),
    /// at most `max_tracks`, spread over an 8x6 grid.
    KeyframeInliers,
}

/// How the track stage measures a tracked frame (`[tracking] method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackMethod {
    /// The keyframe refiner from the last pose: its grid of good-to-track
    /// points on the reference, the reference warped by the last pose tile by
    /// tile, gain and offset per point, LK at full resolution, the
    /// photometric check; the pose stage's LM with the refinement's tight
    /// kernel. Nothing to seed: every frame is measured against the reference.
    Refine,
    /// LK of up to `max_tracks` platform points (`seed_points`, `window_px`,
    /// `pyramid_levels`, …), placed by each keyframe.
    Tracks,
}

/// `[tracking]` of rt-config: the track stage and the keyframe policy.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingConfig {
    /// false: every frame is a keyframe (ORB + matching on every frame).
    pub enabled: bool,
    pub method: TrackMethod,
    /// method = "refine": the refiner's grid points per tracked frame (the
    /// keyframe's `[refine] points` are for the keyframe's accuracy; a
    /// tracked frame starts from a pose within a fraction of a pixel).
    pub refine_points: usize,
    pub mode: TrackMode,
    /// reference mode: warp the reference into the frame by the predicted pose first.
    pub prewarp: bool,
    /// Track in the sensor image as delivered (lens distortion in it, against
    /// the raw reference image) and undistort only the tracked points: the
    /// tracked frames skip the undistort remap. Not with `prewarp`.
    pub sensor_frames: bool,
    /// With sensor_frames (method = "tracks"): rectify only the boxes LK
    /// reads around the predictions (`undistort::WindowRectifier`, the whole
    /// frame for a pyramid retry) and track in rectified geometry against
    /// the rectified reference, as keyframes are measured (the sensor
    /// geometry leaves the lens distortion in LK's windows, which biases the tilt).
    pub rectify_windows: bool,
    /// A keyframe at least every this many frames.
    pub max_interval_frames: u32,
    /// Fewer good tracks (or pose inliers on a tracked frame) than this: the next frame is a keyframe.
    pub min_tracks: usize,
    /// Share of the 4x4 image grid holding inliers below this on a tracked frame: next frame keyframe.
    pub min_spread: f64,
    /// Reprojection RMS (px) above this on a tracked frame: next frame keyframe.
    pub max_rms_px: f64,
    /// Most points tracked (`seed_points`: the tracker's grid, or the keyframe's inliers).
    pub max_tracks: usize,
    pub seed_points: SeedPoints,
    /// LK window, pixels.
    pub window_px: i32,
    /// Reference mode without prewarp: each track's template is the
    /// reference around its point warped by the local affine map of the
    /// predicted motion (reference → frame, lens distortion included), one
    /// small tile per track in a frame-sized mosaic. LK's translation-only
    /// model then has no tilt-induced shear or scale left to absorb. Full
    /// resolution passes only (the pyramid retry reads the plain reference
    /// and is polished at full resolution from there).
    pub warp_templates: bool,
    /// LK pyramid levels above full resolution (0 = full resolution only):
    /// the reach for large motions (a step, a jolt).
    pub pyramid_levels: i32,
    /// Levels of the first LK attempt against the reference (0: full
    /// resolution only). Each level costs about as much as full resolution;
    /// the prediction from the last pose is usually close enough without them.
    pub first_levels: i32,
    /// When fewer than this share of the tried points pass the
    /// forward–backward check at `first_levels`, the frame is tracked again
    /// with `pyramid_levels`.
    pub retry_share: f64,
    pub max_iterations: i32,
    pub epsilon_px: f64,
    /// Track every point back too (forward–backward check). Off: the
    /// patch error (`max_patch_error`) and the pose stage's robust LM alone
    /// screen the tracks, as on the refiner's tracked frames; half the LK cost.
    pub fb_check: bool,
    /// Forward–backward disagreement above this (px): the track is dropped.
    pub fb_max_px: f32,
    /// Mean absolute patch difference (gray levels, after the gain fit) above this: dropped.
    pub max_patch_error: f32,
    /// A track whose patch difference exceeds this many times the frame's
    /// median over its good tracks is dropped (as `[refine]
    /// patch_error_factor`: a window an occluder or glare covers in part
    /// converges, but biased); 0 = off.
    pub patch_error_factor: f32,
    /// The frame's gain against the reference outside this range: the view is not the platform (lost).
    pub min_gain: f64,
    pub max_gain: f64,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        TrackingConfig {
            enabled: true,
            method: TrackMethod::Tracks,
            refine_points: 120,
            mode: TrackMode::Reference,
            prewarp: false,
            sensor_frames: true,
            rectify_windows: true,
            max_interval_frames: 45,
            min_tracks: 40,
            min_spread: 0.5,
            max_rms_px: 1.0,
            max_tracks: 250,
            seed_points: SeedPoints::Grid,
            window_px: 13,
            warp_templates: true,
            pyramid_levels: 2,
            first_levels: 0,
            retry_share: 0.5,
            max_iterations: 20,
            epsilon_px: 0.01,
            fb_check: false,
            fb_max_px: 0.5,
            max_patch_error: 16.0,
            patch_error_factor: 2.0,
            min_gain: 0.5,
            max_gain: 2.0,
        }
    }
}

impl TrackingConfig {
    /// A lab setting to compare the defaults with: OpenCV's LK of the
    /// keyframe's inliers on plain (unwarped) templates in the sensor image,
    /// tracked forward and back, the pyramid retry decided by the
    /// forward–backward check.
    pub fn plain_lk() -> Self {
        TrackingConfig {
            seed_points: SeedPoints::KeyframeInliers,
            max_tracks: 120,
            window_px: 8,
            warp_templates: false,
            rectify_windows: false,
            fb_check: true,
            patch_error_factor: 0.0,
            ..TrackingConfig::default()
        }
    }

    /// After a tracked frame's pose: are the tracks too few, too clustered or
    /// too inaccurate to go on (so the next frame must be a keyframe)?
    pub fn degraded(&self, o: &PoseOutcome) -> bool {
        !o.valid || o.inliers < self.min_tracks || o.spread < self.min_spread || o.rms_px > self.max_rms_px
    }

    pub fn check(&self) -> std::result::Result<(), String> {
        if self.min_tracks < 4 {
            return Err(format!("tracking.min_tracks = {}: use at least 4 (a pose needs 4 points)", self.min_tracks));
        }
        if self.max_interval_frames == 0 {
            return Err("tracking.max_interval_frames must be at least 1".into());
        }
        // Even sizes work too (LK centres the window between pixels); 8 and 16 fill OpenCV's 8-pixel SIMD rows exactly.
        if !(5..=31).contains(&self.window_px) {
            return Err(format!("tracking.window_px = {}: use 5..=31", self.window_px));
        }
        if !(0..=5).contains(&self.pyramid_levels) {
            return Err(format!("tracking.pyramid_levels = {}: use 0..=5", self.pyramid_levels));
        }
        if self.method == TrackMethod::Refine && !(8..=MAX_CORRESPONDENCES).contains(&self.refine_points) {
            return Err(format!("tracking.refine_points = {}: use 8..={MAX_CORRESPONDENCES}", self.refine_points));
        }
        if !(0..=self.pyramid_levels).contains(&self.first_levels) {
            return Err(format!(
                "tracking.first_levels = {}: use 0..=pyramid_levels ({})",
                self.first_levels, self.pyramid_levels
            ));
        }
        if !(0.0..=1.0).contains(&self.retry_share) {
            return Err(format!("tracking.retry_share = {}: use a share between 0 and 1", self.retry_share));
        }
        if self.warp_templates && self.fb_check {
            return Err("tracking: warp_templates = true tracks the tiles forward only (the relative patch check, patch_error_factor, screens them): set fb_check = false".into());
        }
        if self.sensor_frames && self.prewarp {
            return Err(
                "tracking: prewarp works on rectified frames: set sensor_frames = false with prewarp = true".into()
            );
        }
        if self.max_tracks < 8 || self.max_tracks > MAX_CORRESPONDENCES {
            return Err(format!("tracking.max_tracks = {}: use 8..={MAX_CORRESPONDENCES}", self.max_tracks));
        }
        Ok(())
    }
}
