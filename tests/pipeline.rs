//! The real threaded pipeline (pinned stage threads, iceoryx2 links, the PLC
//! writer and the built-in PLC simulator over loopback) on the synthetic
//! camera for a few seconds: every frame is accounted for, the measured tilt
//! follows the truth, and the PLC holds what was measured.

use std::path::Path;
use tiltcam::app::appliance::{run_appliance, RunOptions};
use tiltcam::app::config::AppConfig;
use tiltcam::app::DEMO_CONFIG;

#[test]
fn synthetic_run_accounts_every_frame_and_measures_the_tilt() {
    let cfg = AppConfig::parse(DEMO_CONFIG, Path::new("demo.toml")).unwrap();
    let opts = RunOptions {
        seconds: Some(4.0),
        instance: Some(format!("test-pipeline-{}", std::process::id())),
        ..Default::default()
    };
    let run = run_appliance(&cfg, &opts).unwrap();
    let s = &run.summary;
    let f = &s.frames;
    eprintln!("{:?} rms {:?} max {:?} e2e {:?}", f, s.rms_deg, s.max_abs_deg, s.e2e_us);
    assert!(f.captured >= 60, "only {} frames in 4 s at 30 fps", f.captured);
    assert!(f.balanced(), "captured {} != measured {} + dropped {:?}", f.captured, f.measured, f.dropped);
    // Drops may happen on a loaded test machine, but most frames must be measured.
    assert!(f.measured as f64 >= 0.9 * f.captured as f64, "{f:?}");
    assert_eq!(s.valid_but_wrong, 0);
    assert!(s.rms_deg.tilt_x <= 0.1 && s.rms_deg.tilt_y <= 0.1, "rms {:?}", s.rms_deg);
    let plc = s.plc.as_ref().expect("the simulator link ran");
    assert_eq!(plc.errors + plc.timeouts, 0, "{plc:?}");
    let got = plc.received.as_ref().expect("the simulator holds a block");
    assert!(got.writes_received >= f.measured, "{got:?}");
    // The writer's heartbeat is +1 per write, and the PLC saw every write.
    assert_eq!(got.heartbeat as u64, plc.writes % 65536, "{got:?} vs {} writes", plc.writes);
    assert_eq!(got.frame_seq as u64, f.captured, "the PLC holds the last frame");
    assert!(s.e2e_us.count > 0 && s.e2e_us.p50 > 0);
    // A healthy run raises no alarm (neither at start-up nor at the end), but
    // running best-effort (alarm 60, where the host refuses real-time).
    let raised: Vec<_> = run.supervisor.faults.iter().filter(|f| f.alarm != "realtime_unavailable").collect();
    assert!(raised.is_empty(), "{raised:?}");
    assert_eq!(run.supervisor.faults.len() - raised.len(), s.best_effort as usize, "{:?}", run.supervisor.faults);
    assert!(run.supervisor.checks > 100, "the supervisor looked only {} times", run.supervisor.checks);
}

