//! The pose stage: 2D–3D pairs ("matches") → one measurement per frame, for the PLC writer.

use crate::measure::pose::PoseSolver;
use crate::messages::Measurement;

/// The pose stage loop: matches (keyframes, from the match stage) and tracks
/// (tracked frames, from the track stage) → measurement (latest-value slot
/// for the PLC writer, and the optional tap). Keyframes start with RANSAC,
/// tracked frames with LM from the last pose. After every valid measurement
/// the pose goes back to the track stage (its next prediction); after a valid
/// keyframe also its inliers (the new tracks). Applies the keyframe policy's
/// feedback: degraded tracks → the next frame is a keyframe.
pub fn run(
    ctx: &super::StageContext,
    solver: &mut PoseSolver,
    keyframes: crate::measure::keyframe::KeyframeMeasurer,
    filter: crate::measure::filter::TemporalFilter,
    tracking: &crate::measure::track::TrackingConfig,
) -> super::Result<super::StageReport, super::StageFailed> {
    super::guarded(&ctx.shared, crate::messages::StageId::Pose, || run_loop(ctx, solver, keyframes, filter, tracking))
}

fn run_loop(
    ctx: &super::StageContext,
    solver: &mut PoseSolver,
    mut keyframes: crate::measure::keyframe::KeyframeMeasurer,
    mut filter: crate::measure::filter::TemporalFilter,
    tracking: &crate::measure::track::TrackingConfig,
) -> super::Result<super::StageReport> {
    let super::StageContext { shared, links, handoffs, barrier } = ctx;
    use crate::messages::FRAME_KIND_TRACKED;
    use crate::messages::{DropReason, MatchSet, Seed, StageId};
    let (_node, rx, seed_tx) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("pose")?;
        let rx = links.merged_rx::<MatchSet>(&node, "matches")?;
        let seed_tx = links.tx::<Seed>(&node, "seed")?;
        // Keyframes' rectified images, read (in place) when their matches arrive.
        let images = links.frames_peek(&node, "rect_pose", |h: &crate::messages::FrameHeader| h.seq)?;
        Ok((node, rx, (seed_tx, images)))
    })?;
    let (seed_tx, mut images) = seed_tx;
    let mut report = super::StageReport::new(StageId::Pose).with_intervals(&shared.intervals).with_frame_cpu();
    // The reference epoch the level rotation belongs to, and the newest
    // epoch measured validly (told to `Shared::measured_epoch` on change).
    let mut epoch = shared.control.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    let mut measured_epoch = 0u32;
    // Whether the keyframes upstream may be guided by the newest pose.
    let mut prior_gate = crate::measure::prior::PriorGate::default();
    while let Some(input) = super::next_input_from(&rx, shared, StageId::Pose, &[StageId::Match, StageId::Track])? {
        let set: &MatchSet = &input;
        let mut hdr = set.hdr;
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let tracked = hdr.kind == FRAME_KIND_TRACKED;
        let t_in = report.arrive(&mut hdr, if tracked { StageId::Track } else { StageId::Match });
        // The first frame of a new reference epoch brings its level (built off this thread).
        if hdr.ref_epoch > epoch {
            if let Some(new) = handoffs.pose.take(hdr.ref_epoch) {
                solver.set_level(new.level);
                let old = std::mem::replace(&mut keyframes, new.keyframes);
                handoffs.pose.retire(super::PoseReference { level: new.level, keyframes: old });
                epoch = hdr.ref_epoch;
            }
        }
        // A frame an earlier stage dropped (its marker), one too old now, or
        // one of a reference replaced while it was in flight: the PLC gets an
        // invalid measurement naming why, for this frame.
        let stale = || super::is_stale(shared, StageId::Pose, &hdr, t_in).then_some(DropReason::Stale);
        let swapped = || (hdr.ref_epoch != epoch).then_some(DropReason::ReferenceSwap);
        // A keyframe's image, read in place (every keyframe: older ones queued
        // are let go). Undistort sends a keyframe on only when this stage got
        // its copy, so a missing one is a frame lost on the way: dropped, never
        // measured without its refinement.
        let image = if tracked { None } else { images.find(hdr.seq)? };
        let no_image = || (!tracked && image.is_none()).then_some(DropReason::Overrun);
        if let Some(why) = hdr.dropped().or_else(stale).or_else(swapped).or_else(no_image) {
            if hdr.drop_reason == 0 && !tracked {
                shared.control.want_keyframe_after(hdr.seq);
            }
            if !tracked {
                shared.handoffs.snapshot.offer(hdr.seq, None, None, (0.0, 0.0));
                // A keyframe near a prior that found no features or too few
                // matches failed as much as one measured invalid (a stale or
                // overrun one says nothing about the prior).
                if matches!(why, DropReason::NoFeatures | DropReason::TooFewMatches) {
                    update_prior_gate(shared, &mut prior_gate, hdr.prior_seq != 0, false);
                }
            }
            shared.accounting.dropped(why);
            let mut m = Measurement {
                seq: hdr.seq,
                t_capture_ns: hdr.t_capture_ns,
                t_measured_ns: crate::rt::clock::monotonic_ns(),
                truth: hdr.truth,
                kind: hdr.kind,
                invalid_reason: why.invalid_reason().code(),
                ref_epoch: hdr.ref_epoch,
                ..Default::default()
            };
            filter.apply(&mut m);
            publish(shared, m, false);
            continue;
        }
        let n = set.count as usize;
        let outcome = if tracked {
            solver.solve(&set.pairs[..n], true, hdr.seq)
        } else {
            // A periodic keyframe near a fresh prior takes the lighter refinement,
            // unless it is the one a re-reference teaches the new level from.
            let light = hdr.prior_seq != 0 && !shared.handoffs.snapshot.wanted();
            keyframes.measure(solver, &set.pairs[..n], image.as_ref().map(|s| s.payload()), hdr.seq, light)?.outcome
        };
        report.depart(&mut hdr);
        report.record_frame_cpu(&hdr);
        let mut m = Measurement {
            seq: hdr.seq,
            t_capture_ns: hdr.t_capture_ns,
            t_measured_ns: hdr.stamps.t_out[StageId::Pose],
            truth: hdr.truth,
            kind: hdr.kind,
            ref_epoch: epoch,
            ..Default::default()
        };
        outcome.write_into(&mut m);
        if !tracked && shared.handoffs.snapshot.wanted() {
            // Teaching the reference live: this keyframe's image and pose.
            let pose = if outcome.valid { solver.last_pose } else { None };
            shared.handoffs.snapshot.offer(
                hdr.seq,
                image.as_ref().map(|s| s.payload()),
                pose,
                (outcome.tilt_x_deg, outcome.tilt_y_deg),
            );
        }
        drop(image);
        // The prior pose for the keyframes upstream: every valid pose, unless
        // a keyframe guided by one just failed (then none until one without succeeds).
        if !tracked {
            update_prior_gate(shared, &mut prior_gate, hdr.prior_seq != 0, outcome.valid);
        }
        if outcome.valid && prior_gate.open() {
            if let Some(pose) = solver.last_pose {
                shared.handoffs.prior.publish(keyframes.prior(hdr.seq, epoch, &pose));
            }
        }
        if shared.handoffs.view.wants_overlay(hdr.seq) {
            offer_overlay(shared, &m, solver, &keyframes, &set.pairs[..n]);
        }
        filter.apply(&mut m);
        if m.is_valid() {
            shared.accounting.measured();
            if epoch != measured_epoch {
                measured_epoch = epoch;
                shared.control.measured_epoch.store(epoch, std::sync::atomic::Ordering::Release);
            }
        } else {
            shared.accounting.invalid(m.reason());
        }
        publish(shared, m, true);
        // The keyframe policy's feedback.
        if tracking.enabled && crate::measure::policy::pose_asks_keyframe(tracking, tracked, n, &outcome) {
            shared.control.want_keyframe_after(hdr.seq);
        }
        if tracking.enabled && outcome.valid {
            if let Some(pose) = solver.last_pose {
                let mut out = seed_tx.loan_zeroed()?;
                let seed: &mut Seed = out.payload_mut();
                seed.seq = hdr.seq;
                seed.kind = hdr.kind;
                seed.ref_epoch = epoch;
                let r = pose.rot.matrix();
                for i in 0..3 {
                    for j in 0..3 {
                        seed.rot[i * 3 + j] = r[(i, j)];
                    }
                    seed.t[i] = pose.t[i];
                }
                if !tracked {
                    // The new tracks: the pairs the keyframe was measured from (the refined ones when refined).
                    let (pairs, mask) = keyframes.used(&set.pairs[..n]);
                    let mut c = 0usize;
                    for (p, &inl) in pairs.iter().zip(mask) {
                        if inl && c < seed.pairs.len() {
                            seed.pairs[c] = *p;
                            c += 1;
                        }
                    }
                    seed.count = c as u32;
                }
                // A full seed queue only means the track stage is behind; it takes the newest it has.
                seed_tx.delivered(out.send())?;
                if !tracked {
                    shared.control.keyframe_done(hdr.seq);
                }
            }
        }
        drop(input);
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, StageId::Pose);
    Ok(report.closed())
}

