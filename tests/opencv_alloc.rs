//! Allocation inside OpenCV, per frame and per stage (issue 7, "nothing
//! allocates in steady state").
//!
//! tests/no_alloc.rs proves zero *Rust* heap allocations per frame; OpenCV's
//! C++ allocations never reach Rust's allocator. Here an LD_PRELOAD counter
//! (tests/support/malloc_counter.c, compiled at test time with `cc`) takes
//! every malloc / calloc / realloc / posix_memalign / free of the process,
//! operator new included (libstdc++'s calls malloc@plt), and this test binary
//! re-executes itself with it preloaded (`TILTCAM_OPENCV_ALLOC_CHILD` selects
//! the child's configuration). The child runs each stage's per-frame call on
//! rendered frames after a warm-up and prints, per call: C/C++ allocations,
//! frees, bytes, the largest request, minor page faults, and the Rust
//! allocator's count over the same window (which must stay 0: then every
//! count is OpenCV's, or the opencv crate's C++ glue).
//!
//!     cargo test --release --test opencv_alloc -- --nocapture
//!
//! prints the tables that docs/latency.md quotes. Set
//! `TILTCAM_MALLOC_TRACE=STAGE` to also get a backtrace of every allocation of
//! one call of that stage (on stderr), to find the call sites.

mod support;

use opencv::core::{self, KeyPoint, Mat, Point2f, Scalar, Size, TermCriteria, ToInputArray, Vector};
use opencv::features2d::{ORB_ScoreType, ORB};
use opencv::prelude::*;
use opencv::{imgproc, video};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::Se3;
use tiltcam::measure::chain::{Chain, VisionConfig};
use tiltcam::measure::orb::OrbExtractor;
use tiltcam::measure::reference::synthetic_reference;
use tiltcam::measure::track::Tracker;
use tiltcam::measure::undistort::Undistorter;
use tiltcam::messages::Correspondence;
use tiltcam::messages::FRAME_KIND_TRACKED;
use tiltcam::messages::{Keypoint, MAX_CORRESPONDENCES, MAX_FEATURES};
use tiltcam::source::synthetic::profile::TiltProfile;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;

const CHILD_ENV: &str = "TILTCAM_OPENCV_ALLOC_CHILD";
const TRACE_ENV: &str = "TILTCAM_MALLOC_TRACE";

// ---------------------------------------------------------------- counters

/// Rust's side: the measuring thread's calls of the global allocator
/// (OpenCV's worker threads are C++ and never call it; the test harness's
/// own thread may, e.g. for its "running over 60 seconds" note, and must not
/// count as the stage's).
struct Counting;

thread_local! {
    static RUST_ALLOCS: Cell<u64> = const { Cell::new(0) };
    static RUST_FREES: Cell<u64> = const { Cell::new(0) };
}

fn bump(c: &'static std::thread::LocalKey<Cell<u64>>) {
    // try_with: a thread being torn down has no TLS left; nothing to count then.
    let _ = c.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        bump(&RUST_ALLOCS);
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        bump(&RUST_ALLOCS);
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        bump(&RUST_FREES);
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        bump(&RUST_ALLOCS);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

use support::malloc_counter::{counter, sym, CCounts, CountsFn, BUCKETS};

type ResetFn = unsafe extern "C" fn();
type TraceFn = unsafe extern "C" fn(i32, i32);

#[derive(Clone, Copy)]
struct Snap {
    c: CCounts,
    rust_allocs: u64,
    rust_frees: u64,
    minflt: i64,
    majflt: i64,
}

fn snap(read: CountsFn) -> Snap {
    let c = support::malloc_counter::counts(read);
    // SAFETY: getrusage writes one struct we own.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    Snap {
        c,
        rust_allocs: RUST_ALLOCS.with(|c| c.get()),
        rust_frees: RUST_FREES.with(|c| c.get()),
        minflt: ru.ru_minflt,
        majflt: ru.ru_majflt,
    }
}

/// One window's difference, C/C++ only (Rust's own calls subtracted).
#[derive(Clone, Copy, Default)]
struct Delta {
    allocs: u64,
    frees: u64,
    reallocs: u64,
    bytes: u64,
    rust_allocs: u64,
    minflt: i64,
    majflt: i64,
}

fn delta(a: &Snap, b: &Snap) -> Delta {
    let rust_allocs = b.rust_allocs - a.rust_allocs;
    let rust_frees = b.rust_frees - a.rust_frees;
    Delta {
        allocs: (b.c.allocs + b.c.reallocs - a.c.allocs - a.c.reallocs).saturating_sub(rust_allocs),
        frees: (b.c.frees - a.c.frees).saturating_sub(rust_frees),
        reallocs: b.c.reallocs - a.c.reallocs,
        bytes: b.c.bytes - a.c.bytes,
        rust_allocs,
        minflt: b.minflt - a.minflt,
        majflt: b.majflt - a.majflt,
    }
}

// ---------------------------------------------------------------- child side

