//! Commissioning: `tiltcam calibrate` (the camera, from chessboard images or
//! live from the V4L2 camera) and `tiltcam reference` (the level platform:
//! its plane pose and its reference keyframe), and loading that keyframe for
//! `tiltcam run` with a V4L2 camera.

use super::config::AppConfig;
use crate::camera::calibration::{calibrate, CalibrateOptions, Calibration, View};
use crate::camera::chessboard::{find_corners, read_gray, Board, BoardSize};
use crate::camera::files::{read_camera_yaml, write_camera_yaml, write_ros_camera_info};
use crate::camera::live::{LiveConfig, LiveSession, Step};
use crate::camera::CameraModel;
use crate::dataset::{write_png_gray, write_reference_yaml, Reference, IMAGES_DIR, REFERENCE_FILE};
use crate::measure::chain::{Chain, VisionConfig};
use crate::measure::reference::build_reference;
use crate::reference::file::{read_keyframe, write_keyframe, KeyframeFile};
use crate::reference::teach::{check_texture, drop_board_features, plane_from_board, plane_pose};
use crate::reference::{PlanePose, ReferenceKeyframe, MIN_REFERENCE_FEATURES};
use crate::source::v4l2::{V4l2Config, V4l2Source};
use crate::source::FrameSource;
use anyhow::{anyhow, bail, Context, Result};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

/// The keyframe file's name in a reference directory.
pub const KEYFRAME_FILE: &str = "reference.tkf";
/// The reference image's path in a reference directory (DATASET.md layout).
pub const REFERENCE_IMAGE: &str = "images/reference.png";

fn parse_list<const N: usize>(s: &str, what: &str) -> Result<[f64; N], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("{what}: '{s}' is not {N} comma-separated numbers"))?;
    if v.len() != N || v.iter().any(|x| !x.is_finite()) {
        return Err(format!("{what}: expected {N} comma-separated numbers, found '{s}'"));
    }
    Ok(v.try_into().unwrap())
}

fn vec3(s: &str) -> Result<[f64; 3], String> {
    parse_list::<3>(s, "expected rx,ry,rz / tx,ty,tz / px,py,pz")
}
fn extent4(s: &str) -> Result<[f64; 4], String> {
    let e = parse_list::<4>(s, "--extent")?;
    if !(e[0] < e[1] && e[2] < e[3]) {
        return Err(format!(
            "--extent {s}: expected xmin,xmax,ymin,ymax with xmin < xmax and ymin < ymax (metres on the platform)"
        ));
    }
    Ok(e)
}

/// `tiltcam calibrate`
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// Folder of chessboard images (JPEG, PNG, BMP, TIFF, PPM/PGM), one view each.
    #[arg(long, value_name = "DIR", conflicts_with = "live", required_unless_present = "live")]
    pub images: Option<PathBuf>,
    /// Take the views live from the V4L2 camera.
    #[arg(long)]
    pub live: bool,
    /// --live: the camera device.
    #[arg(long, default_value = "/dev/video0")]
    pub device: PathBuf,
    /// --live: image size WxH to ask the camera for.
    #[arg(long, default_value = "1280x720", value_parser = parse_size)]
    pub size: (u32, u32),
    /// --live: frames per second to ask for.
    #[arg(long, default_value_t = 30)]
    pub fps: u32,
    /// --live: give up after this many seconds.
    #[arg(long, default_value_t = 600.0)]
    pub timeout: f64,
    /// Inner corners of the board, WxH (a board of 10x7 squares has 9x6).
    #[arg(long, default_value = "4x6")]
    pub board: BoardSize,
    /// Side of one square in millimetres (only distances depend on it).
    #[arg(long, default_value_t = 25.0)]
    pub square: f64,
    /// Where to write camera.yaml (OpenCV FileStorage YAML).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write ROS camera_info YAML here.
    #[arg(long, value_name = "FILE")]
    pub ros_out: Option<PathBuf>,
    /// Fix k3 = 0 (safer when the views do not reach the image corners).
    #[arg(long)]
    pub fix_k3: bool,
    /// Keep views whose reprojection error marks them as outliers.
    #[arg(long)]
    pub keep_outliers: bool,
    /// Print the result as JSON on stdout instead of the report.
    #[arg(long)]
    pub json: bool,
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (a, b) = s.split_once(['x', 'X']).ok_or_else(|| format!("'{s}' is not WxH"))?;
    let (w, h) = (
        a.parse::<u32>().map_err(|_| format!("'{s}' is not WxH"))?,
        b.parse::<u32>().map_err(|_| format!("'{s}' is not WxH"))?,
    );
    if w == 0 || h == 0 {
        return Err(format!("'{s}': width and height must be > 0"));
    }
    Ok((w, h))
}

