//! Commissioning the level reference: `tiltcam reference` (the level
//! platform's plane pose and its reference keyframe, written for `[reference]
//! file`, with a texture check and a self-check). The camera is calibrated
//! by `tiltcam calibrate` (calibrate.rs).

use super::config::AppConfig;
use super::texture_check;
use crate::camera::chessboard::{read_gray, BoardSize};
use crate::camera::files::{read_camera_yaml, write_camera_yaml};
use crate::camera::CameraModel;
use crate::dataset::{write_png_gray, write_reference_yaml, Reference, IMAGES_DIR, REFERENCE_FILE};
use crate::measure::chain::Chain;
use crate::measure::teach::{teach, PlaneFrom, TeachInput};
use crate::reference::file::{write_keyframe, KeyframeFile};
use crate::reference::teach::check_texture;
use crate::reference::PlanePose;
use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

/// The keyframe file's name in a reference directory.
pub const KEYFRAME_FILE: &str = "reference.tkf";
/// The reference image's path in a reference directory (DATASET.md layout).
pub const REFERENCE_IMAGE: &str = "images/reference.png";

/// `N` comma-separated finite numbers, for clap's `value_parser`; `what` names the option in the error.
pub(super) fn parse_list<const N: usize>(s: &str, what: &str) -> Result<[f64; N], String> {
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

impl ReferenceArgs {
    /// What the level reference is taught from: the averaged `image`, the
    /// board (found in it, or in `board_image`) or the given pose.
    fn teach_input<'a>(&'a self, image: &'a [u8], board_image: Option<&'a [u8]>) -> Result<TeachInput<'a>> {
        let plane = match (self.board, self.plane_rvec, self.plane_tvec) {
            (Some(size), _, _) => PlaneFrom::Board {
                size,
                square_mm: self.square.ok_or_else(|| anyhow!("--board needs --square MM"))?,
                image: board_image.zip(self.board_image.as_deref()),
            },
            (None, Some(rvec), Some(tvec)) => PlaneFrom::Pose { rvec, tvec },
            _ => {
                bail!("give the plane either by a board (--board WxH --square MM) or by --plane-rvec and --plane-tvec")
            }
        };
        Ok(TeachInput { image, image_path: self.first_image(), plane, pivot: self.pivot, extent: self.extent })
    }

    /// The first `--image` (the one errors name).
    pub fn first_image(&self) -> &Path {
        &self.image[0]
    }
}

/// The `--image` frames of the still platform, each checked against the
/// calibration's size, and their mean (rounded).
fn load_averaged(paths: &[PathBuf], cam: &CameraModel) -> Result<(Vec<Vec<u8>>, Vec<u8>)> {
    let frames = paths.iter().map(|p| load_image(p, cam)).collect::<Result<Vec<_>>>()?;
    let mut sum = vec![0u32; (cam.width * cam.height) as usize];
    for f in &frames {
        for (s, &v) in sum.iter_mut().zip(f) {
            *s += v as u32;
        }
    }
    let n = paths.len().max(1) as u32;
    Ok((frames, sum.iter().map(|&s| ((s + n / 2) / n) as u8).collect()))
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
    let (frames, image) = load_averaged(&a.image, &cam)?;
    let board_img = a.board_image.as_ref().map(|p| load_image(p, &cam)).transpose()?;
    let mut t = teach(&cam, &a.teach_input(&image, board_img.as_deref())?, &vision.orb)?;
    let tex = check_texture(&t.keyframe);
    // The accuracy this texture allows, for the noise of these frames.
    let frame_refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    let noise = texture_check::measured_noise(&frame_refs, cam.width as usize, cam.height as usize)?;
    let bound = texture_check::bound_of(&t.keyframe, &cam, &vision.refine, noise);
    t.keyframe.texture = bound.as_ref().ok().copied();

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
    match &bound {
        Ok(b) => texture_check::lines(b).iter().for_each(|l| println!("{l}")),
        Err(e) => println!("bound     not computed: {e:#}"),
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
