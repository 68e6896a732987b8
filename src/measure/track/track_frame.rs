//! One tracked frame, `Tracker::track`: every seeded point predicted from the
//! last pose, what LK reads rectified (with `rectify_windows`), the frame's
//! gain and offset fitted, the LK passes (full resolution first, the pyramid
//! when that fails, our LK over warped tiles with `warp_templates`), and the
//! tracks that pass the checks written out as 2D–3D pairs.

use super::gain::fit_gain_offset;
use super::lk_passes::TileFrame;
use super::templates::rectify_box;
use super::{TrackMode, Tracker};
use crate::geometry::Se3;
use crate::measure::error::{ensure, MeasureError, Result};
use crate::measure::refine::plane_homography;
use crate::messages::Correspondence;
use opencv::core::{self, Mat, Point2f, Size};
use opencv::imgproc;
use opencv::prelude::*;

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

impl Tracker {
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
        MeasureError::check_len("track", "the frame", frame.len(), (self.width * self.height) as usize)?;
        let sensor = frame;
        self.refused.clear();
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
                super::tracker::lk_pyramid(&self.adjusted, &mut self.tmpl_pyr, win, self.cfg.pyramid_levels, true)?;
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
        ensure!(
            self.full.img.rows() == h && self.full.img.is_submatrix(),
            MeasureError::Misuse { part: "track", problem: "the frame buffer was reallocated" }
        );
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
                if let Some(why) = self.refusal(i, fb2, max_err) {
                    // Lost ones where they were looked for, the others where they were found.
                    let found = matches!(why, super::PointReason::PatchDiffers | super::PointReason::LeftImage);
                    let q = if found { self.p1.as_slice()[i] } else { self.pred_px[i] };
                    let at = self.rectified(q.x, q.y);
                    self.refused.push(at, why);
                }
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
}
