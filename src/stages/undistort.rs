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
}

/// The undistort stage loop: raw → rect (keyframes, to ORB) and raw →
/// rect_track (tracked frames, to the track stage). With `sensor_tracked`
/// the tracked frames are passed on as the sensor delivered them (the track
/// stage undistorts only its points): a copy instead of a remap.
pub fn run(shared: &super::Shared, links: &crate::rt::channel::Links, cam: &CameraModel, sensor_tracked: bool, barrier: &std::sync::Barrier) -> Result<super::StageReport> {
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
    let mut report = super::StageReport::new(STAGE_UNDISTORT);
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
        if tracked && sensor_tracked {
            // SAFETY: both are `len` bytes (checked above), distinct samples.
            unsafe { std::ptr::copy_nonoverlapping(input.payload().as_ptr(), out.payload_mut().as_mut_ptr().cast::<u8>(), len) };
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
