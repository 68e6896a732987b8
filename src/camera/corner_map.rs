//! Where on the sensor a calibration's chessboard corners were: a coarse
//! grid of counts over the image, kept in camera.yaml (`corner_coverage`,
//! an `!!opencv-matrix` of whole numbers written and read by OpenCV's
//! FileStorage). The lens model is fitted to these corners, so it is known
//! where they were and extrapolated elsewhere: the web page draws the grid
//! under the platform's box.

use super::file_storage::{FileStorageReader, FileStorageWriter};
use super::files::FileError;
use std::path::Path;

/// The camera.yaml key.
pub const KEY: &str = "corner_coverage";
/// The grid's columns and rows (cells of a sixteenth of the width and a twelfth of the height).
pub const COLS: usize = 16;
pub const ROWS: usize = 12;

/// Corners per cell of a `cols` × `rows` grid over a `width` × `height` image.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CornerMap {
    pub width: u32,
    pub height: u32,
    pub cols: usize,
    pub rows: usize,
    /// Row-major: how many corners of all the calibration's views fell in each cell.
    pub counts: Vec<u32>,
}

impl CornerMap {
    /// The map of `views`' corners (each view's list of image points).
    pub fn of<'a>(width: u32, height: u32, views: impl IntoIterator<Item = &'a [[f32; 2]]>) -> Self {
        let mut m = CornerMap { width, height, cols: COLS, rows: ROWS, counts: vec![0; COLS * ROWS] };
        for corners in views {
            for p in corners {
                if let Some(i) = m.cell_at(p[0] as f64, p[1] as f64) {
                    m.counts[i] += 1;
                }
            }
        }
        m
    }

    /// The cell that holds pixel (x, y); None outside the image.
    pub fn cell_at(&self, x: f64, y: f64) -> Option<usize> {
        let (w, h) = (self.width as f64, self.height as f64);
        if !(x >= 0.0 && y >= 0.0 && x <= w && y <= h) {
            return None;
        }
        let c = ((x / w * self.cols as f64) as usize).min(self.cols - 1);
        let r = ((y / h * self.rows as f64) as usize).min(self.rows - 1);
        Some(r * self.cols + c)
    }

    /// The cells a box (x0, y0, x1, y1 pixels) overlaps, and how many of them hold a corner.
    pub fn covered_in(&self, b: [f64; 4]) -> (usize, usize) {
        let (cw, ch) = (self.width as f64 / self.cols as f64, self.height as f64 / self.rows as f64);
        let span = |lo: f64, hi: f64, size: f64, n: usize| {
            let first = (lo.max(0.0) / size).floor() as usize;
            let last = ((hi / size).ceil() as usize).min(n);
            first.min(n)..last
        };
        let (mut cells, mut covered) = (0, 0);
        for r in span(b[1], b[3], ch, self.rows) {
            for c in span(b[0], b[2], cw, self.cols) {
                cells += 1;
                covered += (self.counts[r * self.cols + c] > 0) as usize;
            }
        }
        (cells, covered)
    }

    /// Write it under `KEY`.
    pub fn write(&self, w: &mut FileStorageWriter) -> Result<(), FileError> {
        let counts: Vec<i32> = self.counts.iter().map(|&n| i32::try_from(n).unwrap_or(i32::MAX)).collect();
        w.int_matrix(KEY, self.rows, self.cols, &counts)
    }

    /// Read it from `r` (None: the file has no `KEY`, as files written before it).
    /// The grid spans the file's image_width × image_height.
    pub fn read(r: &FileStorageReader) -> Result<Option<Self>, FileError> {
        let Some(m) = r.matrix(KEY)? else { return Ok(None) };
        let size = |key: &str| -> Result<u32, FileError> {
            let v = r.integer(key)?.ok_or_else(|| r.error(key, format!("missing (the {KEY} grid spans the image)")))?;
            u32::try_from(v.value).ok().filter(|&n| n > 0).ok_or_else(|| r.error(key, "not a usable image size"))
        };
        let (width, height) = (size("image_width")?, size("image_height")?);
        let Some((rows, cols)) = m.value.shape.filter(|&(r, c)| r > 0 && c > 0) else {
            return Err(r.error(KEY, "expected a matrix with rows and cols (as `tiltcam calibrate` writes it)"));
        };
        let counts = m
            .value
            .values
            .iter()
            .map(|&v| (v >= 0.0 && v.fract() == 0.0 && v <= u32::MAX as f64).then_some(v as u32))
            .collect::<Option<Vec<u32>>>()
            .ok_or_else(|| r.error(KEY, "the counts must be whole numbers >= 0"))?;
        Ok(Some(CornerMap { width, height, cols, rows, counts }))
    }

    /// Read it from the calibration file at `path` (None: none recorded, or a
    /// ROS camera_info file, which has no place for it).
    fn read_file(path: &Path) -> Result<Option<Self>, FileError> {
        let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, &e))?;
        if !text.trim_start_matches('\u{feff}').starts_with("%YAML") {
            return Ok(None);
        }
        Self::read(&FileStorageReader::from_text(&text, &path.display().to_string())?)
    }
}

