//! Teaching the level reference at commissioning: the platform plane's pose
//! from a chessboard laid on the level platform, keeping the board's own
//! features out of the keyframe, and the check that the platform's texture
//! carries enough, well-spread features.

use super::{PlanePose, ReferenceKeyframe, MIN_REFERENCE_FEATURES};
use crate::camera::chessboard::BoardError;
use crate::camera::chessboard::{board_pose, Board};
use crate::camera::CameraModel;
use nalgebra::{Matrix3, Rotation3, Vector3};

/// The platform frame found from a board.
#[derive(Debug, Clone, Copy)]
pub struct BoardPlane {
    /// Platform → camera, DATASET.md convention: origin at the board's
    /// centre, `z_p` towards the camera, `x_p` along the board's edge that
    /// runs most nearly to the image's right, `y_p = z_p × x_p`.
    pub r_ref: Rotation3<f64>,
    pub t_ref: Vector3<f64>,
    /// The board's own pose (board frame → camera) as solvePnP gave it.
    pub r_board: Rotation3<f64>,
    pub t_board: Vector3<f64>,
    /// Reprojection RMS of the board corners, px.
    pub rms_px: f64,
    /// Angle between the platform normal and the optical axis, degrees.
    pub view_angle_deg: f64,
}

/// The platform frame from the board's corners (distorted pixels).
pub fn plane_from_board(cam: &CameraModel, board: &Board, corners: &[[f32; 2]]) -> Result<BoardPlane, BoardError> {
    let (r_b, t_b, rms) = board_pose(cam, board, corners)?;
    let c = board.centre();
    let origin = r_b * Vector3::new(c[0], c[1], c[2]) + t_b;
    let mut r = *r_b.matrix();
    if (r * Vector3::z()).z > 0.0 {
        // the board's z points away from the camera: turn 180° about its x
        r *= Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    }
    // In-plane turns that map the board's corner grid onto itself.
    let turns: &[f64] = if board.cols == board.rows { &[0.0, 90.0, 180.0, 270.0] } else { &[0.0, 180.0] };
    let rightward = |m: &Matrix3<f64>| {
        let x = m.column(0);
        // image-u rate of a point moving along x_p from the origin
        (x[0] * origin.z - origin.x * x[2]) / (origin.z * origin.z)
    };
    let mut best = r;
    let mut best_score = f64::NEG_INFINITY;
    for &deg in turns {
        let m = r * Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()).matrix();
        let s = rightward(&m);
        if s > best_score + 1e-12 {
            best_score = s;
            best = m;
        }
    }
    let r_ref = Rotation3::from_matrix_unchecked(best);
    let n = r_ref * Vector3::z();
    Ok(BoardPlane {
        r_ref,
        t_ref: origin,
        r_board: r_b,
        t_board: t_b,
        rms_px: rms,
        view_angle_deg: (-n.z).clamp(-1.0, 1.0).acos().to_degrees(),
    })
}

/// Drop the keyframe features that lie on the board's paper (with a margin
/// of one square): the board is taken away before the cell runs, so its
/// corners must not be in the reference. Returns how many were dropped.
pub fn drop_board_features(kf: &mut ReferenceKeyframe, board: &Board, bp: &BoardPlane) -> usize {
    let s = board.square_m;
    let (x0, x1) = (-3.0 * s, (board.cols as f64 + 2.0) * s);
    let (y0, y1) = (-3.0 * s, (board.rows as f64 + 2.0) * s);
    let rt = bp.r_board.transpose();
    let keep: Vec<bool> = kf
        .points
        .iter()
        .map(|p| {
            let c = kf.plane.r_ref * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + kf.plane.t_ref;
            let b = rt * (c - bp.t_board);
            !(b.x >= x0 && b.x <= x1 && b.y >= y0 && b.y <= y1)
        })
        .collect();
    let before = kf.len();
    let mut i = 0;
    kf.pixels.retain(|_| {
        i += 1;
        keep[i - 1]
    });
    i = 0;
    kf.points.retain(|_| {
        i += 1;
        keep[i - 1]
    });
    i = 0;
    kf.descriptors.retain(|_| {
        i += 1;
        keep[i - 1]
    });
    before - kf.len()
}

/// How well the platform's texture serves as a reference.
#[derive(Debug, Clone, PartialEq)]
pub struct TextureReport {
    pub features: usize,
    pub grid_cols: usize,
    pub grid_rows: usize,
    /// Features per cell (row-major; over the platform extent on the plane,
    /// or over the image when there is no extent).
    pub per_cell: Vec<usize>,
    /// Cells with at least [`CELL_MIN`] features.
    pub occupied: usize,
    pub advice: Vec<String>,
}

/// A reference with fewer features works but is fragile.
pub const GOOD_FEATURES: usize = 150;
pub const CELL_MIN: usize = 3;
/// Share of grid cells that must hold features.
pub const GOOD_SPREAD: f64 = 0.75;

impl TextureReport {
    pub fn ok(&self) -> bool {
        self.advice.is_empty()
    }
    pub fn spread(&self) -> f64 {
        self.occupied as f64 / self.per_cell.len().max(1) as f64
    }
    /// The grid as text: the count per cell.
    pub fn map(&self) -> String {
        let mut s = String::new();
        for r in 0..self.grid_rows {
            s.push_str("    ");
            for c in 0..self.grid_cols {
                s.push_str(&format!("{:>5}", self.per_cell[r * self.grid_cols + c]));
            }
            s.push('\n');
        }
        s
    }
}

