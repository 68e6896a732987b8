//! Sub-pixel refinement of keyframes: accuracy and cost side by side, from
//! one build, on DATASET.md directories (or on frames rendered here).
//!
//!     cargo bench --bench refine -- --dataset /tmp/rc [--dataset /tmp/rk]
//!         [--variant 'NAME|ORB-TOML|REFINE-TOML']… [--no-criterion]
//!
//! Each variant is a chain built from `[orb]` and `[refine]` settings given
//! as inline TOML (`max_features = 300, levels = 1`; empty = defaults);
//! without `--variant` a built-in list runs: ORB alone (refine off), the
//! refined chain (defaults), and the refined chain without each of its
//! savings and checks (brute-force matching, a 600-feature seed, no
//! photometric check, the backward check always). Per variant and
//! dataset: valid / invalid / valid_but_wrong, RMS and max error per axis
//! (the errors of `tiltcam eval`), how many keyframes used the refined pairs,
//! and the median CPU time of every step (und orb match pose: the seed; lk:
//! warp, gain fit, LK and the checks; lm2: LM on the refined pairs). OpenCV runs on one thread, as in the
//! appliance's stage threads. `REFINE_BENCH_VERBOSE=1` prints every image's
//! error and what the refinement kept. Then criterion times one refinement call and
//! the whole keyframe, unrefined and refined, on one rendered frame.

use criterion::{black_box, Criterion};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use tiltcam::camera::CameraModel;
use tiltcam::dataset::{Dataset, Expect, PngLoader};
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measure::chain::{Chain, ChainTimes, RefineVerdict, VisionConfig};
use tiltcam::measure::orb::OrbConfig;
use tiltcam::measure::reference::dataset_reference;
use tiltcam::measure::reference::synthetic_reference;
use tiltcam::measure::refine::{KeyframeRefiner, RefineConfig};
use tiltcam::messages::Correspondence;
use tiltcam::messages::MAX_CORRESPONDENCES;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;
use tiltcam::telemetry::eval::{GOOD_MATCH_PX, WRONG_DEG};
use tiltcam::telemetry::ErrorStats;

struct Variant {
    name: String,
    vision: VisionConfig,
    refine: RefineConfig,
}

fn variant(name: &str, orb_toml: &str, refine_toml: &str) -> Variant {
    let orb: OrbConfig = toml::from_str(&orb_toml.replace(',', "\n"))
        .unwrap_or_else(|e| panic!("variant {name}: [orb] {orb_toml:?}: {e}"));
    let refine: RefineConfig = toml::from_str(&refine_toml.replace(',', "\n"))
        .unwrap_or_else(|e| panic!("variant {name}: [refine] {refine_toml:?}: {e}"));
    Variant { name: name.to_string(), vision: VisionConfig { orb, ..VisionConfig::default() }, refine }
}

fn default_variants() -> Vec<Variant> {
    vec![
        variant("ORB alone (refine off)", "", "enabled = false"),
        variant("ORB 8 levels 1000, off", "max_features = 1000, levels = 8", "enabled = false"),
        variant("refine (defaults)", "", ""),
        variant("refine, brute-force matching", "", "envelope_tilt_deg = 0"),
        variant("refine, seed 600 ([orb])", "", "seed_features = 0"),
        variant("refine, no photometric check", "", "patch_error_factor = 0"),
        variant("refine, fb always", "", "fb_check = \"always\""),
    ]
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn p99(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() - 1) as f64 * 0.99).round() as usize]
}

