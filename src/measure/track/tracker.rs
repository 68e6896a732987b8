//! The `Tracker` (method = "tracks"): its state and every buffer, allocated
//! once from the reference (the template in the tracked geometry, the grid
//! of `seed_points = "grid"`), and the projections between the platform and
//! the tracked image. Seeding is in `seed.rs`, a tracked frame in
//! `track_frame.rs` and the files it calls.

use super::lk_passes::within_image;
use super::point_buf::PointBuf;
use super::{SeedPoints, TrackingConfig};
use crate::camera::{CameraModel, Intrinsics};
use crate::geometry::Se3;
use crate::measure::error::{ensure, MeasureError, Result};
use crate::measure::lk_frame::FullRes;
use crate::measure::refine::plane_homography;
use crate::messages::Correspondence;
use crate::messages::MAX_CORRESPONDENCES;
use crate::reference::ReferenceKeyframe;
use nalgebra::{Matrix3, Vector3};
use opencv::core::{self, Mat, Point2f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{imgproc, video};

/// The tracker: all buffers allocated once (OpenCV reuses a Mat whose size
/// and type do not change), so a tracked frame allocates nothing on our side
/// and little inside OpenCV (tests/opencv_alloc.rs counts it).
pub struct Tracker {
    pub(super) cfg: TrackingConfig,
    pub(super) k: Intrinsics,
    pub(super) cam: CameraModel,
    /// Points are tracked in the sensor geometry (sensor_frames without rectify_windows).
    pub(super) sensor_geometry: bool,
    /// rectify_windows: the boxes LK reads of each sensor frame, rectified.
    pub(super) rectifier: Option<crate::measure::undistort::WindowRectifier>,
    pub(super) ref_pose: Se3,
    pub(super) k_mat: Matrix3<f64>,
    /// Reference image pixel → level plane (the inverse plane homography).
    pub(super) h_ref_inv: Matrix3<f64>,
    pub(super) width: i32,
    pub(super) height: i32,
    pub(super) reference: Mat,
    /// Pyramid of the reference itself, with derivatives (reference mode without prewarp).
    pub(super) ref_pyr: Vector<Mat>,
    pub(super) warped: Mat,
    pub(super) adjusted: Mat,
    pub(super) warp_m: Mat,
    /// prewarp: the warped, adjusted reference's pyramid (with derivatives).
    pub(super) tmpl_pyr: Vector<Mat>,
    /// The frame's pyramid with derivatives, when more than full resolution is tracked.
    pub(super) frame_pyr: Vector<Mat>,
    /// frame mode: the previous frame's pyramid (with derivatives).
    pub(super) prev_pyr: Vector<Mat>,
    /// The frame at full resolution (the first LK attempt reads only this).
    pub(super) full: FullRes,
    /// warp_templates: the tile a track's template is warped into
    /// (`tile`×`tile` px, row-major; scratch, only its window is kept) and
    /// every track's window values, gradients and normal matrix for our LK
    /// (`lk::TemplateWindows`).
    pub(super) tile_buf: Vec<u8>,
    pub(super) tile: i32,
    pub(super) windows: crate::measure::lk::TemplateWindows,
    /// warp_templates with rectify_windows: each track's own box of the
    /// rectified frame (`box_side`² px at `boxes[j·box_stride..]`, row-major)
    /// and the box's top-left pixel in the frame. All our LK reads.
    pub(super) boxes: Vec<u8>,
    pub(super) box_side: usize,
    pub(super) box_stride: usize,
    pub(super) box_at: Vec<[usize; 2]>,
    /// Per track: d(reference pixel)/d(platform x, y) (fixed per seed), and
    /// this frame's frame → reference affine (2x2, row-major).
    pub(super) ref_jac: Vec<[f64; 4]>,
    pub(super) affine: Vec<[f32; 4]>,
    /// The affine each tile was last warped with (NaN: not warped for this seed).
    pub(super) tile_affine: Vec<[f32; 4]>,
    /// The tracks' reference pixels (where the level pose puts their
    /// points), as LK points: the template positions without warped tiles,
    /// the gain fit's, the tiles' sampling centres.
    pub(super) ref_pt: Vec<Point2f>,
    /// One LK object for every call (calcOpticalFlowPyrLK would create one per call).
    pub(super) lk: opencv::core::Ptr<video::SparsePyrLKOpticalFlow>,
    /// 3D points of the seeded tracks and (frame mode) their last positions.
    pub(super) points: Vec<[f32; 3]>,
    pub(super) last_px: Vec<[f32; 2]>,
    /// Per point of the current frame: where the prediction puts it, and
    /// whether it is inside the image (only those are tried and kept).
    pub(super) pred_px: Vec<Point2f>,
    pub(super) live: Vec<bool>,
    /// The tracks the last frame refused, and why.
    pub(super) refused: super::Refusals,
    /// Template positions, forward results, backward results.
    pub(super) p0: PointBuf<Point2f>,
    pub(super) p1: PointBuf<Point2f>,
    pub(super) pb: PointBuf<Point2f>,
    pub(super) st: PointBuf<u8>,
    pub(super) stb: PointBuf<u8>,
    pub(super) er: PointBuf<f32>,
    pub(super) erb: PointBuf<f32>,
    pub(super) taken: Vec<bool>,
    /// seed_points = "grid": the platform points to track (picked once from
    /// the reference; u, v their reference pixels), all usable.
    pub(super) grid: Vec<Correspondence>,
    pub(super) grid_mask: Vec<bool>,
    /// The good tracks' patch errors (the relative photometric check's median).
    pub(super) errs: Vec<f32>,
    pub(super) seeded: bool,
}

/// Platform step (metres) of the numerical Jacobians: a fraction of a pixel here.
const JAC_STEP_M: f64 = 1e-4;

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
/// it, up to BOX_MOVES (lk_passes.rs) times a frame. 1 px keeps the box at
/// 16x16 for the 13-px window (256 px, against 361 for the 19-px boxes of
/// OpenCV's LK in one frame-sized buffer, where a window that moved beyond
/// its box read pixels of older frames).
pub(super) const BOX_SLACK_PX: usize = 1;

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
        cfg.check().map_err(MeasureError::config("tracking"))?;
        let (w, h) = (reference.width as i32, reference.height as i32);
        ensure!(reference.image.len() == (w * h) as usize, MeasureError::NoReferenceImage { purpose: "track against" });
        let k = reference.intrinsics;
        let k_mat = k.matrix();
        let ref_pose = Se3::new(reference.plane.r_ref, reference.plane.t_ref);
        let h_ref_inv = plane_homography(&k_mat, &ref_pose).try_inverse().ok_or(MeasureError::PlaneEdgeOn)?;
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
            MeasureError::DoesNotFit {
                key: "tracking.window_px",
                problem: format!("tracking: window_px = {} does not fit a {w}x{h} image", cfg.window_px)
            }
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
            refused: Default::default(),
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
                MeasureError::TooFewPoints {
                    part: "tracking",
                    what: "good-to-track points for seed_points = \"grid\"",
                    found: points.len(),
                    need: cfg.min_tracks,
                    hint: "check the platform extent, the lighting and the focus, or lower tracking.min_tracks"
                }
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
    pub(super) fn jacobian(&self, pose: &Se3, p: &[f32; 3]) -> Option<[f64; 4]> {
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

    pub(super) fn win(&self) -> Size {
        Size::new(self.cfg.window_px, self.cfg.window_px)
    }

    fn build_pyr_ref(&mut self) -> Result<()> {
        // With the derivatives: LK then does not recompute them for the fixed template every frame.
        let win = self.win();
        lk_pyramid(&self.reference, &mut self.ref_pyr, win, self.cfg.pyramid_levels, true)
    }

    pub fn config(&self) -> &TrackingConfig {
        &self.cfg
    }

    /// The tracks the last tracked frame refused, and why.
    pub fn refused(&self) -> &super::Refusals {
        &self.refused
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
    pub(super) fn project(&self, pose: &Se3, p: &[f32; 3]) -> Option<[f32; 2]> {
        let c = pose.transform(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        let q = if self.sensor_geometry { self.cam.project_distorted(&c)? } else { self.k.project(&c)? };
        Some([q.x as f32, q.y as f32])
    }

    /// A tracked-image pixel as an undistorted (rectified) pixel.
    pub(super) fn rectified(&self, u: f32, v: f32) -> [f32; 2] {
        if !self.sensor_geometry {
            return [u, v];
        }
        // The inverse of `project`'s lens, as ORB's keypoints are undistorted.
        let (x, y) = crate::measure::undistort::SensorGeometry::new(&self.cam).rectify_pixel(u, v);
        [x, y]
    }

    pub(super) fn inside(&self, q: [f32; 2]) -> bool {
        within_image(q, self.cfg.window_px, self.width, self.height)
    }

    /// The per-point buffers hold `n` points (their headers change only here).
    pub(super) fn set_point_count(&mut self, n: usize) -> Result<()> {
        self.p0.set_len(n)?;
        self.p1.set_len(n)?;
        self.pb.set_len(n)?;
        self.st.set_len(n)?;
        self.stb.set_len(n)?;
        self.er.set_len(n)?;
        self.erb.set_len(n)
    }
}

/// The image pyramid LK tracks on, with its derivatives (so LK does not
/// compute them again), reflected at the image's edges; `reuse`: the levels
/// may be headers on `img` (it must outlive `pyr`'s use).
pub(super) fn lk_pyramid(
    img: &impl core::ToInputArray,
    pyr: &mut Vector<Mat>,
    win: Size,
    levels: i32,
    reuse: bool,
) -> Result<()> {
    video::build_optical_flow_pyramid(
        img,
        pyr,
        win,
        levels,
        true,
        core::BORDER_REFLECT_101,
        core::BORDER_CONSTANT,
        reuse,
    )?;
    Ok(())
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
