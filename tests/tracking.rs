//! Tracking between keyframes: through the real threaded pipeline (exact
//! accounting, small error, both kinds visible), recovery after the lens is
//! covered for a second, a forced keyframe, the keyframe policy's triggers,
//! and no drift over long runs (the 10-minute run is `--ignored`).

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;
use tiltcam::app::appliance::{run_appliance, RunOptions};
use tiltcam::app::config::AppConfig;
use tiltcam::app::DEMO_CONFIG;
use tiltcam::camera::CameraModel;
use tiltcam::geometry::tilt::Tilt;
use tiltcam::measure::chain::{Chain, VisionConfig};
use tiltcam::messages::{Measurement, FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};
use tiltcam::pipeline::{self, PipelineSpec};
use tiltcam::reference::ReferenceKeyframe;
use tiltcam::source::synthetic::profile::TiltProfile;
use tiltcam::source::synthetic::render::Renderer;
use tiltcam::source::synthetic::{LatePolicy, SceneConfig, SyntheticOptions, SyntheticSource};
use tiltcam::telemetry::ErrorStats;

fn demo_config() -> AppConfig {
    AppConfig::parse(DEMO_CONFIG, Path::new("demo.toml")).unwrap()
}

fn scene_reference(_cam: &CameraModel, renderer: &Renderer, vision: &VisionConfig) -> ReferenceKeyframe {
    tiltcam::measure::reference::synthetic_reference(renderer, &vision.orb).unwrap()
}

/// Run the threaded pipeline on a finite synthetic sequence (every frame
/// delivered, so capture seq = frame index + 1); all measurements, in seq order.
fn run_pipeline(
    cfg: &AppConfig,
    profile: TiltProfile,
    opts: SyntheticOptions,
    name: &str,
    during: impl FnOnce(&pipeline::Running),
) -> (Vec<Measurement>, pipeline::PipelineReport) {
    let cam = cfg.camera_model().unwrap();
    let renderer = Arc::new(Renderer::new(&cam, &SceneConfig::default()));
    let reference = Arc::new(scene_reference(&cam, &renderer, &cfg.vision()));
    let source = SyntheticSource::with_renderer(renderer, profile, opts).unwrap();
    let spec = PipelineSpec {
        instance: format!("test-{name}-{}", std::process::id()),
        camera: cam,
        vision: cfg.vision(),
        threads: cfg.threads.clone(),
        rt_policy: cfg.rt.policy,
        budgets: cfg.budgets.budgets(),
    };
    let (tx, rx) = crossbeam::channel::bounded::<Measurement>(4096);
    let running = pipeline::start(&spec, Box::new(source), reference, Some(tx)).unwrap();
    during(&running);
    while !running.capture_done() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let report = running.join().unwrap();
    let mut ms: Vec<Measurement> = rx.try_iter().collect();
    ms.sort_by_key(|m| m.seq);
    (ms, report)
}

