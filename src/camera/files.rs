//! Calibration files and what they mean for the [`CameraModel`]:
//! `camera.yaml` in OpenCV's FileStorage YAML (read and written by OpenCV's
//! own `cv::FileStorage`, see [`file_storage`](super::file_storage)), and ROS
//! `camera_info` YAML (see [`super::ros_camera_info`]).
//! This file holds the mapping: field names ↔ CameraModel, and the checks.

use std::fmt;
use std::path::Path;

use super::corner_map::{CalibrationSource, CornerMap};
use super::file_storage::{write_text, Field, FileStorageReader, FileStorageWriter, Matrix};
use super::model::CameraModel;
use super::ros_camera_info;

/// An error in a file, naming the file, the line and the field when known.
#[derive(Debug, Clone, PartialEq)]
pub struct FileError {
    pub file: String,
    pub line: Option<usize>,
    pub field: Option<String>,
    pub message: String,
}

impl FileError {
    pub fn new(file: impl Into<String>, line: Option<usize>, field: Option<&str>, message: impl Into<String>) -> Self {
        FileError { file: file.into(), line, field: field.map(str::to_owned), message: message.into() }
    }
    /// The file could not be read at all.
    pub fn io(file: &Path, e: &std::io::Error) -> Self {
        let what = match e.kind() {
            std::io::ErrorKind::NotFound => "file not found".to_string(),
            _ => format!("cannot read: {e}"),
        };
        FileError::new(file.display().to_string(), None, None, what)
    }
}

impl fmt::Display for FileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
        }
        write!(f, ": ")?;
        if let Some(k) = &self.field {
            write!(f, "{k}: ")?;
        }
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for FileError {}

/// The fields of a calibration file that make a [`CameraModel`], as either
/// format holds them.
pub(crate) struct CalibrationFields {
    pub image_width: Option<Field<i64>>,
    pub image_height: Option<Field<i64>>,
    pub camera_matrix: Option<Field<Matrix>>,
    pub distortion_model: Option<Field<String>>,
    /// The key as the file spells it, and its numbers.
    pub distortion: Option<(&'static str, Field<Matrix>)>,
}

/// Keys a calibration file may give the distortion under (OpenCV's samples
/// and ROS use the first).
pub(crate) const DISTORTION_KEYS: [&str; 3] = ["distortion_coefficients", "dist_coeffs", "distortion_coeffs"];

/// Read a camera calibration: OpenCV FileStorage YAML (`camera.yaml`, as
/// `cv::FileStorage` and `cv2.FileStorage` write it) or ROS `camera_info` YAML.
pub fn read_camera_yaml(path: &Path) -> Result<CameraModel, FileError> {
    let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, &e))?;
    parse_camera_yaml(&text, &path.display().to_string())
}

/// A camera model and what its calibration file recorded of the corners' coverage.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub model: CameraModel,
    pub coverage: CalibrationSource,
}

/// Read a calibration file once: its camera model (as [`read_camera_yaml`])
/// and its `corner_coverage`. A bad coverage does not refuse the model: the
/// coverage names what is wrong with it.
pub fn read_calibration(path: &Path) -> Result<Calibration, FileError> {
    let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, &e))?;
    let file = path.display().to_string();
    if !is_file_storage(&text) {
        // camera_info has no place for the coverage
        let model = camera_model(ros_camera_info::parse(&text, &file)?, &file)?;
        return Ok(Calibration { model, coverage: CalibrationSource::NotRecorded });
    }
    let r = FileStorageReader::from_text(&text, &file)?;
    let model = camera_model(file_storage_fields(&r)?, &file)?;
    Ok(Calibration { model, coverage: CalibrationSource::of_read(CornerMap::read(&r)) })
}

/// Is `text` OpenCV FileStorage YAML? It starts with a `%YAML` directive,
/// which camera_info files do not have.
fn is_file_storage(text: &str) -> bool {
    text.trim_start_matches('\u{feff}').starts_with("%YAML")
}

/// Parse the text of a calibration file; `file` names it in errors.
pub fn parse_camera_yaml(text: &str, file: &str) -> Result<CameraModel, FileError> {
    let fields = if is_file_storage(text) {
        file_storage_fields(&FileStorageReader::from_text(text, file)?)?
    } else {
        ros_camera_info::parse(text, file)?
    };
    camera_model(fields, file)
}

fn file_storage_fields(r: &FileStorageReader) -> Result<CalibrationFields, FileError> {
    let mut distortion = None;
    for key in DISTORTION_KEYS {
        if let Some(m) = r.matrix(key)? {
            distortion = Some((key, m));
            break;
        }
    }
    Ok(CalibrationFields {
        image_width: r.integer("image_width")?,
        image_height: r.integer("image_height")?,
        camera_matrix: r.matrix("camera_matrix")?,
        distortion_model: r.string("distortion_model")?,
        distortion,
    })
}

