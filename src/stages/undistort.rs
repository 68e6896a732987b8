//! The undistort stage: one `remap` per frame with a fixed-point lookup table
//! (CV_16SC2) built once at start-up, written straight into the loaned output
//! sample. The rectified image keeps the camera matrix, so everything after
//! this stage is a pinhole camera with `CameraModel::intrinsics()`.

use crate::camera::CameraModel;
use anyhow::{ensure, Context, Result};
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
        let k = Mat::from_slice_2d(&[
            [cam.fx, 0.0, cam.cx],
            [0.0, cam.fy, cam.cy],
            [0.0, 0.0, 1.0],
        ])?;
        let d = Mat::from_slice(&cam.dist)?;
        let (mut map1, mut map2) = (Mat::default(), Mat::default());
        let size = Size::new(cam.width as i32, cam.height as i32);
        calib3d::init_undistort_rectify_map(&k, &d, &core::no_array(), &k, size, core::CV_16SC2, &mut map1, &mut map2)
            .context("building the undistortion lookup table")?;
        Ok(Undistorter { map1, map2, width: cam.width as i32, height: cam.height as i32 })
    }

    pub fn pixels(&self) -> usize {
        (self.width * self.height) as usize
    }

    /// Rectify `src` into `dst` (both `width*height` gray bytes).
    pub fn apply(&self, src: &[u8], dst: &mut [u8]) -> Result<()> {
        ensure!(src.len() == self.pixels() && dst.len() == self.pixels(), "undistort: frame size mismatch");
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
        ensure!(src.len() == self.pixels(), "undistort: frame has {} bytes, expected {}", src.len(), self.pixels());
        let src_mat = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, src)?;
        let mut dst_mat = Mat::new_rows_cols_with_data_unsafe(self.height, self.width, core::CV_8UC1, dst.cast(), core::Mat_AUTO_STEP)?;
        imgproc::remap(&src_mat, &mut dst_mat, &self.map1, &self.map2, imgproc::INTER_LINEAR, core::BORDER_CONSTANT, Scalar::all(0.0))?;
        debug_assert_eq!(dst_mat.data() as *const u8, dst as *const u8, "remap reallocated its output");
        Ok(())
    }

    /// Rectify only the box `b` (x0, y0, x1, y1, exclusive ends; clipped to
    /// the image) into raw memory, and set every other pixel to 0: a
    /// keyframe guided by a prior pose is only looked at where the platform is.
    ///
    /// # Safety
    /// As `apply_raw`.
    pub unsafe fn apply_box_raw(&self, src: &[u8], dst: *mut u8, b: [u32; 4]) -> Result<()> {
        ensure!(src.len() == self.pixels(), "undistort: frame has {} bytes, expected {}", src.len(), self.pixels());
        let (w, h) = (self.width as usize, self.height as usize);
        let [x0, y0, x1, y1] = [b[0].min(w as u32), b[1].min(h as u32), b[2].min(w as u32), b[3].min(h as u32)].map(|v| v as usize);
        if x1 <= x0 || y1 <= y0 {
            // SAFETY: dst has w*h writable bytes (the caller's promise).
            unsafe { std::ptr::write_bytes(dst, 0, w * h) };
            return Ok(());
        }
        let src_mat = Mat::new_rows_cols_with_data::<u8>(self.height, self.width, src)?;
        let mut dst_mat = Mat::new_rows_cols_with_data_unsafe(self.height, self.width, core::CV_8UC1, dst.cast(), core::Mat_AUTO_STEP)?;
        let rect = core::Rect::new(x0 as i32, y0 as i32, (x1 - x0) as i32, (y1 - y0) as i32);
        {
            let mut dst_box = Mat::roi_mut(&mut dst_mat, rect)?;
            let (m1, m2) = (Mat::roi(&self.map1, rect)?, Mat::roi(&self.map2, rect)?);
            // The maps hold absolute source coordinates: the box's pixels read the whole frame as they must.
            imgproc::remap(&src_mat, &mut dst_box, &m1, &m2, imgproc::INTER_LINEAR, core::BORDER_CONSTANT, Scalar::all(0.0))?;
        }
        debug_assert_eq!(dst_mat.data() as *const u8, dst as *const u8, "remap reallocated its output");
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
    /// Per output pixel: source x, y (integer part) and sub-pixel index fy·32 + fx.
    src_xy: Vec<[i16; 2]>,
    frac: Vec<u16>,
    /// Per output pixel: the index of its source pixel when the 2x2 it
    /// reads is inside the frame (nearly all), else `EDGE`: the inner loop
    /// then does one load and one compare instead of four bounds checks.
    offset: Vec<u32>,
    width: usize,
    height: usize,
}

