//! Printed markings for the procedural platform: dot-matrix text, and the
//! painter that draws any shape (given as a coverage function in its own
//! frame, 2x2 supersampled) into a texture canvas.

use super::texture::Canvas;

/// 5x7 dot-matrix glyphs (bit 4 = leftmost column), the subset the labels use.
fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1E, 0x01, 0x01, 0x0E, 0x01, 0x01, 0x1E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x19, 0x15, 0x13, 0x11, 0x11, 0x11],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '/' => [0x01, 0x02, 0x02, 0x04, 0x08, 0x08, 0x10],
        _ => [0; 7],
    }
}

/// A local frame for a marking: centre, rotation, so shapes are written in
/// their own (a, b) coordinates.
#[derive(Clone, Copy)]
pub(super) struct Frame2 {
    cx: f32,
    cy: f32,
    c: f32,
    s: f32,
}
impl Frame2 {
    pub(super) fn new(cx: f32, cy: f32, angle: f32) -> Self {
        Frame2 { cx, cy, c: angle.cos(), s: angle.sin() }
    }
    #[inline]
    pub(super) fn local(&self, x: f32, y: f32) -> (f32, f32) {
        let (dx, dy) = (x - self.cx, y - self.cy);
        (self.c * dx + self.s * dy, -self.s * dx + self.c * dy)
    }
}

/// Paint `ink` into the canvas with coverage `cov(a, b)` (in the marking's
/// local frame, 2x2 supersampled), attenuated by `opacity(index, X, Y)`.
pub(super) fn paint(
    cv: &mut Canvas,
    f: Frame2,
    half_extent: f32,
    ink: f32,
    cov: impl Fn(f32, f32) -> f32,
    opacity: &impl Fn(usize, f32, f32) -> f32,
) {
    let q = cv.mm * 0.25;
    cv.for_box(f.cx - half_extent, f.cy - half_extent, f.cx + half_extent, f.cy + half_extent, |i, val, x, y| {
        let mut c = 0.0;
        for (ox, oy) in [(-q, -q), (q, -q), (-q, q), (q, q)] {
            let (a, b) = f.local(x + ox, y + oy);
            c += cov(a, b);
        }
        if c > 0.0 {
            *val += (ink - *val) * (c * 0.25 * opacity(i, x, y)).clamp(0.0, 1.0);
        }
    });
}

#[inline]
pub(super) fn in_rect(a: f32, b: f32, a0: f32, a1: f32, b0: f32, b1: f32) -> f32 {
    if a >= a0 && a <= a1 && b >= b0 && b <= b1 {
        1.0
    } else {
        0.0
    }
}

pub(super) fn text_cov(text: &str, cell: f32) -> impl Fn(f32, f32) -> f32 + '_ {
    let n = text.chars().count() as f32;
    let width = n * 6.0 * cell - cell;
    let height = 7.0 * cell;
    move |a: f32, b: f32| {
        let u = (a + width * 0.5) / cell;
        let v = (b + height * 0.5) / cell;
        if u < 0.0 || !(0.0..7.0).contains(&v) {
            return 0.0;
        }
        let ci = (u / 6.0) as usize;
        let col = u - ci as f32 * 6.0;
        if col >= 5.0 {
            return 0.0;
        }
        let Some(ch) = text.chars().nth(ci) else { return 0.0 };
        let row = glyph(ch)[v as usize];
        let bit = 4 - col as u32;
        if (row >> bit) & 1 == 0 {
            return 0.0;
        }
        // round dots of the ink-jet marker
        let (fu, fv) = (col.fract() - 0.5, v.fract() - 0.5);
        if fu * fu + fv * fv < 0.23 {
            1.0
        } else {
            0.0
        }
    }
}
