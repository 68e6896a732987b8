//! reference.yaml: the level platform — its image and its plane pose
//! (DATASET.md). OpenCV FileStorage YAML, read and written by OpenCV's
//! FileStorage like camera.yaml.

use std::path::Path;

use nalgebra::{Rotation3, Vector3};

use crate::camera::file_storage::{write_text, FileStorageReader, FileStorageWriter};
use crate::camera::files::FileError;

/// The level platform: `X_c = R_ref · X_p + t_ref`.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// Image of the level platform, path relative to the dataset directory.
    pub image: String,
    /// Rodrigues vector (rad), platform frame → camera frame.
    pub plane_rvec: [f64; 3],
    /// Metres.
    pub plane_tvec: [f64; 3],
    /// Point the platform tilts about, platform frame, metres.
    pub pivot: [f64; 3],
    /// xmin, xmax, ymin, ymax of the platform on its plane (m); None = the
    /// whole image is the platform.
    pub platform_extent: Option<[f64; 4]>,
}

impl Reference {
    pub fn rotation(&self) -> Rotation3<f64> {
        Rotation3::new(Vector3::from(self.plane_rvec))
    }
    pub fn translation(&self) -> Vector3<f64> {
        Vector3::from(self.plane_tvec)
    }
    pub fn pivot(&self) -> Vector3<f64> {
        Vector3::from(self.pivot)
    }
    /// Is the platform-frame point (x, y) on the platform?
    pub fn on_platform(&self, x: f64, y: f64) -> bool {
        match self.platform_extent {
            Some([x0, x1, y0, y1]) => x >= x0 && x <= x1 && y >= y0 && y <= y1,
            None => true,
        }
    }
}

fn vec3(r: &FileStorageReader, key: &str) -> Result<Option<[f64; 3]>, FileError> {
    let Some(m) = r.matrix(key)? else { return Ok(None) };
    match m.value.values[..] {
        [x, y, z] => Ok(Some([x, y, z])),
        ref v => Err(r.error(key, format!("expected 3 numbers, found {}", v.len()))),
    }
}

/// Parse reference.yaml text; `file` names it in errors.
pub fn parse_reference_yaml(text: &str, file: &str) -> Result<Reference, FileError> {
    reference_of(&FileStorageReader::from_text(text, file)?)
}

pub fn read_reference_yaml(path: &Path) -> Result<Reference, FileError> {
    reference_of(&FileStorageReader::open(path)?)
}

fn reference_of(r: &FileStorageReader) -> Result<Reference, FileError> {
    let missing = |k: &str| FileError::new(r.file(), None, Some(k), "missing");
    let image = r.string("image")?.ok_or_else(|| missing("image"))?.value;
    let plane_rvec = vec3(r, "plane_rvec")?.ok_or_else(|| missing("plane_rvec"))?;
    let plane_tvec = vec3(r, "plane_tvec")?.ok_or_else(|| missing("plane_tvec"))?;
    let pivot = vec3(r, "pivot")?.unwrap_or([0.0; 3]);
    if plane_tvec[2] <= 0.0 {
        return Err(r.error(
            "plane_tvec",
            format!("the platform must be in front of the camera (tz > 0), found tz = {}", plane_tvec[2]),
        ));
    }
    let platform_extent = match r.matrix("platform_extent")?.map(|m| m.value.values) {
        None => None,
        Some(v) if v.len() != 4 => {
            return Err(
                r.error("platform_extent", format!("expected 4 numbers (xmin, xmax, ymin, ymax), found {}", v.len()))
            )
        }
        Some(v) if !(v[0] < v[1] && v[2] < v[3]) => {
            return Err(r.error(
                "platform_extent",
                format!("expected xmin < xmax and ymin < ymax, found [ {}, {}, {}, {} ]", v[0], v[1], v[2], v[3]),
            ))
        }
        Some(v) => Some([v[0], v[1], v[2], v[3]]),
    };
    Ok(Reference { image, plane_rvec, plane_tvec, pivot, platform_extent })
}

/// reference.yaml text, written by OpenCV's FileStorage (numbers read back
/// exactly).
pub fn reference_yaml_string(r: &Reference) -> Result<String, FileError> {
    let mut w = FileStorageWriter::new("reference.yaml")?;
    w.string("image", &r.image)?;
    w.list("plane_rvec", &r.plane_rvec)?;
    w.list("plane_tvec", &r.plane_tvec)?;
    w.list("pivot", &r.pivot)?;
    if let Some(e) = r.platform_extent {
        w.list("platform_extent", &e)?;
    }
    w.finish()
}

