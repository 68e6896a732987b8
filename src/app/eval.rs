//! `tiltcam synth` and `tiltcam eval`: render a DATASET.md directory, and
//! measure one frame by frame with the same chain the appliance runs.

use crate::camera::CameraModel;
use crate::dataset::{write_synthetic_dataset, Dataset, Expect, PngLoader, SynthKind, SynthOptions};
use crate::geometry::tilt::tilted_pose;
use crate::geometry::{epipolar, ransac_planar_pose, tilt_between, RansacParams};
use crate::measure::chain::{Chain, VisionConfig};
use crate::measure::reference::build_reference;
use crate::messages::Correspondence;
use crate::messages::InvalidReason;
use crate::reference::{PlanePose, ReferenceKeyframe};
use crate::telemetry::datasheet::Datasheet;
use crate::telemetry::per_image::PerImage;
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

/// `tiltcam synth`'s sensor noise: σ of the frames (gray levels), and how
/// many such frames the reference image is the mean of.
#[derive(Debug, Clone, Copy)]
pub struct SynthNoise {
    pub sigma: f64,
    pub reference_frames: u32,
}

pub fn synth(
    out: &Path,
    kind: &str,
    count: Option<usize>,
    seed: u64,
    noise: SynthNoise,
    texture_seed: Option<u64>,
    overwrite: bool,
) -> Result<()> {
    let kind: SynthKind = kind.parse().map_err(|e: String| anyhow!("--kind: {e}"))?;
    anyhow::ensure!(
        noise.reference_frames >= 1,
        "--reference-frames {}: the reference is the mean of at least 1 frame",
        noise.reference_frames
    );
    let mut opts = SynthOptions {
        count,
        seed,
        noise_sigma: noise.sigma,
        reference_frames: noise.reference_frames,
        overwrite,
        ..SynthOptions::default()
    };
    if let Some(t) = texture_seed {
        opts.scene.texture_seed = t;
    }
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

/// Matching without screening: brute force (no motion envelope) with one
/// frame feature per reference feature (like a cross-check), no ratio test,
/// no NMS, no cap below the message capacity.
pub fn unscreened(v: &VisionConfig) -> VisionConfig {
    let mut u = v.clone();
    u.matching.ratio = 1.01;
    u.matching.max_distance = 256;
    u.matching.nms_cell_px = 1.0;
    u.matching.max_pairs = crate::messages::MAX_CORRESPONDENCES;
    u.refine.envelope_tilt_deg = 0.0;
    u
}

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
    errors: ErrorStats,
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
    /// Offset, sensitivity and cross-axis error, non-linearity and
    /// repeatability over the `expect=valid` images reported valid
    /// (`telemetry::datasheet`).
    pub datasheet: Datasheet,
    /// One row per image, in dataset order (`--per-image`).
    #[serde(skip)]
    pub per_image: Vec<PerImage>,
}

/// The reference keyframe of a dataset: reference.yaml's plane and its image.
pub fn dataset_reference(ds: &Dataset, vision: &VisionConfig) -> Result<ReferenceKeyframe> {
    let r = &ds.reference;
    let mut img = vec![0u8; ds.frame_len()];
    PngLoader::new().load_gray(&ds.reference_image_path(), &mut img)?;
    let plane = PlanePose::from_rvec_tvec(r.plane_rvec, r.plane_tvec, r.pivot, r.platform_extent);
    build_reference(&ds.camera, &img, plane, &vision.orb)
        .with_context(|| format!("{}: the reference image", ds.reference_image_path().display()))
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

/// The baselines' verdict on one frame: tilt from the same screened pairs.
fn baseline_tilt(
    method: Method,
    pairs: &[Correspondence],
    cam: &CameraModel,
    plane: &PlanePose,
    min_inliers: usize,
    mask: &mut [bool],
) -> Result<Option<(f64, f64)>> {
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
    // One thread, as in the appliance's stage threads: the CPU time of this
    // thread is then the whole cost of an image.
    crate::rt::opencv::single_threaded()?;
    let ds = Dataset::open(dir)?;
    let reference = Arc::new(dataset_reference(&ds, vision)?);
    let plane = reference.plane;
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
        datasheet: Datasheet::of(&per_image.iter().filter_map(PerImage::sample).collect::<Vec<_>>()),
        per_image,
    })
}

