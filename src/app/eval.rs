//! `tiltcam synth` and `tiltcam eval`: render a DATASET.md directory, and
//! measure one frame by frame with the same chain the appliance runs.

use crate::camera::CameraModel;
use crate::dataset::{write_synthetic_dataset, Dataset, Expect, PngLoader, SynthKind, SynthOptions};
use crate::geometry::tilt::tilted_pose;
use crate::geometry::Correspondence;
use crate::measurement::InvalidReason;
use crate::reference::{PlanePose, ReferenceKeyframe};
use crate::stages::chain::{build_reference, Chain, VisionConfig};
use crate::telemetry::{Axes, ErrorStats};
use anyhow::{anyhow, Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// An error above this on either axis, reported valid, is the worst outcome (DATASET.md).
pub const WRONG_DEG: f64 = 0.5;
/// A screened match is good when the ground-truth pose puts its 3D point this close (px).
pub const GOOD_MATCH_PX: f64 = 3.0;

pub fn synth(out: &Path, kind: &str, count: Option<usize>, seed: u64, noise: f64, overwrite: bool) -> Result<()> {
    let kind: SynthKind = kind.parse().map_err(|e: String| anyhow!("--kind: {e}"))?;
    let opts = SynthOptions { count, seed, noise_sigma: noise, overwrite, ..SynthOptions::default() };
    let summary = write_synthetic_dataset(out, kind, &opts)?;
    println!("{summary}");
    Ok(())
}

#[derive(Debug, Clone, Serialize, Default)]
pub struct TimeMs {
    pub median: f64,
    pub p99: f64,
    pub max: f64,
}

/// What `tiltcam eval --json` prints (DATASET.md, "What tiltcam eval reports").
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub dataset: String,
    pub method: String,
    pub images: usize,
    pub valid: usize,
    pub invalid: usize,
    pub invalid_reasons: BTreeMap<String, usize>,
    pub rms_deg: Axes,
    pub mean_abs_deg: Axes,
    pub max_abs_deg: Axes,
    pub valid_but_wrong: usize,
    /// Share of screened matches within GOOD_MATCH_PX of the ground truth.
    pub good_match_ratio: f64,
    /// Screened pairs per image, on average.
    pub pairs_mean: f64,
    pub time_ms: TimeMs,
}

/// The reference keyframe of a dataset: reference.yaml's plane and its image.
pub fn dataset_reference(ds: &Dataset, vision: &VisionConfig) -> Result<ReferenceKeyframe> {
    let r = &ds.reference;
    let mut img = vec![0u8; ds.frame_len()];
    PngLoader::new().load_gray(&ds.reference_image_path(), &mut img)?;
    let plane = PlanePose::from_rvec_tvec(r.plane_rvec, r.plane_tvec, r.pivot, r.platform_extent);
    build_reference(&ds.camera, &img, plane, &vision.orb).with_context(|| format!("{}: the reference image", ds.reference_image_path().display()))
}

fn good_matches(pairs: &[Correspondence], cam: &CameraModel, plane: &PlanePose, truth: &crate::geometry::tilt::Tilt) -> usize {
    let (r, t) = tilted_pose(&plane.r_ref, &plane.t_ref, &plane.pivot, truth);
    let k = cam.intrinsics();
    pairs
        .iter()
        .filter(|p| {
            let x = r * nalgebra::Vector3::new(p.x as f64, p.y as f64, p.z as f64) + t;
            k.project(&x).is_some_and(|px| ((px.x - p.u as f64).powi(2) + (px.y - p.v as f64).powi(2)).sqrt() <= GOOD_MATCH_PX)
        })
        .count()
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

pub fn evaluate(dir: &Path, vision: &VisionConfig) -> Result<EvalReport> {
    let ds = Dataset::open(dir)?;
    let reference = Arc::new(dataset_reference(&ds, vision)?);
    let plane = reference.plane;
    let mut chain = Chain::new(&ds.camera, reference, vision)?;
    let mut img = vec![0u8; ds.frame_len()];
    let mut loader = PngLoader::new();
    let mut errors = ErrorStats::default();
    let (mut valid, mut invalid, mut wrong) = (0usize, 0usize, 0usize);
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    let (mut good, mut screened) = (0usize, 0usize);
    let mut times = Vec::with_capacity(ds.len());
    for (i, e) in ds.iter().enumerate() {
        loader.load_gray(&e.path, &mut img)?;
        let t0 = Instant::now();
        let r = chain.measure(&img, i as u64)?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        let o = &r.outcome;
        if o.valid {
            valid += 1;
        } else {
            invalid += 1;
            let name = InvalidReason::from_code(o.reason).map(|r| r.name()).unwrap_or("unknown");
            *reasons.entry(name.to_string()).or_insert(0) += 1;
        }
        let Some(t) = &e.truth else { continue };
        match t.expect {
            Expect::Invalid => wrong += o.valid as usize,
            Expect::Valid => {
                good += good_matches(chain.last_pairs(), &ds.camera, &plane, &t.tilt);
                screened += r.matches.screened;
                if o.valid {
                    let (ex, ey) = (o.tilt_x_deg - t.tilt.tilt_x_deg, o.tilt_y_deg - t.tilt.tilt_y_deg);
                    errors.add(ex, ey);
                    if ex.abs() > WRONG_DEG || ey.abs() > WRONG_DEG {
                        wrong += 1;
                    }
                }
            }
        }
    }
    let mut sorted = times.clone();
    sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Ok(EvalReport {
        dataset: dir.display().to_string(),
        method: "pnp".into(),
        images: ds.len(),
        valid,
        invalid,
        invalid_reasons: reasons,
        rms_deg: errors.rms(),
        mean_abs_deg: errors.mean_abs(),
        max_abs_deg: errors.max_abs(),
        valid_but_wrong: wrong,
        good_match_ratio: if screened > 0 { good as f64 / screened as f64 } else { 0.0 },
        pairs_mean: screened as f64 / ds.len().max(1) as f64,
        time_ms: TimeMs { median: quantile(&sorted, 0.5), p99: quantile(&sorted, 0.99), max: sorted.last().copied().unwrap_or(0.0) },
    })
}

impl EvalReport {
    pub fn print_table(&self) {
        println!("dataset           {}", self.dataset);
        println!("method            {}", self.method);
        println!("images            {}  valid {}  invalid {} {:?}", self.images, self.valid, self.invalid, self.invalid_reasons);
        println!("rms error         x {:.4}°  y {:.4}°", self.rms_deg.tilt_x, self.rms_deg.tilt_y);
        println!("mean |error|      x {:.4}°  y {:.4}°", self.mean_abs_deg.tilt_x, self.mean_abs_deg.tilt_y);
        println!("max |error|       x {:.4}°  y {:.4}°", self.max_abs_deg.tilt_x, self.max_abs_deg.tilt_y);
        println!("valid but wrong   {}   (error > {WRONG_DEG}° or should have been refused)", self.valid_but_wrong);
        println!("good-match ratio  {:.3}  ({:.0} screened pairs per image)", self.good_match_ratio, self.pairs_mean);
        println!("time per image    median {:.2} ms  p99 {:.2} ms  max {:.2} ms (one thread, decode excluded)", self.time_ms.median, self.time_ms.p99, self.time_ms.max);
    }
}
