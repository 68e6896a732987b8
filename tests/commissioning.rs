//! Commissioning: `tiltcam calibrate` on real chessboard photographs against
//! OpenCV's own calibration of them, live view selection on rendered frames,
//! and `tiltcam reference` (given pose and chessboard) on the rendered cell,
//! through the binary as a technician runs it.

mod support;

use nalgebra::{Rotation3, Vector3};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tiltcam::app::calibrate::{collect_live_views, views_of_folder};
use tiltcam::app::commission::KEYFRAME_FILE;
use tiltcam::app::config::AppConfig;
use tiltcam::app::source::build_source;
use tiltcam::camera::calibration::{calibrate, CalibrateOptions};
use tiltcam::camera::chessboard::{Board, BoardRenderer, BoardSize};
use tiltcam::camera::file_storage::FileStorageReader;
use tiltcam::camera::files::{read_camera_yaml, write_camera_yaml};
use tiltcam::camera::live::LiveConfig;
use tiltcam::camera::CameraModel;
use tiltcam::dataset::{
    read_reference_yaml, write_png_gray, write_synthetic_dataset, Dataset, PngLoader, SynthKind, SynthOptions,
};
use tiltcam::measure::chain::Chain;
use tiltcam::reference::file::read_keyframe;
use tiltcam::source::synthetic::{Renderer, SceneConfig};
use tiltcam::source::{FrameMeta, FrameSource, SourceError};

use support::tiltcam;

fn temp(name: &str) -> PathBuf {
    support::fresh_dir(&format!("comm-{name}"))
}

