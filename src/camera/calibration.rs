//! Camera calibration by Zhang's method (OpenCV `calibrateCamera`): from the
//! corners of a chessboard seen in several views, the intrinsics and the
//! lens distortion (k1 k2 p1 p2 k3), with per-view reprojection errors,
//! outliers named, how much of the image the views covered, and plain advice
//! when the calibration is not to be trusted everywhere.

use super::chessboard::Board;
use super::file_storage::{write_text, FileStorageWriter};
use super::files::{write_camera_fields, FileError};
use super::CameraModel;
use opencv::calib3d;
use opencv::core::{self, Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use std::path::Path;

/// Why a calibration could not be made or written.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error(
        "only {views} view{} with the whole board: calibration needs at least {MIN_VIEWS} (10–20 are usual), from different angles and positions",
        if *views == 1 { "" } else { "s" }
    )]
    TooFewViews { views: usize },
    #[error("OpenCV calibrateCamera")]
    Calibrate(#[source] opencv::Error),
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
    #[error(transparent)]
    Pool(#[from] crate::rt::opencv::PoolError),
    #[error(transparent)]
    File(#[from] FileError),
    #[error("{}: cannot write", path.display())]
    Write {
        path: std::path::PathBuf,
        #[source]
        source: FileError,
    },
}

type Result<T, E = CalibrationError> = std::result::Result<T, E>;

/// One view of the board: its name (the image file) and its refined corners.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub name: String,
    pub corners: Vec<[f32; 2]>,
}

/// Which cells of a grid over the image the board has covered.
#[derive(Debug, Clone, PartialEq)]
pub struct Coverage {
    pub width: u32,
    pub height: u32,
    pub cols: usize,
    pub rows: usize,
    /// Per cell (row-major): in how many views a board corner was in it.
    pub hits: Vec<u32>,
}

impl Coverage {
    /// A 6 x 4 grid (cells of about a sixth of the width and a quarter of the height).
    pub fn new(width: u32, height: u32) -> Self {
        Self::with_grid(width, height, 6, 4)
    }
    pub fn with_grid(width: u32, height: u32, cols: usize, rows: usize) -> Self {
        Coverage { width, height, cols, rows, hits: vec![0; cols * rows] }
    }

    /// The cells that hold at least one of the board's corners (corners on
    /// the image border count for the border cell).
    pub fn cells_of(&self, corners: &[[f32; 2]], board_cols: u32, board_rows: u32) -> Vec<usize> {
        if corners.len() != (board_cols * board_rows) as usize {
            return Vec::new();
        }
        let (cw, ch) = (self.width as f32 / self.cols as f32, self.height as f32 / self.rows as f32);
        let mut cells: Vec<usize> = corners
            .iter()
            .map(|p| {
                let c = ((p[0] / cw).floor().max(0.0) as usize).min(self.cols - 1);
                let r = ((p[1] / ch).floor().max(0.0) as usize).min(self.rows - 1);
                r * self.cols + c
            })
            .collect();
        cells.sort_unstable();
        cells.dedup();
        cells
    }

    pub fn add(&mut self, corners: &[[f32; 2]], board_cols: u32, board_rows: u32) {
        for i in self.cells_of(corners, board_cols, board_rows) {
            self.hits[i] += 1;
        }
    }

    /// Share of cells the board covered at least once.
    pub fn fraction(&self) -> f64 {
        self.hits.iter().filter(|&&h| h > 0).count() as f64 / self.hits.len().max(1) as f64
    }

    /// The four image-corner cells, and whether each was covered.
    pub fn image_corners_covered(&self) -> [bool; 4] {
        let (c, r) = (self.cols, self.rows);
        [0, c - 1, (r - 1) * c, r * c - 1].map(|i| self.hits[i] > 0)
    }

    /// The grid as text: `#` covered, `.` never.
    pub fn map(&self) -> String {
        let mut s = String::new();
        for r in 0..self.rows {
            s.push_str("    ");
            for c in 0..self.cols {
                s.push_str(if self.hits[r * self.cols + c] > 0 { " #" } else { " ." });
            }
            s.push('\n');
        }
        s
    }

    /// Advice when the views leave parts of the image unseen (empty: fine).
    pub fn advice(&self) -> Vec<String> {
        let mut a = Vec::new();
        let frac = self.fraction();
        let corners = self.image_corners_covered();
        let missing: Vec<&str> = ["top-left", "top-right", "bottom-left", "bottom-right"]
            .iter()
            .zip(corners)
            .filter(|(_, c)| !c)
            .map(|(n, _)| *n)
            .collect();
        if frac < 0.7 {
            a.push(format!(
                "the board covered only {:.0} % of the image: the lens distortion is known only where the board has been — \
                 add views with the board near the edges and in the corners of the image",
                frac * 100.0
            ));
        }
        if !missing.is_empty() {
            a.push(format!("the board was never in the {} corner{} of the image: add views there (hold the board so it fills that corner)", missing.join(", "), if missing.len() > 1 { "s" } else { "" }));
        }
        a
    }
}

/// How a view fitted the calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewFit {
    pub name: String,
    /// RMS reprojection error of this view's corners, px.
    pub rms_px: f64,
    /// Angle between the board's normal and the optical axis, degrees.
    pub board_tilt_deg: f64,
    /// Distance camera → board origin, metres (square size as given).
    pub distance_m: f64,
    pub outlier: bool,
}

