//! Lucas–Kanade at full resolution for many small, fixed templates.
//!
//! The track stage warps one template tile per track and keeps it until the
//! predicted motion has changed enough to warp it again (usually for many
//! frames). OpenCV's `calcOpticalFlowPyrLK` recomputes every template
//! window's values, derivatives and normal matrix on every call, and reads
//! them out of a frame-sized image, one cache line per window row. Here they
//! are computed once per warp and kept contiguous per track; a call only
//! samples the frame. The iteration is OpenCV's (translation, the
//! template's gradients, the same stopping rules and eigenvalue threshold),
//! in floating point instead of its 5-bit fixed point.

/// One image the tracks are found in: 8-bit gray, rows `stride` bytes apart.
#[derive(Clone, Copy)]
pub struct GrayView<'a> {
    pub data: &'a [u8],
    pub stride: usize,
    pub width: usize,
    pub height: usize,
}

/// OpenCV's default `minEigThreshold` (1e-4), in its units: the smaller
/// eigenvalue of the normal matrix of 32-scaled Scharr derivatives over
/// 2^20, per window pixel. In gray levels² per pixel² that is 1e-4 · 1024.
const MIN_EIG_PER_PIXEL: f32 = 1e-4 * 1024.0;

/// Lanes of the sums: a window row is padded to a multiple of this (zero
/// gradients, masked out of the error), so every row is whole vectors.
const LANES: usize = 8;

/// Widest window row, padded.
const MAX_ROW: usize = 32;

/// Bytes LK may read past a window's last row (its padded row and the
/// bilinear neighbour): a buffer holding an image ends this much later
/// and the last rows are read without a copy.
pub const ROW_OVERREAD: usize = MAX_ROW + 1;

/// The windows of up to `capacity` templates, `win`×`win` pixels each.
pub struct TemplateWindows {
    win: usize,
    /// `win` rounded up to whole `LANES`.
    row: usize,
    /// Per template, `win` rows of `row` values: the window's gray values,
    /// its x, y gradients (Scharr, gray levels per pixel) and 1 / 0 for
    /// pixels inside / padding (the error's mask), one block per template.
    vals: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    mask: Vec<f32>,
    /// Per template: the inverse of its normal matrix (a11, a12, a22), or
    /// None when the window is too flat to track (OpenCV's status 0).
    inv: Vec<Option<[f32; 3]>>,
    /// The CPU has AVX2 and FMA (detected once, here, not per sum).
    avx2: bool,
}

/// Why a template was not found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Lost {
    /// Too flat to track (OpenCV's minimum eigenvalue test).
    Flat,
    /// The window left the image; where its centre was then (a caller
    /// holding only a box of the frame can move the box there and go on).
    Left([f32; 2]),
}

/// Where one template was found, and how well its patch matches there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Found {
    /// The window centre in the image.
    pub at: [f32; 2],
    /// Mean absolute difference, gray levels of the template, at the last iteration's start.
    pub error: f32,
}

/// The frame's photometry against the templates: frame ≈ gain · template + offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Photometry {
    pub gain: f32,
    pub offset: f32,
}

impl Photometry {
    pub const SAME: Photometry = Photometry { gain: 1.0, offset: 0.0 };
}

impl TemplateWindows {
    /// Windows of `win` px (at most 31) for up to `capacity` templates.
    pub fn new(capacity: usize, win: usize) -> Self {
        assert!((2..MAX_ROW).contains(&win), "LK window {win}: use 2..{MAX_ROW}");
        let row = win.div_ceil(LANES) * LANES;
        let size = capacity * win * row;
        #[cfg(target_arch = "x86_64")]
        let avx2 = std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        TemplateWindows {
            win,
            row,
            vals: vec![0.0; size],
            gx: vec![0.0; size],
            gy: vec![0.0; size],
            mask: vec![0.0; size],
            inv: vec![None; capacity],
            avx2,
        }
    }

    pub fn window(&self) -> usize {
        self.win
    }

    fn block(&self, j: usize) -> std::ops::Range<usize> {
        let n = self.win * self.row;
        j * n..(j + 1) * n
    }

