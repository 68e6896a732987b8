//! The undistort stage: one `remap` per frame with a fixed-point lookup table
//! (CV_16SC2) built once at start-up, written straight into the loaned output
//! sample. The rectified image keeps the camera matrix, so everything after
//! this stage is a pinhole camera with `CameraModel::intrinsics()`.

use crate::camera::CameraModel;
use crate::measure::error::{MeasureError, Result};
use opencv::core::{self, Mat, Scalar, Size};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};

pub struct Undistorter {
    map1: Mat,
    map2: Mat,
    width: i32,
    height: i32,
}

impl Undistorter {
    pub fn new(cam: &CameraModel) -> Result<Self> {
        crate::rt::opencv::single_threaded()?;
        let k = Mat::from_slice_2d(&[[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])?;
        let d = Mat::from_slice(&cam.dist)?;
        let (mut map1, mut map2) = (Mat::default(), Mat::default());
        let size = Size::new(cam.width as i32, cam.height as i32);
        calib3d::init_undistort_rectify_map(&k, &d, &core::no_array(), &k, size, core::CV_16SC2, &mut map1, &mut map2)
            .map_err(MeasureError::opencv_while("building the undistortion lookup table"))?;
        Ok(Undistorter { map1, map2, width: cam.width as i32, height: cam.height as i32 })
    }

    pub fn pixels(&self) -> usize {
        (self.width * self.height) as usize
    }

    /// A sensor frame of this camera's size, or the error that names both sizes.
    fn check_frame(&self, src: &[u8]) -> Result<()> {
        MeasureError::check_len("undistort", "the frame", src.len(), self.pixels())
    }

    /// Rectify `src` into `dst` (both `width*height` gray bytes).
    pub fn apply(&self, src: &[u8], dst: &mut [u8]) -> Result<()> {
        self.check_frame(src)?;
        MeasureError::check_len("undistort", "the output", dst.len(), self.pixels())?;
        // SAFETY: dst is a live, exclusive buffer of width*height bytes for the whole call.
        unsafe { self.apply_raw(src, dst.as_mut_ptr()) }
    }

    /// Rectify into raw memory (a loaned, not yet initialised shared-memory
    /// sample): remap writes every output pixel (constant border), so the
    /// memory is fully initialised afterwards.
    ///
    /// # Safety
    /// `dst` must point to `width*height` writable bytes not aliased elsewhere.
    pub unsafe fn apply_raw(&self, src: &[u8], dst: *mut u8) -> Result<()> {
        self.check_frame(src)?;
        let src_mat = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, src)?;
        let mut dst_mat = Mat::new_rows_cols_with_data_unsafe(
            self.height,
            self.width,
            core::CV_8UC1,
            dst.cast(),
            core::Mat_AUTO_STEP,
        )?;
        imgproc::remap(
            &src_mat,
            &mut dst_mat,
            &self.map1,
            &self.map2,
            imgproc::INTER_LINEAR,
            core::BORDER_CONSTANT,
            Scalar::all(0.0),
        )?;
        debug_assert_eq!(dst_mat.data(), dst as *const u8, "remap reallocated its output");
        Ok(())
    }

