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
//!
//! With a prior pose (`match_frame_near`: the appliance's last measured pose,
//! a frame or two old, on its periodic keyframes), each reference feature is
//! searched only within `prior_radius_px` of where that pose projects it:
//! a handful of candidates per frame feature, and a wrong partner has to be
//! both similar and in the right place to be taken.

use crate::messages::Correspondence;
use crate::messages::Keypoint;
use crate::reference::ReferenceKeyframe;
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
    /// Guided by a prior pose: a reference feature is a candidate only
    /// within this many pixels (either axis) of where the prior pose
    /// projects it. Covers the motion since the prior and its error; a
    /// prior farther off finds few pairs (`prior_min_pairs`). 0 = never
    /// guided by a prior.
    pub prior_radius_px: f32,
    /// A prior older than this many frames is not used (the keyframe is
    /// matched in the motion envelope instead).
    pub prior_max_age_frames: u64,
    /// Fewer screened pairs than this from the guided search: the prior is
    /// taken to be wrong and the frame is matched again without it.
    pub prior_min_pairs: usize,
}

impl Default for MatchConfig {
    fn default() -> Self {
        MatchConfig {
            ratio: 0.8,
            max_distance: 64,
            nms_cell_px: 8.0,
            max_pairs: 400,
            prior_radius_px: 6.0,
            prior_max_age_frames: 6,
            prior_min_pairs: 40,
        }
    }
}

