//! Every alarm of the register map caused through the real appliance and
//! read from a real PLC peer: the pymodbus PLC (tests/peers/pymodbus_plc.py)
//! that tiltcam's writer writes into, decoded in Python. The faults come
//! from the `--inject-faults` drill; the PLC's own link is broken by killing
//! the pymodbus process; best-effort by a pinning the host refuses; a stage
//! failure by `stage_error`.

mod support;

use serde_json::Value;
use std::collections::BTreeSet;
use std::time::{Duration, Instant};
use support::pyplc::{free_port, wait_until, PyPlc};
use tiltcam::app::appliance::{run_appliance, RunOptions};
use tiltcam::app::config::AppConfig;
use tiltcam::plc::registers::{
    offset, WordOrder, COMMAND_ACK_ALARMS, STATUS_DEADLINE_MISSED, STATUS_DEGRADED, STATUS_STAGE_STALLED, STATUS_VALID,
};

/// One appliance at a time: two real-time pipelines on the same cores would delay each other.
static APPLIANCE: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn u(v: &Value, k: &str) -> u16 {
    v[k].as_u64().unwrap_or_else(|| panic!("field {k} missing in {v}")) as u16
}

fn demo_config() -> AppConfig {
    AppConfig::parse(tiltcam::app::DEMO_CONFIG, std::path::Path::new("demo.toml")).unwrap()
}

/// What Python decoded from its registers, polled until `until` is true or `limit` passes.
#[derive(Default)]
struct Read {
    alarms: BTreeSet<u16>,
    status_bits: u16,
}

