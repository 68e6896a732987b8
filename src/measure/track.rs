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

use crate::camera::{CameraModel, Intrinsics};
use crate::geometry::Se3;
use crate::measure::lk_frame::{scharr_windows, view_rows, view_rows_mut, FullRes};
use crate::measure::pose::{PoseConfig, PoseOutcome};
use crate::messages::Correspondence;
use crate::messages::MAX_CORRESPONDENCES;
use crate::reference::ReferenceKeyframe;
use anyhow::{ensure, Context, Result};
use nalgebra::{Matrix3, Vector3};
use opencv::core::{self, DataType, Mat, Point2f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{imgproc, video};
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
    /// the rectified reference, as keyframes are measured. Measured on the
    /// demo profile, tracking in the sensor geometry keeps a tilt bias of
    /// ~0.005° that the rectified geometry does not have.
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
            rectify_windows: false,
            max_interval_frames: 30,
            min_tracks: 40,
            min_spread: 0.5,
            max_rms_px: 1.0,
            max_tracks: 120,
            seed_points: SeedPoints::KeyframeInliers,
            window_px: 8,
            warp_templates: false,
            pyramid_levels: 2,
            first_levels: 0,
            retry_share: 0.5,
            max_iterations: 20,
            epsilon_px: 0.01,
            fb_check: true,
            fb_max_px: 0.5,
            max_patch_error: 16.0,
            patch_error_factor: 0.0,
            min_gain: 0.5,
            max_gain: 2.0,
        }
    }
}

impl TrackingConfig {
    /// After a tracked frame's pose: are the tracks too few, too clustered or
    /// too inaccurate to go on (so the next frame must be a keyframe)?
    pub fn degraded(&self, o: &PoseOutcome) -> bool {
        !o.valid || o.inliers < self.min_tracks || o.spread < self.min_spread || o.rms_px > self.max_rms_px
    }

