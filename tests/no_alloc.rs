//! The per-frame work of every stage (undistort, ORB, match/NMS, pose) makes
//! no Rust heap allocation once warmed up. A counting global allocator counts
//! this thread's allocations around the frames. (Allocations inside OpenCV's
//! C++ code do not go through Rust's allocator; they are measured separately.)

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measure::chain::{Chain, VisionConfig};
use tiltcam::measure::reference::synthetic_reference;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::SceneConfig;

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn allocations() -> u64 {
    ALLOCS.with(|c| c.get())
}

/// The study camera on the synthetic cell, its reference, the chain; and the frame size.
fn synthetic_chain() -> (Renderer, Chain, usize) {
    synthetic_chain_with(&VisionConfig::default())
}

fn synthetic_chain_with(v: &VisionConfig) -> (Renderer, Chain, usize) {
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let reference = Arc::new(synthetic_reference(&renderer, &v.orb).unwrap());
    let chain = Chain::new(&cam, reference, v).unwrap();
    (renderer, chain, (cam.width * cam.height) as usize)
}

#[test]
fn the_measurement_chain_allocates_nothing_per_frame() {
    let (renderer, mut chain, n) = synthetic_chain();
    let frames: Vec<Vec<u8>> = (0..12u64)
        .map(|i| {
            let t = Tilt {
                tilt_x_deg: (i as f64 * 0.7).sin() * 8.0,
                tilt_y_deg: (i as f64 * 0.4).cos() * 6.0,
                yaw_deg: 0.1,
            };
            let mut f = vec![0u8; n];
            renderer.render(&renderer.frame_params(t, i as f64 / 30.0, i, 2.0, 1), &mut f);
            f
        })
        .collect();
    for f in &frames[..4] {
        chain.measure(f, 0).unwrap(); // warm-up: buffers reach their working size
    }
    let before = allocations();
    let mut valid = 0;
    for (i, f) in frames[4..].iter().enumerate() {
        valid += chain.measure(f, i as u64).unwrap().outcome.valid as usize;
    }
    let per_frame = (allocations() - before) as f64 / (frames.len() - 4) as f64;
    assert_eq!(valid, frames.len() - 4, "the frames must be measured for the count to mean anything");
    assert_eq!(per_frame, 0.0, "{per_frame} Rust heap allocations per frame in the chain");
}

#[test]
fn black_and_saturated_frames_are_refused_not_fatal() {
    let (_, mut chain, n) = synthetic_chain();
    for level in [0u8, 255u8] {
        let frame = vec![level; n];
        let r = chain.measure(&frame, 1).expect("a flat frame is a measurement outcome, not an error");
        assert!(!r.outcome.valid, "a flat {level} frame must be invalid");
        assert_eq!(r.features, 0);
    }
}

#[test]
fn the_keyframe_refiner_allocates_nothing_per_call() {
    use tiltcam::measure::refine::{FbCheck, KeyframeRefiner, RefineConfig};
    use tiltcam::messages::Correspondence;
    use tiltcam::messages::MAX_CORRESPONDENCES;
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let v = VisionConfig::default();
    let reference = Arc::new(synthetic_reference(&renderer, &v.orb).unwrap());
    // Seeds (rectified frame, ORB pose) from the unrefined chain.
    let mut chain =
        Chain::with_refine(&cam, reference.clone(), &v, &RefineConfig { enabled: false, ..RefineConfig::default() })
            .unwrap();
    let n = (cam.width * cam.height) as usize;
    // The chain may run on sensor frames (`[orb] sensor_frames`): the refiner wants the whole rectified frame.
    let und = tiltcam::measure::undistort::Undistorter::new(&cam).unwrap();
    let seeds: Vec<(Vec<u8>, tiltcam::geometry::Se3)> = (0..10u64)
        .map(|i| {
            let t = Tilt {
                tilt_x_deg: (i as f64 * 0.9).sin() * 9.0,
                tilt_y_deg: (i as f64 * 0.5).cos() * 7.0,
                yaw_deg: -0.2,
            };
            let mut f = vec![0u8; n];
            renderer.render(&renderer.frame_params(t, i as f64 / 30.0, i, 3.0, 2), &mut f);
            assert!(chain.measure(&f, i).unwrap().outcome.valid, "seed frame {i} must be measured");
            let mut rect = vec![0u8; n];
            und.apply(&f, &mut rect).unwrap();
            (rect, chain.last_pose().unwrap())
        })
        .collect();
    for fb in [FbCheck::Auto, FbCheck::Always] {
        let mut refiner =
            KeyframeRefiner::new(&reference, &cam, &RefineConfig { fb_check: fb, ..RefineConfig::default() }).unwrap();
        let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
        let mut run = |(rect, pose): &(Vec<u8>, tiltcam::geometry::Se3)| {
            let st = refiner.refine(rect, pose, &mut out).unwrap();
            let st = if st.fb_checked { st } else { refiner.check_backward(rect, &mut out).unwrap() };
            assert!(st.tracked >= 100, "{fb:?}: only {} points tracked", st.tracked);
        };
        seeds[..3].iter().for_each(&mut run); // warm-up: buffers reach their working size
        let before = allocations();
        seeds[3..].iter().for_each(&mut run);
        let per_call = (allocations() - before) as f64 / (seeds.len() - 3) as f64;
        assert_eq!(per_call, 0.0, "{fb:?}: {per_call} Rust heap allocations per refinement");
    }
}