/// Per-call statistics of one measured call site.
#[derive(serde::Serialize, serde::Deserialize, Clone, Debug)]
struct Row {
    config: String,
    stage: String,
    calls: usize,
    allocs_mean: f64,
    allocs_min: u64,
    allocs_max: u64,
    frees_mean: f64,
    reallocs_mean: f64,
    bytes_mean: f64,
    largest: u64,
    minflt_mean: f64,
    minflt_max: i64,
    majflt: i64,
    /// Rust allocator calls over all measured calls (must be 0).
    rust_allocs: u64,
    /// Thread CPU per call, µs (indicative only: this thread, not OpenCV's workers).
    cpu_us_mean: f64,
    /// Minor page faults over the warm-up calls together (0 when not measured).
    warm_minflt: i64,
    /// Allocations per call by size: (upper bound in bytes, count per call).
    sizes: Vec<(u64, f64)>,
}

struct Meter {
    read: CountsFn,
    reset_largest: ResetFn,
    config: String,
    trace: Option<String>,
    rows: Vec<Row>,
}

impl Meter {
    /// `warm` calls first (buffers reach their size), then `n` measured calls,
    /// each on its own: `f(i)` gets the call's index.
    fn measure(&mut self, stage: &str, warm: usize, n: usize, mut f: impl FnMut(usize)) {
        let w0 = snap(self.read);
        for i in 0..warm {
            f(i);
        }
        let warm_minflt = snap(self.read).minflt - w0.minflt;
        let mut d: Vec<Delta> = Vec::with_capacity(n);
        let mut cpu_ns = 0u64;
        let mut sizes = [0u64; BUCKETS];
        // SAFETY: a plain store in the counter library.
        unsafe { (self.reset_largest)() };
        let read = self.read;
        for i in warm..warm + n {
            if i == warm && self.trace.as_deref() == Some(stage) {
                eprintln!("=== trace of one call of {stage}");
                // SAFETY: fd 2 stays open; the counter writes at most 10000 traces.
                unsafe { trace_fn()(2, 10000) };
            }
            let a = snap(read);
            let t0 = tiltcam::rt::thread::current_thread_cpu_time_ns();
            f(i);
            cpu_ns += tiltcam::rt::thread::current_thread_cpu_time_ns() - t0;
            let b = snap(read);
            if i == warm && self.trace.as_deref() == Some(stage) {
                unsafe { trace_fn()(2, 0) };
            }
            for (s, (x, y)) in sizes.iter_mut().zip(b.c.by_size.iter().zip(a.c.by_size.iter())) {
                *s += x - y;
            }
            d.push(delta(&a, &b));
        }
        let largest = snap(read).c.largest;
        let nf = n as f64;
        let mean = |g: fn(&Delta) -> f64| d.iter().map(g).sum::<f64>() / nf;
        let row = Row {
            config: self.config.clone(),
            stage: stage.to_string(),
            calls: n,
            allocs_mean: mean(|x| x.allocs as f64),
            allocs_min: d.iter().map(|x| x.allocs).min().unwrap_or(0),
            allocs_max: d.iter().map(|x| x.allocs).max().unwrap_or(0),
            frees_mean: mean(|x| x.frees as f64),
            reallocs_mean: mean(|x| x.reallocs as f64),
            bytes_mean: mean(|x| x.bytes as f64),
            largest,
            minflt_mean: mean(|x| x.minflt as f64),
            minflt_max: d.iter().map(|x| x.minflt).max().unwrap_or(0),
            majflt: d.iter().map(|x| x.majflt).sum(),
            rust_allocs: d.iter().map(|x| x.rust_allocs).sum(),
            cpu_us_mean: cpu_ns as f64 / 1e3 / nf,
            warm_minflt,
            sizes: sizes.iter().enumerate().filter(|(_, &c)| c > 0).map(|(b, &c)| (1u64 << b, c as f64 / nf)).collect(),
        };
        println!("ALLOC {}", serde_json::to_string(&row).unwrap());
        self.rows.push(row);
    }
}

fn trace_fn() -> TraceFn {
    let p = sym(c"tiltcam_malloc_trace");
    assert!(!p.is_null());
    // SAFETY: malloc_counter.c's function of this signature.
    unsafe { std::mem::transmute::<*mut libc::c_void, TraceFn>(p) }
}

fn meter(config: &str) -> Meter {
    let read = counter().expect("the child runs with the counter preloaded");
    let r = sym(c"tiltcam_malloc_reset_largest");
    assert!(!r.is_null());
    // SAFETY: malloc_counter.c's function of this signature.
    let reset_largest = unsafe { std::mem::transmute::<*mut libc::c_void, ResetFn>(r) };
    Meter { read, reset_largest, config: config.to_string(), trace: std::env::var(TRACE_ENV).ok(), rows: Vec::new() }
}

