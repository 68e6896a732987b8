//! The LK passes of a tracked frame: OpenCV's pyramidal LK forward and
//! backward (`lk_pass`), tiltcam's own LK over the warped template tiles
//! (`tile_pass`, in the per-track boxes with `rectify_windows`), and the test
//! a track must pass to be kept (`track_ok`).

use super::templates::rectify_box;
use super::{TrackMode, Tracker};
use crate::measure::error::Result;
use crate::measure::lk_frame::{scharr_windows, view_rows};
use opencv::core::{Mat, Point2f, Vector};
use opencv::prelude::*;

/// warp_templates with rectify_windows: times a track's box may be rectified
/// again after its window in one frame (the slack: `tracker::BOX_SLACK_PX`).
const BOX_MOVES: usize = 2;

impl Tracker {
    /// Is point `i` a good track after `lk_pass`: inside the image before
    /// and after, found both ways, back within `fb_max_px` of where it
    /// started (squared: `fb2`), and its patch close to the template's?
    pub(super) fn track_ok(&self, i: usize, fb2: f32) -> bool {
        let (a, b, c) = (self.p0.as_slice()[i], self.p1.as_slice()[i], self.pb.as_slice()[i]);
        self.live[i]
            && self.st.as_slice()[i] == 1
            && self.stb.as_slice()[i] == 1
            && (c.x - a.x).powi(2) + (c.y - a.y).powi(2) <= fb2
            && self.er.as_slice()[i] <= self.cfg.max_patch_error
            && self.inside([b.x, b.y])
    }

    /// Why live point `i` is refused on this frame, the test of `track_ok`
    /// with the frame's relative patch limit `max_err` (None: kept, or not tried).
    pub(super) fn refusal(&self, i: usize, fb2: f32, max_err: f32) -> Option<super::PointReason> {
        use super::PointReason as R;
        let (a, b, c) = (self.p0.as_slice()[i], self.p1.as_slice()[i], self.pb.as_slice()[i]);
        let er = self.er.as_slice()[i];
        if !self.live[i] {
            None
        } else if self.st.as_slice()[i] != 1 {
            Some(R::LostByLk)
        } else if self.stb.as_slice()[i] != 1 || (c.x - a.x).powi(2) + (c.y - a.y).powi(2) > fb2 {
            Some(R::ForwardBackward)
        } else if er > self.cfg.max_patch_error || er > max_err {
            Some(R::PatchDiffers)
        } else if !self.inside([b.x, b.y]) {
            Some(R::LeftImage)
        } else {
            None
        }
    }

    /// Our LK of every live track's template tile into the frame at full
    /// resolution, from `p1` (forward only: warp_templates goes with the
    /// relative patch check, `fb_check = false`), the templates through
    /// `photometry`. Returns the number of good tracks and of tracks whose box was moved.
    pub(super) fn tile_pass(
        &mut self,
        frame: TileFrame,
        photometry: crate::measure::lk::Photometry,
    ) -> Result<(usize, usize)> {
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
    pub(super) fn lk_pass(&mut self, levels: i32) -> Result<usize> {
        let n = self.points.len();
        let reference_mode = self.cfg.mode == TrackMode::Reference;
        if levels > 0 {
            // Frame mode keeps this pyramid as the next template: it must not share the frame buffer.
            let (reuse, win) = (reference_mode, self.win());
            super::tracker::lk_pyramid(&self.full.img, &mut self.frame_pyr, win, levels, reuse)?;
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
pub(super) fn within_image(q: [f32; 2], window: i32, w: i32, h: i32) -> bool {
    let m = (window / 2 + 1) as f32;
    q[0] >= m && q[1] >= m && q[0] < w as f32 - m && q[1] < h as f32 - m
}

/// What `Tracker::tile_pass` tracks in.
#[derive(Clone, Copy)]
pub(super) enum TileFrame<'a> {
    /// `full.img`: the whole frame (after a pyramid retry, or without rectify_windows).
    Whole,
    /// Each track's own box (`boxes`), rectified from this sensor frame (moved when a window leaves it).
    Boxes(&'a crate::measure::undistort::WindowRectifier, &'a [u8]),
}
