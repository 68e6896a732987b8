//! `tiltcam synth`: render a dataset in the DATASET.md layout.
//!
//! - [`SynthKind::Classes21`]: the study's 21 classes (`0`, `x+1`..`x+10`,
//!   `y+1`..`y+10`: that many degrees about one axis), several images per
//!   class with small yaw, illumination and noise variation; `class` filled.
//! - [`SynthKind::Continuous`]: tilts uniform in ±10° on both axes.
//! - [`SynthKind::Hard`]: tilts as continuous, under hard conditions, one
//!   case per image in turn (light, defocus, motion blur, vibration, a robot
//!   arm, glare, all at once); `case` and its parameters in extra columns.
//! - [`SynthKind::Refuse`]: frames that must be refused (`expect=invalid`):
//!   covered lens, black, saturated, another scene, no platform, 60 % of the
//!   platform hidden. The cases are documented in [`super::hard`].
//!
//! Images are what the camera delivers: distorted, 8-bit gray PNG. With
//! [`SynthOptions::board`], the set also holds the board photo that
//! `tiltcam reference --board` teaches from ([`super::board`]).

use std::fmt;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Instant;

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

use super::board::{render_board_image, BoardPlacement, BOARD_FILE};
use super::hard::{plan_hard, plan_refuse, SceneChoice, HARD_CASES, REFUSE_CASES};
use super::reference::{write_reference_yaml, Reference};
use super::truth::{write_truth_csv, TruthRow};
use super::{write_png_gray, FileError, CAMERA_FILE, IMAGES_DIR, REFERENCE_FILE, TRUTH_FILE};
use crate::camera::files::write_camera_yaml;
use crate::camera::CameraModel;
use crate::geometry::tilt::Tilt;
use crate::source::synthetic::{frame_seed, render_hard, FrameParams, Renderer, SceneConfig, Workspace};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SynthKind {
    Classes21,
    Continuous,
    Hard,
    Refuse,
}

impl SynthKind {
    pub const ALL: [SynthKind; 4] = [SynthKind::Continuous, SynthKind::Classes21, SynthKind::Hard, SynthKind::Refuse];

    /// Images per count unit: classes21 has 21 classes, hard and refuse
    /// their cases; continuous counts images.
    pub fn groups(self) -> usize {
        match self {
            SynthKind::Continuous => 1,
            SynthKind::Classes21 => 21,
            SynthKind::Hard => HARD_CASES.len(),
            SynthKind::Refuse => REFUSE_CASES.len(),
        }
    }
}

impl FromStr for SynthKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "classes21" => Ok(SynthKind::Classes21),
            "continuous" => Ok(SynthKind::Continuous),
            "hard" => Ok(SynthKind::Hard),
            "refuse" => Ok(SynthKind::Refuse),
            _ => Err(format!("unknown dataset kind '{s}' (use continuous, classes21, hard or refuse)")),
        }
    }
}

impl fmt::Display for SynthKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SynthKind::Classes21 => "classes21",
            SynthKind::Continuous => "continuous",
            SynthKind::Hard => "hard",
            SynthKind::Refuse => "refuse",
        })
    }
}

/// The study's 21 classes: (name, tilt).
pub fn classes21() -> Vec<(String, Tilt)> {
    let mut v = vec![("0".to_string(), Tilt::default())];
    for k in 1..=10 {
        v.push((format!("x+{k}"), Tilt { tilt_x_deg: k as f64, ..Tilt::default() }));
    }
    for k in 1..=10 {
        v.push((format!("y+{k}"), Tilt { tilt_y_deg: k as f64, ..Tilt::default() }));
    }
    v
}

/// How to render a dataset.
/// Frames averaged into a synthetic reference image by default: what
/// commissioning is told to take (README, "Commissioning", step 4).
pub const DEFAULT_REFERENCE_FRAMES: u32 = 16;