    /// Rectify only the box `b` (x0, y0, x1, y1, exclusive ends; clipped to
    /// the image) into raw memory, and set every other pixel to 0: a
    /// keyframe guided by a prior pose is only looked at where the platform is.
    ///
    /// # Safety
    /// As `apply_raw`.
    pub unsafe fn apply_box_raw(&self, src: &[u8], dst: *mut u8, b: [u32; 4]) -> Result<()> {
        self.check_frame(src)?;
        let (w, h) = (self.width as usize, self.height as usize);
        let [x0, y0, x1, y1] =
            [b[0].min(w as u32), b[1].min(h as u32), b[2].min(w as u32), b[3].min(h as u32)].map(|v| v as usize);
        if x1 <= x0 || y1 <= y0 {
            // SAFETY: dst has w*h writable bytes (the caller's promise).
            unsafe { std::ptr::write_bytes(dst, 0, w * h) };
            return Ok(());
        }
        let src_mat = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, src)?;
        let mut dst_mat = Mat::new_rows_cols_with_data_unsafe(
            self.height,
            self.width,
            core::CV_8UC1,
            dst.cast(),
            core::Mat_AUTO_STEP,
        )?;
        let rect = core::Rect::new(x0 as i32, y0 as i32, (x1 - x0) as i32, (y1 - y0) as i32);
        {
            let mut dst_box = Mat::roi_mut(&mut dst_mat, rect)?;
            let (m1, m2) = (Mat::roi(&self.map1, rect)?, Mat::roi(&self.map2, rect)?);
            // The maps hold absolute source coordinates: the box's pixels read the whole frame as they must.
            imgproc::remap(
                &src_mat,
                &mut dst_box,
                &m1,
                &m2,
                imgproc::INTER_LINEAR,
                core::BORDER_CONSTANT,
                Scalar::all(0.0),
            )?;
        }
        debug_assert_eq!(dst_mat.data(), dst as *const u8, "remap reallocated its output");
        // SAFETY: every range below lies inside the w*h bytes of dst.
        unsafe {
            std::ptr::write_bytes(dst, 0, y0 * w);
            for y in y0..y1 {
                std::ptr::write_bytes(dst.add(y * w), 0, x0);
                std::ptr::write_bytes(dst.add(y * w + x1), 0, w - x1);
            }
            std::ptr::write_bytes(dst.add(y1 * w), 0, (h - y1) * w);
        }
        Ok(())
    }
}

/// Rectifying only parts of a frame, from the same fixed-point table as
/// `Undistorter` (OpenCV's CV_16SC2 source pixel + 5-bit sub-pixel index),
/// in plain Rust: a tracked frame measured by the refiner reads only the
/// windows around its points, a small share of the image, so remapping the
/// whole frame (the undistort stage's biggest cost) is not needed.
/// Bilinear like remap's INTER_LINEAR with a constant 0 border; results agree
/// with remap to one gray level (rounding of the weights).
pub struct RegionRectifier {
    /// Per output pixel: source x, y (integer part), for pixels sampled partly outside the frame.
    src_xy: Vec<[i16; 2]>,
    /// Per output pixel, one word: the offset of its source pixel's 2x2
    /// neighbourhood in the frame (`BORDER` when the neighbourhood leaves
    /// the frame) above the 10-bit sub-pixel index fy·32 + fx. One load per
    /// pixel, 4 bytes instead of 6: the boxes of a tracked frame read ~70 000
    /// of them from a table bigger than the L2 cache.
    packed: Vec<u32>,
    /// The four bilinear weights (sum 1024) of each sub-pixel index, as remap's table.
    weights: Vec<[u16; 4]>,
    width: usize,
    height: usize,
}

/// Bits of `RegionRectifier::packed` holding the sub-pixel index.
const FRAC_BITS: u32 = 10;

/// The offset field of a pixel sampled partly outside the frame.
const BORDER: u32 = u32::MAX >> FRAC_BITS;

impl RegionRectifier {
    pub fn new(und: &Undistorter) -> Result<Self> {
        let n = und.pixels();
        let xy: &[core::Vec2s] =
            und.map1.data_typed().map_err(MeasureError::opencv_while("undistort map1 (CV_16SC2)"))?;
        let frac: &[u16] = und.map2.data_typed().map_err(MeasureError::opencv_while("undistort map2 (CV_16UC1)"))?;
        if xy.len() != n || frac.len() != n {
            return Err(MeasureError::Misuse { part: "undistort", problem: "maps of unexpected size" });
        }
        let (w, h) = (und.width, und.height);
        if (n as u64) >= BORDER as u64 {
            return Err(MeasureError::DoesNotFit {
                key: "camera.width/height",
                problem: format!("undistort: {w}x{h} is too large for the region rectifier's table"),
            });
        }
        let packed = xy
            .iter()
            .zip(frac)
            .map(|(v, &f)| {
                let (sx, sy) = (v[0] as i32, v[1] as i32);
                let offset = if sx >= 0 && sy >= 0 && sx + 1 < w && sy + 1 < h { (sy * w + sx) as u32 } else { BORDER };
                (offset << FRAC_BITS) | (f as u32 & ((1 << FRAC_BITS) - 1))
            })
            .collect();
        let weights = (0..1024u16).map(|f| {
            let (fx, fy) = (f & 31, f >> 5);
            [(32 - fx) * (32 - fy), fx * (32 - fy), (32 - fx) * fy, fx * fy]
        });
        Ok(RegionRectifier {
            src_xy: xy.iter().map(|v| [v[0], v[1]]).collect(),
            packed,
            weights: weights.collect(),
            width: w as usize,
            height: h as usize,
        })
    }

