//! `tiltcam synth` → `tiltcam eval` as a user runs them, and the replay source
//! through the real pipeline.

mod support;

use std::path::{Path, PathBuf};
use tiltcam::app::appliance::{run_appliance, RunOptions};
use tiltcam::app::config::{AppConfig, PlcMode, SourceKind};
use tiltcam::app::DEMO_CONFIG;
use tiltcam::dataset::{write_synthetic_dataset, SynthKind, SynthOptions};

use support::tiltcam;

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
    let out = tiltcam()
        .args(["synth", "--kind", "continuous", "--count", "40", "--seed", "11", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = tiltcam().args(["eval", "--json", "--dataset"]).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!("{v}");
    assert_eq!(v["images"], 40);
    assert_eq!(v["valid_but_wrong"], 0);
    assert!(v["valid"].as_u64().unwrap() >= 38, "{v}");
    for axis in ["tilt_x", "tilt_y"] {
        // Refined keyframes (the default): the 0.005° with a margin for 40 images.
        assert!(v["rms_deg"][axis].as_f64().unwrap() <= 0.008, "{v}");
        assert!(v["mean_abs_deg"][axis].as_f64().unwrap() <= v["rms_deg"][axis].as_f64().unwrap());
    }
    // Screening guided by the motion envelope keeps nearly only good matches.
    assert!(v["good_match_ratio"].as_f64().unwrap() >= 0.97, "{v}");
    for k in ["median", "p99", "max"] {
        assert!(v["time_ms"][k].as_f64().unwrap() > 0.0);
        assert!(v["wall_ms"][k].as_f64().unwrap() > 0.0);
    }
    // The steps' medians: each step ran on this machine's clock and none exceeds the whole.
    let steps = v["step_median_ms"].as_object().unwrap();
    assert_eq!(steps.len(), 7, "{v}");
    assert!(steps["orb"].as_f64().unwrap() > 0.0 && steps["refine"].as_f64().unwrap() > 0.0, "{v}");
    assert!(steps.values().all(|s| s.as_f64().unwrap() <= v["time_ms"]["max"].as_f64().unwrap()), "{v}");
    // The σ reported with each tilt covers its error at 2σ on most images.
    for axis in ["tilt_x", "tilt_y"] {
        let c = v["sigma_coverage_2"][axis].as_f64().unwrap();
        assert!((0.75..=1.0).contains(&c), "{v}");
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
    let run = run_appliance(
        &cfg,
        &RunOptions {
            seconds: Some(30.0),
            instance: Some(format!("test-replay-{}", std::process::id())),
            ..Default::default()
        },
    )
    .unwrap();
    let s = &run.summary;
    assert_eq!(s.frames.captured, 42, "{:?}", s.frames);
    assert!(s.frames.balanced(), "{:?}", s.frames);
    assert!(s.frames.measured >= 40, "{:?}", s.frames);
    assert_eq!(s.valid_but_wrong, 0);
    assert!(s.rms_deg.tilt_x <= 0.1 && s.rms_deg.tilt_y <= 0.1, "{:?}", s.rms_deg);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn pnp_beats_the_baselines_and_screening_raises_the_good_match_ratio() {
    use tiltcam::measure::baseline::Method;
    use tiltcam::measure::chain::VisionConfig;
    use tiltcam::telemetry::eval::evaluate;
    let dir = temp("eval-baselines");
    small_set(&dir, SynthKind::Continuous, 24);
    let v = VisionConfig::default();
    let pnp = evaluate(&dir, &v, Method::Pnp, true).unwrap();
    let epi = evaluate(&dir, &v, Method::Epipolar, true).unwrap();
    let hom = evaluate(&dir, &v, Method::Homography, true).unwrap();
    let raw = evaluate(&dir, &v, Method::Pnp, false).unwrap();
    eprintln!("pnp {:?} epipolar {:?} homography {:?}", pnp.rms_deg, epi.rms_deg, hom.rms_deg);
    eprintln!(
        "good-match ratio: screened {:.3}, unscreened {:.3}",
        pnp.good_match_ratio, pnp.good_match_ratio_unscreened
    );
    // The study: PnP + LM had 90% lower error than the epipolar method.
    let worse = |a: f64, b: f64| a <= 0.1 * b;
    assert!(
        worse(pnp.rms_deg.tilt_x, epi.rms_deg.tilt_x) && worse(pnp.rms_deg.tilt_y, epi.rms_deg.tilt_y),
        "pnp {:?} vs epipolar {:?}",
        pnp.rms_deg,
        epi.rms_deg
    );
    assert!(pnp.rms_deg.tilt_x < hom.rms_deg.tilt_x && pnp.rms_deg.tilt_y < hom.rms_deg.tilt_y);
    // Screening (ratio test + NMS) raises the share of good matches.
    assert!(
        pnp.good_match_ratio > pnp.good_match_ratio_unscreened + 0.1,
        "{} vs {}",
        pnp.good_match_ratio,
        pnp.good_match_ratio_unscreened
    );
    assert!((raw.good_match_ratio - raw.good_match_ratio_unscreened).abs() < 1e-9);
    assert_eq!(pnp.valid_but_wrong, 0);
    std::fs::remove_dir_all(&dir).ok();
}

/// truth.csv as rows of (column → value).
fn truth_rows(dir: &Path) -> Vec<std::collections::HashMap<String, String>> {
    let text = std::fs::read_to_string(dir.join("truth.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines.map(|l| header.iter().cloned().zip(l.split(',').map(String::from)).collect()).collect()
}

fn eval_json(dir: &Path) -> serde_json::Value {
    let out = tiltcam().args(["eval", "--json", "--dataset"]).arg(dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn hard_and_refuse_sets_have_well_formed_truth_and_every_refused_frame_is_scored_as_such() {
    use tiltcam::dataset::hard::{HARD_CASES, REFUSE_CASES};
    use tiltcam::dataset::{Dataset, Expect};
    let (hard, refuse) = (temp("hard"), temp("refuse"));
    for (kind, dir) in [("hard", &hard), ("refuse", &refuse)] {
        let out = tiltcam()
            .args(["synth", "--kind", kind, "--count", "1", "--seed", "5", "--out"])
            .arg(dir)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stdout).contains("cases"), "{}", String::from_utf8_lossy(&out.stdout));
    }

    // the ground truth: one row per image, the cases in turn, expect as the preset says
    for (dir, cases, expect) in [(&hard, &HARD_CASES[..], Expect::Valid), (&refuse, &REFUSE_CASES[..], Expect::Invalid)]
    {
        let ds = Dataset::open(dir).unwrap();
        assert_eq!(ds.len(), cases.len());
        for (i, e) in ds.iter().enumerate() {
            let t = e.truth.as_ref().unwrap();
            assert_eq!(t.extra("case"), Some(cases[i]), "{}", e.file);
            assert_eq!(t.expect, expect, "{}", e.file);
            assert!(t.tilt.tilt_x_deg.abs() <= 10.0 && t.tilt.tilt_y_deg.abs() <= 10.0, "{}: {:?}", e.file, t.tilt);
        }
    }
    let num = |r: &std::collections::HashMap<String, String>, k: &str| {
        r[k].parse::<f64>().unwrap_or_else(|_| panic!("{k}: '{}' is not a number", r[k]))
    };
    let rows = truth_rows(&hard);
    assert!(rows.iter().all(|r| !r.contains_key("expect")), "a hard set is all expect=valid: no expect column");
    for r in &rows {
        assert!(
            (0.6..=1.4).contains(&num(r, "gain"))
                && (1.0..=5.0).contains(&num(r, "noise_sigma"))
                && num(r, "offset").abs() <= 20.0,
            "{r:?}"
        );
        match r["case"].as_str() {
            "occluder" => {
                assert!((0.04..=0.41).contains(&num(r, "occlusion")) && num(r, "platform_hidden") <= 0.51, "{r:?}")
            }
            "combined" => assert!(
                num(r, "occlusion") <= 0.26 && num(r, "glare_peak") >= 250.0 && num(r, "motion_px") >= 1.0,
                "{r:?}"
            ),
            "defocus" => assert!((0.7..=2.0).contains(&num(r, "defocus_px")), "{r:?}"),
            "vibration" => assert!((0.05..=0.3).contains(&num(r, "vibration_deg")), "{r:?}"),
            _ => {}
        }
    }
    let rows = truth_rows(&refuse);
    assert!(rows.iter().all(|r| r["expect"] == "invalid"));
    let hidden = rows.iter().find(|r| r["case"] == "occluded_60").unwrap();
    assert!(num(hidden, "platform_hidden") >= 0.59, "{hidden:?}");

    // deterministic by --seed
    let again = temp("hard-again");
    let out = tiltcam()
        .args(["synth", "--kind", "hard", "--count", "1", "--seed", "5", "--out"])
        .arg(&again)
        .output()
        .unwrap();
    assert!(out.status.success());
    for i in 0..HARD_CASES.len() {
        let f = format!("images/{i:06}.png");
        assert!(
            std::fs::read(hard.join(&f)).unwrap() == std::fs::read(again.join(&f)).unwrap(),
            "{f} differs between two runs with seed 5"
        );
    }
    assert_eq!(std::fs::read(hard.join("truth.csv")).unwrap(), std::fs::read(again.join("truth.csv")).unwrap());

    // the scoring: every expect=invalid frame reported valid is valid_but_wrong,
    // named; none of them counts in the errors
    let v = eval_json(&refuse);
    eprintln!("refuse: {v}");
    assert_eq!(v["images"], REFUSE_CASES.len());
    assert_eq!(v["expect_invalid"], REFUSE_CASES.len());
    assert_eq!(v["error_images"], 0);
    assert_eq!(v["valid_but_wrong"], v["valid"], "every valid refuse frame is valid_but_wrong");
    let wrong = v["valid_but_wrong_images"].as_array().unwrap();
    assert_eq!(wrong.len() as u64, v["valid"].as_u64().unwrap());
    assert!(wrong.iter().all(|w| w["expect"] == "invalid" && w["error_deg"].is_null()));
    let cases = v["cases"].as_object().unwrap();
    assert_eq!(cases.len(), REFUSE_CASES.len());
    for (name, c) in cases {
        assert_eq!(c["images"], 1, "{name}");
        assert_eq!(c["expect_invalid"], 1, "{name}");
        assert_eq!(c["valid_but_wrong"], c["valid"], "{name}");
    }
    // Refused for what it is: most of the platform is not seen.
    assert_eq!(cases["occluded_60"]["invalid_reasons"]["platform_hidden"], 1, "occluded_60: {}", cases["occluded_60"]);
    let v = eval_json(&hard);
    eprintln!("hard: {v}");
    assert_eq!((v["images"].as_u64(), v["expect_invalid"].as_u64()), (Some(HARD_CASES.len() as u64), Some(0)));
    assert_eq!(v["error_images"], v["valid"]);
    assert_eq!(v["cases"].as_object().unwrap().len(), HARD_CASES.len());
    for d in [hard, refuse, again] {
        std::fs::remove_dir_all(&d).ok();
    }
}

#[test]
fn a_frame_marked_expect_invalid_but_measured_valid_is_valid_but_wrong() {
    // Ordinary frames tiltcam measures well, half of them marked to be
    // refused: the scorer must count those as the worst outcome whatever
    // their error, and keep them out of the error statistics.
    let dir = temp("eval-marked");
    small_set(&dir, SynthKind::Continuous, 6);
    let csv = dir.join("truth.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[0].push_str(",expect");
    for (i, l) in lines.iter_mut().enumerate().skip(1) {
        l.push_str(if i % 2 == 0 { ",invalid" } else { ",valid" });
    }
    std::fs::write(&csv, lines.join("\n") + "\n").unwrap();
    let v = eval_json(&dir);
    eprintln!("{v}");
    assert_eq!(v["expect_invalid"], 3);
    assert_eq!(v["valid"], 6, "these are ordinary frames: {v}");
    assert_eq!(v["valid_but_wrong"], 3);
    assert_eq!(v["error_images"], 3);
    let wrong: Vec<&str> =
        v["valid_but_wrong_images"].as_array().unwrap().iter().map(|w| w["file"].as_str().unwrap()).collect();
    assert_eq!(wrong, ["images/000001.png", "images/000003.png", "images/000005.png"]);
    std::fs::remove_dir_all(&dir).ok();
}