/// The process-wide settings a configuration names (OpenCV threading,
/// glibc malloc tuning, locked memory), applied before anything is built.
fn apply_config(config: &str) {
    for part in config.split('+') {
        match part {
            // The appliance's setting (src/pipeline/mod.rs).
            "threads1" => core::set_num_threads(1).unwrap(),
            "threads0" => core::set_num_threads(0).unwrap(),
            // OpenCV's own default: as many TBB workers as cores.
            "default" => {}
            "nooptim" => core::set_use_optimized(false).unwrap(),
            // Large blocks from the heap instead of fresh mmaps, and the heap never trimmed.
            "mallopt" => unsafe {
                assert_eq!(libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20), 1);
                assert_eq!(libc::mallopt(libc::M_TRIM_THRESHOLD, 128 << 20), 1);
            },
            // tiltcam's helper (src/rt/memory.rs): no trim, no mmap, 64 MiB of heap touched.
            "prefault" => tiltcam::rt::memory::prefault_heap(64 << 20),
            // As the appliance with `lock_memory = true`.
            "mlock" => {
                assert_eq!(unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) }, 0, "mlockall refused")
            }
            other => panic!("unknown configuration part '{other}'"),
        }
    }
}

struct Scene {
    cam: CameraModel,
    reference: Arc<tiltcam::reference::ReferenceKeyframe>,
    vision: VisionConfig,
    /// The demo profile at 30 fps, as the sensor delivers it.
    frames: Vec<Vec<u8>>,
    poses: Vec<Se3>,
}

fn scene(n: usize) -> Scene {
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let vision = VisionConfig::default();
    let reference = Arc::new(synthetic_reference(&renderer, &vision.orb).unwrap());
    let profile = TiltProfile::demo();
    let npx = (cam.width * cam.height) as usize;
    let mut frames = Vec::with_capacity(n);
    let mut poses = Vec::with_capacity(n);
    for i in 0..n {
        let t = i as f64 / 30.0;
        let tilt = profile.at(t);
        let mut f = vec![0u8; npx];
        renderer.render(&renderer.frame_params(tilt, t, i as u64, 2.0, 1), &mut f);
        frames.push(f);
        let (r, tv) = renderer.pose(&tilt);
        poses.push(Se3::new(r, tv));
    }
    Scene { cam, reference, vision, frames, poses }
}

const WARM: usize = 10;

