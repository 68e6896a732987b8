#![allow(clippy::excessive_precision)]

use super::*;

const DATASET_MD_EXAMPLE: &str = "%YAML:1.0
---
image_width: 704
image_height: 396
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 811.17, 0., 352.18, 0., 811.26, 197.85, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.25, 3.84, 0., 0., 0. ]
";

/// The text with every matrix's numbers replaced by `...`.
fn layout(text: &str) -> String {
    let mut out = String::new();
    for line in text.lines() {
        match line.split_once("data: [") {
            Some((head, _)) => out.push_str(&format!("{head}data: [ ... ]\n")),
            None if line.starts_with("       ") => {} // a continuation of the numbers
            None => out.push_str(&format!("{line}\n")),
        }
    }
    out
}

fn precise() -> CameraModel {
    CameraModel {
        width: 1280,
        height: 720,
        fx: 1087.741910162058,
        fy: 1087.8491069326187,
        cx: 364.39985766766665,
        cy: 240.58796822091008,
        dist: [
            -0.087222752500863837,
            1.1577861744543154,
            0.0016784024803369183,
            0.007313352736858611,
            -46.300752493472658,
        ],
    }
}

#[test]
fn writes_the_dataset_md_layout() {
    let text = camera_yaml_string(&CameraModel::study()).unwrap();
    assert_eq!(layout(&text), layout(DATASET_MD_EXAMPLE), "{text}");
    assert_eq!(parse_camera_yaml(&text, "camera.yaml").unwrap(), CameraModel::study());
    assert_eq!(parse_camera_yaml(DATASET_MD_EXAMPLE, "camera.yaml").unwrap(), CameraModel::study());
}

