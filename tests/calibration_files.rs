//! The calibration and dataset files through the ecosystem's own readers:
//! the camera.yaml that `tiltcam calibrate` writes, read by OpenCV's C++
//! `cv::FileStorage` (through the opencv crate) and by `cv2.FileStorage` in
//! the peers' Python venv; the ROS camera_info it writes, read by PyYAML (as
//! rospy reads it); the holdout-sample datasets, written by another tool.
//!
//! The Python peers come from `tests/peers/setup-peers.sh`; without them the
//! Python checks fail in CI and are skipped, loudly, elsewhere.
//! `TILTCAM_PEER_PYTHON` overrides the interpreter.

mod support;

use opencv::core::{FileStorage, FileStorage_Mode, Mat, CV_64F};
use opencv::prelude::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use tiltcam::camera::corner_map::CalibrationSource;
use tiltcam::camera::files::{read_calibration, read_camera_yaml};
use tiltcam::camera::CameraModel;
use tiltcam::dataset::{read_reference_yaml, Dataset};

/// ../shared/data/NAME beside the clone (CI), else /work/shared/data/NAME.
fn shared_data(name: &str) -> Option<PathBuf> {
    let a = support::repo().join("../shared/data").join(name);
    let b = Path::new("/work/shared/data").join(name);
    [a, b].into_iter().find(|p| p.exists())
}

/// camera.yaml and camera_info.yaml from `tiltcam calibrate` on the real
/// chessboard photos (9x6 inner corners, 24 mm squares), made once.
fn calibrated() -> Option<&'static (PathBuf, PathBuf)> {
    static FILES: OnceLock<Option<(PathBuf, PathBuf)>> = OnceLock::new();
    FILES
        .get_or_init(|| {
            let Some(dir) = shared_data("chessboard") else {
                eprintln!("SKIPPED: shared/data/chessboard not present");
                return None;
            };
            let out = support::fresh_dir("calfiles");
            let (yaml, ros) = (out.join("camera.yaml"), out.join("camera_info.yaml"));
            let o = support::tiltcam()
                .args(["calibrate", "--board", "9x6", "--square", "24", "--images"])
                .arg(&dir)
                .arg("--out")
                .arg(&yaml)
                .arg("--ros-out")
                .arg(&ros)
                .output()
                .unwrap();
            assert!(
                o.status.success(),
                "{}\n{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            );
            Some((yaml, ros))
        })
        .as_ref()
}

fn mat_values(m: &Mat) -> Vec<f64> {
    let mut d = Mat::default();
    m.convert_to(&mut d, CV_64F, 1.0, 0.0).unwrap();
    d.data_typed::<f64>().unwrap().to_vec()
}

fn camera_matrix(c: &CameraModel) -> [f64; 9] {
    [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0]
}

#[test]
fn opencv_cpp_file_storage_reads_what_calibrate_writes() {
    let Some((yaml, ros)) = calibrated() else { return };
    let ours = read_camera_yaml(yaml).unwrap();
    // the ROS file is written through another library: the same numbers
    assert_eq!(read_camera_yaml(ros).unwrap(), ours);

    let fs = FileStorage::new(yaml.to_str().unwrap(), FileStorage_Mode::READ as i32, "").unwrap();
    assert!(fs.is_opened().unwrap());
    let node = |k: &str| fs.get_node(k).unwrap();
    assert_eq!((node("image_width").to_i32().unwrap(), node("image_height").to_i32().unwrap()), (720, 480));
    let k = node("camera_matrix").mat().unwrap();
    assert_eq!((k.rows(), k.cols()), (3, 3));
    assert_eq!(mat_values(&k), camera_matrix(&ours));
    let d = node("distortion_coefficients").mat().unwrap();
    assert_eq!((d.rows(), d.cols()), (1, 5));
    assert_eq!(mat_values(&d), ours.dist);
    // the calibration's evidence reads too
    assert_eq!(node("nr_of_frames").to_i32().unwrap(), 14);
    assert_eq!((node("board_width").to_i32().unwrap(), node("board_height").to_i32().unwrap()), (9, 6));
    assert_eq!(node("square_size").real().unwrap(), 0.024);
    assert_eq!(mat_values(&node("per_view_reprojection_errors").mat().unwrap()).len(), 14);
    assert_eq!(mat_values(&node("std_dev_intrinsics").mat().unwrap()).len(), 9);
    let names = node("image_names");
    assert_eq!(names.size().unwrap(), 14);
    assert_eq!(names.at(0).unwrap().string().unwrap(), "left01.jpg");
    assert_eq!(node("opencv_version").string().unwrap(), opencv::core::get_version_string().unwrap());
    eprintln!(
        "cv::FileStorage {}: fx {} fy {} cx {} cy {}",
        opencv::core::get_version_string().unwrap(),
        ours.fx,
        ours.fy,
        ours.cx,
        ours.cy
    );
}

/// The peers' Python, or None (skipped) outside CI when it is not installed.
fn peer_python() -> Option<PathBuf> {
    let p = std::env::var_os("TILTCAM_PEER_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| support::repo().join(".venv-peers/bin/python"));
    if p.exists() {
        return Some(p);
    }
    let hint = format!("peer Python {} not found: run tests/peers/setup-peers.sh", p.display());
    assert!(std::env::var_os("CI").is_none(), "{hint}");
    eprintln!("SKIPPED: {hint}");
    None
}

/// Run `script` (which prints one JSON value) with the peers' Python.
fn python_json(python: &Path, script: &str, args: &[&Path]) -> Value {
    let o = Command::new(python).arg("-c").arg(script).args(args).output().unwrap();
    assert!(
        o.status.success(),
        "python failed: {}\n(run tests/peers/setup-peers.sh)",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&o.stdout)))
}

