//! `warp_templates`: each track's template tile, the reference warped by the
//! predicted motion's local affine (again only when that affine moved); and
//! with `rectify_windows`, each track's own box of the frame, rectified from
//! the sensor image around where its window is.

use super::Tracker;
use crate::measure::error::Result;
use opencv::prelude::*;

/// A tile is warped again when an element of its affine moved by more than
/// this since: 0.005 shifts a window's edge by ~0.03 px (symmetrically, no
/// bias), about a degree of tilt here; a static platform's tiles are warped
/// once per seed, a ramp's every few frames. Measured on the demo profile
/// (bench/tracking.rs, 250 grid tracks): 0.002 → 0.005 halves the tile
/// warps' CPU and leaves the RMS as it was (0.01 costs 0.0001° in x).
const TILE_REWARP: f32 = 0.005;

impl Tracker {
    /// The template tiles: track j's tile holds the reference around its
    /// reference pixel through this frame's affine (tile offset d ↔
    /// reference pixel ref + A·d), and its window is prepared for our LK.
    /// Affine over a tile: the perspective bends it by far less than LK
    /// resolves.
    pub(super) fn warp_tiles(&mut self) -> Result<()> {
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
}

/// Rectify the `side`×`side` box that centres a `win`-px LK window at
/// `centre` (rectified pixels; the box kept inside the image) from the
/// sensor frame `sensor` into `dst`; the box's top-left pixel.
pub(super) fn rectify_box(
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
