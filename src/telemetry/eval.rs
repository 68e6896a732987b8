//! `tiltcam eval`: a dataset (DATASET.md) measured image by image with the
//! chain the appliance runs (every image an independent keyframe), or with
//! one of the study's baselines on the same matches, and its accuracy
//! report: errors, valid / invalid with reasons, `valid_but_wrong`, per
//! case, the good-match ratio, time per image and the datasheet figures.

use super::datasheet::Datasheet;
use super::eval_bound::{BoundMeter, EvalBound};
use super::eval_error::EvalError;
use super::eval_reference::eval_reference;
use super::per_image::PerImage;
use super::{Axes, ErrorStats};
use crate::camera::CameraModel;
use crate::dataset::{Dataset, Expect, PngLoader};
use crate::geometry::tilt::tilted_pose;
use crate::measure::baseline::{baseline_tilt, unscreened, Method};
use crate::measure::chain::{Chain, ChainTimes, VisionConfig};
use crate::messages::{Correspondence, InvalidReason};
use crate::reference::PlanePose;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// An error above this on either axis, reported valid, is the worst outcome (DATASET.md).
pub const WRONG_DEG: f64 = 0.5;
/// A screened match is good when the ground-truth pose puts its 3D point this close (px).
pub const GOOD_MATCH_PX: f64 = 3.0;

/// One image reported valid that should not have been: refused
/// (`expect=invalid`) or off by more than WRONG_DEG.
#[derive(Debug, Clone, Serialize)]
pub struct WrongImage {
    pub file: String,
    /// truth.csv's `case` column, when it has one.
    pub case: Option<String>,
    pub expect: &'static str,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    /// Measured minus true; None for expect=invalid (no truth to compare).
    pub error_deg: Option<Axes>,
    pub inliers: usize,
    pub rms_px: f64,
    pub sigma_deg: Axes,
    pub spread: f64,
}

/// The figures of one `case` of a hard or refuse set.
#[derive(Debug, Clone, Serialize, Default)]
pub struct CaseReport {
    pub images: usize,
    pub expect_invalid: usize,
    pub valid: usize,
    pub invalid: usize,
    pub invalid_reasons: BTreeMap<String, usize>,
    pub valid_but_wrong: usize,
    pub rms_deg: Axes,
    pub max_abs_deg: Axes,
    #[serde(skip)]
    pub(super) errors: ErrorStats,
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
    /// What the images were measured against: the dataset's reference.yaml,
    /// or the keyframe file given to `--reference`.
    pub reference: String,
    pub method: Method,
    /// false with --no-screening.
    pub screening: bool,
    pub images: usize,
    pub valid: usize,
    pub invalid: usize,
    pub invalid_reasons: BTreeMap<String, usize>,
    pub rms_deg: Axes,
    /// The tilt's Cramér–Rao bound over the same images: the least RMS
    /// error the texture, the geometry and the frames' noise allow
    /// (`telemetry::eval_bound`); None when it cannot be computed.
    pub bound: Option<EvalBound>,
    pub mean_abs_deg: Axes,
    pub max_abs_deg: Axes,
    pub valid_but_wrong: usize,
    /// Every image behind `valid_but_wrong`, by name.
    pub valid_but_wrong_images: Vec<WrongImage>,
    /// Rows with `expect=invalid`.
    pub expect_invalid: usize,
    /// `expect=valid` rows reported valid: what the errors are over.
    pub error_images: usize,
    /// Per `case` (truth.csv's column of that name, as `tiltcam synth
    /// --kind hard|refuse` writes it); empty when there is none.
    pub cases: BTreeMap<String, CaseReport>,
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
    /// Per image: CPU time of the measuring thread (OpenCV on that one
    /// thread, so this is all the work; other load on the machine does not
    /// stretch it), decode excluded.
    pub time_ms: TimeMs,
    /// The same, wall-clock (stretched by whatever else runs on the machine).
    pub wall_ms: TimeMs,
    /// Whether the reported σ is honest: the share of the `expect=valid`
    /// images reported valid whose error is within 2σ, per axis (None
    /// without such images).
    pub sigma_coverage_2: Option<Axes>,
    /// Median CPU ms of each step of the keyframe chain, by step.
    pub step_median_ms: BTreeMap<&'static str, f64>,
    /// Offset, sensitivity and cross-axis error, non-linearity and
    /// repeatability over the `expect=valid` images reported valid
    /// (`telemetry::datasheet`).
    pub datasheet: Datasheet,
    /// One row per image, in dataset order (`--per-image`).
    #[serde(skip)]
    pub per_image: Vec<PerImage>,
}

