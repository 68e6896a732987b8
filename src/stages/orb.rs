//! The ORB stage: FAST keypoints over a shallow pyramid (the platform barely
//! changes scale), spread over a grid so every part of the platform votes, then
//! rBRIEF descriptors for the kept ones (OpenCV).

use crate::stages::messages::Keypoint;
use anyhow::{Context, Result};
use opencv::core::{self, KeyPoint, Mat, Ptr, Vector};
use opencv::features2d::{ORB_ScoreType, ORB};
use opencv::prelude::*;
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OrbConfig {
    /// Features kept per frame after grid spreading.
    pub max_features: usize,
    /// Pyramid levels (1 = full resolution only).
    pub levels: i32,
    pub scale_factor: f32,
    pub fast_threshold: i32,
    /// Grid for spreading, columns x rows.
    pub grid_cols: usize,
    pub grid_rows: usize,
    /// Detect this many times `max_features` candidates before spreading.
    pub oversample: usize,
    /// Features taken from the reference image (more than per frame, so
    /// every frame feature finds its partner).
    pub reference_features: usize,
}

impl Default for OrbConfig {
    fn default() -> Self {
        OrbConfig { max_features: 600, levels: 1, scale_factor: 1.2, fast_threshold: 8, grid_cols: 8, grid_rows: 5, oversample: 3, reference_features: 1000 }
    }
}

pub struct OrbExtractor {
    orb: Ptr<ORB>,
    cfg: OrbConfig,
    candidates: Vector<KeyPoint>,
    kept: Vector<KeyPoint>,
    descriptors: Mat,
    order: Vec<u32>,
    cell_count: Vec<u16>,
    taken: Vec<bool>,
}

impl OrbExtractor {
    pub fn new(cfg: &OrbConfig) -> Result<Self> {
        let orb = ORB::create(
            (cfg.max_features * cfg.oversample.max(1)) as i32,
            cfg.scale_factor,
            cfg.levels.max(1),
            31,
            0,
            2,
            ORB_ScoreType::HARRIS_SCORE,
            31,
            cfg.fast_threshold,
        )
        .context("creating the ORB detector")?;
        let n = cfg.max_features * cfg.oversample.max(1) + 64;
        Ok(OrbExtractor {
            orb,
            cfg: cfg.clone(),
            candidates: Vector::with_capacity(n),
            kept: Vector::with_capacity(cfg.max_features),
            descriptors: Mat::default(),
            order: Vec::with_capacity(n * 2),
            cell_count: vec![0; cfg.grid_cols * cfg.grid_rows],
            taken: Vec::with_capacity(n * 2),
        })
    }

    pub fn config(&self) -> &OrbConfig {
        &self.cfg
    }

    /// The extractor for the reference image: same detector, more features.
    pub fn for_reference(cfg: &OrbConfig) -> Result<Self> {
        let mut c = cfg.clone();
        c.max_features = cfg.reference_features.min(crate::stages::messages::MAX_FEATURES);
        Self::new(&c)
    }

    /// Extract up to `min(max_features, out_kps.len())` features of a gray
    /// image; returns how many were written into `out_kps` / `out_desc`.
    pub fn extract(&mut self, img: &[u8], width: u32, height: u32, out_kps: &mut [Keypoint], out_desc: &mut [[u8; 32]]) -> Result<usize> {
        let mat = Mat::new_rows_cols_with_data::<u8>(height as i32, width as i32, img)?;
        self.candidates.clear();
        self.orb.detect(&mat, &mut self.candidates, &core::no_array())?;
        self.spread(width, height, self.cfg.max_features.min(out_kps.len()));
        if self.kept.is_empty() {
            // A covered lens, a black or saturated frame: nothing to describe
            // (and OpenCV's empty descriptor Mat has no data to read).
            return Ok(0);
        }
        self.orb.compute(&mat, &mut self.kept, &mut self.descriptors)?;
        let n = (self.kept.len()).min(self.descriptors.rows() as usize).min(out_kps.len());
        if n == 0 {
            return Ok(0);
        }
        let bytes = self.descriptors.data_bytes()?;
        for i in 0..n {
            let kp = self.kept.get(i)?;
            let pt = kp.pt();
            out_kps[i] = Keypoint { x: pt.x, y: pt.y, response: kp.response(), octave: kp.octave() };
            out_desc[i].copy_from_slice(&bytes[i * 32..i * 32 + 32]);
        }
        Ok(n)
    }