/// The result of a calibration.
#[derive(Debug, Clone)]
pub struct Calibration {
    pub camera: CameraModel,
    /// Overall RMS reprojection error (calibrateCamera's return value), px.
    pub rms_px: f64,
    /// Views used in the final fit, in input order.
    pub views: Vec<ViewFit>,
    /// Views dropped as outliers (their fit in the first pass).
    pub dropped: Vec<ViewFit>,
    /// One standard deviation of fx fy cx cy k1 k2 p1 p2 k3.
    pub std_dev: [f64; 9],
    pub coverage: Coverage,
    /// Where the kept views' corners fell, on a finer grid (kept in camera.yaml).
    pub corners: super::corner_map::CornerMap,
    pub board: Board,
    pub flags: i32,
    /// Plain-language warnings about the result (empty: nothing to add).
    pub advice: Vec<String>,
}

/// Options of a calibration.
#[derive(Debug, Clone, Copy)]
pub struct CalibrateOptions {
    /// Fix k3 = 0 (`CALIB_FIX_K3`): the safer model when the views do not
    /// reach the image corners.
    pub fix_k3: bool,
    /// Drop outlier views and fit again.
    pub drop_outliers: bool,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions { fix_k3: false, drop_outliers: true }
    }
}

/// At least this many views with a board: fewer cannot fix 9 parameters well.
pub const MIN_VIEWS: usize = 3;

/// A view is an outlier when its RMS exceeds both this many times the median
/// and [`OUTLIER_MIN_PX`].
pub const OUTLIER_FACTOR: f64 = 3.0;
pub const OUTLIER_MIN_PX: f64 = 0.25;

struct Fit {
    camera: CameraModel,
    rms: f64,
    per_view: Vec<f64>,
    rvecs: Vec<[f64; 3]>,
    tvecs: Vec<[f64; 3]>,
    std_dev: [f64; 9],
}

fn mat_f64(m: &Mat) -> Result<Vec<f64>> {
    if m.is_continuous() {
        return Ok(m.data_typed::<f64>()?.to_vec());
    }
    Ok(m.try_clone()?.data_typed::<f64>()?.to_vec())
}