    pub fn check(&self) -> std::result::Result<(), String> {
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

/// What one `track` call found.
#[derive(Debug, Clone, Copy, Default)]
pub struct TrackStats {
    /// Points tried (seeded and predicted inside the image).
    pub attempted: usize,
    /// Good tracks written out.
    pub tracked: usize,
    /// The frame's photometry against the reference (reference mode).
    pub gain: f64,
    pub offset: f64,
    /// The view does not look like the platform (flat, or an implausible
    /// gain): nothing was tracked.
    pub lost: bool,
    /// Full resolution alone did not hold the tracks: tracked again with the whole pyramid.
    pub retried: bool,
    /// Tracks whose LK window left its rectified box and had the box moved (per-track boxes).
    pub boxes_moved: usize,
}

/// Grid for spreading the seeded points.
const SEED_GRID: (usize, usize) = (8, 6);

/// Per-point values that OpenCV reads and writes in place: a buffer
/// allocated once (`MAX_CORRESPONDENCES` elements) with an n×1 `Mat` header
/// over its first `len` elements. LK gets the header, the tracker reads and
/// writes the slice: no per-point FFI call, and no new header per frame (the
/// header is rebuilt only when the number of points changes, at a seed).
struct PointBuf<T: DataType + Default> {
    /// From `Box::into_raw`; every access goes through this pointer.
    ptr: *mut T,
    cap: usize,
    len: usize,
    /// `len`×1 over `ptr` (an empty Mat when `len` is 0).
    mat: Mat,
}

// SAFETY: the buffer is owned by this struct alone (OpenCV only sees it
// during calls made through `&self.mat` / `&mut self.mat`).
unsafe impl<T: DataType + Default + Send> Send for PointBuf<T> {}

impl<T: DataType + Default> PointBuf<T> {
    fn new(cap: usize) -> Self {
        let b: Box<[T]> = vec![T::default(); cap].into_boxed_slice();
        PointBuf { ptr: Box::into_raw(b).cast::<T>(), cap, len: 0, mat: Mat::default() }
    }

    /// Use the first `n` elements (rebuilds the header if `n` changed).
    fn set_len(&mut self, n: usize) -> Result<()> {
        ensure!(n <= self.cap, "{n} points do not fit a buffer of {}", self.cap);
        if n == self.len {
            return Ok(());
        }
        self.mat = if n == 0 {
            Mat::default()
        } else {
            // SAFETY: `ptr` holds `cap` >= n elements for the life of self; the header does not own them.
            unsafe {
                Mat::new_rows_cols_with_data_unsafe(
                    n as i32,
                    1,
                    T::opencv_type(),
                    self.ptr.cast(),
                    core::Mat_AUTO_STEP,
                )?
            }
        };
        self.len = n;
        Ok(())
    }

    fn as_slice(&self) -> &[T] {
        // SAFETY: `len` <= `cap` initialised elements; no OpenCV call runs while the slice lives (borrowck: it borrows self).
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }

    fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as above, exclusively.
        unsafe { std::slice::from_raw_parts_mut(self.ptr, self.len) }
    }

    /// An output LK wrote: fail loudly if OpenCV reallocated it instead of
    /// writing in place (then the buffer would not hold the results).
    fn ensure_in_place(&self, what: &str) -> Result<()> {
        ensure!(
            self.len == 0 || self.mat.data() == self.ptr.cast::<u8>().cast_const(),
            "track: LK reallocated its {what} output instead of writing in place"
        );
        Ok(())
    }
}

impl<T: DataType + Default> Drop for PointBuf<T> {
    fn drop(&mut self) {
        self.mat = Mat::default();
        // SAFETY: `ptr`/`cap` come from `Box::into_raw` of a boxed slice of `cap` elements.
        unsafe { drop(Box::from_raw(std::ptr::slice_from_raw_parts_mut(self.ptr, self.cap))) };
    }
}

/// The tracker: all buffers allocated once (OpenCV reuses a Mat whose size
/// and type do not change), so a tracked frame allocates nothing on our side
/// and little inside OpenCV (tests/opencv_alloc.rs counts it).
pub struct Tracker {
    cfg: TrackingConfig,
    k: Intrinsics,
    cam: CameraModel,
    /// Points are tracked in the sensor geometry (sensor_frames without rectify_windows).
    sensor_geometry: bool,
    /// rectify_windows: the boxes LK reads of each sensor frame, rectified.
    rectifier: Option<crate::measure::undistort::WindowRectifier>,
    ref_pose: Se3,
    k_mat: Matrix3<f64>,
    /// Reference image pixel → level plane (the inverse plane homography).
    h_ref_inv: Matrix3<f64>,
    width: i32,
    height: i32,
    reference: Mat,
    /// Pyramid of the reference itself, with derivatives (reference mode without prewarp).
    ref_pyr: Vector<Mat>,
    warped: Mat,
    adjusted: Mat,
    warp_m: Mat,
    /// prewarp: the warped, adjusted reference's pyramid (with derivatives).
    tmpl_pyr: Vector<Mat>,
    /// The frame's pyramid with derivatives, when more than full resolution is tracked.
    frame_pyr: Vector<Mat>,
    /// frame mode: the previous frame's pyramid (with derivatives).
    prev_pyr: Vector<Mat>,
    /// The frame at full resolution (the first LK attempt reads only this).
    full: FullRes,
    /// warp_templates: the tile a track's template is warped into
    /// (`tile`×`tile` px, row-major; scratch, only its window is kept) and
    /// every track's window values, gradients and normal matrix for our LK
    /// (`lk::TemplateWindows`).
    tile_buf: Vec<u8>,
    tile: i32,
    windows: crate::measure::lk::TemplateWindows,
    /// warp_templates with rectify_windows: each track's own box of the
    /// rectified frame (`box_side`² px at `boxes[j·box_stride..]`, row-major)
    /// and the box's top-left pixel in the frame. All our LK reads.
    boxes: Vec<u8>,
    box_side: usize,
    box_stride: usize,
    box_at: Vec<[usize; 2]>,
    /// Per track: d(reference pixel)/d(platform x, y) (fixed per seed), and
    /// this frame's frame → reference affine (2x2, row-major).
    ref_jac: Vec<[f64; 4]>,
    affine: Vec<[f32; 4]>,
    /// The affine each tile was last warped with (NaN: not warped for this seed).
    tile_affine: Vec<[f32; 4]>,
    /// The tracks' reference pixels (where the level pose puts their
    /// points), as LK points: the template positions without warped tiles,
    /// the gain fit's, the tiles' sampling centres.
    ref_pt: Vec<Point2f>,
    /// One LK object for every call (calcOpticalFlowPyrLK would create one per call).
    lk: opencv::core::Ptr<video::SparsePyrLKOpticalFlow>,
    /// 3D points of the seeded tracks and (frame mode) their last positions.
    points: Vec<[f32; 3]>,
    last_px: Vec<[f32; 2]>,
    /// Per point of the current frame: where the prediction puts it, and
    /// whether it is inside the image (only those are tried and kept).
    pred_px: Vec<Point2f>,
    live: Vec<bool>,
    /// Template positions, forward results, backward results.
    p0: PointBuf<Point2f>,
    p1: PointBuf<Point2f>,
    pb: PointBuf<Point2f>,
    st: PointBuf<u8>,
    stb: PointBuf<u8>,
    er: PointBuf<f32>,
    erb: PointBuf<f32>,
    taken: Vec<bool>,
    /// seed_points = "grid": the platform points to track (picked once from
    /// the reference; u, v their reference pixels), all usable.
    grid: Vec<Correspondence>,
    grid_mask: Vec<bool>,
    /// The good tracks' patch errors (the relative photometric check's median).
    errs: Vec<f32>,
    seeded: bool,
}

fn plane_homography(k: &Matrix3<f64>, pose: &Se3) -> Matrix3<f64> {
    let r = pose.rot.matrix();
    k * Matrix3::from_columns(&[r.column(0).into_owned(), r.column(1).into_owned(), pose.t])
}

/// Platform step (metres) of the numerical Jacobians: a fraction of a pixel here.
const JAC_STEP_M: f64 = 1e-4;

/// A tile is warped again when an element of its affine moved by more than
/// this since: 0.005 shifts a window's edge by ~0.03 px (symmetrically, no
/// bias), about a degree of tilt here; a static platform's tiles are warped
/// once per seed, a ramp's every few frames. Measured on the demo profile
/// (bench/tracking.rs, 250 grid tracks): 0.002 → 0.005 halves the tile
/// warps' CPU and leaves the RMS as it was (0.01 costs 0.0001° in x).
const TILE_REWARP: f32 = 0.005;

/// Pixels a template tile holds beyond the LK window on each side: the
/// bilinear neighbour and the Scharr derivatives' one pixel, and room for
/// the backward track to come home (one that wanders farther fails anyway).
const TILE_MARGIN_PX: i32 = 3;

/// Pixels beyond the LK window's half that a track's rectified box covers
/// around its prediction: the bilinear sample's neighbour and room to move
/// from the prediction (the last pose). A track that moves farther reads
/// pixels outside its box; a step fails the first pass as a whole and is
/// tracked again with the pyramid, on the whole frame rectified. 2 measured
/// the same RMS on the demo profile but 0.007° against 0.005° on
/// bench/compare.sh's steps set (1° steps): the margin is for the jolt.
const TRACK_BOX_MARGIN_PX: i32 = 3;

/// warp_templates with rectify_windows: pixels a track's window may move
/// from its prediction, on every side, inside its rectified box. A window
/// that moves farther (a jolt, a step) has its box rectified again around
/// it, up to BOX_MOVES times a frame. 1 px keeps the box at 16x16 for the
/// 13-px window (256 px, against 361 for the 19-px boxes of OpenCV's LK
/// in one frame-sized buffer, where a window that moved beyond its box
/// read pixels of older frames).
const BOX_SLACK_PX: usize = 1;
const BOX_MOVES: usize = 2;

/// seed_points = "grid", the grid picked as the keyframe refiner's default
/// one: at least GRID_PICK cells (their strongest corners, if at least
/// GRID_MIN_QUALITY of the strongest cell's), every point at least
/// GRID_MARGIN_PX inside the platform's edge, then `max_tracks` of them
/// spread over the image. Measured on the demo profile (bench/tracking.rs,
/// 250 tracks): 0.0033° / 0.0035°, against 0.0037° / 0.0035° for a grid of
/// just `max_tracks` cells 9 px inside the edge.
const GRID_MARGIN_PX: i32 = 10;
const GRID_PICK: usize = 280;
const GRID_MIN_QUALITY: f64 = 0.02;

impl Tracker {
    pub fn new(cfg: &TrackingConfig, reference: &ReferenceKeyframe, cam: &CameraModel) -> Result<Self> {
        cfg.check().map_err(|e| anyhow::anyhow!("{e}"))?;
        let (w, h) = (reference.width as i32, reference.height as i32);
        ensure!(reference.image.len() == (w * h) as usize, "the reference keyframe carries no image to track against");
        let k = reference.intrinsics;
        let k_mat = k.matrix();
        let ref_pose = Se3::new(reference.plane.r_ref, reference.plane.t_ref);
        let h_ref_inv =
            plane_homography(&k_mat, &ref_pose).try_inverse().context("the reference plane is seen edge-on")?;
        let sensor_geometry = cfg.sensor_frames && !cfg.rectify_windows;
        let rectifier = match cfg.sensor_frames && cfg.rectify_windows {
            // The boxes LK reads (`TRACK_BOX_MARGIN_PX`), and with the
            // backward pass the Scharr derivatives' pixel.
            true => Some(crate::measure::undistort::WindowRectifier::new(
                cam,
                cfg.window_px / 2 + TRACK_BOX_MARGIN_PX + cfg.fb_check as i32,
            )?),
            false => None,
        };
        let reference_mat = if sensor_geometry && reference.sensor_image.len() == reference.image.len() {
            // The template in the sensor's geometry: the reference as the sensor delivered it.
            Mat::new_rows_cols_with_data::<u8>(h, w, &reference.sensor_image)?.try_clone()?
        } else if sensor_geometry {
            // Only the rectified reference is at hand (a re-reference, or a reference.tkf of
            // the first format): distort it back, at the cost of resampling it twice.
            tracing::info!("tracking sensor frames against the rectified reference distorted back (no sensor image in this reference); `tiltcam reference` writes one");
            redistort(&reference.image, cam)?
        } else {
            Mat::new_rows_cols_with_data::<u8>(h, w, &reference.image)?.try_clone()?
        };
        let n = MAX_CORRESPONDENCES;
        let win = Size::new(cfg.window_px, cfg.window_px);
        let crit =
            TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, cfg.max_iterations, cfg.epsilon_px)?;
        let tile = cfg.window_px + 2 * TILE_MARGIN_PX;
        // A box holds the window (and its bilinear neighbour) with BOX_SLACK_PX to move on every side.
        let boxed = cfg.warp_templates && rectifier.is_some();
        let box_side = cfg.window_px as usize + 1 + 2 * BOX_SLACK_PX;
        ensure!(
            box_side <= w as usize && box_side <= h as usize,
            "tracking: window_px = {} does not fit a {w}x{h} image",
            cfg.window_px
        );
        // LK reads whole padded rows: room past the last row.
        let box_stride = box_side * box_side + crate::measure::lk::ROW_OVERREAD;
        let mut t = Tracker {
            cfg: cfg.clone(),
            k,
            cam: *cam,
            sensor_geometry,
            rectifier,
            ref_pose,
            k_mat,
            h_ref_inv,
            width: w,
            height: h,
            reference: reference_mat,
            ref_pyr: Vector::new(),
            warped: Mat::default(),
            adjusted: Mat::default(),
            warp_m: Mat::new_rows_cols_with_default(3, 3, core::CV_64F, core::Scalar::all(0.0))?,
            tmpl_pyr: Vector::new(),
            frame_pyr: Vector::new(),
            prev_pyr: Vector::new(),
            // LK reads up to a window (and one pixel) beyond the image at the borders.
            full: FullRes::new(w, h, cfg.window_px + 1)?,
            tile_buf: vec![0u8; if cfg.warp_templates { (tile * tile) as usize } else { 0 }],
            tile,
            windows: crate::measure::lk::TemplateWindows::new(
                if cfg.warp_templates { n } else { 0 },
                cfg.window_px as usize,
            ),
            boxes: vec![0u8; if boxed { n * box_stride } else { 0 }],
            box_side,
            box_stride,
            box_at: vec![[0; 2]; n],
            ref_jac: Vec::with_capacity(n),
            affine: vec![[0.0; 4]; n],
            tile_affine: vec![[f32::NAN; 4]; n],
            ref_pt: Vec::with_capacity(n),
            lk: video::SparsePyrLKOpticalFlow::create(
                win,
                cfg.pyramid_levels,
                crit,
                video::OPTFLOW_USE_INITIAL_FLOW,
                1e-4,
            )?,
            points: Vec::with_capacity(n),
            last_px: Vec::with_capacity(n),
            pred_px: vec![Point2f::default(); n],
            live: vec![false; n],
            p0: PointBuf::new(n),
            p1: PointBuf::new(n),
            pb: PointBuf::new(n),
            st: PointBuf::new(n),
            stb: PointBuf::new(n),
            er: PointBuf::new(n),
            erb: PointBuf::new(n),
            taken: vec![false; n],
            grid: Vec::new(),
            grid_mask: Vec::new(),
            errs: Vec::with_capacity(n),
            seeded: false,
        };
        t.build_pyr_ref()?;
        if cfg.seed_points == SeedPoints::Grid {
            let rect = Mat::new_rows_cols_with_data::<u8>(h, w, &reference.image)?.try_clone()?;
            let (px, points) = crate::measure::refine::pick_points(
                &rect,
                reference,
                cfg.max_tracks.max(GRID_PICK),
                GRID_MARGIN_PX,
                GRID_MIN_QUALITY,
            )?;
            ensure!(
                points.len() >= cfg.min_tracks,
                "tracking: only {} good-to-track points on the reference platform for seed_points = \"grid\" (min_tracks = {}): check the platform extent, the lighting and the focus",
                points.len(),
                cfg.min_tracks
            );
            t.grid = px
                .iter()
                .zip(&points)
                .map(|(q, p)| Correspondence { u: q[0] as f32, v: q[1] as f32, x: p[0], y: p[1], z: p[2], score: 1.0 })
                .collect();
            t.grid_mask = vec![true; t.grid.len()];
        }
        Ok(t)
    }

