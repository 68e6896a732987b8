//! The undistort stage: sensor frames ("raw") → what the next stages read
//! ("rect" for ORB and "rect_pose" for the pose stage's refinement: each
//! keyframe on both; "rect_track" for the track stage).

use super::Result;
use crate::camera::CameraModel;
use crate::measure::undistort::Undistorter;

/// The undistort stage loop: raw → rect (keyframes, to ORB) and raw →
/// rect_track (tracked frames, to the track stage). With `sensor_tracked`
/// the tracked frames are passed on as the sensor delivered them (the track
/// stage undistorts only its points): a copy instead of a remap; with
/// `sensor_keyframes` (`[orb] sensor_frames`) the keyframes too (ORB
/// undistorts its keypoints, the pose stage's refinement only its windows).
///
/// `prior_max_age`: keyframes with a prior pose at most this many frames
/// old (`prior.rs`) are rectified only in the platform's box at that pose,
/// widened by what ORB reads around its search box; None: always whole.
pub fn run(
    ctx: &super::StageContext,
    cam: &CameraModel,
    sensor_tracked: bool,
    sensor_keyframes: bool,
    prior_max_age: Option<u64>,
) -> Result<super::StageReport, super::StageFailed> {
    super::guarded(&ctx.shared, crate::messages::StageId::Undistort, || {
        run_loop(ctx, cam, sensor_tracked, sensor_keyframes, prior_max_age)
    })
}

fn run_loop(
    ctx: &super::StageContext,
    cam: &CameraModel,
    sensor_tracked: bool,
    sensor_keyframes: bool,
    prior_max_age: Option<u64>,
) -> Result<super::StageReport> {
    let super::StageContext { shared, links, barrier, .. } = ctx;
    use crate::messages::{DropReason, MatchSet, StageId};
    let len = (cam.width * cam.height) as usize;
    let (_node, rx, tx, und) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("undistort")?;
        let rx = links.frames_rx(&node, "raw")?;
        // Keyframes go to ORB (and a copy to the pose stage), tracked frames to the track stage.
        let tx = links.frames_tx(&node, "rect", len)?;
        let tx_pose = links.frames_tx(&node, "rect_pose", len)?;
        let tx_track = links.frames_tx(&node, "rect_track", len)?;
        let drops = links.merged_tx::<MatchSet>(&node, "matches")?;
        Ok((node, rx, (tx, tx_pose, tx_track, drops), Undistorter::new(cam)?))
    })?;
    let (tx, tx_pose, tx_track, drops) = tx;
    let mut report = super::StageReport::new(StageId::Undistort).with_intervals(&shared.intervals);
    while let Some(input) = super::next_input(&rx, shared, StageId::Undistort, StageId::Capture)? {
        let mut hdr = *input.user_header();
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let t_in = report.arrive(&mut hdr, StageId::Capture);
        let tracked = hdr.kind == crate::messages::FRAME_KIND_TRACKED;
        let tx = if tracked { &tx_track } else { &tx };
        if let Some(why) = super::unusable_image(shared, StageId::Undistort, &hdr, t_in, input.payload().len(), len) {
            super::forward_drop(&drops, shared, &hdr, why)?;
            continue;
        }
        let output = if tracked { "rect_track" } else { "rect" };
        let mut out =
            tx.publisher.loan_slice_uninit(len).map_err(|source| super::StageError::Loan { output, len, source })?;
        // SAFETY: the loaned slice has `len` bytes, exclusively ours until sent;
        // remap writes every one of them.
        // A keyframe with a fresh prior pose: only the platform's box at it.
        let prior = match (tracked, prior_max_age) {
            (false, Some(age)) => shared.prior_for(&hdr, age),
            _ => None,
        };
        if let Some(p) = prior {
            // ORB searches the platform's box at the prior (rectified pixels either way).
            let [x0, y0, x1, y1] = p.platform_box;
            hdr.prior_seq = p.seq;
            hdr.search_box = [x0, y0, x1, y1].map(|v| v.min(u16::MAX as u32) as u16);
        }
        if (tracked && sensor_tracked) || (!tracked && sensor_keyframes) {
            // SAFETY: both are `len` bytes (checked above), distinct samples.
            unsafe {
                std::ptr::copy_nonoverlapping(
                    input.payload().as_ptr(),
                    out.payload_mut().as_mut_ptr().cast::<u8>(),
                    len,
                )
            };
        } else if let Some(p) = prior {
            let [x0, y0, x1, y1] = p.platform_box;
            let b = crate::measure::orb::ORB_BORDER;
            unsafe {
                und.apply_box_raw(
                    input.payload(),
                    out.payload_mut().as_mut_ptr().cast(),
                    [x0.saturating_sub(b), y0.saturating_sub(b), x1 + b, y1 + b],
                )?
            };
        } else {
            unsafe { und.apply_raw(input.payload(), out.payload_mut().as_mut_ptr().cast())? };
        }
        drop(input);
        report.depart(&mut hdr);
        // SAFETY: every byte was written by remap above.
        let mut out = unsafe { out.assume_init() };
        *out.user_header_mut() = hdr;
        // A keyframe needs both its readers: the pose stage's copy goes
        // first, and if its queue is full the keyframe is not sent to ORB
        // at all; so a keyframe either reaches both or is dropped, once.
        let reached_all = (tracked || send_copy(&tx_pose, &out, &hdr, len)?) && tx.delivered(out.send())?;
        if !reached_all {
            super::forward_drop(&drops, shared, &hdr, DropReason::Overrun)?;
        }
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, StageId::Undistort);
    Ok(report.closed())
}

/// Send a copy of the keyframe `image` to the pose stage; false when its queue is full.
fn send_copy(
    tx: &crate::rt::channel::Tx<[u8], crate::messages::FrameHeader>,
    image: &iceoryx2::sample_mut::SampleMut<iceoryx2::prelude::ipc::Service, [u8], crate::messages::FrameHeader>,
    hdr: &crate::messages::FrameHeader,
    len: usize,
) -> Result<bool> {
    let mut copy = tx.publisher.loan_slice_uninit(len).map_err(|source| super::StageError::Loan {
        output: "rect_pose",
        len,
        source,
    })?;
    // SAFETY: both samples hold `len` bytes; the copy is ours until sent, and
    // every byte of it is written here.
    let mut copy = unsafe {
        std::ptr::copy_nonoverlapping(image.payload().as_ptr(), copy.payload_mut().as_mut_ptr().cast::<u8>(), len);
        copy.assume_init()
    };
    *copy.user_header_mut() = *hdr;
    Ok(tx.delivered(copy.send())?)
}