/// The web page's overlay of a frame whose image it was offered: the
/// measurement, its pose and the pairs the fit kept or refused.
fn offer_overlay(
    shared: &super::Shared,
    m: &Measurement,
    solver: &PoseSolver,
    keyframes: &crate::measure::keyframe::KeyframeMeasurer,
    pairs: &[crate::messages::Correspondence],
) {
    use crate::telemetry::view_frames::OverlayHead;
    let tracked = m.kind == crate::messages::FRAME_KIND_TRACKED;
    let (pairs, mask) = if tracked { (pairs, solver.inlier_mask()) } else { keyframes.used(pairs) };
    let pose = solver.last_pose.filter(|_| m.is_valid()).map(|p| {
        let r = p.rot.matrix();
        (
            [r[(0, 0)], r[(0, 1)], r[(0, 2)], r[(1, 0)], r[(1, 1)], r[(1, 2)], r[(2, 0)], r[(2, 1)], r[(2, 2)]],
            [p.t[0], p.t[1], p.t[2]],
        )
    });
    let head = OverlayHead {
        seq: m.seq,
        kind: m.kind,
        valid: m.is_valid(),
        invalid_reason: m.invalid_reason,
        tilt_x_deg: m.tilt_x_deg,
        tilt_y_deg: m.tilt_y_deg,
        pose,
    };
    shared.handoffs.view.offer_overlay(head, pairs, mask);
}