pub fn write_reference_yaml(path: &Path, r: &Reference) -> Result<(), FileError> {
    let text = reference_yaml_string(r).map_err(|e| FileError { file: path.display().to_string(), ..e })?;
    write_text(path, &text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Reference {
        Reference {
            image: "images/reference.png".into(),
            plane_rvec: [2.7070795643911953, -0.061787346483740894, -0.07635513034465646],
            plane_tvec: [0.0, 1e-17, 0.88],
            pivot: [0.0, 0.0, 0.0],
            platform_extent: Some([-0.25, 0.25, -0.2, 0.2]),
        }
    }

    #[test]
    fn reference_yaml_round_trip() {
        let r = sample();
        let text = reference_yaml_string(&r).unwrap();
        assert!(text.starts_with("%YAML:1.0\n---\nimage: \"images/reference.png\"\nplane_rvec: [ 2.70707"), "{text}");
        assert_eq!(parse_reference_yaml(&text, "reference.yaml").unwrap(), r);
        let none = Reference { platform_extent: None, image: "my images/réf 1.png".into(), ..r };
        let text = reference_yaml_string(&none).unwrap();
        assert!(!text.contains("platform_extent"), "{text}");
        assert_eq!(parse_reference_yaml(&text, "reference.yaml").unwrap(), none);
    }

    #[test]
    fn reads_the_dataset_md_example_with_comments() {
        let t = "%YAML:1.0\n---\nimage: images/reference.png      # the level platform\nplane_rvec: [ 2.5, 0.1, 0.0 ]       # Rodrigues\nplane_tvec: [ 0.01, -0.02, 0.8 ]       # metres\npivot: [ 0., 0., 0. ]\nplatform_extent: [ -0.25, 0.25, -0.20, 0.20 ]   # xmin, xmax, ymin, ymax\n";
        let r = parse_reference_yaml(t, "reference.yaml").unwrap();
        assert_eq!(r.image, "images/reference.png");
        assert_eq!(r.plane_tvec, [0.01, -0.02, 0.8]);
        assert_eq!(r.platform_extent, Some([-0.25, 0.25, -0.2, 0.2]));
        assert!(r.on_platform(0.1, 0.1) && !r.on_platform(0.3, 0.0));
        // OpenCV matrices are accepted for the vectors, pivot and platform_extent may be absent
        let m = "%YAML:1.0\n---\nimage: ref.png\nplane_rvec: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ 2.5, 0.1, 0. ]\nplane_tvec: [ 0, 0, 0.8 ]\n";
        let r = parse_reference_yaml(m, "reference.yaml").unwrap();
        assert_eq!((r.plane_rvec, r.pivot, r.platform_extent), ([2.5, 0.1, 0.0], [0.0; 3], None));
        // an empty value is no list: OpenCV's FileStorage reads it as a string
        let e = parse_reference_yaml(&format!("{m}platform_extent:\n"), "reference.yaml").unwrap_err().to_string();
        assert_eq!(e, "reference.yaml:10: platform_extent: expected a list of numbers [ ... ] or a matrix");
    }

    #[test]
    fn malformed_reference_names_line_and_field() {
        let good = "%YAML:1.0\n---\nimage: images/reference.png\nplane_rvec: [ 2.7, -0.06, -0.07 ]\nplane_tvec: [ 0., 1e-17, 0.88 ]\npivot: [ 0., 0., 0. ]\nplatform_extent: [ -0.25, 0.25, -0.2, 0.2 ]\n";
        assert_eq!(parse_reference_yaml(good, "reference.yaml").unwrap().plane_tvec, [0.0, 1e-17, 0.88]);
        let cases = [
            (good.replace("plane_tvec: [ 0., 1e-17, 0.88 ]", "plane_tvec: [ 0., 0.88 ]"), "reference.yaml:5: plane_tvec: expected 3 numbers, found 2"),
            (good.replace("plane_tvec: [ 0., 1e-17, 0.88 ]", "plane_tvec: [ 0., x, 0.88 ]"), "reference.yaml:5: plane_tvec: element 2 'x' is not a number"),
            (good.replace("plane_tvec: [ 0., 1e-17, 0.88 ]", "plane_tvec: [ 0., 0., -0.88 ]"), "reference.yaml:5: plane_tvec: the platform must be in front of the camera (tz > 0), found tz = -0.88"),
            (good.replace("[ -0.25, 0.25, -0.2, 0.2 ]", "[ 0.25, -0.25, -0.2, 0.2 ]"), "reference.yaml:7: platform_extent: expected xmin < xmax and ymin < ymax, found [ 0.25, -0.25, -0.2, 0.2 ]"),
            (good.replace("image: images/reference.png\n", ""), "reference.yaml: image: missing"),
            // OpenCV reads the unclosed list on into the next line, and says so there
            (good.replace("pivot: [ 0., 0., 0. ]", "pivot: [ 0., 0., 0. "), "reference.yaml:7: platform_extent: not valid OpenCV FileStorage YAML: Incorrect indentation"),
            (format!("{good}pivot: [ 1., 0., 0. ]\n"), "reference.yaml:8: pivot: duplicate key (remove one of the two)"),
        ];
        for (text, want) in cases {
            let e = parse_reference_yaml(&text, "reference.yaml").unwrap_err().to_string();
            assert_eq!(e, want);
        }
    }
}
