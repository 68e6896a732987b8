//! `tiltcam synth` and `tiltcam eval`: render a DATASET.md directory, and
//! measure one frame by frame with the same chain the appliance runs.

use crate::camera::CameraModel;
use crate::dataset::{write_synthetic_dataset, Dataset, Expect, PngLoader, SynthKind, SynthOptions};
use crate::geometry::tilt::tilted_pose;
use crate::geometry::{epipolar, ransac_planar_pose, tilt_between, Correspondence, RansacParams};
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

/// How the pose is computed from the screened matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// RANSAC planar start + Levenberg–Marquardt against the known plane (tiltcam's).
    Pnp,
    /// Essential matrix between reference and frame + recoverPose (the study's baseline).
    Epipolar,
    /// Plane-induced homography (RANSAC, DLT on the inliers) and its pose, no LM.
    Homography,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "pnp" => Ok(Method::Pnp),
            "epipolar" => Ok(Method::Epipolar),
            "homography" => Ok(Method::Homography),
            _ => Err(format!("unknown method '{s}' (use pnp, epipolar or homography)")),
        }
    }
}

/// Matching without screening: brute force with one frame feature per
/// reference feature (like a cross-check), no ratio test, no NMS, no cap
/// below the message capacity.
pub fn unscreened(v: &VisionConfig) -> VisionConfig {
    let mut u = v.clone();
    u.matching.ratio = 1.01;
    u.matching.max_distance = 256;
    u.matching.nms_cell_px = 1.0;
    u.matching.max_pairs = crate::stages::messages::MAX_CORRESPONDENCES;
    u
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
    pub method: Method,
    /// false with --no-screening.
    pub screening: bool,
    pub images: usize,
    pub valid: usize,
    pub invalid: usize,
    pub invalid_reasons: BTreeMap<String, usize>,
    pub rms_deg: Axes,
    pub mean_abs_deg: Axes,
    pub max_abs_deg: Axes,
    pub valid_but_wrong: usize,
    /// Share of the matches used (screened, unless --no-screening) within
    /// GOOD_MATCH_PX of the ground truth.
    pub good_match_ratio: f64,
    /// The same share for the matches before screening (brute force, one
    /// frame feature per reference feature).
    pub good_match_ratio_unscreened: f64,
    /// Screened pairs per image, on average.
    pub pairs_mean: f64,
    /// How each image was measured: the images of a dataset are independent,
    /// so every one is a keyframe (ORB + matching against the reference);
    /// tracking between frames is measured by `tiltcam demo` and
    /// `cargo bench --bench tracking`.
    pub frame_kinds: BTreeMap<String, usize>,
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

/// The baselines' verdict on one frame: tilt from the same screened pairs.
fn baseline_tilt(method: Method, pairs: &[Correspondence], cam: &CameraModel, plane: &PlanePose, min_inliers: usize, mask: &mut [bool]) -> Result<Option<(f64, f64)>> {
    let k = cam.intrinsics();
    let r = match method {
        Method::Pnp => unreachable!("pnp is the chain's own result"),
        Method::Homography => {
            let p = RansacParams { threshold_px: 3.0, ..RansacParams::default() };
            match ransac_planar_pose(pairs, &k, &p, &mut mask[..pairs.len()]) {
                Some((pose, n)) if n >= min_inliers => Some(pose.rot),
                _ => None,
            }
        }
        Method::Epipolar => {
            // The reference pixel of each pair: its plane point seen in the level pose.
            let mut ref_px = Vec::with_capacity(pairs.len());
            let mut frame_px = Vec::with_capacity(pairs.len());
            for c in pairs {
                let x = plane.r_ref * nalgebra::Vector3::new(c.x as f64, c.y as f64, c.z as f64) + plane.t_ref;
                if let Some(px) = k.project(&x) {
                    ref_px.push([px.x as f32, px.y as f32]);
                    frame_px.push([c.u, c.v]);
                }
            }
            match epipolar::relative_rotation(&ref_px, &frame_px, &k, 1.0)? {
                // X_t = R_c X_ref + t  and  X_ref = R_ref X_p + t_ref  give  R_t = R_c R_ref.
                Some((r_c, n)) if n >= min_inliers => Some(r_c * plane.r_ref),
                _ => None,
            }
        }
    };
    Ok(r.map(|r_t| {
        let t = tilt_between(&plane.r_ref, &r_t);
        (t.tilt_x_deg, t.tilt_y_deg)
    }))
}

pub fn evaluate(dir: &Path, vision: &VisionConfig, method: Method, screening: bool) -> Result<EvalReport> {
    let ds = Dataset::open(dir)?;
    let reference = Arc::new(dataset_reference(&ds, vision)?);
    let plane = reference.plane;
    let used = if screening { vision.clone() } else { unscreened(vision) };
    let mut chain = Chain::new(&ds.camera, reference.clone(), &used)?;
    let mut raw_chain = Chain::new(&ds.camera, reference, &unscreened(vision))?;
    let (mut good_raw, mut raw_pairs) = (0usize, 0usize);
    let mut mask = vec![false; crate::stages::messages::MAX_CORRESPONDENCES];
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
        let mut o = r.outcome;
        if method != Method::Pnp {
            match baseline_tilt(method, chain.last_pairs(), &ds.camera, &plane, used.pose.min_inliers, &mut mask)? {
                Some((x, y)) => {
                    o.valid = true;
                    o.reason = 0;
                    o.tilt_x_deg = x;
                    o.tilt_y_deg = y;
                }
                None => {
                    o.valid = false;
                    o.reason = InvalidReason::NoPose.code();
                }
            }
        }
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        let o = &o;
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
                let raw = raw_chain.measure(&img, i as u64)?;
                good_raw += good_matches(raw_chain.last_pairs(), &ds.camera, &plane, &t.tilt);
                raw_pairs += raw.matches.screened;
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
        method,
        screening,
        images: ds.len(),
        valid,
        invalid,
        invalid_reasons: reasons,
        rms_deg: errors.rms(),
        mean_abs_deg: errors.mean_abs(),
        max_abs_deg: errors.max_abs(),
        valid_but_wrong: wrong,
        good_match_ratio: if screened > 0 { good as f64 / screened as f64 } else { 0.0 },
        good_match_ratio_unscreened: if raw_pairs > 0 { good_raw as f64 / raw_pairs as f64 } else { 0.0 },
        pairs_mean: screened as f64 / ds.len().max(1) as f64,
        frame_kinds: BTreeMap::from([("keyframe".to_string(), ds.len()), ("tracked".to_string(), 0)]),
        time_ms: TimeMs { median: quantile(&sorted, 0.5), p99: quantile(&sorted, 0.99), max: sorted.last().copied().unwrap_or(0.0) },
    })
}

