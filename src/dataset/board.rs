//! The commissioning board of a rendered set (`tiltcam synth --board`): the
//! level platform photographed with a printed chessboard lying flat on it,
//! as a plant engineer photographs it before `tiltcam reference --board …
//! --board-image`. The board's rows run along the platform's x_p, turned
//! about the platform normal by `turn_deg` when asked (a board laid askew),
//! its corner grid centred `offset_mm` from the platform origin.

use nalgebra::{Rotation3, Vector3};
use rand::rngs::SmallRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::path::Path;

use crate::camera::chessboard::{Board, BoardRenderer, BoardSize};
use crate::geometry::tilt::Tilt;
use crate::source::synthetic::{frame_seed, FrameParams, Renderer, SceneConfig};

/// The board photo's name in a rendered set's directory.
pub const BOARD_FILE: &str = "board.png";

/// Pixels of margin the board's paper keeps from the image border, so
/// that the whole board is in view (what `findChessboardCorners` needs).
const VIEW_MARGIN_PX: f64 = 4.0;

/// Where the board lies on the level platform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardPlacement {
    /// Inner corners (as `tiltcam reference --board`).
    pub size: BoardSize,
    /// Side of one square, millimetres (as `--square`).
    pub square_mm: f64,
    /// Turn about the platform normal, degrees; positive turns the board's
    /// rows from +x_p towards +y_p.
    pub turn_deg: f64,
    /// Centre of the inner-corner grid on the platform, (x_p, y_p) in mm.
    pub offset_mm: [f64; 2],
}

impl BoardPlacement {
    pub fn board(&self) -> Board {
        Board::new(self.size, self.square_mm / 1000.0)
    }

    fn offset_m(&self) -> Vector3<f64> {
        Vector3::new(self.offset_mm[0] / 1000.0, self.offset_mm[1] / 1000.0, 0.0)
    }

