//! The match/NMS stage: brute-force Hamming matching of the frame's ORB
//! descriptors against the reference keyframe, then screening: ratio test,
//! one frame feature per reference feature, non-maximum suppression in image
//! space (the best match per cell), and a cap, so that a few hundred
//! well-spread, reliable 2D–3D pairs reach the solver.

use crate::geometry::pnp::Correspondence;
use crate::reference::ReferenceKeyframe;
use crate::stages::messages::Keypoint;
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MatchConfig {
    /// Lowe's ratio: best distance < ratio · second best.
    pub ratio: f32,
    /// Hamming distance above which a match is never taken (of 256 bits).
    pub max_distance: u32,
    /// NMS cell size in pixels: at most one match per cell.
    pub nms_cell_px: f32,
    /// Most pairs handed to the solver.
    pub max_pairs: usize,
}

impl Default for MatchConfig {
    fn default() -> Self {
        MatchConfig { ratio: 0.8, max_distance: 64, nms_cell_px: 8.0, max_pairs: 400 }
    }
}

#[derive(Debug, Clone, Copy, Default)]
pub struct MatchStats {
    /// Matches that passed the ratio test and uniqueness (before NMS).
    pub raw: usize,
    /// Pairs written out after screening.
    pub screened: usize,
}

#[derive(Clone, Copy, Default)]
struct Candidate {
    frame: u32,
    reference: u32,
    distance: u32,
}

/// Holds every scratch buffer, sized once, so matching a frame allocates nothing.
pub struct Matcher {
    cfg: MatchConfig,
    candidates: Vec<Candidate>,
    /// Per reference feature: best candidate index + 1 (0 = none).
    ref_best: Vec<u32>,
    /// Per NMS cell: best candidate index + 1 (0 = none).
    cell_best: Vec<u32>,
    winner: Vec<bool>,
    cells_x: usize,
    cells_y: usize,
    reference_descriptors_words: Vec<[u64; 4]>,
}

#[inline]
fn words(d: &[u8; 32]) -> [u64; 4] {
    let mut w = [0u64; 4];
    for (i, c) in d.chunks_exact(8).enumerate() {
        w[i] = u64::from_le_bytes(c.try_into().unwrap());
    }
    w
}

#[inline(always)]
fn hamming(a: &[u64; 4], b: &[u64; 4]) -> u32 {
    (a[0] ^ b[0]).count_ones() + (a[1] ^ b[1]).count_ones() + (a[2] ^ b[2]).count_ones() + (a[3] ^ b[3]).count_ones()
}