/// Count the keyframe's features over a 4 x 4 grid of the platform and say
/// what to do when they are too few or bunched together.
pub fn check_texture(kf: &ReferenceKeyframe) -> TextureReport {
    let (gc, gr) = (4usize, 4usize);
    let mut per_cell = vec![0usize; gc * gr];
    for (i, p) in kf.points.iter().enumerate() {
        let (fx, fy) = match kf.plane.extent {
            // row 0 = far edge (y = ymax), as the camera sees the platform
            Some([x0, x1, y0, y1]) => ((p[0] as f64 - x0) / (x1 - x0), (y1 - p[1] as f64) / (y1 - y0)),
            None => (kf.pixels[i][0] as f64 / kf.width as f64, kf.pixels[i][1] as f64 / kf.height as f64),
        };
        let c = ((fx * gc as f64).floor() as isize).clamp(0, gc as isize - 1) as usize;
        let r = ((fy * gr as f64).floor() as isize).clamp(0, gr as isize - 1) as usize;
        per_cell[r * gc + c] += 1;
    }
    let occupied = per_cell.iter().filter(|&&n| n >= CELL_MIN).count();
    let mut advice = Vec::new();
    let n = kf.len();
    let what = if kf.plane.extent.is_some() { "the platform" } else { "the image" };
    if n < GOOD_FEATURES {
        advice.push(format!(
            "only {n} features on {what} (at least {GOOD_FEATURES} make a robust reference, {MIN_REFERENCE_FEATURES} is the minimum): \
             the surface is too plain or too dark — add matte texture (a printed random-dot film, stickers, engraving), \
             light it evenly without glare, check the focus"
        ));
    }
    let spread = occupied as f64 / per_cell.len() as f64;
    if spread < GOOD_SPREAD {
        advice.push(format!(
            "the features cover only {occupied} of {} parts of {what} (need {:.0} %): tilt is measured from how the whole surface moves — \
             add texture where the map below shows 0–{}, or set platform_extent to the part that carries texture",
            per_cell.len(),
            GOOD_SPREAD * 100.0,
            CELL_MIN - 1
        ));
    }
    TextureReport { features: n, grid_cols: gc, grid_rows: gr, per_cell, occupied, advice }
}

/// A PlanePose from a board plane with the given pivot and extent.
pub fn plane_pose(bp: &BoardPlane, pivot: [f64; 3], extent: Option<[f64; 4]>) -> PlanePose {
    PlanePose { r_ref: bp.r_ref, t_ref: bp.t_ref, pivot: Vector3::from(pivot), extent }
}

// The texture check asks for more good features than a keyframe can carry otherwise.
const _: () = assert!(crate::messages::MAX_FEATURES >= GOOD_FEATURES);

#[cfg(test)]
mod tests {
    use super::*;

    fn kf_with(points: Vec<[f32; 3]>, extent: Option<[f64; 4]>) -> ReferenceKeyframe {
        let cam = CameraModel::study();
        let n = points.len();
        ReferenceKeyframe {
            plane: PlanePose::from_rvec_tvec([2.7, 0.0, 0.0], [0.0, 0.0, 0.9], [0.0; 3], extent),
            intrinsics: cam.intrinsics(),
            width: cam.width,
            height: cam.height,
            pixels: vec![[10.0, 10.0]; n],
            points,
            descriptors: vec![[0; 32]; n],
            image: Vec::new(),
            sensor_image: Vec::new(),
            texture: None,
        }
    }

    #[test]
    fn texture_check_names_bunched_and_sparse_features() {
        let ext = Some([-0.25, 0.25, -0.2, 0.2]);
        // 10 x 20 features evenly over the whole platform: fine
        let even: Vec<[f32; 3]> =
            (0..200).map(|i| [-0.24 + 0.048 * (i % 10) as f32 + 0.001, -0.19 + 0.019 * (i / 10) as f32, 0.0]).collect();
        let r = check_texture(&kf_with(even, ext));
        assert_eq!((r.features, r.occupied), (200, 16), "{}", r.map());
        assert!(r.ok(), "{:?}", r.advice);
        // all in one corner: spread advice
        let corner: Vec<[f32; 3]> =
            (0..200).map(|i| [-0.24 + 0.0005 * (i % 10) as f32, 0.15 + 0.001 * (i / 10) as f32, 0.0]).collect();
        let r = check_texture(&kf_with(corner, ext));
        assert_eq!(r.occupied, 1);
        assert_eq!(r.per_cell[0], 200, "row 0 is the far edge (y = ymax), column 0 is xmin:\n{}", r.map());
        assert_eq!(r.advice.len(), 1);
        assert!(r.advice[0].contains("cover only 1 of 16"), "{:?}", r.advice);
        // few features
        let few: Vec<[f32; 3]> =
            (0..60).map(|i| [-0.24 + 0.048 * (i % 10) as f32, -0.19 + 0.07 * (i / 10) as f32, 0.0]).collect();
        let r = check_texture(&kf_with(few, ext));
        assert!(r.advice[0].starts_with("only 60 features on the platform"), "{:?}", r.advice);
    }
}