    fn turn(&self) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), self.turn_deg.to_radians())
    }

    /// Board frame → platform frame. OpenCV's board frame seen from the
    /// camera side: x along the rows (x_p, turned), y along −y_p, z into
    /// the platform.
    pub fn in_platform(&self) -> (Rotation3<f64>, Vector3<f64>) {
        let flip = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let r = self.turn() * flip;
        let c = self.board().centre();
        (r, self.offset_m() - r * Vector3::new(c[0], c[1], c[2]))
    }

    /// Board frame → camera, with the platform level in `scene`.
    pub fn pose(&self, scene: &SceneConfig) -> (Rotation3<f64>, Vector3<f64>) {
        let (r_ref, t_ref) = (scene.level_rotation(), scene.level_translation());
        let (r, t) = self.in_platform();
        (r_ref * r, r_ref * t + t_ref)
    }

    /// The platform frame a perfect board teaches: the level pose turned
    /// with the board and moved to its centre (platform → camera).
    pub fn taught_frame(&self, scene: &SceneConfig) -> (Rotation3<f64>, Vector3<f64>) {
        let r_ref = scene.level_rotation();
        (r_ref * self.turn(), scene.level_translation() + r_ref * self.offset_m())
    }

    /// What the engineer gives `tiltcam reference --extent`: the platform's
    /// extent measured from the board's centre, along the axes the board
    /// was meant to lie on (a turn is the mistake being made, not known).
    pub fn extent_from_board(&self, scene: &SceneConfig) -> [f64; 4] {
        let [x0, x1, y0, y1] = scene.platform_extent;
        let o = self.offset_m();
        [x0 - o.x, x1 - o.x, y0 - o.y, y1 - o.y]
    }

    /// The pivot measured from the board's centre (`--pivot`).
    pub fn pivot_from_board(&self, scene: &SceneConfig) -> [f64; 3] {
        let o = self.offset_m();
        [scene.pivot[0] - o.x, scene.pivot[1] - o.y, scene.pivot[2]]
    }

    /// Refuse a board that does not lie wholly on the platform's top face
    /// or that the camera does not see whole.
    pub fn check(&self, renderer: &Renderer) -> Result<(), BoardPlacementError> {
        if !(self.square_mm.is_finite() && self.square_mm > 0.0) {
            return Err(BoardPlacementError::Square { mm: self.square_mm });
        }
        if !(self.turn_deg.is_finite() && self.turn_deg.abs() <= 45.0) {
            return Err(BoardPlacementError::Turn { deg: self.turn_deg });
        }
        let scene = renderer.scene();
        let cam = renderer.camera();
        let [x0, x1, y0, y1] = self.board().paper();
        let (r_p, t_p) = self.in_platform();
        let (r_c, t_c) = self.pose(scene);
        let [ex0, ex1, ey0, ey1] = scene.platform_extent;
        for (bx, by) in [(x0, y0), (x1, y0), (x1, y1), (x0, y1)] {
            let b = Vector3::new(bx, by, 0.0);
            let p = r_p * b + t_p;
            if p.x < ex0 || p.x > ex1 || p.y < ey0 || p.y > ey1 {
                return Err(BoardPlacementError::OffPlatform {
                    board: format!(
                        "--board {} --square {} at --board-offset {},{} mm",
                        self.size, self.square_mm, self.offset_mm[0], self.offset_mm[1]
                    ),
                    paper_mm: [(x1 - x0) * 1e3, (y1 - y0) * 1e3],
                    extent_mm: [ex0 * 1e3, ex1 * 1e3, ey0 * 1e3, ey1 * 1e3],
                });
            }
            let inside = cam.project_distorted(&(r_c * b + t_c)).is_some_and(|q| {
                q.x >= VIEW_MARGIN_PX
                    && q.y >= VIEW_MARGIN_PX
                    && q.x <= cam.width as f64 - 1.0 - VIEW_MARGIN_PX
                    && q.y <= cam.height as f64 - 1.0 - VIEW_MARGIN_PX
            });
            if !inside {
                return Err(BoardPlacementError::OutOfView {
                    board: format!("--board {} --square {}", self.size, self.square_mm),
                });
            }
        }
        Ok(())
    }

    /// The `tiltcam reference` command that teaches from this board, for
    /// the set in `dir` (the dataset's averaged level image, the board photo).
    pub fn reference_command(&self, dir: &Path, scene: &SceneConfig) -> String {
        // to the micrometre: the extent less the offset prints without float noise
        let list = |v: &[f64]| v.iter().map(|x| format!("{}", (x * 1e6).round() / 1e6)).collect::<Vec<_>>().join(",");
        let d = dir.display();
        let pivot = self.pivot_from_board(scene);
        format!(
            "tiltcam reference --camera {d}/{} --image {d}/{}/reference.png --board {} --square {} --board-image {d}/{BOARD_FILE} --extent={}{} --out REF",
            super::CAMERA_FILE,
            super::IMAGES_DIR,
            self.size,
            self.square_mm,
            list(&self.extent_from_board(scene)),
            if pivot == [0.0; 3] { String::new() } else { format!(" --pivot={}", list(&pivot)) }
        )
    }
}

/// One photo of the level platform under nominal light with the board on
/// it: the platform rendered, the board drawn over it, then one exposure's
/// sensor noise (`noise_sigma`, gray levels) over all of it.
pub fn render_board_image(
    renderer: &Renderer,
    placement: &BoardPlacement,
    noise_sigma: f64,
    seed: u64,
    out: &mut [u8],
) {
    renderer.render(&FrameParams::clean(Tilt::default()), out);
    let (r, t) = placement.pose(renderer.scene());
    BoardRenderer::new(renderer.camera()).draw(&placement.board(), &r, &t, out);
    if noise_sigma > 0.0 {
        let mut rng = SmallRng::seed_from_u64(frame_seed(seed, 0xb0a2_d000));
        for v in out.iter_mut() {
            let n: f64 = StandardNormal.sample(&mut rng);
            *v = (*v as f64 + noise_sigma * n).round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Why a board cannot be rendered where it was asked for (`BoardPlacement::check`).
#[derive(Debug, thiserror::Error)]
pub enum BoardPlacementError {
    #[error("--square {mm}: the side of a square in millimetres must be > 0")]
    Square { mm: f64 },
    #[error("--board-turn {deg}: give a turn about the platform normal within ±45°")]
    Turn { deg: f64 },
    #[error(
        "{board}: its paper ({:.0} x {:.0} mm) reaches off the platform (x {:.0}..{:.0}, y {:.0}..{:.0} mm): use a smaller board or another offset",
        paper_mm[0], paper_mm[1], extent_mm[0], extent_mm[1], extent_mm[2], extent_mm[3]
    )]
    OffPlatform { board: String, paper_mm: [f64; 2], extent_mm: [f64; 4] },
    #[error("{board}: a corner of its paper is out of the camera's view: use a smaller board or move it with --board-offset")]
    OutOfView { board: String },
}