    /// Rectify the rows `y0..y1` and columns `x0..x1` of `dst` from the sensor
    /// frame `src` (both `width*height` bytes; the box is clipped to the image).
    pub fn apply_box(&self, src: &[u8], dst: &mut [u8], x0: i32, y0: i32, x1: i32, y1: i32) {
        let (w, h) = (self.width as i32, self.height as i32);
        let (x0, x1, y0, y1) =
            (x0.clamp(0, w) as usize, x1.clamp(0, w) as usize, y0.clamp(0, h) as usize, y1.clamp(0, h) as usize);
        if src.len() < self.width * self.height || dst.len() < self.width * self.height || x0 >= x1 {
            return;
        }
        for y in y0..y1 {
            let (a, b) = (y * self.width + x0, y * self.width + x1);
            self.rectify_run(src, a, &mut dst[a..b]);
        }
    }

    /// Rectify the `side`×`side` box with its top-left pixel at (x0, y0)
    /// (inside the image) from the sensor frame `src` into `out`, row-major
    /// with `side`-px rows: a track's own window box.
    pub fn apply_box_compact(&self, src: &[u8], x0: usize, y0: usize, side: usize, out: &mut [u8]) {
        assert!(
            x0 + side <= self.width
                && y0 + side <= self.height
                && out.len() >= side * side
                && src.len() >= self.width * self.height,
            "apply_box_compact: the box leaves the image"
        );
        for r in 0..side {
            let a = (y0 + r) * self.width + x0;
            self.rectify_run(src, a, &mut out[r * side..(r + 1) * side]);
        }
    }

    /// The rectified pixels a .. a + dst.len() (row-major image indices, one
    /// row) into `dst`; `src` holds a whole frame.
    #[inline]
    fn rectify_run(&self, src: &[u8], a: usize, dst: &mut [u8]) {
        let (w, h) = (self.width as i32, self.height as i32);
        let at = |x: i32, y: i32| -> u32 {
            if x >= 0 && y >= 0 && x < w && y < h {
                src[y as usize * self.width + x as usize] as u32
            } else {
                0
            }
        };
        let stride = self.width;
        let weights = &self.weights[..1024];
        let b = a + dst.len();
        for (i, (out, &word)) in dst.iter_mut().zip(&self.packed[a..b]).enumerate() {
            // The same integer sum as remap's INTER_LINEAR (5-bit weights).
            let [w0, w1, w2, w3] = weights[(word & ((1 << FRAC_BITS) - 1)) as usize].map(u32::from);
            let o = word >> FRAC_BITS;
            let v = if o != BORDER {
                let p = o as usize;
                // SAFETY: `packed` holds only neighbourhoods inside the frame besides BORDER (built in `new`), so p + stride + 1 < w*h <= src.len() (checked by the callers).
                let (a, b, c, d) = unsafe {
                    (
                        *src.get_unchecked(p) as u32,
                        *src.get_unchecked(p + 1) as u32,
                        *src.get_unchecked(p + stride) as u32,
                        *src.get_unchecked(p + stride + 1) as u32,
                    )
                };
                (a * w0 + b * w1 + c * w2 + d * w3 + 512) >> 10
            } else {
                let [sx, sy] = self.src_xy[a + i].map(i32::from);
                (at(sx, sy) * w0 + at(sx + 1, sy) * w1 + at(sx, sy + 1) * w2 + at(sx + 1, sy + 1) * w3 + 512) >> 10
            };
            *out = v as u8;
        }
    }
}

/// The lens geometry between the sensor image and the rectified one, for
/// stages that work on sensor frames and rectify only what they use: a box
/// of the rectified image as the sensor box that holds it, and sensor
/// pixels (keypoints) as rectified pixels. Plain arithmetic, no table.
#[derive(Debug, Clone, Copy)]
pub struct SensorGeometry {
    cam: CameraModel,
}