    /// d(tracked-image pixel)/d(platform x, y) at `p` under `pose`, row-major
    /// (du/dx, du/dy, dv/dx, dv/dy), by forward differences.
    fn jacobian(&self, pose: &Se3, p: &[f32; 3]) -> Option<[f64; 4]> {
        let at = |dx: f64, dy: f64| {
            let c = pose.transform(&Vector3::new(p[0] as f64 + dx, p[1] as f64 + dy, p[2] as f64));
            if self.sensor_geometry {
                self.cam.project_distorted(&c)
            } else {
                self.k.project(&c)
            }
        };
        let (q, qx, qy) = (at(0.0, 0.0)?, at(JAC_STEP_M, 0.0)?, at(0.0, JAC_STEP_M)?);
        let s = 1.0 / JAC_STEP_M;
        Some([(qx.x - q.x) * s, (qy.x - q.x) * s, (qx.y - q.y) * s, (qy.y - q.y) * s])
    }

    fn win(&self) -> Size {
        Size::new(self.cfg.window_px, self.cfg.window_px)
    }

    fn build_pyr_ref(&mut self) -> Result<()> {
        let win = self.win();
        // With the derivatives: LK then does not recompute them for the fixed template every frame.
        video::build_optical_flow_pyramid(
            &self.reference,
            &mut self.ref_pyr,
            win,
            self.cfg.pyramid_levels,
            true,
            core::BORDER_REFLECT_101,
            core::BORDER_CONSTANT,
            true,
        )?;
        Ok(())
    }

    pub fn config(&self) -> &TrackingConfig {
        &self.cfg
    }

    pub fn is_seeded(&self) -> bool {
        self.seeded
    }

    /// Tracks seeded (points that may be tracked).
    pub fn seeded_points(&self) -> usize {
        self.points.len()
    }

