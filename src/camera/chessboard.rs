//! The calibration chessboard: its size, finding it in an image (OpenCV
//! `findChessboardCorners` + `cornerSubPix`), its pose on a plane
//! (`solvePnP`), and a renderer that draws a printed board through a camera
//! model (lens distortion included) for tests and the synthetic cell.

use crate::camera::CameraModel;
use nalgebra::{Rotation3, Vector3};
use opencv::calib3d;
use opencv::core::{self, Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use std::path::Path;
use std::str::FromStr;

/// A chessboard by its **inner** corners (where four squares meet):
/// `cols` along a row, `rows` down a column, and the square size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    pub cols: u32,
    pub rows: u32,
    /// Side of one square, metres.
    pub square_m: f64,
}

/// `WxH` as written on the command line ("9x6"): inner corners.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BoardSize {
    pub cols: u32,
    pub rows: u32,
}

impl FromStr for BoardSize {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || {
            format!("'{s}' is not a board size: give the inner corners as WxH, e.g. 9x6 (a board of 10x7 squares has 9x6 inner corners)")
        };
        let (a, b) = s.split_once(['x', 'X']).ok_or_else(bad)?;
        let cols: u32 = a.trim().parse().map_err(|_| bad())?;
        let rows: u32 = b.trim().parse().map_err(|_| bad())?;
        if cols < 2 || rows < 2 {
            return Err(format!("board {cols}x{rows}: a chessboard needs at least 2x2 inner corners"));
        }
        if cols > 64 || rows > 64 {
            return Err(format!(
                "board {cols}x{rows}: more than 64 inner corners per side is not a board tiltcam can use"
            ));
        }
        Ok(BoardSize { cols, rows })
    }
}

impl std::fmt::Display for BoardSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.cols, self.rows)
    }
}

impl Board {
    pub fn new(size: BoardSize, square_m: f64) -> Self {
        Board { cols: size.cols, rows: size.rows, square_m }
    }
    pub fn size(&self) -> BoardSize {
        BoardSize { cols: self.cols, rows: self.rows }
    }
    pub fn corners(&self) -> usize {
        (self.cols * self.rows) as usize
    }
    /// Board-frame point of inner corner `k` (OpenCV order: along a row
    /// first, then down): `(i·s, j·s, 0)`.
    pub fn object_point(&self, k: usize) -> [f64; 3] {
        let (i, j) = (k as u32 % self.cols, k as u32 / self.cols);
        [i as f64 * self.square_m, j as f64 * self.square_m, 0.0]
    }
    pub fn object_points_cv(&self) -> Vector<Point3f> {
        (0..self.corners())
            .map(|k| {
                let p = self.object_point(k);
                Point3f::new(p[0] as f32, p[1] as f32, p[2] as f32)
            })
            .collect()
    }
    /// Centre of the inner-corner grid, board frame.
    pub fn centre(&self) -> [f64; 3] {
        [(self.cols - 1) as f64 * self.square_m / 2.0, (self.rows - 1) as f64 * self.square_m / 2.0, 0.0]
    }
    /// The printed paper, board frame: the squares and one square of white
    /// around them, as [x0, x1, y0, y1] (metres).
    pub fn paper(&self) -> [f64; 4] {
        let s = self.square_m;
        [-2.0 * s, (self.cols as f64 + 1.0) * s, -2.0 * s, (self.rows as f64 + 1.0) * s]
    }
}

/// An 8-bit gray image in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

/// Why a board photo could not be read, or a board not found or posed.
#[derive(Debug, thiserror::Error)]
pub enum BoardError {
    #[error("{}: file not found", path.display())]
    NotFound { path: std::path::PathBuf },
    #[error("{}: cannot read", path.display())]
    Unreadable {
        path: std::path::PathBuf,
        #[source]
        source: opencv::Error,
    },
    #[error("{}: not an image OpenCV can decode", path.display())]
    NotAnImage { path: std::path::PathBuf },
    #[error("solvePnP found no pose for the board")]
    NoPose,
    #[error("a board corner is behind the camera")]
    CornerBehind,
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
    #[error(transparent)]
    Pool(#[from] crate::rt::opencv::PoolError),
}

type Result<T, E = BoardError> = std::result::Result<T, E>;

impl GrayImage {
    pub fn mat(&self) -> Result<opencv::boxed_ref::BoxedRef<'_, Mat>> {
        Ok(Mat::new_rows_cols_with_data::<u8>(self.height as i32, self.width as i32, &self.pixels)?)
    }
}