fn fit(views: &[&View], board: &Board, width: u32, height: u32, flags: i32) -> Result<Fit> {
    let obj1: Vector<Point3f> = board.object_points_cv();
    let mut obj: Vector<Vector<Point3f>> = Vector::new();
    let mut img: Vector<Vector<Point2f>> = Vector::new();
    for v in views {
        obj.push(obj1.clone());
        img.push(v.corners.iter().map(|p| Point2f::new(p[0], p[1])).collect());
    }
    let mut k = Mat::default();
    let mut d = Mat::default();
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let (mut sd_in, mut sd_ex, mut per_view) = (Mat::default(), Mat::default(), Mat::default());
    // calibrateCamera's own default criteria
    let crit = TermCriteria::new(
        core::TermCriteria_Type::COUNT as i32 + core::TermCriteria_Type::EPS as i32,
        30,
        f64::EPSILON,
    )?;
    let rms = calib3d::calibrate_camera_extended(
        &obj,
        &img,
        Size::new(width as i32, height as i32),
        &mut k,
        &mut d,
        &mut rvecs,
        &mut tvecs,
        &mut sd_in,
        &mut sd_ex,
        &mut per_view,
        flags,
        crit,
    )
    .map_err(CalibrationError::Calibrate)?;
    let kv = mat_f64(&k)?;
    let dv = mat_f64(&d)?;
    let mut dist = [0.0; 5];
    for (o, x) in dist.iter_mut().zip(dv.iter()) {
        *o = *x;
    }
    let sd = mat_f64(&sd_in)?;
    let mut std_dev = [0.0; 9];
    // stdDeviationsIntrinsics: fx fy cx cy k1 k2 p1 p2 k3 k4 …
    for (o, x) in std_dev.iter_mut().zip(sd.iter()) {
        *o = *x;
    }
    let three = |m: &Mat| -> Result<[f64; 3]> {
        let v = mat_f64(m)?;
        Ok([v[0], v[1], v[2]])
    };
    Ok(Fit {
        camera: CameraModel { width, height, fx: kv[0], fy: kv[4], cx: kv[2], cy: kv[5], dist },
        rms,
        per_view: mat_f64(&per_view)?,
        rvecs: rvecs.iter().map(|m| three(&m)).collect::<Result<_>>()?,
        tvecs: tvecs.iter().map(|m| three(&m)).collect::<Result<_>>()?,
        std_dev,
    })
}

fn fits_of(f: &Fit, views: &[&View]) -> Vec<ViewFit> {
    let mut sorted = f.per_view.clone();
    sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = sorted[sorted.len() / 2];
    views
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let r = nalgebra::Rotation3::new(nalgebra::Vector3::from(f.rvecs[i]));
            let n = r * nalgebra::Vector3::z();
            let tilt = n.z.abs().min(1.0).acos().to_degrees();
            let rms = f.per_view[i];
            ViewFit {
                name: v.name.clone(),
                rms_px: rms,
                board_tilt_deg: tilt,
                distance_m: nalgebra::Vector3::from(f.tvecs[i]).norm(),
                outlier: rms > OUTLIER_FACTOR * median && rms > OUTLIER_MIN_PX,
            }
        })
        .collect()
}

/// Largest normalised radius up to which the radial distortion
/// r·(1 + k1 r² + k2 r⁴ + k3 r⁶) keeps increasing (None: it does up to `limit`).
pub fn radial_fold_radius(dist: &[f64; 5], limit: f64) -> Option<f64> {
    let [k1, k2, _, _, k3] = *dist;
    let steps = 2000;
    for i in 1..=steps {
        let r = limit * i as f64 / steps as f64;
        let r2 = r * r;
        let deriv = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2 + 7.0 * k3 * r2 * r2 * r2;
        if deriv <= 0.0 {
            return Some(r);
        }
    }
    None
}