    /// Where `pose` puts a platform point in the tracked image (with the
    /// lens distortion when tracking sensor frames).
    fn project(&self, pose: &Se3, p: &[f32; 3]) -> Option<[f32; 2]> {
        let c = pose.transform(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        let q = if self.sensor_geometry { self.cam.project_distorted(&c)? } else { self.k.project(&c)? };
        Some([q.x as f32, q.y as f32])
    }

    /// A tracked-image pixel as an undistorted (rectified) pixel.
    fn rectified(&self, u: f32, v: f32) -> [f32; 2] {
        if !self.sensor_geometry {
            return [u, v];
        }
        // The inverse of `project`'s lens, as ORB's keypoints are undistorted.
        let (x, y) = crate::measure::undistort::SensorGeometry::new(&self.cam).rectify_pixel(u, v);
        [x, y]
    }

    fn inside(&self, q: [f32; 2]) -> bool {
        within_image(q, self.cfg.window_px, self.width, self.height)
    }

    /// The per-point buffers hold `n` points (their headers change only here).
    fn set_point_count(&mut self, n: usize) -> Result<()> {
        self.p0.set_len(n)?;
        self.p1.set_len(n)?;
        self.pb.set_len(n)?;
        self.st.set_len(n)?;
        self.stb.set_len(n)?;
        self.er.set_len(n)?;
        self.erb.set_len(n)
    }

    /// Seed from a keyframe: its refined pose, its pairs and the LM inlier
    /// mask; `image` is the keyframe's rectified image (needed in frame mode).
    /// `seed_points = "grid"`: the tracker's grid points the pose puts in the
    /// image (the pairs are not needed); else at most `max_tracks` inliers,
    /// spread over an 8x6 grid.
    pub fn seed(&mut self, pairs: &[Correspondence], inliers: &[bool], pose: &Se3, image: Option<&[u8]>) -> Result<()> {
        self.points.clear();
        self.last_px.clear();
        self.ref_jac.clear();
        self.ref_pt.clear();
        self.seeded = false;
        let (gc, gr) = SEED_GRID;
        let mut cells = [0u16; SEED_GRID.0 * SEED_GRID.1];
        let cap = self.cfg.max_tracks;
        // seed_points = "grid": the tracker's own points, placed by the keyframe's pose
        // (taken out of self for the loop, a move, and put back).
        let (grid, grid_mask) = (std::mem::take(&mut self.grid), std::mem::take(&mut self.grid_mask));
        let (pairs, inliers) = match self.cfg.seed_points {
            SeedPoints::Grid => (&grid[..], &grid_mask[..]),
            SeedPoints::KeyframeInliers => (pairs, inliers),
        };
        let n = pairs.len().min(inliers.len()).min(self.taken.len());
        self.taken[..n].fill(false);
        // Round robin over the grid cells: the r-th point of every cell before the (r+1)-th of any.
        'rounds: for round in 0..cap as u16 {
            let before = self.points.len();
            for i in 0..n {
                if self.points.len() >= cap {
                    break 'rounds;
                }
                if !inliers[i] || self.taken[i] {
                    continue;
                }
                let c = &pairs[i];
                let cx = ((c.u / self.width as f32 * gc as f32) as usize).min(gc - 1);
                let cy = ((c.v / self.height as f32 * gr as f32) as usize).min(gr - 1);
                let cell = &mut cells[cy * gc + cx];
                if *cell != round {
                    continue;
                }
                if self.push_track(pose, [c.x, c.y, c.z]) {
                    *cell += 1;
                    self.taken[i] = true;
                }
            }
            if self.points.len() == before {
                break;
            }
        }
        (self.grid, self.grid_mask) = (grid, grid_mask);
        if self.cfg.mode == TrackMode::Frame {
            let img = image.context("frame-to-frame tracking needs the keyframe's image")?;
            let m = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, img)?;
            let win = self.win();
            // With derivatives: it is the next frame's template.
            video::build_optical_flow_pyramid(
                &m,
                &mut self.prev_pyr,
                win,
                self.cfg.pyramid_levels,
                true,
                core::BORDER_REFLECT_101,
                core::BORDER_CONSTANT,
                false,
            )?;
        }
        self.set_point_count(self.points.len())?;
        // Tile j now belongs to another track.
        self.tile_affine.fill([f32::NAN; 4]);
        self.seeded = !self.points.is_empty();
        Ok(())
    }

    /// Add platform point `p` as a track if the keyframe's `pose` puts it
    /// inside the image; false if it does not.
    fn push_track(&mut self, pose: &Se3, p: [f32; 3]) -> bool {
        // The keyframe's position of the point: where its pose puts it.
        let Some(q) = self.project(pose, &p) else { return false };
        if !self.inside(q) {
            return false;
        }
        // The reference pixel of the point: where the level pose puts it.
        let Some(rp) = self.project(&self.ref_pose, &p) else { return false };
        let Some(jr) = self.jacobian(&self.ref_pose, &p) else { return false };
        self.points.push(p);
        self.ref_jac.push(jr);
        self.ref_pt.push(Point2f::new(rp[0], rp[1]));
        self.last_px.push(q);
        true
    }

    /// Forget the seed (the next frames cannot be tracked until a keyframe seeds again).
    pub fn reset(&mut self) {
        self.points.clear();
        self.seeded = false;
    }

    /// Track the seeded points into `frame` (`width*height` bytes: the
    /// sensor image with `sensor_frames`, else rectified); `pred` is the
    /// predicted pose (the last one measured). Writes the good tracks as
    /// 2D–3D pairs into `out`.
    ///
    /// Against the reference, LK first runs at full resolution only
    /// (`first_levels`, 0 by default): the prediction from the last pose is
    /// then within a pixel or two, inside LK's reach, and the coarse levels
    /// would cost as much as the fine one each. When fewer than
    /// `retry_share` of the tried points pass the forward–backward check (a
    /// step, a jolt), the frame is tracked again with the whole pyramid
    /// (`pyramid_levels`).
    pub fn track(&mut self, frame: &[u8], pred: &Se3, out: &mut [Correspondence]) -> Result<TrackStats> {
        // The rectifier is taken out for the call (a move, no allocation) and put back.
        let mut rect = self.rectifier.take();
        let r = self.track_with(frame, rect.as_mut(), pred, out);
        self.rectifier = rect;
        r
    }

    /// `track`, with `rect` the rectifier of rectify_windows (`frame` is then the sensor image).
    fn track_with(
        &mut self,
        frame: &[u8],
        mut rect: Option<&mut crate::measure::undistort::WindowRectifier>,
        pred: &Se3,
        out: &mut [Correspondence],
    ) -> Result<TrackStats> {
        ensure!(frame.len() == (self.width * self.height) as usize, "track: frame size mismatch");
        let sensor = frame;
        let mut stats = TrackStats { gain: 1.0, ..Default::default() };
        if !self.seeded {
            stats.lost = true;
            return Ok(stats);
        }
        let reference_mode = self.cfg.mode == TrackMode::Reference;
        let prewarp = reference_mode && self.cfg.prewarp;
        let warp = reference_mode && !prewarp && self.cfg.warp_templates;
        let n = self.points.len();
        debug_assert_eq!(self.p0.len, n);
        // Every seeded point goes to LK (the buffers' headers stay as they
        // are); those the prediction puts outside the image are not kept.
        let mut attempted = 0usize;
        for i in 0..n {
            let q = if reference_mode { self.project(pred, &self.points[i]) } else { Some(self.last_px[i]) };
            let mut live = q.is_some_and(|q| self.inside(q));
            if warp && live {
                // Frame → reference near the point: d(ref)/d(plane) · (d(frame)/d(plane))⁻¹.
                match self.jacobian(pred, &self.points[i]) {
                    Some([a, b, c, d]) if (a * d - b * c).abs() > 1e-9 => {
                        let (det, r) = (a * d - b * c, self.ref_jac[i]);
                        let inv = [d / det, -b / det, -c / det, a / det];
                        self.affine[i] = [
                            (r[0] * inv[0] + r[1] * inv[2]) as f32,
                            (r[0] * inv[1] + r[1] * inv[3]) as f32,
                            (r[2] * inv[0] + r[3] * inv[2]) as f32,
                            (r[2] * inv[1] + r[3] * inv[3]) as f32,
                        ];
                    }
                    _ => live = false,
                }
            }
            let q = q.map_or(self.ref_pt[i], |q| Point2f::new(q[0], q[1]));
            // The template position: the reference pixel (its tile's, with warp), or the prediction (prewarp, frame mode).
            let a = if reference_mode && !prewarp { self.ref_pt[i] } else { q };
            self.pred_px[i] = q;
            self.live[i] = live;
            self.p0.as_mut_slice()[i] = a;
            self.p1.as_mut_slice()[i] = q;
            attempted += live as usize;
        }
        stats.attempted = attempted;
        if attempted == 0 {
            stats.lost = true;
            return Ok(stats);
        }
        let (w, h) = (self.width, self.height);
        // Our LK in per-track boxes (allocated with the rectifier): each rectified around its prediction; the photometry goes into LK.
        let boxed = warp && !self.boxes.is_empty();
        let (frame, runs): (&[u8], Option<&[[u16; 3]]>) = match rect.as_deref_mut() {
            None => (frame, None),
            Some(wr) if boxed => {
                for i in 0..n {
                    if self.live[i] {
                        let (side, stride) = (self.box_side, self.box_stride);
                        let dst = &mut self.boxes[i * stride..(i + 1) * stride];
                        self.box_at[i] = rectify_box(
                            wr,
                            sensor,
                            dst,
                            side,
                            [self.pred_px[i].x, self.pred_px[i].y],
                            self.cfg.window_px as usize,
                        );
                    }
                }
                (frame, None)
            }
            Some(wr) => {
                let (live, pred_px) = (&self.live[..n], &self.pred_px[..n]);
                wr.at(
                    frame,
                    (0..n).filter(|&i| live[i]).map(|i| (pred_px[i].x.round() as i32, pred_px[i].y.round() as i32)),
                );
                (wr.rectified(), Some(wr.runs()))
            }
        };
        let frame_mat = Mat::new_rows_cols_with_data::<u8>(h, w, frame)?;
        if reference_mode {
            if prewarp {
                let m = plane_homography(&self.k_mat, pred) * self.h_ref_inv;
                for r in 0..3 {
                    for c in 0..3 {
                        *self.warp_m.at_2d_mut::<f64>(r as i32, c as i32)? = m[(r, c)];
                    }
                }
                imgproc::warp_perspective(
                    &self.reference,
                    &mut self.warped,
                    &self.warp_m,
                    Size::new(w, h),
                    imgproc::INTER_LINEAR,
                    core::BORDER_REPLICATE,
                    core::Scalar::all(0.0),
                )?;
            }
            // Gain and offset of the frame against the template, from the
            // moments of small patches at the points (robust to the
            // prediction being a few pixels off).
            let template = if prewarp { &self.warped } else { &self.reference };
            let tp = if prewarp { self.p0.as_slice() } else { &self.ref_pt[..n] };
            let (gain, offset, flat) = if boxed {
                let (boxes, at, side, stride) = (&self.boxes, &self.box_at, self.box_side, self.box_stride);
                let frame_at = |j: usize, x: i32, y: i32| {
                    let (bx, by) = (x - at[j][0] as i32, y - at[j][1] as i32);
                    ((0..side as i32).contains(&bx) && (0..side as i32).contains(&by))
                        .then(|| boxes[j * stride + by as usize * side + bx as usize])
                };
                fit_gain_offset(template, tp, frame_at, self.p1.as_slice(), &self.live[..n])?
            } else {
                let (fw, fh) = (w, h);
                let frame_at = |_: usize, x: i32, y: i32| {
                    ((0..fw).contains(&x) && (0..fh).contains(&y)).then(|| frame[y as usize * fw as usize + x as usize])
                };
                fit_gain_offset(template, tp, frame_at, self.p1.as_slice(), &self.live[..n])?
            };
            stats.gain = gain;
            stats.offset = offset;
            if flat || !(self.cfg.min_gain..=self.cfg.max_gain).contains(&gain) {
                stats.lost = true;
                return Ok(stats);
            }
            if prewarp {
                self.warped.convert_to(&mut self.adjusted, core::CV_8U, gain, offset)?;
                let win = self.win();
                video::build_optical_flow_pyramid(
                    &self.adjusted,
                    &mut self.tmpl_pyr,
                    win,
                    self.cfg.pyramid_levels,
                    true,
                    core::BORDER_REFLECT_101,
                    core::BORDER_CONSTANT,
                    true,
                )?;
                frame_mat.convert_to(&mut self.full.img, core::CV_8U, 1.0, 0.0)?;
            } else if boxed {
                // Nothing to write: LK compares the templates through the photometry.
            } else if let Some(runs) = runs {
                // Only the rectified boxes are this frame's (and all LK reads).
                self.adjust_runs(frame, runs, 1.0 / gain, -offset / gain)?;
            } else {
                // The reference pyramid is fixed: bring the frame to the reference's photometry instead.
                frame_mat.convert_to(&mut self.full.img, core::CV_8U, 1.0 / gain, -offset / gain)?;
            }
        } else {
            frame_mat.convert_to(&mut self.full.img, core::CV_8U, 1.0, 0.0)?;
        }
        ensure!(self.full.img.rows() == h && self.full.img.is_submatrix(), "track: the frame buffer was reallocated");
        drop(frame_mat);
        if warp {
            self.warp_tiles()?;
        }

        // The first attempt, and the whole pyramid when it fails.
        let full_levels = self.cfg.pyramid_levels;
        let first = if reference_mode && !prewarp { self.cfg.first_levels.min(full_levels) } else { full_levels };
        let fb2 = self.cfg.fb_max_px * self.cfg.fb_max_px;
        // The warped tiles serve full-resolution passes only (our LK); a pyramid pass reads the plain reference.
        let warped_first = warp && first == 0;
        let photometry = crate::measure::lk::Photometry { gain: stats.gain as f32, offset: stats.offset as f32 };
        let good = match (warped_first, rect.as_deref()) {
            (true, Some(wr)) if boxed => {
                let (good, moved) = self.tile_pass(TileFrame::Boxes(wr, sensor), photometry)?;
                stats.boxes_moved = moved;
                good
            }
            (true, _) => self.tile_pass(TileFrame::Whole, crate::measure::lk::Photometry::SAME)?.0,
            _ => self.lk_pass(first)?,
        };
        let mut polish = warp && !warped_first;
        if first < full_levels && (good as f64) < self.cfg.retry_share * attempted as f64 {
            for i in 0..n {
                self.p1.as_mut_slice()[i] = self.pred_px[i];
            }
            if let Some(wr) = rect.as_mut() {
                // The pyramid reads far beyond the boxes: the whole frame rectified.
                let m = Mat::new_rows_cols_with_data::<u8>(h, w, wr.whole(sensor))?;
                m.convert_to(&mut self.full.img, core::CV_8U, 1.0 / stats.gain, -stats.offset / stats.gain)?;
            }
            self.lk_pass(full_levels)?;
            stats.retried = true;
            polish = warp;
        }
        if polish {
            // From where the pyramid found each point, once more against its warped tile.
            for i in 0..n {
                if self.track_ok(i, fb2) {
                    self.pred_px[i] = self.p1.as_slice()[i];
                }
                self.p1.as_mut_slice()[i] = self.pred_px[i];
            }
            // The whole frame, rectified and brought to the reference's photometry by the retry.
            self.tile_pass(TileFrame::Whole, crate::measure::lk::Photometry::SAME)?;
        }
        let mut max_err = f32::INFINITY;
        if self.cfg.patch_error_factor > 0.0 {
            self.errs.clear();
            for i in 0..n {
                if self.track_ok(i, fb2) {
                    let e = self.er.as_slice()[i];
                    self.errs.push(e);
                }
            }
            if !self.errs.is_empty() {
                let mid = self.errs.len() / 2;
                let med = *self.errs.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
                max_err = self.cfg.patch_error_factor * med.max(0.5);
            }
        }
        let mut nout = 0usize;
        let mut keep = 0usize;
        for i in 0..n {
            if !self.track_ok(i, fb2) || self.er.as_slice()[i] > max_err {
                continue;
            }
            let b = self.p1.as_slice()[i];
            if nout < out.len() {
                let p = self.points[i];
                let [u, v] = self.rectified(b.x, b.y);
                out[nout] = Correspondence { u, v, x: p[0], y: p[1], z: p[2], score: 1.0 };
                nout += 1;
            }
            if !reference_mode {
                // Frame mode keeps only the tracks that survived, at their new positions.
                self.points[keep] = self.points[i];
                self.ref_pt[keep] = self.ref_pt[i];
                self.ref_jac[keep] = self.ref_jac[i];
                self.last_px[keep] = [b.x, b.y];
                keep += 1;
            }
        }
        if !reference_mode {
            self.points.truncate(keep);
            self.ref_pt.truncate(keep);
            self.ref_jac.truncate(keep);
            self.last_px.truncate(keep);
            // This frame is the next one's template (a baseline mode: its point count changes, and so do the headers).
            std::mem::swap(&mut self.prev_pyr, &mut self.frame_pyr);
            self.set_point_count(keep)?;
            self.seeded = keep > 0;
        }
        stats.tracked = nout;
        Ok(stats)
    }

    /// `frame` (rectified, `width` px rows) into the LK buffer through
    /// `alpha`·v + `beta` (as convert_to: rounded, saturated), on `runs`
    /// (row, x0, x1) only: a 256-entry table, then a lookup per pixel.
    fn adjust_runs(&mut self, frame: &[u8], runs: &[[u16; 3]], alpha: f64, beta: f64) -> Result<()> {
        let mut lut = [0u8; 256];
        for (v, out) in lut.iter_mut().enumerate() {
            *out = (v as f64 * alpha + beta).round_ties_even().clamp(0.0, 255.0) as u8;
        }
        let (w, h) = (self.width as usize, self.height as usize);
        let (dst, step) = view_rows_mut(&mut self.full.img, w, h)?;
        for &[y, x0, x1] in runs {
            let (y, x0, x1) = (y as usize, x0 as usize, (x1 as usize).min(w));
            if y >= h || x0 >= x1 {
                continue;
            }
            for (d, &v) in dst[y * step + x0..y * step + x1].iter_mut().zip(&frame[y * w + x0..y * w + x1]) {
                *d = lut[v as usize];
            }
        }
        Ok(())
    }

    /// The template tiles: track j's tile holds the reference around its
    /// reference pixel through this frame's affine (tile offset d ↔
    /// reference pixel ref + A·d), and its window is prepared for our LK.
    /// Affine over a tile: the perspective bends it by far less than LK
    /// resolves.
    fn warp_tiles(&mut self) -> Result<()> {
        let n = self.points.len();
        let (w, h) = (self.width as usize, self.height as usize);
        let (umax, vmax) = ((w - 2) as f32 + 0.999, (h - 2) as f32 + 0.999);
        let t = self.tile as usize;
        // Tile pixel k (0..t) is offset k − half from the tile's centre.
        let half = (self.tile - 1) as f32 * 0.5;
        let (dx0, dx1) = (-half, (t - 1) as f32 - half);
        let img = self.reference.data_bytes()?;
        for j in 0..n {
            let (r, a) = (self.ref_pt[j], self.affine[j]);
            // A tile is warped again only when its affine moved (`!(<=)`: NaN, never warped, too).
            if !self.live[j] || self.tile_affine[j].iter().zip(&a).all(|(o, n)| (o - n).abs() <= TILE_REWARP) {
                continue;
            }
            self.tile_affine[j] = a;
            let tile = &mut self.tile_buf[..t * t];
            for y in 0..t {
                let dy = y as f32 - half;
                let ends = (
                    (r.x + a[0] * dx0 + a[1] * dy, r.y + a[2] * dx0 + a[3] * dy),
                    (r.x + a[0] * dx1 + a[1] * dy, r.y + a[2] * dx1 + a[3] * dy),
                );
                let row = &mut tile[y * t..(y + 1) * t];
                if !crate::measure::refine::sample_row_fixed(img, w, row, ends.0, ends.1, 1.0, 0.0) {
                    crate::measure::refine::sample_row_clamped(img, w, row, ends.0, ends.1, (umax, vmax), 1.0, 0.0);
                }
            }
            self.windows.set(j, tile, t);
        }
        Ok(())
    }

    /// Is point `i` a good track after `lk_pass`: inside the image before
    /// and after, found both ways, back within `fb_max_px` of where it
    /// started (squared: `fb2`), and its patch close to the template's?
    fn track_ok(&self, i: usize, fb2: f32) -> bool {
        let (a, b, c) = (self.p0.as_slice()[i], self.p1.as_slice()[i], self.pb.as_slice()[i]);
        self.live[i]
            && self.st.as_slice()[i] == 1
            && self.stb.as_slice()[i] == 1
            && (c.x - a.x).powi(2) + (c.y - a.y).powi(2) <= fb2
            && self.er.as_slice()[i] <= self.cfg.max_patch_error
            && self.inside([b.x, b.y])
    }

    /// Our LK of every live track's template tile into the frame at full
    /// resolution, from `p1` (forward only: warp_templates goes with the
    /// relative patch check, `fb_check = false`), the templates through
    /// `photometry`. Returns the number of good tracks and of tracks whose box was moved.
    fn tile_pass(&mut self, frame: TileFrame, photometry: crate::measure::lk::Photometry) -> Result<(usize, usize)> {
        use crate::measure::lk::{GrayView, Lost};
        let n = self.points.len();
        let (w, h) = (self.width as usize, self.height as usize);
        let (data, stride) = view_rows(&self.full.img, w, h)?;
        let whole = GrayView { data, stride, width: w, height: h };
        let (max_iter, eps) = (self.cfg.max_iterations.max(1) as usize, self.cfg.epsilon_px as f32);
        let (p1, st, er) = (self.p1.as_mut_slice(), self.st.as_mut_slice(), self.er.as_mut_slice());
        let (side, bstride, win) = (self.box_side, self.box_stride, self.cfg.window_px as usize);
        let (window, w_px, h_px) = (self.cfg.window_px, self.width, self.height);
        let inside = move |q: [f32; 2]| within_image(q, window, w_px, h_px);
        let mut moved = 0;
        for i in 0..n {
            st[i] = 0;
            if !self.live[i] {
                continue;
            }
            let start = [p1[i].x, p1[i].y];
            let found = match frame {
                TileFrame::Whole => self.windows.track(i, whole, start, max_iter, eps, photometry),
                TileFrame::Boxes(wr, sensor) => {
                    // In the track's box (box coordinates); a window that leaves it moves the box.
                    let mut start = start;
                    let mut moves = 0;
                    loop {
                        let o = self.box_at[i].map(|v| v as f32);
                        let view = GrayView {
                            data: &self.boxes[i * bstride..(i + 1) * bstride],
                            stride: side,
                            width: side,
                            height: side,
                        };
                        match self.windows.track(i, view, [start[0] - o[0], start[1] - o[1]], max_iter, eps, photometry)
                        {
                            Err(Lost::Left(at)) if moves < BOX_MOVES => {
                                start = [at[0] + o[0], at[1] + o[1]];
                                if !inside(start) {
                                    break Err(Lost::Left(start));
                                }
                                self.box_at[i] = rectify_box(
                                    wr,
                                    sensor,
                                    &mut self.boxes[i * bstride..(i + 1) * bstride],
                                    side,
                                    start,
                                    win,
                                );
                                moved += (moves == 0) as usize;
                                moves += 1;
                            }
                            r => {
                                break r
                                    .map(|f| crate::measure::lk::Found { at: [f.at[0] + o[0], f.at[1] + o[1]], ..f })
                            }
                        }
                    }
                }
            };
            if let Ok(f) = found {
                p1[i] = Point2f::new(f.at[0], f.at[1]);
                st[i] = 1;
                er[i] = f.error;
            }
        }
        // No backward pass: every track "comes home" (track_ok then reads the forward pass alone).
        self.pb.as_mut_slice().copy_from_slice(self.p0.as_slice());
        self.stb.as_mut_slice().fill(1);
        let fb2 = self.cfg.fb_max_px * self.cfg.fb_max_px;
        Ok(((0..n).filter(|&i| self.track_ok(i, fb2)).count(), moved))
    }

    /// OpenCV's LK forward (template → frame, from the predictions in `p1`) and
    /// backward (frame → template, from the forward result moved back by the
    /// displacement the prediction assumed) with `levels` pyramid levels
    /// above full resolution. Returns the number of good tracks.
    fn lk_pass(&mut self, levels: i32) -> Result<usize> {
        let n = self.points.len();
        let reference_mode = self.cfg.mode == TrackMode::Reference;
        if levels > 0 {
            // Frame mode keeps this pyramid as the next template: it must not share the frame buffer.
            let (reuse, win) = (reference_mode, self.win());
            video::build_optical_flow_pyramid(
                &self.full.img,
                &mut self.frame_pyr,
                win,
                levels,
                true,
                core::BORDER_REFLECT_101,
                core::BORDER_CONSTANT,
                reuse,
            )?;
        }
        let tmpl: &Vector<Mat> = match (reference_mode, self.cfg.prewarp) {
            (true, true) => &self.tmpl_pyr,
            (true, false) => &self.ref_pyr,
            (false, _) => &self.prev_pyr,
        };
        // The backward pass reads the template as its next image (no derivatives needed).
        let tmpl_next: &Vector<Mat> = tmpl;
        let frame_fwd = if levels > 0 { &self.frame_pyr } else { &self.full.next };
        self.lk.calc(tmpl, frame_fwd, &self.p0.mat, &mut self.p1.mat, &mut self.st.mat, &mut self.er.mat)?;
        self.p1.ensure_in_place("points")?;
        self.st.ensure_in_place("status")?;
        self.er.ensure_in_place("error")?;
        let fb2 = self.cfg.fb_max_px * self.cfg.fb_max_px;
        if !self.cfg.fb_check {
            // No backward pass: every track "comes home" (track_ok then reads the forward pass alone).
            self.pb.as_mut_slice().copy_from_slice(self.p0.as_slice());
            self.stb.as_mut_slice().fill(1);
            return Ok((0..n).filter(|&i| self.track_ok(i, fb2)).count());
        }
        {
            let (p0, p1, pb) = (self.p0.as_slice(), self.p1.as_slice(), self.pb.as_mut_slice());
            for i in 0..n {
                let (a, b, q) = (p0[i], p1[i], self.pred_px[i]);
                pb[i] = Point2f::new(b.x - (q.x - a.x), b.y - (q.y - a.y));
            }
        }
        let frame_bwd = if levels > 0 {
            &self.frame_pyr
        } else {
            // The backward template is the frame: its derivatives, only where LK reads them.
            scharr_windows(&self.full.img, &mut self.full.deriv, self.p1.as_slice(), self.cfg.window_px)?;
            &self.full.prev
        };
        self.lk.calc(frame_bwd, tmpl_next, &self.p1.mat, &mut self.pb.mat, &mut self.stb.mat, &mut self.erb.mat)?;
        self.pb.ensure_in_place("points")?;
        self.stb.ensure_in_place("status")?;
        self.erb.ensure_in_place("error")?;
        Ok((0..n).filter(|&i| self.track_ok(i, fb2)).count())
    }
}