impl EvalReport {
    pub fn print_table(&self) {
        println!("dataset           {}", self.dataset);
        println!("method            {:?}{}", self.method, if self.screening { "" } else { " (no screening)" });
        println!(
            "images            {}  valid {}  invalid {} {:?}",
            self.images, self.valid, self.invalid, self.invalid_reasons
        );
        println!("rms error         x {:.4}°  y {:.4}°", self.rms_deg.tilt_x, self.rms_deg.tilt_y);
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
        println!("time per image    median {:.2} ms  p99 {:.2} ms  max {:.2} ms CPU (one thread, decode excluded); wall median {:.2} ms", self.time_ms.median, self.time_ms.p99, self.time_ms.max, self.wall_ms.median);
    }
}

/// One column of the accuracy table: a method, with or without screening.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodRun {
    pub method: Method,
    pub screening: bool,
}

impl MethodRun {
    /// `pnp`, `pnp-unscreened`, `homography`, `epipolar` (as `--methods` takes them).
    pub fn name(&self) -> String {
        let m = match self.method {
            Method::Pnp => "pnp",
            Method::Homography => "homography",
            Method::Epipolar => "epipolar",
        };
        if self.screening {
            m.to_string()
        } else {
            format!("{m}-unscreened")
        }
    }
}

impl std::str::FromStr for MethodRun {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (m, screening) = match s.strip_suffix("-unscreened") {
            Some(m) => (m, false),
            None => (s, true),
        };
        Ok(MethodRun { method: m.parse()?, screening })
    }
}

/// One set of the accuracy table: a kind of `tiltcam synth` at a nominal
/// sensor noise (`continuous-s3`: continuous at σ 3; the hard and refuse
/// kinds draw their own noise).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableSet {
    pub kind: SynthKind,
    pub noise: f64,
}

impl TableSet {
    /// `kind`, or `kind-sN` at another noise than synth's default.
    pub fn name(&self) -> String {
        if self.noise == SynthOptions::default().noise_sigma {
            self.kind.to_string()
        } else {
            format!("{}-s{}", self.kind, self.noise)
        }
    }
}

impl std::str::FromStr for TableSet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, noise) = match s.split_once("-s") {
            Some((k, n)) => (
                k,
                Some(n.parse::<f64>().map_err(|_| {
                    format!("'{s}': write KIND-sN with N the noise σ in gray levels, e.g. continuous-s3")
                })?),
            ),
            None => (s, None),
        };
        let kind: SynthKind = kind.parse()?;
        match (kind, noise) {
            (SynthKind::Hard | SynthKind::Refuse, Some(_)) => {
                Err(format!("'{s}': {kind} draws its own noise; -sN applies to continuous and classes21"))
            }
            (_, Some(n)) if !(n.is_finite() && n >= 0.0) => Err(format!("'{s}': the noise σ must be ≥ 0")),
            (_, n) => Ok(TableSet { kind, noise: n.unwrap_or(SynthOptions::default().noise_sigma) }),
        }
    }
}

/// What `tiltcam eval-table` measures.
#[derive(Debug, Clone)]
pub struct TableOptions {
    /// Sets to render, in table order.
    pub sets: Vec<TableSet>,
    /// Images per set (classes21, hard and refuse: rounded to whole classes / cases, at least one each).
    pub count: usize,
    pub seed: u64,
    pub methods: Vec<MethodRun>,
    pub vision: VisionConfig,
    /// Render the sets here and keep them; else a temporary directory, removed after.
    pub keep: Option<std::path::PathBuf>,
    /// The command line, quoted in the document so anyone can rerun it.
    pub command: String,
    pub progress: bool,
}

/// Everything `tiltcam eval-table` measured.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyTable {
    pub command: String,
    pub seed: u64,
    /// (set, per-group count, images, seconds to render).
    pub sets: Vec<(String, usize, usize, f64)>,
    /// (set, method name, report).
    pub runs: Vec<(String, String, EvalReport)>,
    pub seconds: f64,
    /// /proc/loadavg's 1-minute figure when the run started (Linux): other
    /// work on the machine stretches `time_ms`.
    pub load_average: Option<f64>,
}

fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg").ok()?.split_whitespace().next()?.parse().ok()
}