impl SensorGeometry {
    pub fn new(cam: &CameraModel) -> Self {
        SensorGeometry { cam: *cam }
    }

    /// The sensor pixel a rectified pixel is sampled from (as the undistort table has it).
    pub fn distort_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        let c = &self.cam;
        let (x, y) = c.distort_normalized((u - c.cx) / c.fx, (v - c.cy) / c.fy);
        (c.fx * x + c.cx, c.fy * y + c.cy)
    }

    /// A sensor pixel as a rectified pixel (Newton on the distortion, a few steps).
    pub fn rectify_pixel(&self, u: f32, v: f32) -> (f32, f32) {
        let c = &self.cam;
        let r = c.ray_of_distorted_pixel(u as f64, v as f64);
        ((c.fx * r.x + c.cx) as f32, (c.fy * r.y + c.cy) as f32)
    }

    /// The sensor box (x0, y0, x1, y1, exclusive ends, clipped to the image)
    /// that holds every pixel the rectified box `b` is sampled from. The lens
    /// maps the box's outline onto the outline of its image, so the outline,
    /// sampled every 4 px, bounds it; +2 px for the bilinear neighbour and
    /// the sampling's chords.
    pub fn sensor_box(&self, b: [u32; 4]) -> [u32; 4] {
        let [x0, y0, x1, y1] = b.map(|v| v as f64);
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        let mut add = |u: f64, v: f64| {
            let (x, y) = self.distort_pixel(u, v);
            lo = [lo[0].min(x), lo[1].min(y)];
            hi = [hi[0].max(x), hi[1].max(y)];
        };
        let steps = |a: f64, b: f64| ((b - a) / 4.0).ceil().max(1.0) as usize;
        let (nx, ny) = (steps(x0, x1), steps(y0, y1));
        for i in 0..=nx {
            let u = x0 + (x1 - x0) * i as f64 / nx as f64;
            add(u, y0);
            add(u, y1);
        }
        for i in 0..=ny {
            let v = y0 + (y1 - y0) * i as f64 / ny as f64;
            add(x0, v);
            add(x1, v);
        }
        let (w, h) = (self.cam.width as f64, self.cam.height as f64);
        let clip = |v: f64, n: f64| v.clamp(0.0, n) as u32;
        [
            clip((lo[0] - 2.0).floor(), w),
            clip((lo[1] - 2.0).floor(), h),
            clip((hi[0] + 2.0).ceil(), w),
            clip((hi[1] + 2.0).ceil(), h),
        ]
    }
}

/// Rectifying only the windows around where a pose puts some platform
/// points, into a frame-sized buffer of its own: the refiner on a sensor
/// frame (tracked frames with `[tracking] method = "refine"`, keyframes with
/// `[orb] sensor_frames`) reads just these. Pixels outside the windows keep
/// whatever an earlier frame left there; the refiner reads none of them.
pub struct WindowRectifier {
    rectifier: RegionRectifier,
    buf: Vec<u8>,
    k: crate::camera::Intrinsics,
    /// Half side (px) of the box rectified around each point's projection.
    half_box: i32,
    /// Per image row, a bit per pixel of the boxes to rectify (all clear between calls).
    box_rows: Vec<u64>,
    /// The runs the last `at` rectified: row, first and one-past-last column.
    runs: Vec<[u16; 3]>,
}

impl WindowRectifier {
    pub fn new(cam: &CameraModel, half_box: i32) -> Result<Self> {
        let und = Undistorter::new(cam)?;
        let words = (cam.width as usize).div_ceil(64) * cam.height as usize;
        // Runs of one row are a box wide at least and a pixel apart: capacity for every row full of them.
        let runs =
            Vec::with_capacity(cam.height as usize * (cam.width as usize / (2 * half_box.max(0) as usize + 2) + 2));
        Ok(WindowRectifier {
            rectifier: RegionRectifier::new(&und)?,
            buf: vec![0u8; und.pixels()],
            k: cam.intrinsics(),
            half_box,
            box_rows: vec![0u64; words],
            runs,
        })
    }