/// Numbers the scripts print as Python's repr strings: Rust parses those
/// exactly (serde_json's own float parsing may miss by an ulp).
fn numbers(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_str().unwrap_or_else(|| panic!("{x} is not a repr string")).parse().unwrap())
        .collect()
}

const CV2_READ: &str = r#"
import cv2, json, sys
fs = cv2.FileStorage(sys.argv[1], cv2.FILE_STORAGE_READ)
n = fs.getNode
reprs = lambda xs: [repr(float(x)) for x in xs]
print(json.dumps({
    "version": cv2.__version__,
    "size": reprs([n("image_width").real(), n("image_height").real()]),
    "k": reprs(n("camera_matrix").mat().ravel()),
    "k_shape": reprs(n("camera_matrix").mat().shape),
    "dist": reprs(n("distortion_coefficients").mat().ravel()),
    "names": [n("image_names").at(i).string() for i in range(n("image_names").size())],
    "opencv_version": n("opencv_version").string(),
    "corner_coverage": n("corner_coverage").mat().astype(int).tolist(),
}))
"#;

#[test]
fn cv2_file_storage_reads_what_calibrate_writes() {
    let Some((yaml, _)) = calibrated() else { return };
    let Some(python) = peer_python() else { return };
    let ours = read_camera_yaml(yaml).unwrap();
    let v = python_json(&python, CV2_READ, &[yaml]);
    eprintln!("cv2 {}: {v}", v["version"]);
    assert_eq!(numbers(&v["size"]), [720.0, 480.0]);
    assert_eq!(numbers(&v["k_shape"]), [3.0, 3.0]);
    assert_eq!(numbers(&v["k"]), camera_matrix(&ours), "cv2 reads another camera matrix");
    assert_eq!(numbers(&v["dist"]), ours.dist);
    assert_eq!(v["names"].as_array().unwrap().len(), 14);
    assert_eq!(v["opencv_version"], opencv::core::get_version_string().unwrap());
    // The corners' coverage: a grid of whole counts cv2 reads as a matrix, the
    // same as tiltcam reads, holding every corner of the 14 views (9 x 6 each).
    let grid: Vec<Vec<u32>> = serde_json::from_value(v["corner_coverage"].clone()).unwrap();
    let CalibrationSource::Recorded(map) = read_calibration(yaml).unwrap().coverage else {
        panic!("calibrate records the corners' coverage")
    };
    assert_eq!((grid.len(), grid[0].len()), (map.rows, map.cols));
    assert_eq!(grid.concat(), map.counts, "cv2 reads other counts than tiltcam");
    assert_eq!(map.counts.iter().sum::<u32>(), 14 * 9 * 6);
    assert!(map.counts.contains(&0), "the views leave cells of the image without a corner: {grid:?}");
}

const PYYAML_READ: &str = r#"
import json, sys, yaml
info = yaml.safe_load(open(sys.argv[1]))
matrices = ("camera_matrix", "distortion_coefficients", "rectification_matrix", "projection_matrix")
floats = all(isinstance(x, float) for m in matrices for x in info[m]["data"])
for m in matrices:
    info[m]["data"] = [repr(x) for x in info[m]["data"]]
print(json.dumps({"info": info, "all_floats": floats}))
"#;

#[test]
fn pyyaml_reads_the_ros_camera_info_that_calibrate_writes() {
    let Some((yaml, ros)) = calibrated() else { return };
    let Some(python) = peer_python() else { return };
    let ours = read_camera_yaml(yaml).unwrap();
    let v = python_json(&python, PYYAML_READ, &[ros]);
    let info = &v["info"];
    assert_eq!(v["all_floats"], true, "YAML 1.1 reads some numbers as strings or ints: {info}");
    assert_eq!((info["image_width"].as_u64(), info["image_height"].as_u64()), (Some(720), Some(480)));
    assert_eq!(info["distortion_model"], "plumb_bob");
    assert_eq!(numbers(&info["camera_matrix"]["data"]), camera_matrix(&ours));
    assert_eq!(numbers(&info["distortion_coefficients"]["data"]), ours.dist);
    let p = numbers(&info["projection_matrix"]["data"]);
    assert_eq!((p[0], p[2], p[5], p[6], p[10]), (ours.fx, ours.cx, ours.fy, ours.cy, 1.0));
}

#[test]
fn the_holdout_sample_datasets_still_load() {
    let Some(root) = shared_data("holdout-sample") else {
        eprintln!("SKIPPED: shared/data/holdout-sample not present");
        return;
    };
    let mut sets: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("camera.yaml").exists())
        .collect();
    sets.sort();
    assert_eq!(sets.len(), 5, "{sets:?}");
    for dir in sets {
        let ds = Dataset::open(&dir).unwrap_or_else(|e| panic!("{e}"));
        // the numbers as the other tool wrote them, to the bit
        assert_eq!(ds.camera, CameraModel::study(), "{}", dir.display());
        let r = read_reference_yaml(&dir.join("reference.yaml")).unwrap();
        assert_eq!(r, ds.reference);
        assert_eq!(r.image, "reference.png");
        assert_eq!(r.plane_rvec, [-3.093344989000, -0.036430658000, -0.055868083000]);
        assert_eq!(r.plane_tvec, [0.012000000000, -0.008000000000, 0.660000000000]);
        assert_eq!(r.pivot, [0.0, 0.0, -0.03]);
        assert_eq!(r.platform_extent, Some([-0.25, 0.25, -0.2, 0.2]));
        assert!(!ds.is_empty());
    }
}