/// Render every set of `opts` and measure it with every method.
pub fn accuracy_table(opts: &TableOptions) -> Result<AccuracyTable> {
    let t0 = Instant::now();
    if opts.sets.is_empty() || opts.methods.is_empty() {
        anyhow::bail!("eval-table: need at least one set (--sets) and one method (--methods)");
    }
    if opts.count == 0 {
        anyhow::bail!("eval-table: --count must be at least 1");
    }
    let temp = opts.keep.is_none();
    let root = match &opts.keep {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("tiltcam-eval-table-{}", std::process::id())),
    };
    if temp {
        let _ = std::fs::remove_dir_all(&root);
    }
    let result = (|| {
        let mut table = AccuracyTable {
            command: opts.command.clone(),
            seed: opts.seed,
            sets: Vec::new(),
            runs: Vec::new(),
            seconds: 0.0,
            load_average: load_average(),
        };
        for set in &opts.sets {
            let (kind, name) = (set.kind, set.name());
            let dir = root.join(&name);
            let per_group = (opts.count as f64 / kind.groups() as f64).round().max(1.0) as usize;
            let so = SynthOptions {
                count: Some(per_group),
                seed: opts.seed,
                noise_sigma: set.noise,
                overwrite: true,
                progress: false,
                ..SynthOptions::default()
            };
            let summary = write_synthetic_dataset(&dir, kind, &so)
                .with_context(|| format!("eval-table: rendering the {kind} set into {}", dir.display()))?;
            if opts.progress {
                eprintln!("eval-table: {summary}");
            }
            table.sets.push((name.clone(), per_group, summary.images, summary.seconds));
            for m in &opts.methods {
                let t = Instant::now();
                let report = evaluate(&dir, &opts.vision, m.method, m.screening)?;
                if opts.progress {
                    eprintln!(
                        "eval-table: {name} × {}: {} valid, {} invalid, {} valid_but_wrong ({:.1} s)",
                        m.name(),
                        report.valid,
                        report.invalid,
                        report.valid_but_wrong,
                        t.elapsed().as_secs_f64()
                    );
                }
                table.runs.push((name.clone(), m.name(), report));
            }
        }
        table.seconds = t0.elapsed().as_secs_f64();
        Ok(table)
    })();
    if temp {
        let _ = std::fs::remove_dir_all(&root);
    }
    result
}

fn set_description(set: &str) -> String {
    if let Ok(TableSet { kind, noise }) = set.parse::<TableSet>() {
        if set != kind.to_string() {
            let (lo, hi) = (0.75 * noise, 1.25 * noise);
            return format!("as `{kind}`, at noise σ {lo}–{hi} gray levels (nominal {noise}; the reference the mean of 16 such frames)");
        }
    }
    match set {
        "continuous" => "tilts uniform in ±10° on both axes, yaw ±1°, gain 0.85–1.15, offset ±8, noise σ 1.5–2.5 gray levels (nominal 2); the reference image the mean of 16 frames at that noise, as commissioning takes it",
        "classes21" => "the study's 21 classes (0°, x+1..x+10, y+1..y+10), yaw ±0.5°, light and noise as continuous",
        "hard" => "tilts as continuous; gain 0.6–1.4, offset ±20, extra vignetting ≤ 40 %, light gradient ±20 %, noise σ 1–5, and per case: light only, defocus (disc r 0.7–2 px), motion blur (1.5–5 px), vibration (0.05–0.3° during the exposure), a robot arm over 5–40 % of the view hiding at most half the platform, glare (saturated core), all combined (arm ≤ 25 %, glare, 1–3 px blur); all expect=valid",
        "refuse" => "all expect=invalid: covered lens, black frame, saturated (15–40x overexposed), another scene (other textures), no platform (floor only), a robot arm hiding 60–80 % of the platform",
        _ => "",
    }
    .to_string()
}

fn fmt_axes(a: &Axes, digits: usize) -> String {
    format!("{:.d$} / {:.d$}", a.tilt_x, a.tilt_y, d = digits)
}

impl AccuracyTable {
    fn report(&self, set: &str, method: &str) -> Option<&EvalReport> {
        self.runs.iter().find(|(s, m, _)| s == set && m == method).map(|(_, _, r)| r)
    }