#[test]
fn tracking_through_the_threaded_pipeline_accounts_every_frame_and_stays_accurate() {
    let cfg = demo_config();
    assert!(cfg.tracking.enabled, "the demo tracks between keyframes");
    let opts = RunOptions {
        seconds: Some(4.0),
        instance: Some(format!("test-tracking-{}", std::process::id())),
        ..Default::default()
    };
    let run = run_appliance(&cfg, &opts).unwrap();
    let s = &run.summary;
    let f = &s.frames;
    eprintln!("{f:?} rms {:?} kinds {:?} cpu {:?}", s.rms_deg, s.frame_kinds, s.cpu_ms_per_frame);
    assert!(f.balanced(), "captured {} != measured {} + dropped {:?}", f.captured, f.measured, f.dropped);
    assert!(f.measured as f64 >= 0.9 * f.captured as f64, "{f:?}");
    let (key, trk) = (&s.frame_kinds["keyframe"], &s.frame_kinds["tracked"]);
    assert_eq!(key.captured + trk.captured, f.captured, "every captured frame has a kind");
    // At least one keyframe per max_interval_frames, most frames tracked.
    assert!(key.captured >= f.captured / cfg.tracking.max_interval_frames as u64, "{key:?}");
    assert!(trk.captured as f64 >= 0.8 * f.captured as f64, "{trk:?}");
    assert!(trk.valid as f64 >= 0.9 * trk.captured as f64, "{trk:?}");
    assert_eq!(s.valid_but_wrong, 0);
    assert!(s.rms_deg.tilt_x <= 0.05 && s.rms_deg.tilt_y <= 0.05, "rms {:?}", s.rms_deg);
    // Warped templates in rectified windows, 250 grid tracks (the defaults).
    assert!(trk.rms_deg.tilt_x <= 0.01 && trk.rms_deg.tilt_y <= 0.01, "tracked rms {:?}", trk.rms_deg);
    // A tracked frame costs less than a keyframe (undistort + ORB + matching + RANSAC).
    let c = s.cpu_ms_per_frame;
    assert!(c.tracked > 0.0 && c.tracked < c.keyframe, "{c:?}");
    // The same per measured frame over its stages (medians).
    assert!(
        c.tracked_median > 0.0 && c.tracked_median < c.keyframe_median && c.keyframe_median <= c.keyframe_p99,
        "{c:?}"
    );
    // Periodic keyframes are matched near the pose of the frame before (the
    // first one and those after a lost track have no fresh prior).
    assert!(
        s.keyframes_matched >= key.valid && s.keyframes_matched_near_prior * 2 >= s.keyframes_matched,
        "{} of {} keyframes near the prior",
        s.keyframes_matched_near_prior,
        s.keyframes_matched
    );
    let plc = s.plc.as_ref().expect("the simulator link ran");
    assert_eq!(plc.errors + plc.timeouts, 0, "{plc:?}");
}

/// `[tracking] method = "refine"`: the tracked frames measured by the
/// keyframe refiner from the last pose, on sensor frames (only the windows it
/// reads rectified), through the threaded pipeline: every frame accounted,
/// and the tracked frames as accurate as refined keyframes.
#[test]
fn tracked_frames_by_the_refiner_are_as_accurate_as_refined_keyframes() {
    let mut cfg = demo_config();
    cfg.tracking.method = tiltcam::measure::track::TrackMethod::Refine;
    cfg.tracking.sensor_frames = true;
    let opts = RunOptions {
        seconds: Some(4.0),
        instance: Some(format!("test-tracking-refine-{}", std::process::id())),
        ..Default::default()
    };
    let run = run_appliance(&cfg, &opts).unwrap();
    let s = &run.summary;
    let f = &s.frames;
    eprintln!("{f:?} rms {:?} kinds {:?} cpu {:?}", s.rms_deg, s.frame_kinds, s.cpu_ms_per_frame);
    assert!(f.balanced(), "{f:?}");
    let trk = &s.frame_kinds["tracked"];
    assert!(trk.valid as f64 >= 0.9 * trk.captured as f64 && trk.captured as f64 >= 0.8 * f.captured as f64, "{trk:?}");
    assert_eq!(s.valid_but_wrong, 0);
    // The demo profile moves (steps, ramps, vibration).
    assert!(trk.rms_deg.tilt_x <= 0.01 && trk.rms_deg.tilt_y <= 0.01, "tracked rms {:?}", trk.rms_deg);
}

/// The temporal filter (`[pose] filter_window_s = 0.5`) on a static,
/// level platform, tracked frames by the refiner: RMS ≤ 0.002° per axis (the
/// accuracy issue's target).
#[test]
fn the_half_second_filter_on_a_static_platform_reaches_two_thousandths_of_a_degree() {
    let mut cfg = demo_config();
    cfg.source.profile = "level".into();
    cfg.tracking.method = tiltcam::measure::track::TrackMethod::Refine;
    cfg.pose.filter_window_s = 0.5;
    let opts = RunOptions {
        seconds: Some(5.0),
        instance: Some(format!("test-tracking-filter-{}", std::process::id())),
        ..Default::default()
    };
    let run = run_appliance(&cfg, &opts).unwrap();
    let s = &run.summary;
    eprintln!("{:?} rms {:?} max {:?}", s.frames, s.rms_deg, s.max_abs_deg);
    assert!(s.frames.balanced(), "{:?}", s.frames);
    assert!(
        s.valid_with_truth as f64 >= 0.9 * s.frames.captured as f64,
        "{} valid of {}",
        s.valid_with_truth,
        s.frames.captured
    );
    assert!(s.rms_deg.tilt_x <= 0.002 && s.rms_deg.tilt_y <= 0.002, "filtered rms {:?}", s.rms_deg);
}