/// Every stage's per-frame OpenCV work, and the single OpenCV calls inside it.
fn child_stages(config: &str) {
    apply_config(config);
    let s = scene(130);
    let mut m = meter(config);
    let (w, h) = (s.cam.width, s.cam.height);
    let npx = (w * h) as usize;
    let n = s.frames.len() - WARM;
    let nk = 40; // keyframe-heavy calls: fewer frames

    // undistort: Undistorter::apply (remap, CV_16SC2 table, output on our memory).
    let und = Undistorter::new(&s.cam).unwrap();
    let mut rect = vec![0u8; npx];
    m.measure("undistort", WARM, n, |i| und.apply(&s.frames[i], &mut rect).unwrap());
    // A keyframe near a prior pose: only the platform's box (about its size here).
    // SAFETY: rect has w*h bytes, exclusively borrowed for the call.
    m.measure("undistort box (keyframe near a prior)", WARM, n, |i| {
        unsafe { und.apply_box_raw(&s.frames[i], rect.as_mut_ptr(), [48, 0, 656, h]) }.unwrap()
    });
    let rects: Vec<Vec<u8>> = s
        .frames
        .iter()
        .map(|f| {
            let mut r = vec![0u8; npx];
            und.apply(f, &mut r).unwrap();
            r
        })
        .collect();

    // orb: OrbExtractor::extract (detect, grid spread, compute).
    let mut orb = OrbExtractor::new(&s.vision.orb).unwrap();
    let mut kps = vec![Keypoint::default(); MAX_FEATURES];
    let mut desc = vec![[0u8; 32]; MAX_FEATURES];
    // The extractor reads OpenCV's keypoints in place (it checks their layout when built).
    let mut n_out = 0usize;
    m.measure("orb", WARM, nk, |i| {
        n_out = orb.extract(&rects[i], w, h, &mut kps, &mut desc).unwrap();
    });
    assert!(n_out >= s.vision.orb.max_features / 2, "the extractor must keep features ({n_out})");

    // track: Tracker::track (sensor frames, against the reference), seeded
    // from a keyframe's pairs at the true pose, predicted from the previous
    // frame's true pose, as the appliance predicts from the last measured one.
    let mut chain = Chain::new(&s.cam, s.reference.clone(), &s.vision).unwrap();
    chain.measure(&s.frames[0], 0).unwrap();
    let seed_pairs: Vec<Correspondence> = chain.last_pairs().to_vec();
    let all = vec![true; seed_pairs.len()];
    let mut tracker = Tracker::new(&s.vision.tracking, &s.reference, &s.cam).unwrap();
    tracker.seed(&seed_pairs, &all, &s.poses[0], None).unwrap();
    let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
    let mut tracked_ok = 0usize;
    m.measure("track", WARM, n, |i| {
        let j = i.max(1);
        let st = tracker.track(&s.frames[j], &s.poses[j - 1], &mut out).unwrap();
        tracked_ok += (st.tracked >= s.vision.tracking.min_tracks) as usize;
    });
    assert!(
        tracked_ok * 10 >= n * 9,
        "the tracker must really track for its count to mean anything ({tracked_ok}/{n})"
    );

    // The whole chain: every frame a keyframe (Chain::measure, what eval runs) …
    let mut chain = Chain::new(&s.cam, s.reference.clone(), &s.vision).unwrap();
    let mut valid = 0usize;
    m.measure("chain keyframe (measure)", WARM, nk, |i| {
        valid += chain.measure(&s.frames[i], i as u64).unwrap().outcome.valid as usize
    });
    assert_eq!(valid, WARM + nk, "every keyframe must be measured");
    // … and the sequence with tracking (Chain::measure_next), split by kind.
    // The warm-up ends on a forced keyframe: one near a fresh prior pose,
    // whose lighter refinement (`[refine] prior_points`) allocates its
    // buffers on first use, as the first frames do theirs.
    let warm_force = |i: usize| i == WARM - 1;
    let mut chain = Chain::new(&s.cam, s.reference.clone(), &s.vision).unwrap();
    for (i, f) in s.frames[..WARM].iter().enumerate() {
        chain.measure_next(f, i as u64, warm_force(i)).unwrap();
    }
    let mut kinds = vec![0u8; s.frames.len()];
    // Measured twice over the same frames by kind: once to learn each
    // frame's kind, once to measure (a fresh chain is deterministic).
    {
        let mut c2 = Chain::new(&s.cam, s.reference.clone(), &s.vision).unwrap();
        for (i, f) in s.frames.iter().enumerate() {
            kinds[i] = c2.measure_next(f, i as u64, warm_force(i)).unwrap().kind;
        }
    }
    let tracked: Vec<usize> = (WARM..s.frames.len()).filter(|&i| kinds[i] == FRAME_KIND_TRACKED).collect();
    let keyed: Vec<usize> = (WARM..s.frames.len()).filter(|&i| kinds[i] != FRAME_KIND_TRACKED).collect();
    assert!(
        tracked.len() > n / 2 && !keyed.is_empty(),
        "the sequence must hold keyframes and tracked frames ({} / {})",
        keyed.len(),
        tracked.len()
    );
    let mut per_frame: Vec<Delta> = Vec::with_capacity(s.frames.len());
    let read = m.read;
    for (i, (frame, &kind)) in s.frames.iter().zip(&kinds).enumerate().skip(WARM) {
        let a = snap(read);
        let r = chain.measure_next(frame, i as u64, false).unwrap();
        let b = snap(read);
        assert_eq!(r.kind, kind, "the chain must take the same path on the same frames");
        per_frame.push(delta(&a, &b));
    }
    for (name, idx) in [("chain tracked frame (measure_next)", &tracked), ("chain keyframe (measure_next)", &keyed)] {
        let d: Vec<Delta> = idx.iter().map(|&i| per_frame[i - WARM]).collect();
        m.rows.push(summarize(config, name, &d));
    }

    // ---- the single OpenCV calls inside the stages, with the stages' parameters

    // The opencv crate's glue: every cv::Mat the Rust side makes is a C++ heap
    // object, and every array argument a heap-allocated _InputArray/_OutputArray.
    m.measure("glue: Mat::new_rows_cols_with_data (a header on our bytes)", WARM, n, |i| {
        let mat = Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &s.frames[i]).unwrap();
        std::hint::black_box(&mat);
    });
    let held = Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &s.frames[0]).unwrap();
    m.measure("glue: one array argument (_InputArray of a Mat)", WARM, n, |_| {
        let ia = held.input_array().unwrap();
        std::hint::black_box(&ia);
    });

    m.measure("glue: core::no_array()", WARM, n, |_| {
        std::hint::black_box(core::no_array());
    });

    // remap as Undistorter::apply calls it, minus the two Mat headers.
    let k = Mat::from_slice_2d(&[[s.cam.fx, 0.0, s.cam.cx], [0.0, s.cam.fy, s.cam.cy], [0.0, 0.0, 1.0]]).unwrap();
    let dist = Mat::from_slice(&s.cam.dist).unwrap();
    let (mut map1, mut map2) = (Mat::default(), Mat::default());
    opencv::calib3d::init_undistort_rectify_map(
        &k,
        &dist,
        &core::no_array(),
        &k,
        Size::new(w as i32, h as i32),
        core::CV_16SC2,
        &mut map1,
        &mut map2,
    )
    .unwrap();
    let srcs: Vec<_> =
        s.frames.iter().map(|f| Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, f).unwrap()).collect();
    let mut rect_buf = vec![0u8; npx];
    // SAFETY: rect_buf outlives the header and is not otherwise used meanwhile.
    let mut dst = unsafe {
        Mat::new_rows_cols_with_data_unsafe(
            h as i32,
            w as i32,
            core::CV_8UC1,
            rect_buf.as_mut_ptr().cast(),
            core::Mat_AUTO_STEP,
        )
        .unwrap()
    };
    m.measure("cv::remap (16SC2 map, headers held)", WARM, n, |i| {
        imgproc::remap(
            &srcs[i],
            &mut dst,
            &map1,
            &map2,
            imgproc::INTER_LINEAR,
            core::BORDER_CONSTANT,
            Scalar::all(0.0),
        )
        .unwrap();
    });
    let (mut fx, mut fy) = (Mat::default(), Mat::default());
    opencv::calib3d::init_undistort_rectify_map(
        &k,
        &dist,
        &core::no_array(),
        &k,
        Size::new(w as i32, h as i32),
        core::CV_32FC1,
        &mut fx,
        &mut fy,
    )
    .unwrap();
    m.measure("cv::remap (32FC1 maps, headers held)", WARM, n, |i| {
        imgproc::remap(&srcs[i], &mut dst, &fx, &fy, imgproc::INTER_LINEAR, core::BORDER_CONSTANT, Scalar::all(0.0))
            .unwrap();
    });
    drop(dst);

    // ORB as OrbExtractor builds it: 1800 candidates, 1 level, Harris.
    let oc = &s.vision.orb;
    let mut det = ORB::create(
        (oc.max_features * oc.oversample) as i32,
        oc.scale_factor,
        oc.levels,
        31,
        0,
        2,
        ORB_ScoreType::HARRIS_SCORE,
        31,
        oc.fast_threshold,
    )
    .unwrap();
    let rect_mats: Vec<_> =
        rects.iter().map(|r| Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, r).unwrap()).collect();
    let mut cands: Vector<KeyPoint> = Vector::with_capacity(4096);
    let mut kept: Vector<KeyPoint> = Vector::with_capacity(oc.max_features);
    let mut descriptors = Mat::default();
    m.measure("cv::ORB::detect (1800, 1 level)", WARM, nk, |i| {
        cands.clear();
        det.detect(&rect_mats[i], &mut cands, &core::no_array()).unwrap();
    });
    // compute's output keypoints are its input minus the border ones: fed
    // back, the set is stable, and nothing is copied inside the window.
    for j in 0..cands.len().min(oc.max_features) {
        kept.push(cands.get(j).unwrap());
    }
    m.measure("cv::ORB::compute (600 keypoints)", WARM, nk, |i| {
        det.compute(&rect_mats[i], &mut kept, &mut descriptors).unwrap();
    });
    let mut one = ORB::create(
        oc.max_features as i32,
        oc.scale_factor,
        oc.levels,
        31,
        0,
        2,
        ORB_ScoreType::HARRIS_SCORE,
        31,
        oc.fast_threshold,
    )
    .unwrap();
    m.measure("cv::ORB::detectAndCompute (600, 1 level, one call)", WARM, nk, |i| {
        cands.clear();
        one.detect_and_compute(&rect_mats[i], &core::no_array(), &mut cands, &mut descriptors, false).unwrap();
    });
    let mut study = ORB::create(1000, 1.2, 8, 31, 0, 2, ORB_ScoreType::HARRIS_SCORE, 31, 20).unwrap();
    m.measure("cv::ORB::detectAndCompute (the study's: 1000, 8 levels)", WARM, nk, |i| {
        cands.clear();
        study.detect_and_compute(&rect_mats[i], &core::no_array(), &mut cands, &mut descriptors, false).unwrap();
    });

    // LK as Tracker::track calls it (window 9, 2 levels above full size, 120 points).
    let tc = &s.vision.tracking;
    let win = Size::new(tc.window_px, tc.window_px);
    let levels = tc.pyramid_levels;
    let ref_mat = Mat::new_rows_cols_with_data::<u8>(h as i32, w as i32, &s.reference.image).unwrap();
    let mut ref_pyr: Vector<Mat> = Vector::new();
    video::build_optical_flow_pyramid(
        &ref_mat,
        &mut ref_pyr,
        win,
        levels,
        true,
        core::BORDER_REFLECT_101,
        core::BORDER_CONSTANT,
        true,
    )
    .unwrap();
    let mut adjusted = Mat::default();
    m.measure("cv::Mat::convertTo (gain/offset, into a held Mat)", WARM, n, |i| {
        rect_mats[i].convert_to(&mut adjusted, core::CV_8U, 1.0 / 1.05, -2.0).unwrap();
    });
    let mut frame_pyr: Vector<Mat> = Vector::new();
    m.measure("cv::buildOpticalFlowPyramid (frame, no derivatives, held vector)", WARM, n, |i| {
        video::build_optical_flow_pyramid(
            &rect_mats[i],
            &mut frame_pyr,
            win,
            levels,
            false,
            core::BORDER_REFLECT_101,
            core::BORDER_CONSTANT,
            true,
        )
        .unwrap();
    });
    let mut frame_pyr_d: Vector<Mat> = Vector::new();
    m.measure("cv::buildOpticalFlowPyramid (frame, with derivatives)", WARM, n, |i| {
        video::build_optical_flow_pyramid(
            &rect_mats[i],
            &mut frame_pyr_d,
            win,
            levels,
            true,
            core::BORDER_REFLECT_101,
            core::BORDER_CONSTANT,
            true,
        )
        .unwrap();
    });
    let npts = tc.max_tracks.min(s.reference.pixels.len());
    let mut p0: Vector<Point2f> = Vector::with_capacity(npts);
    for p in &s.reference.pixels[..npts] {
        p0.push(Point2f::new(p[0], p[1]));
    }
    let (mut p1, mut pb) = (p0.clone(), p0.clone());
    // In place: Vector::clone would allocate a new std::vector inside the window.
    fn copy_points(from: &Vector<Point2f>, to: &mut Vector<Point2f>) {
        for j in 0..from.len() {
            to.set(j, from.get(j).unwrap()).unwrap();
        }
    }
    let (mut st, mut stb): (Vector<u8>, Vector<u8>) = (Vector::with_capacity(npts), Vector::with_capacity(npts));
    let (mut er, mut erb): (Vector<f32>, Vector<f32>) = (Vector::with_capacity(npts), Vector::with_capacity(npts));
    let crit =
        TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, tc.max_iterations, tc.epsilon_px).unwrap();
    video::build_optical_flow_pyramid(
        &rect_mats[1],
        &mut frame_pyr,
        win,
        levels,
        false,
        core::BORDER_REFLECT_101,
        core::BORDER_CONSTANT,
        true,
    )
    .unwrap();
    video::build_optical_flow_pyramid(
        &rect_mats[1],
        &mut frame_pyr_d,
        win,
        levels,
        true,
        core::BORDER_REFLECT_101,
        core::BORDER_CONSTANT,
        true,
    )
    .unwrap();
    m.measure("cv::calcOpticalFlowPyrLK forward (template pyramid with derivatives)", WARM, n, |_| {
        copy_points(&p0, &mut p1);
        video::calc_optical_flow_pyr_lk(
            &ref_pyr,
            &frame_pyr,
            &p0,
            &mut p1,
            &mut st,
            &mut er,
            win,
            levels,
            crit,
            video::OPTFLOW_USE_INITIAL_FLOW,
            1e-4,
        )
        .unwrap();
    });
    // With derivatives in the frame's pyramid, the forward pass takes it as its next image as well.
    m.measure("cv::calcOpticalFlowPyrLK forward (next = frame pyramid with derivatives)", WARM, n, |_| {
        copy_points(&p0, &mut p1);
        video::calc_optical_flow_pyr_lk(
            &ref_pyr,
            &frame_pyr_d,
            &p0,
            &mut p1,
            &mut st,
            &mut er,
            win,
            levels,
            crit,
            video::OPTFLOW_USE_INITIAL_FLOW,
            1e-4,
        )
        .unwrap();
    });
    // Same tracks either way (the proposal changes allocations, not results).
    let mut q1 = p0.clone();
    let (mut qs, mut qe): (Vector<u8>, Vector<f32>) = (Vector::new(), Vector::new());
    video::calc_optical_flow_pyr_lk(
        &ref_pyr,
        &frame_pyr,
        &p0,
        &mut q1,
        &mut qs,
        &mut qe,
        win,
        levels,
        crit,
        video::OPTFLOW_USE_INITIAL_FLOW,
        1e-4,
    )
    .unwrap();
    copy_points(&p0, &mut p1);
    video::calc_optical_flow_pyr_lk(
        &ref_pyr,
        &frame_pyr_d,
        &p0,
        &mut p1,
        &mut st,
        &mut er,
        win,
        levels,
        crit,
        video::OPTFLOW_USE_INITIAL_FLOW,
        1e-4,
    )
    .unwrap();
    for j in 0..p0.len() {
        let (a, b) = (q1.get(j).unwrap(), p1.get(j).unwrap());
        assert!(
            qs.get(j).unwrap() == st.get(j).unwrap() && (a.x - b.x).abs() < 1e-3 && (a.y - b.y).abs() < 1e-3,
            "LK differs with derivatives in the next pyramid at point {j}"
        );
    }
    // The object calcOpticalFlowPyrLK creates on every call, held instead.
    let mut lk =
        video::SparsePyrLKOpticalFlow::create(win, levels, crit, video::OPTFLOW_USE_INITIAL_FLOW, 1e-4).unwrap();
    m.measure("cv::SparsePyrLKOpticalFlow::calc forward (object held)", WARM, n, |_| {
        copy_points(&p0, &mut p1);
        lk.calc(&ref_pyr, &frame_pyr, &p0, &mut p1, &mut st, &mut er).unwrap();
    });
    m.measure("cv::calcOpticalFlowPyrLK backward (template = frame pyramid, no derivatives)", WARM, n, |_| {
        copy_points(&p0, &mut pb);
        video::calc_optical_flow_pyr_lk(
            &frame_pyr,
            &ref_pyr,
            &p1,
            &mut pb,
            &mut stb,
            &mut erb,
            win,
            levels,
            crit,
            video::OPTFLOW_USE_INITIAL_FLOW,
            1e-4,
        )
        .unwrap();
    });
    m.measure("cv::calcOpticalFlowPyrLK backward (frame pyramid with derivatives)", WARM, n, |_| {
        copy_points(&p0, &mut pb);
        video::calc_optical_flow_pyr_lk(
            &frame_pyr_d,
            &ref_pyr,
            &p1,
            &mut pb,
            &mut stb,
            &mut erb,
            win,
            levels,
            crit,
            video::OPTFLOW_USE_INITIAL_FLOW,
            1e-4,
        )
        .unwrap();
    });
}

