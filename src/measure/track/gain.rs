//! The frame's gain and offset against the reference (LK has no brightness
//! model): fitted from the moments of small patches at the tracks, and, for
//! the rectified runs LK reads, applied to the frame.

use super::Tracker;
use crate::measure::error::Result;
use crate::measure::lk_frame::view_rows_mut;
use opencv::core::Point2f;
use opencv::prelude::*;

impl Tracker {
    /// `frame` (rectified, `width` px rows) into the LK buffer through
    /// `alpha`·v + `beta` (as convert_to: rounded, saturated), on `runs`
    /// (row, x0, x1) only: a 256-entry table, then a lookup per pixel.
    pub(super) fn adjust_runs(&mut self, frame: &[u8], runs: &[[u16; 3]], alpha: f64, beta: f64) -> Result<()> {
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
}

/// Tracks whose patches the gain fit reads (every k-th of them): the fit is
/// one pair for the frame, and a sample of the tracks fits it as well as all
/// of them at a fraction of the reads (bench/tracking.rs measures both).
const GAIN_FIT_POINTS: usize = 64;

/// Gain and offset mapping the template's photometry onto the frame's
/// (frame ≈ gain · template + offset), by matching mean and standard
/// deviation over 9x9 patches (every other pixel) around the points that
/// are `live` (template position `tp`, frame position `fp`; `frame_at(j,
/// x, y)`: the frame's pixel (x, y) as seen for point j, None if not at
/// hand). `flat`: the frame has no texture there (a covered lens, a blank
/// view).
pub(super) fn fit_gain_offset(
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
