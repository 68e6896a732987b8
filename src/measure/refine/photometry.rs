//! The frame's photometry against the reference, which LK has no model of:
//! gain and offset per point (or one pair for the frame) from the moments of
//! the LK windows, and the optional high-pass against glare and vignetting.

use crate::measure::error::Result;
use opencv::core::{self, Mat, Point, Point2f, Size};
use opencv::imgproc;
use opencv::prelude::*;

/// `img − box_blur(img) + 128` into `dst` (8-bit, saturated).
pub(super) fn highpass(img: &impl core::ToInputArray, lo: &mut Mat, dst: &mut Mat, size: i32) -> Result<()> {
    imgproc::blur(img, lo, Size::new(size, size), Point::new(-1, -1), core::BORDER_REPLICATE)?;
    core::add_weighted(img, 1.0, lo, -1.0, 128.0, dst, core::CV_8U)?;
    Ok(())
}
/// Gain and offset mapping the reference's photometry onto the frame's
/// (frame ≈ gain · reference + offset), from the mean and standard deviation
/// of every other pixel of each attempted point's LK window: the reference
/// side was summed once (`ref_moments`; the warp barely changes what a window
/// holds), the frame side is summed here, where the pose predicts the point.
/// Moments rather than a regression: they do not shrink the gain when the
/// prior is a pixel off. The frame's pair is the median over the textured
/// windows (an occluder or a glare spot moves a mean, not a median).
/// Writes each point's pair into `per_point`: its own window's with `local`
/// (the frame's when its window is flat or strays far from it), else the
/// frame's. Returns the frame's pair and `flat`: fewer than half of the
/// windows are textured in the frame (a covered lens, a blank view).
#[allow(clippy::too_many_arguments)]
pub(super) fn fit_photometry(
    frame: &impl MatTraitConst,
    idx: &[u16],
    pred: &[Point2f],
    ref_moments: &[[f64; 3]],
    window_px: i32,
    local: bool,
    windows: &mut Vec<[f32; 3]>,
    scratch: &mut Vec<f32>,
    per_point: &mut Vec<(f32, f32)>,
) -> Result<(f64, f64, bool)> {
    // A textured platform has a standard deviation of tens of gray levels; sensor noise alone is ~2.
    const FLAT_STD: f64 = 4.0;
    let moments = |n: f64, s: f64, s2: f64| {
        let m = s / n;
        (m, (s2 / n - m * m).max(0.0))
    };
    let fb = frame.data_bytes()?;
    let fs = frame.step1(0)?;
    let r = window_px / 2;
    // Per window: reference mean, frame mean, own gain (NaN when flat).
    windows.clear();
    for (&i, q) in idx.iter().zip(pred) {
        let [tn, ts, ts2] = ref_moments[i as usize];
        // Inside: `refine` only attempts points a window and a margin away from the border.
        let (qx, qy) = (q.x.round() as i32, q.y.round() as i32);
        let (mut fsum, mut fsum2) = (0u64, 0u64);
        for dy in (-r..=r).step_by(2) {
            let row = &fb[(qy + dy) as usize * fs..];
            for dx in (-r..=r).step_by(2) {
                let f = row[(qx + dx) as usize] as u64;
                fsum += f;
                fsum2 += f * f;
            }
        }
        let ((mt, vt), (mf, vf)) = (moments(tn, ts, ts2), moments(tn, fsum as f64, fsum2 as f64));
        let gain = if vt.sqrt() >= FLAT_STD && vf.sqrt() >= FLAT_STD { (vf / vt).sqrt() as f32 } else { f32::NAN };
        windows.push([mt as f32, mf as f32, gain]);
    }
    scratch.clear();
    scratch.extend(windows.iter().map(|w| w[2]).filter(|g| g.is_finite()));
    let flat = scratch.is_empty() || scratch.len() * 2 < windows.len();
    let gain = if flat { 1.0 } else { median(scratch) };
    scratch.clear();
    scratch.extend(windows.iter().map(|w| w[1] - gain * w[0]));
    let offset = if scratch.is_empty() { 0.0 } else { median(scratch) };
    per_point.clear();
    let (lo, hi) = (0.5 * gain, 2.0 * gain);
    per_point.extend(windows.iter().map(|&[mt, mf, g]| {
        // A flat window, or one whose gain strays far from the frame's (an
        // occluder, a specular spot), takes the frame's pair.
        if local && g >= lo && g <= hi {
            (g, mf - g * mt)
        } else {
            (gain, offset)
        }
    }));
    Ok((gain as f64, offset as f64, flat))
}

/// The median of `v` (reordered), the upper one of an even count.
pub(super) fn median(v: &mut [f32]) -> f32 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
}