fn summarize(config: &str, stage: &str, d: &[Delta]) -> Row {
    let nf = d.len().max(1) as f64;
    let mean = |g: fn(&Delta) -> f64| d.iter().map(g).sum::<f64>() / nf;
    let row = Row {
        config: config.to_string(),
        stage: stage.to_string(),
        calls: d.len(),
        allocs_mean: mean(|x| x.allocs as f64),
        allocs_min: d.iter().map(|x| x.allocs).min().unwrap_or(0),
        allocs_max: d.iter().map(|x| x.allocs).max().unwrap_or(0),
        frees_mean: mean(|x| x.frees as f64),
        reallocs_mean: mean(|x| x.reallocs as f64),
        bytes_mean: mean(|x| x.bytes as f64),
        largest: 0,
        minflt_mean: mean(|x| x.minflt as f64),
        minflt_max: d.iter().map(|x| x.minflt).max().unwrap_or(0),
        majflt: d.iter().map(|x| x.majflt).sum(),
        rust_allocs: d.iter().map(|x| x.rust_allocs).sum(),
        cpu_us_mean: 0.0,
        warm_minflt: 0,
        sizes: Vec::new(),
    };
    println!("ALLOC {}", serde_json::to_string(&row).unwrap());
    row
}

/// The counter's own check, in the preloaded child: known allocating calls
/// are counted with their sizes, and a window with no call counts nothing.
fn child_selfcheck() {
    let read = counter().expect("preloaded: the counter must be found with dlsym");
    // Nothing between two reads.
    let (a, b) = (snap(read), snap(read));
    assert_eq!(delta(&a, &b).allocs, 0, "an empty window must count 0");
    // std::vector::reserve → libstdc++ operator new → malloc.
    let a = snap(read);
    let v: Vector<KeyPoint> = Vector::with_capacity(1000);
    let b = snap(read);
    let d = delta(&a, &b);
    println!("SELFCHECK vector_reserve allocs={} bytes={} rust={}", d.allocs, d.bytes, d.rust_allocs);
    assert!(
        d.allocs >= 1 && d.bytes >= 1000 * std::mem::size_of::<KeyPoint>() as u64,
        "operator new (std::vector<KeyPoint>::reserve) not counted: {} allocs {} bytes",
        d.allocs,
        d.bytes
    );
    assert_eq!(d.rust_allocs, 0);
    drop(v);
    // cv::Mat data → cv::fastMalloc → posix_memalign.
    let a = snap(read);
    let mat = Mat::new_rows_cols_with_default(1000, 1000, core::CV_8U, Scalar::all(0.0)).unwrap();
    let b = snap(read);
    let d = delta(&a, &b);
    println!(
        "SELFCHECK mat_1000x1000 allocs={} bytes={} largest_bucket_hit={}",
        d.allocs,
        d.bytes,
        b.c.by_size[20] > a.c.by_size[20]
    );
    assert!(
        d.allocs >= 1 && d.bytes >= 1_000_000,
        "cv::fastMalloc (posix_memalign) not counted: {} allocs {} bytes",
        d.allocs,
        d.bytes
    );
    drop(mat);
    let a = snap(read);
    // Rust's own allocation goes through malloc too: counted by both, subtracted.
    let r: Vec<u8> = Vec::with_capacity(4096);
    let b = snap(read);
    std::hint::black_box(&r);
    let d = delta(&a, &b);
    println!(
        "SELFCHECK rust_vec c_allocs={} rust_allocs={} c_raw={}",
        d.allocs,
        d.rust_allocs,
        b.c.allocs - a.c.allocs
    );
    assert_eq!(d.rust_allocs, 1);
    assert_eq!(b.c.allocs - a.c.allocs, 1, "Rust's System allocator must reach the preloaded malloc");
    assert_eq!(d.allocs, 0, "after subtracting Rust's own call nothing is left");
    println!("SELFCHECK ok");
}