/// A keyframe's outcome to the prior gate; when it closes (a keyframe near
/// a prior failed), the prior upstream is withdrawn at once.
fn update_prior_gate(shared: &super::Shared, gate: &mut crate::measure::prior::PriorGate, guided: bool, valid: bool) {
    let was_open = gate.open();
    gate.keyframe(guided, valid);
    if was_open && !gate.open() {
        shared.handoffs.prior.publish(crate::measure::prior::PriorPose::default());
    }
}

/// Hand a measurement to the PLC writer (newest value) and the optional
/// tap, counting it for the invalid-streak alarm and, if the frame was
/// `measured` (not dropped on the way), for the deadline alarm, and by its kind.
fn publish(shared: &super::Shared, m: Measurement, measured: bool) {
    let late = m.t_measured_ns.saturating_sub(m.t_capture_ns) > shared.budgets.deadline_us * 1000;
    shared.accounting.published(m.is_valid(), measured.then_some(late));
    shared.accounting.ended_as(m.kind);
    shared.handoffs.latest.publish(m);
    // The classifier's cross-check compares the frame it was offered with this (one atomic load otherwise).
    shared.handoffs.check.offer_measurement(&m);
    if let Some(tap) = &shared.handoffs.tap {
        let _ = tap.try_send(m);
    }
}