/// Where a camera model came from, and what it recorded of its calibration's corners.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum CalibrationSource {
    /// A calibration file with its corners' coverage.
    Recorded(CornerMap),
    /// A calibration file without one (written before `tiltcam calibrate` kept it, or by another tool).
    NotRecorded,
    /// No calibration file: the built-in camera model (the demo's synthetic
    /// camera renders its frames with exactly this model; no chessboard was ever seen).
    #[default]
    BuiltIn,
    /// The coverage could not be read (the error); the camera model may still be good.
    Unreadable(String),
}

impl CalibrationSource {
    /// What reading a calibration file's map gave.
    pub fn of_read(read: Result<Option<CornerMap>, FileError>) -> Self {
        match read {
            Ok(Some(m)) => CalibrationSource::Recorded(m),
            Ok(None) => CalibrationSource::NotRecorded,
            Err(e) => CalibrationSource::Unreadable(e.to_string()),
        }
    }

    /// What `file` (None: the built-in model) records, read for the map
    /// alone: for a camera model that did not come from it (a replayed
    /// dataset brings its own).
    pub fn of(file: Option<&Path>) -> Self {
        let Some(f) = file else { return CalibrationSource::BuiltIn };
        Self::of_read(CornerMap::read_file(f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corners_are_counted_per_cell_and_read_back() {
        // 160 x 120: cells of 10 x 10 px.
        let a: &[[f32; 2]] = &[[0.0, 0.0], [5.0, 5.0], [159.9, 119.9], [160.0, 120.0]];
        let m = CornerMap::of(160, 120, [a, &[[-1.0, 3.0]][..]]);
        assert_eq!((m.counts[0], m.counts[COLS * ROWS - 1], m.counts.iter().sum::<u32>()), (2, 2, 4));
        assert_eq!(m.covered_in([0.0, 0.0, 20.0, 20.0]), (4, 1), "a 2 x 2 cell box, one cell with corners");
        assert_eq!(m.covered_in([150.0, 110.0, 200.0, 200.0]), (1, 1), "clamped to the image");
        let mut w = FileStorageWriter::new("camera.yaml").unwrap();
        w.integer("image_width", 160).unwrap();
        w.integer("image_height", 120).unwrap();
        m.write(&mut w).unwrap();
        let text = w.finish().unwrap();
        assert!(text.contains("corner_coverage: !!opencv-matrix\n   rows: 12\n   cols: 16\n   dt: i\n"), "{text}");
        let r = FileStorageReader::from_text(&text, "camera.yaml").unwrap();
        assert_eq!(CornerMap::read(&r).unwrap(), Some(m));
        let older = FileStorageReader::from_text("%YAML:1.0\n---\nimage_width: 4\n", "old.yaml").unwrap();
        assert_eq!(CornerMap::read(&older).unwrap(), None, "a file from before the map has none");
    }
}