/// `RegionRectifier::offset` of a pixel whose bilinear neighbourhood leaves the frame.
const EDGE: u32 = u32::MAX;

impl RegionRectifier {
    pub fn new(und: &Undistorter) -> Result<Self> {
        let n = und.pixels();
        let xy: &[core::Vec2s] = und.map1.data_typed().context("undistort map1 (CV_16SC2)")?;
        let frac: &[u16] = und.map2.data_typed().context("undistort map2 (CV_16UC1)")?;
        ensure!(xy.len() == n && frac.len() == n, "undistort maps of unexpected size");
        let (w, h) = (und.width as i32, und.height as i32);
        let offset = xy
            .iter()
            .map(|v| {
                let (sx, sy) = (v[0] as i32, v[1] as i32);
                if sx >= 0 && sy >= 0 && sx + 1 < w && sy + 1 < h {
                    (sy * w + sx) as u32
                } else {
                    EDGE
                }
            })
            .collect();
        Ok(RegionRectifier { src_xy: xy.iter().map(|v| [v[0], v[1]]).collect(), frac: frac.to_vec(), offset, width: und.width as usize, height: und.height as usize })
    }

    /// Rectify the rows `y0..y1` and columns `x0..x1` of `dst` from the sensor
    /// frame `src` (both `width*height` bytes; the box is clipped to the image).
    pub fn apply_box(&self, src: &[u8], dst: &mut [u8], x0: i32, y0: i32, x1: i32, y1: i32) {
        let (w, h) = (self.width as i32, self.height as i32);
        let (x0, x1, y0, y1) = (x0.clamp(0, w) as usize, x1.clamp(0, w) as usize, y0.clamp(0, h) as usize, y1.clamp(0, h) as usize);
        if src.len() < self.width * self.height || dst.len() < self.width * self.height {
            return;
        }
        let at = |x: i32, y: i32| -> u32 {
            if x >= 0 && y >= 0 && x < w && y < h {
                src[y as usize * self.width + x as usize] as u32
            } else {
                0
            }
        };
        if x0 >= x1 {
            return;
        }
        let stride = self.width;
        for y in y0..y1 {
            let (a, b) = (y * stride + x0, y * stride + x1);
            for (((out, &o), &f), &[sx, sy]) in dst[a..b].iter_mut().zip(&self.offset[a..b]).zip(&self.frac[a..b]).zip(&self.src_xy[a..b]) {
                let f = f as u32;
                let (fx, fy) = (f & 31, f >> 5);
                let v = if o != EDGE {
                    let p = o as usize;
                    // SAFETY: `offset` is sy·w + sx only for 0 <= sx < w-1 and 0 <= sy < h-1, so p + stride + 1 < w*h <= src.len() (checked above).
                    let (a, b, c, d) = unsafe {
                        (*src.get_unchecked(p) as u32, *src.get_unchecked(p + 1) as u32, *src.get_unchecked(p + stride) as u32, *src.get_unchecked(p + stride + 1) as u32)
                    };
                    let top = a * (32 - fx) + b * fx;
                    let bottom = c * (32 - fx) + d * fx;
                    (top * (32 - fy) + bottom * fy + 512) >> 10
                } else {
                    let (sx, sy) = (sx as i32, sy as i32);
                    (at(sx, sy) * (32 - fx) * (32 - fy) + at(sx + 1, sy) * fx * (32 - fy) + at(sx, sy + 1) * (32 - fx) * fy + at(sx + 1, sy + 1) * fx * fy + 512) >> 10
                };
                *out = v as u8;
            }
        }
    }
}

