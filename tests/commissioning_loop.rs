//! Commissioning in the loop, through the binary: `tiltcam synth --board`
//! renders a set and the photo of a chessboard lying on its level platform,
//! `tiltcam reference` teaches the reference from that photo as a plant
//! engineer does (the command synth prints), and `tiltcam eval --reference`
//! measures the set against it, the truth staying the set's. The figures
//! are compared with those of the exact plane pose, and a board laid askew
//! with what geometry predicts.

mod support;

use nalgebra::{Rotation3, Vector3};
use std::path::{Path, PathBuf};
use tiltcam::dataset::Dataset;
use tiltcam::geometry::tilt::{relative_rotation, tilt_of_relative};
use tiltcam::telemetry::datasheet::{Datasheet, Sample};

use support::tiltcam;

/// Images of the rendered set: tilts uniform in ±10° on both axes.
const IMAGES: &str = "30";
const SEED: &str = "3";

fn run(c: &mut std::process::Command) -> String {
    let o = c.output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{c:?}\n{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    stdout
}

/// Render the set with a 9x6 board of 30-mm squares turned `turn_deg`, and
/// teach a reference from its board photo with the command synth prints.
fn synth_and_teach(work: &Path, name: &str, turn_deg: f64) -> (PathBuf, PathBuf) {
    let set = work.join(name);
    let turn = format!("{turn_deg}");
    let args = ["synth", "--kind", "continuous", "--count", IMAGES, "--seed", SEED, "--board", "9x6", "--square", "30"];
    let out = run(tiltcam().args(args).args(["--board-turn", &turn, "--out"]).arg(&set));
    let line = out.lines().find(|l| l.trim_start().starts_with("tiltcam reference")).unwrap_or_else(|| panic!("{out}"));
    let reference = work.join(format!("ref-{name}"));
    let words: Vec<String> = line
        .split_whitespace()
        .skip(1)
        .map(|w| if w == "REF" { reference.display().to_string() } else { w.to_string() })
        .collect();
    assert!(words.iter().any(|w| w == "--board-image"), "{line}");
    let taught = run(tiltcam().args(&words));
    eprintln!("{taught}");
    (set, reference)
}

struct Eval {
    rms: [f64; 2],
    sheet: serde_json::Value,
    /// file -> measured (x, y), valid images only
    measured: Vec<(String, [f64; 2])>,
}

fn eval(set: &Path, keyframe: Option<&Path>, csv: &Path) -> Eval {
    let mut c = tiltcam();
    c.args(["eval", "--json", "--dataset"]).arg(set).arg("--per-image").arg(csv);
    if let Some(k) = keyframe {
        c.arg("--reference").arg(k);
    }
    let j: serde_json::Value = serde_json::from_str(&run(&mut c)).unwrap();
    assert_eq!(j["valid_but_wrong"], 0, "{j}");
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap_or_else(|| panic!("no {n} in {head:?}"));
    let (f, mx, my, v) = (col("file"), col("meas_x_deg"), col("meas_y_deg"), col("valid"));
    let measured = lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|r| r[v] == "true" || r[v] == "1")
        .map(|r| (r[f].to_string(), [r[mx].parse().unwrap(), r[my].parse().unwrap()]))
        .collect();
    let rms = [j["rms_deg"]["tilt_x"].as_f64().unwrap(), j["rms_deg"]["tilt_y"].as_f64().unwrap()];
    Eval { rms, sheet: j["datasheet"].clone(), measured }
}

fn cross(e: &Eval) -> [f64; 2] {
    ["tilt_x", "tilt_y"].map(|a| e.sheet[a]["cross_axis"].as_f64().unwrap())
}

/// RMS over the images both measured validly of (a − b), per axis.
fn rms_difference(a: &Eval, b: &Eval) -> [f64; 2] {
    let mut se = [0.0; 2];
    let mut n = 0;
    for (file, ma) in &a.measured {
        if let Some((_, mb)) = b.measured.iter().find(|(g, _)| g == file) {
            for k in 0..2 {
                se[k] += (ma[k] - mb[k]).powi(2);
            }
            n += 1;
        }
    }
    assert!(n as f64 >= 0.9 * a.measured.len() as f64, "{n} images in common");
    se.map(|s| (s / n as f64).sqrt())
}

/// The platform frame a reference holds against the exact one, as the
/// rotation (exact platform frame → taught) from the two reference.yaml.
fn taught_rotation(exact: &Path, taught: &Path) -> Rotation3<f64> {
    let r = |p: &Path| Rotation3::new(Vector3::from(tiltcam::dataset::read_reference_yaml(p).unwrap().plane_rvec));
    r(exact).transpose() * r(taught)
}