/// Calibrate from the views that show the whole board.
pub fn calibrate(
    views: &[View],
    board: &Board,
    width: u32,
    height: u32,
    opts: &CalibrateOptions,
) -> Result<Calibration> {
    crate::rt::opencv::single_threaded()?;
    if views.len() < MIN_VIEWS {
        return Err(CalibrationError::TooFewViews { views: views.len() });
    }
    let flags = if opts.fix_k3 { calib3d::CALIB_FIX_K3 } else { 0 };
    let all: Vec<&View> = views.iter().collect();
    let first = fit(&all, board, width, height, flags)?;
    let first_fits = fits_of(&first, &all);
    let (used, f, fits, dropped) = if opts.drop_outliers
        && first_fits.iter().any(|v| v.outlier)
        && views.len() - first_fits.iter().filter(|v| v.outlier).count() >= MIN_VIEWS
    {
        let kept: Vec<&View> = all.iter().zip(&first_fits).filter(|(_, f)| !f.outlier).map(|(v, _)| *v).collect();
        let dropped: Vec<ViewFit> = first_fits.iter().filter(|f| f.outlier).cloned().collect();
        let f = fit(&kept, board, width, height, flags)?;
        let fits = fits_of(&f, &kept);
        (kept, f, fits, dropped)
    } else {
        (all, first, first_fits, Vec::new())
    };

    let mut coverage = Coverage::new(width, height);
    for v in &used {
        coverage.add(&v.corners, board.cols, board.rows);
    }
    let mut advice = coverage.advice();
    let cam = f.camera;
    // How far from the centre the board reached, and where the model folds.
    let reach_px = used
        .iter()
        .flat_map(|v| v.corners.iter())
        .map(|p| ((p[0] as f64 - cam.cx).powi(2) + (p[1] as f64 - cam.cy).powi(2)).sqrt())
        .fold(0.0, f64::max);
    let corner_px = [(0.0, 0.0), (width as f64, 0.0), (0.0, height as f64), (width as f64, height as f64)]
        .iter()
        .map(|(x, y)| ((x - cam.cx).powi(2) + (y - cam.cy).powi(2)).sqrt())
        .fold(0.0, f64::max);
    let f_mean = (cam.fx + cam.fy) / 2.0;
    if let Some(r) = radial_fold_radius(&cam.dist, 1.5 * corner_px / f_mean) {
        let fold_px = r * f_mean;
        if fold_px < 1.5 * corner_px {
            advice.push(format!(
                "the fitted distortion stops being monotonic at about {fold_px:.0} px from the centre (the image corners are {corner_px:.0} px out, the board reached {reach_px:.0} px): \
                 undistorting the full frame folds beyond that — add views that reach the image corners, or calibrate again with --fix-k3"
            ));
        }
    }
    let max_tilt = fits.iter().map(|v| v.board_tilt_deg).fold(0.0, f64::max);
    if max_tilt < 20.0 {
        advice.push(format!(
            "the board was never tilted more than {max_tilt:.0}° towards the camera: add views with the board tilted 20–45° in different directions, \
             or the focal length stays poorly determined"
        ));
    }
    let rel = f.std_dev[0] / cam.fx;
    if rel > 0.01 {
        advice.push(format!(
            "fx is known only to ±{:.1} % (one σ): add views (more angles, the whole image)",
            rel * 100.0
        ));
    }
    if f.rms > 1.0 {
        advice.push(format!("the overall reprojection error {:.2} px is high (a good calibration is well below 0.5 px): check focus, motion blur, and that the board is flat", f.rms));
    }
    Ok(Calibration {
        camera: cam,
        rms_px: f.rms,
        views: fits,
        dropped,
        std_dev: f.std_dev,
        coverage,
        corners: super::corner_map::CornerMap::of(width, height, used.iter().map(|v| v.corners.as_slice())),
        board: *board,
        flags,
        advice,
    })
}

impl Calibration {
    /// camera.yaml, written by OpenCV's FileStorage: the DATASET.md keys
    /// first, then the calibration's evidence as OpenCV's own calibration
    /// sample writes it.
    pub fn camera_yaml(&self) -> Result<String, FileError> {
        let mut w = FileStorageWriter::new("camera.yaml")?;
        write_camera_fields(&mut w, &self.camera)?;
        let errs: Vec<f64> = self.views.iter().map(|v| v.rms_px).collect();
        let names: Vec<String> = self.views.iter().map(|v| v.name.clone()).collect();
        let count = |n: usize| i32::try_from(n).expect("counts fit in i32");
        w.real("avg_reprojection_error", self.rms_px)?;
        w.integer("board_width", count(self.board.cols as usize))?;
        w.integer("board_height", count(self.board.rows as usize))?;
        w.real("square_size", self.board.square_m)?;
        w.integer("nr_of_frames", count(self.views.len()))?;
        w.integer("flags", self.flags)?;
        w.matrix("std_dev_intrinsics", 1, self.std_dev.len(), &self.std_dev)?;
        w.matrix("per_view_reprojection_errors", 1, errs.len(), &errs)?;
        w.strings("image_names", &names)?;
        self.corners.write(&mut w)?;
        if let Ok(v) = core::get_version_string() {
            w.string("opencv_version", &v)?;
        }
        w.finish()
    }