    /// Rectify the boxes around where `pose` projects each of `points`
    /// (platform frame) from the sensor frame `frame`; the rectified buffer.
    pub fn around(
        &mut self,
        frame: &[u8],
        pose: &crate::geometry::Se3,
        points: impl Iterator<Item = [f32; 3]>,
    ) -> &[u8] {
        let k = self.k;
        let centres = points.filter_map(move |p| {
            let c = pose.rot * nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + pose.t;
            k.project(&c).map(|q| (q.x.round() as i32, q.y.round() as i32))
        });
        self.at(frame, centres)
    }

    /// Rectify the boxes around the rectified pixels `centres` from the
    /// sensor frame `frame`; the rectified buffer. Neighbouring boxes
    /// overlap: their union, row by row, is rectified once.
    pub fn at(&mut self, frame: &[u8], centres: impl Iterator<Item = (i32, i32)>) -> &[u8] {
        let (w, h) = (self.rectifier.width as i32, self.rectifier.height as i32);
        let (half, words) = (self.half_box, (w as usize).div_ceil(64));
        let (mut y_lo, mut y_hi) = (h, 0);
        for (u, v) in centres {
            let (x0, x1, y0, y1) = (
                (u - half).clamp(0, w) as usize,
                (u + half + 1).clamp(0, w) as usize,
                (v - half).clamp(0, h),
                (v + half + 1).clamp(0, h),
            );
            (y_lo, y_hi) = (y_lo.min(y0), y_hi.max(y1));
            for y in y0 as usize..y1 as usize {
                set_bits(&mut self.box_rows[y * words..(y + 1) * words], x0, x1);
            }
        }
        self.runs.clear();
        for y in y_lo..y_hi {
            let row = &mut self.box_rows[y as usize * words..(y as usize + 1) * words];
            let (rectifier, buf, runs) = (&self.rectifier, &mut self.buf, &mut self.runs);
            for_runs(row, w as usize, |x0, x1| {
                rectifier.apply_box(frame, buf, x0 as i32, y, x1 as i32, y + 1);
                runs.push([y as u16, x0 as u16, x1 as u16]);
            });
            row.fill(0);
        }
        &self.buf
    }

    /// The runs of pixels (row, first column, one past the last) that the
    /// last `at` rectified; only these of `rectified()` are this frame's.
    pub fn runs(&self) -> &[[u16; 3]] {
        &self.runs
    }

    /// Rectify the whole sensor frame `frame` (a search that reads far beyond any box).
    pub fn whole(&mut self, frame: &[u8]) -> &[u8] {
        let (w, h) = (self.rectifier.width as i32, self.rectifier.height as i32);
        self.rectifier.apply_box(frame, &mut self.buf, 0, 0, w, h);
        &self.buf
    }

    /// The buffer as the last `around`, `at` or `whole` left it.
    pub fn rectified(&self) -> &[u8] {
        &self.buf
    }

    /// The rectified image's width and height.
    pub fn size(&self) -> (usize, usize) {
        (self.rectifier.width, self.rectifier.height)
    }

    /// Rectify one `side`×`side` box (top-left pixel (x0, y0), inside the
    /// image) of the sensor frame `frame` into `out` (`side`-px rows), not
    /// into the buffer: `RegionRectifier::apply_box_compact`.
    pub fn box_into(&self, frame: &[u8], x0: usize, y0: usize, side: usize, out: &mut [u8]) {
        self.rectifier.apply_box_compact(frame, x0, y0, side, out)
    }
}

/// Set bits `x0..x1` of a row bitmap (64 pixels a word).
fn set_bits(row: &mut [u64], x0: usize, x1: usize) {
    if x0 >= x1 {
        return;
    }
    let first = x0 / 64;
    for (k, word) in row.iter_mut().enumerate().take((x1 - 1) / 64 + 1).skip(first) {
        let (lo, hi) = (x0.max(k * 64) - k * 64, x1.min(k * 64 + 64) - k * 64);
        let upto = if hi == 64 { u64::MAX } else { (1u64 << hi) - 1 };
        *word |= upto & !((1u64 << lo) - 1);
    }
}

