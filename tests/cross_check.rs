//! The classifier's cross-check (`[classifier] model`, issue 18 item 5)
//! through the real appliance, read by the pymodbus PLC in its own
//! registers (tests/peers/pymodbus_plc.py, decoded in Python).
//!
//! The model comes from the commands a plant would run, on the demo's
//! rendered cell: `tiltcam synth --kind classes21 --count 10` and `tiltcam
//! classify train --grid 8 --std-floor 30` (a smaller set than the shipped
//! model's 100 per class, so that the test trains in well under a minute).
//!
//! - The mistake a diverse check exists for: the platform stands at +5°
//!   and a re-reference is taught there (PLC command 1), so the geometric
//!   method reads 0° where the platform is at 5°. The classifier still
//!   sees x+5: alarm 32 and status bit 9 reach the PLC.
//! - The negative: the demo's whole tilt script, no mistake: no alarm 32.
//! - The fault drill makes the same mistake itself (`--inject-faults
//!   wrong_reference`): it holds the synthetic platform at +5°, asks for the
//!   re-reference as an operator would, and puts the level back; its
//!   register observer reads 32 and bit 9 from the built-in simulator.

mod support;

use serde_json::Value;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::{Duration, Instant};
use support::pyplc::{free_port, wait_until, PyPlc};
use tiltcam::app::appliance::{run_appliance, RunOptions};
use tiltcam::app::config::AppConfig;
use tiltcam::faults::{FaultKind, FaultPlan};
use tiltcam::messages::AlarmCode;
use tiltcam::plc::registers::{
    offset, WordOrder, COMMAND_RESULT_DONE, COMMAND_RE_REFERENCE, STATUS_IMPLAUSIBLE, STATUS_VALID,
};

/// One appliance at a time: two real-time pipelines on the same cores would delay each other.
static APPLIANCE: std::sync::Mutex<()> = std::sync::Mutex::new(());

const CLASSIFIER_DISAGREES: i64 = AlarmCode::ClassifierDisagrees as i64;

fn u(v: &Value, k: &str) -> i64 {
    v[k].as_i64().unwrap_or_else(|| panic!("field {k} missing in {v}"))
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("field {k} missing in {v}"))
}

fn run(args: &[&str]) {
    let out = support::tiltcam().args(args).output().unwrap();
    assert!(out.status.success(), "tiltcam {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
}

/// The model, trained once per test binary with the documented commands.
fn model() -> &'static PathBuf {
    static MODEL: OnceLock<PathBuf> = OnceLock::new();
    MODEL.get_or_init(|| {
        let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("cross-check-{}", std::process::id()));
        let (data, model) = (work.join("classes21x10"), work.join("model"));
        let t0 = Instant::now();
        let d = data.to_str().unwrap();
        run(&["synth", "--kind", "classes21", "--count", "10", "--out", d, "--force"]);
        let m = model.to_str().unwrap();
        run(&["classify", "train", "--dataset", d, "--out", m, "--grid", "8", "--std-floor", "30"]);
        eprintln!("the cross-check's model: rendered and trained in {:.1} s", t0.elapsed().as_secs_f64());
        model
    })
}

fn config(profile: &str) -> AppConfig {
    let mut cfg = AppConfig::parse(tiltcam::app::DEMO_CONFIG, std::path::Path::new("demo.toml")).unwrap();
    cfg.source.profile = profile.into();
    cfg.classifier.model = Some(model().clone());
    // Four checks a second, so that a short run compares enough frames.
    cfg.classifier.rate_hz = 4.0;
    cfg
}