#[test]
fn after_a_one_second_occlusion_valid_measurements_return_within_two_frames() {
    let cfg = demo_config();
    let fps = 30.0;
    // Frames 0..150 (5 s of the demo profile); the lens is covered from 2.0 s to 3.0 s.
    let (t0, t1) = (2.0, 3.0);
    let opts = SyntheticOptions {
        fps,
        frame_limit: Some(150),
        late_policy: LatePolicy::DeliverAll,
        occlusions: vec![(t0, t1)],
        ..SyntheticOptions::default()
    };
    let (ms, report) = run_pipeline(&cfg, TiltProfile::demo(), opts, "occlusion", |_| {});
    let f = &report.frames;
    eprintln!("{f:?}");
    assert_eq!(f.captured, 150);
    assert!(f.balanced(), "{f:?}");
    let covered = |seq: u64| {
        let t = (seq - 1) as f64 / fps;
        t >= t0 && t < t1
    };
    // During the occlusion every frame comes out as an invalid measurement
    // (a frame dropped before the pose stage too: its marker reaches the pose stage).
    for m in ms.iter().filter(|m| covered(m.seq)) {
        assert!(!m.is_valid(), "frame {} is covered but measured valid: {m:?}", m.seq);
        assert_eq!(m.truth.expect_invalid, 1);
    }
    let n_covered = (1..=150u64).filter(|&s| covered(s)).count() as u64;
    assert!(n_covered >= 29, "{n_covered}");
    let overruns = f.dropped.get("overrun").copied().unwrap_or(0);
    assert!(
        ms.len() as u64 + overruns >= f.captured,
        "{} measurements for {} frames ({overruns} overruns)",
        ms.len(),
        f.captured
    );
    // Every covered frame ended as dropped or invalid: none counts as measured.
    let valid_outside = ms.iter().filter(|m| m.is_valid() && !covered(m.seq)).count() as u64;
    assert_eq!(f.measured, valid_outside, "{f:?}");
    let first_clear = (1..=150u64).find(|&s| !covered(s) && (s - 1) as f64 / fps >= t1).unwrap();
    let first_valid = ms.iter().find(|m| m.seq >= first_clear && m.is_valid()).map(|m| m.seq);
    eprintln!("first clear frame {first_clear}, first valid after it {first_valid:?}");
    let first_valid = first_valid.expect("measurements come back after the occlusion");
    assert!(
        first_valid < first_clear + 2,
        "valid again only at frame {first_valid}, the view cleared at frame {first_clear}"
    );
    // And tracking resumes after it: tracked, valid frames follow.
    let tracked_after =
        ms.iter().filter(|m| m.seq > first_valid && m.kind == FRAME_KIND_TRACKED && m.is_valid()).count();
    assert!(tracked_after >= 20, "only {tracked_after} tracked valid frames after recovery");
    // Before the occlusion, tracking ran too.
    assert!(ms.iter().any(|m| m.seq < 60 && m.kind == FRAME_KIND_TRACKED && m.is_valid()));
}

