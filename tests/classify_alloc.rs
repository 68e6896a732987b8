//! What one classification of a frame allocates (issue 18: the cross-check's
//! inference path is to allocate nothing per check).
//!
//! `Classifier::classify` (SIFT, visual words, the spatial histogram, the
//! MLP) must make no Rust heap allocation once warmed up: a counting global
//! allocator checks that, and as much for the appliance's cross-check per
//! frame (`CrossChecker::check`: the classification, the comparison with the
//! frame's measurement, the counters). OpenCV's SIFT allocates inside C++ (its pyramids),
//! which Rust's allocator never sees; the test re-executes itself with the
//! LD_PRELOAD counter of tests/support/malloc_counter.c and prints those
//! counts per call:
//!
//!     cargo test --release --test classify_alloc -- --nocapture

mod support;
use support::malloc_counter;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measure::classify::classifier::{train_on_all, Classifier, ClassifierModel};
use tiltcam::measure::classify::cross_check::{CrossCheckCounters, CrossChecker};
use tiltcam::measure::classify::crossval::LabelledSet;
use tiltcam::measure::classify::features::{platform_box, ImageFeatures, SiftConfig, SiftExtractor};
use tiltcam::measure::classify::histogram::FeatureKind;
use tiltcam::measure::classify::mlp_train::MlpConfig;
use tiltcam::measure::classify::model_file::{CameraIdentity, DatasetIdentity, MlpInfo, ModelInfo, FORMAT};
use tiltcam::measure::classify::NoProgress;
use tiltcam::messages::{Measurement, Truth};
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn rust_allocs() -> u64 {
    ALLOCS.with(|c| c.get())
}

fn c_counts() -> Option<(u64, u64)> {
    let c = malloc_counter::counts(malloc_counter::counter()?);
    Some((c.allocs + c.reallocs, c.bytes))
}

/// A classifier of the study's camera (spatial 8x8, K = 70, the study's
/// widths), trained on a few rendered frames: what it predicts does not
/// matter here, only that every buffer has its real size.
fn classifier_and_frames() -> (Classifier, Vec<Vec<u8>>) {
    tiltcam::rt::opencv::single_threaded().unwrap();
    let cam = CameraModel::study();
    let scene = SceneConfig::default();
    let r = Renderer::new(&cam, &scene);
    let sift = SiftConfig::default();
    let mut extractor = SiftExtractor::new(sift, cam.width, cam.height).unwrap();
    let (mut frames, mut features, mut labels) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..12u32 {
        let tilt = Tilt { tilt_x_deg: (i % 3) as f64 * 4.0, tilt_y_deg: 0.0, yaw_deg: 0.0 };
        let mut f = vec![0u8; (cam.width * cam.height) as usize];
        r.render(&r.frame_params(tilt, 0.0, i as u64, 2.0, 1), &mut f);
        let mut feat = ImageFeatures::default();
        extractor.extract_into(&f, &mut feat).unwrap();
        frames.push(f);
        features.push(feat);
        labels.push(i % 3);
    }
    let reference = tiltcam::dataset::Reference {
        image: String::new(),
        plane_rvec: scene.plane_rvec,
        plane_tvec: scene.plane_tvec,
        pivot: scene.pivot,
        platform_extent: Some(scene.platform_extent),
    };
    let classes: Vec<String> = ["0", "x+4", "x+8"].iter().map(|s| s.to_string()).collect();
    let set = LabelledSet {
        features,
        labels,
        classes: classes.clone(),
        platform_box: platform_box(&cam, &reference),
        sift_ms: vec![0.0; 12],
    };
    let kind = FeatureKind::Spatial { grid: 8 };
    let mlp_cfg = MlpConfig { max_epochs: 2, ..MlpConfig::default() };
    let (vocabulary, mlp, report) = train_on_all(&set, kind, 70, &mlp_cfg, &mut NoProgress).unwrap();
    let info = ModelInfo {
        format: FORMAT.into(),
        classes,
        features: kind,
        k: 70,
        sift,
        platform_box_px: set.platform_box,
        mlp: MlpInfo { widths: mlp.widths(), config: mlp_cfg, report },
        dataset: DatasetIdentity {
            path: "rendered".into(),
            images: 12,
            truth_sha256: None,
            reference_image_sha256: String::new(),
        },
        camera: CameraIdentity { model: cam, camera_yaml_sha256: String::new() },
        trained_by: "tests/classify_alloc.rs".into(),
    };
    assert_eq!(info.mlp.widths, vec![64 * 70, 140, 280, 540, 3]);
    (Classifier::new(ClassifierModel { info, vocabulary, mlp }, &cam).unwrap(), frames)
}

