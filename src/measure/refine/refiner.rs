//! The keyframe refiner: the reference's good-to-track points, picked once,
//! and every buffer a keyframe's refinement needs, allocated at construction
//! (OpenCV reuses a Mat whose size and type do not change). The passes over a
//! keyframe are in `passes.rs`, the template tiles in `warp.rs`.

use super::photometry::highpass;
use super::{pick_points, plane_homography, RefineConfig};
use crate::camera::CameraModel;
use crate::geometry::Se3;
use crate::measure::error::{ensure, MeasureError, Result};
use crate::reference::ReferenceKeyframe;
use nalgebra::Matrix3;
use opencv::core::{self, Mat, Point2f, Scalar, Size, Vector};
use opencv::prelude::*;

/// What one `refine` call found.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RefineStats {
    /// Points the initial pose puts inside the frame (tried).
    pub attempted: usize,
    /// Points written out.
    pub tracked: usize,
    /// The forward–backward check ran, and what it dropped.
    pub fb_checked: bool,
    pub fb_rejected: usize,
    /// Dropped by the photometric check (`patch_error_factor`, `max_patch_error`).
    pub patch_rejected: usize,
    /// The frame's median patch difference over its tracked points (gray levels; 0 when not computed).
    pub median_patch_error: f32,
    /// The frame's photometry against the warped reference: frame ≈ gain·ref + offset.
    pub gain: f64,
    pub offset: f64,
    /// The view does not look like the platform (flat, or an implausible gain): nothing tracked.
    pub lost: bool,
}
/// Pixels around each tile's LK window: the template's derivatives, and the
/// backward pass's reads while it is within a pixel of home, stay inside the
/// tile (a backward track that wanders farther fails the check anyway).
const TILE_PAD: i32 = 1;
/// The refiner: the reference's good-to-track points and every buffer one
/// keyframe needs. Owns copies of what it needs from the reference, so it
/// can live in a stage thread of its own.
///
/// The template is not the whole reference warped into the frame but a
/// mosaic of small tiles, one per point, each holding the reference warped by
/// the pose's homography around where the pose puts the point: the same
/// pixels LK reads of a whole warped image, at a third of the cost.
pub struct KeyframeRefiner {
    pub(super) cfg: RefineConfig,
    pub(super) k_mat: Matrix3<f64>,
    /// Reference pixel → level-plane coordinates (inverse plane homography).
    pub(super) h_ref_inv: Matrix3<f64>,
    pub(super) width: i32,
    pub(super) height: i32,
    /// What the tiles are sampled from: the rectified reference, high-passed when configured.
    pub(super) reference: Vec<u8>,
    /// Reference pixel and platform point of each picked point.
    pub(super) ref_px: Vec<[f64; 2]>,
    pub(super) points: Vec<[f32; 3]>,
    /// Per point: pixel count, sum and sum of squares of its LK window in
    /// the reference (every other pixel), for the gain fit.
    pub(super) ref_moments: Vec<[f64; 3]>,
    /// Tile side (px) and tiles per mosaic row.
    pub(super) tile: i32,
    pub(super) tiles_per_row: i32,
    /// The template: one tile per attempted point, frame-sized (LK wants both
    /// images of one size); levels > 0 only (levels = 0: `tmpl_full.img`).
    pub(super) mosaic: Mat,
    /// The frame high-passed (only with `highpass_px`), and the blur it needs.
    pub(super) frame_hp: Mat,
    pub(super) frame_lo: Mat,
    pub(super) tmpl_pyr: Vector<Mat>,
    /// levels = 0: the mosaic in a bordered buffer and its Scharr
    /// derivatives computed only in the windows LK reads (`[img, deriv]`
    /// as LK's one-level template pyramid), instead of a pyramid built
    /// with the derivatives of the whole frame-sized mosaic, most of which LK never reads.
    pub(super) tmpl_full: Option<crate::measure::lk_frame::FullRes>,
    pub(super) frame_pyr: Vector<Mat>,
    /// The last `refine`'s stats, while its forward tracks may still be checked backward.
    pub(super) last: Option<RefineStats>,
    /// Index into `points` of each LK point of the current call.
    pub(super) idx: Vec<u16>,
    /// Gain and offset of each attempted point's tile, and the scratch of their fit.
    pub(super) photometry: Vec<(f32, f32)>,
    pub(super) windows: Vec<[f32; 3]>,
    pub(super) scratch: Vec<f32>,
    /// Tile centres (template points), predicted and tracked frame points, backward results.
    pub(super) centre: Vector<Point2f>,
    pub(super) pred: Vec<Point2f>,
    pub(super) p1: Vector<Point2f>,
    pub(super) pb: Vector<Point2f>,
    pub(super) st: Vector<u8>,
    pub(super) stb: Vector<u8>,
    pub(super) er: Vector<f32>,
}
impl KeyframeRefiner {
    /// Pick the points on the reference platform and allocate every buffer.
    /// `cam` is the camera the keyframes are rectified with: it must be the
    /// reference's.
    pub fn new(reference: &ReferenceKeyframe, cam: &CameraModel, cfg: &RefineConfig) -> Result<Self> {
        cfg.check().map_err(MeasureError::config("refine"))?;
        let (w, h) = (reference.width as i32, reference.height as i32);
        ensure!(
            reference.image.len() == (w * h) as usize,
            MeasureError::NoReferenceImage { purpose: "refine against" }
        );
        ensure!(
            cam.width == reference.width && cam.height == reference.height,
            MeasureError::CameraMismatch {
                part: "refine",
                camera: [cam.width, cam.height],
                reference: [reference.width, reference.height]
            }
        );
        let k = reference.intrinsics;
        let ki = cam.intrinsics();
        ensure!(
            (k.fx - ki.fx).abs() < 1e-6 * k.fx
                && (k.fy - ki.fy).abs() < 1e-6 * k.fy
                && (k.cx - ki.cx).abs() < 1e-6
                && (k.cy - ki.cy).abs() < 1e-6,
            MeasureError::IntrinsicsMismatch { part: "refine" }
        );
        let k_mat = k.matrix();
        let ref_pose = Se3::new(reference.plane.r_ref, reference.plane.t_ref);
        let h_ref_inv = plane_homography(&k_mat, &ref_pose).try_inverse().ok_or(MeasureError::PlaneEdgeOn)?;
        let rect = Mat::new_rows_cols_with_data::<u8>(h, w, &reference.image)?.try_clone()?;
        let (ref_px, points) =
            pick_points(&rect, reference, cfg.points, cfg.window_px / 2 + 3 + cfg.highpass_px / 2, cfg.min_quality)?;
        ensure!(
            ref_px.len() >= cfg.min_points,
            MeasureError::TooFewPoints {
                part: "refine",
                what: "good-to-track points",
                found: ref_px.len(),
                need: cfg.min_points,
                hint: "check the platform extent, the lighting and the focus, or lower refine.min_points (refine.enabled = false measures from ORB alone)"
            }
        );
        let source = if cfg.highpass_px > 0 {
            // High-passed once, in the reference's own geometry; the warp
            // barely changes scale, so it matches the high-passed frame.
            let (mut lo, mut hp) = (Mat::default(), Mat::default());
            highpass(&rect, &mut lo, &mut hp, cfg.highpass_px)?;
            hp.data_bytes()?.to_vec()
        } else {
            reference.image.clone()
        };
        let r = cfg.window_px / 2;
        let ref_moments = ref_px
            .iter()
            .map(|p| {
                let (mut m, (x, y)) = ([0f64; 3], (p[0] as i32, p[1] as i32));
                for dy in (-r..=r).step_by(2) {
                    for dx in (-r..=r).step_by(2) {
                        // Points are picked a window and more inside the image.
                        let t = source[((y + dy) * w + x + dx) as usize] as f64;
                        m[0] += 1.0;
                        m[1] += t;
                        m[2] += t * t;
                    }
                }
                m
            })
            .collect();
        let n = ref_px.len();
        // Coarser pyramid levels halve the tile: it must still hold the window there.
        let tile = (cfg.window_px + 2 * TILE_PAD) << cfg.levels;
        // LK wants template and frame of one size: the mosaic is frame-sized.
        let tiles_per_row = w / tile;
        let capacity = (tiles_per_row * (h / tile)).max(0) as usize;
        ensure!(
            n <= capacity,
            MeasureError::DoesNotFit {
                key: "refine.points",
                problem: format!("refine: {n} points of {tile}x{tile} px tiles do not fit a {w}x{h} template mosaic ({capacity} do): lower refine.points, refine.window_px or refine.levels")
            }
        );
        Ok(KeyframeRefiner {
            cfg: cfg.clone(),
            k_mat,
            h_ref_inv,
            width: w,
            height: h,
            reference: source,
            ref_px,
            points,
            tile,
            tiles_per_row,
            ref_moments,
            // levels = 0 warps into `tmpl_full` instead.
            mosaic: if cfg.levels == 0 {
                Mat::default()
            } else {
                Mat::new_rows_cols_with_default(h, w, core::CV_8U, Scalar::all(0.0))?
            },
            frame_hp: Mat::new_rows_cols_with_default(h, w, core::CV_8U, Scalar::all(0.0))?,
            frame_lo: Mat::new_rows_cols_with_default(h, w, core::CV_8U, Scalar::all(0.0))?,
            tmpl_pyr: Vector::new(),
            tmpl_full: if cfg.levels == 0 {
                Some(crate::measure::lk_frame::FullRes::new(w, h, cfg.window_px + 1)?)
            } else {
                None
            },
            frame_pyr: Vector::new(),
            last: None,
            idx: Vec::with_capacity(n),
            photometry: Vec::with_capacity(n),
            windows: Vec::with_capacity(n),
            scratch: Vec::with_capacity(n),
            centre: Vector::with_capacity(n),
            pred: Vec::with_capacity(n),
            p1: Vector::with_capacity(n),
            pb: Vector::with_capacity(n),
            st: Vector::with_capacity(n),
            stb: Vector::with_capacity(n),
            er: Vector::with_capacity(n),
        })
    }

    pub fn config(&self) -> &RefineConfig {
        &self.cfg
    }

    /// Points picked on the reference platform.
    pub fn point_count(&self) -> usize {
        self.points.len()
    }

    /// Reference pixel and platform point (metres, z = 0) of each picked point.
    pub fn reference_points(&self) -> impl Iterator<Item = ([f64; 2], [f32; 3])> + '_ {
        self.ref_px.iter().copied().zip(self.points.iter().copied())
    }

    pub(super) fn win(&self) -> Size {
        Size::new(self.cfg.window_px, self.cfg.window_px)
    }

    /// Where tile `j`'s template point is in the mosaic.
    pub(super) fn tile_centre(&self, j: usize) -> Point2f {
        let (tx, ty) = (j as i32 % self.tiles_per_row, j as i32 / self.tiles_per_row);
        let half = self.tile / 2;
        Point2f::new((tx * self.tile + half) as f32, (ty * self.tile + half) as f32)
    }
}
