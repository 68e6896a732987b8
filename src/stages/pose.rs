//! The pose stage: planar PnP on the screened 2D–3D pairs — a robust start
//! (RANSAC over 4-point homographies) refined by Levenberg–Marquardt on SE(3)
//! with a robust kernel — then the tilt by the DATASET.md convention, its
//! standard deviation, and the verdict: valid, or invalid with a reason.

use crate::camera::Intrinsics;
use crate::geometry::{ransac_planar_pose, refine_lm, tilt_with_sigma, LmParams, RansacParams, Se3};
use crate::messages::Correspondence;
use crate::messages::{InvalidReason, Measurement};
use nalgebra::Rotation3;
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseConfig {
    /// Fewer inliers than this: invalid (too_few_inliers).
    pub min_inliers: usize,
    /// Inlier reprojection RMS above this (pixels): invalid (high_reprojection).
    pub max_rms_px: f64,
    /// Tilt standard deviation above this on either axis (degrees): invalid (high_sigma).
    pub max_sigma_deg: f64,
    /// Share of the 4x4 image grid cells with inliers below this: invalid (poor_spread).
    pub min_spread: f64,
    /// RANSAC inlier threshold (pixels).
    pub ransac_threshold_px: f64,
    pub ransac_iterations: u32,
    /// Huber kernel width for LM (pixels).
    pub huber_px: f64,
    /// A pair counts as an LM inlier under this residual (pixels).
    pub inlier_px: f64,
    /// The temporal filter's window (seconds; 0 = off): the published tilt
    /// is the mean of the last `filter_window_s` of valid measurements, at a
    /// lag of half the window (`filter.rs`). Off for step-response tests.
    pub filter_window_s: f64,
}

impl PoseConfig {
    /// The verdict on a solved pose by these limits: the first one it
    /// misses (inliers, spread, reprojection RMS, σ), or None.
    pub fn verdict(&self, o: &PoseOutcome) -> InvalidReason {
        let (sx, sy) = (o.sigma_x_deg, o.sigma_y_deg);
        if o.inliers < self.min_inliers {
            InvalidReason::TooFewInliers
        } else if o.spread < self.min_spread {
            InvalidReason::PoorSpread
        } else if o.rms_px > self.max_rms_px {
            InvalidReason::HighReprojection
        } else if !(sx.is_finite() && sy.is_finite()) || sx.max(sy) > self.max_sigma_deg {
            InvalidReason::HighSigma
        } else {
            InvalidReason::None
        }
    }
}

impl Default for PoseConfig {
    fn default() -> Self {
        PoseConfig {
            min_inliers: 30,
            max_rms_px: 1.5,
            max_sigma_deg: 0.1,
            min_spread: 0.3,
            ransac_threshold_px: 3.0,
            ransac_iterations: 300,
            huber_px: 1.5,
            inlier_px: 3.0,
            filter_window_s: 0.0,
        }
    }
}

pub struct PoseSolver {
    cfg: PoseConfig,
    k: Intrinsics,
    r_ref: Rotation3<f64>,
    width: f64,
    height: f64,
    mask: Vec<bool>,
    /// Last good pose, the start for the next solve when RANSAC is not needed.
    pub last_pose: Option<Se3>,
}

/// The solver's verdict on one frame, before the stage stamps it.
#[derive(Debug, Clone, Copy, Default)]
pub struct PoseOutcome {
    pub valid: bool,
    pub reason: u16,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub yaw_deg: f64,
    pub sigma_x_deg: f64,
    pub sigma_y_deg: f64,
    pub rms_px: f64,
    pub inliers: usize,
    /// Share of the 4x4 image grid cells holding inliers.
    pub spread: f64,
}

impl PoseSolver {
    pub fn new(
        cfg: &PoseConfig,
        k: Intrinsics,
        r_ref: Rotation3<f64>,
        width: u32,
        height: u32,
        max_pairs: usize,
    ) -> Self {
        PoseSolver {
            cfg: cfg.clone(),
            k,
            r_ref,
            width: width as f64,
            height: height as f64,
            mask: vec![false; max_pairs],
            last_pose: None,
        }
    }

    /// A new level (re-reference): tilt is measured from `r_ref` from now on,
    /// and the last pose no longer serves as a prior.
    pub fn set_level(&mut self, r_ref: Rotation3<f64>) {
        self.r_ref = r_ref;
        self.last_pose = None;
    }

