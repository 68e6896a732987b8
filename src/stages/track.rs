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
//! Both check each track forward–backward. The point set is seeded by every
//! valid keyframe (its refined pose and its LM inliers, spread over a grid,
//! at most `max_tracks`). The keyframe policy (when the next frame must be a
//! keyframe) is in [`TrackingConfig`]; the capture stage applies it.

use crate::camera::{CameraModel, Intrinsics};
use crate::geometry::{Correspondence, Se3};
use crate::reference::ReferenceKeyframe;
use crate::stages::messages::MAX_CORRESPONDENCES;
use crate::stages::pose::{PoseConfig, PoseOutcome};
use anyhow::{ensure, Context, Result};
use nalgebra::{Matrix3, Vector3};
use opencv::core::{self, Mat, Point2f, Size, TermCriteria, Vector};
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
    /// LK of the keyframe's inliers (`max_tracks`, `window_px`, `pyramid_levels`, …), seeded per keyframe.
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
    /// A keyframe at least every this many frames.
    pub max_interval_frames: u32,
    /// Fewer good tracks (or pose inliers on a tracked frame) than this: the next frame is a keyframe.
    pub min_tracks: usize,
    /// Share of the 4x4 image grid holding inliers below this on a tracked frame: next frame keyframe.
    pub min_spread: f64,
    /// Reprojection RMS (px) above this on a tracked frame: next frame keyframe.
    pub max_rms_px: f64,
    /// Most points tracked (taken from the keyframe's inliers, spread over the image).
    pub max_tracks: usize,
    /// LK window, pixels (odd).
    pub window_px: i32,
    /// LK pyramid levels above full resolution (0 = full resolution only).
    pub pyramid_levels: i32,
    pub max_iterations: i32,
    pub epsilon_px: f64,
    /// Forward–backward disagreement above this (px): the track is dropped.
    pub fb_max_px: f32,
    /// Mean absolute patch difference (gray levels, after the gain fit) above this: dropped.
    pub max_patch_error: f32,
    /// The frame's gain against the reference outside this range: the view is not the platform (lost).
    pub min_gain: f64,
    pub max_gain: f64,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        TrackingConfig {
            enabled: true,
            method: TrackMethod::Refine,
            refine_points: 120,
            mode: TrackMode::Reference,
            prewarp: false,
            sensor_frames: true,
            max_interval_frames: 30,
            min_tracks: 40,
            min_spread: 0.5,
            max_rms_px: 1.0,
            max_tracks: 120,
            window_px: 9,
            pyramid_levels: 2,
            max_iterations: 20,
            epsilon_px: 0.01,
            fb_max_px: 0.5,
            max_patch_error: 16.0,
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
        if self.window_px < 5 || self.window_px % 2 == 0 {
            return Err(format!("tracking.window_px = {}: use an odd size of at least 5", self.window_px));
        }
        if !(0..=5).contains(&self.pyramid_levels) {
            return Err(format!("tracking.pyramid_levels = {}: use 0..=5", self.pyramid_levels));
        }
        if self.method == TrackMethod::Refine && !(8..=MAX_CORRESPONDENCES).contains(&self.refine_points) {
            return Err(format!("tracking.refine_points = {}: use 8..={MAX_CORRESPONDENCES}", self.refine_points));
        }
        if self.sensor_frames && self.prewarp {
            return Err("tracking: prewarp works on rectified frames: set sensor_frames = false with prewarp = true".into());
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
}

/// Grid for spreading the seeded points.
const SEED_GRID: (usize, usize) = (8, 6);

/// The tracker: all buffers allocated once (OpenCV reuses a Mat whose size
/// and type do not change), so a tracked frame allocates nothing on our side.
pub struct Tracker {
    cfg: TrackingConfig,
    k: Intrinsics,
    cam: CameraModel,
    ref_pose: Se3,
    k_mat: Matrix3<f64>,
    /// Reference image pixel → level plane (the inverse plane homography).
    h_ref_inv: Matrix3<f64>,
    width: i32,
    height: i32,
    reference: Mat,
    /// Pyramid of the reference itself (reference mode without prewarp).
    ref_pyr: Vector<Mat>,
    warped: Mat,
    adjusted: Mat,
    warp_m: Mat,
    tmpl_pyr: Vector<Mat>,
    frame_pyr: Vector<Mat>,
    /// frame mode: the previous frame's pyramid.
    prev_pyr: Vector<Mat>,
    /// 3D points of the seeded tracks, their reference pixels, and (frame mode) last positions.
    points: Vec<[f32; 3]>,
    ref_px: Vec<[f32; 2]>,
    last_px: Vec<[f32; 2]>,
    /// Index into `points` of each LK point of the current call.
    idx: Vec<u16>,
    p0: Vector<Point2f>,
    p1: Vector<Point2f>,
    pb: Vector<Point2f>,
    st: Vector<u8>,
    stb: Vector<u8>,
    er: Vector<f32>,
    erb: Vector<f32>,
    taken: Vec<bool>,
    seeded: bool,
}

fn plane_homography(k: &Matrix3<f64>, pose: &Se3) -> Matrix3<f64> {
    let r = pose.rot.matrix();
    k * Matrix3::from_columns(&[r.column(0).into_owned(), r.column(1).into_owned(), pose.t])
}

impl Tracker {
    pub fn new(cfg: &TrackingConfig, reference: &ReferenceKeyframe, cam: &CameraModel) -> Result<Self> {
        cfg.check().map_err(|e| anyhow::anyhow!("{e}"))?;
        let (w, h) = (reference.width as i32, reference.height as i32);
        ensure!(reference.image.len() == (w * h) as usize, "the reference keyframe carries no image to track against");
        let k = reference.intrinsics;
        let k_mat = k.matrix();
        let ref_pose = Se3::new(reference.plane.r_ref, reference.plane.t_ref);
        let h_ref_inv = plane_homography(&k_mat, &ref_pose).try_inverse().context("the reference plane is seen edge-on")?;
        let reference_mat = if cfg.sensor_frames {
            // The template in the sensor's geometry: the rectified reference distorted back.
            redistort(&reference.image, cam)?
        } else {
            Mat::new_rows_cols_with_data::<u8>(h, w, &reference.image)?.try_clone()?
        };
        let n = MAX_CORRESPONDENCES;
        let mut t = Tracker {
            cfg: cfg.clone(),
            k,
            cam: *cam,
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
            points: Vec::with_capacity(n),
            ref_px: Vec::with_capacity(n),
            last_px: Vec::with_capacity(n),
            idx: Vec::with_capacity(n),
            p0: Vector::with_capacity(n),
            p1: Vector::with_capacity(n),
            pb: Vector::with_capacity(n),
            st: Vector::with_capacity(n),
            stb: Vector::with_capacity(n),
            er: Vector::with_capacity(n),
            erb: Vector::with_capacity(n),
            taken: vec![false; n],
            seeded: false,
        };
        t.build_pyr_ref()?;
        Ok(t)
    }

    fn win(&self) -> Size {
        Size::new(self.cfg.window_px, self.cfg.window_px)
    }

    fn build_pyr_ref(&mut self) -> Result<()> {
        let win = self.win();
        // With the derivatives: LK then does not recompute them for the fixed template every frame.
        video::build_optical_flow_pyramid(&self.reference, &mut self.ref_pyr, win, self.cfg.pyramid_levels, true, core::BORDER_REFLECT_101, core::BORDER_CONSTANT, true)?;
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
        let q = if self.cfg.sensor_frames { self.cam.project_distorted(&c)? } else { self.k.project(&c)? };
        Some([q.x as f32, q.y as f32])
    }

    /// A tracked-image pixel as an undistorted (rectified) pixel.
    fn rectified(&self, u: f32, v: f32) -> [f32; 2] {
        if !self.cfg.sensor_frames {
            return [u, v];
        }
        let (x, y) = self.cam.undistort_normalized((u as f64 - self.k.cx) / self.k.fx, (v as f64 - self.k.cy) / self.k.fy);
        [(self.k.fx * x + self.k.cx) as f32, (self.k.fy * y + self.k.cy) as f32]
    }

    fn inside(&self, q: [f32; 2]) -> bool {
        let m = (self.cfg.window_px / 2 + 1) as f32;
        q[0] >= m && q[1] >= m && q[0] < self.width as f32 - m && q[1] < self.height as f32 - m
    }

    /// Seed from a keyframe: its refined pose, its pairs and the LM inlier
    /// mask; `image` is the keyframe's rectified image (needed in frame mode).
    /// Takes at most `max_tracks` inliers, spread over a grid.
    pub fn seed(&mut self, pairs: &[Correspondence], inliers: &[bool], pose: &Se3, image: Option<&[u8]>) -> Result<()> {
        self.points.clear();
        self.ref_px.clear();
        self.last_px.clear();
        self.seeded = false;
        let n = pairs.len().min(inliers.len()).min(self.taken.len());
        let (gc, gr) = SEED_GRID;
        let mut cells = [0u16; SEED_GRID.0 * SEED_GRID.1];
        self.taken[..n].fill(false);
        let cap = self.cfg.max_tracks;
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
                let p = [c.x, c.y, c.z];
                // The keyframe's refined position: where its pose puts the point.
                let Some(q) = self.project(pose, &p) else { continue };
                if !self.inside(q) {
                    continue;
                }
                // The reference pixel of the point: where the level pose puts it.
                let Some(rp) = self.project(&self.ref_pose, &p) else { continue };
                *cell += 1;
                self.taken[i] = true;
                self.points.push(p);
                self.ref_px.push(rp);
                self.last_px.push(q);
            }
            if self.points.len() == before {
                break;
            }
        }
        if self.cfg.mode == TrackMode::Frame {
            let img = image.context("frame-to-frame tracking needs the keyframe's image")?;
            let m = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, img)?;
            let win = self.win();
            video::build_optical_flow_pyramid(&m, &mut self.prev_pyr, win, self.cfg.pyramid_levels, false, core::BORDER_REFLECT_101, core::BORDER_CONSTANT, true)?;
        }
        self.seeded = !self.points.is_empty();
        Ok(())
    }

    /// Forget the seed (the next frames cannot be tracked until a keyframe seeds again).
    pub fn reset(&mut self) {
        self.points.clear();
        self.seeded = false;
    }

    /// Track the seeded points into `frame` (rectified, `width*height`
    /// bytes); `pred` is the predicted pose (the last one measured). Writes
    /// the good tracks as 2D–3D pairs into `out`.
    pub fn track(&mut self, frame: &[u8], pred: &Se3, out: &mut [Correspondence]) -> Result<TrackStats> {
        ensure!(frame.len() == (self.width * self.height) as usize, "track: frame size mismatch");
        let mut stats = TrackStats { gain: 1.0, ..Default::default() };
        if !self.seeded {
            stats.lost = true;
            return Ok(stats);
        }
        let frame_mat = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, frame)?;
        self.idx.clear();
        self.p0.clear();
        self.p1.clear();
        self.pb.clear();
        let reference_mode = self.cfg.mode == TrackMode::Reference;
        for i in 0..self.points.len() {
            let q = if reference_mode { self.project(pred, &self.points[i]) } else { Some(self.last_px[i]) };
            let Some(q) = q.filter(|&q| self.inside(q)) else { continue };
            let p0 = if !reference_mode || self.cfg.prewarp { q } else { self.ref_px[i] };
            self.idx.push(i as u16);
            self.p0.push(Point2f::new(p0[0], p0[1]));
            self.p1.push(Point2f::new(q[0], q[1]));
            // Backward starts from the forward result moved back by the predicted displacement (set below).
            self.pb.push(Point2f::new(p0[0], p0[1]));
        }
        stats.attempted = self.idx.len();
        if stats.attempted == 0 {
            stats.lost = true;
            return Ok(stats);
        }
        let win = self.win();
        let levels = self.cfg.pyramid_levels;
        if reference_mode {
            let (template, tmpl_pts): (&Mat, &Vector<Point2f>) = if self.cfg.prewarp {
                let m = plane_homography(&self.k_mat, pred) * self.h_ref_inv;
                for r in 0..3 {
                    for c in 0..3 {
                        *self.warp_m.at_2d_mut::<f64>(r as i32, c as i32)? = m[(r, c)];
                    }
                }
                imgproc::warp_perspective(&self.reference, &mut self.warped, &self.warp_m, Size::new(self.width, self.height), imgproc::INTER_LINEAR, core::BORDER_REPLICATE, core::Scalar::all(0.0))?;
                (&self.warped, &self.p0)
            } else {
                (&self.reference, &self.p0)
            };
            // Gain and offset of the frame against the template, from the
            // moments of small patches at the points (robust to the
            // prediction being a few pixels off).
            let (gain, offset, flat) = fit_gain_offset(template, tmpl_pts, &frame_mat, &self.p1)?;
            stats.gain = gain;
            stats.offset = offset;
            if flat || !(self.cfg.min_gain..=self.cfg.max_gain).contains(&gain) {
                stats.lost = true;
                return Ok(stats);
            }
            if self.cfg.prewarp {
                self.warped.convert_to(&mut self.adjusted, core::CV_8U, gain, offset)?;
                video::build_optical_flow_pyramid(&self.adjusted, &mut self.tmpl_pyr, win, levels, false, core::BORDER_REFLECT_101, core::BORDER_CONSTANT, true)?;
                video::build_optical_flow_pyramid(&frame_mat, &mut self.frame_pyr, win, levels, false, core::BORDER_REFLECT_101, core::BORDER_CONSTANT, true)?;
            } else {
                // The reference pyramid is fixed: bring the frame to the reference's photometry instead.
                frame_mat.convert_to(&mut self.adjusted, core::CV_8U, 1.0 / gain, -offset / gain)?;
                video::build_optical_flow_pyramid(&self.adjusted, &mut self.frame_pyr, win, levels, false, core::BORDER_REFLECT_101, core::BORDER_CONSTANT, true)?;
            }
        } else {
            video::build_optical_flow_pyramid(&frame_mat, &mut self.frame_pyr, win, levels, false, core::BORDER_REFLECT_101, core::BORDER_CONSTANT, true)?;
        }
        let tmpl: &Vector<Mat> = match (reference_mode, self.cfg.prewarp) {
            (true, true) => &self.tmpl_pyr,
            (true, false) => &self.ref_pyr,
            (false, _) => &self.prev_pyr,
        };
        let crit = TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, self.cfg.max_iterations, self.cfg.epsilon_px)?;
        video::calc_optical_flow_pyr_lk(tmpl, &self.frame_pyr, &self.p0, &mut self.p1, &mut self.st, &mut self.er, win, levels, crit, video::OPTFLOW_USE_INITIAL_FLOW, 1e-4)?;
        // Backward: from the forward result, minus the displacement the prediction assumed.
        for j in 0..self.idx.len() {
            let (a, b) = (self.p0.get(j)?, self.p1.get(j)?);
            let guess = if reference_mode && !self.cfg.prewarp {
                let q = self.project(pred, &self.points[self.idx[j] as usize]).unwrap_or([b.x, b.y]);
                Point2f::new(b.x - (q[0] - a.x), b.y - (q[1] - a.y))
            } else {
                b
            };
            self.pb.set(j, guess)?;
        }
        video::calc_optical_flow_pyr_lk(&self.frame_pyr, tmpl, &self.p1, &mut self.pb, &mut self.stb, &mut self.erb, win, levels, crit, video::OPTFLOW_USE_INITIAL_FLOW, 1e-4)?;
        let fb2 = self.cfg.fb_max_px * self.cfg.fb_max_px;
        let mut n = 0usize;
        let mut keep = 0usize;
        for j in 0..self.idx.len() {
            let i = self.idx[j] as usize;
            let (a, b, c) = (self.p0.get(j)?, self.p1.get(j)?, self.pb.get(j)?);
            let ok = self.st.get(j)? == 1
                && self.stb.get(j)? == 1
                && (c.x - a.x).powi(2) + (c.y - a.y).powi(2) <= fb2
                && self.er.get(j)? <= self.cfg.max_patch_error
                && self.inside([b.x, b.y]);
            if !ok {
                continue;
            }
            if n < out.len() {
                let p = self.points[i];
                let [u, v] = self.rectified(b.x, b.y);
                out[n] = Correspondence { u, v, x: p[0], y: p[1], z: p[2], score: 1.0 };
                n += 1;
            }
            if !reference_mode {
                // Frame mode keeps only the tracks that survived, at their new positions.
                self.points[keep] = self.points[i];
                self.ref_px[keep] = self.ref_px[i];
                self.last_px[keep] = [b.x, b.y];
                keep += 1;
            }
        }
        if !reference_mode {
            self.points.truncate(keep);
            self.ref_px.truncate(keep);
            self.last_px.truncate(keep);
            std::mem::swap(&mut self.prev_pyr, &mut self.frame_pyr);
            self.seeded = keep > 0;
        }
        stats.tracked = n;
        Ok(stats)
    }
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