/// The undistort stage loop: raw → rect (keyframes, to ORB) and raw →
/// rect_track (tracked frames, to the track stage). With `sensor_tracked`
/// the tracked frames are passed on as the sensor delivered them (the track
/// stage undistorts only its points): a copy instead of a remap.
///
/// `prior_max_age`: keyframes with a prior pose at most this many frames
/// old (`prior.rs`) are rectified only in the platform's box at that pose,
/// widened by what ORB reads around its search box; None: always whole.
pub fn run(
    shared: &super::Shared,
    links: &crate::rt::channel::Links,
    cam: &CameraModel,
    sensor_tracked: bool,
    prior_max_age: Option<u64>,
    barrier: &std::sync::Barrier,
) -> Result<super::StageReport> {
    use super::messages::{DropReason, MatchSet, STAGE_CAPTURE, STAGE_UNDISTORT};
    let len = (cam.width * cam.height) as usize;
    let (_node, rx, tx, und) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("undistort")?;
        let rx = links.frames_rx(&node, "raw")?;
        // Keyframes go to ORB, tracked frames to the track stage.
        let tx = links.frames_tx(&node, "rect", len)?;
        let tx_track = links.frames_tx(&node, "rect_track", len)?;
        let drops = links.merged_tx::<MatchSet>(&node, "matches")?;
        Ok((node, rx, (tx, tx_track, drops), Undistorter::new(cam)?))
    })?;
    let (tx, tx_track, drops) = tx;
    let mut report = super::StageReport::new(STAGE_UNDISTORT).with_intervals(shared);
    while let Some(input) = super::next_input(&rx, shared, STAGE_UNDISTORT, STAGE_CAPTURE)? {
        let mut hdr = *input.user_header();
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let t_in = report.arrive(&mut hdr, STAGE_CAPTURE);
        let tracked = hdr.kind == crate::measurement::FRAME_KIND_TRACKED;
        let tx = if tracked { &tx_track } else { &tx };
        if let Some(why) = super::unusable_image(shared, STAGE_UNDISTORT, &hdr, t_in, input.payload().len(), len) {
            super::forward_drop(&drops, shared, &hdr, why)?;
            continue;
        }
        let mut out = tx.publisher.loan_slice_uninit(len).map_err(|e| anyhow::anyhow!("undistort: loan: {e:?}"))?;
        // SAFETY: the loaned slice has `len` bytes, exclusively ours until sent;
        // remap writes every one of them.
        // A keyframe with a fresh prior pose: only the platform's box at it.
        let prior = match (tracked, prior_max_age) {
            (false, Some(age)) => shared.prior_for(&hdr, age),
            _ => None,
        };
        if tracked && sensor_tracked {
            // SAFETY: both are `len` bytes (checked above), distinct samples.
            unsafe { std::ptr::copy_nonoverlapping(input.payload().as_ptr(), out.payload_mut().as_mut_ptr().cast::<u8>(), len) };
        } else if let Some(p) = prior {
            let [x0, y0, x1, y1] = p.platform_box;
            hdr.prior_seq = p.seq;
            hdr.search_box = [x0, y0, x1, y1].map(|v| v.min(u16::MAX as u32) as u16);
            let b = super::orb::ORB_BORDER;
            unsafe { und.apply_box_raw(input.payload(), out.payload_mut().as_mut_ptr().cast(), [x0.saturating_sub(b), y0.saturating_sub(b), x1 + b, y1 + b])? };
        } else {
            unsafe { und.apply_raw(input.payload(), out.payload_mut().as_mut_ptr().cast())? };
        }
        drop(input);
        report.depart(&mut hdr);
        // SAFETY: every byte was written by remap above.
        let mut out = unsafe { out.assume_init() };
        *out.user_header_mut() = hdr;
        if !tx.delivered(out.send())? {
            super::forward_drop(&drops, shared, &hdr, DropReason::Overrun)?;
        }
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, STAGE_UNDISTORT);
    Ok(report.closed())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn region_rectifier_agrees_with_remap() {
        let cam = CameraModel::study();
        let und = Undistorter::new(&cam).unwrap();
        let n = und.pixels();
        // A textured sensor frame (values that vary in both directions).
        let src: Vec<u8> = (0..n).map(|i| ((i % 704) as u32 * 7 + (i / 704) as u32 * 13 + ((i * 2654435761) >> 24) as u32) as u8).collect();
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
