//! The track stage: tracked frames ("rect_track") → tracked 2D–3D pairs ("matches").

use super::Result;
use crate::camera::CameraModel;
use crate::geometry::Se3;
use crate::measure::policy;
use crate::measure::track::{Follower, TrackStats, TrackingConfig};
use crate::messages::MAX_CORRESPONDENCES;
use crate::reference::ReferenceKeyframe;

/// The track stage loop: tracked frames ("rect_track") → tracked 2D–3D pairs
/// ("matches", merged with the match stage's) for the pose stage. Seeds and
/// poses come back from the pose stage ("seed"), taken without waiting
/// whenever a frame arrives: the stage blocks on its frames only. Every frame
/// received goes on to the pose stage (lost tracks as an empty set, which the
/// pose stage refuses as invalid), so the accounting stays exact.
pub fn run(
    ctx: &super::StageContext,
    cfg: &TrackingConfig,
    refine: &crate::measure::refine::RefineConfig,
    reference: &ReferenceKeyframe,
    cam: &CameraModel,
) -> Result<super::StageReport, super::StageFailed> {
    super::guarded(&ctx.shared, crate::messages::StageId::Track, || run_loop(ctx, cfg, refine, reference, cam))
}

fn run_loop(
    ctx: &super::StageContext,
    cfg: &TrackingConfig,
    refine: &crate::measure::refine::RefineConfig,
    reference: &ReferenceKeyframe,
    cam: &CameraModel,
) -> Result<super::StageReport> {
    let super::StageContext { shared, links, handoffs, barrier } = ctx;
    use crate::messages::{DropReason, MatchSet, Seed, StageId};
    use nalgebra::Rotation3;
    let (_node, rx, seeds, tx, mut tracker) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("track")?;
        let rx = links.frames_rx(&node, "rect_track")?;
        let seeds = links.rx::<Seed>(&node, "seed")?;
        let tx = links.merged_tx::<MatchSet>(&node, "matches")?;
        let tracker = Follower::new(cfg, refine, reference, cam)?;
        Ok((node, rx, seeds, tx, tracker))
    })?;
    let mut report = super::StageReport::new(StageId::Track).with_intervals(&shared.intervals);
    let len = (reference.width * reference.height) as usize;
    // The newest pose measured, and the seq it belongs to.
    let mut pose: Option<(u64, Se3)> = None;
    // Seq of the keyframe the tracks were seeded from (0: not seeded yet).
    let mut seeded_from: u64 = 0;
    // The reference epoch of the tracker's template and of its tracks.
    let mut epoch = shared.control.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    while let Some(input) = super::next_input(&rx, shared, StageId::Track, StageId::Undistort)? {
        let mut hdr = *input.user_header();
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let t_in = report.arrive(&mut hdr, StageId::Undistort);
        // The first frame of a new reference epoch: change over to a tracker
        // built on the new reference (off this thread). It has no tracks yet:
        // the epoch's first frame is a keyframe, whose seed brings them.
        if hdr.ref_epoch != epoch {
            if let Some(new) = handoffs.tracker.take(hdr.ref_epoch) {
                handoffs.tracker.retire(std::mem::replace(&mut tracker, new));
                epoch = hdr.ref_epoch;
                pose = None;
            }
        }
        // Take every seed / pose that came back meanwhile: the newest pose is
        // the prediction; a keyframe's seed re-seeds the tracks even when
        // tracked frames captured after it were measured first.
        while let Some(s) = seeds.recv(std::time::Duration::ZERO)? {
            let seed: &Seed = &s;
            if seed.ref_epoch != epoch {
                continue; // measured against another reference: its points and pose are not this tracker's
            }
            let r = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_row_slice(&seed.rot));
            let p = Se3::new(r, nalgebra::Vector3::from_row_slice(&seed.t));
            if pose.is_none_or(|(seq, _)| seed.seq > seq) {
                pose = Some((seed.seq, p));
            }
            if seed.count > 0 && seed.seq > seeded_from {
                let all = [true; MAX_CORRESPONDENCES];
                let n = (seed.count as usize).min(MAX_CORRESPONDENCES);
                tracker.seed(&seed.pairs[..n], &all[..n], &p, None)?;
                seeded_from = seed.seq;
            }
        }
        let why = super::unusable_image(shared, StageId::Track, &hdr, t_in, input.payload().len(), len)
            .or((hdr.ref_epoch != epoch).then_some(DropReason::ReferenceSwap));
        if let Some(why) = why {
            super::forward_drop(&tx, shared, &hdr, why)?;
            continue;
        }
        let mut out = tx.loan_zeroed()?;
        let set: &mut MatchSet = out.payload_mut();
        let stats = match pose {
            Some((_, p)) if tracker.is_seeded() => tracker.follow(input.payload(), &p, &mut set.pairs)?,
            Some(_) => TrackStats { lost: true, ..Default::default() },
            None => TrackStats { lost: true, ..Default::default() },
        };
        drop(input);
        // The web page's overlay of this frame: the tracks refused, and why.
        if shared.handoffs.view.wants_overlay(hdr.seq) {
            if let Some(r) = tracker.refused() {
                shared.handoffs.view.offer_refused(hdr.seq, r);
            }
        }
        // Ask for a keyframe, unless one newer than the seed is already on its
        // way (at start-up, or while a requested keyframe is being measured):
        // it will seed the tracks, or ask again itself if it fails.
        let keyframe_on_its_way = policy::keyframe_on_its_way(hdr.key_seq, seeded_from, hdr.seq);
        if policy::tracks_lost(cfg, &stats) && !keyframe_on_its_way {
            shared.control.want_keyframe_after(hdr.seq);
        }
        set.count = stats.tracked as u32;
        set.raw_matches = stats.attempted as u32;
        set.features = stats.attempted as u32;
        report.depart(&mut hdr);
        set.hdr = hdr;
        if !tx.delivered(out.send())? {
            shared.accounting.dropped(DropReason::Overrun);
        }
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, StageId::Track);
    Ok(report.closed())
}
