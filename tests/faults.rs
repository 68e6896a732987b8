//! Fault injection through the real appliance (pipeline threads, iceoryx2
//! links, the PLC writer into the built-in Modbus simulator, the supervisor),
//! watched by the register observer over Modbus TCP: every fault the PLC must
//! see shows in the registers within two frame periods, no spoilt frame is
//! measured valid, everything recovers, the PLC link resumes within 1 s of
//! the PLC's return, and the frame accounting stays exact. The 10-minute soak
//! is the same campaign run longer (docs/reports.md, "Fault injection").

mod support;

use std::path::Path;
use std::process::Command;
use tiltcam::app::appliance::{run_appliance, RunOptions};
use tiltcam::app::config::AppConfig;
use tiltcam::app::DEMO_CONFIG;
use tiltcam::faults::{FaultKind, FaultPlan};

/// One appliance at a time: two real-time pipelines on the same two cores
/// would delay each other's frames and alarms (the timing is what is tested).
static APPLIANCE: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn every_fault_reaches_the_registers_in_time_and_the_appliance_recovers() {
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = AppConfig::parse(DEMO_CONFIG, Path::new("demo.toml")).unwrap();
    // Every fault of the drill, one every 2.5 s, 0.8 s each (the PLC stays
    // away 1.25 s), stage_error last: it ends the run.
    let plan = FaultPlan::parse("all", 2.5, 0.8).unwrap();
    let seconds = plan.first_after.as_secs_f64() + plan.every.as_secs_f64() * plan.faults.len() as f64;
    let opts = RunOptions {
        seconds: Some(seconds),
        instance: Some(format!("test-faults-{}", std::process::id())),
        faults: Some(plan),
        ..Default::default()
    };
    let run = run_appliance(&cfg, &opts).unwrap();
    let s = &run.summary;
    let report = run.faults.as_ref().expect("a fault report");
    report.print();
    assert!(s.frames.balanced(), "accounting: {:?}", s.frames);
    assert_eq!(s.valid_but_wrong, 0, "a spoilt frame was measured valid");
    let failure = run.stage_failure.as_deref().expect("stage_error ended the run");
    assert!(failure.starts_with("orb:") && failure.contains("an injected error"), "{failure}");
    let injected: Vec<FaultKind> = report.faults.iter().map(|r| r.fault).collect();
    assert_eq!(injected, FaultKind::ALL, "every fault, in order, stage_error last");
    for r in &report.faults {
        // A best-effort run (some real-time request refused) has no SCHED_FIFO to lose.
        if r.fault == FaultKind::RtLost && s.best_effort {
            continue;
        }
        // The demo has no [classifier] model (tests/cross_check.rs runs wrong_reference with one).
        if r.fault == FaultKind::WrongReference {
            assert!(r.skipped.as_ref().is_some_and(|why| why.contains("[classifier] model")), "{r:?}");
            continue;
        }
        assert!(r.skipped.is_none() && r.problem.is_none(), "{r:?}");
        if r.fault == FaultKind::StageError {
            assert!(r.run_ended_after_ms.is_some(), "{r:?}");
            continue;
        }
        if r.fault.must_be_visible() {
            let p = r
                .visible_after_periods
                .unwrap_or_else(|| panic!("{} never showed in the registers: {r:?}", r.fault.name()));
            assert!(p <= 2.0, "{} showed after {p:.2} frame periods: {r:?}", r.fault.name());
        }
        assert_eq!(r.valid_measurements_of_faulty_frames, 0, "{r:?}");
        assert_eq!(r.valid_blocks_while_shown, 0, "{r:?}");
        assert!(r.recovered_after_ms.is_some(), "{} did not recover: {r:?}", r.fault.name());
        if r.fault == FaultKind::PlcAway {
            let ms = r.writes_resumed_after_ms.expect("writes resumed after the PLC came back");
            assert!(ms <= 1000.0, "writes resumed {ms:.0} ms after the PLC came back");
        }
        // Frames measured during a CPU hog stay valid: the stages run real-time above it.
        if r.fault == FaultKind::CpuHog {
            assert!(r.valid as f64 >= 0.9 * r.measurements as f64, "{r:?}");
        }
    }
    assert!(report.all_passed(), "passed {}/{}", report.passed, report.injected);
    // Every alarm the drill causes reached the registers, read over Modbus:
    // 10 camera_stall, 11 camera_vanish, 12 corrupt_frames, 20 stage_stall,
    // 21 slow_stage, 22 stale_frames, 23 stage_error, 31 black and saturated
    // frames, 43 rereference_blind, 50 plc_away, 60 rt_lost (or a best-effort run).
    for code in [10, 11, 12, 20, 21, 22, 23, 31, 43, 50, 60] {
        assert!(report.alarm_codes_seen.contains(&code), "alarm {code} never shown: {:?}", report.alarm_codes_seen);
    }
    // Valid, keyframe, tracking, degraded (60), deadline (21, 22), camera
    // (10-12), stage (20, 23), reference (43), alarm active.
    for bit in [0, 1, 2, 3, 4, 5, 6, 8, 15] {
        assert!(report.status_bits_seen.contains(&bit), "status bit {bit} never set: {:?}", report.status_bits_seen);
    }
    let alarms: Vec<&str> = run.supervisor.faults.iter().map(|f| f.alarm).collect();
    for a in ["camera_stalled", "camera_lost", "camera_bad_frames", "stage_stalled", "frames_dropped"] {
        assert!(alarms.contains(&a), "no {a} alarm raised: {alarms:?}");
    }
}

#[test]
fn run_with_injected_faults_writes_the_fault_report_and_exits_0() {
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let dir = std::env::temp_dir().join(format!("tiltcam-faults-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_tiltcam"))
        .args(["run", "--config"])
        .arg(support::repo_file("rt-config/demo.toml"))
        .args(["--seconds", "6.5"])
        .args(["--inject-faults", "camera_stall,black_frames", "--fault-every", "2.5", "--fault-duration", "0.8"])
        .arg("--report")
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "exit {:?}\n{stdout}\n{}", out.status, String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("fault injection") && stdout.contains("passed 2/2"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("faults.json")).unwrap()).unwrap();
    let faults = v["faults"].as_array().unwrap();
    assert_eq!(
        faults.iter().map(|f| f["fault"].as_str().unwrap()).collect::<Vec<_>>(),
        ["camera_stall", "black_frames"]
    );
    assert!(faults.iter().all(|f| f["ok"] == true && f["visible_after_ms"].as_f64().is_some()), "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unknown_fault_is_refused_before_anything_starts() {
    let out = Command::new(env!("CARGO_BIN_EXE_tiltcam"))
        .args(["run", "--config"])
        .arg(support::repo_file("rt-config/demo.toml"))
        .args(["--seconds", "5", "--inject-faults", "camera_stall,meteor"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("meteor") && err.contains("camera_vanish"), "{err}");
    assert!(!String::from_utf8_lossy(&out.stdout).contains("summary"), "nothing may start");
}
