//! The match/NMS stage: Hamming matching of the frame's ORB descriptors
//! against the reference keyframe, then screening: ratio test, one frame
//! feature per reference feature, non-maximum suppression in image space
//! (the best match per cell), and a cap, so that a few hundred well-spread,
//! reliable 2D–3D pairs reach the solver.
//!
//! With a motion envelope (`with_envelope`), matching is guided by the
//! platform's range of motion even without a prior pose: the platform only
//! tilts (a few degrees, about its pivot) and barely yaws, so each reference
//! feature can only appear in a small box of the image (where the extreme
//! tilts project it). A frame feature is compared with the reference
//! features whose box holds it only: a few dozen instead of all, which is
//! cheaper and keeps most wrong partners from ever being candidates.
//! Without one, every frame feature is compared with every reference feature.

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

/// The platform's range of motion for guided matching (`[refine] envelope_*`,
/// `Matcher::with_envelope`): tilt about either axis up to `tilt_deg`, yaw
/// up to `yaw_deg`. A reference feature is only a candidate where some
/// motion in that range can put it, widened by `margin_px` (calibration
/// error, the platform's play).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionEnvelope {
    pub tilt_deg: f64,
    pub yaw_deg: f64,
    pub margin_px: f64,
}

/// Side (px) of the lookup cells of the motion envelope.
const ENVELOPE_CELL_PX: f32 = 16.0;

/// Which reference features can appear in each cell of the image, given the
/// platform's range of motion (compressed rows: the candidates of cell c are
/// `refs[start[c]..start[c + 1]]`).
struct Envelope {
    cells_x: usize,
    cells_y: usize,
    start: Vec<u32>,
    refs: Vec<u32>,
    /// The cells holding any candidate, as a pixel box: x0, y0, x1, y1 (exclusive).
    bounds: [u32; 4],
}

impl Envelope {
    /// The box each reference feature's pixel sweeps over the range of
    /// motion (tilts and yaws at the range's corners, edges and centre: the
    /// projection of a plane point is smooth and nearly linear in small
    /// angles, so the extremes are there), then the cells each box covers.
    fn new(env: &MotionEnvelope, reference: &ReferenceKeyframe) -> Self {
        use crate::geometry::tilt::{tilted_pose, Tilt};
        let plane = &reference.plane;
        let k = &reference.intrinsics;
        let (t, y) = (env.tilt_deg.max(0.0), env.yaw_deg.max(0.0));
        let mut poses = Vec::with_capacity(27);
        for tx in [-t, 0.0, t] {
            for ty in [-t, 0.0, t] {
                for yaw in [-y, 0.0, y] {
                    poses.push(tilted_pose(&plane.r_ref, &plane.t_ref, &plane.pivot, &Tilt { tilt_x_deg: tx, tilt_y_deg: ty, yaw_deg: yaw }));
                }
            }
        }
        let cells_x = (reference.width as f32 / ENVELOPE_CELL_PX).ceil() as usize;
        let cells_y = (reference.height as f32 / ENVELOPE_CELL_PX).ceil() as usize;
        let m = env.margin_px.max(0.0);
        // Per reference feature, the cell range its box covers (None: never in view).
        let ranges: Vec<Option<[usize; 4]>> = reference
            .points
            .iter()
            .map(|p| {
                let x = nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
                for (r, tr) in &poses {
                    let q = k.project(&(r * x + tr))?;
                    lo = [lo[0].min(q.x), lo[1].min(q.y)];
                    hi = [hi[0].max(q.x), hi[1].max(q.y)];
                }
                let cell = |v: f64, n: usize| ((v / ENVELOPE_CELL_PX as f64).floor().max(0.0) as usize).min(n - 1);
                let (x1, y1) = (hi[0] + m, hi[1] + m);
                if x1 < 0.0 || y1 < 0.0 {
                    return None;
                }
                Some([cell(lo[0] - m, cells_x), cell(x1, cells_x), cell(lo[1] - m, cells_y), cell(y1, cells_y)])
            })
            .collect();
        let mut count = vec![0u32; cells_x * cells_y];
        for r in ranges.iter().flatten() {
            for cy in r[2]..=r[3] {
                for cx in r[0]..=r[1] {
                    count[cy * cells_x + cx] += 1;
                }
            }
        }
        let mut start = Vec::with_capacity(count.len() + 1);
        start.push(0u32);
        for c in &count {
            start.push(start.last().unwrap() + c);
        }
        let mut fill = start.clone();
        let mut refs = vec![0u32; *start.last().unwrap() as usize];
        for (j, r) in ranges.iter().enumerate() {
            let Some(r) = r else { continue };
            for cy in r[2]..=r[3] {
                for cx in r[0]..=r[1] {
                    let c = cy * cells_x + cx;
                    refs[fill[c] as usize] = j as u32;
                    fill[c] += 1;
                }
            }
        }
        let (mut b0, mut b1) = ([usize::MAX; 2], [0usize; 2]);
        for r in ranges.iter().flatten() {
            b0 = [b0[0].min(r[0]), b0[1].min(r[2])];
            b1 = [b1[0].max(r[1] + 1), b1[1].max(r[3] + 1)];
        }
        let c = ENVELOPE_CELL_PX as usize;
        let bounds = if b0[0] == usize::MAX {
            [0; 4]
        } else {
            [(b0[0] * c) as u32, (b0[1] * c) as u32, ((b1[0] * c) as u32).min(reference.width), ((b1[1] * c) as u32).min(reference.height)]
        };
        Envelope { cells_x, cells_y, start, refs, bounds }
    }