/// Is a `window`-px LK window centred at `q` inside a `w`×`h` image, with
/// a pixel to spare (the bilinear neighbour)?
fn within_image(q: [f32; 2], window: i32, w: i32, h: i32) -> bool {
    let m = (window / 2 + 1) as f32;
    q[0] >= m && q[1] >= m && q[0] < w as f32 - m && q[1] < h as f32 - m
}

/// What `Tracker::tile_pass` tracks in.
#[derive(Clone, Copy)]
enum TileFrame<'a> {
    /// `full.img`: the whole frame (after a pyramid retry, or without rectify_windows).
    Whole,
    /// Each track's own box (`boxes`), rectified from this sensor frame (moved when a window leaves it).
    Boxes(&'a crate::measure::undistort::WindowRectifier, &'a [u8]),
}

/// Rectify the `side`×`side` box that centres a `win`-px LK window at
/// `centre` (rectified pixels; the box kept inside the image) from the
/// sensor frame `sensor` into `dst`; the box's top-left pixel.
fn rectify_box(
    wr: &crate::measure::undistort::WindowRectifier,
    sensor: &[u8],
    dst: &mut [u8],
    side: usize,
    centre: [f32; 2],
    win: usize,
) -> [usize; 2] {
    let (w, h) = wr.size();
    let half = (win - 1) as f32 * 0.5;
    let slack = ((side - win - 1) / 2) as f32;
    let corner = |c: f32, n: usize| ((c - half).floor() - slack).clamp(0.0, (n - side) as f32) as usize;
    let at = [corner(centre[0], w), corner(centre[1], h)];
    wr.box_into(sensor, at[0], at[1], side, dst);
    at
}

