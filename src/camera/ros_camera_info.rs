//! ROS `camera_info` YAML (camera_calibration_parsers' layout), through
//! serde-saphyr: maintained, pure Rust, errors with line and column, and
//! floats written so that YAML 1.1 readers (PyYAML, rospy) read them as
//! floats (`1.0e-20`, never `1e-20`).

use serde::{Deserialize, Serialize};
use serde_saphyr::FlowSeq;

use super::file_storage::{Field, KeyLines, Matrix};
use super::files::{CalibrationFields, FileError, DISTORTION_KEYS};
use super::CameraModel;

#[derive(Deserialize)]
struct CameraInfoIn {
    image_width: Option<i64>,
    image_height: Option<i64>,
    camera_matrix: Option<MatrixIn>,
    distortion_model: Option<String>,
    #[serde(alias = "dist_coeffs", alias = "distortion_coeffs")]
    distortion_coefficients: Option<MatrixIn>,
}

#[derive(Deserialize)]
struct MatrixIn {
    rows: Option<usize>,
    cols: Option<usize>,
    data: Vec<f64>,
}

#[derive(Serialize)]
struct CameraInfoOut<'a> {
    image_width: u32,
    image_height: u32,
    camera_name: &'a str,
    camera_matrix: MatrixOut,
    distortion_model: &'a str,
    distortion_coefficients: MatrixOut,
    rectification_matrix: MatrixOut,
    projection_matrix: MatrixOut,
}

#[derive(Serialize)]
struct MatrixOut {
    rows: usize,
    cols: usize,
    data: FlowSeq<Vec<f64>>,
}

impl MatrixOut {
    fn new(rows: usize, cols: usize, data: &[f64]) -> Self {
        MatrixOut { rows, cols, data: FlowSeq(data.to_vec()) }
    }
}

/// The calibration fields of a camera_info file; `file` names it in errors,
/// with the line of each field's key.
pub(crate) fn parse(text: &str, file: &str) -> Result<CalibrationFields, FileError> {
    let info: CameraInfoIn = serde_saphyr::from_str(text).map_err(|e| yaml_error(&e, text, file))?;
    let keys = KeyLines::of(text);
    let field = |key: &str| keys.line(key);
    let matrix = |key: &'static str, m: MatrixIn| -> Result<Field<Matrix>, FileError> {
        let value =
            Matrix::new(m.data, m.rows.zip(m.cols)).map_err(|msg| FileError::new(file, field(key), Some(key), msg))?;
        Ok(Field { value, line: field(key) })
    };
    let dkey = DISTORTION_KEYS.into_iter().find(|k| keys.line(k).is_some()).unwrap_or("distortion_coefficients");
    Ok(CalibrationFields {
        image_width: info.image_width.map(|value| Field { value, line: field("image_width") }),
        image_height: info.image_height.map(|value| Field { value, line: field("image_height") }),
        camera_matrix: info.camera_matrix.map(|m| matrix("camera_matrix", m)).transpose()?,
        distortion_model: info.distortion_model.map(|value| Field { value, line: field("distortion_model") }),
        distortion: info.distortion_coefficients.map(|m| matrix(dkey, m)).transpose()?.map(|m| (dkey, m)),
    })
}

/// serde-saphyr's message at its line, naming the top-level field there.
fn yaml_error(e: &serde_saphyr::Error, text: &str, file: &str) -> FileError {
    let plain = e.render_with_options(serde_saphyr::render_options! { snippets: serde_saphyr::SnippetMode::Off });
    match e.location().map(|l| (l.line() as usize, l.column())).filter(|&(l, _)| l > 0) {
        Some((line, column)) => {
            let what = plain.trim_end_matches(&format!(" at line {line}, column {column}")).to_string();
            FileError::new(file, Some(line), KeyLines::of(text).key_at(line), format!("{what} (column {column})"))
        }
        None => FileError::new(file, None, None, plain),
    }
}

/// camera_info text (plumb_bob). Monocular: R = I and P = [K | 0], because
/// tiltcam rectifies into the same camera matrix (its undistort stage keeps K).
pub(crate) fn to_string(cam: &CameraModel, camera_name: &str, file: &str) -> Result<String, FileError> {
    let k = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0];
    let r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let p = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    let info = CameraInfoOut {
        image_width: cam.width,
        image_height: cam.height,
        camera_name,
        camera_matrix: MatrixOut::new(3, 3, &k),
        distortion_model: "plumb_bob",
        distortion_coefficients: MatrixOut::new(1, 5, &cam.dist),
        rectification_matrix: MatrixOut::new(3, 3, &r),
        projection_matrix: MatrixOut::new(3, 4, &p),
    };
    serde_saphyr::to_string(&info)
        .map_err(|e| FileError::new(file, None, None, format!("cannot write camera_info YAML: {e}")))
}
