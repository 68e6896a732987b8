//! The reference warped into the frame: the plane homography a pose induces,
//! the refiner's template mosaic (one tile per point), and the fixed-point
//! bilinear row sampler the tiles are made of (the tracker's warped templates
//! use it too).

use super::KeyframeRefiner;
use crate::geometry::Se3;
use crate::measure::error::Result;
use nalgebra::Matrix3;

/// The homography a pose induces from the platform plane (x, y, z = 0, metres)
/// to rectified pixels: K·[r1 r2 t].
pub(crate) fn plane_homography(k: &Matrix3<f64>, pose: &Se3) -> Matrix3<f64> {
    let r = pose.rot.matrix();
    k * Matrix3::from_columns(&[r.column(0).into_owned(), r.column(1).into_owned(), pose.t])
}
impl KeyframeRefiner {
    /// The template mosaic: for every attempted point, its tile holds the
    /// reference sampled through `frame_to_ref` (bilinear) in the frame's
    /// photometry (`photometry`): tile pixel (x, y) is frame pixel
    /// `pred + (x, y) − tile/2`. The template takes the frame's photometry
    /// rather than the other way round: the frame's noise stays as it is.
    pub(super) fn warp_tiles(&mut self, frame_to_ref: &Matrix3<f64>) -> Result<()> {
        let g = frame_to_ref.map(|v| v as f32);
        let (g00, g01, g02, g10, g11, g12, g20, g21, g22) =
            (g[(0, 0)], g[(0, 1)], g[(0, 2)], g[(1, 0)], g[(1, 1)], g[(1, 2)], g[(2, 0)], g[(2, 1)], g[(2, 2)]);
        let t = self.tile as usize;
        let half = (self.tile / 2) as f32;
        let (w, h) = (self.width as usize, self.height as usize);
        // Bilinear reads (u, v) .. (u+1, v+1): keep u, v below these.
        let (umax, vmax) = ((w - 2) as f32 + 0.999, (h - 2) as f32 + 0.999);
        let img = &self.reference[..];
        let per_row = self.tiles_per_row as usize;
        let target = match &mut self.tmpl_full {
            Some(full) => &mut full.img,
            None => &mut self.mosaic,
        };
        let (bytes, step) = crate::measure::lk_frame::view_rows_mut(target, w, h)?;
        let to_ref = |x: f32, y: f32| {
            let iz = 1.0 / (g20 * x + g21 * y + g22);
            ((g00 * x + g01 * y + g02) * iz, (g10 * x + g11 * y + g12) * iz)
        };
        for (j, (q, &(gain, offset))) in self.pred.iter().zip(&self.photometry).enumerate() {
            let (x0, y0) = (q.x - half, q.y - half);
            let x1 = x0 + (t - 1) as f32;
            let y1 = y0 + (t - 1) as f32;
            // The denominator is affine: positive at the corners, positive on
            // the tile; then the tile maps into the convex hull of its corners.
            let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)];
            let in_front = corners.iter().all(|&(x, y)| g20 * x + g21 * y + g22 > 1e-9);
            let inside = in_front
                && corners.iter().all(|&(x, y)| {
                    let (u, v) = to_ref(x, y);
                    u >= 0.0 && v >= 0.0 && u <= umax && v <= vmax
                });
            let (ox, oy) = ((j % per_row) * t, (j / per_row) * t);
            for y in 0..t {
                let fy = y0 + y as f32;
                let dst = &mut bytes[(oy + y) * step + ox..(oy + y) * step + ox + t];
                // Exact at both ends of the row, linear between: over a tile
                // the perspective's curvature moves a sample by < 0.001 px.
                let (ua, va) = to_ref(x0, fy);
                let (ub, vb) = to_ref(x1, fy);
                if !(inside && sample_row_fixed(img, w, dst, (ua, va), (ub, vb), gain, offset)) {
                    sample_row_clamped(img, w, dst, (ua, va), (ub, vb), (umax, vmax), gain, offset);
                }
            }
        }
        Ok(())
    }
}
/// The fixed-point sampler: coordinates carry 16 fractional bits (stepping
/// along a row then drifts < 0.0003 px), the bilinear weights the top 10 of
/// them (1/1024 px, far below what LK resolves).
const COORD_BITS: u32 = 16;
const WEIGHT_BITS: u32 = 10;
const W_ONE: i32 = 1 << WEIGHT_BITS;

/// Round to the nearest integer (half away from zero) without libm's `round`
/// (a call per use on baseline x86-64).
#[inline(always)]
fn round_i32(x: f64) -> i32 {
    if x >= 0.0 {
        (x + 0.5) as i32
    } else {
        (x - 0.5) as i32
    }
}