#[derive(Debug, Clone)]
pub struct SynthOptions {
    /// Continuous: number of images (default 200). Classes21: images *per
    /// class* (default 10, so 210 images). Hard and refuse: images *per
    /// case* (default 15 and 10: 105 and 60 images).
    pub count: Option<usize>,
    /// Seed of everything that varies per image (tilts, yaw, light, noise).
    /// The platform itself is `scene.texture_seed`.
    pub seed: u64,
    /// Nominal sensor noise, gray levels (one sigma); images vary it ±25 %.
    /// Hard and refuse sets draw their own (1–5 and 1–3 gray levels); the
    /// reference image's frames have this one.
    pub noise_sigma: f64,
    /// The reference image is the mean of this many frames of the level
    /// platform, as commissioning takes it (`tiltcam reference --image` given
    /// several frames); 1 = a single frame, with the frames' full noise.
    pub reference_frames: u32,
    pub camera: CameraModel,
    pub scene: SceneConfig,
    /// Continuous: tilts are uniform in ±max_tilt_deg on both axes.
    pub max_tilt_deg: f64,
    /// Progress on stderr.
    pub progress: bool,
    /// Write into a directory that already holds a dataset (its old
    /// images/*.png are removed first).
    pub overwrite: bool,
    /// Also photograph a chessboard lying on the level platform
    /// ([`BOARD_FILE`], one exposure at `noise_sigma`), to teach the
    /// reference from as commissioning does.
    pub board: Option<BoardPlacement>,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            count: None,
            seed: 1,
            noise_sigma: 2.0,
            reference_frames: DEFAULT_REFERENCE_FRAMES,
            camera: CameraModel::study(),
            scene: SceneConfig::default(),
            max_tilt_deg: 10.0,
            progress: true,
            overwrite: false,
            board: None,
        }
    }
}

/// What was written.
#[derive(Debug, Clone)]
pub struct Summary {
    pub dir: PathBuf,
    pub kind: SynthKind,
    pub images: usize,
    pub classes: usize,
    /// Hard and refuse: the number of cases.
    pub cases: usize,
    pub seconds: f64,
    /// Mean render time per image (ms), encoding excluded.
    pub render_ms: f64,
    /// Share of the image the level platform covers.
    pub platform_fraction: f64,
    /// With a board photo: the `tiltcam reference` command that teaches from it.
    pub board_command: Option<String>,
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "wrote {} {} images", self.images, self.kind)?;
        if self.classes > 0 {
            write!(f, " ({} classes)", self.classes)?;
        }
        if self.cases > 0 {
            write!(f, " ({} cases)", self.cases)?;
        }
        write!(
            f,
            " + reference to {} in {:.1} s (render {:.1} ms/image; the level platform covers {:.0} % of the view)",
            self.dir.display(),
            self.seconds,
            self.render_ms,
            self.platform_fraction * 100.0
        )?;
        if let Some(c) = &self.board_command {
            write!(
                f,
                "\nboard photo {}; teach the reference from it with\n  {c}",
                self.dir.join(BOARD_FILE).display()
            )?;
        }
        Ok(())
    }
}

fn round4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

struct Progress {
    on: bool,
    tty: bool,
    total: usize,
    last_pct: usize,
    last_t: Instant,
}

impl Progress {
    fn tick(&mut self, done: usize) {
        if !self.on {
            return;
        }
        let pct = done * 100 / self.total.max(1);
        let now = Instant::now();
        let mut e = std::io::stderr().lock();
        if self.tty {
            if done == self.total || now.duration_since(self.last_t).as_millis() >= 200 {
                let _ = write!(e, "\rsynth: {done}/{} images ({pct}%)", self.total);
                if done == self.total {
                    let _ = writeln!(e);
                }
                self.last_t = now;
            }
        } else if pct / 10 > self.last_pct / 10 || done == self.total {
            let _ = writeln!(e, "synth: {done}/{} images ({pct}%)", self.total);
            self.last_pct = pct;
        }
    }
}