impl EvalReport {
    pub fn print_table(&self) {
        println!("dataset           {}", self.dataset);
        println!("method            {:?}{}", self.method, if self.screening { "" } else { " (no screening)" });
        println!("images            {}  valid {}  invalid {} {:?}", self.images, self.valid, self.invalid, self.invalid_reasons);
        println!("rms error         x {:.4}°  y {:.4}°", self.rms_deg.tilt_x, self.rms_deg.tilt_y);
        println!("mean |error|      x {:.4}°  y {:.4}°", self.mean_abs_deg.tilt_x, self.mean_abs_deg.tilt_y);
        println!("max |error|       x {:.4}°  y {:.4}°", self.max_abs_deg.tilt_x, self.max_abs_deg.tilt_y);
        println!("valid but wrong   {}   (error > {WRONG_DEG}° or should have been refused)", self.valid_but_wrong);
        println!("good-match ratio  {:.3} used ({:.0} pairs per image), {:.3} before screening", self.good_match_ratio, self.pairs_mean, self.good_match_ratio_unscreened);
        println!("frame kinds       {:?}", self.frame_kinds);
        println!("time per image    median {:.2} ms  p99 {:.2} ms  max {:.2} ms (one thread, decode excluded)", self.time_ms.median, self.time_ms.p99, self.time_ms.max);
    }
}