/// The rectified reference image distorted back into the sensor's geometry:
/// one remap at start-up.
fn redistort(rect: &[u8], cam: &CameraModel) -> Result<Mat> {
    let (w, h) = (cam.width as i32, cam.height as i32);
    let src = Mat::new_rows_cols_with_data::<u8>(h, w, rect)?;
    let mut mx = Mat::new_rows_cols_with_default(h, w, core::CV_32F, core::Scalar::all(0.0))?;
    let mut my = Mat::new_rows_cols_with_default(h, w, core::CV_32F, core::Scalar::all(0.0))?;
    for v in 0..h {
        for u in 0..w {
            let (x, y) = cam.undistort_normalized((u as f64 - cam.cx) / cam.fx, (v as f64 - cam.cy) / cam.fy);
            *mx.at_2d_mut::<f32>(v, u)? = (cam.fx * x + cam.cx) as f32;
            *my.at_2d_mut::<f32>(v, u)? = (cam.fy * y + cam.cy) as f32;
        }
    }
    let mut out = Mat::default();
    imgproc::remap(&src, &mut out, &mx, &my, imgproc::INTER_LINEAR, core::BORDER_REPLICATE, core::Scalar::all(0.0))?;
    Ok(out)
}

/// Tracks whose patches the gain fit reads (every k-th of them): the fit is
/// one pair for the frame, and reading all 250 tracks' patches was ~6 % of
/// the track stage's CPU in the demo (perf); with 64 the demo's RMS is as
/// with all (bench/tracking.rs).
const GAIN_FIT_POINTS: usize = 64;