    /// Keep the strongest candidates, but at most a fair share per grid cell
    /// first, so texture-rich corners do not take all the features.
    fn spread(&mut self, width: u32, height: u32, cap: usize) {
        let n = self.candidates.len();
        self.order.clear();
        self.order.extend(0..n as u32);
        let cands = &self.candidates;
        self.order.sort_unstable_by(|&a, &b| {
            let ra = cands.get(a as usize).map(|k| k.response()).unwrap_or(0.0);
            let rb = cands.get(b as usize).map(|k| k.response()).unwrap_or(0.0);
            rb.partial_cmp(&ra).unwrap_or(std::cmp::Ordering::Equal)
        });
        let (gc, gr) = (self.cfg.grid_cols.max(1), self.cfg.grid_rows.max(1));
        let quota = cap.div_ceil(gc * gr).max(1) as u16;
        self.cell_count.iter_mut().for_each(|c| *c = 0);
        self.taken.clear();
        self.taken.resize(n, false);
        self.kept.clear();
        for &i in &self.order {
            if self.kept.len() >= cap {
                break;
            }
            let Ok(kp) = self.candidates.get(i as usize) else { continue };
            let cx = ((kp.pt().x / width as f32) * gc as f32).clamp(0.0, (gc - 1) as f32) as usize;
            let cy = ((kp.pt().y / height as f32) * gr as f32).clamp(0.0, (gr - 1) as f32) as usize;
            let cell = &mut self.cell_count[cy * gc + cx];
            if *cell < quota {
                *cell += 1;
                self.taken[i as usize] = true;
                self.kept.push(kp);
            }
        }
        // Cells without texture leave room: fill it with the best of the rest.
        for &i in &self.order {
            if self.kept.len() >= cap {
                break;
            }
            if !self.taken[i as usize] {
                if let Ok(kp) = self.candidates.get(i as usize) {
                    self.kept.push(kp);
                }
            }
        }
    }
}

/// The ORB stage loop: rect → features.
pub fn run(shared: &super::Shared, links: &crate::rt::channel::Links, cfg: &OrbConfig, width: u32, height: u32, barrier: &std::sync::Barrier) -> Result<super::StageReport> {
    use super::messages::{DropReason, Features, STAGE_ORB, STAGE_UNDISTORT};
    let (_node, rx, tx, mut orb) = super::start_together(shared, barrier, || {
        let node = crate::rt::channel::node("orb")?;
        let rx = links.frames_rx(&node, "rect")?;
        let tx = links.tx::<Features>(&node, "features")?;
        Ok((node, rx, tx, OrbExtractor::new(cfg)?))
    })?;
    let mut report = super::StageReport::new(STAGE_ORB);
    let len = (width * height) as usize;
    while let Some(input) = super::next_input(&rx, shared, STAGE_ORB, STAGE_UNDISTORT)? {
        let mut hdr = *input.user_header();
        let cpu0 = crate::rt::thread::current_thread_cpu_time_ns();
        let t_in = report.arrive(&mut hdr, STAGE_UNDISTORT);
        if let Some(why) = super::unusable_image(shared, STAGE_ORB, &hdr, t_in, input.payload().len(), len) {
            shared.accounting.dropped(why);
            continue;
        }
        let mut out = tx.loan_zeroed()?;
        let feats: &mut Features = out.payload_mut();
        let n = orb.extract(input.payload(), width, height, &mut feats.keypoints, &mut feats.descriptors)?;
        drop(input);
        if n == 0 {
            shared.accounting.dropped(DropReason::NoFeatures);
            report.charge(hdr.kind, cpu0);
            // A keyframe that found nothing: the next frame tries again.
            shared.want_keyframe_after(hdr.seq);
            continue;
        }
        feats.count = n as u32;
        report.depart(&mut hdr);
        feats.hdr = hdr;
        if !tx.delivered(out.send())? {
            shared.accounting.dropped(DropReason::Overrun);
        }
        report.charge(hdr.kind, cpu0);
    }
    super::finish(shared, STAGE_ORB);
    Ok(report.closed())
}