/// The child's entry: a test that does nothing unless re-executed with CHILD_ENV.
#[test]
fn child() {
    let Ok(mode) = std::env::var(CHILD_ENV) else { return };
    if mode == "selfcheck" {
        child_selfcheck();
    } else if mode == "absent" {
        assert!(counter().is_none(), "not preloaded: tiltcam_malloc_counts must be absent");
        println!("SELFCHECK absent ok");
    } else {
        child_stages(&mode);
    }
}

// ---------------------------------------------------------------- parent side

/// Compile the counter into the test's scratch directory (once per process).
fn counter_library() -> PathBuf {
    support::malloc_counter::library(Path::new(env!("CARGO_TARGET_TMPDIR")))
}

fn run_child(mode: &str, preload: bool) -> String {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args(["--exact", "child", "--nocapture", "--test-threads=1"]).env(CHILD_ENV, mode);
    if preload {
        cmd.env("LD_PRELOAD", counter_library());
    } else {
        cmd.env_remove("LD_PRELOAD");
    }
    let out = cmd.output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "child '{mode}' failed:\n{text}\n{}", String::from_utf8_lossy(&out.stderr));
    text
}

fn rows(text: &str) -> Vec<Row> {
    // The harness may print "test child ... " on the line the first row starts.
    text.lines()
        .filter_map(|l| l.find("ALLOC {").map(|i| &l[i + 6..]))
        .map(|j| serde_json::from_str(j).unwrap())
        .collect()
}