    /// The LM inlier mask of the last `solve` (one flag per pair given).
    pub fn inlier_mask(&self) -> &[bool] {
        &self.mask
    }

    /// Solve one keyframe's pairs (RANSAC start) or a tracked frame's (start
    /// from `last_pose` when `use_prior`).
    pub fn solve(&mut self, pairs: &[Correspondence], use_prior: bool, seed: u64) -> PoseOutcome {
        let mut out = PoseOutcome::default();
        let n = pairs.len().min(self.mask.len());
        let pairs = &pairs[..n];
        let mask = &mut self.mask[..n];
        if n < 4 {
            out.reason = InvalidReason::NoFeatures.code();
            return out;
        }
        let init = match (use_prior, self.last_pose) {
            (true, Some(p)) => Some(p),
            _ => {
                let rp = RansacParams {
                    max_iterations: self.cfg.ransac_iterations,
                    threshold_px: self.cfg.ransac_threshold_px,
                    min_inliers: 4,
                    seed,
                    ..RansacParams::default()
                };
                ransac_planar_pose(pairs, &self.k, &rp, mask).map(|(p, _)| p)
            }
        };
        let Some(init) = init else {
            out.reason = InvalidReason::NoPose.code();
            return out;
        };
        let lp = LmParams {
            huber_px: self.cfg.huber_px,
            inlier_px: self.cfg.inlier_px,
            min_step: LM_MIN_STEP,
            min_rel_cost_change: LM_MIN_REL_COST_CHANGE,
            ..LmParams::default()
        };
        let Some(est) = refine_lm(pairs, &self.k, &init, &lp, mask) else {
            out.reason = InvalidReason::NoPose.code();
            return out;
        };
        let (tilt, sx, sy) = tilt_with_sigma(&self.r_ref, &est);
        out.tilt_x_deg = tilt.tilt_x_deg;
        out.tilt_y_deg = tilt.tilt_y_deg;
        out.yaw_deg = tilt.yaw_deg;
        out.sigma_x_deg = sx;
        out.sigma_y_deg = sy;
        out.rms_px = est.rms_px;
        out.inliers = est.inliers;
        out.spread = grid_spread(pairs, mask, self.width, self.height);
        let reason = self.cfg.verdict(&out);
        out.valid = reason == InvalidReason::None;
        out.reason = reason.code();
        self.last_pose = if out.valid { Some(est.pose) } else { None };
        out
    }
}

/// The pose stage's LM stops at a step below LM_MIN_STEP (rad and m: 1e-6
/// rad is 0.00006° of tilt, fifty times below the demo's RMS error) or an
/// accepted step that lowers the cost by less than a millionth. The
/// solver's own defaults (1e-10, 1e-12) run on where nothing measurable
/// changes: on the demo profile (bench/tracking.rs, rt-config/demo.toml)
/// 6.65 → 4.83 LM iterations per solve from the last pose, ~100 → ~75 µs,
/// and RMS and max error the same to 0.0001°.
const LM_MIN_STEP: f64 = 1e-6;
const LM_MIN_REL_COST_CHANGE: f64 = 1e-6;

/// Share of the 4x4 image grid cells that hold at least one inlier.
pub fn grid_spread(pairs: &[Correspondence], mask: &[bool], width: f64, height: f64) -> f64 {
    let mut cells = 0u16;
    for (p, _) in pairs.iter().zip(mask).filter(|(_, &m)| m) {
        let cx = ((p.u as f64 / width * 4.0) as i32).clamp(0, 3);
        let cy = ((p.v as f64 / height * 4.0) as i32).clamp(0, 3);
        cells |= 1 << (cy * 4 + cx);
    }
    cells.count_ones() as f64 / 16.0
}

impl PoseOutcome {
    /// Fill the measurement fields this outcome decides.
    pub fn write_into(&self, m: &mut Measurement) {
        m.valid = self.valid as u8;
        m.invalid_reason = self.reason;
        m.tilt_x_deg = self.tilt_x_deg;
        m.tilt_y_deg = self.tilt_y_deg;
        m.yaw_deg = self.yaw_deg;
        m.sigma_x_deg = self.sigma_x_deg;
        m.sigma_y_deg = self.sigma_y_deg;
        m.reproj_rms_px = self.rms_px;
        m.inliers = self.inliers.min(u16::MAX as usize) as u16;
    }
}

