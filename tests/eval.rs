//! `tiltcam synth` → `tiltcam eval` as a user runs them, and the replay source
//! through the real pipeline.

use std::path::{Path, PathBuf};
use std::process::Command;
use tiltcam::app::appliance::{run_appliance, RunOptions};
use tiltcam::app::config::{AppConfig, PlcMode, SourceKind};
use tiltcam::app::DEMO_CONFIG;
use tiltcam::dataset::{write_synthetic_dataset, SynthKind, SynthOptions};

fn tiltcam() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tiltcam"))
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tiltcam-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn small_set(dir: &Path, kind: SynthKind, count: usize) {
    let opts = SynthOptions { count: Some(count), seed: 3, progress: false, ..SynthOptions::default() };
    write_synthetic_dataset(dir, kind, &opts).unwrap();
}

#[test]
fn synth_then_eval_measures_every_image_within_a_tenth_of_a_degree() {
    let dir = temp("eval-cont");
    let out = tiltcam().args(["synth", "--kind", "continuous", "--count", "40", "--seed", "11", "--out"]).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = tiltcam().args(["eval", "--json", "--dataset"]).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!("{v}");
    assert_eq!(v["images"], 40);
    assert_eq!(v["valid_but_wrong"], 0);
    assert!(v["valid"].as_u64().unwrap() >= 38, "{v}");
    for axis in ["tilt_x", "tilt_y"] {
        assert!(v["rms_deg"][axis].as_f64().unwrap() <= 0.1, "{v}");
        assert!(v["mean_abs_deg"][axis].as_f64().unwrap() <= v["rms_deg"][axis].as_f64().unwrap());
    }
    assert!(v["good_match_ratio"].as_f64().unwrap() > 0.9, "{v}");
    for k in ["median", "p99", "max"] {
        assert!(v["time_ms"][k].as_f64().unwrap() > 0.0);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn eval_of_a_malformed_dataset_names_file_and_line_and_fails() {
    let dir = temp("eval-bad");
    small_set(&dir, SynthKind::Continuous, 4);
    let csv = dir.join("truth.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    // Line 4 of truth.csv (the third image): its tilt_x_deg is not a number.
    let mut cols: Vec<String> = lines[3].split(',').map(String::from).collect();
    cols[1] = "abc".into();
    lines[3] = cols.join(",");
    std::fs::write(&csv, lines.join("\n") + "\n").unwrap();
    let out = tiltcam().args(["eval", "--dataset"]).arg(&dir).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("truth.csv:4") && err.contains("tilt_x_deg"), "{err}");
    std::fs::remove_file(dir.join("camera.yaml")).unwrap();
    let out = tiltcam().args(["eval", "--dataset"]).arg(&dir).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("camera.yaml"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn replay_through_the_pipeline_accounts_every_image() {
    let dir = temp("replay");
    small_set(&dir, SynthKind::Classes21, 2);
    let mut cfg = AppConfig::parse(DEMO_CONFIG, Path::new("demo.toml")).unwrap();
    cfg.source.kind = SourceKind::Replay;
    cfg.source.dir = Some(dir.clone());
    cfg.source.looping = false;
    cfg.source.fps = 20.0;
    cfg.plc.mode = PlcMode::Off;
    let s = run_appliance(&cfg, &RunOptions { seconds: Some(30.0), instance: Some(format!("test-replay-{}", std::process::id())), ..Default::default() }).unwrap();
    assert_eq!(s.frames.captured, 42, "{:?}", s.frames);
    assert!(s.frames.balanced(), "{:?}", s.frames);
    assert!(s.frames.measured >= 40, "{:?}", s.frames);
    assert_eq!(s.valid_but_wrong, 0);
    assert!(s.rms_deg.tilt_x <= 0.1 && s.rms_deg.tilt_y <= 0.1, "{:?}", s.rms_deg);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn pnp_beats_the_baselines_and_screening_raises_the_good_match_ratio() {
    use tiltcam::app::eval::{evaluate, Method};
    use tiltcam::stages::chain::VisionConfig;
    let dir = temp("eval-baselines");
    small_set(&dir, SynthKind::Continuous, 24);
    let v = VisionConfig::default();
    let pnp = evaluate(&dir, &v, Method::Pnp, true).unwrap();
    let epi = evaluate(&dir, &v, Method::Epipolar, true).unwrap();
    let hom = evaluate(&dir, &v, Method::Homography, true).unwrap();
    let raw = evaluate(&dir, &v, Method::Pnp, false).unwrap();
    eprintln!("pnp {:?} epipolar {:?} homography {:?}", pnp.rms_deg, epi.rms_deg, hom.rms_deg);
    eprintln!("good-match ratio: screened {:.3}, unscreened {:.3}", pnp.good_match_ratio, pnp.good_match_ratio_unscreened);
    // The study: PnP + LM had 90% lower error than the epipolar method.
    let worse = |a: f64, b: f64| a <= 0.1 * b;
    assert!(worse(pnp.rms_deg.tilt_x, epi.rms_deg.tilt_x) && worse(pnp.rms_deg.tilt_y, epi.rms_deg.tilt_y), "pnp {:?} vs epipolar {:?}", pnp.rms_deg, epi.rms_deg);
    assert!(pnp.rms_deg.tilt_x < hom.rms_deg.tilt_x && pnp.rms_deg.tilt_y < hom.rms_deg.tilt_y);
    // Screening (ratio test + NMS) raises the share of good matches.
    assert!(pnp.good_match_ratio > pnp.good_match_ratio_unscreened + 0.1, "{} vs {}", pnp.good_match_ratio, pnp.good_match_ratio_unscreened);
    assert!((raw.good_match_ratio - raw.good_match_ratio_unscreened).abs() < 1e-9);
    assert_eq!(pnp.valid_but_wrong, 0);
    std::fs::remove_dir_all(&dir).ok();
}