#[test]
fn the_counter_is_absent_without_preload() {
    assert!(counter().is_none(), "this process was started without LD_PRELOAD");
    assert!(run_child("absent", false).contains("SELFCHECK absent ok"));
}

#[test]
fn the_preloaded_counter_counts_cxx_allocations() {
    let text = run_child("selfcheck", true);
    assert!(text.contains("SELFCHECK ok"), "{text}");
}

fn fmt_bytes(b: f64) -> String {
    if b >= 1e6 {
        format!("{:.2} MB", b / 1e6)
    } else if b >= 1e3 {
        format!("{:.1} kB", b / 1e3)
    } else {
        format!("{b:.0} B")
    }
}

/// The per-stage table, printed for docs/latency.md; asserts what must hold
/// whatever OpenCV version: the Rust side stays at zero, and the counter sees
/// OpenCV's allocations where they are known to happen.
#[test]
fn opencv_allocations_per_stage() {
    let configs = [
        "threads1",
        "default",
        "threads0",
        "threads1+nooptim",
        "threads1+mallopt",
        "threads1+prefault",
        "threads1+mlock",
        "threads1+mlock+prefault",
    ];
    let mut all: BTreeMap<String, Vec<Row>> = BTreeMap::new();
    for c in configs {
        all.insert(c.to_string(), rows(&run_child(c, true)));
    }
    let main = &all["threads1"];
    println!("\nOpenCV (C/C++) allocations per call, steady state, set_num_threads(1) as in the appliance:");
    println!(
        "{:<78} {:>6} {:>10} {:>8} {:>12} {:>11} {:>9} {:>9}",
        "call", "calls", "allocs", "frees", "bytes", "largest", "minflt", "cpu_us"
    );
    for r in main {
        println!(
            "{:<78} {:>6} {:>5.1} {:>4} {:>8.1} {:>12} {:>11} {:>9.1} {:>9}",
            r.stage,
            r.calls,
            r.allocs_mean,
            if r.allocs_min == r.allocs_max {
                format!("={}", r.allocs_min)
            } else {
                format!("{}-{}", r.allocs_min, r.allocs_max)
            },
            r.frees_mean,
            fmt_bytes(r.bytes_mean),
            if r.largest > 0 { fmt_bytes(r.largest as f64) } else { "-".into() },
            r.minflt_mean,
            if r.cpu_us_mean > 0.0 { format!("{:.0}", r.cpu_us_mean) } else { "-".into() }
        );
    }
    println!("\nallocations by size per call (upper bound of the size class: count):");
    for r in main.iter().filter(|r| !r.sizes.is_empty()) {
        let s: Vec<String> = r.sizes.iter().map(|(b, c)| format!("<{}: {c:.1}", fmt_bytes(*b as f64))).collect();
        println!("  {:<76} {}", r.stage, s.join("  "));
    }
    let stages = [
        "undistort",
        "undistort box (keyframe near a prior)",
        "orb",
        "track",
        "chain keyframe (measure)",
        "chain tracked frame (measure_next)",
        "chain keyframe (measure_next)",
    ];
    println!("\nper stage and configuration: allocations / minor page faults per call, steady state / minor faults over the 10 warm-up calls");
    print!("{:<36}", "stage");
    for c in configs {
        print!(" {:>24}", c);
    }
    println!();
    for st in stages {
        print!("{st:<36}");
        for c in configs {
            let r = all[c].iter().find(|r| r.stage == st).unwrap_or_else(|| panic!("{c}: no row for {st}"));
            print!(" {:>24}", format!("{:.1} / {:.1} / {}", r.allocs_mean, r.minflt_mean, r.warm_minflt));
        }
        println!();
    }

    for (c, rs) in &all {
        for st in stages {
            assert!(rs.iter().any(|r| r.stage == st), "{c}: stage {st} not measured");
        }
        for r in rs {
            assert_eq!(
                r.rust_allocs, 0,
                "{c}: {}: the Rust side allocated {} times: the window is not all OpenCV",
                r.stage, r.rust_allocs
            );
            assert!(r.calls > 0);
        }
    }
    let get = |st: &str| main.iter().find(|r| r.stage == st).unwrap();
    // The known allocations: ORB's pyramid is a local Mat of detectAndCompute
    // (at least the 744x436 bordered copy of the image per call), and each
    // Mat the Rust glue makes is a C++ object.
    let (orb, detect) = (get("orb"), get("cv::ORB::detect (1800, 1 level)"));
    assert!(detect.allocs_min >= 1 && detect.largest >= 700 * 396, "ORB's per-call pyramid not seen: {detect:?}");
    assert!(orb.allocs_mean >= detect.allocs_mean, "the ORB stage runs detect and more");
    assert!(
        get("glue: Mat::new_rows_cols_with_data (a header on our bytes)").allocs_min >= 1,
        "a cv::Mat header is a C++ allocation"
    );
    assert!(get("chain keyframe (measure)").allocs_mean >= orb.allocs_mean, "the keyframe chain runs the ORB stage");
    // Frees balance allocations in steady state (nothing grows per frame).
    for r in main {
        assert!(
            (r.allocs_mean - r.frees_mean).abs() <= 1.0,
            "{}: {} allocs vs {} frees per call: something accumulates",
            r.stage,
            r.allocs_mean,
            r.frees_mean
        );
    }
}