#[test]
fn camera_yaml_round_trip_is_exact() {
    let cam = precise();
    let back = parse_camera_yaml(&camera_yaml_string(&cam).unwrap(), "camera.yaml").unwrap();
    assert_eq!(back, cam);
    let dir = std::env::temp_dir().join(format!("tiltcam-camfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("camera.yaml");
    write_camera_yaml(&p, &cam).unwrap();
    assert_eq!(read_camera_yaml(&p).unwrap(), cam);
    let e = write_camera_yaml(&dir.join("no/such/dir/camera.yaml"), &cam).unwrap_err().to_string();
    assert!(e.starts_with(&format!("{}: cannot write: ", dir.join("no/such/dir/camera.yaml").display())), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn reads_the_real_opencv_calibration_files() {
    let p = crate::repo_dir().join("../shared/data/chessboard/opencv_calibration.yaml");
    let p =
        if p.exists() { p } else { Path::new("/work/shared/data/chessboard/opencv_calibration.yaml").to_path_buf() };
    if !p.exists() {
        eprintln!("skipped: {} not present", p.display());
        return;
    }
    // written by cv2.FileStorage 5.1 (%YAML 1.2, shortest numbers)
    let cam = read_camera_yaml(&p).unwrap();
    assert_eq!((cam.width, cam.height), (720, 480));
    assert_eq!(cam.fx, 1087.741910162058);
    assert_eq!(cam.fy, 1087.8491069326187);
    assert_eq!(cam.cx, 364.39985766766665);
    assert_eq!(cam.cy, 240.58796822091008);
    assert_eq!(
        cam.dist,
        [-0.087222752500863837, 1.1577861744543154, 0.0016784024803369183, 0.007313352736858611, -46.300752493472658]
    );
    // written by cv::FileStorage 4.6 (%YAML:1.0, exponent notation)
    let c = read_camera_yaml(&p.with_file_name("opencv_calibration_opencv460.yaml")).unwrap();
    assert_eq!(c.fx, 1.0877394187485681e+03);
    assert_eq!(c.dist[4], -4.6371064103862153e+01);
}

const ROS: &str = "image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [500.5, 0, 320.25, 0, 501.5, 240.75, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.02, 0.001, -0.002, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [500, 0, 320, 0, 0, 500, 240, 0, 0, 0, 1, 0]
";

#[test]
fn reads_ros_camera_info() {
    let c = parse_camera_yaml(ROS, "left.yaml").unwrap();
    assert_eq!((c.width, c.height, c.fx, c.fy, c.cx, c.cy), (640, 480, 500.5, 501.5, 320.25, 240.75));
    assert_eq!(c.dist, [-0.1, 0.02, 0.001, -0.002, 0.0]);
    // flow-mapping form of the same
    let flow = "image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [500.5, 0, 320.25, 0, 501.5, 240.75, 0, 0, 1]}\ndistortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [-0.1, 0.02, 0.001, -0.002, 0]}\n";
    assert_eq!(parse_camera_yaml(flow, "f.yaml").unwrap(), c);
    // rational_polynomial with its extra terms zero is plumb_bob
    let rational = ROS.replace("plumb_bob", "rational_polynomial").replace(
        "cols: 5\n  data: [-0.1, 0.02, 0.001, -0.002, 0]",
        "cols: 8\n  data: [-0.1, 0.02, 0.001, -0.002, 0, 0, 0, 0]",
    );
    assert_eq!(parse_camera_yaml(&rational, "left.yaml").unwrap(), c);
}

#[test]
fn ros_camera_info_round_trips_and_is_yaml11_safe() {
    let cam = CameraModel {
        width: 720,
        height: 480,
        dist: [-0.087222752500863837, 1.1577861744543154, 1e-20, 0.007313352736858611, -46.300752493472658],
        ..precise()
    };
    let text = ros_camera_info_string(&cam, "cell 3 camera").unwrap();
    assert_eq!(parse_camera_yaml(&text, "camera_info.yaml").unwrap(), cam);
    assert_eq!(layout(&text), layout(ROS).replace("narrow_stereo", "cell 3 camera").replace("640", "720"), "{text}");
    assert!(text.contains("distortion_model: plumb_bob\n"), "{text}");
    // YAML 1.1 (PyYAML, rospy) reads a float only with a '.' and a signed exponent
    assert!(text.contains("1.0e-20") && !text.contains(" 1e-20"), "{text}");
    assert!(text.contains("projection_matrix:\n  rows: 3\n  cols: 4\n  data: [1087.741910162058, 0.0, 364.39985766766665, 0.0, 0.0, 1087.8491069326187"), "{text}");
    let dir = std::env::temp_dir().join(format!("tiltcam-rosfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("camera_info.yaml");
    write_ros_camera_info(&p, &cam, "tiltcam").unwrap();
    assert_eq!(read_camera_yaml(&p).unwrap(), cam);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn malformed_files_name_file_line_and_field() {
    let err = |text: &str| parse_camera_yaml(text, "camera.yaml").unwrap_err().to_string();
    let ex = DATASET_MD_EXAMPLE;
    assert_eq!(
        err(&ex.replace("0., 0., 1. ]\ndist", "0., 1. ]\ndist")),
        "camera.yaml:5: camera_matrix: rows x cols = 3 x 3 = 9 but data has 8 numbers"
    );
    // without rows/cols the count itself is checked
    let bad = "%YAML:1.0\n---\nimage_width: 704\nimage_height: 396\ncamera_matrix: [ 811.17, 0., 352.18, 0., 811.26, 197.85, 0., 1. ]\ndistortion_coefficients: [ 0, 0, 0, 0, 0 ]\n";
    assert_eq!(err(bad), "camera.yaml:5: camera_matrix: expected 9 numbers, found 8");
    // OpenCV's own parse errors keep their line, and name the field there
    let bad = ex.replace(
        "data: [ 811.17, 0., 352.18, 0., 811.26, 197.85, 0., 0., 1. ]",
        "data: [ 811.17, 0., 352.18,\n       0., 81x.26, 197.85, 0., 0., 1. ]",
    );
    assert_eq!(
        err(&bad),
        "camera.yaml:10: camera_matrix: not valid OpenCV FileStorage YAML: Missing , between the elements"
    );
    assert_eq!(
        err(&ex.replace("   cols: 3\n", "      cols: 3\n")),
        "camera.yaml:7: camera_matrix: not valid OpenCV FileStorage YAML: Incorrect indentation"
    );
    assert_eq!(
        err(&ex.replace("[ -0.25, 3.84, 0., 0., 0. ]", "[ -0.25, 3.84, 0., 0., 0.")),
        "camera.yaml:14: distortion_coefficients: not valid OpenCV FileStorage YAML: Missing , between the elements"
    );
    // what tiltcam calibrate used to write at the end (issue 16): the error says how to mend it
    let old = format!("{ex}opencv_version: 4.6.0\n");
    assert_eq!(err(&old), "camera.yaml:15: opencv_version: not valid OpenCV FileStorage YAML: Incorrect indentation ('4.6.0' is text to OpenCV only in double quotes: write \"4.6.0\")");
    assert_eq!(parse_camera_yaml(&old.replace("4.6.0", "\"4.6.0\""), "camera.yaml").unwrap(), CameraModel::study());
    assert_eq!(
        err(&ex.replace("   data: [ 811.17", "   data: [ wide")),
        "camera.yaml:5: camera_matrix: element 1 'wide' is not a number"
    );
    assert!(err(&ex.replace("image_height: 396\n", "")).starts_with("camera.yaml: image_height: missing"));
    assert_eq!(
        err(&ex.replace("image_width: 704", "image_width: wide")),
        "camera.yaml:3: image_width: 'wide' is not a number"
    );
    assert_eq!(
        err(&ex.replace("image_width: 704", "image_width: 704.5")),
        "camera.yaml:3: image_width: expected a whole number, found 704.5"
    );
    assert_eq!(
        err(&ex.replace("image_width: 704", "image_width: 0")),
        "camera.yaml:3: image_width: 0 is not a usable image size"
    );
    assert_eq!(
        err(&ex.replace("[ -0.25, 3.84, 0., 0., 0. ]", "[ -0.25, 3.84, 0. ]")),
        "camera.yaml:10: distortion_coefficients: rows x cols = 1 x 5 = 5 but data has 3 numbers"
    );
    assert_eq!(err(&ex.replace("   dt: d\n   data: [ -0.25", "   dt: q\n   data: [ -0.25")), "camera.yaml:10: distortion_coefficients: unknown matrix type dt: 'q' (tiltcam reads one-channel matrices: d, f, i, u, s, c, w)");
    assert_eq!(
        err(&ex.replace("811.26", "-811.26")),
        "camera.yaml:5: camera_matrix: focal lengths must be > 0, found fx 811.17, fy -811.26"
    );
    assert_eq!(
        err(&format!("{ex}image_width: 640\n")),
        "camera.yaml:15: image_width: duplicate key (remove one of the two)"
    );
    let e = read_camera_yaml(Path::new("/nonexistent/dir/camera.yaml")).unwrap_err().to_string();
    assert_eq!(e, "/nonexistent/dir/camera.yaml: file not found");
}

#[test]
fn malformed_camera_info_names_file_line_and_field() {
    let err = |text: &str| parse_camera_yaml(text, "left.yaml").unwrap_err().to_string();
    assert!(err(&ROS.replace("plumb_bob", "equidistant"))
        .starts_with("left.yaml:8: distortion_model: 'equidistant' is not supported"));
    assert_eq!(err(&ROS.replace("501.5", "50x.5")), "left.yaml:7: camera_matrix: invalid floating point (column 31)");
    assert_eq!(
        err(&ROS.replace("1, 0]\n", "1, 0\n")),
        "left.yaml:20: projection_matrix: unclosed bracket '[' (column 9)"
    );
    assert_eq!(
        err(&ROS.replace("image_width: 640", "image_width: wide")),
        "left.yaml:1: image_width: invalid i64 (column 14)"
    );
    assert!(err(&ROS.replace("image_height: 480\n", "")).starts_with("left.yaml: image_height: missing"));
    assert_eq!(
        err(&ROS.replace("cols: 5\n  data: [-0.1, 0.02, 0.001, -0.002, 0]", "cols: 5\n  data: [-0.1, 0.02]")),
        "left.yaml:9: distortion_coefficients: rows x cols = 1 x 5 = 5 but data has 2 numbers"
    );
    assert!(err(&format!("{ROS}image_width: 5\n"))
        .starts_with("left.yaml:21: image_width: duplicate mapping key: image_width"));
}

/// One read gives the model `read_camera_yaml` gives and the coverage
/// `CalibrationSource::of` gives (a bad coverage leaves the model good).
#[test]
fn read_calibration_gives_the_model_and_its_coverage_at_once() {
    let dir = std::env::temp_dir().join(format!("tiltcam-calibration-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cam = CameraModel::study();
    let map = CornerMap::of(cam.width, cam.height, [&[[10.0, 10.0], [700.0, 390.0]][..]]);
    let mut w = FileStorageWriter::new("camera.yaml").unwrap();
    write_camera_fields(&mut w, &cam).unwrap();
    map.write(&mut w).unwrap();
    let with_map = w.finish().unwrap();
    let bad_map = with_map
        .replace("corner_coverage: !!opencv-matrix\n   rows: 12", "corner_coverage: !!opencv-matrix\n   rows: 6");
    // None: the coverage is unreadable, and says so naming its key
    let cases = [
        ("with.yaml", with_map, Some(CalibrationSource::Recorded(map))),
        ("without.yaml", camera_yaml_string(&cam).unwrap(), Some(CalibrationSource::NotRecorded)),
        ("ros.yaml", ros_camera_info_string(&cam, "cam").unwrap(), Some(CalibrationSource::NotRecorded)),
        ("bad.yaml", bad_map, None),
    ];
    for (name, text, expected) in cases {
        let p = dir.join(name);
        std::fs::write(&p, &text).unwrap();
        let c = read_calibration(&p).unwrap();
        assert_eq!((c.model, &c.coverage), (read_camera_yaml(&p).unwrap(), &CalibrationSource::of(Some(&p))), "{name}");
        match expected {
            Some(coverage) => assert_eq!(c.coverage, coverage, "{name}"),
            None => assert!(
                matches!(&c.coverage, CalibrationSource::Unreadable(e) if e.contains("corner_coverage: rows x cols")),
                "{:?}",
                c.coverage
            ),
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