/// `TrackingConfig::plain_lk`, a keyframe at least every 30 frames.
fn plain_lk() -> tiltcam::measure::track::TrackingConfig {
    use tiltcam::measure::track::TrackingConfig;
    TrackingConfig { max_interval_frames: 30, ..TrackingConfig::plain_lk() }
}

/// Tracked frames (LK against the reference, then LM from the last pose)
/// allocate nothing either — the full-resolution pass and the retry with
/// the whole pyramid (a 9° jump from the prediction) both.
#[test]
fn tracked_frames_allocate_nothing() {
    use tiltcam::geometry::Se3;
    use tiltcam::measure::track::Tracker;
    use tiltcam::messages::Correspondence;
    use tiltcam::messages::FRAME_KIND_TRACKED;
    use tiltcam::messages::MAX_CORRESPONDENCES;
    use tiltcam::source::synthetic::profile::TiltProfile;
    // The shipped tracking (our LK of warped tiles in per-track rectified
    // boxes, the defaults and rt-config/demo.toml) and plain OpenCV LK in the
    // sensor image with the forward–backward check.
    let plain = VisionConfig { tracking: plain_lk(), ..VisionConfig::default() };
    for (name, v) in [("struct defaults", VisionConfig::default()), ("plain LK", plain)] {
        let (renderer, mut chain, n) = synthetic_chain_with(&v);
        let profile = TiltProfile::demo();
        let frames: Vec<Vec<u8>> = (0..50u64)
            .map(|i| {
                let t = 6.0 + i as f64 / 60.0; // a ramp of the demo profile at 60 fps
                let mut f = vec![0u8; n];
                renderer.render(&renderer.frame_params(profile.at(t), t, i, 2.0, 1), &mut f);
                f
            })
            .collect();
        for (i, f) in frames[..10].iter().enumerate() {
            chain.measure_next(f, i as u64, false).unwrap(); // warm-up: a keyframe seeds, tracked frames follow
        }
        let before = allocations();
        let mut tracked = 0;
        for (i, f) in frames[10..].iter().enumerate() {
            let r = chain.measure_next(f, 10 + i as u64, false).unwrap();
            tracked += (r.kind == FRAME_KIND_TRACKED && r.outcome.valid) as usize;
        }
        let per_frame = (allocations() - before) as f64 / 40.0;
        assert!(
            tracked >= 30,
            "{name}: the sequence must be tracked for the count to mean anything ({tracked} valid tracked frames)"
        );
        assert_eq!(per_frame, 0.0, "{name}: {per_frame} Rust heap allocations per frame of a tracked sequence");
    }
    let (renderer, _, n) = synthetic_chain();

    // The tracker alone, through its retry.
    let cam = CameraModel::study();
    let v = VisionConfig::default();
    let reference = synthetic_reference(&renderer, &v.orb).unwrap();
    let mut tr = Tracker::new(&plain_lk(), &reference, &cam).unwrap();
    let pose = |x: f64| {
        let (r, t) = renderer.pose(&Tilt { tilt_x_deg: x, tilt_y_deg: 0.0, yaw_deg: 0.0 });
        Se3::new(r, t)
    };
    let pairs: Vec<Correspondence> = reference
        .pixels
        .iter()
        .zip(&reference.points)
        .map(|(px, p)| Correspondence { u: px[0], v: px[1], x: p[0], y: p[1], z: p[2], score: 1.0 })
        .collect();
    tr.seed(&pairs, &vec![true; pairs.len()], &pose(0.0), None).unwrap();
    let render = |x: f64| {
        let mut f = vec![0u8; n];
        renderer.render(
            &renderer.frame_params(Tilt { tilt_x_deg: x, tilt_y_deg: 0.0, yaw_deg: 0.0 }, 0.0, 3, 2.0, 1),
            &mut f,
        );
        f
    };
    let (near, far) = (render(0.5), render(9.0));
    let mut out = vec![Correspondence::default(); MAX_CORRESPONDENCES];
    for f in [&near, &far] {
        tr.track(f, &pose(0.0), &mut out).unwrap(); // warm-up of both paths
    }
    let before = allocations();
    let mut retried = 0;
    for _ in 0..3 {
        for f in [&near, &far] {
            retried += tr.track(f, &pose(0.0), &mut out).unwrap().retried as usize;
        }
    }
    assert_eq!(retried, 3, "the 9° jump must take the retry");
    assert_eq!(allocations() - before, 0, "Rust heap allocations in Tracker::track");
}