/// A stage whose loop fails mid-run (here an injected error in each stage in
/// turn) is loud and fast: it is named as the failed stage, the watchdog's
/// verdict is stage_failed, every other stage stops, and the pipeline ends
/// with the error (no hang) well within a second.
#[test]
fn a_stage_that_fails_mid_run_stops_the_pipeline_with_its_error() {
    use std::sync::Arc;
    use std::time::{Duration, Instant};
    use tiltcam::messages::{AlarmCode, StageId};
    use tiltcam::pipeline::{self, PipelineSpec};
    use tiltcam::source::synthetic::profile::TiltProfile;
    use tiltcam::source::synthetic::render::Renderer;
    use tiltcam::source::synthetic::{SceneConfig, SyntheticOptions, SyntheticSource};
    use tiltcam::supervisor::watchdog::Watchdog;

    let cfg = AppConfig::parse(DEMO_CONFIG, Path::new("demo.toml")).unwrap();
    let cam = cfg.camera_model().unwrap();
    let renderer = Arc::new(Renderer::new(&cam, &SceneConfig::default()));
    let reference = Arc::new(tiltcam::measure::reference::synthetic_reference(&renderer, &cfg.vision().orb).unwrap());
    for stage in [StageId::Undistort, StageId::Orb, StageId::Match, StageId::Track, StageId::Pose] {
        let source =
            SyntheticSource::with_renderer(renderer.clone(), TiltProfile::static_level(), SyntheticOptions::default())
                .unwrap();
        let spec = PipelineSpec {
            instance: format!("test-fail-{}-{}", stage.name(), std::process::id()),
            camera: cam,
            vision: cfg.vision(),
            threads: cfg.threads.clone(),
            rt_policy: cfg.rt.policy,
            budgets: cfg.budgets.budgets(),
        };
        let running = pipeline::start(&spec, Box::new(source), reference.clone(), None).unwrap();
        std::thread::sleep(Duration::from_millis(800));
        let health = running.shared().health.clone();
        assert!(!health.has_failed(), "{stage}: failed before the fault");
        health.inject_error[stage].store(true, std::sync::atomic::Ordering::Release);
        let injected = Instant::now();
        while !running.capture_done() && injected.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(2));
        }
        let Err(err) = running.join() else { panic!("{stage}: a failed stage must fail the run") };
        let took = injected.elapsed();
        eprintln!("{stage}: ended {took:?} after the fault: {err:#}");
        assert!(took < Duration::from_secs(1), "{stage}: the pipeline took {took:?} to end");
        assert_eq!(health.failed_stage(), Some(stage));
        assert!(format!("{err:#}").contains(&format!("the {} stage", stage.name())), "{err:#}");
        let mut wd = Watchdog::new(33_000_000, 2.0, 25_000_000, [true; tiltcam::messages::STAGE_COUNT], 0);
        let verdict = wd.check(&health, &tiltcam::telemetry::Accounting::default(), 1);
        assert_eq!(verdict.alarm, AlarmCode::StageFailed, "{stage}");
        assert_eq!(verdict.stalled_stage, Some(stage));
    }
}

/// A keyframe has two readers, ORB ("rect") and the pose stage (its copy on
/// "rect_pose", for the refinement). With every frame a keyframe, ORB is
/// stalled, then the pose stage: the readers' queues fill, and every frame
/// either reached both or is counted as dropped (overrun) once: the
/// accounting balances and no keyframe is measured without its image.
#[test]
fn a_keyframe_one_reader_missed_is_counted_as_dropped() {
    use std::sync::atomic::Ordering;
    use std::sync::Arc;
    use std::time::Duration;
    use tiltcam::messages::StageId;
    use tiltcam::pipeline::{self, PipelineSpec};
    use tiltcam::rt::clock::monotonic_ns;
    use tiltcam::source::synthetic::profile::TiltProfile;
    use tiltcam::source::synthetic::render::Renderer;
    use tiltcam::source::synthetic::{SceneConfig, SyntheticOptions, SyntheticSource};

    let mut cfg = AppConfig::parse(DEMO_CONFIG, Path::new("demo.toml")).unwrap();
    cfg.tracking.enabled = false;
    let cam = cfg.camera_model().unwrap();
    let renderer = Arc::new(Renderer::new(&cam, &SceneConfig::default()));
    let reference = Arc::new(tiltcam::measure::reference::synthetic_reference(&renderer, &cfg.vision().orb).unwrap());
    let source =
        SyntheticSource::with_renderer(renderer, TiltProfile::static_level(), SyntheticOptions::default()).unwrap();
    let spec = PipelineSpec {
        instance: format!("test-two-readers-{}", std::process::id()),
        camera: cam,
        vision: cfg.vision(),
        threads: cfg.threads.clone(),
        rt_policy: cfg.rt.policy,
        budgets: cfg.budgets.budgets(),
    };
    let running = pipeline::start(&spec, Box::new(source), reference, None).unwrap();
    std::thread::sleep(Duration::from_millis(800));
    let health = running.shared().health.clone();
    for stage in [StageId::Orb, StageId::Pose] {
        health.stall_until_ns[stage].store(monotonic_ns() + 600_000_000, Ordering::Relaxed);
        std::thread::sleep(Duration::from_millis(1200));
    }
    let report = running.join().unwrap();
    let f = &report.frames;
    eprintln!("{f:?}");
    assert!(f.dropped.get("overrun").copied().unwrap_or(0) > 0, "no queue filled: {f:?}");
    assert!(f.balanced(), "captured {} != measured {} + dropped {:?}", f.captured, f.measured, f.dropped);
}