fn good_matches(
    pairs: &[Correspondence],
    cam: &CameraModel,
    plane: &PlanePose,
    truth: &crate::geometry::tilt::Tilt,
) -> usize {
    let (r, t) = tilted_pose(&plane.r_ref, &plane.t_ref, &plane.pivot, truth);
    let k = cam.intrinsics();
    pairs
        .iter()
        .filter(|p| {
            let x = r * nalgebra::Vector3::new(p.x as f64, p.y as f64, p.z as f64) + t;
            k.project(&x)
                .is_some_and(|px| ((px.x - p.u as f64).powi(2) + (px.y - p.v as f64).powi(2)).sqrt() <= GOOD_MATCH_PX)
        })
        .count()
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// [`evaluate_against`] the dataset's own reference.
pub fn evaluate(dir: &Path, vision: &VisionConfig, method: Method, screening: bool) -> Result<EvalReport, EvalError> {
    evaluate_against(dir, vision, method, screening, None)
}

/// Measure the dataset in `dir` against its reference.yaml, or against the
/// keyframe file `reference` (taught elsewhere, `eval_reference`).
pub fn evaluate_against(
    dir: &Path,
    vision: &VisionConfig,
    method: Method,
    screening: bool,
    reference: Option<&Path>,
) -> Result<EvalReport, EvalError> {
    // One thread, as in the appliance's stage threads: the CPU time of this
    // thread is then the whole cost of an image.
    crate::rt::opencv::single_threaded()?;
    let ds = Dataset::open(dir)?;
    let (reference, reference_name) = eval_reference(&ds, vision, reference)?;
    let reference = Arc::new(reference);
    let plane = reference.plane;
    let mut bound = BoundMeter::new(&reference, &ds.camera, &vision.refine)
        .map_err(|e| eprintln!("tiltcam eval: no texture bound: {}", crate::rt::error_chain::chain(&e)))
        .ok();
    let used = if screening { vision.clone() } else { unscreened(vision) };
    let mut chain = Chain::new(&ds.camera, reference.clone(), &used)?;
    let mut raw_chain = Chain::new(&ds.camera, reference, &unscreened(vision))?;
    let (mut good_raw, mut raw_pairs) = (0usize, 0usize);
    let mut mask = vec![false; crate::messages::MAX_CORRESPONDENCES];
    let mut img = vec![0u8; ds.frame_len()];
    let mut loader = PngLoader::new();
    let mut errors = ErrorStats::default();
    let (mut valid, mut invalid, mut wrong) = (0usize, 0usize, 0usize);
    let mut reasons: BTreeMap<String, usize> = BTreeMap::new();
    let (mut good, mut screened) = (0usize, 0usize);
    let mut times = Vec::with_capacity(ds.len());
    let mut walls = Vec::with_capacity(ds.len());
    let mut steps: Vec<ChainTimes> = Vec::with_capacity(ds.len());
    let mut wrong_images = Vec::new();
    let mut cases: BTreeMap<String, CaseReport> = BTreeMap::new();
    let mut expect_invalid = 0usize;
    let mut per_image = Vec::with_capacity(ds.len());
    for (i, e) in ds.iter().enumerate() {
        loader.load_gray(&e.path, &mut img)?;
        let t0 = Instant::now();
        let c0 = crate::rt::thread::current_thread_cpu_time_ns();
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
        times.push(crate::rt::thread::current_thread_cpu_time_ns().saturating_sub(c0) as f64 / 1e6);
        walls.push(t0.elapsed().as_secs_f64() * 1e3);
        steps.push(r.times);
        let o = &o;
        let reason = InvalidReason::from_code(o.reason).map(|r| r.name()).unwrap_or("unknown");
        if o.valid {
            valid += 1;
        } else {
            invalid += 1;
            *reasons.entry(reason.to_string()).or_insert(0) += 1;
        }
        let solved = o.valid || o.inliers > 0;
        per_image.push(PerImage {
            file: e.file.clone(),
            truth_deg: e
                .truth
                .as_ref()
                .filter(|t| t.expect == Expect::Valid)
                .map(|t| [t.tilt.tilt_x_deg, t.tilt.tilt_y_deg]),
            class: e.truth.as_ref().and_then(|t| t.class.clone()),
            measured_deg: solved.then_some([o.tilt_x_deg, o.tilt_y_deg]),
            sigma_deg: solved.then_some([o.sigma_x_deg, o.sigma_y_deg]),
            valid: o.valid,
            reason,
            inliers: o.inliers,
        });
        let Some(t) = &e.truth else { continue };
        let case_name = t.extra("case").filter(|c| !c.is_empty()).map(str::to_string);
        let mut case = case_name.as_ref().map(|c| cases.entry(c.clone()).or_default());
        if let Some(c) = case.as_mut() {
            c.images += 1;
            c.expect_invalid += (t.expect == Expect::Invalid) as usize;
            if o.valid {
                c.valid += 1;
            } else {
                c.invalid += 1;
                *c.invalid_reasons.entry(reason.to_string()).or_insert(0) += 1;
            }
        }
        let wrong_image = |error_deg: Option<Axes>| WrongImage {
            file: e.file.clone(),
            case: case_name.clone(),
            expect: t.expect.as_str(),
            tilt_x_deg: o.tilt_x_deg,
            tilt_y_deg: o.tilt_y_deg,
            error_deg,
            inliers: o.inliers,
            rms_px: o.rms_px,
            sigma_deg: Axes { tilt_x: o.sigma_x_deg, tilt_y: o.sigma_y_deg },
            spread: o.spread,
        };
        match t.expect {
            Expect::Invalid => {
                // a frame that must be refused, reported valid: the worst outcome
                expect_invalid += 1;
                if o.valid {
                    wrong += 1;
                    wrong_images.push(wrong_image(None));
                    if let Some(c) = case.as_mut() {
                        c.valid_but_wrong += 1;
                    }
                }
            }
            Expect::Valid => {
                good += good_matches(chain.last_pairs(), &ds.camera, &plane, &t.tilt);
                screened += r.matches.screened;
                if screening {
                    let raw = raw_chain.measure(&img, i as u64)?;
                    good_raw += good_matches(raw_chain.last_pairs(), &ds.camera, &plane, &t.tilt);
                    raw_pairs += raw.matches.screened;
                } else {
                    // the chain itself runs unscreened: the same pairs, measured once
                    good_raw += good_matches(chain.last_pairs(), &ds.camera, &plane, &t.tilt);
                    raw_pairs += r.matches.screened;
                }
                if o.valid {
                    let (ex, ey) = (o.tilt_x_deg - t.tilt.tilt_x_deg, o.tilt_y_deg - t.tilt.tilt_y_deg);
                    errors.add(ex, ey);
                    if let Some(b) = bound.as_mut() {
                        b.add_frame(&img);
                    }
                    let off = ex.abs() > WRONG_DEG || ey.abs() > WRONG_DEG;
                    if let Some(c) = case.as_mut() {
                        c.errors.add(ex, ey);
                        c.valid_but_wrong += off as usize;
                    }
                    if off {
                        wrong += 1;
                        wrong_images.push(wrong_image(Some(Axes { tilt_x: ex, tilt_y: ey })));
                    }
                }
            }
        }
    }
    for c in cases.values_mut() {
        c.rms_deg = c.errors.rms();
        c.max_abs_deg = c.errors.max_abs();
    }
    let summary = |v: &[f64]| {
        let mut sorted = v.to_vec();
        sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
        TimeMs {
            median: quantile(&sorted, 0.5),
            p99: quantile(&sorted, 0.99),
            max: sorted.last().copied().unwrap_or(0.0),
        }
    };
    Ok(EvalReport {
        dataset: dir.display().to_string(),
        reference: reference_name,
        method,
        screening,
        images: ds.len(),
        valid,
        invalid,
        invalid_reasons: reasons,
        rms_deg: errors.rms(),
        bound: bound.and_then(|b| b.report()),
        mean_abs_deg: errors.mean_abs(),
        max_abs_deg: errors.max_abs(),
        valid_but_wrong: wrong,
        valid_but_wrong_images: wrong_images,
        expect_invalid,
        error_images: errors.count() as usize,
        cases,
        good_match_ratio: if screened > 0 { good as f64 / screened as f64 } else { 0.0 },
        good_match_ratio_unscreened: if raw_pairs > 0 { good_raw as f64 / raw_pairs as f64 } else { 0.0 },
        pairs_mean: screened as f64 / ds.len().max(1) as f64,
        frame_kinds: BTreeMap::from([("keyframe".to_string(), ds.len()), ("tracked".to_string(), 0)]),
        time_ms: summary(&times),
        wall_ms: summary(&walls),
        step_median_ms: step_medians(&steps),
        sigma_coverage_2: sigma_coverage(&per_image, 2.0),
        datasheet: Datasheet::of(&per_image.iter().filter_map(PerImage::sample).collect::<Vec<_>>()),
        per_image,
    })
}

/// The share of the valid images with truth whose |error| ≤ `k`·σ, per axis.
fn sigma_coverage(rows: &[PerImage], k: f64) -> Option<Axes> {
    let (mut n, mut x, mut y) = (0usize, 0usize, 0usize);
    for r in rows.iter().filter(|r| r.valid) {
        let (Some(e), Some(s)) = (r.error_deg(), r.sigma_deg) else { continue };
        n += 1;
        x += (e[0].abs() <= k * s[0]) as usize;
        y += (e[1].abs() <= k * s[1]) as usize;
    }
    (n > 0).then(|| Axes { tilt_x: x as f64 / n as f64, tilt_y: y as f64 / n as f64 })
}

/// The median of each step's CPU time over the images (ms).
fn step_medians(steps: &[ChainTimes]) -> BTreeMap<&'static str, f64> {
    let names = ChainTimes::default().steps().map(|(name, _)| name);
    names
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let mut ms: Vec<f64> = steps.iter().map(|t| t.steps()[k].1 / 1e3).collect();
            ms.sort_by(f64::total_cmp);
            (*name, quantile(&ms, 0.5))
        })
        .collect()
}