/// One tile row, bilinear from `img` (row stride `w`) along the segment
/// `a → b` (reference pixels), into `dst` as `gain · sample + offset`.
/// Integer arithmetic, no float conversion per sample. Returns false, and
/// writes nothing, when a sample's 2x2 neighbourhood would leave the image
/// (the caller then takes `sample_row_clamped`).
pub(crate) fn sample_row_fixed(
    img: &[u8],
    w: usize,
    dst: &mut [u8],
    a: (f32, f32),
    b: (f32, f32),
    gain: f32,
    offset: f32,
) -> bool {
    let scale = (1u32 << COORD_BITS) as f64;
    let n = dst.len();
    let steps = (n.max(2) - 1) as f64;
    let (u0, v0) = (round_i32(a.0 as f64 * scale), round_i32(a.1 as f64 * scale));
    let du = round_i32((b.0 - a.0) as f64 * scale / steps);
    let dv = round_i32((b.1 - a.1) as f64 * scale / steps);
    // The samples lie on a line: its two ends bound them all.
    let h = img.len() / w;
    let (u1, v1) = (u0 as i64 + du as i64 * (n as i64 - 1), v0 as i64 + dv as i64 * (n as i64 - 1));
    let ok = |c: i64, size: usize| c >= 0 && (c >> COORD_BITS) + 1 < size as i64;
    if !(ok(u0 as i64, w) && ok(u1, w) && ok(v0 as i64, h) && ok(v1, h)) {
        return false;
    }
    // out = (value·1024 · g + o) >> 20 with value·1024 < 2^18 and g < 2^12: fits i32.
    let g = round_i32((gain * W_ONE as f32) as f64);
    let o = round_i32(((offset + 0.5) * (1 << (2 * WEIGHT_BITS)) as f32) as f64);
    let frac = |c: i32| (c >> (COORD_BITS - WEIGHT_BITS)) & (W_ONE - 1);
    let (mut u, mut v) = (u0, v0);
    let px = img.as_ptr();
    for d in dst.iter_mut() {
        let (ui, vi) = ((u >> COORD_BITS) as usize, (v >> COORD_BITS) as usize);
        let (fu, fv) = (frac(u), frac(v));
        let k = vi * w + ui;
        // SAFETY: 0 <= ui, ui + 1 < w and 0 <= vi, vi + 1 < h for both ends of
        // the line, hence for every sample on it: k + w + 1 < img.len().
        let (p00, p01, p10, p11) =
            unsafe { (*px.add(k) as i32, *px.add(k + 1) as i32, *px.add(k + w) as i32, *px.add(k + w + 1) as i32) };
        // p00·(1−f) + p01·f written as p00 + (p01 − p00)·f: the same integers, half the multiplies.
        let top = (p00 << WEIGHT_BITS) + (p01 - p00) * fu;
        let bot = (p10 << WEIGHT_BITS) + (p11 - p10) * fu;
        let value = ((top << WEIGHT_BITS) + (bot - top) * fv) >> WEIGHT_BITS;
        *d = ((value * g + o) >> (2 * WEIGHT_BITS)).clamp(0, 255) as u8;
        u += du;
        v += dv;
    }
    true
}

/// `sample_row_fixed` for a row that leaves the reference (or had a
/// non-finite end): every sample clamped into it, as a replicated border.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sample_row_clamped(
    img: &[u8],
    w: usize,
    dst: &mut [u8],
    a: (f32, f32),
    b: (f32, f32),
    max: (f32, f32),
    gain: f32,
    offset: f32,
) {
    let steps = (dst.len().max(2) - 1) as f32;
    for (i, d) in dst.iter_mut().enumerate() {
        let f = i as f32 / steps;
        let (u, v) = (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1));
        let u = if u.is_finite() { u.clamp(0.0, max.0) } else { 0.0 };
        let v = if v.is_finite() { v.clamp(0.0, max.1) } else { 0.0 };
        let (ui, vi) = (u as usize, v as usize);
        let (fu, fv) = (u - ui as f32, v - vi as f32);
        let k = vi * w + ui;
        let (p00, p01, p10, p11) = (img[k] as f32, img[k + 1] as f32, img[k + w] as f32, img[k + w + 1] as f32);
        let top = p00 + fu * (p01 - p00);
        let bot = p10 + fu * (p11 - p10);
        *d = (gain * (top + fv * (bot - top)) + offset + 0.5).clamp(0.0, 255.0) as u8;
    }
}