/// Read any image OpenCV decodes (JPEG, PNG, BMP, TIFF, PPM/PGM) as gray the
/// way OpenCV's calibration samples do: `imread` in colour, then
/// `cvtColor(BGR2GRAY)` (not libjpeg's own gray decoding).
pub fn read_gray(path: &Path) -> Result<GrayImage> {
    crate::rt::opencv::single_threaded()?;
    if !path.exists() {
        return Err(BoardError::NotFound { path: path.to_path_buf() });
    }
    let bgr = opencv::imgcodecs::imread(path.as_os_str(), opencv::imgcodecs::IMREAD_COLOR)
        .map_err(|source| BoardError::Unreadable { path: path.to_path_buf(), source })?;
    if bgr.empty() {
        return Err(BoardError::NotAnImage { path: path.to_path_buf() });
    }
    let mut gray = Mat::default();
    imgproc::cvt_color_def(&bgr, &mut gray, imgproc::COLOR_BGR2GRAY)?;
    let (w, h) = (gray.cols() as u32, gray.rows() as u32);
    let pixels =
        if gray.is_continuous() { gray.data_bytes()?.to_vec() } else { gray.try_clone()?.data_bytes()?.to_vec() };
    Ok(GrayImage { width: w, height: h, pixels })
}

/// Inner-corner spacing (px) of a detected board: the shortest distance
/// between neighbours along a row or a column.
pub fn min_spacing(corners: &[[f32; 2]], size: BoardSize) -> f32 {
    let (c, r) = (size.cols as usize, size.rows as usize);
    let mut best = f32::INFINITY;
    for j in 0..r {
        for i in 0..c {
            let p = corners[j * c + i];
            let mut d = |q: [f32; 2]| best = best.min(((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt());
            if i + 1 < c {
                d(corners[j * c + i + 1]);
            }
            if j + 1 < r {
                d(corners[(j + 1) * c + i]);
            }
        }
    }
    best
}

/// Find the board and refine its corners to sub-pixel accuracy. `fast`
/// adds `CALIB_CB_FAST_CHECK` (quick refusal of frames without a board, for
/// live video). None when the board is not (fully) in the image.
pub fn find_corners(img: &GrayImage, size: BoardSize, fast: bool) -> Result<Option<Vec<[f32; 2]>>> {
    crate::rt::opencv::single_threaded()?;
    let mat = img.mat()?;
    let mut corners: Vector<Point2f> = Vector::new();
    let mut flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
    if fast {
        flags |= calib3d::CALIB_CB_FAST_CHECK;
    }
    let found =
        calib3d::find_chessboard_corners(&mat, Size::new(size.cols as i32, size.rows as i32), &mut corners, flags)?;
    if !found || corners.len() != (size.cols * size.rows) as usize {
        return Ok(None);
    }
    let raw: Vec<[f32; 2]> = corners.iter().map(|p| [p.x, p.y]).collect();
    // OpenCV's standard recipe: an 11 px half-window (23 x 23); on a board
    // imaged smaller than that, no more than the corner spacing less a pixel,
    // so the window never reaches past the neighbouring corners.
    let half = ((min_spacing(&raw, size).floor() as i32) - 1).clamp(2, 11);
    let crit =
        TermCriteria::new(core::TermCriteria_Type::COUNT as i32 + core::TermCriteria_Type::EPS as i32, 30, 0.001)?;
    imgproc::corner_sub_pix(&mat, &mut corners, Size::new(half, half), Size::new(-1, -1), crit)?;
    Ok(Some(corners.iter().map(|p| [p.x, p.y]).collect()))
}

/// The board's pose (board frame → camera) from its corners in a
/// *distorted* image, by OpenCV's `solvePnP` (iterative, planar start);
/// with the reprojection RMS in pixels.
pub fn board_pose(
    cam: &CameraModel,
    board: &Board,
    corners: &[[f32; 2]],
) -> Result<(Rotation3<f64>, Vector3<f64>, f64)> {
    let obj = board.object_points_cv();
    let img: Vector<Point2f> = corners.iter().map(|p| Point2f::new(p[0], p[1])).collect();
    let k = Mat::from_slice_2d(&[[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])?;
    let d = Mat::from_slice(&cam.dist)?;
    let (mut rvec, mut tvec) = (Mat::default(), Mat::default());
    if !calib3d::solve_pnp(&obj, &img, &k, &d, &mut rvec, &mut tvec, false, calib3d::SOLVEPNP_ITERATIVE)? {
        return Err(BoardError::NoPose);
    }
    let r: Vec<f64> = (0..3).map(|i| rvec.at::<f64>(i).copied()).collect::<Result<_, _>>()?;
    let t: Vec<f64> = (0..3).map(|i| tvec.at::<f64>(i).copied()).collect::<Result<_, _>>()?;
    let rot = Rotation3::new(Vector3::new(r[0], r[1], r[2]));
    let tr = Vector3::new(t[0], t[1], t[2]);
    let mut se = 0.0;
    for (k, c) in corners.iter().enumerate() {
        let p = board.object_point(k);
        let x = rot * Vector3::new(p[0], p[1], p[2]) + tr;
        let px = cam.project_distorted(&x).ok_or(BoardError::CornerBehind)?;
        se += (px.x - c[0] as f64).powi(2) + (px.y - c[1] as f64).powi(2);
    }
    Ok((rot, tr, (se / corners.len() as f64).sqrt()))
}

/// Draws a printed chessboard (black and white squares, one square of white
/// paper around them) through a camera model, lens distortion included.
/// A pixel an edge crosses is the mean of 8 x 8 samples over its area (a
/// coarser grid shifts the corners `find_corners` finds by a few tenths of a
/// pixel, which tilts the board's pose by about 0.1°). For tests and
/// rendered commissioning scenes.
pub struct BoardRenderer {
    cam: CameraModel,
    /// Unit-depth rays through the pixel corners: (width + 1) x (height + 1),
    /// corner (u, v) at the image position (u − ½, v − ½).
    corner_rays: Vec<[f64; 2]>,
}

pub const BOARD_BLACK: f64 = 25.0;
pub const BOARD_WHITE: f64 = 225.0;
/// Samples per side of a pixel that an edge of the board crosses.
const EDGE_SAMPLES: usize = 8;

/// Where rays meet a board at one pose.
struct BoardAt {
    n: Vector3<f64>,
    nt: f64,
    rt: Rotation3<f64>,
    t: Vector3<f64>,
    s: f64,
    paper: [f64; 4],
    squares: [f64; 4],
}

impl BoardAt {
    fn new(board: &Board, r: &Rotation3<f64>, t: &Vector3<f64>) -> Self {
        let n = r * Vector3::z();
        let s = board.square_m;
        BoardAt {
            n,
            nt: n.dot(t),
            rt: r.transpose(),
            t: *t,
            s,
            paper: board.paper(),
            // squares: index floor(x/s)+1 in 0..=cols
            squares: [-s, board.cols as f64 * s, -s, board.rows as f64 * s],
        }
    }

    /// The paper's gray value where the unit-depth ray (x, y, 1) meets it; None off the paper.
    fn shade(&self, x: f64, y: f64) -> Option<f64> {
        let d = Vector3::new(x, y, 1.0);
        let den = self.n.dot(&d);
        if den.abs() < 1e-12 {
            return None;
        }
        let depth = self.nt / den;
        if depth <= 0.0 {
            return None;
        }
        let p = self.rt * (d * depth - self.t);
        let [x0, x1, y0, y1] = self.paper;
        if p.x < x0 || p.x > x1 || p.y < y0 || p.y > y1 {
            return None;
        }
        let [sx0, sx1, sy0, sy1] = self.squares;
        let inside = p.x >= sx0 && p.x < sx1 && p.y >= sy0 && p.y < sy1;
        let black = inside && (((p.x / self.s).floor() as i64 + (p.y / self.s).floor() as i64) & 1 == 0);
        Some(if black { BOARD_BLACK } else { BOARD_WHITE })
    }
}

impl BoardRenderer {
    pub fn new(cam: &CameraModel) -> Self {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut corner_rays = Vec::with_capacity((w + 1) * (h + 1));
        for v in 0..=h {
            for u in 0..=w {
                let r = cam.ray_of_distorted_pixel(u as f64 - 0.5, v as f64 - 0.5);
                corner_rays.push([r.x, r.y]);
            }
        }
        BoardRenderer { cam: *cam, corner_rays }
    }

    /// Draw `board` at pose (board frame → camera) `r`, `t` over `out`
    /// (pixels the paper does not cover keep their value; edges blend).
    pub fn draw(&self, board: &Board, r: &Rotation3<f64>, t: &Vector3<f64>, out: &mut [u8]) {
        let at = BoardAt::new(board, r, t);
        let (w, h) = (self.cam.width as usize, self.cam.height as usize);
        // The paper's value at every pixel corner: a pixel whose four corners
        // agree is uniform (the squares are many pixels wide).
        let corner: Vec<Option<f64>> = self.corner_rays.iter().map(|&[x, y]| at.shade(x, y)).collect();
        let n2 = (EDGE_SAMPLES * EDGE_SAMPLES) as f64;
        for v in 0..h {
            for u in 0..w {
                let k = [v * (w + 1) + u, v * (w + 1) + u + 1, (v + 1) * (w + 1) + u, (v + 1) * (w + 1) + u + 1];
                let o = &mut out[v * w + u];
                let c0 = corner[k[0]];
                if k[1..].iter().all(|&i| corner[i] == c0) {
                    if let Some(val) = c0 {
                        *o = val.round() as u8;
                    }
                    continue;
                }
                // an edge crosses the pixel: sample its area, rays interpolated between its corners
                let [a, b, c, d] = k.map(|i| self.corner_rays[i]);
                let (mut sum, mut hits) = (0.0, 0usize);
                for j in 0..EDGE_SAMPLES {
                    let fy = (j as f64 + 0.5) / EDGE_SAMPLES as f64;
                    for i in 0..EDGE_SAMPLES {
                        let fx = (i as f64 + 0.5) / EDGE_SAMPLES as f64;
                        let lerp = |q: usize| {
                            (a[q] * (1.0 - fx) + b[q] * fx) * (1.0 - fy) + (c[q] * (1.0 - fx) + d[q] * fx) * fy
                        };
                        if let Some(val) = at.shade(lerp(0), lerp(1)) {
                            sum += val;
                            hits += 1;
                        }
                    }
                }
                if hits > 0 {
                    let val = (sum + (n2 - hits as f64) * *o as f64) / n2;
                    *o = val.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }

    /// Pixels of the board's inner corners at a pose, as the camera sees them.
    pub fn true_corners(&self, board: &Board, r: &Rotation3<f64>, t: &Vector3<f64>) -> Vec<[f64; 2]> {
        (0..board.corners())
            .filter_map(|k| {
                let p = board.object_point(k);
                self.cam.project_distorted(&(r * Vector3::new(p[0], p[1], p[2]) + t)).map(|q| [q.x, q.y])
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn board_sizes_parse_and_refuse_plainly() {
        assert_eq!("9x6".parse::<BoardSize>().unwrap(), BoardSize { cols: 9, rows: 6 });
        assert_eq!("4X6".parse::<BoardSize>().unwrap(), BoardSize { cols: 4, rows: 6 });
        let e = "9-6".parse::<BoardSize>().unwrap_err();
        assert!(e.contains("inner corners as WxH"), "{e}");
        let e = "1x6".parse::<BoardSize>().unwrap_err();
        assert!(e.contains("at least 2x2"), "{e}");
        let b = Board::new("3x2".parse().unwrap(), 0.03);
        assert_eq!(b.object_point(4), [0.03, 0.03, 0.0]);
        assert_eq!(b.centre(), [0.03, 0.015, 0.0]);
    }

    #[test]
    fn a_rendered_board_is_found_at_its_true_corners_and_its_pose_recovered() {
        let cam = CameraModel::study();
        let rend = BoardRenderer::new(&cam);
        let board = Board::new(BoardSize { cols: 9, rows: 6 }, 0.025);
        let r = Rotation3::new(Vector3::new(0.25, -0.3, 0.05));
        let c = board.centre();
        let t = Vector3::new(0.0, 0.0, 0.7) - r * Vector3::new(c[0], c[1], c[2]);
        let mut img = vec![128u8; (cam.width * cam.height) as usize];
        rend.draw(&board, &r, &t, &mut img);
        let g = GrayImage { width: cam.width, height: cam.height, pixels: img };
        let found = find_corners(&g, board.size(), false).unwrap().expect("board found");
        let truth = rend.true_corners(&board, &r, &t);
        // OpenCV may start from either end of a board; compare in the order that fits.
        let err = |rev: bool| {
            let n = truth.len();
            (0..n)
                .map(|k| {
                    let f = found[if rev { n - 1 - k } else { k }];
                    ((f[0] as f64 - truth[k][0]).powi(2) + (f[1] as f64 - truth[k][1]).powi(2)).sqrt()
                })
                .fold(0.0f64, f64::max)
        };
        let (e0, e1) = (err(false), err(true));
        let e = e0.min(e1);
        // cornerSubPix's own interpolation limits how exact the found corners are
        assert!(e < 0.5, "max corner error {e:.3} px");
        let mut ordered = found.clone();
        if e1 < e0 {
            ordered.reverse();
        }
        let (rr, tt, rms) = board_pose(&cam, &board, &ordered).unwrap();
        assert!(rms < 0.25, "{rms}");
        let ang = (rr.transpose() * r).angle().to_degrees();
        assert!(ang < 0.2, "rotation off by {ang}°");
        assert!((tt - t).norm() < 0.002, "{tt} vs {t}");
    }
}