#[test]
fn a_forced_keyframe_comes_with_the_next_frame() {
    let mut cfg = demo_config();
    cfg.tracking.max_interval_frames = 100_000; // no periodic keyframes: only the first and the forced one
    let opts = SyntheticOptions {
        fps: 30.0,
        frame_limit: Some(75),
        late_policy: LatePolicy::DeliverAll,
        ..SyntheticOptions::default()
    };
    let forced_after = std::cell::Cell::new(0u64);
    let (ms, report) = run_pipeline(&cfg, TiltProfile::static_level(), opts, "force", |running| {
        std::thread::sleep(Duration::from_millis(1300));
        let shared = running.shared();
        // The newest frame measured when the PLC's command arrives.
        forced_after.set(shared.handoffs.latest.newer_than(0).map(|(_, m)| m.seq).unwrap_or(0));
        shared.control.force_keyframe();
    });
    assert!(report.frames.balanced());
    let keys: Vec<u64> = ms.iter().filter(|m| m.kind == FRAME_KIND_KEYFRAME).map(|m| m.seq).collect();
    eprintln!("keyframes {keys:?}, forced after frame {}", forced_after.get());
    assert_eq!(keys[0], 1);
    let f = forced_after.get();
    // Frames captured while the first keyframe was still being measured have
    // no tracks yet (invalid, and no extra keyframe for them).
    let first_valid = ms.iter().find(|m| m.is_valid()).map(|m| m.seq).expect("valid measurements");
    assert!(first_valid <= 10, "first valid measurement only at frame {first_valid}");
    // Before the command only start-up keyframes (a first keyframe dropped as
    // stale on a loaded host is asked for again), then exactly the forced one.
    let (before, after): (Vec<u64>, Vec<u64>) = keys.iter().partition(|&&k| k <= f);
    assert!(before.iter().all(|&k| k <= first_valid), "keyframes after start-up before the command: {keys:?}");
    assert_eq!(after.len(), 1, "one keyframe after the command at frame {f}: {keys:?}");
    assert!(f > 1 && after[0] <= f + 3, "forced after frame {f}, keyframe at {}", after[0]);
    // On a loaded host frames captured after the first keyframe can still
    // reach the track stage before its pose does (seq 2 after keyframe 1):
    // once one frame is tracked, every later one is valid.
    let first_tracked = ms
        .iter()
        .find(|m| m.kind == FRAME_KIND_TRACKED && m.is_valid())
        .map(|m| m.seq)
        .expect("valid tracked measurements");
    assert!(first_tracked <= 10, "first valid tracked measurement only at frame {first_tracked}");
    let late_invalid: Vec<u64> = ms.iter().filter(|m| m.seq > first_tracked && !m.is_valid()).map(|m| m.seq).collect();
    assert!(late_invalid.is_empty(), "invalid after the first tracked one: {late_invalid:?}");
}

/// Render the demo profile at 30 fps and measure it with the tracking chain.
fn chain_run(
    vision: &VisionConfig,
    frames: usize,
    mut each: impl FnMut(usize, &tiltcam::measure::chain::ChainResult, Tilt),
) {
    let cam = CameraModel::study();
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    let reference = Arc::new(scene_reference(&cam, &renderer, vision));
    let mut chain = Chain::new(&cam, reference, vision).unwrap();
    let profile = TiltProfile::demo();
    let mut img = vec![0u8; (cam.width * cam.height) as usize];
    for i in 0..frames {
        let t = i as f64 / 30.0;
        let tilt = profile.at(t);
        renderer.render(&renderer.frame_params(tilt, t, i as u64, 2.0, 1), &mut img);
        let r = chain.measure_next(&img, i as u64 + 1, false).unwrap();
        each(i, &r, tilt);
    }
}

fn kinds_of(vision: &VisionConfig, frames: usize) -> Vec<u8> {
    let mut k = Vec::new();
    chain_run(vision, frames, |_, r, _| k.push(r.kind));
    k
}