/// The pose stage loop: matches (keyframes, from the match stage) and tracks
/// (tracked frames, from the track stage) → measurement (latest-value slot
/// for the PLC writer, and the optional tap). Keyframes start with RANSAC,
/// tracked frames with LM from the last pose. After every valid measurement
/// the pose goes back to the track stage (its next prediction); after a valid
/// keyframe also its inliers (the new tracks). Applies the keyframe policy's
/// feedback: degraded tracks → the next frame is a keyframe.
pub fn run(
    shared: &super::Shared,
    links: &crate::rt::channel::Links,
    solver: &mut PoseSolver,
    mut keyframes: super::keyframe::KeyframeMeasurer,
    mut filter: super::filter::TemporalFilter,
    tracking: &crate::stages::track::TrackingConfig,
    handoffs: &super::ReferenceHandoffs,
    barrier: &std::sync::Barrier,
) -> anyhow::Result<super::StageReport> {
    use crate::messages::FRAME_KIND_TRACKED;
    use crate::messages::{DropReason, MatchSet, Seed, StageId};
    let (_node, rx, seed_tx) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("pose")?;
        let rx = links.merged_rx::<MatchSet>(&node, "matches")?;
        let seed_tx = links.tx::<Seed>(&node, "seed")?;
        // Keyframes' rectified images, read (in place) when their matches arrive.
        let images = links.frames_peek(&node, "rect", |h: &crate::messages::FrameHeader| h.seq)?;
        Ok((node, rx, (seed_tx, images)))
    })?;
    let (seed_tx, mut images) = seed_tx;
    let mut report = super::StageReport::new(StageId::Pose).with_intervals(shared).with_frame_cpu();
    // The reference epoch the level rotation belongs to, and the newest
    // epoch measured validly (told to `Shared::measured_epoch` on change).
    let mut epoch = shared.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    let mut measured_epoch = 0u32;
    // Whether the keyframes upstream may be guided by the newest pose.
    let mut prior_gate = super::prior::PriorGate::default();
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
        if let Some(why) = hdr.dropped().or_else(stale).or_else(swapped) {
            if hdr.drop_reason == 0 && !tracked {
                shared.want_keyframe_after(hdr.seq);
            }
            if !tracked {
                shared.snapshot.offer(hdr.seq, None, None, (0.0, 0.0));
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
            publish(shared, m);
            continue;
        }
        let n = set.count as usize;
        // A keyframe's image, read in place (every keyframe: older ones queued are let go).
        let image = if tracked { None } else { images.find(hdr.seq)? };
        let outcome = if tracked {
            solver.solve(&set.pairs[..n], true, hdr.seq)
        } else {
            // A periodic keyframe near a fresh prior takes the lighter refinement,
            // unless it is the one a re-reference teaches the new level from.
            let light = hdr.prior_seq != 0 && !shared.snapshot.wanted();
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
        if !tracked && shared.snapshot.wanted() {
            // Teaching the reference live: this keyframe's image and pose.
            let pose = if outcome.valid { solver.last_pose } else { None };
            shared.snapshot.offer(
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
                shared.prior.publish(keyframes.prior(hdr.seq, epoch, &pose));
            }
        }
        filter.apply(&mut m);
        if m.is_valid() {
            shared.accounting.measured();
            if epoch != measured_epoch {
                measured_epoch = epoch;
                shared.measured_epoch.store(epoch, std::sync::atomic::Ordering::Release);
            }
        } else {
            shared.accounting.invalid(m.reason());
        }
        publish(shared, m);
        // The keyframe policy's feedback.
        if tracking.enabled {
            let degraded = if tracked { tracking.degraded(&outcome) } else { !outcome.valid };
            if degraded {
                shared.want_keyframe_after(hdr.seq);
            }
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
                    shared.keyframe_done(hdr.seq);
                }
            }
        }
        drop(input);
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, StageId::Pose);
    Ok(report.closed())
}

/// A keyframe's outcome to the prior gate; when it closes (a keyframe near
/// a prior failed), the prior upstream is withdrawn at once.
fn update_prior_gate(shared: &super::Shared, gate: &mut super::prior::PriorGate, guided: bool, valid: bool) {
    let was_open = gate.open();
    gate.keyframe(guided, valid);
    if was_open && !gate.open() {
        shared.prior.publish(super::prior::PriorPose::default());
    }
}

/// Hand a measurement to the PLC writer (newest value) and the optional tap.
fn publish(shared: &super::Shared, m: Measurement) {
    shared.latest.publish(m);
    if let Some(tap) = &shared.tap {
        let _ = tap.try_send(m);
    }
}
