//! The ORB stage: keyframes' rectified images ("rect") → ORB features ("features").

use super::Result;
use crate::measure::orb::{intersect, OrbConfig, OrbExtractor};

/// The ORB stage loop: rect → features (with `cfg.sensor_frames` the
/// keyframes arrive as the sensor delivered them, `OrbExtractor::for_keyframes`).
/// `bounds`: where keyframe features can match at all (the keyframe
/// matcher's `search_bounds()`; None: the whole image).
pub fn run(
    ctx: &super::StageContext,
    cfg: &OrbConfig,
    bounds: Option<[u32; 4]>,
    cam: &crate::camera::CameraModel,
) -> Result<super::StageReport, super::StageFailed> {
    super::guarded(&ctx.shared, crate::messages::StageId::Orb, || run_loop(ctx, cfg, bounds, cam))
}

fn run_loop(
    ctx: &super::StageContext,
    cfg: &OrbConfig,
    bounds: Option<[u32; 4]>,
    cam: &crate::camera::CameraModel,
) -> Result<super::StageReport> {
    let super::StageContext { shared, links, handoffs, barrier } = ctx;
    use crate::messages::{DropReason, Features, MatchSet, StageId};
    let (_node, rx, tx, mut orb) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("orb")?;
        let rx = links.frames_rx(&node, "rect")?;
        let tx = links.tx::<Features>(&node, "features")?;
        let drops = links.merged_tx::<MatchSet>(&node, "matches")?;
        Ok((node, rx, (tx, drops), OrbExtractor::for_keyframes(cfg, cam)?))
    })?;
    let (tx, drops) = tx;
    // Where keyframe features can match at all (this reference's envelope).
    let mut bounds = bounds;
    let mut epoch = shared.control.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    let mut report = super::StageReport::new(StageId::Orb).with_intervals(&shared.intervals);
    let (width, height) = (cam.width, cam.height);
    let len = (width * height) as usize;
    while let Some(input) = super::next_input(&rx, shared, StageId::Orb, StageId::Undistort)? {
        let mut hdr = *input.user_header();
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let t_in = report.arrive(&mut hdr, StageId::Undistort);
        // A new reference has its own search bounds.
        if hdr.ref_epoch != epoch {
            if let Some(b) = handoffs.orb_bounds.take(hdr.ref_epoch) {
                bounds = b;
                epoch = hdr.ref_epoch;
            }
        }
        // A keyframe guided by a prior pose was rectified only around the platform: search there.
        orb.set_search_bounds(intersect(bounds, hdr.search_box()));
        if let Some(why) = super::unusable_image(shared, StageId::Orb, &hdr, t_in, input.payload().len(), len) {
            super::forward_drop(&drops, shared, &hdr, why)?;
            continue;
        }
        let mut out = tx.loan_zeroed()?;
        let feats: &mut Features = out.payload_mut();
        let n = orb.extract(input.payload(), width, height, &mut feats.keypoints, &mut feats.descriptors)?;
        drop(input);
        if n == 0 {
            // A keyframe that found nothing (the next frame tries again).
            drop(out);
            super::forward_drop(&drops, shared, &hdr, DropReason::NoFeatures)?;
            report.charge(hdr.kind, cpu0);
            continue;
        }
        feats.count = n as u32;
        report.depart(&mut hdr);
        feats.hdr = hdr;
        if !tx.delivered(out.send())? {
            super::forward_drop(&drops, shared, &hdr, DropReason::Overrun)?;
        }
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, StageId::Orb);
    Ok(report.closed())
}