const IMAGE_EXTS: &[&str] = &["jpg", "jpeg", "png", "bmp", "tif", "tiff", "ppm", "pgm", "pnm"];

/// What calibrating a folder found, besides the calibration.
pub struct FolderViews {
    pub views: Vec<View>,
    pub no_board: Vec<String>,
    pub unreadable: Vec<(String, String)>,
    pub width: u32,
    pub height: u32,
}

/// Find the board in every image of a folder.
pub fn views_of_folder(dir: &Path, board: BoardSize, progress: bool) -> Result<FolderViews> {
    let rd = std::fs::read_dir(dir).with_context(|| format!("{}: cannot list the folder", dir.display()))?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| IMAGE_EXTS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{}: no images (looked for {})", dir.display(), IMAGE_EXTS.join(", "));
    }
    let mut out = FolderViews { views: Vec::new(), no_board: Vec::new(), unreadable: Vec::new(), width: 0, height: 0 };
    for (i, f) in files.iter().enumerate() {
        let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if progress {
            eprint!("\rcalibrate: looking for the {board} board in {}/{} {name}        ", i + 1, files.len());
        }
        let img = match read_gray(f) {
            Ok(i) => i,
            Err(e) => {
                out.unreadable.push((name, format!("{e:#}")));
                continue;
            }
        };
        if out.width == 0 {
            (out.width, out.height) = (img.width, img.height);
        } else if (img.width, img.height) != (out.width, out.height) {
            bail!(
                "{}: {}x{}, but the images before it are {}x{} — calibrate one camera at one resolution per run",
                f.display(),
                img.width,
                img.height,
                out.width,
                out.height
            );
        }
        match find_corners(&img, board, false)? {
            Some(c) => out.views.push(View { name, corners: c }),
            None => out.no_board.push(name),
        }
    }
    if progress {
        eprintln!();
    }
    Ok(out)
}

#[derive(serde::Serialize)]
struct CalibrationJson {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    dist: [f64; 5],
    rms_px: f64,
    std_dev: [f64; 9],
    views: Vec<(String, f64)>,
    dropped_outliers: Vec<(String, f64)>,
    no_board: Vec<String>,
    unreadable: Vec<String>,
    coverage: f64,
    advice: Vec<String>,
}

fn write_outputs(cal: &Calibration, a: &CalibrateArgs) -> Result<()> {
    cal.write_camera_yaml(&a.out)?;
    if let Some(r) = &a.ros_out {
        let name = a.out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "camera".into());
        write_ros_camera_info(r, &cal.camera, &name)?;
    }
    Ok(())
}

