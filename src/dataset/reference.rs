//! reference.yaml: the level platform — its image and its plane pose
//! (DATASET.md). OpenCV FileStorage YAML, read with the same parser as
//! camera.yaml.

use std::path::Path;

use nalgebra::{Rotation3, Vector3};

use crate::camera::files::fsyaml::{self, Node};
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

fn vec3(root: &Node, key: &str, file: &str) -> Result<Option<[f64; 3]>, FileError> {
    let Some(n) = root.get(key) else { return Ok(None) };
    let (v, _, line) = fsyaml::numbers(n, file, key)?;
    if v.len() != 3 {
        return Err(FileError::new(file, Some(line), Some(key), format!("expected 3 numbers, found {}", v.len())));
    }
    Ok(Some([v[0], v[1], v[2]]))
}

/// Parse reference.yaml text; `file` names it in errors.
pub fn parse_reference_yaml(text: &str, file: &str) -> Result<Reference, FileError> {
    let root = fsyaml::parse(text, file)?;
    let missing = |k: &str| FileError::new(file, None, Some(k), "missing");
    let image_node = root.get("image").ok_or_else(|| missing("image"))?;
    let image = fsyaml::string(image_node, file, "image")?;
    let plane_rvec = vec3(&root, "plane_rvec", file)?.ok_or_else(|| missing("plane_rvec"))?;
    let plane_tvec = vec3(&root, "plane_tvec", file)?.ok_or_else(|| missing("plane_tvec"))?;
    let pivot = vec3(&root, "pivot", file)?.unwrap_or([0.0; 3]);
    if plane_tvec[2] <= 0.0 {
        let line = root.get("plane_tvec").map(|n| n.line);
        return Err(FileError::new(
            file,
            line,
            Some("plane_tvec"),
            format!("the platform must be in front of the camera (tz > 0), found tz = {}", plane_tvec[2]),
        ));
    }
    let platform_extent = match root.get("platform_extent") {
        None => None,
        Some(n) if n.is_null() => None,
        Some(n) => {
            let (v, _, line) = fsyaml::numbers(n, file, "platform_extent")?;
            if v.len() != 4 {
                return Err(FileError::new(
                    file,
                    Some(line),
                    Some("platform_extent"),
                    format!("expected 4 numbers (xmin, xmax, ymin, ymax), found {}", v.len()),
                ));
            }
            if !(v[0] < v[1] && v[2] < v[3]) {
                return Err(FileError::new(
                    file,
                    Some(line),
                    Some("platform_extent"),
                    format!("expected xmin < xmax and ymin < ymax, found [ {}, {}, {}, {} ]", v[0], v[1], v[2], v[3]),
                ));
            }
            Some([v[0], v[1], v[2], v[3]])
        }
    };
    Ok(Reference { image, plane_rvec, plane_tvec, pivot, platform_extent })
}

pub fn read_reference_yaml(path: &Path) -> Result<Reference, FileError> {
    let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, &e))?;
    parse_reference_yaml(&text, &path.display().to_string())
}

/// reference.yaml text (OpenCV FileStorage YAML; numbers read back exactly).
pub fn reference_yaml_string(r: &Reference) -> String {
    let mut s = format!(
        "%YAML:1.0\n---\nimage: {}\nplane_rvec: {}\nplane_tvec: {}\npivot: {}\n",
        fsyaml::fmt_string(&r.image),
        fsyaml::fmt_list(&r.plane_rvec),
        fsyaml::fmt_list(&r.plane_tvec),
        fsyaml::fmt_list(&r.pivot)
    );
    if let Some(e) = r.platform_extent {
        s.push_str(&format!("platform_extent: {}\n", fsyaml::fmt_list(&e)));
    }
    s
}

pub fn write_reference_yaml(path: &Path, r: &Reference) -> Result<(), FileError> {
    std::fs::write(path, reference_yaml_string(r))
        .map_err(|e| FileError::new(path.display().to_string(), None, None, format!("cannot write: {e}")))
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
        let text = reference_yaml_string(&r);
        assert!(text.starts_with("%YAML:1.0\n---\nimage: images/reference.png\nplane_rvec: [ 2.70707"), "{text}");
        assert_eq!(parse_reference_yaml(&text, "reference.yaml").unwrap(), r);
        let none = Reference { platform_extent: None, image: "my images/ref 1.png".into(), ..r };
        assert_eq!(parse_reference_yaml(&reference_yaml_string(&none), "reference.yaml").unwrap(), none);
    }

    #[test]
    fn reads_the_dataset_md_example_with_comments() {
        let t = "%YAML:1.0\n---\nimage: images/reference.png      # the level platform\nplane_rvec: [ 2.5, 0.1, 0.0 ]       # Rodrigues\nplane_tvec: [ 0.01, -0.02, 0.8 ]       # metres\npivot: [ 0., 0., 0. ]\nplatform_extent: [ -0.25, 0.25, -0.20, 0.20 ]   # xmin, xmax, ymin, ymax\n";
        let r = parse_reference_yaml(t, "reference.yaml").unwrap();
        assert_eq!(r.plane_tvec, [0.01, -0.02, 0.8]);
        assert_eq!(r.platform_extent, Some([-0.25, 0.25, -0.2, 0.2]));
        assert!(r.on_platform(0.1, 0.1) && !r.on_platform(0.3, 0.0));
        // OpenCV matrices are accepted for the vectors, pivot may be absent
        let m = "%YAML:1.0\n---\nimage: ref.png\nplane_rvec: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ 2.5, 0.1, 0. ]\nplane_tvec: [ 0, 0, 0.8 ]\n";
        let r = parse_reference_yaml(m, "reference.yaml").unwrap();
        assert_eq!((r.plane_rvec, r.pivot, r.platform_extent), ([2.5, 0.1, 0.0], [0.0; 3], None));
    }

    #[test]
    fn malformed_reference_names_line_and_field() {
        let good = reference_yaml_string(&sample());
        let cases = [
            (good.replace("plane_tvec: [ 0., 1e-17, 0.88 ]", "plane_tvec: [ 0., 0.88 ]"), "reference.yaml:5: plane_tvec: expected 3 numbers, found 2"),
            (good.replace("plane_tvec: [ 0., 1e-17, 0.88 ]", "plane_tvec: [ 0., x, 0.88 ]"), "reference.yaml:5: plane_tvec: element 2 'x' is not a finite number"),
            (good.replace("plane_tvec: [ 0., 1e-17, 0.88 ]", "plane_tvec: [ 0., 0., -0.88 ]"), "reference.yaml:5: plane_tvec: the platform must be in front of the camera (tz > 0), found tz = -0.88"),
            (good.replace("[ -0.25, 0.25, -0.2, 0.2 ]", "[ 0.25, -0.25, -0.2, 0.2 ]"), "reference.yaml:7: platform_extent: expected xmin < xmax and ymin < ymax, found [ 0.25, -0.25, -0.2, 0.2 ]"),
            (good.replace("image: images/reference.png\n", ""), "reference.yaml: image: missing"),
        ];
        for (text, want) in cases {
            let e = parse_reference_yaml(&text, "reference.yaml").unwrap_err().to_string();
            assert_eq!(e, want);
        }
    }
}