    /// The reference features that can appear at pixel (x, y).
    fn candidates(&self, x: f32, y: f32) -> &[u32] {
        let cx = ((x / ENVELOPE_CELL_PX).max(0.0) as usize).min(self.cells_x - 1);
        let cy = ((y / ENVELOPE_CELL_PX).max(0.0) as usize).min(self.cells_y - 1);
        let c = cy * self.cells_x + cx;
        &self.refs[self.start[c] as usize..self.start[c + 1] as usize]
    }

    /// Mean candidates per cell (for reports and tests).
    fn mean_candidates(&self) -> f64 {
        self.refs.len() as f64 / (self.cells_x * self.cells_y) as f64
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
    /// None: brute force over every reference feature.
    envelope: Option<Envelope>,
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

/// Best and second-best distance of one descriptor over `candidates`
/// (reference index, descriptor), and the best one's index.
#[inline(always)]
fn best_two_in<'a>(q: &[u64; 4], candidates: impl Iterator<Item = (u32, &'a [u64; 4])>) -> (u32, u32, u32) {
    let (mut best, mut second, mut at) = (u32::MAX, u32::MAX, 0u32);
    for (j, r) in candidates {
        let d = hamming(q, r);
        if d < second {
            if d < best {
                second = best;
                best = d;
                at = j;
            } else {
                second = d;
            }
        }
    }
    (best, second, at)
}

/// Best and second-best distance of one descriptor over the reference.
#[inline(always)]
fn best_two(q: &[u64; 4], refs: &[[u64; 4]]) -> (u32, u32, u32) {
    best_two_in(q, refs.iter().enumerate().map(|(j, r)| (j as u32, r)))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn best_two_popcnt(q: &[u64; 4], refs: &[[u64; 4]]) -> (u32, u32, u32) {
    best_two(q, refs)
}

/// `best_two` over the reference features `idx` only; `at` is an index into `refs`.
#[inline(always)]
fn best_two_of(q: &[u64; 4], refs: &[[u64; 4]], idx: &[u32]) -> (u32, u32, u32) {
    best_two_in(q, idx.iter().map(|&j| (j, &refs[j as usize])))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn best_two_of_popcnt(q: &[u64; 4], refs: &[[u64; 4]], idx: &[u32]) -> (u32, u32, u32) {
    best_two_of(q, refs, idx)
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
            envelope: None,
        }
    }

    /// Guide the matching by the platform's range of motion (see the module
    /// notes); `None` (the default) matches brute force.
    pub fn with_envelope(mut self, env: Option<&MotionEnvelope>, reference: &ReferenceKeyframe) -> Self {
        self.envelope = env.map(|e| Envelope::new(e, reference));
        self
    }

    /// Where frame features can find a partner at all: the pixel box (x0,
    /// y0, x1, y1; x1, y1 exclusive) of the envelope's cells that hold a
    /// candidate. None without an envelope (anywhere).
    pub fn search_bounds(&self) -> Option<[u32; 4]> {
        self.envelope.as_ref().map(|e| e.bounds)
    }

    /// Reference features a frame feature is compared with, on average over
    /// the image (all of them without an envelope).
    pub fn mean_candidates(&self) -> f64 {
        self.envelope.as_ref().map_or(self.reference_descriptors_words.len() as f64, Envelope::mean_candidates)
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
            let (best, second, at) = match &self.envelope {
                Some(env) => {
                    let idx = env.candidates(kps[i].x, kps[i].y);
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: only called when the CPU has popcnt.
                    let r = if have_popcnt { unsafe { best_two_of_popcnt(&q, refs, idx) } } else { best_two_of(&q, refs, idx) };
                    #[cfg(not(target_arch = "x86_64"))]
                    let r = best_two_of(&q, refs, idx);
                    r
                }
                None => {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: only called when the CPU has popcnt.
                    let r = if have_popcnt { unsafe { best_two_popcnt(&q, refs) } } else { best_two(&q, refs) };
                    #[cfg(not(target_arch = "x86_64"))]
                    let r = best_two(&q, refs);
                    r
                }
            };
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
    matcher: Matcher,
    reference: std::sync::Arc<ReferenceKeyframe>,
    handoffs: &super::ReferenceHandoffs,
    barrier: &std::sync::Barrier,
) -> anyhow::Result<super::StageReport> {
    use super::messages::{DropReason, Features, MatchSet, STAGE_MATCH, STAGE_ORB};
    let (_node, rx, tx) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("match")?;
        let rx = links.rx::<Features>(&node, "features")?;
        let tx = links.merged_tx::<MatchSet>(&node, "matches")?;
        Ok((node, rx, tx))
    })?;
    let (mut reference, mut matcher) = (reference, matcher);
    let mut epoch = shared.reference_epoch.load(std::sync::atomic::Ordering::Acquire);
    let mut report = super::StageReport::new(STAGE_MATCH).with_intervals(shared);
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