const CHILD_ENV: &str = "TILTCAM_CLASSIFY_ALLOC_CHILD";
const WARM: usize = 4;
const CALLS: usize = 8;

/// Classify frames after a warm-up; per call: Rust allocations, and (when
/// preloaded) C/C++ allocations and bytes. Then the appliance's whole
/// cross-check per frame (`CrossChecker::check`: classify, compare with the
/// frame's measurement, count): its Rust allocations over as many calls.
fn measure() -> (u64, u64, Option<(f64, f64)>) {
    let (mut c, frames) = classifier_and_frames();
    for f in frames.iter().take(WARM) {
        c.classify(f).unwrap();
    }
    let (r0, c0) = (rust_allocs(), c_counts());
    for i in 0..CALLS {
        let v = c.classify(&frames[i % frames.len()]).unwrap();
        assert!(v.keypoints > 100 && v.class < 3, "{v:?}");
    }
    let (r1, c1) = (rust_allocs(), c_counts());
    let rust = r1 - r0;
    let cxx = c0.zip(c1).map(|((a0, b0), (a1, b1))| {
        ((a1 - a0).saturating_sub(rust) as f64 / CALLS as f64, (b1 - b0) as f64 / CALLS as f64)
    });
    let counters = Arc::new(CrossCheckCounters::default());
    let mut checker = CrossChecker::new(c, counters.clone());
    let truth = Truth { known: 1, tilt_x_deg: 4.0, ..Truth::default() };
    let m = Measurement { tilt_x_deg: 4.02, valid: 1, truth, ..Measurement::default() };
    checker.check(&frames[0], Some(&m)).unwrap();
    let r2 = rust_allocs();
    for i in 0..CALLS {
        checker.check(&frames[i % frames.len()], Some(&m)).unwrap();
    }
    let check = rust_allocs() - r2;
    assert_eq!(counters.report().compared, CALLS as u64 + 1, "{:?}", counters.report());
    (rust, check, cxx)
}

#[test]
fn child() {
    if std::env::var(CHILD_ENV).is_err() {
        return;
    }
    let (rust, _, cxx) = measure();
    let (allocs, bytes) = cxx.expect("the child runs with the counter preloaded");
    println!("CLASSIFY rust={rust} cxx_allocs={allocs:.1} cxx_bytes={bytes:.0}");
}

fn counter_library() -> PathBuf {
    malloc_counter::library(Path::new(env!("CARGO_TARGET_TMPDIR")))
}

#[test]
fn a_classification_makes_no_rust_allocation_and_sifts_allocations_are_counted() {
    let (rust, check, _) = measure();
    assert_eq!(
        rust, 0,
        "Classifier::classify allocated {rust} times on the Rust heap over {CALLS} calls after warming up"
    );
    assert_eq!(check, 0, "CrossChecker::check allocated {check} times on the Rust heap over {CALLS} calls");

    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "child", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, "1")
        .env("LD_PRELOAD", counter_library())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "child failed:\n{text}\n{}", String::from_utf8_lossy(&out.stderr));
    let line = text
        .lines()
        .find_map(|l| l.find("CLASSIFY ").map(|i| &l[i..]))
        .unwrap_or_else(|| panic!("no CLASSIFY line in:\n{text}"));
    println!("per classification, steady state: {line}");
    assert!(line.contains("rust=0 "), "{line}");
}