fn run_dataset(dir: &Path, variants: &[Variant]) {
    let ds = Dataset::open(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    println!("\n{} ({} images)", dir.display(), ds.len());
    println!(
        "{:<30} {:>5} {:>4} {:>4} {:>7} {:>7} {:>7} {:>7} {:>6} | {:>6} {:>6} | {:>5} {:>5} {:>5} {:>5} {:>5} {:>5}",
        "variant",
        "valid",
        "inv",
        "vbw",
        "rms_x",
        "rms_y",
        "max_x",
        "max_y",
        "refin",
        "med_ms",
        "p99_ms",
        "und",
        "orb",
        "match",
        "pose",
        "lk",
        "lm2"
    );
    let mut img = vec![0u8; ds.frame_len()];
    let mut loader = PngLoader::new();
    for v in variants {
        let reference = Arc::new(dataset_reference(&ds, &v.vision).expect("the dataset's reference"));
        let mut chain = Chain::with_refine(&ds.camera, reference, &v.vision, &v.refine).expect("chain");
        if let Some(b) = chain.search_bounds() {
            println!(
                "{:<30} search box {b:?} ({:.0} % of the image)",
                v.name,
                100.0 * ((b[2] - b[0]) * (b[3] - b[1])) as f64 / (ds.camera.width * ds.camera.height) as f64
            );
        }
        let name = match chain.refiner() {
            Some(r) => format!("{} [{} pts]", v.name, r.point_count()),
            None => v.name.clone(),
        };
        let mut errors = ErrorStats::default();
        let (mut valid, mut invalid, mut wrong, mut refined) = (0usize, 0usize, 0usize, 0usize);
        let mut verdicts = std::collections::BTreeMap::<String, usize>::new();
        // Per truth.csv `case` (hard and refuse sets): (valid, images, errors).
        let mut cases = std::collections::BTreeMap::<String, (usize, usize, ErrorStats, f64, f64)>::new();
        // Smallest share of the attempted points that survived, on refined keyframes.
        let mut min_share = f64::INFINITY;
        let mut fb_checked = 0usize;
        // Screened ORB matches within GOOD_MATCH_PX of the truth, as `tiltcam eval` counts them.
        let (mut good, mut screened) = (0usize, 0usize);
        let mut total = Vec::new();
        let mut steps: [Vec<f64>; 6] = Default::default();
        for (i, e) in ds.iter().enumerate() {
            loader.load_gray(&e.path, &mut img).expect("image");
            let t0 = Instant::now();
            let r = chain.measure(&img, i as u64).expect("measure");
            total.push(t0.elapsed().as_secs_f64() * 1e3);
            let ChainTimes { undistort_us, orb_us, match_us, pose_us, refine_us, refine_pose_us, direct_us } = r.times;
            // The refinement's column holds the direct alignment too.
            let refine_us = refine_us + direct_us;
            for (s, x) in steps.iter_mut().zip([undistort_us, orb_us, match_us, pose_us, refine_us, refine_pose_us]) {
                s.push(x / 1e3);
            }
            refined += (r.refine.verdict == RefineVerdict::Refined) as usize;
            fb_checked += r.refine.stats.fb_checked as usize;
            if r.refine.verdict == RefineVerdict::Refined {
                min_share = min_share.min(r.refine.stats.tracked as f64 / r.refine.stats.attempted.max(1) as f64);
            }
            if r.refine.verdict == RefineVerdict::Lost && std::env::var_os("REFINE_BENCH_VERBOSE").is_some() {
                eprintln!("  {}: lost, {:?}", e.file, r.refine.stats);
            }
            if r.refine.verdict == RefineVerdict::NoSeed {
                // Why ORB gave nothing to refine.
                let why = tiltcam::messages::InvalidReason::from_code(r.refine.seed.reason)
                    .map(|r| r.name())
                    .unwrap_or("unknown");
                *verdicts.entry(format!("NoSeed({why})")).or_default() += 1;
            } else if r.refine.verdict != RefineVerdict::Refined && r.refine.verdict != RefineVerdict::Off {
                *verdicts.entry(format!("{:?}", r.refine.verdict)).or_default() += 1;
            }
            let o = r.outcome;
            if o.valid {
                valid += 1;
            } else {
                invalid += 1;
            }
            let Some(t) = &e.truth else { continue };
            if let Some((_, case)) = t.extra.iter().find(|(k, _)| k == "case") {
                let c = cases.entry(case.clone()).or_insert((0, 0, ErrorStats::default(), f64::INFINITY, 0.0));
                c.0 += o.valid as usize;
                c.1 += 1;
                if r.refine.stats.attempted > 0 {
                    let share = r.refine.stats.tracked as f64 / r.refine.stats.attempted as f64;
                    c.3 = c.3.min(share);
                    c.4 = c.4.max(share);
                }
                if o.valid && t.expect == Expect::Valid {
                    c.2.add(o.tilt_x_deg - t.tilt.tilt_x_deg, o.tilt_y_deg - t.tilt.tilt_y_deg);
                }
            }
            if t.expect == Expect::Valid {
                let plane = &chain.reference.plane;
                let (rot, tr) = tiltcam::geometry::tilt::tilted_pose(&plane.r_ref, &plane.t_ref, &plane.pivot, &t.tilt);
                let k = ds.camera.intrinsics();
                screened += chain.last_pairs().len();
                good += chain
                    .last_pairs()
                    .iter()
                    .filter(|p| {
                        k.project(&(rot * p.point() + tr)).is_some_and(|q| (q - p.pixel()).norm() <= GOOD_MATCH_PX)
                    })
                    .count();
            }
            match t.expect {
                Expect::Invalid => wrong += o.valid as usize,
                Expect::Valid if o.valid => {
                    let (ex, ey) = (o.tilt_x_deg - t.tilt.tilt_x_deg, o.tilt_y_deg - t.tilt.tilt_y_deg);
                    if std::env::var_os("REFINE_BENCH_VERBOSE").is_some() {
                        let st = r.refine.stats;
                        eprintln!(
                            "  {}: error {ex:+.4} / {ey:+.4}, {:?}, tracked {}/{} (photometric -{}, fb -{}{}), median patch error {:.1}, LM inliers {}, σ {:.4} / {:.4}",
                            e.file, r.refine.verdict, st.tracked, st.attempted, st.patch_rejected, st.fb_rejected, if st.fb_checked { "" } else { " unchecked" }, st.median_patch_error, o.inliers, o.sigma_x_deg, o.sigma_y_deg
                        );
                    }
                    errors.add(ex, ey);
                    wrong += (ex.abs() > WRONG_DEG || ey.abs() > WRONG_DEG) as usize;
                }
                Expect::Valid => {}
            }
        }
        let (rms, max) = (errors.rms(), errors.max_abs());
        let med: Vec<f64> = steps.iter_mut().map(|s| median(s)).collect();
        println!(
            "{:<30} {:>5} {:>4} {:>4} {:>7.4} {:>7.4} {:>7.4} {:>7.4} {:>6} | {:>6.2} {:>6.2} | {:>5.2} {:>5.2} {:>5.2} {:>5.2} {:>5.2} {:>5.2}{}",
            name,
            valid,
            invalid,
            wrong,
            rms.tilt_x,
            rms.tilt_y,
            max.tilt_x,
            max.tilt_y,
            refined,
            median(&mut total.clone()),
            p99(&mut total),
            med[0],
            med[1],
            med[2],
            med[3],
            med[4],
            med[5],
            if verdicts.is_empty() { String::new() } else { format!("  fallbacks {verdicts:?}") }
        );
        if min_share.is_finite() {
            println!("{:<30} forward-backward checked on {fb_checked} keyframes; smallest surviving share of the attempted points on a refined keyframe: {min_share:.2}", "");
        }
        if screened > 0 {
            println!(
                "{:<30} good-match ratio of the screened ORB matches {:.3} ({:.0} per image)",
                "",
                good as f64 / screened as f64,
                screened as f64 / ds.len() as f64
            );
        }
        for (case, (valid, images, e, lo, hi)) in &cases {
            let (rms, max) = (e.rms(), e.max_abs());
            println!(
                "{:<30}   {case:<14} valid {valid:>3}/{images:<3} rms {:.4} / {:.4}  max {:.4} / {:.4}  surviving share {lo:.2}..{hi:.2}",
                "", rms.tilt_x, rms.tilt_y, max.tilt_x, max.tilt_y
            );
        }
    }
}

fn criterion_benches() {
    let mut c = Criterion::default().sample_size(20);
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let n = (cam.width * cam.height) as usize;
    let vision = VisionConfig::default();
    let reference = Arc::new(synthetic_reference(&renderer, &vision.orb).unwrap());
    let tilt = Tilt { tilt_x_deg: 4.0, tilt_y_deg: -3.0, yaw_deg: 0.2 };
    let mut frame = vec![0u8; n];
    renderer.render(&renderer.frame_params(tilt, 0.0, 1, 2.0, 5), &mut frame);

    let mut unrefined = Chain::with_refine(
        &cam,
        reference.clone(),
        &vision,
        &RefineConfig { enabled: false, ..RefineConfig::default() },
    )
    .unwrap();
    c.bench_function("keyframe unrefined (undistort, orb, match, pose)", |b| {
        b.iter(|| unrefined.measure(black_box(&frame), 3).unwrap())
    });
    let mut refined = Chain::new(&cam, reference.clone(), &vision).unwrap();
    c.bench_function("keyframe refined (+ warp, gain fit, LK, LM)", |b| {
        b.iter(|| refined.measure(black_box(&frame), 3).unwrap())
    });

    // The refinement call alone, from the unrefined chain's pose.
    unrefined.measure(&frame, 3).unwrap();
    let pose = unrefined.last_pose().expect("the rendered frame is measured");
    let mut rect = vec![0u8; n];
    tiltcam::measure::undistort::Undistorter::new(&cam).unwrap().apply(&frame, &mut rect).unwrap();
    let mut refiner = KeyframeRefiner::new(&reference, &cam, &RefineConfig::default()).unwrap();
    let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
    c.bench_function("refine call (warp, gain fit, forward LK)", |b| {
        b.iter(|| refiner.refine(black_box(&rect), &pose, &mut out).unwrap())
    });
    c.final_summary();
}

fn main() {
    opencv::core::set_num_threads(1).unwrap();
    let mut args = std::env::args().skip(1);
    let (mut dirs, mut variants, mut criterion) = (Vec::new(), Vec::new(), true);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--dataset" => dirs.push(PathBuf::from(args.next().expect("--dataset DIR"))),
            "--variant" => {
                let spec = args.next().expect("--variant 'NAME|ORB-TOML|REFINE-TOML'");
                let parts: Vec<&str> = spec.split('|').collect();
                assert_eq!(
                    parts.len(),
                    3,
                    "--variant {spec:?}: give NAME|ORB-TOML|REFINE-TOML (either TOML may be empty)"
                );
                variants.push(variant(parts[0], parts[1], parts[2]));
            }
            "--no-criterion" => criterion = false,
            _ => {} // cargo bench's own flags (--bench)
        }
    }
    if variants.is_empty() {
        variants = default_variants();
    }
    for d in &dirs {
        run_dataset(d, &variants);
    }
    if criterion {
        criterion_benches();
    }
}
