//! The web page in a real browser: Playwright (PyPI) drives Debian's
//! chromium-headless-shell (tests/peers/web_page.py) against a running
//! `tiltcam demo --web` with a camera stall injected. The live image
//! loads, the readouts are the demo's own measurements (its live rows, frame
//! by frame), the alarm is shown with what to do, and a re-reference is
//! refused without the token and done with it. Peers from
//! tests/peers/setup-peers.sh (tests/run.sh runs it); this test never skips.

mod support;

use serde_json::Value;
use std::collections::HashMap;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::process::Command;
use support::web::WebDemo;

const SETUP_HINT: &str =
    "run `bash tests/peers/setup-peers.sh` (Playwright in .venv-peers, Debian's chromium-headless-shell)";

fn peer_python() -> PathBuf {
    let p = match std::env::var_os("TILTCAM_PEER_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => support::repo().join(".venv-peers/bin/python"),
    };
    assert!(p.exists(), "peer Python {} not found: {SETUP_HINT}", p.display());
    assert!(
        std::path::Path::new("/usr/bin/chromium-headless-shell").exists(),
        "/usr/bin/chromium-headless-shell not found: {SETUP_HINT}"
    );
    p
}

/// The demo's live rows: seq → (measured x, measured y) as printed (3 decimals).
fn rows(lines: &[String]) -> HashMap<u64, (String, String)> {
    lines
        .iter()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            Some((f.first()?.parse().ok()?, (f.get(3)?.to_string(), f.get(4)?.to_string())))
        })
        .collect()
}

/// The two numbers "X / Y" of the texture table's row `label` (cells tab-separated).
fn axis_pair(table: &str, label: &str) -> (f64, f64) {
    let row = table.lines().find(|l| l.starts_with(label)).unwrap_or_else(|| panic!("no row {label:?} in {table}"));
    let value = row.split('\t').nth(1).unwrap_or_else(|| panic!("row {row:?} has no value"));
    let (x, y) = value.split_once(" / ").unwrap_or_else(|| panic!("{label}: {value:?} is not X / Y"));
    let num = |s: &str| s.trim().parse::<f64>().unwrap_or_else(|_| panic!("{label}: {s:?} is not a number"));
    (num(x), num(y))
}