/// Check the fields and make the camera model of them.
fn camera_model(f: CalibrationFields, file: &str) -> Result<CameraModel, FileError> {
    let missing = |k: &str| {
        FileError::new(
            file,
            None,
            Some(k),
            "missing (a camera calibration needs image_width, image_height, camera_matrix, distortion_coefficients)",
        )
    };
    let image_size = |key: &str, v: &Option<Field<i64>>| -> Result<u32, FileError> {
        let v = v.as_ref().ok_or_else(|| missing(key))?;
        match u32::try_from(v.value) {
            Ok(n @ 1..=65535) => Ok(n),
            _ => Err(FileError::new(file, v.line, Some(key), format!("{} is not a usable image size", v.value))),
        }
    };
    let (width, height) = (image_size("image_width", &f.image_width)?, image_size("image_height", &f.image_height)?);

    let km = f.camera_matrix.ok_or_else(|| missing("camera_matrix"))?;
    let kerr = |msg: String| FileError::new(file, km.line, Some("camera_matrix"), msg);
    let k = &km.value.values;
    if k.len() != 9 {
        return Err(kerr(format!("expected 9 numbers, found {}", k.len())));
    }
    if let Some((r, c)) = km.value.shape.filter(|&s| s != (3, 3)) {
        return Err(kerr(format!("expected a 3x3 matrix, found {r}x{c}")));
    }
    let [fx, skew, cx, z1, fy, cy, z2, z3, one] = [k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]];
    if !(fx > 0.0 && fy > 0.0) {
        return Err(kerr(format!("focal lengths must be > 0, found fx {fx}, fy {fy}")));
    }
    if z1 != 0.0 || z2 != 0.0 || z3 != 0.0 || (one - 1.0).abs() > 1e-12 {
        return Err(kerr("not a camera matrix: expected [ fx, 0, cx, 0, fy, cy, 0, 0, 1 ]".into()));
    }
    if skew.abs() > 1e-9 * fx {
        return Err(kerr(format!("skew {skew} is not supported (element 2 must be 0)")));
    }

    if let Some(m) =
        f.distortion_model.as_ref().filter(|m| !matches!(m.value.as_str(), "plumb_bob" | "rational_polynomial" | ""))
    {
        return Err(FileError::new(
            file,
            m.line,
            Some("distortion_model"),
            format!("'{}' is not supported (use plumb_bob: k1 k2 p1 p2 k3)", m.value),
        ));
    }
    let (dkey, dm) = f.distortion.ok_or_else(|| missing("distortion_coefficients"))?;
    let d = &dm.value.values;
    let derr = |msg: String| FileError::new(file, dm.line, Some(dkey), msg);
    let mut dist = [0.0; 5];
    match d.len() {
        0 => {}
        4 | 5 => dist[..d.len()].copy_from_slice(d),
        8 | 12 | 14 if d[5..].iter().all(|&x| x == 0.0) => dist.copy_from_slice(&d[..5]),
        8 | 12 | 14 => {
            return Err(derr(format!(
                "{} coefficients with rational/prism/tilt terms are not supported (only k1 k2 p1 p2 k3)",
                d.len()
            )))
        }
        n => return Err(derr(format!("expected 4 or 5 numbers (k1 k2 p1 p2 [k3]), found {n}"))),
    }
    Ok(CameraModel { width, height, fx, fy, cx, cy, dist })
}

/// Write the DATASET.md fields of camera.yaml: image size, camera matrix,
/// distortion.
pub fn write_camera_fields(w: &mut FileStorageWriter, cam: &CameraModel) -> Result<(), FileError> {
    let size = |v: u32| i32::try_from(v).expect("image sizes fit in i32");
    w.integer("image_width", size(cam.width))?;
    w.integer("image_height", size(cam.height))?;
    w.matrix("camera_matrix", 3, 3, &[cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0])?;
    w.matrix("distortion_coefficients", 1, 5, &cam.dist)
}

/// camera.yaml text as OpenCV's FileStorage writes it (numbers read back
/// bit-exactly).
pub fn camera_yaml_string(cam: &CameraModel) -> Result<String, FileError> {
    let mut w = FileStorageWriter::new("camera.yaml")?;
    write_camera_fields(&mut w, cam)?;
    w.finish()
}

/// Write camera.yaml (OpenCV FileStorage YAML).
pub fn write_camera_yaml(path: &Path, cam: &CameraModel) -> Result<(), FileError> {
    let text = camera_yaml_string(cam).map_err(|e| FileError { file: path.display().to_string(), ..e })?;
    write_text(path, &text)
}

/// ROS `camera_info` YAML (camera_calibration_parsers' layout, plumb_bob).
pub fn ros_camera_info_string(cam: &CameraModel, camera_name: &str) -> Result<String, FileError> {
    ros_camera_info::to_string(cam, camera_name, "camera_info.yaml")
}

/// Write ROS camera_info YAML.
pub fn write_ros_camera_info(path: &Path, cam: &CameraModel, camera_name: &str) -> Result<(), FileError> {
    let text = ros_camera_info::to_string(cam, camera_name, &path.display().to_string())?;
    write_text(path, &text)
}

#[cfg(test)]
#[path = "files_tests.rs"]
mod tests;
