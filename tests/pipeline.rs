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
    let s = run_appliance(&cfg, &opts).unwrap();
    let f = &s.frames;
    eprintln!("{:?} rms {:?} max {:?} e2e {:?}", f, s.rms_deg, s.max_abs_deg, s.e2e_us);
    assert!(f.captured >= 60, "only {} frames in 4 s at 30 fps", f.captured);
    assert!(f.balanced(), "captured {} != measured {} + dropped {:?}", f.captured, f.measured, f.dropped);
    // Drops may happen on a loaded test machine, but most frames must be measured.
    assert!(f.measured as f64 >= 0.9 * f.captured as f64, "{f:?}");
    assert_eq!(s.valid_but_wrong, 0);
    assert!(s.rms_deg.tilt_x <= 0.1 && s.rms_deg.tilt_y <= 0.1, "rms {:?}", s.rms_deg);
    let plc = s.plc.expect("the simulator link ran");
    assert_eq!(plc.errors + plc.timeouts, 0, "{plc:?}");
    let got = plc.received.expect("the simulator holds a block");
    assert!(got.writes_received >= f.measured, "{got:?}");
    // The writer's heartbeat is +1 per write, and the PLC saw every write.
    assert_eq!(got.heartbeat as u64, plc.writes % 65536, "{got:?} vs {} writes", plc.writes);
    assert_eq!(got.frame_seq as u64, f.captured, "the PLC holds the last frame");
    assert!(s.e2e_us.count > 0 && s.e2e_us.p50 > 0);
    // A healthy run raises no watchdog alarm (neither at start-up nor at the end).
    assert!(s.supervisor.faults.is_empty(), "{:?}", s.supervisor.faults);
    assert!(s.supervisor.checks > 100, "the supervisor looked only {} times", s.supervisor.checks);
}