/// Platform at +5°, the reference taught there: the PLC reads 0° valid, and alarm 32 with bit 9.
#[test]
fn a_reference_taught_at_5_degrees_raises_alarm_32_in_the_pymodbus_plc() {
    let cfg = config("constant:5.0,0.0");
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let mut plc = PyPlc::start(free_port());
    let opts = RunOptions {
        seconds: Some(40.0),
        instance: Some(format!("cross-check-mistake-{}", std::process::id())),
        plc_override: Some(plc.addr()),
        ..Default::default()
    };
    let t0 = Instant::now();
    let run = std::thread::spawn(move || run_appliance(&cfg, &opts).unwrap());
    let order = WordOrder::Abcd;
    let reads = |plc: &mut PyPlc, x: f64, tol: f64| {
        let d = plc.decoded(order, 0);
        u(&d, "status") as u16 & STATUS_VALID != 0 && (f(&d, "tilt_x_real") - x).abs() < tol
    };
    let mut before = Vec::new();
    // The classifier agrees while the reference is right: 5 s of checks (20 at 4 Hz) without alarm 32.
    while t0.elapsed() < Duration::from_secs(5) {
        let d = plc.decoded(order, 0);
        before.push((u(&d, "alarm_code"), u(&d, "status") as u16));
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(reads(&mut plc, 5.0, 0.1), "the PLC reads the platform at +5° before the mistake");
    assert!(
        before.iter().all(|&(a, s)| a != CLASSIFIER_DISAGREES && s & STATUS_IMPLAUSIBLE == 0),
        "alarm 32 before the mistake: {before:?}"
    );

    plc.set(offset::COMMAND, COMMAND_RE_REFERENCE);
    wait_until("re-reference DONE", Duration::from_secs(5), || {
        let r = plc.dump().1;
        r[20] == 0 && r[21] == COMMAND_RESULT_DONE
    });
    let taught = t0.elapsed();
    wait_until("the PLC reads 0° where the platform is at 5°", Duration::from_secs(3), || reads(&mut plc, 0.0, 0.06));
    // Three disagreeing checks in a row; the thread runs at low priority, so on a busy host it checks less often.
    let took = wait_until("alarm 32 with bit 9 in the PLC's registers", Duration::from_secs(30), || {
        let d = plc.decoded(order, 0);
        u(&d, "alarm_code") == CLASSIFIER_DISAGREES && u(&d, "status") as u16 & STATUS_IMPLAUSIBLE != 0
    });
    let d = plc.decoded(order, 0);
    assert_ne!(u(&d, "status") as u16 & STATUS_VALID, 0, "alarm 32 leaves bit 0 to the measurement: {d}");
    eprintln!("re-reference at {:.1} s; alarm 32 read {:.1} s later", taught.as_secs_f64(), took.as_secs_f64());

    let run = run.join().unwrap();
    let c = run.cross_check.as_ref().expect("a cross-check report");
    eprintln!("{c:?}");
    assert!(c.disagreed >= 3 && c.agreed >= 3, "{c:?}");
    assert_eq!(c.errors, 0, "{c:?}");
    assert!(run.supervisor.faults.iter().any(|e| e.alarm == "classifier_disagrees"), "{:?}", run.supervisor.faults);
}

/// The demo's whole tilt script (30 s: holds, steps, ramps, a cone, vibration), no mistake: no alarm 32.
#[test]
fn a_demo_without_the_mistake_raises_no_alarm_32() {
    let cfg = config("demo");
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let mut plc = PyPlc::start(free_port());
    let opts = RunOptions {
        seconds: Some(32.0),
        instance: Some(format!("cross-check-demo-{}", std::process::id())),
        plc_override: Some(plc.addr()),
        ..Default::default()
    };
    let t0 = Instant::now();
    let run = std::thread::spawn(move || run_appliance(&cfg, &opts).unwrap());
    let (mut reads, mut seen) = (0u64, Vec::new());
    while t0.elapsed() < Duration::from_secs(31) {
        let d = plc.decoded(WordOrder::Abcd, 0);
        reads += 1;
        if u(&d, "alarm_code") == CLASSIFIER_DISAGREES || u(&d, "status") as u16 & STATUS_IMPLAUSIBLE != 0 {
            seen.push(d);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let run = run.join().unwrap();
    let c = run.cross_check.as_ref().expect("a cross-check report");
    eprintln!("{reads} reads of the PLC's registers; {c:?}");
    assert!(seen.is_empty(), "alarm 32 or bit 9 in the PLC: {seen:?}");
    assert!(run.supervisor.faults.iter().all(|e| e.alarm != "classifier_disagrees"), "{:?}", run.supervisor.faults);
    assert!(c.compared >= 4 && c.agreed > c.disagreed, "too few frames compared to mean anything: {c:?}");
    assert!(c.not_compared_between_classes > 0, "the ramps and the cone pass between the classes: {c:?}");
}

/// The drill's own wrong reference on the demo's tilt script: alarm 32 and
/// bit 9 seen, the record ok, and no frame of the mistake counted valid_but_wrong.
#[test]
fn the_drills_wrong_reference_shows_alarm_32_and_bit_9_and_leaves_the_accuracy_alone() {
    let cfg = config("demo");
    let _one_at_a_time = APPLIANCE.lock().unwrap_or_else(|e| e.into_inner());
    let plan = FaultPlan::parse("wrong_reference", 8.0, 2.0).unwrap();
    let seconds = plan.first_after.as_secs_f64() + plan.every.as_secs_f64();
    let opts = RunOptions {
        seconds: Some(seconds),
        instance: Some(format!("cross-check-drill-{}", std::process::id())),
        faults: Some(plan),
        ..Default::default()
    };
    let run = run_appliance(&cfg, &opts).unwrap();
    let report = run.faults.as_ref().expect("a fault report");
    report.print();
    let r = &report.faults[0];
    assert_eq!((r.fault, report.faults.len()), (FaultKind::WrongReference, 1), "{:?}", report.faults);
    assert!(r.skipped.is_none() && r.ok, "{r:?}");
    // Its target: 3 checks in a row at 4 Hz, plus one check.
    assert_eq!(r.visible_within_ms, 1000.0, "{r:?}");
    assert!(r.valid > 0, "measured validly against the wrong reference: {r:?}");
    assert!(report.alarm_codes_seen.contains(&(CLASSIFIER_DISAGREES as u16)), "{:?}", report.alarm_codes_seen);
    assert!(report.status_bits_seen.contains(&9), "{:?}", report.status_bits_seen);
    let s = &run.summary;
    eprintln!(
        "valid_with_truth {}, valid_but_wrong {}, after a re-reference {}, against the moved reference {}",
        s.valid_with_truth, s.valid_but_wrong, s.valid_after_rereference, s.valid_against_moved_reference
    );
    assert_eq!(s.valid_but_wrong, 0, "the drill's own mistake counted as valid_but_wrong");
    assert!(s.valid_against_moved_reference > 0, "the frames of the mistake are counted apart");
    assert!(s.frames.balanced(), "{:?}", s.frames);
    assert!(run.supervisor.faults.iter().any(|e| e.alarm == "classifier_disagrees"), "{:?}", run.supervisor.faults);
}
