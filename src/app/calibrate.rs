//! `tiltcam calibrate`: the camera, from a folder of chessboard photos or
//! live from the V4L2 camera (Zhang's method, OpenCV), written as OpenCV
//! FileStorage YAML and, on request, ROS camera_info.

use crate::camera::calibration::{calibrate, CalibrateOptions, Calibration, View};
use crate::camera::chessboard::{find_corners, read_gray, Board, BoardSize};
use crate::camera::files::write_ros_camera_info;
use crate::camera::live::{LiveConfig, LiveSession, Step};
use crate::source::v4l2::{V4l2Config, V4l2Source};
use crate::source::FrameSource;
use anyhow::{anyhow, bail, Context, Result};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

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
                out.unreadable.push((name, crate::rt::error_chain::chain(&e)));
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