pub fn calibrate_command(a: &CalibrateArgs) -> Result<ExitCode> {
    if !(a.square.is_finite() && a.square > 0.0) {
        bail!("--square {}: the side of a square in millimetres must be > 0", a.square);
    }
    let board = Board::new(a.board, a.square / 1000.0);
    let opts = CalibrateOptions { fix_k3: a.fix_k3, drop_outliers: !a.keep_outliers };
    if a.live {
        return calibrate_live(a, &board, &opts);
    }
    let dir = a.images.as_ref().expect("clap: --images or --live");
    let fv = views_of_folder(dir, a.board, !a.json && std::io::stderr().is_terminal())?;
    for (n, e) in &fv.unreadable {
        eprintln!("calibrate: {n}: skipped, {e}");
    }
    if fv.views.is_empty() {
        bail!(
            "{}: no image shows the whole {} board ({} images looked at). --board counts the INNER corners, columns x rows \
             (a board of 10x7 squares is 9x6); the whole board must be in the image, sharp and evenly lit",
            dir.display(),
            a.board,
            fv.no_board.len() + fv.unreadable.len()
        );
    }
    let cal = calibrate(&fv.views, &board, fv.width, fv.height, &opts)
        .with_context(|| format!("{}: calibration", dir.display()))?;
    write_outputs(&cal, a)?;
    if a.json {
        let j = CalibrationJson {
            width: cal.camera.width,
            height: cal.camera.height,
            fx: cal.camera.fx,
            fy: cal.camera.fy,
            cx: cal.camera.cx,
            cy: cal.camera.cy,
            dist: cal.camera.dist,
            rms_px: cal.rms_px,
            std_dev: cal.std_dev,
            views: cal.views.iter().map(|v| (v.name.clone(), v.rms_px)).collect(),
            dropped_outliers: cal.dropped.iter().map(|v| (v.name.clone(), v.rms_px)).collect(),
            no_board: fv.no_board.clone(),
            unreadable: fv.unreadable.iter().map(|(n, _)| n.clone()).collect(),
            coverage: cal.coverage.fraction(),
            advice: cal.advice.clone(),
        };
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "calibrated from {} of {} images (board {} inner corners, {} mm squares)",
            cal.views.len(),
            cal.views.len() + cal.dropped.len() + fv.no_board.len() + fv.unreadable.len(),
            a.board,
            a.square
        );
        for n in &fv.no_board {
            println!("  {n:<24} no {} board found (not used)", a.board);
        }
        print!("{}", cal.report());
        println!(
            "wrote {}{}",
            a.out.display(),
            a.ros_out.as_ref().map(|r| format!(" and {}", r.display())).unwrap_or_default()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Take views from any frame source until the selector has enough; progress on stderr.
pub fn collect_live_views(
    src: &mut dyn FrameSource,
    board: BoardSize,
    cfg: LiveConfig,
    timeout_s: f64,
    progress: bool,
) -> Result<LiveSession> {
    let (w, h) = (src.width(), src.height());
    let mut session = LiveSession::new(w, h, board, cfg);
    let mut buf = vec![0u8; (w * h) as usize];
    let t0 = std::time::Instant::now();
    let tty = std::io::stderr().is_terminal();
    let mut last = String::new();
    loop {
        if t0.elapsed().as_secs_f64() > timeout_s {
            bail!(
                "gave up after {timeout_s:.0} s with {} views and {:.0} % coverage (need {} views and {:.0} %); raise --timeout, or calibrate from saved images with --images",
                session.selector.views().len(),
                session.selector.coverage().fraction() * 100.0,
                cfg.min_views,
                cfg.target_coverage * 100.0
            );
        }
        src.next_frame(&mut buf).map_err(|e| anyhow!("{}: {e}", src.describe()))?;
        let step = session.feed(&buf)?;
        if progress {
            let line = session.progress(&step);
            if tty {
                eprint!("\r{line:<110}");
            } else if line != last || matches!(step, Step::Taken { .. }) {
                eprintln!("{line}");
            }
            last = line;
            if matches!(step, Step::Taken { .. }) && tty {
                eprintln!();
                eprint!("{}", session.selector.coverage().map());
            }
        }
        if step == Step::Done {
            if progress && tty {
                eprintln!();
            }
            return Ok(session);
        }
    }
}

fn calibrate_live(a: &CalibrateArgs, board: &Board, opts: &CalibrateOptions) -> Result<ExitCode> {
    let (w, h) = a.size;
    let mut src =
        V4l2Source::open(&V4l2Config::new(&a.device, w, h, a.fps)).map_err(|e| anyhow!("calibrate --live: {e}"))?;
    eprintln!("calibrate --live: {} — show the {} board: hold it still in one place at a time, over the whole image and at different angles", src.describe(), a.board);
    let cfg = LiveConfig::for_image(w, h);
    let session = collect_live_views(&mut src, a.board, cfg, a.timeout, true)?;
    let views = session.views();
    let cal = calibrate(&views, board, w, h, opts)?;
    write_outputs(&cal, a)?;
    print!("{}", cal.report());
    println!("wrote {} ({} frames looked at)", a.out.display(), session.frames());
    Ok(ExitCode::SUCCESS)
}

/// `tiltcam reference`
#[derive(Debug, Clone, clap::Args)]
pub struct ReferenceArgs {
    /// The camera calibration (camera.yaml or ROS camera_info).
    #[arg(long)]
    pub camera: PathBuf,
    /// Image of the level platform, as the camera delivers it (distorted).
    /// Give it several times (frames of the still platform, same exposure):
    /// they are averaged, which divides the reference's sensor noise by
    /// √N — and every later measurement compares a frame with this image.
    #[arg(long, required = true)]
    pub image: Vec<PathBuf>,
    /// Inner corners WxH of a chessboard lying flat on the level platform.
    #[arg(long, requires = "square", conflicts_with_all = ["plane_rvec", "plane_tvec"], required_unless_present = "plane_rvec")]
    pub board: Option<BoardSize>,
    /// Side of one square of that board, millimetres.
    #[arg(long)]
    pub square: Option<f64>,
    /// The board photographed separately (before it was taken away); by
    /// default the board is in --image and its features are left out.
    #[arg(long, requires = "board")]
    pub board_image: Option<PathBuf>,
    /// Known plane pose instead of a board: Rodrigues vector rx,ry,rz (rad), platform → camera.
    #[arg(long, value_parser = vec3, allow_hyphen_values = true, requires = "plane_tvec")]
    pub plane_rvec: Option<[f64; 3]>,
    /// Known plane pose: translation tx,ty,tz (metres).
    #[arg(long, value_parser = vec3, allow_hyphen_values = true, requires = "plane_rvec")]
    pub plane_tvec: Option<[f64; 3]>,
    /// Where the platform is on its plane: xmin,xmax,ymin,ymax (metres, platform frame).
    #[arg(long, value_parser = extent4, allow_hyphen_values = true)]
    pub extent: Option<[f64; 4]>,
    /// The point the platform tilts about, px,py,pz (metres, platform frame).
    #[arg(long, value_parser = vec3, allow_hyphen_values = true, default_value = "0,0,0")]
    pub pivot: [f64; 3],
    /// rt-config whose [orb] section the appliance runs with (default: the built-in one).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output folder: reference.yaml, images/reference.png, reference.tkf, camera.yaml.
    #[arg(long)]
    pub out: PathBuf,
}

/// What `tiltcam reference` made.
pub struct Taught {
    pub plane: PlanePose,
    pub keyframe: ReferenceKeyframe,
    pub board_features_dropped: usize,
    pub board_rms_px: Option<f64>,
}

/// Build the reference keyframe of a level platform image, from a board or a given pose.
pub fn teach(
    cam: &CameraModel,
    image: &[u8],
    board_img: Option<&[u8]>,
    a: &ReferenceArgs,
    vision: &VisionConfig,
) -> Result<Taught> {
    // A covered lens, lights off or a wrong exposure: say so before anything else.
    let n = image.len().max(1) as f64;
    let mean = image.iter().map(|&v| v as f64).sum::<f64>() / n;
    let sd = (image.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
    if sd < 2.0 {
        bail!("{}: the image is blank (mean {mean:.0}, contrast σ {sd:.1} gray levels): lens cap, lights, exposure or the wrong camera?", a.first_image().display());
    }
    let (plane, board) = match (a.board, a.plane_rvec, a.plane_tvec) {
        (Some(bs), _, _) => {
            let square = a.square.ok_or_else(|| anyhow!("--board needs --square MM"))?;
            if !(square.is_finite() && square > 0.0) {
                bail!("--square {square}: the side of a square in millimetres must be > 0");
            }
            let board = Board::new(bs, square / 1000.0);
            let src = board_img.unwrap_or(image);
            let g = crate::camera::chessboard::GrayImage { width: cam.width, height: cam.height, pixels: src.to_vec() };
            let which = a.board_image.as_deref().unwrap_or(a.first_image());
            let corners = find_corners(&g, bs, false)?.ok_or_else(|| {
                anyhow!(
                    "{}: no {bs} board found — --board counts the INNER corners (10x7 squares = 9x6); the whole board must be in view, flat on the platform, sharp and evenly lit",
                    which.display()
                )
            })?;
            let bp = plane_from_board(cam, &board, &corners)?;
            (plane_pose(&bp, a.pivot, a.extent), Some((board, bp)))
        }
        (None, Some(r), Some(t)) => {
            if t[2] <= 0.0 {
                bail!("--plane-tvec: the platform must be in front of the camera (tz > 0), found tz = {}", t[2]);
            }
            (PlanePose::from_rvec_tvec(r, t, a.pivot, a.extent), None)
        }
        _ => bail!("give the plane either by a board (--board WxH --square MM) or by --plane-rvec and --plane-tvec"),
    };
    let mut kf = build_reference(cam, image, plane, &vision.orb).map_err(|e| {
        // OrbExtractor::extract fails inside OpenCV (an empty descriptor Mat)
        // when the image has no corner at all: say what that means.
        if format!("{e:#}").contains("Mat is not continuous") {
            anyhow!("{}: ORB found no corners at all — 0 features on the platform (need {MIN_REFERENCE_FEATURES}): the surface is too plain, dark or out of focus", a.first_image().display())
        } else {
            e
        }
    })?;
    let mut dropped = 0;
    if let Some((board, bp)) = &board {
        if a.board_image.is_none() {
            dropped = drop_board_features(&mut kf, board, bp);
            if kf.len() < MIN_REFERENCE_FEATURES {
                bail!("{}: without the board's own features only {} remain on the platform (need {MIN_REFERENCE_FEATURES}): the board hides the texture — photograph the platform again without the board and pass the board photo as --board-image", a.first_image().display(), kf.len());
            }
        }
    }
    Ok(Taught { plane, keyframe: kf, board_features_dropped: dropped, board_rms_px: board.map(|(_, bp)| bp.rms_px) })
}

impl ReferenceArgs {
    /// The first `--image` (the one errors name).
    pub fn first_image(&self) -> &Path {
        &self.image[0]
    }
}

/// The mean of the `--image` frames of the still platform (rounded), each
/// checked against the calibration's size.
fn load_averaged(paths: &[PathBuf], cam: &CameraModel) -> Result<Vec<u8>> {
    let mut sum = vec![0u32; (cam.width * cam.height) as usize];
    for p in paths {
        for (s, &v) in sum.iter_mut().zip(&load_image(p, cam)?) {
            *s += v as u32;
        }
    }
    let n = paths.len().max(1) as u32;
    Ok(sum.iter().map(|&s| ((s + n / 2) / n) as u8).collect())
}

fn load_image(path: &Path, cam: &CameraModel) -> Result<Vec<u8>> {
    let g = read_gray(path)?;
    if (g.width, g.height) != (cam.width, cam.height) {
        bail!(
            "{}: {}x{}, but the camera calibration is for {}x{}",
            path.display(),
            g.width,
            g.height,
            cam.width,
            cam.height
        );
    }
    Ok(g.pixels)
}

fn now_unix() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

pub fn reference_command(a: &ReferenceArgs) -> Result<ExitCode> {
    let cam = read_camera_yaml(&a.camera)?;
    let vision = match &a.config {
        Some(p) => AppConfig::load(p)?.vision(),
        None => AppConfig::parse(super::DEMO_CONFIG, Path::new("rt-config/demo.toml (built in)"))?.vision(),
    };
    let image = load_averaged(&a.image, &cam)?;
    let board_img = a.board_image.as_ref().map(|p| load_image(p, &cam)).transpose()?;
    let t = teach(&cam, &image, board_img.as_deref(), a, &vision)?;
    let tex = check_texture(&t.keyframe);

    std::fs::create_dir_all(a.out.join(IMAGES_DIR))
        .with_context(|| format!("{}: cannot create the folder", a.out.display()))?;
    write_png_gray(&a.out.join(REFERENCE_IMAGE), cam.width, cam.height, &image)?;
    let rvec = t.plane.r_ref.scaled_axis();
    let r = Reference {
        image: REFERENCE_IMAGE.into(),
        plane_rvec: [rvec.x, rvec.y, rvec.z],
        plane_tvec: [t.plane.t_ref.x, t.plane.t_ref.y, t.plane.t_ref.z],
        pivot: a.pivot,
        platform_extent: a.extent,
    };
    write_reference_yaml(&a.out.join(REFERENCE_FILE), &r)?;
    write_camera_yaml(&a.out.join(crate::dataset::CAMERA_FILE), &cam)?;
    let kff = KeyframeFile {
        camera: cam,
        orb: vision.orb.settings(),
        created: now_unix(),
        note: format!("tiltcam {} reference", env!("CARGO_PKG_VERSION")),
        keyframe: t.keyframe,
    };
    let kpath = a.out.join(KEYFRAME_FILE);
    write_keyframe(&kpath, &kff)?;

    // Self-check: the reference image measured against its own keyframe.
    let kf = Arc::new(kff.keyframe);
    let mut chain = Chain::new(&cam, kf.clone(), &vision)?;
    let m = chain.measure(&image, 0)?;
    let o = &m.outcome;

    println!(
        "plane     rvec [{:.6}, {:.6}, {:.6}]  tvec [{:.4}, {:.4}, {:.4}] m{}",
        r.plane_rvec[0],
        r.plane_rvec[1],
        r.plane_rvec[2],
        r.plane_tvec[0],
        r.plane_tvec[1],
        r.plane_tvec[2],
        match t.board_rms_px {
            Some(e) => format!("  (from the board, corner reprojection {e:.3} px)"),
            None => " (as given)".into(),
        }
    );
    let n = t.plane.r_ref * nalgebra::Vector3::z();
    println!(
        "          the platform normal is {:.1}° off the optical axis; x_p points {} in the image",
        (-n.z).clamp(-1.0, 1.0).acos().to_degrees(),
        direction_in_image(&cam, &t.plane)
    );
    if t.board_features_dropped > 0 {
        println!(
            "          {} features on the board's paper left out (the board is taken away before the cell runs)",
            t.board_features_dropped
        );
    }
    if a.extent.is_none() {
        println!("note      no --extent: every feature in the image counts as platform; if the floor or fixtures are in view, give --extent xmin,xmax,ymin,ymax (metres, origin {})", if a.board.is_some() { "at the board's centre" } else { "of the given pose" });
    }
    println!(
        "features  {} on the platform, in {} of {} parts ({}x{} grid over the {}):",
        tex.features,
        tex.occupied,
        tex.per_cell.len(),
        tex.grid_cols,
        tex.grid_rows,
        if a.extent.is_some() { "platform" } else { "image" }
    );
    print!("{}", tex.map());
    for adv in &tex.advice {
        println!("advice    {adv}");
    }
    println!(
        "self-check the reference image measures tilt x {:.4}° y {:.4}°, {} inliers, {}",
        o.tilt_x_deg,
        o.tilt_y_deg,
        o.inliers,
        if o.valid {
            "valid".to_string()
        } else {
            format!(
                "INVALID ({})",
                crate::messages::InvalidReason::from_code(o.reason).map(|r| r.name()).unwrap_or("unknown")
            )
        }
    );
    println!(
        "wrote     {} ({} features), {}, {}, {}",
        kpath.display(),
        kf.len(),
        a.out.join(REFERENCE_FILE).display(),
        a.out.join(REFERENCE_IMAGE).display(),
        a.out.join(crate::dataset::CAMERA_FILE).display()
    );
    println!("use it    [reference] file = \"{}\" in the rt-config", kpath.display());
    if !o.valid {
        bail!("the reference does not measure its own image as valid: see the advice above");
    }
    Ok(ExitCode::SUCCESS)
}

fn direction_in_image(cam: &CameraModel, plane: &PlanePose) -> String {
    let k = cam.intrinsics();
    let o = plane.t_ref;
    let x = plane.r_ref * nalgebra::Vector3::new(0.05, 0.0, 0.0) + o;
    match (k.project(&o), k.project(&x)) {
        (Some(a), Some(b)) => {
            let (du, dv) = (b.x - a.x, b.y - a.y);
            let ang = dv.atan2(du).to_degrees();
            let name = match ang {
                a if (-22.5..22.5).contains(&a) => "right",
                a if (22.5..67.5).contains(&a) => "right-down",
                a if (67.5..112.5).contains(&a) => "down",
                a if (112.5..157.5).contains(&a) => "left-down",
                a if (-67.5..-22.5).contains(&a) => "right-up",
                a if (-112.5..-67.5).contains(&a) => "up",
                a if (-157.5..-112.5).contains(&a) => "left-up",
                _ => "left",
            };
            format!("{name} ({ang:.0}° from the image's +u axis)")
        }
        _ => "out of the image".into(),
    }
}

/// The V4L2 source of `tiltcam run`, with the reference keyframe of
/// `[reference] file`, checked against the camera calibration.
pub fn v4l2_source(cfg: &AppConfig) -> Result<(CameraModel, Box<dyn FrameSource>, ReferenceKeyframe)> {
    let cam = cfg.camera_model()?;
    let kf = commissioned_reference(cfg, &cam)?.ok_or_else(|| {
        anyhow!("source.kind = \"v4l2\" needs the level reference made at commissioning: add [reference] file = \"…/reference.tkf\" (written by `tiltcam reference`)")
    })?;
    let device = cfg.source.device.clone().unwrap_or_else(|| PathBuf::from("/dev/video0"));
    let fps = cfg.source.fps.round().max(1.0) as u32;
    let src = V4l2Source::open(&V4l2Config::new(&device, cam.width, cam.height, fps)).map_err(|e| anyhow!("{e}"))?;
    Ok((cam, Box::new(src), kf))
}

/// `[reference] file`'s keyframe for `cam`, if the config names one.
pub fn commissioned_reference(cfg: &AppConfig, cam: &CameraModel) -> Result<Option<ReferenceKeyframe>> {
    cfg.reference.file.as_ref().map(|f| load_reference_file(cfg, &cfg.resolve(f), cam)).transpose()
}

/// The reference keyframe of `[reference] file`, checked against the camera
/// it will measure (and warned about when made with other ORB settings).
pub fn load_reference_file(cfg: &AppConfig, path: &Path, cam: &CameraModel) -> Result<ReferenceKeyframe> {
    let kff = read_keyframe(path)?;
    kff.check_camera(cam, &path.display().to_string())?;
    for d in kff.orb.differences(&cfg.orb.settings()) {
        eprintln!("tiltcam: warning: {}: made with other ORB settings ({d}); re-run `tiltcam reference --config` with this rt-config", path.display());
    }
    Ok(kff.keyframe)
}