impl EvalReport {
    pub fn print_table(&self) {
        println!("dataset           {}", self.dataset);
        println!("reference         {}", self.reference);
        println!("method            {:?}{}", self.method, if self.screening { "" } else { " (no screening)" });
        println!(
            "images            {}  valid {}  invalid {} {:?}",
            self.images, self.valid, self.invalid, self.invalid_reasons
        );
        println!("rms error         x {:.4}°  y {:.4}°", self.rms_deg.tilt_x, self.rms_deg.tilt_y);
        if let Some(b) = &self.bound {
            println!(
                "bound (CRB)       x {:.4}°  y {:.4}° over the refined points, x {:.4}°  y {:.4}° over every platform pixel (noise σ {:.2} frames, {:.2} reference)",
                b.points_deg.tilt_x, b.points_deg.tilt_y, b.platform_deg.tilt_x, b.platform_deg.tilt_y, b.frame_noise_sigma, b.reference_noise_sigma
            );
        }
        println!("mean |error|      x {:.4}°  y {:.4}°", self.mean_abs_deg.tilt_x, self.mean_abs_deg.tilt_y);
        println!("max |error|       x {:.4}°  y {:.4}°", self.max_abs_deg.tilt_x, self.max_abs_deg.tilt_y);
        println!(
            "valid but wrong   {}   (error > {WRONG_DEG}° or should have been refused; {} rows expect=invalid)",
            self.valid_but_wrong, self.expect_invalid
        );
        for w in &self.valid_but_wrong_images {
            let why = match &w.error_deg {
                Some(e) => format!("error x {:+.3}° y {:+.3}°", e.tilt_x, e.tilt_y),
                None => "should have been refused".to_string(),
            };
            println!(
                "  {}{}: measured x {:.3}° y {:.3}°, {why} ({} inliers, rms {:.2} px, σ {:.3}°/{:.3}°, spread {:.2})",
                w.file,
                w.case.as_ref().map(|c| format!(" [{c}]")).unwrap_or_default(),
                w.tilt_x_deg,
                w.tilt_y_deg,
                w.inliers,
                w.rms_px,
                w.sigma_deg.tilt_x,
                w.sigma_deg.tilt_y,
                w.spread
            );
        }
        if !self.cases.is_empty() {
            println!("by case           images  valid  invalid  wrong   rms x / y (°)      reasons");
            for (name, c) in &self.cases {
                let rms = if c.errors.count() > 0 {
                    format!("{:.4} / {:.4}", c.rms_deg.tilt_x, c.rms_deg.tilt_y)
                } else {
                    "—".to_string()
                };
                println!(
                    "  {name:<15} {:>6} {:>6} {:>8} {:>6}   {rms:<18} {:?}",
                    c.images, c.valid, c.invalid, c.valid_but_wrong, c.invalid_reasons
                );
            }
        }
        println!(
            "good-match ratio  {:.3} used ({:.0} pairs per image), {:.3} before screening",
            self.good_match_ratio, self.pairs_mean, self.good_match_ratio_unscreened
        );
        println!("frame kinds       {:?}", self.frame_kinds);
        let d = &self.datasheet;
        let opt = |v: Option<f64>, digits: usize| v.map_or("—".to_string(), |v| format!("{v:+.digits$}"));
        println!("datasheet         over {} images: bias (°), scale error, cross-axis, linearity (°), repeatability (°, 1σ within a class)", d.images);
        for (axis, a) in [("x", &d.tilt_x), ("y", &d.tilt_y)] {
            println!(
                "  tilt {axis}            {:+.4}  {}  {}  {:.4}  {}",
                a.bias_deg,
                opt(a.scale_error, 5),
                opt(a.cross_axis, 5),
                a.linearity_deg,
                a.repeatability_deg.map_or("—".to_string(), |v| format!("{v:.4}"))
            );
        }
        if let Some(c) = &self.sigma_coverage_2 {
            println!("|error| ≤ 2σ      x {:.0} %  y {:.0} % of the valid images", 100.0 * c.tilt_x, 100.0 * c.tilt_y);
        }
        println!("time per image    median {:.2} ms  p99 {:.2} ms  max {:.2} ms CPU (one thread, decode excluded); wall median {:.2} ms", self.time_ms.median, self.time_ms.p99, self.time_ms.max, self.wall_ms.median);
        let steps: Vec<String> = self.step_median_ms.iter().map(|(k, v)| format!("{k} {v:.2}")).collect();
        println!("step medians (ms) {}", steps.join("  "));
    }
}