impl Read {
    fn poll(&mut self, plc: &mut PyPlc, limit: Duration, mut until: impl FnMut(&Read) -> bool) {
        let t0 = Instant::now();
        while t0.elapsed() < limit && !until(self) {
            let d = plc.decoded(WordOrder::Abcd, 0);
            if u(&d, "alarm_code") != 0 {
                self.alarms.insert(u(&d, "alarm_code"));
            }
            self.status_bits |= u(&d, "status");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Corrupt, black, stale frames and a slow stage (faults at 1.25, 3.75, 6.25
/// and 8.75 s, 0.8 s each), then the PLC is killed at 10.5 s and back 1 s
/// later: the pymodbus PLC reads alarms 12, 31, 22, 21 and 50, and status
/// bit 4, in its own registers.
#[test]
fn the_drill_alarms_and_plc_link_errors_reach_the_pymodbus_plc() {
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let port = free_port();
    let mut plc = PyPlc::start(port);
    let addr = plc.addr();
    let spec = "corrupt_frames,black_frames,stale_frames,slow_stage";
    let plan =
        tiltcam::faults::FaultPlan { count: Some(4), ..tiltcam::faults::FaultPlan::parse(spec, 2.5, 0.8).unwrap() };
    let opts = RunOptions {
        seconds: Some(15.0),
        instance: Some(format!("alarms-drill-{}", std::process::id())),
        plc_override: Some(addr),
        faults: Some(plan),
        ..Default::default()
    };
    let cfg = demo_config();
    let t0 = Instant::now();
    let run = std::thread::spawn(move || run_appliance(&cfg, &opts).unwrap());
    let mut read = Read::default();
    read.poll(&mut plc, Duration::from_millis(10_500).saturating_sub(t0.elapsed()), |_| false);
    plc.kill();
    std::thread::sleep(Duration::from_secs(1));
    let mut plc = PyPlc::start(port);
    read.poll(&mut plc, Duration::from_secs(3), |r| r.alarms.contains(&50));
    let run = run.join().unwrap();
    eprintln!("pymodbus read alarms {:?}, status bits {:#06x}", read.alarms, read.status_bits);
    let report = run.faults.as_ref().expect("a fault report");
    report.print();
    for code in [12, 21, 22, 31, 50] {
        assert!(read.alarms.contains(&code), "the pymodbus PLC never read alarm {code}: {:?}", read.alarms);
    }
    assert_ne!(read.status_bits & STATUS_DEADLINE_MISSED, 0, "bit 4 never read");
    assert!(report.all_passed(), "passed {}/{}", report.passed, report.injected);
    assert!(run.summary.frames.balanced(), "{:?}", run.summary.frames);
    assert_eq!(run.summary.valid_but_wrong, 0);
}

/// A thread pinned to a core the host does not have: the run goes on
/// best-effort, and the PLC reads alarm 60 with status bit 3 and valid
/// measurements; after command 2 the alarm is gone, bit 3 stays.
#[test]
fn running_best_effort_shows_alarm_60_and_bit_3_until_acknowledged() {
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let mut plc = PyPlc::start(free_port());
    let mut cfg = demo_config();
    cfg.threads.track.core = Some(999);
    let opts = RunOptions {
        seconds: Some(6.0),
        instance: Some(format!("alarms-rt-{}", std::process::id())),
        plc_override: Some(plc.addr()),
        ..Default::default()
    };
    let run = std::thread::spawn(move || run_appliance(&cfg, &opts).unwrap());
    let read = |plc: &mut PyPlc| {
        let d = plc.decoded(WordOrder::Abcd, 0);
        (u(&d, "alarm_code"), u(&d, "status"))
    };
    wait_until("alarm 60, bit 3 and a valid measurement", Duration::from_secs(4), || {
        let (alarm, status) = read(&mut plc);
        alarm == 60 && status & STATUS_DEGRADED != 0 && status & STATUS_VALID != 0
    });
    plc.set(offset::COMMAND, COMMAND_ACK_ALARMS);
    wait_until("alarm 60 acknowledged, bit 3 still set", Duration::from_secs(3), || {
        let (alarm, status) = read(&mut plc);
        alarm == 0 && status & STATUS_DEGRADED != 0 && status & STATUS_VALID != 0
    });
    let run = run.join().unwrap();
    assert!(run.summary.best_effort, "the refused pinning makes the run best-effort");
    assert!(run.summary.rt_grants["track"].contains("core 999 refused"), "{:?}", run.summary.rt_grants);
}

/// `tiltcam demo --inject-faults stage_error --fault-stage pose`: the pose
/// stage's loop fails 2 s into the run. The process logs the stage and the
/// error and ends the run; the pymodbus PLC holds alarm 23 with bit 6 and
/// valid clear. The exit status is the drill's verdict (0: alarm 23 in time
/// and the run ended within 1 s of the failure).
#[test]
fn a_failing_stage_leaves_alarm_23_in_the_pymodbus_plc_and_ends_the_run() {
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let mut plc = PyPlc::start(free_port());
    let t0 = Instant::now();
    let out = support::tiltcam()
        .args(["demo", "--seconds", "20", "--plc", &plc.addr().to_string()])
        .args([
            "--inject-faults",
            "stage_error",
            "--fault-stage",
            "pose",
            "--fault-every",
            "4",
            "--fault-duration",
            "1",
        ])
        .output()
        .unwrap();
    let ran = t0.elapsed();
    let err = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "the drill's verdict: its stage failure met its targets\n{stdout}\n{err}");
    assert!(err.contains("the pose stage failed") && err.contains("an injected error"), "{err}");
    assert!(err.contains("the drill's stage_error ended the run: pose:"), "{err}");
    assert!(stdout.contains("the run ended") && stdout.contains("passed 1/1"), "{stdout}");
    assert!(ran < Duration::from_secs(20), "the run ended at the failure, not at --seconds: {ran:?}");
    let d = plc.decoded(WordOrder::Abcd, 0);
    assert_eq!(u(&d, "alarm_code"), 23, "{d}");
    let status = u(&d, "status");
    assert_ne!(status & STATUS_STAGE_STALLED, 0, "{d}");
    assert_eq!(status & STATUS_VALID, 0, "{d}");
}