/// Call `f(x0, x1)` for every run of set bits of a row bitmap (`width` pixels).
fn for_runs(row: &[u64], width: usize, mut f: impl FnMut(usize, usize)) {
    let mut start: Option<usize> = None;
    for (k, &word) in row.iter().enumerate() {
        let base = k * 64;
        let mut b = 0u32;
        // Jump from edge to edge of the runs: the next set bit, then the next clear one.
        while b < 64 {
            let rest = if start.is_none() { word >> b } else { !word >> b };
            if rest == 0 {
                break;
            }
            b += rest.trailing_zeros();
            match start.take() {
                None => start = Some(base + b as usize),
                Some(s) => f(s, base + b as usize),
            }
        }
    }
    if let Some(s) = start {
        f(s, width.min(row.len() * 64));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sensor_box_holds_every_source_pixel_and_keypoints_come_back_rectified() {
        let cam = CameraModel::study();
        let g = SensorGeometry::new(&cam);
        let und = Undistorter::new(&cam).unwrap();
        let xy: &[core::Vec2s] = und.map1.data_typed().unwrap();
        for b in [[80u32, 0, 624, 396], [150, 60, 550, 330], [0, 0, 704, 396], [300, 150, 320, 170]] {
            let s = g.sensor_box(b);
            // Every rectified pixel of the box reads its 2x2 source neighbourhood inside the sensor box (or off the sensor).
            for v in b[1]..b[3] {
                for u in b[0]..b[2] {
                    let p = xy[(v * cam.width + u) as usize];
                    let (sx, sy) = (p[0] as i32, p[1] as i32);
                    let on_sensor = sx >= 0 && sy >= 0 && sx + 1 < cam.width as i32 && sy + 1 < cam.height as i32;
                    assert!(
                        !on_sensor
                            || (sx >= s[0] as i32 && sy >= s[1] as i32 && sx + 1 < s[2] as i32 && sy + 1 < s[3] as i32),
                        "box {b:?} -> {s:?} misses ({u},{v}) <- ({sx},{sy})"
                    );
                }
            }
        }
        for (u, v) in [(10.0, 10.0), (352.0, 198.0), (640.0, 380.0), (100.5, 300.25)] {
            let (x, y) = g.distort_pixel(u, v);
            let (ru, rv) = g.rectify_pixel(x as f32, y as f32);
            assert!(
                (ru as f64 - u).abs() < 1e-3 && (rv as f64 - v).abs() < 1e-3,
                "({u},{v}) -> ({x},{y}) -> ({ru},{rv})"
            );
        }
    }

    #[test]
    fn box_rows_give_the_union_of_the_boxes() {
        let mut row = [0u64; 3];
        set_bits(&mut row, 10, 30);
        set_bits(&mut row, 25, 70);
        set_bits(&mut row, 128, 150);
        set_bits(&mut row, 170, 180);
        let mut runs = Vec::new();
        for_runs(&row, 180, |a, b| runs.push((a, b)));
        assert_eq!(runs, vec![(10, 70), (128, 150), (170, 180)]);
        let mut row = [u64::MAX, 0];
        set_bits(&mut row, 64, 128);
        let mut runs = Vec::new();
        for_runs(&row, 128, |a, b| runs.push((a, b)));
        assert_eq!(runs, vec![(0, 128)]);
    }

    #[test]
    fn region_rectifier_agrees_with_remap() {
        let cam = CameraModel::study();
        let und = Undistorter::new(&cam).unwrap();
        let n = und.pixels();
        // A textured sensor frame (values that vary in both directions).
        let src: Vec<u8> = (0..n)
            .map(|i| ((i % 704) as u32 * 7 + (i / 704) as u32 * 13 + ((i * 2654435761) >> 24) as u32) as u8)
            .collect();
        let mut want = vec![0u8; n];
        und.apply(&src, &mut want).unwrap();
        let rr = RegionRectifier::new(&und).unwrap();
        let mut got = vec![0u8; n];
        rr.apply_box(&src, &mut got, -5, -5, 800, 500); // clipped to the image
        let worst = want.iter().zip(&got).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
        assert!(worst <= 1, "differs from remap by {worst} gray levels");
        // A box writes only inside itself.
        let mut part = vec![7u8; n];
        rr.apply_box(&src, &mut part, 100, 50, 120, 60);
        assert_eq!(part[49 * 704 + 110], 7);
        assert_eq!(part[55 * 704 + 99], 7);
        assert!((part[55 * 704 + 110] as i32 - want[55 * 704 + 110] as i32).abs() <= 1);
    }
}