    /// The document: how it was made, the table, the cases, the failures,
    /// and what the numbers say about the epipolar baseline.
    pub fn markdown(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let _ = writeln!(s, "# Accuracy: tiltcam against the study's baselines\n");
        let load = self.load_average.map(|l| format!(", load average {l:.1} at the start")).unwrap_or_default();
        let _ = writeln!(
            s,
            "Made by one command (tiltcam {}, {} s on a machine with {cpus} logical CPUs{load}):\n",
            env!("CARGO_PKG_VERSION"),
            self.seconds.round()
        );
        let _ = writeln!(s, "```sh\n{}\n```\n", self.command);
        let _ = writeln!(
            s,
            "It renders each set below with `tiltcam synth` (seed {}) into a temporary directory and measures it with \
             `tiltcam eval --method M [--no-screening]`, the frames one by one as independent keyframes (ORB, \
             matching against the reference, pose; no tracking, no temporal filter). Every number here comes from \
             that run; nothing is edited by hand.\n",
            self.seed
        );
        let _ = writeln!(s, "| set | images | what |\n|---|---|---|");
        for (set, _, n, _) in &self.sets {
            let _ = writeln!(s, "| `{set}` | {n} | {} |", set_description(set));
        }
        let _ = writeln!(
            s,
            "\nErrors (RMS, max) are over `expect=valid` images reported valid. `valid_but_wrong` counts images \
             reported valid with an error above {WRONG_DEG}° on either axis plus `expect=invalid` images reported valid \
             (DATASET.md). `good` is the share of the used matches within {GOOD_MATCH_PX} px of the ground-truth \
             pose. `M-unscreened` is method M with `--no-screening` (brute-force matches, no ratio test, no NMS). \
             `time` is the CPU time per image of the one thread that measures it (OpenCV on that thread \
             only), decode excluded, and is the whole chain for every method: the baselines run on the same \
             screened matches as `pnp`, after it. Wall time, stretched by other load, is in `--json` (`wall_ms`).\n"
        );
        let _ = writeln!(s, "## Method × set\n");
        let _ = writeln!(s, "| set | method | valid | invalid | valid_but_wrong | RMS x / y (°) | max x / y (°) | good | CPU time median / p99 (ms) |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
        for (set, method, r) in &self.runs {
            let (rms, max) = if r.error_images > 0 {
                (fmt_axes(&r.rms_deg, 4), fmt_axes(&r.max_abs_deg, 3))
            } else {
                ("—".into(), "—".into())
            };
            let good = if r.images > r.expect_invalid { format!("{:.3}", r.good_match_ratio) } else { "—".into() };
            let _ = writeln!(
                s,
                "| `{set}` | `{method}` | {} / {} | {} | **{}** | {rms} | {max} | {good} | {:.1} / {:.1} |",
                r.valid, r.images, r.invalid, r.valid_but_wrong, r.time_ms.median, r.time_ms.p99
            );
        }
        s.push_str(&self.datasheet_section());
        for set in ["hard", "refuse"] {
            let Some(r) = self.report(set, "pnp") else { continue };
            if r.cases.is_empty() {
                continue;
            }
            let _ = writeln!(s, "\n## `{set}` by case (`pnp`)\n");
            let _ = writeln!(s, "| case | images | valid | invalid (reasons) | valid_but_wrong | RMS x / y (°) | max x / y (°) |\n|---|---|---|---|---|---|---|");
            for (name, c) in &r.cases {
                let reasons: Vec<String> = c.invalid_reasons.iter().map(|(k, v)| format!("{k} {v}")).collect();
                let (rms, max) = if c.errors.count() > 0 {
                    (fmt_axes(&c.rms_deg, 4), fmt_axes(&c.max_abs_deg, 3))
                } else {
                    ("—".into(), "—".into())
                };
                let reasons = if reasons.is_empty() { String::new() } else { format!(" ({})", reasons.join(", ")) };
                let _ = writeln!(
                    s,
                    "| `{name}` | {} | {} | {}{reasons} | **{}** | {rms} | {max} |",
                    c.images, c.valid, c.invalid, c.valid_but_wrong
                );
            }
        }
        let wrong: Vec<(&String, &WrongImage)> = self
            .runs
            .iter()
            .filter(|(_, m, _)| m == "pnp")
            .flat_map(|(set, _, r)| r.valid_but_wrong_images.iter().map(move |w| (set, w)))
            .collect();
        let _ = writeln!(s, "\n## Valid but wrong (`pnp`)\n");
        if wrong.is_empty() {
            let _ = writeln!(s, "None: tiltcam reported no wrong angle as valid on these sets.");
        } else {
            let _ = writeln!(s, "| set | image | case | expect | measured x / y (°) | error x / y (°) | inliers | reproj. RMS (px) | σ x / y (°) | spread |\n|---|---|---|---|---|---|---|---|---|---|");
            for (set, w) in wrong {
                let err = w
                    .error_deg
                    .map(|e| format!("{:+.3} / {:+.3}", e.tilt_x, e.tilt_y))
                    .unwrap_or_else(|| "must be refused".into());
                let _ = writeln!(
                    s,
                    "| `{set}` | `{}` | {} | {} | {:.3} / {:.3} | {err} | {} | {:.2} | {:.4} / {:.4} | {:.2} |",
                    w.file,
                    w.case.as_deref().unwrap_or(""),
                    w.expect,
                    w.tilt_x_deg,
                    w.tilt_y_deg,
                    w.inliers,
                    w.rms_px,
                    w.sigma_deg.tilt_x,
                    w.sigma_deg.tilt_y,
                    w.spread
                );
            }
        }
        s.push_str(&self.epipolar_paragraph());
        s
    }

    /// The datasheet figures of every set `pnp` measured (telemetry::datasheet).
    fn datasheet_section(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::from("\n## Datasheet (`pnp`)\n\n");
        s.push_str(
            "Per axis, over the `expect=valid` images reported valid, the error fitted as bias + scale_error · own tilt + \
             cross_axis · other tilt: `bias` is the error at level, `scale` and `cross` the slopes (° per °), `lin.` the \
             largest residual after the fit, `rep.` the standard deviation within a class (classes sets only); — where \
             the set cannot tell.\n\n",
        );
        let _ = writeln!(
            s,
            "| set | axis | bias (°) | scale | cross | lin. (°) | rep. (°) |\n|---|---|---|---|---|---|---|"
        );
        let opt = |v: Option<f64>, d: usize| v.map_or("—".to_string(), |v| format!("{v:+.d$}"));
        for (set, method, r) in &self.runs {
            if method != "pnp" || r.datasheet.images == 0 {
                continue;
            }
            for (axis, a) in [("x", &r.datasheet.tilt_x), ("y", &r.datasheet.tilt_y)] {
                let rep = a.repeatability_deg.map_or("—".to_string(), |v| format!("{v:.4}"));
                let _ = writeln!(
                    s,
                    "| `{set}` | {axis} | {:+.4} | {} | {} | {:.4} | {rep} |",
                    a.bias_deg,
                    opt(a.scale_error, 5),
                    opt(a.cross_axis, 5),
                    a.linearity_deg
                );
            }
        }
        s
    }

    /// Why the essential-matrix baseline fails on this scene, with the
    /// numbers this run measured.
    fn epipolar_paragraph(&self) -> String {
        let mut s = String::from("\n## Why the epipolar baseline fails here\n\n");
        s.push_str(
            "The essential matrix `E = [t]ₓR` relates two views through the camera's motion between them. Here one \
             fixed camera watches a platform that turns about a pivot on itself; seen from the platform, that is the \
             camera orbiting the pivot: it turns by the tilt θ and its centre moves by about 0.9 m × θ (≈ 1.6 cm per \
             degree) — a short baseline next to the 0.9 m depth, and for small tilts almost none. With a short \
             baseline and a 47° field of view, a small rotation and a small sideways translation move the image \
             points nearly the same way; only the perspective part of the flow separates them, and pixel noise swamps \
             it, so the rotation that recoverPose returns trades tilt for translation. And every point lies on one \
             plane: the linear (8-point) estimate is degenerate there, and the five-point solution is ambiguous up to \
             the plane homography's twofold decomposition, which the cheirality test cannot always resolve. The \
             method also throws away what is known — the points' 3D positions on the platform and the metric scale \
             — which is exactly what the homography and, with least squares on all points, PnP use.",
        );
        let rms = |r: &EvalReport| (r.rms_deg.tilt_x.powi(2) + r.rms_deg.tilt_y.powi(2)).sqrt() / 2f64.sqrt();
        for set in ["continuous", "classes21"] {
            if let (Some(p), Some(e)) = (self.report(set, "pnp"), self.report(set, "epipolar")) {
                if e.valid > 0 && rms(e) > 0.0 {
                    s.push_str(&format!(
                        " On `{set}` this run measured the epipolar method at RMS {} ° (max {} °; {} of {} images valid_but_wrong) against PnP's {} ° — {:.1} % lower error with PnP (the study reported 90 %).",
                        fmt_axes(&e.rms_deg, 3),
                        fmt_axes(&e.max_abs_deg, 1),
                        e.valid_but_wrong,
                        e.images,
                        fmt_axes(&p.rms_deg, 4),
                        100.0 * (1.0 - rms(p) / rms(e))
                    ));
                }
                break;
            }
        }
        s.push('\n');
        s
    }
}
