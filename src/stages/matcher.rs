//! The match stage: a keyframe's ORB features ("features") → screened 2D–3D pairs ("matches").

use crate::measure::matcher::{MatchStats, Matcher, MIN_PAIRS};
use crate::reference::ReferenceKeyframe;

/// The match/NMS stage loop: features → matches.
pub fn run(
    ctx: &super::StageContext,
    matcher: Matcher,
    reference: std::sync::Arc<ReferenceKeyframe>,
) -> super::Result<super::StageReport, super::StageFailed> {
    super::guarded(&ctx.shared, crate::messages::StageId::Match, || run_loop(ctx, matcher, reference))
}

fn run_loop(
    ctx: &super::StageContext,
    matcher: Matcher,
    reference: std::sync::Arc<ReferenceKeyframe>,
) -> super::Result<super::StageReport> {
    let super::StageContext { shared, links, handoffs, barrier } = ctx;
    // A keyframe the undistort stage rectified around a prior pose
    // (`hdr.prior_seq`) is matched near the newest prior still fresh; when
    // that finds too few pairs (the prior was off), again in the envelope.
    use crate::messages::{DropReason, Features, MatchSet, StageId};
    let (_node, rx, tx) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("match")?;
        let rx = links.rx::<Features>(&node, "features")?;
        let tx = links.merged_tx::<MatchSet>(&node, "matches")?;
        Ok((node, rx, tx))
    })?;
    let (mut reference, mut matcher) = (reference, matcher);
    let mut epoch = shared.control.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    let mut report = super::StageReport::new(StageId::Match).with_intervals(&shared.intervals);
    while let Some(input) = super::next_input(&rx, shared, StageId::Match, StageId::Orb)? {
        let f: &Features = &input;
        let mut hdr = f.hdr;
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let t_in = report.arrive(&mut hdr, StageId::Orb);
        // The first frame of a new reference epoch: change over to its
        // reference and matcher (built off this thread; the old ones are
        // handed back to be freed there).
        if hdr.ref_epoch != epoch {
            if let Some(new) = handoffs.matcher.take(hdr.ref_epoch) {
                let old_ref = std::mem::replace(&mut reference, new.0);
                let old_matcher = std::mem::replace(&mut matcher, new.1);
                handoffs.matcher.retire((old_ref, old_matcher));
                epoch = hdr.ref_epoch;
            }
        }
        let why = if super::is_stale(shared, StageId::Match, &hdr, t_in) {
            Some(DropReason::Stale)
        } else if hdr.ref_epoch != epoch {
            Some(DropReason::ReferenceSwap)
        } else {
            None
        };
        if let Some(why) = why {
            super::forward_drop(&tx, shared, &hdr, why)?;
            continue;
        }
        let mut out = tx.loan_zeroed()?;
        let set: &mut MatchSet = out.payload_mut();
        let n = f.count as usize;
        let (kps, desc) = (&f.keypoints[..n], &f.descriptors[..n]);
        let cfg = matcher.config();
        let prior = if hdr.prior_seq != 0 { shared.prior_for(&hdr, cfg.prior_max_age_frames) } else { None };
        let min_guided = cfg.prior_min_pairs;
        let stats = match prior {
            Some(p) => {
                let near = matcher.match_frame_near(&reference, kps, desc, &mut set.pairs, &p.pose());
                if near.screened >= min_guided {
                    near
                } else {
                    let again = matcher.match_frame(&reference, kps, desc, &mut set.pairs);
                    MatchStats { compared: near.compared + again.compared, ..again }
                }
            }
            None => matcher.match_frame(&reference, kps, desc, &mut set.pairs),
        };
        report.count_keyframe(stats.guided);
        drop(input);
        if stats.screened < MIN_PAIRS {
            // A keyframe that found nothing (the next frame tries again).
            drop(out);
            super::forward_drop(&tx, shared, &hdr, DropReason::TooFewMatches)?;
            report.charge(hdr.kind, cpu0);
            continue;
        }
        set.count = stats.screened as u32;
        set.raw_matches = stats.raw as u32;
        set.features = n as u32;
        report.depart(&mut hdr);
        set.hdr = hdr;
        if !tx.delivered(out.send())? {
            shared.accounting.dropped(DropReason::Overrun);
        }
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, StageId::Match);
    Ok(report.closed())
}