#[test]
fn the_page_shows_the_demo_and_guards_its_actions() {
    let python = peer_python();
    let dir = support::fresh_dir("web-browser");
    let token = "browser-test-token-0123456789";
    let token_file = dir.join("web-token");
    std::fs::write(&token_file, token).unwrap();
    std::fs::set_permissions(&token_file, std::fs::Permissions::from_mode(0o600)).unwrap();
    let shots = dir.join("shots");
    std::fs::create_dir_all(&shots).unwrap();
    // The demo's synthetic camera is a real calibration, so the page has a coverage map to draw.
    let camera = dir.join("camera.yaml");
    let chessboard = support::shared_data("chessboard").expect("shared/data/chessboard (the calibration's photos)");
    let calibrated = Command::new(env!("CARGO_BIN_EXE_tiltcam"))
        .args(["calibrate", "--board", "9x6", "--square", "24", "--images"])
        .arg(&chessboard)
        .arg("--out")
        .arg(&camera)
        .output()
        .unwrap();
    assert!(calibrated.status.success(), "calibrate: {}", String::from_utf8_lossy(&calibrated.stderr));
    let demo = WebDemo::start(
        "web-browser",
        1,
        &[
            "--seconds",
            "300",
            "--camera",
            camera.to_str().unwrap(),
            "--web-token",
            token_file.to_str().unwrap(),
            "--inject-faults",
            "camera_stall",
            "--fault-every",
            "40",
            "--fault-duration",
            "15",
            "--fault-count",
            "1",
        ],
    );
    let out = Command::new(&python)
        .arg(support::repo_file("tests/peers/web_page.py"))
        .arg(format!("http://{}/", demo.addr))
        .arg(token)
        .arg(&shots)
        .output()
        .expect("the Playwright script runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "web_page.py failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let steps: HashMap<String, Value> = stdout
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .map(|v| (v["step"].as_str().unwrap_or_default().to_string(), v))
        .collect();
    eprintln!("{stdout}");

    assert!(steps["image"]["natural_width"].as_u64().unwrap() > 0, "the live image loaded");

    let alarms = steps["alarm"]["texts"].to_string();
    assert!(alarms.contains("camera_stalled"), "the stall's alarm was shown: {alarms}");
    assert!(alarms.contains("cable"), "with what to do: {alarms}");

    // The readouts are the demo's measurements of the frames they name.
    let rows = rows(&demo.stdout.lock().unwrap());
    let readouts = steps["readouts"]["readouts"].as_array().unwrap();
    let mut matched = 0;
    for r in readouts.iter().filter(|r| r["valid"] == true) {
        let seq = r["seq"].as_u64().unwrap();
        if let Some((x, y)) = rows.get(&seq) {
            assert_eq!(
                (r["x"].as_str().unwrap(), r["y"].as_str().unwrap()),
                (&*format!("{x}°"), &*format!("{y}°")),
                "frame {seq}"
            );
            matched += 1;
        }
    }
    assert!(matched > 0, "no readout of a frame the demo printed: {readouts:?}");

    // The texture check: the bound and the achieved σ, each a number per axis.
    let texture = steps["texture"]["text"].as_str().unwrap();
    for label in ["bound, refined points", "bound, every platform pixel"] {
        let (x, y) = axis_pair(texture, label);
        assert!(x > 0.0 && y > 0.0 && x < 1.0 && y < 1.0, "{label}: {x} / {y} in {texture}");
    }
    // The newest measurement's σ (0 while a frame is invalid).
    let (x, y) = axis_pair(texture, "achieved σ");
    assert!((0.0..1.0).contains(&x) && (0.0..1.0).contains(&y), "achieved σ {x} / {y} in {texture}");

    // The live image's points, by what became of them: every reason in the legend, points kept.
    let legend = &steps["points"]["legend"];
    for reason in ["kept", "fit outlier", "lost by LK", "forward-backward", "patch differs", "left the image"] {
        assert!(legend[reason].is_u64(), "{reason} in the legend: {legend}");
    }
    assert!(legend["kept"].as_u64().unwrap() > 0, "points kept: {legend}");
    // in the colours the overlay draws them in, as the server gives them
    for r in tiltcam::web::render::reason_colours() {
        assert_eq!(steps["points"]["colours"][r.name], r.colour.as_str(), "{}'s colour", r.name);
    }

    // The coverage map is drawn: cells with the calibration's corners (green) and without.
    let coverage = &steps["coverage"];
    let drawn = &coverage["drawn"];
    let (reached, cells) = (drawn["reached"].as_u64().unwrap(), drawn["cells"].as_u64().unwrap());
    assert!(reached > 0 && reached < cells, "cells with corners: {coverage}");
    assert!(drawn["green_px"].as_u64().unwrap() > 0 && drawn["empty_px"].as_u64().unwrap() > 0, "{coverage}");
    let verdict = coverage["verdict"].as_str().unwrap();
    assert!(verdict.contains("cells under the platform's box"), "{verdict}");

    let refused = steps["re-reference without token"]["answer"].as_str().unwrap();
    assert!(refused.starts_with("refused"), "{refused}");
    assert!(steps["edit mode"]["answer"].as_str().unwrap().starts_with("done"));
    let done = steps["re-reference with token"]["answer"].as_str().unwrap();
    assert!(done.starts_with("done"), "{done}");
    assert_eq!(steps["epoch"]["text"], "reference epoch 2");
    assert!(steps["epoch"]["log"].as_str().unwrap().contains("REFUSED re-reference"), "the refusal is logged");

    for shot in ["page.jpg", "edit.jpg"] {
        let len = std::fs::metadata(shots.join(shot)).map(|m| m.len()).unwrap_or(0);
        assert!(len > 10_000, "{shot}: {len} bytes");
    }
    // The README's screenshot is page.jpg of a run: cp it to docs/web-page.jpg.
    eprintln!("screenshots in {}", shots.display());
}