/// ../shared/data/NAME beside the clone (CI), else /work/shared/data/NAME.
fn shared_data(name: &str) -> Option<PathBuf> {
    let a = support::repo().join("../shared/data").join(name);
    let b = Path::new("/work/shared/data").join(name);
    [a, b].into_iter().find(|p| p.is_dir())
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn calibration_of_the_real_chessboard_photos_agrees_with_opencv() {
    let Some(dir) = shared_data("chessboard") else {
        eprintln!("skipped: shared/data/chessboard not present");
        return;
    };
    let size = BoardSize { cols: 9, rows: 6 };
    let fv = views_of_folder(&dir, size, false).unwrap();
    assert_eq!(fv.views.len(), 14, "no board in {:?}", fv.no_board);
    assert_eq!((fv.width, fv.height), (720, 480));

    // Our refined corners against OpenCV 5.1's (chessboard_corners.yaml).
    let corners = FileStorageReader::open(&dir.join("chessboard_corners.yaml")).unwrap();
    let mut worst = 0.0f64;
    for v in &fv.views {
        let key = v.name.trim_end_matches(".jpg");
        let m = corners.matrix(key).unwrap().unwrap().value;
        let vals = m.values;
        assert_eq!((vals.len(), m.shape), (108, Some((54, 2))));
        for (k, c) in v.corners.iter().enumerate() {
            worst = worst.max(((c[0] as f64 - vals[2 * k]).powi(2) + (c[1] as f64 - vals[2 * k + 1]).powi(2)).sqrt());
        }
    }
    eprintln!("largest corner difference to OpenCV 5.1's cornerSubPix: {worst:.5} px");
    assert!(worst < 0.01, "corners differ from OpenCV's by up to {worst} px");

    let board = Board::new(size, 0.024);
    let cal = calibrate(&fv.views, &board, fv.width, fv.height, &CalibrateOptions::default()).unwrap();
    let cv = read_camera_yaml(&dir.join("opencv_calibration.yaml")).unwrap();
    let c = cal.camera;
    eprintln!(
        "tiltcam fx {:.4} fy {:.4} cx {:.4} cy {:.4} RMS {:.6} | OpenCV fx {:.4} fy {:.4} cx {:.4} cy {:.4} RMS 0.073312 | rel. diff fx {:.2e} fy {:.2e} cx {:.2e} cy {:.2e}",
        c.fx, c.fy, c.cx, c.cy, cal.rms_px, cv.fx, cv.fy, cv.cx, cv.cy, rel(c.fx, cv.fx), rel(c.fy, cv.fy), rel(c.cx, cv.cx), rel(c.cy, cv.cy)
    );
    for (name, a, b) in [("fx", c.fx, cv.fx), ("fy", c.fy, cv.fy), ("cx", c.cx, cv.cx), ("cy", c.cy, cv.cy)] {
        assert!(rel(a, b) < 0.005, "{name}: tiltcam {a} vs OpenCV {b}");
    }
    assert!(rel(cal.rms_px, 0.073_311_986_047_376_97) < 0.02, "RMS {} vs OpenCV 0.0733", cal.rms_px);
    assert!(cal.dropped.is_empty() && cal.views.iter().all(|v| !v.outlier));
    // These photos keep the board in the middle of the frame: the advice must say so.
    assert!(cal.coverage.fraction() < 0.6, "{}", cal.coverage.map());
    assert!(cal.advice.iter().any(|a| a.contains("never in the top-left")), "{:?}", cal.advice);
    assert!(cal.advice.iter().any(|a| a.contains("--fix-k3")), "{:?}", cal.advice);
}

#[test]
fn calibrate_command_writes_opencv_and_ros_files_that_read_back() {
    let Some(dir) = shared_data("chessboard") else {
        eprintln!("skipped: shared/data/chessboard not present");
        return;
    };
    let out = temp("cal-cli");
    let (yaml, ros) = (out.join("camera.yaml"), out.join("camera_info.yaml"));
    let o = tiltcam()
        .args(["calibrate", "--board", "9x6", "--square", "24", "--images"])
        .arg(&dir)
        .arg("--out")
        .arg(&yaml)
        .arg("--ros-out")
        .arg(&ros)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}\n{}", stdout, String::from_utf8_lossy(&o.stderr));
    eprintln!("{stdout}");
    assert!(stdout.contains("RMS ") && stdout.contains("left14.jpg") && stdout.contains("coverage"), "{stdout}");
    let a = read_camera_yaml(&yaml).unwrap();
    let b = read_camera_yaml(&ros).unwrap();
    assert_eq!(a, b, "the OpenCV and the ROS file hold the same calibration");
    let cv = read_camera_yaml(&dir.join("opencv_calibration.yaml")).unwrap();
    assert!(rel(a.fx, cv.fx) < 0.005 && rel(a.cy, cv.cy) < 0.005);
    let text = std::fs::read_to_string(&yaml).unwrap();
    assert!(
        text.starts_with("%YAML:1.0\n---\nimage_width: 720\n")
            && text.contains("per_view_reprojection_errors: !!opencv-matrix"),
        "{text}"
    );

    // --fix-k3 gives OpenCV's CALIB_FIX_K3 result (opencv_calibration_fix_k3.yaml)
    let k3 = out.join("k3.yaml");
    let o = tiltcam()
        .args(["calibrate", "--board", "9x6", "--fix-k3", "--images"])
        .arg(&dir)
        .arg("--out")
        .arg(&k3)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let c = read_camera_yaml(&k3).unwrap();
    let cvk = read_camera_yaml(&dir.join("opencv_calibration_fix_k3.yaml")).unwrap();
    assert_eq!(c.dist[4], 0.0);
    for (a, b) in [(c.fx, cvk.fx), (c.fy, cvk.fy), (c.cx, cvk.cx), (c.cy, cvk.cy)] {
        assert!(rel(a, b) < 0.005, "{a} vs {b}");
    }
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn a_folder_without_a_usable_board_fails_plainly() {
    let Some(dir) = shared_data("chessboard") else {
        eprintln!("skipped: shared/data/chessboard not present");
        return;
    };
    let out = temp("cal-noboard");
    // the default board is 4x6; these photos show a 9x6 one
    let o = tiltcam().args(["calibrate", "--images"]).arg(&dir).arg("--out").arg(out.join("c.yaml")).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("no image shows the whole 4x6 board (14 images looked at)") && err.contains("INNER corners"),
        "{err}"
    );
    assert!(!out.join("c.yaml").exists());
    // a folder without images
    let o = tiltcam()
        .args(["calibrate", "--board", "9x6", "--images"])
        .arg(&out)
        .arg("--out")
        .arg(out.join("c.yaml"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no images (looked for jpg"), "{err}");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn live_calibration_without_a_camera_says_so() {
    let out = temp("live-nocam");
    let o = tiltcam()
        .args(["calibrate", "--live", "--device", "/dev/video-tiltcam-none", "--board", "9x6", "--out"])
        .arg(out.join("c.yaml"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("/dev/video-tiltcam-none") && err.contains("no such device") && err.contains("plugged in"),
        "{err}"
    );
    std::fs::remove_dir_all(&out).ok();
}

/// A "camera" showing a board held still at a series of poses, moving between them.
struct BoardShow {
    cam: CameraModel,
    frames: Vec<Vec<u8>>,
    next: usize,
}

impl FrameSource for BoardShow {
    fn width(&self) -> u32 {
        self.cam.width
    }
    fn height(&self) -> u32 {
        self.cam.height
    }
    fn period_ns(&self) -> u64 {
        33_333_333
    }
    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, SourceError> {
        let f = self.frames.get(self.next).ok_or(SourceError::EndOfStream)?;
        out.copy_from_slice(f);
        self.next += 1;
        Ok(FrameMeta { source_seq: self.next as u64, ..FrameMeta::default() })
    }
    fn describe(&self) -> String {
        "rendered board show".into()
    }
}

#[test]
fn live_view_selection_on_rendered_frames_recovers_the_camera() {
    let cam = CameraModel::study();
    let rend = BoardRenderer::new(&cam);
    let board = Board::new(BoardSize { cols: 9, rows: 6 }, 0.012);
    let c = board.centre();
    let centre = Vector3::new(c[0], c[1], c[2]);
    // Board centres over a 4 x 3 grid of the image, near its corners and in the middle, 0.5 m away,
    // tilted 20° about alternating axes, turned a little.
    let mut poses = Vec::new();
    let mut targets = Vec::new();
    for v in [112.0, 198.0, 284.0] {
        for u in [150.0, 285.0, 420.0, 555.0] {
            targets.push((u, v));
        }
    }
    for (u, v) in [(115.0, 85.0), (590.0, 85.0), (115.0, 311.0), (590.0, 311.0), (352.0, 198.0), (352.0, 198.0)] {
        targets.push((u, v));
    }
    for (i, (u, v)) in targets.iter().enumerate() {
        let a = 0.35 * if i % 2 == 0 { 1.0 } else { -1.0 };
        let axis = match i % 3 {
            0 => Vector3::new(a, 0.0, 0.0),
            1 => Vector3::new(0.0, a, 0.0),
            _ => Vector3::new(0.7 * a, 0.7 * a, 0.0),
        };
        let r = Rotation3::new(axis + Vector3::new(0.0, 0.0, 0.05 * i as f64 - 0.3));
        let target = cam.ray_of_distorted_pixel(*u, *v) * 0.5;
        poses.push((r, target - r * centre));
    }
    let mut frames = Vec::new();
    let blank = vec![140u8; (cam.width * cam.height) as usize];
    let mut images = Vec::new();
    for (r, t) in &poses {
        let mut img = blank.clone();
        rend.draw(&board, r, t, &mut img);
        images.push(img);
    }
    for (k, img) in images.iter().enumerate() {
        // moving in: the board half-way from the previous pose, then held still
        if k > 0 {
            let (r0, t0) = &poses[k - 1];
            let (r1, t1) = &poses[k];
            let mut mid = blank.clone();
            rend.draw(&board, &r0.slerp(r1, 0.5), &((t0 + t1) / 2.0), &mut mid);
            frames.push(mid);
        }
        frames.push(blank.clone()); // a frame without the board
        for _ in 0..6 {
            frames.push(img.clone());
        }
    }
    let mut src = BoardShow { cam, frames, next: 0 };
    let mut cfg = LiveConfig::for_image(cam.width, cam.height);
    cfg.min_views = 12;
    cfg.target_coverage = 0.75;
    let session = collect_live_views(&mut src, board.size(), cfg, 600.0, false).unwrap();
    let views = session.views();
    eprintln!(
        "{} views from {} frames, coverage {:.2}\n{}",
        views.len(),
        session.frames(),
        session.selector.coverage().fraction(),
        session.selector.coverage().map()
    );
    assert!(views.len() >= 12 && session.selector.coverage().fraction() >= 0.75);
    let cal = calibrate(&views, &board, cam.width, cam.height, &CalibrateOptions::default()).unwrap();
    let g = cal.camera;
    eprintln!("recovered fx {:.3} fy {:.3} cx {:.3} cy {:.3} k1 {:.4} k2 {:.4} RMS {:.4} px (true fx 811.17 fy 811.26 cx 352.18 cy 197.85 k1 -0.25 k2 3.84)", g.fx, g.fy, g.cx, g.cy, g.dist[0], g.dist[1], cal.rms_px);
    for (a, b) in [(g.fx, cam.fx), (g.fy, cam.fy), (g.cx, cam.cx), (g.cy, cam.cy)] {
        assert!(rel(a, b) < 0.005, "{a} vs {b}");
    }
    assert!(cal.rms_px < 0.2, "{}", cal.rms_px);
}

// ---------------------------------------------------------------------------
// tiltcam reference
// ---------------------------------------------------------------------------

use support::csv as list;

/// Measure every image of a dataset against a keyframe: (tilt x, tilt y, valid, inliers) per image.
fn measure_all(ds: &Dataset, kf: Arc<tiltcam::reference::ReferenceKeyframe>) -> Vec<(f64, f64, bool, u32)> {
    let vision = AppConfig::parse(tiltcam::app::DEMO_CONFIG, Path::new("demo.toml")).unwrap().vision();
    let mut chain = Chain::new(&ds.camera, kf, &vision).unwrap();
    let mut img = vec![0u8; ds.frame_len()];
    let mut loader = PngLoader::new();
    ds.iter()
        .enumerate()
        .map(|(i, e)| {
            loader.load_gray(&e.path, &mut img).unwrap();
            let o = chain.measure(&img, i as u64).unwrap().outcome;
            (o.tilt_x_deg, o.tilt_y_deg, o.valid, o.inliers as u32)
        })
        .collect()
}

#[test]
fn reference_from_a_given_pose_loads_and_measures_exactly_like_the_built_one() {
    let ds_dir = temp("ref-pose-ds");
    write_synthetic_dataset(
        &ds_dir,
        SynthKind::Continuous,
        &SynthOptions { count: Some(8), seed: 5, progress: false, ..SynthOptions::default() },
    )
    .unwrap();
    let ds = Dataset::open(&ds_dir).unwrap();
    let r = &ds.reference;
    let out = temp("ref-pose-out");
    let ext = r.platform_extent.unwrap();
    let o = support::reference_with_pose(
        &ds_dir.join("camera.yaml"),
        &[ds.reference_image_path()],
        &r.plane_rvec,
        &r.plane_tvec,
        &ext,
        &out,
    )
    .output()
    .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    eprintln!("{stdout}");
    assert!(stdout.contains("self-check") && stdout.contains("valid"), "{stdout}");

    // reference.yaml says the same pose; the folder is a dataset's head (camera.yaml + reference.yaml + image)
    let ry = read_reference_yaml(&out.join("reference.yaml")).unwrap();
    for i in 0..3 {
        assert!(
            (ry.plane_rvec[i] - r.plane_rvec[i]).abs() < 1e-12 && (ry.plane_tvec[i] - r.plane_tvec[i]).abs() < 1e-12
        );
    }
    assert_eq!(ry.platform_extent, r.platform_extent);
    assert_eq!(read_camera_yaml(&out.join("camera.yaml")).unwrap(), ds.camera);

    // the keyframe file against the keyframe built in memory from the same image and pose
    let loaded = read_keyframe(&out.join(KEYFRAME_FILE)).unwrap();
    let vision = AppConfig::parse(tiltcam::app::DEMO_CONFIG, Path::new("demo.toml")).unwrap().vision();
    let built = tiltcam::measure::reference::dataset_reference(&ds, &vision).unwrap();
    let k = &loaded.keyframe;
    assert_eq!(k.len(), built.len());
    assert_eq!(k.pixels, built.pixels);
    assert_eq!(k.points, built.points);
    assert_eq!(k.descriptors, built.descriptors);
    assert_eq!(k.image, built.image);
    assert_eq!(loaded.camera, ds.camera);
    // and every image measures the same against both
    let a = measure_all(&ds, Arc::new(loaded.keyframe));
    let b = measure_all(&ds, Arc::new(built));
    assert_eq!(a, b);
    assert!(a.iter().filter(|m| m.2).count() >= 7, "{a:?}");
    std::fs::remove_dir_all(&ds_dir).ok();
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn reference_from_a_chessboard_on_the_rendered_platform() {
    // The rendered cell's level platform, and the same with a 9x6 board (30 mm squares) laid at its centre, aligned with it.
    let ds_dir = temp("ref-board-ds");
    write_synthetic_dataset(
        &ds_dir,
        SynthKind::Continuous,
        &SynthOptions { count: Some(12), seed: 9, progress: false, ..SynthOptions::default() },
    )
    .unwrap();
    let ds = Dataset::open(&ds_dir).unwrap();
    let cam = ds.camera;
    let scene = SceneConfig::default();
    let renderer = Renderer::new(&cam, &scene);
    let mut level = vec![0u8; (cam.width * cam.height) as usize];
    renderer.render_reference(2.0, 77, 1, &mut level);
    let board = Board::new(BoardSize { cols: 9, rows: 6 }, 0.03);
    let r_ref = Rotation3::new(Vector3::from(scene.plane_rvec));
    let t_ref = Vector3::from(scene.plane_tvec);
    // board frame: x along x_p, y along -y_p (so z_b = -z_p), centred on the platform origin
    let flip = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let r_b = r_ref * flip;
    let c = board.centre();
    let t_b = t_ref - r_b * Vector3::new(c[0], c[1], c[2]);
    let mut with_board = level.clone();
    BoardRenderer::new(&cam).draw(&board, &r_b, &t_b, &mut with_board);
    let work = temp("ref-board");
    write_png_gray(&work.join("level.png"), cam.width, cam.height, &level).unwrap();
    write_png_gray(&work.join("board.png"), cam.width, cam.height, &with_board).unwrap();
    write_camera_yaml(&work.join("camera.yaml"), &cam).unwrap();
    let ext = scene.platform_extent;
    let teach = |image: &str, board_image: Option<&str>, out: &Path| {
        let mut c = tiltcam();
        c.args(["reference", "--board", "9x6", "--square", "30", "--camera"])
            .arg(work.join("camera.yaml"))
            .arg("--image")
            .arg(work.join(image));
        if let Some(b) = board_image {
            c.arg("--board-image").arg(work.join(b));
        }
        let o = c.arg(format!("--extent={}", list(&ext))).arg("--out").arg(out).output().unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
        eprintln!("{stdout}");
        stdout
    };
    // The board left on the platform in the one image: its own features are left out.
    let stdout = teach("board.png", None, &work.join("masked"));
    assert!(stdout.contains("features on the board's paper left out") && stdout.contains("valid"), "{stdout}");
    // The technician's way: the board photographed, taken away, the platform photographed.
    let out = work.join("ref");
    let stdout = teach("level.png", Some("board.png"), &out);
    assert!(!stdout.contains("left out"), "{stdout}");

    let ry = read_reference_yaml(&out.join("reference.yaml")).unwrap();
    let r_est = Rotation3::new(Vector3::from(ry.plane_rvec));
    let ang = (r_est.transpose() * r_ref).angle().to_degrees();
    let dt = (Vector3::from(ry.plane_tvec) - t_ref).norm();
    eprintln!("plane from the board: rotation off by {ang:.4}°, origin off by {:.3} mm", dt * 1e3);
    assert!(ang < 0.1, "{ang}°");
    assert!(dt < 0.002, "{dt} m");

    // The dataset's tilted frames (no board in them) measured against the board-made keyframe.
    let kf = read_keyframe(&out.join(KEYFRAME_FILE)).unwrap();
    let n_kf = kf.keyframe.len();
    let m = measure_all(&ds, Arc::new(kf.keyframe));
    let mut se = (0.0, 0.0, 0usize);
    for (meas, e) in m.iter().zip(ds.iter()) {
        let t = &e.truth.as_ref().unwrap().tilt;
        if meas.2 {
            se.0 += (meas.0 - t.tilt_x_deg).powi(2);
            se.1 += (meas.1 - t.tilt_y_deg).powi(2);
            se.2 += 1;
        }
    }
    let (rx, ry_) = ((se.0 / se.2 as f64).sqrt(), (se.1 / se.2 as f64).sqrt());
    eprintln!(
        "{} keyframe features; {}/{} valid; tilt RMS x {rx:.4}° y {ry_:.4}° against the board-made reference",
        n_kf,
        se.2,
        m.len()
    );
    assert!(se.2 >= 11, "{m:?}");
    assert!(rx < 0.15 && ry_ < 0.15, "{rx} {ry_}");
    std::fs::remove_dir_all(&ds_dir).ok();
    std::fs::remove_dir_all(&work).ok();
}

#[test]
fn reference_refuses_bad_input_plainly() {
    let work = temp("ref-bad");
    let cam = CameraModel::study();
    write_camera_yaml(&work.join("camera.yaml"), &cam).unwrap();
    // a plain gray image: no board
    write_png_gray(&work.join("plain.png"), cam.width, cam.height, &vec![128u8; (cam.width * cam.height) as usize])
        .unwrap();
    let run = |args: &[&str]| {
        let o = tiltcam()
            .arg("reference")
            .arg("--camera")
            .arg(work.join("camera.yaml"))
            .arg("--out")
            .arg(work.join("out"))
            .args(args)
            .output()
            .unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let plain = work.join("plain.png").display().to_string();
    let e = run(&["--image", &plain, "--plane-rvec=2.7,0,0", "--plane-tvec=0,0,0.9"]);
    assert!(e.contains("the image is blank (mean 128, contrast σ 0.0 gray levels)"), "{e}");
    // texture only in one corner: too few features on the platform
    let mut spot = vec![128u8; (cam.width * cam.height) as usize];
    for y in 200..216 {
        for x in 300..316 {
            spot[y * cam.width as usize + x] = if (x / 4 + y / 4) % 2 == 0 { 20 } else { 230 };
        }
    }
    write_png_gray(&work.join("spot.png"), cam.width, cam.height, &spot).unwrap();
    let e =
        run(&["--image", &work.join("spot.png").display().to_string(), "--plane-rvec=2.7,0,0", "--plane-tvec=0,0,0.9"]);
    assert!(e.contains("features on the platform (need 40)"), "{e}");
    let e = run(&["--image", &work.join("spot.png").display().to_string(), "--board", "9x6", "--square", "30"]);
    assert!(e.contains("no 9x6 board found") && e.contains("INNER corners"), "{e}");
    let e = run(&[
        "--image",
        &work.join("spot.png").display().to_string(),
        "--plane-rvec=2.7,0,0",
        "--plane-tvec=0,0,-0.9",
    ]);
    assert!(e.contains("in front of the camera"), "{e}");
    let e = run(&["--image", &plain, "--plane-rvec=2.7,0", "--plane-tvec=0,0,0.9"]);
    assert!(e.contains("expected 3 comma-separated numbers"), "{e}");
    let e = run(&["--image", &plain]);
    assert!(e.contains("--board") || e.contains("--plane-rvec"), "{e}");
    // an image of another size than the calibration
    write_png_gray(&work.join("small.png"), 320, 240, &vec![128u8; 320 * 240]).unwrap();
    let e = run(&[
        "--image",
        &work.join("small.png").display().to_string(),
        "--plane-rvec=2.7,0,0",
        "--plane-tvec=0,0,0.9",
    ]);
    assert!(e.contains("320x240, but the camera calibration is for 704x396"), "{e}");
    std::fs::remove_dir_all(&work).ok();
}

#[test]
fn a_v4l2_run_loads_the_keyframe_and_says_what_is_missing() {
    let work = temp("v4l2-run");
    let cam = CameraModel::study();
    write_camera_yaml(&work.join("camera.yaml"), &cam).unwrap();
    let base = "[camera]\nfile = \"camera.yaml\"\n[source]\nkind = \"v4l2\"\ndevice = \"/dev/video-tiltcam-none\"\n[plc]\nmode = \"off\"\n";
    let cfg_at = |text: &str| {
        let p = work.join("cell.toml");
        std::fs::write(&p, text).unwrap();
        AppConfig::load(&p).unwrap()
    };
    let err = |text: &str| match build_source(&cfg_at(text)) {
        Ok(_) => panic!("a v4l2 source opened without a camera"),
        Err(e) => format!("{e:#}"),
    };
    let e = err(base);
    assert!(e.contains("[reference] file") && e.contains("tiltcam reference"), "{e}");
    let e = err(&format!("{base}[reference]\nfile = \"nothere.tkf\"\n"));
    assert!(e.contains("nothere.tkf: file not found"), "{e}");
    // a real keyframe, taught from two frames of the still platform (averaged):
    // the reference is accepted, then the missing camera is named
    let (mut level, mut level2) =
        (vec![0u8; (cam.width * cam.height) as usize], vec![0u8; (cam.width * cam.height) as usize]);
    let renderer = Renderer::new(&cam, &SceneConfig::default());
    renderer.render_reference(2.0, 1, 1, &mut level);
    renderer.render_reference(2.0, 2, 1, &mut level2);
    write_png_gray(&work.join("level.png"), cam.width, cam.height, &level).unwrap();
    write_png_gray(&work.join("level2.png"), cam.width, cam.height, &level2).unwrap();
    let s = SceneConfig::default();
    let frames = [work.join("level.png"), work.join("level2.png")];
    let o = support::reference_with_pose(
        &work.join("camera.yaml"),
        &frames,
        &s.plane_rvec,
        &s.plane_tvec,
        &s.platform_extent,
        &work.join("ref"),
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, _, taught) = tiltcam::dataset::read_png_gray(&work.join("ref/images/reference.png")).unwrap();
    assert!(
        taught.iter().zip(level.iter().zip(&level2)).all(|(&t, (&a, &b))| t == (a as u32 + b as u32).div_ceil(2) as u8),
        "reference.png is the frames' rounded mean"
    );
    let with_ref = format!("{base}[reference]\nfile = \"ref/reference.tkf\"\n");
    let e = err(&with_ref);
    assert!(e.contains("/dev/video-tiltcam-none") && e.contains("no such device"), "{e}");
    // the same keyframe with another calibration is refused before the camera is opened
    let mut other = cam;
    other.fx *= 1.01;
    write_camera_yaml(&work.join("camera.yaml"), &other).unwrap();
    let e = err(&with_ref);
    assert!(e.contains("made with another calibration"), "{e}");
    // `tiltcam run` says the same, non-zero
    let o = tiltcam().args(["run", "--seconds", "1", "--config"]).arg(work.join("cell.toml")).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("made with another calibration"));
    std::fs::remove_dir_all(&work).ok();
}