#[test]
fn keyframe_policy_interval_and_degradation_triggers() {
    const K: u8 = FRAME_KIND_KEYFRAME;
    const T: u8 = FRAME_KIND_TRACKED;
    // At most every N frames.
    let mut v = VisionConfig::default();
    v.tracking.max_interval_frames = 10;
    let kinds = kinds_of(&v, 40);
    let keys: Vec<usize> = kinds.iter().enumerate().filter(|(_, &k)| k == K).map(|(i, _)| i).collect();
    assert_eq!(keys, vec![0, 10, 20, 30], "{kinds:?}");
    // Each degradation trigger alone: every tracked frame degrades, so the next is a keyframe.
    let alternating: Vec<u8> = (0..12).map(|i| if i % 2 == 0 { K } else { T }).collect();
    for (what, f) in [
        (
            // The grid refuses at the start a min_tracks it cannot reach; seeded
            // from the keyframe's inliers the tracks fall short frame by frame.
            "min_tracks",
            Box::new(|t: &mut tiltcam::measure::track::TrackingConfig| {
                t.seed_points = tiltcam::measure::track::SeedPoints::KeyframeInliers;
                t.min_tracks = 10_000
            }) as Box<dyn Fn(&mut _)>,
        ),
        ("min_spread", Box::new(|t: &mut tiltcam::measure::track::TrackingConfig| t.min_spread = 1.01)),
        ("max_rms_px", Box::new(|t: &mut tiltcam::measure::track::TrackingConfig| t.max_rms_px = 0.0)),
    ] {
        let mut v = VisionConfig::default();
        v.tracking.max_interval_frames = 1000;
        f(&mut v.tracking);
        assert_eq!(kinds_of(&v, 12), alternating, "{what}");
    }
    // Tracking off: every frame a keyframe.
    let mut v = VisionConfig::default();
    v.tracking.enabled = false;
    assert!(kinds_of(&v, 5).iter().all(|&k| k == K));
}

/// Error statistics of the tracked frames over the first and the last third.
fn drift_run(vision: &VisionConfig, frames: usize) -> (ErrorStats, ErrorStats, usize, usize) {
    let (mut first, mut last) = (ErrorStats::default(), ErrorStats::default());
    let (mut keys, mut invalid) = (0, 0);
    chain_run(vision, frames, |i, r, truth| {
        if r.kind == FRAME_KIND_KEYFRAME {
            keys += 1;
            return;
        }
        if !r.outcome.valid {
            invalid += 1;
            return;
        }
        let (ex, ey) = (r.outcome.tilt_x_deg - truth.tilt_x_deg, r.outcome.tilt_y_deg - truth.tilt_y_deg);
        assert!(ex.abs() < 0.2 && ey.abs() < 0.2, "frame {i}: tracked error ({ex}, {ey}) at {truth:?}");
        if i < frames / 3 {
            first.add(ex, ey);
        } else if i >= frames - frames / 3 {
            last.add(ex, ey);
        }
    });
    (first, last, keys, invalid)
}

fn assert_no_drift(frames: usize) {
    // No periodic keyframes at all: only degraded tracks could call one, so
    // the tracks alone must hold the accuracy over the whole run.
    let mut v = VisionConfig::default();
    v.tracking.max_interval_frames = u32::MAX;
    let (first, last, keys, invalid) = drift_run(&v, frames);
    let (f, l) = (first.rms(), last.rms());
    eprintln!("{frames} frames: {keys} keyframes, {invalid} invalid tracked; tracked rms first third {f:?} ({}), last third {l:?} ({})", first.count(), last.count());
    assert!(keys <= frames / 100 + 1, "{keys} keyframes in {frames} frames");
    assert!(first.count() as usize > frames / 4 && last.count() as usize > frames / 4);
    for (a, b) in [(f.tilt_x, l.tilt_x), (f.tilt_y, l.tilt_y)] {
        assert!(b < 0.04, "tracked rms {b}° at the end");
        assert!(b <= 1.5 * a + 0.005, "the error grew from {a}° to {b}°");
    }
}

#[test]
fn tracking_against_the_reference_does_not_drift() {
    assert_no_drift(900); // 30 s of the demo profile (every kind of motion once)
}

/// The 10-minute run at 30 fps (18000 frames), offline through the chain:
/// `cargo test --release --test tracking -- --ignored --nocapture`.
#[test]
#[ignore]
fn ten_minutes_of_tracking_do_not_drift() {
    assert_no_drift(18_000);
}