/// Gain and offset mapping the template's photometry onto the frame's
/// (frame ≈ gain · template + offset), by matching mean and standard
/// deviation over 9x9 patches (every other pixel) around the points. `flat`:
/// the frame has no texture there (a covered lens, a blank view).
fn fit_gain_offset(tmpl: &impl MatTraitConst, tp: &Vector<Point2f>, frame: &impl MatTraitConst, fp: &Vector<Point2f>) -> Result<(f64, f64, bool)> {
    let (w, h) = (tmpl.cols(), tmpl.rows());
    let tb = tmpl.data_bytes()?;
    let fb = frame.data_bytes()?;
    let (ts, fs) = (tmpl.step1(0)?, frame.step1(0)?);
    let (mut n, mut st, mut st2, mut sf, mut sf2) = (0f64, 0f64, 0f64, 0f64, 0f64);
    for j in 0..tp.len().min(fp.len()) {
        let (a, b) = (tp.get(j)?, fp.get(j)?);
        let (ax, ay, bx, by) = (a.x.round() as i32, a.y.round() as i32, b.x.round() as i32, b.y.round() as i32);
        for dy in (-4..=4).step_by(2) {
            for dx in (-4..=4).step_by(2) {
                let (x0, y0, x1, y1) = (ax + dx, ay + dy, bx + dx, by + dy);
                if x0 < 0 || y0 < 0 || x0 >= w || y0 >= h || x1 < 0 || y1 < 0 || x1 >= w || y1 >= h {
                    continue;
                }
                let t = tb[y0 as usize * ts + x0 as usize] as f64;
                let f = fb[y1 as usize * fs + x1 as usize] as f64;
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
    refiner: crate::stages::refine::KeyframeRefiner,
    sensor: Option<(crate::stages::undistort::RegionRectifier, Vec<u8>)>,
    k: Intrinsics,
    /// Half side (px) of the box rectified around each point's prediction:
    /// the LK window, its derivatives' border, and room to move.
    half_box: i32,
}

/// Pixels beyond the LK window's half that a point's box covers: LK's
/// steps from the prediction (a tracked frame starts within a pixel or two)
/// and the bilinear sample's neighbour. 120 boxes of 23x23 px cost about
/// half a full-frame remap (measured 0.25–0.3 ms against 0.5 ms, one thread).
const BOX_MARGIN_PX: i32 = 4;

impl Follower {
    /// `refine`: the `[refine]` settings (its grid size replaced by `refine_points`).
    pub fn new(cfg: &TrackingConfig, refine: &crate::stages::refine::RefineConfig, reference: &ReferenceKeyframe, cam: &CameraModel) -> Result<Self> {
        Ok(match cfg.method {
            TrackMethod::Refine => {
                let rc = tracked_refine_config(cfg, refine);
                let sensor = match cfg.sensor_frames {
                    true => {
                        let und = crate::stages::undistort::Undistorter::new(cam)?;
                        Some((crate::stages::undistort::RegionRectifier::new(&und)?, vec![0u8; und.pixels()]))
                    }
                    false => None,
                };
                let refiner = crate::stages::refine::KeyframeRefiner::new(reference, cam, &rc)?;
                Follower::Refine(Box::new(RefineFollower { refiner, sensor, k: cam.intrinsics(), half_box: rc.window_px / 2 + BOX_MARGIN_PX }))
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
                    Some((rectifier, buf)) => {
                        // Only the windows the refiner reads, around where the prediction puts its points.
                        let h = f.half_box;
                        for (_, p) in f.refiner.reference_points() {
                            let c = pred.rot * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + pred.t;
                            if let Some(q) = f.k.project(&c) {
                                let (u, v) = (q.x.round() as i32, q.y.round() as i32);
                                rectifier.apply_box(frame, buf, u - h, v - h, u + h + 1, v + h + 1);
                            }
                        }
                        buf
                    }
                };
                let r = &mut f.refiner;
                let st = r.refine(rect, pred, out)?;
                let cfg = r.config();
                // Too little of the platform where the prediction puts it: lost (a keyframe must find it).
                let hidden = st.tracked < cfg.min_points || (st.tracked as f64) < cfg.min_coverage * st.attempted as f64;
                Ok(TrackStats { attempted: st.attempted, tracked: if st.lost || hidden { 0 } else { st.tracked }, gain: st.gain, offset: st.offset, lost: st.lost || hidden })
            }
        }
    }
}

/// The refiner's settings for tracked frames: `[refine]` with `refine_points`
/// points and no backward check on its own (the pose stage's robust LM and
/// the photometric check stand in; "auto" needs an LM in the loop).
pub fn tracked_refine_config(cfg: &TrackingConfig, refine: &crate::stages::refine::RefineConfig) -> crate::stages::refine::RefineConfig {
    let mut r = refine.clone();
    r.points = cfg.refine_points;
    r.min_points = r.min_points.min(cfg.refine_points / 2).max(8);
    if r.fb_check == crate::stages::refine::FbCheck::Auto {
        r.fb_check = crate::stages::refine::FbCheck::Never;
    }
    r
}

/// The pose stage's `[pose]` for tracked frames: with method = "refine" the
/// pairs are LK-precise, so the refinement's tight Huber kernel and inlier
/// limit replace `[pose]`'s (sized for ORB's pixel-level noise).
pub fn tracked_pose_config(cfg: &TrackingConfig, refine: &crate::stages::refine::RefineConfig, pose: &PoseConfig) -> PoseConfig {
    match cfg.method {
        TrackMethod::Refine => PoseConfig { huber_px: refine.huber_px, inlier_px: refine.inlier_px, ..pose.clone() },
        TrackMethod::Tracks => pose.clone(),
    }
}

/// The track stage loop: tracked frames ("rect_track") → tracked 2D–3D pairs
/// ("matches", merged with the match stage's) for the pose stage. Seeds and
/// poses come back from the pose stage ("seed"), taken without waiting
/// whenever a frame arrives: the stage blocks on its frames only. Every frame
/// received goes on to the pose stage (lost tracks as an empty set, which the
/// pose stage refuses as invalid), so the accounting stays exact.
pub fn run(
    shared: &super::Shared,
    links: &crate::rt::channel::Links,
    cfg: &TrackingConfig,
    refine: &crate::stages::refine::RefineConfig,
    reference: &ReferenceKeyframe,
    cam: &CameraModel,
    handoffs: &super::ReferenceHandoffs,
    barrier: &std::sync::Barrier,
) -> Result<super::StageReport> {
    use super::messages::{DropReason, MatchSet, Seed, STAGE_TRACK, STAGE_UNDISTORT};
    use nalgebra::Rotation3;
    let (_node, rx, seeds, tx, mut tracker) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("track")?;
        let rx = links.frames_rx(&node, "rect_track")?;
        let seeds = links.rx::<Seed>(&node, "seed")?;
        let tx = links.merged_tx::<MatchSet>(&node, "matches")?;
        let tracker = Follower::new(cfg, refine, reference, cam)?;
        Ok((node, rx, seeds, tx, tracker))
    })?;
    let mut report = super::StageReport::new(STAGE_TRACK);
    let len = (reference.width * reference.height) as usize;
    // The newest pose measured, and the seq it belongs to.
    let mut pose: Option<(u64, Se3)> = None;
    // Seq of the keyframe the tracks were seeded from (0: not seeded yet).
    let mut seeded_from: u64 = 0;
    // The reference epoch of the tracker's template and of its tracks.
    let mut epoch = shared.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    while let Some(input) = super::next_input(&rx, shared, STAGE_TRACK, STAGE_UNDISTORT)? {
        let mut hdr = *input.user_header();
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let t_in = report.arrive(&mut hdr, STAGE_UNDISTORT);
        // The first frame of a new reference epoch: change over to a tracker
        // built on the new reference (off this thread). It has no tracks yet:
        // the epoch's first frame is a keyframe, whose seed brings them.
        if hdr.ref_epoch != epoch {
            if let Some(new) = handoffs.tracker.take(hdr.ref_epoch) {
                handoffs.tracker.retire(std::mem::replace(&mut tracker, new));
                epoch = hdr.ref_epoch;
                pose = None;
            }
        }
        // Take every seed / pose that came back meanwhile: the newest pose is
        // the prediction; a keyframe's seed re-seeds the tracks even when
        // tracked frames captured after it were measured first.
        while let Some(s) = seeds.recv(std::time::Duration::ZERO)? {
            let seed: &Seed = &s;
            if seed.ref_epoch != epoch {
                continue; // measured against another reference: its points and pose are not this tracker's
            }
            let r = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_row_slice(&seed.rot));
            let p = Se3::new(r, nalgebra::Vector3::from_row_slice(&seed.t));
            if pose.is_none_or(|(seq, _)| seed.seq > seq) {
                pose = Some((seed.seq, p));
            }
            if seed.count > 0 && seed.seq > seeded_from {
                let all = [true; MAX_CORRESPONDENCES];
                let n = (seed.count as usize).min(MAX_CORRESPONDENCES);
                tracker.seed(&seed.pairs[..n], &all[..n], &p, None)?;
                seeded_from = seed.seq;
            }
        }
        let why = super::unusable_image(shared, STAGE_TRACK, &hdr, t_in, input.payload().len(), len).or((hdr.ref_epoch != epoch).then_some(DropReason::ReferenceSwap));
        if let Some(why) = why {
            super::forward_drop(&tx, shared, &hdr, why)?;
            continue;
        }
        let mut out = tx.loan_zeroed()?;
        let set: &mut MatchSet = out.payload_mut();
        let stats = match pose {
            Some((_, p)) if tracker.is_seeded() => tracker.follow(input.payload(), &p, &mut set.pairs)?,
            Some(_) => TrackStats { lost: true, ..Default::default() },
            None => TrackStats { lost: true, ..Default::default() },
        };
        drop(input);
        // Ask for a keyframe, unless one newer than the seed is already on its
        // way (at start-up, or while a requested keyframe is being measured):
        // it will seed the tracks, or ask again itself if it fails.
        let keyframe_on_its_way = hdr.key_seq > seeded_from && hdr.seq < hdr.key_seq + super::KEYFRAME_REISSUE_FRAMES;
        if (stats.lost || stats.tracked < cfg.min_tracks) && !keyframe_on_its_way {
            shared.want_keyframe_after(hdr.seq);
        }
        set.count = stats.tracked as u32;
        set.raw_matches = stats.attempted as u32;
        set.features = stats.attempted as u32;
        report.depart(&mut hdr);
        set.hdr = hdr;
        if !tx.delivered(out.send())? {
            shared.accounting.dropped(DropReason::Overrun);
        }
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, STAGE_TRACK);
    Ok(report.closed())
}