/// Gain and offset mapping the template's photometry onto the frame's
/// (frame ≈ gain · template + offset), by matching mean and standard
/// deviation over 9x9 patches (every other pixel) around the points that
/// are `live` (template position `tp`, frame position `fp`; `frame_at(j,
/// x, y)`: the frame's pixel (x, y) as seen for point j, None if not at
/// hand). `flat`: the frame has no texture there (a covered lens, a blank
/// view).
fn fit_gain_offset(
    tmpl: &impl MatTraitConst,
    tp: &[Point2f],
    frame_at: impl Fn(usize, i32, i32) -> Option<u8>,
    fp: &[Point2f],
    live: &[bool],
) -> Result<(f64, f64, bool)> {
    let (w, h) = (tmpl.cols(), tmpl.rows());
    let tb = tmpl.data_bytes()?;
    let ts = tmpl.step1(0)?;
    let (mut n, mut st, mut st2, mut sf, mut sf2) = (0f64, 0f64, 0f64, 0f64, 0f64);
    // One frame-wide pair: GAIN_FIT_POINTS patches spread over the tracks are plenty.
    let m = tp.len().min(fp.len()).min(live.len());
    let stride = m.div_ceil(GAIN_FIT_POINTS).max(1);
    for j in (0..m).step_by(stride) {
        if !live[j] {
            continue;
        }
        let (a, b) = (tp[j], fp[j]);
        let (ax, ay, bx, by) = (a.x.round() as i32, a.y.round() as i32, b.x.round() as i32, b.y.round() as i32);
        for dy in (-4..=4).step_by(2) {
            for dx in (-4..=4).step_by(2) {
                let (x0, y0) = (ax + dx, ay + dy);
                if x0 < 0 || y0 < 0 || x0 >= w || y0 >= h {
                    continue;
                }
                let Some(f) = frame_at(j, bx + dx, by + dy) else { continue };
                let (t, f) = (tb[y0 as usize * ts + x0 as usize] as f64, f as f64);
                n += 1.0;
                st += t;
                st2 += t * t;
                sf += f;
                sf2 += f * f;
            }
        }
    }
    if n < 16.0 {
        return Ok((1.0, 0.0, true));
    }
    let (mt, mf) = (st / n, sf / n);
    let vt = (st2 / n - mt * mt).max(0.0);
    let vf = (sf2 / n - mf * mf).max(0.0);
    // A textured platform has a standard deviation of tens of gray levels; sensor noise alone is ~2.
    let flat = vf.sqrt() < 4.0 || vt.sqrt() < 4.0;
    let gain = if vt > 0.0 { (vf / vt).sqrt() } else { 1.0 };
    Ok((gain, mf - gain * mt, flat))
}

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
/// and the bilinear sample's neighbour. 120 boxes of 23x23 px cost about
/// half a full-frame remap (measured 0.25–0.3 ms against 0.5 ms, one thread).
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
        TrackMethod::Refine => PoseConfig { huber_px: refine.huber_px, inlier_px: refine.inlier_px, ..pose.clone() },
        TrackMethod::Tracks => pose.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tracked pairs within `tol` px (rectified) of where `truth` projects their points.
    fn near_truth(cam: &CameraModel, pairs: &[Correspondence], truth: &Se3, tol: f64) -> usize {
        pairs
            .iter()
            .filter(|c| {
                let q = cam
                    .intrinsics()
                    .project(&truth.transform(&Vector3::new(c.x as f64, c.y as f64, c.z as f64)))
                    .unwrap();
                (q.x - c.u as f64).hypot(q.y - c.v as f64) < tol
            })
            .count()
    }

    /// Point buffers: OpenCV writes LK's results into them in place, and the header follows the count.
    #[test]
    fn point_buffers_are_written_in_place() {
        let mut b: PointBuf<f32> = PointBuf::new(8);
        b.set_len(5).unwrap();
        assert_eq!((b.mat.rows(), b.mat.cols(), b.mat.typ()), (5, 1, core::CV_32FC1));
        b.as_mut_slice().copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(*b.mat.at::<f32>(3).unwrap(), 4.0);
        b.ensure_in_place("test").unwrap();
        b.set_len(0).unwrap();
        assert!(b.as_slice().is_empty());
    }

    /// The first attempt at full resolution holds ordinary motion; a jump
    /// beyond its reach (9° from the prediction) is tracked again with the
    /// whole pyramid and found where the true pose puts the points.
    #[test]
    fn a_jump_beyond_full_resolution_is_tracked_with_the_pyramid() {
        use crate::geometry::tilt::Tilt;
        use crate::measure::reference::synthetic_reference;
        use crate::source::synthetic::render::Renderer;
        use crate::source::synthetic::SceneConfig;
        let cam = CameraModel::study();
        let renderer = Renderer::new(&cam, &SceneConfig::default());
        let cfg = TrackingConfig::default();
        let reference = synthetic_reference(&renderer, &crate::measure::orb::OrbConfig::default()).unwrap();
        let pose = |x: f64, y: f64| {
            let (r, t) = renderer.pose(&Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 });
            Se3::new(r, t)
        };
        // Seed with the reference's own features at the level pose.
        let pairs: Vec<Correspondence> = reference
            .pixels
            .iter()
            .zip(&reference.points)
            .map(|(px, p)| Correspondence { u: px[0], v: px[1], x: p[0], y: p[1], z: p[2], score: 1.0 })
            .collect();
        let mask = vec![true; pairs.len()];
        let frame_at = |x: f64, y: f64| {
            let mut f = vec![0u8; (cam.width * cam.height) as usize];
            renderer.render(
                &renderer.frame_params(Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 }, 0.0, 7, 2.0, 1),
                &mut f,
            );
            f
        };
        let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
        let mut tr = Tracker::new(&cfg, &reference, &cam).unwrap();
        tr.seed(&pairs, &mask, &pose(0.0, 0.0), None).unwrap();
        assert_eq!(tr.seeded_points(), cfg.max_tracks);

        // 0.6° from the prediction: full resolution is enough.
        let st = tr.track(&frame_at(0.6, -0.3), &pose(0.0, 0.0), &mut out).unwrap();
        assert!(!st.retried && !st.lost, "{st:?}");
        assert!(st.tracked >= 100, "{st:?}");
        assert!(near_truth(&cam, &out[..st.tracked], &pose(0.6, -0.3), 0.5) * 10 >= st.tracked * 9, "{st:?}");

        // 9° away: most points are beyond a window's reach at full resolution.
        let far = frame_at(9.0, 0.0);
        let st = tr.track(&far, &pose(0.0, 0.0), &mut out).unwrap();
        assert!(st.retried, "{st:?}");
        assert!(st.tracked >= cfg.min_tracks, "{st:?}");
        assert!(near_truth(&cam, &out[..st.tracked], &pose(9.0, 0.0), 0.5) * 10 >= st.tracked * 9, "{st:?}");

        // Without the full-resolution attempt: the same jump, tracked in one pass, no retry.
        let whole = TrackingConfig { first_levels: cfg.pyramid_levels, ..cfg.clone() };
        let mut tr = Tracker::new(&whole, &reference, &cam).unwrap();
        tr.seed(&pairs, &mask, &pose(0.0, 0.0), None).unwrap();
        let st = tr.track(&far, &pose(0.0, 0.0), &mut out).unwrap();
        assert!(!st.retried && st.tracked >= cfg.min_tracks, "{st:?}");
    }

    /// seed_points = "grid": the tracks are the tracker's own reference
    /// points, about as many as asked for whatever pairs the keyframe brings
    /// (none here), placed by the keyframe's pose; the demo's tracking settings
    /// (warped templates in rectified boxes) find them where the true pose
    /// puts them.
    #[test]
    fn grid_seeds_give_max_tracks_points_tracked_to_the_truth() {
        use crate::geometry::tilt::Tilt;
        use crate::measure::reference::synthetic_reference;
        use crate::source::synthetic::render::Renderer;
        use crate::source::synthetic::SceneConfig;
        let cam = CameraModel::study();
        let renderer = Renderer::new(&cam, &SceneConfig::default());
        let cfg = TrackingConfig {
            seed_points: SeedPoints::Grid,
            max_tracks: 250,
            window_px: 13,
            warp_templates: true,
            rectify_windows: true,
            fb_check: false,
            patch_error_factor: 2.0,
            ..TrackingConfig::default()
        };
        let reference = synthetic_reference(&renderer, &crate::measure::orb::OrbConfig::default()).unwrap();
        let pose = |x: f64, y: f64| {
            let (r, t) = renderer.pose(&Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 });
            Se3::new(r, t)
        };
        let mut tr = Tracker::new(&cfg, &reference, &cam).unwrap();
        assert!(!tr.is_seeded());
        tr.seed(&[], &[], &pose(1.0, 0.5), None).unwrap();
        // Weak cells are left out of the grid: a few less than asked for.
        assert!(tr.grid.len() * 10 >= cfg.max_tracks * 9, "the grid holds {} points", tr.grid.len());
        assert_eq!(tr.seeded_points(), tr.grid.len().min(cfg.max_tracks));
        let mut frame = vec![0u8; (cam.width * cam.height) as usize];
        let truth = pose(1.2, 0.4);
        renderer.render(
            &renderer.frame_params(Tilt { tilt_x_deg: 1.2, tilt_y_deg: 0.4, yaw_deg: 0.0 }, 0.0, 3, 2.0, 1),
            &mut frame,
        );
        let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
        let st = tr.track(&frame, &pose(1.0, 0.5), &mut out).unwrap();
        assert!(!st.lost && st.tracked * 10 >= tr.seeded_points() * 9, "{st:?}");
        let near = near_truth(&cam, &out[..st.tracked], &truth, 0.2);
        assert!(near * 100 >= st.tracked * 95, "{near} of {} within 0.2 px of the truth", st.tracked);

        // A prediction several pixels off: windows leave their 1-px-slack
        // boxes, the boxes move with them, and the tracks still land on the
        // truth at full resolution (no pyramid retry).
        let (tx, ty) = (2.6, 0.4);
        let truth = pose(tx, ty);
        let pred = pose(1.0, 0.5);
        let shift = tr.points.iter().map(|p| {
            let (a, b) = (tr.project(&pred, p).unwrap(), tr.project(&truth, p).unwrap());
            (a[0] - b[0]).hypot(a[1] - b[1])
        });
        let max_shift = shift.fold(0f32, f32::max);
        assert!(
            max_shift > BOX_SLACK_PX as f32 + 1.5,
            "the test wants a prediction beyond the box slack: {max_shift} px"
        );
        renderer.render(
            &renderer.frame_params(Tilt { tilt_x_deg: tx, tilt_y_deg: ty, yaw_deg: 0.0 }, 0.0, 4, 2.0, 1),
            &mut frame,
        );
        let st = tr.track(&frame, &pred, &mut out).unwrap();
        assert!(!st.lost && !st.retried && st.boxes_moved > 0, "{st:?}");
        assert!(st.tracked * 10 >= tr.seeded_points() * 9, "{st:?}");
        let near = near_truth(&cam, &out[..st.tracked], &truth, 0.2);
        assert!(
            near * 100 >= st.tracked * 95,
            "{near} of {} within 0.2 px of the truth after moving {} boxes (largest shift {max_shift} px)",
            st.tracked,
            st.boxes_moved
        );
    }
}
