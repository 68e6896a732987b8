//! One keyframe through the refiner: the points the initial pose puts in the
//! frame, the photometry fit, the warped template, LK forward (and backward,
//! now or on the caller's request: `check_backward`), and the screening of
//! the tracks into 2D–3D pairs (forward–backward, the photometric check).

use super::photometry::{fit_photometry, highpass, median};
use super::{plane_homography, FbCheck, KeyframeRefiner, RefineStats};
use crate::geometry::Se3;
use crate::measure::error::{ensure, MeasureError, Result};
use crate::messages::Correspondence;
use nalgebra::Vector3;
use opencv::core::{self, Mat, Point2f, TermCriteria};
use opencv::video;

/// Pyramid borders (as OpenCV's LK defaults).
const PYR_BORDER: i32 = core::BORDER_REFLECT_101;
const DERIV_BORDER: i32 = core::BORDER_CONSTANT;
impl KeyframeRefiner {
    /// Refine one keyframe: `rect_frame` is the rectified frame
    /// (`width*height` gray bytes), `initial` the pose to start from
    /// (platform → camera, e.g. ORB + RANSAC + LM). Writes the surviving
    /// points as 2D–3D pairs into `out` (the first `tracked` of them).
    pub fn refine(&mut self, rect_frame: &[u8], initial: &Se3, out: &mut [Correspondence]) -> Result<RefineStats> {
        MeasureError::check_len("refine", "the frame", rect_frame.len(), (self.width * self.height) as usize)?;
        let mut stats = RefineStats { gain: 1.0, ..Default::default() };
        self.last = None;
        // Reference pixel → frame pixel, as the initial pose sees the plane.
        let hm = plane_homography(&self.k_mat, initial) * self.h_ref_inv;
        let Some(frame_to_ref) = hm.try_inverse() else {
            stats.lost = true;
            return Ok(stats);
        };
        self.idx.clear();
        self.pred.clear();
        let m = (self.cfg.window_px / 2 + 2) as f64;
        let (wf, hf) = (self.width as f64, self.height as f64);
        for (i, r) in self.ref_px.iter().enumerate() {
            let q = hm * Vector3::new(r[0], r[1], 1.0);
            if q.z <= 1e-12 {
                continue;
            }
            let (u, v) = (q.x / q.z, q.y / q.z);
            if !(u >= m && v >= m && u < wf - m && v < hf - m) {
                continue;
            }
            self.idx.push(i as u16);
            self.pred.push(Point2f::new(u as f32, v as f32));
        }
        stats.attempted = self.idx.len();
        if stats.attempted < self.cfg.min_points {
            stats.lost = stats.attempted == 0;
            return Ok(stats);
        }
        let frame_raw = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, rect_frame)?;
        let highpassed = self.cfg.highpass_px > 0;
        let (win_px, local) = (self.cfg.window_px, self.cfg.local_photometry);
        let (gain, offset, flat) = if highpassed {
            highpass(&frame_raw, &mut self.frame_lo, &mut self.frame_hp, self.cfg.highpass_px)?;
            fit_photometry(
                &self.frame_hp,
                &self.idx,
                &self.pred,
                &self.ref_moments,
                win_px,
                local,
                &mut self.windows,
                &mut self.scratch,
                &mut self.photometry,
            )?
        } else {
            fit_photometry(
                &frame_raw,
                &self.idx,
                &self.pred,
                &self.ref_moments,
                win_px,
                local,
                &mut self.windows,
                &mut self.scratch,
                &mut self.photometry,
            )?
        };
        stats.gain = gain;
        stats.offset = offset;
        if flat || !(self.cfg.min_gain..=self.cfg.max_gain).contains(&gain) {
            stats.lost = true;
            return Ok(stats);
        }
        self.warp_tiles(&frame_to_ref)?;
        let win = self.win();
        let levels = self.cfg.levels;
        // With derivatives wherever a pyramid is LK's first image: LK then
        // uses them instead of computing them into a buffer of its own.
        let fb = self.cfg.fb_check == FbCheck::Always;
        if self.tmpl_full.is_none() {
            video::build_optical_flow_pyramid(
                &self.mosaic,
                &mut self.tmpl_pyr,
                win,
                levels,
                true,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        }
        if highpassed {
            video::build_optical_flow_pyramid(
                &self.frame_hp,
                &mut self.frame_pyr,
                win,
                levels,
                fb,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        } else {
            video::build_optical_flow_pyramid(
                &frame_raw,
                &mut self.frame_pyr,
                win,
                levels,
                fb,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        }
        self.centre.clear();
        self.p1.clear();
        for j in 0..self.idx.len() {
            let c = self.tile_centre(j);
            self.centre.push(c);
            self.p1.push(self.pred[j]);
        }
        if let Some(full) = &mut self.tmpl_full {
            crate::measure::lk_frame::scharr_windows(
                &full.img,
                &mut full.deriv,
                self.centre.as_slice(),
                self.cfg.window_px,
            )?;
        }
        let tmpl = self.tmpl_full.as_ref().map_or(&self.tmpl_pyr, |f| &f.prev);
        let crit = self.criteria()?;
        if self.patch_errors() {
            video::calc_optical_flow_pyr_lk(
                tmpl,
                &self.frame_pyr,
                &self.centre,
                &mut self.p1,
                &mut self.st,
                &mut self.er,
                win,
                levels,
                crit,
                video::OPTFLOW_USE_INITIAL_FLOW,
                1e-4,
            )?;
        } else {
            video::calc_optical_flow_pyr_lk(
                tmpl,
                &self.frame_pyr,
                &self.centre,
                &mut self.p1,
                &mut self.st,
                &mut core::no_array(),
                win,
                levels,
                crit,
                video::OPTFLOW_USE_INITIAL_FLOW,
                1e-4,
            )?;
        }
        if fb {
            self.track_backward()?;
        }
        stats.fb_checked = fb;
        self.write_pairs(&mut stats, out)?;
        self.last = Some(stats);
        Ok(stats)
    }

    /// The forward–backward check after the fact (`fb_check = "auto"`, or
    /// whenever the caller doubts the tracks): tracks the last `refine`'s
    /// points back from `rect_frame` (the same frame) and writes the ones
    /// that come home into `out` again. Returns that call's stats, updated.
    pub fn check_backward(&mut self, rect_frame: &[u8], out: &mut [Correspondence]) -> Result<RefineStats> {
        let Some(mut stats) = self.last.filter(|s| !s.fb_checked && !s.lost && s.attempted > 0) else {
            return Err(MeasureError::Misuse {
                part: "refine",
                problem: "check_backward needs a refine call whose forward tracks were not checked yet",
            });
        };
        ensure!(
            rect_frame.len() == (self.width * self.height) as usize,
            MeasureError::Misuse {
                part: "refine",
                problem: "check_backward got a frame of another size than refine's"
            }
        );
        // The frame's pyramid again, now with the derivatives the backward pass needs.
        let (win, levels) = (self.win(), self.cfg.levels);
        if self.cfg.highpass_px > 0 {
            video::build_optical_flow_pyramid(
                &self.frame_hp,
                &mut self.frame_pyr,
                win,
                levels,
                true,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        } else {
            let frame = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, rect_frame)?;
            video::build_optical_flow_pyramid(
                &frame,
                &mut self.frame_pyr,
                win,
                levels,
                true,
                PYR_BORDER,
                DERIV_BORDER,
                true,
            )?;
        }
        self.track_backward()?;
        stats.fb_checked = true;
        stats.fb_rejected = 0;
        self.write_pairs(&mut stats, out)?;
        self.last = Some(stats);
        Ok(stats)
    }

    /// LK reports each point's final patch difference (for the photometric check).
    fn patch_errors(&self) -> bool {
        self.cfg.max_patch_error > 0.0 || self.cfg.patch_error_factor > 0.0
    }

    fn criteria(&self) -> Result<TermCriteria> {
        Ok(TermCriteria::new(
            core::TermCriteria_COUNT + core::TermCriteria_EPS,
            self.cfg.max_iterations,
            self.cfg.epsilon_px,
        )?)
    }

    /// Backward LK from where the forward pass ended (moved into the
    /// mosaic): a good track comes home to its tile centre.
    fn track_backward(&mut self) -> Result<()> {
        self.pb.clear();
        for j in 0..self.idx.len() {
            let (c, q, b) = (self.centre.get(j)?, self.pred[j], self.p1.get(j)?);
            self.pb.push(Point2f::new(c.x + b.x - q.x, c.y + b.y - q.y));
        }
        let (win, levels, crit) = (self.win(), self.cfg.levels, self.criteria()?);
        let tmpl = self.tmpl_full.as_ref().map_or(&self.tmpl_pyr, |f| &f.prev);
        video::calc_optical_flow_pyr_lk(
            &self.frame_pyr,
            tmpl,
            &self.p1,
            &mut self.pb,
            &mut self.stb,
            &mut core::no_array(),
            win,
            levels,
            crit,
            video::OPTFLOW_USE_INITIAL_FLOW,
            1e-4,
        )?;
        Ok(())
    }

    /// The surviving tracks of the last LK passes as 2D–3D pairs into `out`;
    /// sets `stats.tracked` (and `fb_rejected` when checked).
    fn write_pairs(&mut self, stats: &mut RefineStats, out: &mut [Correspondence]) -> Result<()> {
        let fb = stats.fb_checked;
        let check_error = self.patch_errors();
        // The photometric limit: the absolute one, and the factor times the median over the tracked points.
        let mut max_err = if self.cfg.max_patch_error > 0.0 { self.cfg.max_patch_error } else { f32::INFINITY };
        stats.patch_rejected = 0;
        stats.median_patch_error = 0.0;
        if check_error && self.cfg.patch_error_factor > 0.0 {
            self.scratch.clear();
            for j in 0..self.idx.len() {
                if self.st.get(j)? == 1 {
                    self.scratch.push(self.er.get(j)?);
                }
            }
            if !self.scratch.is_empty() {
                let med = median(&mut self.scratch);
                stats.median_patch_error = med;
                max_err = max_err.min(self.cfg.patch_error_factor * med.max(0.5));
            }
        }
        let fb2 = self.cfg.fb_max_px * self.cfg.fb_max_px;
        let m = (self.cfg.window_px / 2 + 2) as f32;
        let (wf, hf) = (self.width as f32, self.height as f32);
        let mut n = 0usize;
        for j in 0..self.idx.len() {
            if self.st.get(j)? != 1 {
                continue;
            }
            if fb {
                let (a, c) = (self.centre.get(j)?, self.pb.get(j)?);
                if self.stb.get(j)? != 1 || (c.x - a.x).powi(2) + (c.y - a.y).powi(2) > fb2 {
                    stats.fb_rejected += 1;
                    continue;
                }
            }
            let b = self.p1.get(j)?;
            let err = if check_error { self.er.get(j)? } else { 0.0 };
            if !(b.x >= m && b.y >= m && b.x < wf - m && b.y < hf - m) {
                continue;
            }
            if err > max_err {
                stats.patch_rejected += 1;
                continue;
            }
            if n < out.len() {
                let p = self.points[self.idx[j] as usize];
                out[n] = Correspondence { u: b.x, v: b.y, x: p[0], y: p[1], z: p[2], score: err };
                n += 1;
            }
        }
        stats.tracked = n;
        Ok(())
    }
}