    pub fn write_camera_yaml(&self, path: &Path) -> Result<()> {
        let text = self.camera_yaml().map_err(|source| CalibrationError::Write { path: path.to_path_buf(), source })?;
        write_text(path, &text)?;
        Ok(())
    }

    /// The human report.
    pub fn report(&self) -> String {
        let c = &self.camera;
        let sd = &self.std_dev;
        let mut s = String::new();
        s.push_str(&format!(
            "camera    {}x{}  fx {:.3} ±{:.2}  fy {:.3} ±{:.2}  cx {:.3} ±{:.2}  cy {:.3} ±{:.2}\n",
            c.width, c.height, c.fx, sd[0], c.fy, sd[1], c.cx, sd[2], c.cy, sd[3]
        ));
        s.push_str(&format!(
            "distortion k1 {:.6}  k2 {:.6}  p1 {:.6}  p2 {:.6}  k3 {:.6}{}\n",
            c.dist[0],
            c.dist[1],
            c.dist[2],
            c.dist[3],
            c.dist[4],
            if self.flags & calib3d::CALIB_FIX_K3 != 0 { " (fixed)" } else { "" }
        ));
        s.push_str(&format!("RMS       {:.4} px over {} views\n", self.rms_px, self.views.len()));
        s.push_str("per view  (RMS px, board tilt to the camera, distance)\n");
        for v in &self.views {
            s.push_str(&format!(
                "  {:<24} {:.4} px  {:>4.0}°  {:.3} m{}\n",
                v.name,
                v.rms_px,
                v.board_tilt_deg,
                v.distance_m,
                if v.outlier { "  OUTLIER" } else { "" }
            ));
        }
        for v in &self.dropped {
            s.push_str(&format!("  {:<24} {:.4} px  dropped as an outlier (more than {OUTLIER_FACTOR}x the median; blur, a moved board or a wrong corner order)\n", v.name, v.rms_px));
        }
        s.push_str(&format!(
            "coverage  {:.0} % of the image ({}x{} grid; # = the board was there)\n",
            self.coverage.fraction() * 100.0,
            self.coverage.cols,
            self.coverage.rows
        ));
        s.push_str(&self.coverage.map());
        for a in &self.advice {
            s.push_str(&format!("advice    {a}\n"));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coverage_counts_the_cells_the_board_corners_reach() {
        let mut cov = Coverage::with_grid(600, 400, 6, 4);
        // a 3x2 board with corners at x 0, 150, 300 and y 0, 200 (cells are 100 x 100 px)
        let corners = vec![[0.0, 0.0], [150.0, 0.0], [300.0, 0.0], [0.0, 200.0], [150.0, 200.0], [300.0, 200.0]];
        cov.add(&corners, 3, 2);
        assert_eq!(cov.fraction(), 6.0 / 24.0);
        assert_eq!(cov.image_corners_covered(), [true, false, false, false]);
        assert_eq!(cov.map(), "     # # . # . .\n     . . . . . .\n     # # . # . .\n     . . . . . .\n");
        let adv = cov.advice();
        assert!(adv[0].contains("only 25 %"), "{adv:?}");
        assert!(adv[1].contains("top-right, bottom-left, bottom-right corners"), "{adv:?}");
        // a wrong corner count adds nothing
        cov.add(&corners[..5], 3, 2);
        assert_eq!(cov.fraction(), 6.0 / 24.0);
        // a 6x4 board with a corner in every cell (the last ones on the border): no advice
        let all: Vec<[f32; 2]> = (0..24).map(|i| [(i % 6) as f32 * 120.0, (i / 6) as f32 * 133.4]).collect();
        cov.add(&all, 6, 4);
        assert_eq!(cov.fraction(), 1.0);
        assert!(cov.advice().is_empty());
    }

    #[test]
    fn the_fold_radius_of_a_radial_model() {
        // k1 < 0 alone: 1 + 3 k1 r² = 0 at r = sqrt(-1/(3 k1))
        let r = radial_fold_radius(&[-0.3, 0.0, 0.0, 0.0, 0.0], 2.0).unwrap();
        assert!((r - (1.0f64 / 0.9).sqrt()).abs() < 2e-3, "{r}");
        assert_eq!(radial_fold_radius(&[-0.25, 3.84, 0.0, 0.0, 0.0], 1.0), None);
    }
}