/// Best and second-best distance of one descriptor over the reference.
#[inline(always)]
fn best_two(q: &[u64; 4], refs: &[[u64; 4]]) -> (u32, u32, u32) {
    let (mut best, mut second, mut at) = (u32::MAX, u32::MAX, 0u32);
    for (j, r) in refs.iter().enumerate() {
        let d = hamming(q, r);
        if d < second {
            if d < best {
                second = best;
                best = d;
                at = j as u32;
            } else {
                second = d;
            }
        }
    }
    (best, second, at)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn best_two_popcnt(q: &[u64; 4], refs: &[[u64; 4]]) -> (u32, u32, u32) {
    best_two(q, refs)
}

impl Matcher {
    pub fn new(cfg: &MatchConfig, reference: &ReferenceKeyframe, max_frame_features: usize) -> Self {
        let cell = cfg.nms_cell_px.max(1.0);
        let cells_x = (reference.width as f32 / cell).ceil() as usize + 1;
        let cells_y = (reference.height as f32 / cell).ceil() as usize + 1;
        Matcher {
            cfg: cfg.clone(),
            candidates: Vec::with_capacity(max_frame_features),
            ref_best: vec![0; reference.len()],
            cell_best: vec![0; cells_x * cells_y],
            winner: Vec::with_capacity(max_frame_features),
            cells_x,
            cells_y,
            reference_descriptors_words: reference.descriptors.iter().map(words).collect(),
        }
    }

    /// Match `n` frame features against the reference and write the screened
    /// pairs into `out`.
    pub fn match_frame(&mut self, reference: &ReferenceKeyframe, kps: &[Keypoint], desc: &[[u8; 32]], out: &mut [Correspondence]) -> MatchStats {
        debug_assert_eq!(self.ref_best.len(), reference.len());
        let refs = &self.reference_descriptors_words;
        self.candidates.clear();
        self.ref_best.iter_mut().for_each(|b| *b = 0);
        #[cfg(target_arch = "x86_64")]
        let have_popcnt = std::arch::is_x86_feature_detected!("popcnt");
        for (i, d) in desc.iter().enumerate().take(kps.len()) {
            let q = words(d);
            #[cfg(target_arch = "x86_64")]
            // SAFETY: only called when the CPU has popcnt.
            let (best, second, at) = if have_popcnt { unsafe { best_two_popcnt(&q, refs) } } else { best_two(&q, refs) };
            #[cfg(not(target_arch = "x86_64"))]
            let (best, second, at) = best_two(&q, refs);
            if best > self.cfg.max_distance || (best as f32) >= self.cfg.ratio * second as f32 {
                continue;
            }
            // Uniqueness: one frame feature per reference feature, the closest.
            let slot = &mut self.ref_best[at as usize];
            if *slot != 0 {
                let other = &mut self.candidates[*slot as usize - 1];
                if other.distance <= best {
                    continue;
                }
                *other = Candidate { frame: i as u32, reference: at, distance: best };
                continue;
            }
            if self.candidates.len() < self.candidates.capacity() {
                self.candidates.push(Candidate { frame: i as u32, reference: at, distance: best });
                *slot = self.candidates.len() as u32;
            }
        }
        let raw = self.candidates.len();

        // Non-maximum suppression in the frame image: the best match per cell.
        self.cell_best.iter_mut().for_each(|c| *c = 0);
        let cell = self.cfg.nms_cell_px.max(1.0);
        for (ci, c) in self.candidates.iter().enumerate() {
            let kp = &kps[c.frame as usize];
            let cx = ((kp.x / cell) as usize).min(self.cells_x - 1);
            let cy = ((kp.y / cell) as usize).min(self.cells_y - 1);
            let slot = &mut self.cell_best[cy * self.cells_x + cx];
            if *slot == 0 || self.candidates[*slot as usize - 1].distance > c.distance {
                *slot = ci as u32 + 1;
            }
        }
        // Keep the cell winners (stable, in place).
        self.winner.clear();
        self.winner.resize(self.candidates.len(), false);
        for slot in self.cell_best.iter().filter(|&&s| s != 0) {
            self.winner[*slot as usize - 1] = true;
        }
        let mut kept = 0usize;
        for r in 0..self.candidates.len() {
            if self.winner[r] {
                self.candidates[kept] = self.candidates[r];
                kept += 1;
            }
        }
        self.candidates.truncate(kept);
        let cap = self.cfg.max_pairs.min(out.len());
        if self.candidates.len() > cap {
            self.candidates.select_nth_unstable_by_key(cap, |c| c.distance);
            self.candidates.truncate(cap);
        }
        for (o, c) in out.iter_mut().zip(self.candidates.iter()) {
            let kp = &kps[c.frame as usize];
            let p = reference.points[c.reference as usize];
            *o = Correspondence { u: kp.x, v: kp.y, x: p[0], y: p[1], z: p[2], score: 1.0 - c.distance as f32 / 256.0 };
        }
        MatchStats { raw, screened: self.candidates.len() }
    }
}

/// Fewer screened pairs than this: the frame is dropped (too_few_matches).
pub const MIN_PAIRS: usize = 8;

/// The match/NMS stage loop: features → matches.
pub fn run(
    shared: &super::Shared,
    links: &crate::rt::channel::Links,
    cfg: &MatchConfig,
    reference: std::sync::Arc<ReferenceKeyframe>,
    handoffs: &super::ReferenceHandoffs,
    barrier: &std::sync::Barrier,
) -> anyhow::Result<super::StageReport> {
    use super::messages::{DropReason, Features, MatchSet, MAX_FEATURES, STAGE_MATCH, STAGE_ORB};
    let (_node, rx, tx) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("match")?;
        let rx = links.rx::<Features>(&node, "features")?;
        let tx = links.merged_tx::<MatchSet>(&node, "matches")?;
        Ok((node, rx, tx))
    })?;
    let mut reference = reference;
    let mut matcher = Matcher::new(cfg, &reference, MAX_FEATURES);
    let mut epoch = shared.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    let mut report = super::StageReport::new(STAGE_MATCH);
    while let Some(input) = super::next_input(&rx, shared, STAGE_MATCH, STAGE_ORB)? {
        let f: &Features = &input;
        let mut hdr = f.hdr;
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let t_in = report.arrive(&mut hdr, STAGE_ORB);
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
        let why = if super::is_stale(shared, STAGE_MATCH, &hdr, t_in) {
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
        let stats = matcher.match_frame(&reference, &f.keypoints[..n], &f.descriptors[..n], &mut set.pairs);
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
    super::finish(shared, STAGE_MATCH);
    Ok(report.closed())
}