    /// Template `j` from a `side`×`side` tile (row-major) whose middle
    /// `win`×`win` pixels are the window; the tile must hold at least one
    /// pixel around the window (the derivatives' neighbours).
    pub fn set(&mut self, j: usize, tile: &[u8], side: usize) {
        let (win, row) = (self.win, self.row);
        debug_assert!(side >= win + 2 && tile.len() >= side * side);
        let m = (side - win) / 2;
        let block = self.block(j);
        let (vals, gx, gy, mask) = (
            &mut self.vals[block.clone()],
            &mut self.gx[block.clone()],
            &mut self.gy[block.clone()],
            &mut self.mask[block],
        );
        let (mut a11, mut a12, mut a22) = (0f32, 0f32, 0f32);
        let p = |x: usize, y: usize| tile[y * side + x] as f32;
        for r in 0..win {
            for c in 0..row {
                let k = r * row + c;
                if c >= win {
                    (vals[k], gx[k], gy[k], mask[k]) = (0.0, 0.0, 0.0, 0.0);
                    continue;
                }
                let (x, y) = (m + c, m + r);
                // Scharr (3, 10, 3) over 32: gray levels per pixel, as OpenCV's derivatives over their scale.
                let dx = 3.0 * (p(x + 1, y - 1) - p(x - 1, y - 1) + p(x + 1, y + 1) - p(x - 1, y + 1))
                    + 10.0 * (p(x + 1, y) - p(x - 1, y));
                let dy = 3.0 * (p(x - 1, y + 1) - p(x - 1, y - 1) + p(x + 1, y + 1) - p(x + 1, y - 1))
                    + 10.0 * (p(x, y + 1) - p(x, y - 1));
                let (dx, dy) = (dx / 32.0, dy / 32.0);
                (vals[k], gx[k], gy[k], mask[k]) = (p(x, y), dx, dy, 1.0);
                a11 += dx * dx;
                a12 += dx * dy;
                a22 += dy * dy;
            }
        }
        let area = (win * win) as f32;
        let min_eig = (a22 + a11 - ((a11 - a22).powi(2) + 4.0 * a12 * a12).sqrt()) * 0.5 / area;
        let det = a11 * a22 - a12 * a12;
        self.inv[j] = (min_eig >= MIN_EIG_PER_PIXEL && det > f32::EPSILON).then(|| [a22 / det, -a12 / det, a11 / det]);
    }

    /// Track template `j` into `img` from `start` (the window centre's first
    /// guess): Gauss–Newton on the window's translation, at most `max_iter`
    /// steps, until a step is shorter than `eps` px or undoes the one before
    /// (OpenCV's rules). The template is compared as `photometry` maps it
    /// into the frame (instead of mapping the frame: nothing to write).
    pub fn track(
        &self,
        j: usize,
        img: GrayView,
        start: [f32; 2],
        max_iter: usize,
        eps: f32,
        photometry: Photometry,
    ) -> Result<Found, Lost> {
        let inv = self.inv[j].ok_or(Lost::Flat)?;
        let gain = photometry.gain;
        // The template's gradients scale with the gain, its normal matrix with its square.
        let inv = inv.map(|v| v / gain);
        let win = self.win;
        let area = (win * win) as f32;
        let half = (win - 1) as f32 * 0.5;
        // The window's top-left corner (the sample of its first pixel).
        let mut p = [start[0] - half, start[1] - half];
        let mut prev = [0f32; 2];
        let mut error = f32::INFINITY;
        let eps2 = eps * eps;
        for it in 0..max_iter.max(1) {
            let (fx, fy) = (p[0].floor(), p[1].floor());
            if !(fx >= 0.0 && fy >= 0.0 && (fx as usize) + win < img.width && (fy as usize) + win < img.height) {
                return Err(Lost::Left([p[0] + half, p[1] + half]));
            }
            let [b1, b2, e] = self.sums(j, img, p, photometry);
            error = e / (area * gain);
            let delta = [-(inv[0] * b1 + inv[1] * b2), -(inv[1] * b1 + inv[2] * b2)];
            p = [p[0] + delta[0], p[1] + delta[1]];
            if delta[0] * delta[0] + delta[1] * delta[1] <= eps2 {
                break;
            }
            if it > 0 && (delta[0] + prev[0]).abs() < 0.01 && (delta[1] + prev[1]).abs() < 0.01 {
                // Oscillating between two positions: the middle.
                p = [p[0] - delta[0] * 0.5, p[1] - delta[1] * 0.5];
                break;
            }
            prev = delta;
        }
        Ok(Found { at: [p[0] + half, p[1] + half], error })
    }