/// What geometry alone predicts for a reference whose platform axes are
/// the true ones turned by `turn_deg` about the normal: every image's tilt
/// read in the turned axes, and the datasheet's cross-axis terms of that.
fn predicted_cross_axis(set: &Path, turn_deg: f64) -> [f64; 2] {
    let ds = Dataset::open(set).unwrap();
    let z = Rotation3::from_axis_angle(&Vector3::z_axis(), turn_deg.to_radians());
    let samples: Vec<Sample> = ds
        .iter()
        .map(|e| {
            let t = e.truth.as_ref().unwrap().tilt;
            let read = tilt_of_relative(&(z.transpose() * relative_rotation(&t) * z));
            Sample {
                tilt_deg: [t.tilt_x_deg, t.tilt_y_deg],
                error_deg: [read.tilt_x_deg - t.tilt_x_deg, read.tilt_y_deg - t.tilt_y_deg],
                class: None,
            }
        })
        .collect();
    let d = Datasheet::of(&samples);
    [d.tilt_x.cross_axis.unwrap(), d.tilt_y.cross_axis.unwrap()]
}

#[test]
fn a_reference_taught_from_a_board_on_the_platform_measures_like_the_exact_pose() {
    let work = support::fresh_dir("comm-loop-aligned");
    let (set, reference) = synth_and_teach(&work, "set", 0.0);
    let exact = eval(&set, None, &work.join("exact.csv"));
    let board = eval(&set, Some(&reference.join("reference.tkf")), &work.join("board.csv"));
    let diff = rms_difference(&board, &exact);
    let r = taught_rotation(&set.join("reference.yaml"), &reference.join("reference.yaml"));
    eprintln!(
        "taught plane off the exact by {:.4}°; RMS x/y exact {:.4}/{:.4}°, board-taught {:.4}/{:.4}°; per-image difference RMS {:.4}/{:.4}°; cross-axis exact {:?}, board {:?}",
        r.angle().to_degrees(),
        exact.rms[0],
        exact.rms[1],
        board.rms[0],
        board.rms[1],
        diff[0],
        diff[1],
        cross(&exact),
        cross(&board)
    );
    assert!(
        board.measured.len() >= exact.measured.len() - 1,
        "{} vs {} valid",
        board.measured.len(),
        exact.measured.len()
    );
    // Issue 15's commissioning-in-the-loop goal: the figures within 0.002° RMS of the exact pose's.
    for k in 0..2 {
        assert!((board.rms[k] - exact.rms[k]).abs() <= 0.002, "axis {k}: {} vs {}", board.rms[k], exact.rms[k]);
    }
    std::fs::remove_dir_all(&work).ok();
}

#[test]
fn a_board_laid_askew_turns_the_axes_by_its_angle() {
    const TURN_DEG: f64 = 0.5;
    let work = support::fresh_dir("comm-loop-askew");
    let (set, aligned) = synth_and_teach(&work, "set", 0.0);
    let (_, askew) = synth_and_teach(&work, "askew", TURN_DEG);
    let exact = eval(&set, None, &work.join("exact.csv"));
    let straight = eval(&set, Some(&aligned.join("reference.tkf")), &work.join("aligned.csv"));
    let turned = eval(&set, Some(&askew.join("reference.tkf")), &work.join("askew.csv"));
    // The turn the askew board actually taught, about the platform normal.
    let r = taught_rotation(&set.join("reference.yaml"), &askew.join("reference.yaml"));
    let taught_turn = r.scaled_axis().z.to_degrees();
    let predicted = predicted_cross_axis(&set, TURN_DEG);
    let (c_exact, c_straight, c_turned) = (cross(&exact), cross(&straight), cross(&turned));
    eprintln!(
        "askew board taught a turn of {taught_turn:.4}° (laid {TURN_DEG}°); cross-axis x/y: exact {c_exact:?}, aligned board {c_straight:?}, askew board {c_turned:?}, geometry predicts {predicted:?} on top of the exact; RMS askew {:.4}/{:.4}°",
        turned.rms[0], turned.rms[1]
    );
    // Geometry: a reference turned by ψ reads tilt_x + ψ·tilt_y and tilt_y − ψ·tilt_x.
    let psi = TURN_DEG.to_radians();
    assert!((predicted[0] - psi).abs() < 0.01 * psi && (predicted[1] + psi).abs() < 0.01 * psi, "{predicted:?}");
    // The askew board's cross-axis is the exact chain's plus what geometry
    // predicts for the turn it was laid at. Allowed on top: the turn its
    // pose taught beyond that (geometry: one unit of cross-axis per radian),
    // and as much as a board-taught reference moves any datasheet slope when
    // the board lies straight (its normal's error and the chain's response
    // to another reference), measured here with the aligned board.
    let moved = ["tilt_x", "tilt_y"]
        .iter()
        .flat_map(|a| ["scale_error", "cross_axis"].map(|t| (a, t)))
        .map(|(a, t)| (straight.sheet[a][t].as_f64().unwrap() - exact.sheet[a][t].as_f64().unwrap()).abs())
        .fold(0.0, f64::max);
    for k in 0..2 {
        let off = (c_turned[k] - c_exact[k] - predicted[k]).abs();
        let allowed = (taught_turn - TURN_DEG).abs().to_radians() + moved;
        eprintln!("axis {k}: askew off the prediction by {off:.6}, allowed {allowed:.6} (an aligned board moves the slopes by up to {moved:.6})");
        assert!(
            off <= allowed,
            "axis {k}: askew {} vs exact {} + predicted {}: off by {off}, allowed {allowed}",
            c_turned[k],
            c_exact[k],
            predicted[k]
        );
    }
    std::fs::remove_dir_all(&work).ok();
}