/// Why a synthetic dataset was not written: the option at fault, or the
/// file and what was being done with it.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("noise sigma must be >= 0 gray levels, got {sigma}")]
    NoiseSigma { sigma: f64 },
    #[error("max tilt must be in [0, 45] degrees, got {deg}")]
    MaxTilt { deg: f64 },
    #[error("count must be at least 1")]
    NoImages,
    #[error("{} already holds a dataset ({} or {} exists): choose a new directory, or overwrite it on purpose", dir.display(), TRUTH_FILE, CAMERA_FILE)]
    Exists { dir: PathBuf },
    /// `doing`: create, list or remove the old.
    #[error("cannot {doing} {}", path.display())]
    Io {
        doing: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The scene config the renderer refused (its message names the key).
    #[error("{problem}")]
    Scene { problem: String },
    #[error(transparent)]
    File(#[from] FileError),
    #[error(transparent)]
    Board(#[from] super::board::BoardPlacementError),
}

/// Render a dataset into `out` (created if needed): camera.yaml,
/// reference.yaml + images/reference.png, images/NNNNNN.png, truth.csv
/// (written last).
pub fn write_synthetic_dataset(out: &Path, kind: SynthKind, opts: &SynthOptions) -> Result<Summary, SynthError> {
    let t_start = Instant::now();
    if !(opts.noise_sigma.is_finite() && opts.noise_sigma >= 0.0) {
        return Err(SynthError::NoiseSigma { sigma: opts.noise_sigma });
    }
    if !(opts.max_tilt_deg.is_finite() && opts.max_tilt_deg >= 0.0 && opts.max_tilt_deg <= 45.0) {
        return Err(SynthError::MaxTilt { deg: opts.max_tilt_deg });
    }
    let count = opts.count.unwrap_or(match kind {
        SynthKind::Classes21 => 10,
        SynthKind::Continuous => 200,
        SynthKind::Hard => 15,
        SynthKind::Refuse => 10,
    });
    if count == 0 {
        return Err(SynthError::NoImages);
    }
    if (out.join(TRUTH_FILE).exists() || out.join(CAMERA_FILE).exists()) && !opts.overwrite {
        return Err(SynthError::Exists { dir: out.to_path_buf() });
    }
    let img_dir = out.join(IMAGES_DIR);
    let io = |doing, path: &Path| {
        let path = path.to_path_buf();
        move |source| SynthError::Io { doing, path, source }
    };
    std::fs::create_dir_all(&img_dir).map_err(io("create", &img_dir))?;
    if opts.overwrite {
        for e in std::fs::read_dir(&img_dir).map_err(io("list", &img_dir))?.flatten() {
            if e.file_name().to_string_lossy().to_ascii_lowercase().ends_with(".png") {
                std::fs::remove_file(e.path()).map_err(io("remove the old", &e.path()))?;
            }
        }
        // an old board photo would pass for this set's
        let board = out.join(BOARD_FILE);
        if board.exists() {
            std::fs::remove_file(&board).map_err(io("remove the old", &board))?;
        }
    }

    // plan the images: (file, class, tilt, gain, offset, sigma)
    let mut rng = SmallRng::seed_from_u64(frame_seed(opts.seed, 0x0515_74e7));
    let mut plan: Vec<(Option<String>, Tilt, f64, f64, f64)> = Vec::new();
    let vary = |rng: &mut SmallRng| {
        (
            round4(rng.gen_range(0.85..1.15)),
            round4(rng.gen_range(-8.0..8.0)),
            round4(opts.noise_sigma * rng.gen_range(0.75..1.25)),
        )
    };
    let classes = match kind {
        SynthKind::Classes21 => {
            let cl = classes21();
            for (name, t) in &cl {
                for _ in 0..count {
                    let yaw = round4(rng.gen_range(-0.5..0.5));
                    let (g, o, s) = vary(&mut rng);
                    plan.push((Some(name.clone()), Tilt { yaw_deg: yaw, ..*t }, g, o, s));
                }
            }
            cl.len()
        }
        SynthKind::Continuous => {
            let m = opts.max_tilt_deg;
            for _ in 0..count {
                let t = Tilt {
                    tilt_x_deg: if m > 0.0 { round4(rng.gen_range(-m..=m)) } else { 0.0 },
                    tilt_y_deg: if m > 0.0 { round4(rng.gen_range(-m..=m)) } else { 0.0 },
                    yaw_deg: round4(rng.gen_range(-1.0..1.0)),
                };
                let (g, o, s) = vary(&mut rng);
                plan.push((None, t, g, o, s));
            }
            0
        }
        SynthKind::Hard | SynthKind::Refuse => 0,
    };

    let cam = &opts.camera;
    let renderer = Renderer::try_new(cam, &opts.scene).map_err(|problem| SynthError::Scene { problem })?;
    let (w, h) = (cam.width, cam.height);
    let mut buf = vec![0u8; w as usize * h as usize];
    if let Some(b) = &opts.board {
        b.check(&renderer)?;
    }

    write_camera_yaml(&out.join(CAMERA_FILE), cam)?;
    let reference = Reference {
        image: format!("{IMAGES_DIR}/reference.png"),
        plane_rvec: opts.scene.plane_rvec,
        plane_tvec: opts.scene.plane_tvec,
        pivot: opts.scene.pivot,
        platform_extent: Some(opts.scene.platform_extent),
    };
    renderer.render_reference(opts.noise_sigma, opts.seed, opts.reference_frames, &mut buf);
    write_png_gray(&out.join(&reference.image), w, h, &buf)?;
    write_reference_yaml(&out.join(REFERENCE_FILE), &reference)?;
    if let Some(b) = &opts.board {
        render_board_image(&renderer, b, opts.noise_sigma, opts.seed, &mut buf);
        write_png_gray(&out.join(BOARD_FILE), w, h, &buf)?;
    }

    let total = match kind {
        SynthKind::Hard | SynthKind::Refuse => count * kind.groups(),
        _ => plan.len(),
    };
    let mut progress = Progress {
        on: opts.progress,
        tty: std::io::stderr().is_terminal(),
        total,
        last_pct: 0,
        last_t: Instant::now(),
    };
    let mut rows = Vec::with_capacity(total);
    let mut render_s = 0.0;
    if matches!(kind, SynthKind::Hard | SynthKind::Refuse) {
        render_s = render_hard_images(out, kind, total, opts, &renderer, &mut buf, &mut rows, &mut progress)?;
    }
    for (i, (class, tilt, gain, offset, sigma)) in plan.iter().enumerate() {
        let file = format!("{IMAGES_DIR}/{i:06}.png");
        let p = FrameParams {
            tilt: *tilt,
            gain: *gain,
            offset: *offset,
            noise_sigma: *sigma,
            noise_seed: frame_seed(opts.seed, i as u64),
        };
        let t0 = Instant::now();
        renderer.render(&p, &mut buf);
        render_s += t0.elapsed().as_secs_f64();
        write_png_gray(&out.join(&file), w, h, &buf)?;
        let mut row = TruthRow::new(file, *tilt);
        row.class = class.clone();
        row.extra = vec![
            ("noise_sigma".into(), format!("{sigma}")),
            ("gain".into(), format!("{gain}")),
            ("offset".into(), format!("{offset}")),
        ];
        rows.push(row);
        progress.tick(i + 1);
    }
    write_truth_csv(&out.join(TRUTH_FILE), &rows)?;

    Ok(Summary {
        dir: out.to_path_buf(),
        kind,
        images: rows.len(),
        classes,
        cases: match kind {
            SynthKind::Hard | SynthKind::Refuse => kind.groups(),
            _ => 0,
        },
        seconds: t_start.elapsed().as_secs_f64(),
        render_ms: render_s * 1e3 / rows.len().max(1) as f64,
        platform_fraction: renderer.platform_fraction(&Tilt::default()),
        board_command: opts.board.map(|b| b.reference_command(out, &opts.scene)),
    })
}

/// Another cell for the refuse set's `other_scene`: the same geometry,
/// other textures on the platform and the floor.
pub const OTHER_SCENE_TEXTURE_SALT: u64 = 0x0dd5_ce4e_5eed_0001;

/// Render the images of a hard or refuse set, in case order, into `rows`;
/// returns the render time (s).
#[allow(clippy::too_many_arguments)]
fn render_hard_images(
    out: &Path,
    kind: SynthKind,
    total: usize,
    opts: &SynthOptions,
    renderer: &Renderer,
    buf: &mut [u8],
    rows: &mut Vec<TruthRow>,
    progress: &mut Progress,
) -> Result<f64, SynthError> {
    let cam = &opts.camera;
    let mut ws = Workspace::new(cam.width, cam.height);
    let mut other: Option<Renderer> = None;
    let mut render_s = 0.0;
    for i in 0..total {
        // each image its own generator: image i is the same whatever the count
        let mut rng = SmallRng::seed_from_u64(frame_seed(opts.seed ^ 0x4a7d_0c45e5, i as u64));
        let noise_seed = frame_seed(opts.seed, i as u64);
        let plan = match kind {
            SynthKind::Hard => plan_hard(i, &mut rng, renderer, opts.max_tilt_deg, noise_seed),
            _ => plan_refuse(i, &mut rng, renderer, opts.max_tilt_deg, noise_seed),
        };
        let r = match plan.scene {
            SceneChoice::Own => renderer,
            SceneChoice::Other => {
                if other.is_none() {
                    let scene = SceneConfig {
                        texture_seed: opts.scene.texture_seed ^ OTHER_SCENE_TEXTURE_SALT,
                        ..opts.scene.clone()
                    };
                    other = Some(Renderer::try_new(cam, &scene).map_err(|problem| SynthError::Scene { problem })?);
                }
                other.as_ref().expect("built above")
            }
        };
        let t0 = Instant::now();
        render_hard(r, &plan.frame, &mut ws, buf);
        render_s += t0.elapsed().as_secs_f64();
        let file = format!("{IMAGES_DIR}/{i:06}.png");
        write_png_gray(&out.join(&file), cam.width, cam.height, buf)?;
        let mut row = TruthRow::new(file, plan.tilt);
        row.expect = plan.expect;
        row.extra = vec![("case".to_string(), plan.case.to_string())];
        row.extra.extend(plan.extra);
        rows.push(row);
        progress.tick(i + 1);
    }
    Ok(render_s)
}