    /// Σ d·gx, Σ d·gy and Σ |d| over template `j`'s window, d the frame
    /// (bilinear, the window's top-left sample at `corner`, inside `img`)
    /// minus the template through `ph`.
    fn sums(&self, j: usize, img: GrayView, corner: [f32; 2], ph: Photometry) -> [f32; 3] {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: the CPU has the features the functions are compiled for (`new`).
            return unsafe {
                match self.row {
                    8 => self.sums_avx2::<8>(j, img, corner, ph),
                    16 => self.sums_avx2::<16>(j, img, corner, ph),
                    24 => self.sums_avx2::<24>(j, img, corner, ph),
                    _ => self.sums_avx2::<MAX_ROW>(j, img, corner, ph),
                }
            };
        }
        match self.row {
            8 => self.sums_rows::<8>(j, img, corner, ph),
            16 => self.sums_rows::<16>(j, img, corner, ph),
            24 => self.sums_rows::<24>(j, img, corner, ph),
            _ => self.sums_rows::<MAX_ROW>(j, img, corner, ph),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn sums_avx2<const ROW: usize>(
        &self,
        j: usize,
        img: GrayView,
        corner: [f32; 2],
        ph: Photometry,
    ) -> [f32; 3] {
        self.sums_rows::<ROW>(j, img, corner, ph)
    }

    /// `sums` for window rows padded to `ROW` (= `self.row`).
    #[inline(always)]
    fn sums_rows<const ROW: usize>(&self, j: usize, img: GrayView, corner: [f32; 2], ph: Photometry) -> [f32; 3] {
        let win = self.win;
        assert_eq!(ROW, self.row);
        let (x0, y0) = (corner[0].floor() as usize, corner[1].floor() as usize);
        let (a, b) = (corner[0] - corner[0].floor(), corner[1] - corner[1].floor());
        let Photometry { gain, offset } = ph;
        let block = self.block(j);
        let (vals, gx, gy, mask) =
            (&self.vals[block.clone()], &self.gx[block.clone()], &self.gy[block.clone()], &self.mask[block]);
        // Each frame row is interpolated horizontally once, then each window
        // row between two of them.
        let (mut h0, mut h1) = ([0f32; ROW], [0f32; ROW]);
        horizontal(img, y0 * img.stride + x0, a, &mut h0);
        let (mut s1, mut s2, mut se) = ([0f32; ROW], [0f32; ROW], [0f32; ROW]);
        for r in 0..win {
            horizontal(img, (y0 + r + 1) * img.stride + x0, a, &mut h1);
            let k = r * ROW;
            let (v, ix, iy, m) = (lane::<ROW>(vals, k), lane::<ROW>(gx, k), lane::<ROW>(gy, k), lane::<ROW>(mask, k));
            for c in 0..ROW {
                let d = h0[c] + b * (h1[c] - h0[c]) - (gain * v[c] + offset);
                s1[c] += d * ix[c];
                s2[c] += d * iy[c];
                se[c] += d.abs() * m[c];
            }
            std::mem::swap(&mut h0, &mut h1);
        }
        [s1.iter().sum(), s2.iter().sum(), se.iter().sum()]
    }
}

/// `ROW` values of `v` from `k`.
#[inline(always)]
fn lane<const ROW: usize>(v: &[f32], k: usize) -> &[f32; ROW] {
    v[k..k + ROW].try_into().unwrap()
}

/// The frame row from `start` interpolated at + `a` px: `ROW` values from
/// `ROW` + 1 pixels. Past the buffer's end (the padding of a window on the
/// last row) zeros are read; the padding's gradients are 0.
#[inline(always)]
fn horizontal<const ROW: usize>(img: GrayView, start: usize, a: f32, out: &mut [f32; ROW]) {
    let mut tail = [0u8; MAX_ROW + 1];
    let px = match img.data.get(start..start + ROW + 1) {
        Some(px) => px,
        None => {
            let end = img.data.len().max(start);
            tail[..end - start].copy_from_slice(&img.data[start..end]);
            &tail[..ROW + 1]
        }
    };
    let (l, r): (&[u8; ROW], &[u8; ROW]) = (px[..ROW].try_into().unwrap(), px[1..].try_into().unwrap());
    for c in 0..ROW {
        let (l, r) = (l[c] as f32, r[c] as f32);
        out[c] = l + a * (r - l);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth, textured test image: sums of sines, periods of 20 px and
    /// more (bilinear interpolation of finer texture shifts LK's answer
    /// with the sub-pixel phase, OpenCV's alike).
    fn texture(x: f64, y: f64) -> f64 {
        128.0
            + 40.0 * (0.27 * x + 0.7).sin() * (0.21 * y).cos()
            + 30.0 * (0.17 * x - 0.25 * y).sin()
            + 20.0 * (0.3 * y + 0.13 * x).cos()
    }

    fn render(w: usize, h: usize, dx: f64, dy: f64) -> Vec<u8> {
        (0..w * h).map(|i| texture((i % w) as f64 - dx, (i / w) as f64 - dy).round().clamp(0.0, 255.0) as u8).collect()
    }

    fn tile_at(img: &[u8], w: usize, cx: usize, cy: usize, side: usize) -> Vec<u8> {
        let m = side / 2;
        (0..side * side).map(|i| img[(cy - m + i / side) * w + cx - m + i % side]).collect()
    }

    #[test]
    fn finds_a_sub_pixel_shift_from_a_pixel_away() {
        let (w, h) = (96, 80);
        let reference = render(w, h, 0.0, 0.0);
        let (win, side) = (13, 19);
        let mut t = TemplateWindows::new(4, win);
        let centres = [(30usize, 30usize), (60, 25), (45, 50), (70, 55)];
        for (j, &(x, y)) in centres.iter().enumerate() {
            t.set(j, &tile_at(&reference, w, x, y, side), side);
        }
        let (sx, sy) = (0.37f32, -0.62f32);
        let frame = render(w, h, sx as f64, sy as f64);
        let view = GrayView { data: &frame, stride: w, width: w, height: h };
        for (j, &(x, y)) in centres.iter().enumerate() {
            // Start a pixel off the truth in both directions.
            let f = t
                .track(j, view, [x as f32 + sx + 1.0, y as f32 + sy - 1.0], 20, 0.01, Photometry::SAME)
                .expect("tracked");
            assert!(
                (f.at[0] - (x as f32 + sx)).abs() < 0.03 && (f.at[1] - (y as f32 + sy)).abs() < 0.03,
                "template {j}: found {:?}, truth ({}, {})",
                f.at,
                x as f32 + sx,
                y as f32 + sy
            );
            assert!(f.error < 2.0, "template {j}: patch error {}", f.error);
        }
    }

    #[test]
    fn a_flat_template_or_a_window_leaving_the_image_is_not_tracked() {
        let (w, h) = (64, 64);
        let side = 19;
        let mut t = TemplateWindows::new(2, 13);
        t.set(0, &vec![100u8; side * side], side);
        let frame = render(w, h, 0.0, 0.0);
        let view = GrayView { data: &frame, stride: w, width: w, height: h };
        assert_eq!(t.track(0, view, [32.0, 32.0], 20, 0.01, Photometry::SAME), Err(Lost::Flat), "flat template");
        t.set(1, &tile_at(&frame, w, 32, 32, side), side);
        assert!(t.track(1, view, [32.0, 32.0], 20, 0.01, Photometry::SAME).is_ok());
        assert_eq!(
            t.track(1, view, [5.0, 32.0], 20, 0.01, Photometry::SAME),
            Err(Lost::Left([5.0, 32.0])),
            "window off the left edge"
        );
        assert_eq!(
            t.track(1, view, [32.0, 58.5], 20, 0.01, Photometry::SAME),
            Err(Lost::Left([32.0, 58.5])),
            "window off the bottom edge"
        );
    }

    #[test]
    fn a_brighter_frame_is_tracked_with_its_photometry_and_the_error_is_in_template_gray_levels() {
        let (w, h) = (96, 80);
        let reference = render(w, h, 0.0, 0.0);
        let (win, side) = (13, 19);
        let mut t = TemplateWindows::new(1, win);
        t.set(0, &tile_at(&reference, w, 48, 40, side), side);
        // frame = 0.8 · reference(shifted) + 20
        let frame: Vec<u8> = render(w, h, 0.3, 0.2).iter().map(|&v| (0.8 * v as f32 + 20.0).round() as u8).collect();
        let view = GrayView { data: &frame, stride: w, width: w, height: h };
        let f = t.track(0, view, [48.0, 40.0], 20, 0.01, Photometry { gain: 0.8, offset: 20.0 }).unwrap();
        assert!((f.at[0] - 48.3).abs() < 0.03 && (f.at[1] - 40.2).abs() < 0.03, "found {:?}", f.at);
        assert!(f.error < 1.0, "patch error {}", f.error);
        // Unmodelled, the same photometry leaves a large patch error.
        let plain = t.track(0, view, [48.0, 40.0], 20, 0.01, Photometry::SAME).unwrap();
        assert!(plain.error > 5.0 * f.error, "with photometry {}, without {}", f.error, plain.error);
    }

    #[test]
    fn agrees_with_opencv_lk_on_the_same_template() {
        use opencv::core::{Mat, Point2f, Size, TermCriteria, Vector};
        crate::rt::opencv::single_threaded().unwrap();
        let (w, h) = (96, 80);
        let reference = render(w, h, 0.0, 0.0);
        let frame = render(w, h, -0.8, 0.45);
        let (win, side) = (13, 19);
        let mut t = TemplateWindows::new(1, win);
        let (cx, cy) = (48usize, 40usize);
        t.set(0, &tile_at(&reference, w, cx, cy, side), side);
        let f = t
            .track(
                0,
                GrayView { data: &frame, stride: w, width: w, height: h },
                [cx as f32, cy as f32],
                20,
                0.01,
                Photometry::SAME,
            )
            .unwrap();
        let (a, b) = (
            Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &reference).unwrap(),
            Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &frame).unwrap(),
        );
        let p0: Vector<Point2f> = vec![Point2f::new(cx as f32, cy as f32)].into();
        let mut p1: Vector<Point2f> = p0.clone();
        let (mut st, mut err) = (Vector::<u8>::new(), Vector::<f32>::new());
        let crit =
            TermCriteria::new(opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS, 20, 0.01).unwrap();
        opencv::video::calc_optical_flow_pyr_lk(
            &a,
            &b,
            &p0,
            &mut p1,
            &mut st,
            &mut err,
            Size::new(win as i32, win as i32),
            0,
            crit,
            opencv::video::OPTFLOW_USE_INITIAL_FLOW,
            1e-4,
        )
        .unwrap();
        assert_eq!(st.get(0).unwrap(), 1);
        let q = p1.get(0).unwrap();
        // OpenCV's 5-bit fixed point against floats: a few thousandths of a pixel apart.
        assert!(
            (q.x - f.at[0]).abs() < 0.01 && (q.y - f.at[1]).abs() < 0.01,
            "ours {:?}, OpenCV ({}, {})",
            f.at,
            q.x,
            q.y
        );
        let truth = [cx as f32 - 0.8, cy as f32 + 0.45];
        let off = |p: [f32; 2]| ((p[0] - truth[0]).powi(2) + (p[1] - truth[1]).powi(2)).sqrt();
        assert!(
            off(f.at) <= off([q.x, q.y]) + 0.005,
            "ours {} px from the truth, OpenCV's {} px",
            off(f.at),
            off([q.x, q.y])
        );
    }
}