impl MatchConfig {
    /// Checks the values, naming the field (for the config loader).
    pub fn check(&self) -> std::result::Result<(), String> {
        if !(0.0..=200.0).contains(&self.prior_radius_px) {
            return Err(format!(
                "matching: prior_radius_px = {} (use 0..=200 pixels; 0 = never guided by a prior)",
                self.prior_radius_px
            ));
        }
        if !(self.ratio > 0.0 && self.ratio <= 1.0) {
            return Err(format!("matching: ratio = {} (use a value in (0, 1])", self.ratio));
        }
        Ok(())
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
                    poses.push(tilted_pose(
                        &plane.r_ref,
                        &plane.t_ref,
                        &plane.pivot,
                        &Tilt { tilt_x_deg: tx, tilt_y_deg: ty, yaw_deg: yaw },
                    ));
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
            [
                (b0[0] * c) as u32,
                (b0[1] * c) as u32,
                ((b1[0] * c) as u32).min(reference.width),
                ((b1[1] * c) as u32).min(reference.height),
            ]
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
    /// Descriptor comparisons made (the search's cost).
    pub compared: usize,
    /// Guided by a prior pose (`match_frame_near`).
    pub guided: bool,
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
    /// For `match_frame_near` (None with `prior_radius_px = 0`).
    near: Option<NearGrid>,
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
/// (reference index, descriptor), the best one's index, and how many were compared.
#[inline(always)]
fn best_two_in<'a>(q: &[u64; 4], candidates: impl Iterator<Item = (u32, &'a [u64; 4])>) -> (u32, u32, u32, u32) {
    let (mut best, mut second, mut at, mut n) = (u32::MAX, u32::MAX, 0u32, 0u32);
    for (j, r) in candidates {
        n += 1;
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
    (best, second, at, n)
}

/// Where a frame feature's partner is searched for.
#[derive(Clone, Copy)]
enum Search<'a> {
    /// Every reference feature.
    All,
    /// The reference features the motion envelope allows at the feature's pixel.
    Envelope(&'a Envelope),
    /// The reference features the prior pose projects near the feature.
    Near(&'a NearGrid),
}

/// `best_two_in` over the reference features `search` allows at (x, y);
/// `at` is an index into `refs`.
#[inline(always)]
fn best_two(q: &[u64; 4], refs: &[[u64; 4]], search: Search<'_>, x: f32, y: f32) -> (u32, u32, u32, u32) {
    match search {
        Search::All => best_two_in(q, refs.iter().enumerate().map(|(j, r)| (j as u32, r))),
        Search::Envelope(env) => best_two_in(q, env.candidates(x, y).iter().map(|&j| (j, &refs[j as usize]))),
        Search::Near(near) => best_two_in(q, near.around(x, y).map(|j| (j, &refs[j as usize]))),
    }
}

/// `best_two` compiled with the popcnt instruction (one per 64 bits).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn best_two_popcnt(q: &[u64; 4], refs: &[[u64; 4]], search: Search<'_>, x: f32, y: f32) -> (u32, u32, u32, u32) {
    best_two(q, refs, search, x, y)
}

/// Where the prior pose projects each reference feature, bucketed by image
/// cell (side 2·radius, so a ±radius box spans at most 2 × 2 cells: few
/// cells to clear and sum per keyframe, few to visit per feature); rebuilt
/// per guided keyframe into buffers sized once.
struct NearGrid {
    radius: f32,
    cell: f32,
    cells_x: usize,
    cells_y: usize,
    /// Compressed rows: the features projected into cell c are `order[start[c]..start[c + 1]]`.
    start: Vec<u32>,
    order: Vec<u32>,
    /// Per reference feature: its projected pixel, and its cell (u32::MAX: not in view).
    uv: Vec<[f32; 2]>,
    cell_of: Vec<u32>,
}

impl NearGrid {
    fn new(radius: f32, reference: &ReferenceKeyframe) -> Self {
        let cell = (2.0 * radius).max(8.0);
        let cells_x = (reference.width as f32 / cell).ceil() as usize;
        let cells_y = (reference.height as f32 / cell).ceil() as usize;
        let n = reference.len();
        NearGrid {
            radius,
            cell,
            cells_x,
            cells_y,
            start: vec![0; cells_x * cells_y + 1],
            order: vec![0; n],
            uv: vec![[0.0; 2]; n],
            cell_of: vec![u32::MAX; n],
        }
    }

    /// Project every reference feature through `pose` and bucket them.
    fn project(&mut self, reference: &ReferenceKeyframe, pose: &crate::geometry::se3::Se3) {
        let k = &reference.intrinsics;
        let (r, t) = (pose.rot.matrix(), &pose.t);
        let (w, h) = (self.cells_x as f32 * self.cell, self.cells_y as f32 * self.cell);
        self.start.iter_mut().for_each(|c| *c = 0);
        for (j, p) in reference.points.iter().enumerate() {
            let x = nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let c = r * x + t;
            self.cell_of[j] = u32::MAX;
            if let Some(q) = k.project(&c) {
                let (u, v) = (q.x as f32, q.y as f32);
                if u >= 0.0 && v >= 0.0 && u < w && v < h {
                    let cell = (v / self.cell) as usize * self.cells_x + (u / self.cell) as usize;
                    self.uv[j] = [u, v];
                    self.cell_of[j] = cell as u32;
                    self.start[cell] += 1;
                }
            }
        }
        // Counts to running ends (start[c] = one past cell c's last slot; the
        // extra last entry, count 0, becomes the total), then each cell filled
        // from its end backwards: start[c] comes down to the cell's first slot.
        let mut end = 0;
        for s in self.start.iter_mut() {
            end += *s;
            *s = end;
        }
        for j in (0..self.cell_of.len()).rev() {
            let c = self.cell_of[j];
            if c != u32::MAX {
                self.start[c as usize] -= 1;
                self.order[self.start[c as usize] as usize] = j as u32;
            }
        }
    }

    /// The reference features projected within `radius` (either axis) of (x, y).
    #[inline(always)]
    fn around(&self, x: f32, y: f32) -> impl Iterator<Item = u32> + '_ {
        let r = self.radius;
        let span = |v: f32, n: usize| {
            (
                ((v - r) / self.cell).floor().max(0.0) as usize,
                (((v + r) / self.cell).floor().max(0.0) as usize).min(n - 1),
            )
        };
        let (cx0, cx1) = span(x, self.cells_x);
        let (cy0, cy1) = span(y, self.cells_y);
        (cy0..=cy1)
            .flat_map(move |cy| {
                let row = cy * self.cells_x;
                self.order[self.start[row + cx0] as usize..self.start[row + cx1 + 1] as usize].iter().copied()
            })
            .filter(move |&j| {
                let [u, v] = self.uv[j as usize];
                (u - x).abs() <= r && (v - y).abs() <= r
            })
    }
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
            near: (cfg.prior_radius_px > 0.0).then(|| NearGrid::new(cfg.prior_radius_px, reference)),
        }
    }

    /// Can `match_frame_near` use a prior (`prior_radius_px` > 0)?
    pub fn guides_by_prior(&self) -> bool {
        self.near.is_some()
    }

    pub fn config(&self) -> &MatchConfig {
        &self.cfg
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

    /// Match `n` frame features against the reference (in the motion
    /// envelope when there is one, else brute force) and write the screened
    /// pairs into `out`.
    pub fn match_frame(
        &mut self,
        reference: &ReferenceKeyframe,
        kps: &[Keypoint],
        desc: &[[u8; 32]],
        out: &mut [Correspondence],
    ) -> MatchStats {
        let envelope = self.envelope.take();
        let search = envelope.as_ref().map_or(Search::All, Search::Envelope);
        let stats = self.screen(reference, kps, desc, out, search);
        self.envelope = envelope;
        stats
    }

    /// Match guided by a prior pose: each reference feature is searched only
    /// within `prior_radius_px` of where `prior` projects it. Without a
    /// prior radius configured, as `match_frame`.
    pub fn match_frame_near(
        &mut self,
        reference: &ReferenceKeyframe,
        kps: &[Keypoint],
        desc: &[[u8; 32]],
        out: &mut [Correspondence],
        prior: &crate::geometry::se3::Se3,
    ) -> MatchStats {
        let Some(mut near) = self.near.take() else {
            return self.match_frame(reference, kps, desc, out);
        };
        near.project(reference, prior);
        let mut stats = self.screen(reference, kps, desc, out, Search::Near(&near));
        stats.guided = true;
        self.near = Some(near);
        stats
    }

    /// Ratio test, one frame feature per reference feature, NMS and the cap,
    /// over the candidates `search` gives each frame feature.
    fn screen(
        &mut self,
        reference: &ReferenceKeyframe,
        kps: &[Keypoint],
        desc: &[[u8; 32]],
        out: &mut [Correspondence],
        search: Search<'_>,
    ) -> MatchStats {
        debug_assert_eq!(self.ref_best.len(), reference.len());
        let refs = &self.reference_descriptors_words;
        self.candidates.clear();
        self.ref_best.iter_mut().for_each(|b| *b = 0);
        #[cfg(target_arch = "x86_64")]
        let have_popcnt = std::arch::is_x86_feature_detected!("popcnt");
        let mut compared = 0usize;
        for (i, d) in desc.iter().enumerate().take(kps.len()) {
            let q = words(d);
            let (x, y) = (kps[i].x, kps[i].y);
            #[cfg(target_arch = "x86_64")]
            // SAFETY: only called when the CPU has popcnt.
            let (best, second, at, n) = if have_popcnt {
                unsafe { best_two_popcnt(&q, refs, search, x, y) }
            } else {
                best_two(&q, refs, search, x, y)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let (best, second, at, n) = best_two(&q, refs, search, x, y);
            compared += n as usize;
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
        MatchStats { raw, screened: self.candidates.len(), compared, guided: false }
    }
}

/// Fewer screened pairs than this: the frame is dropped (too_few_matches).
pub const MIN_PAIRS: usize = 8;
