//! `tiltcam eval --per-image FILE.csv`: one row per image, so that any
//! figure of a report can be recomputed, regressed or plotted by others.
//!
//! Columns: `file, tilt_x_deg, tilt_y_deg, meas_x_deg, meas_y_deg,
//! err_x_deg, err_y_deg, sigma_x_deg, sigma_y_deg, valid, reason, inliers`.
//! - `tilt_*`: the truth (empty for `expect=invalid` rows and sets without truth);
//! - `meas_*`, `sigma_*`: what the chain solved, also when it refused the
//!   result (then `valid` is 0 and `reason` says why); empty when it solved
//!   no pose at all;
//! - `err_*`: measured − true, wherever both are there;
//! - `valid`: 1 or 0; `reason`: the invalid reason's name (`none` when valid);
//! - `inliers`: the correspondences the solve kept.

use std::fmt::Write as _;
use std::path::Path;

use super::datasheet::Sample;

/// One image's row.
#[derive(Debug, Clone, PartialEq)]
pub struct PerImage {
    pub file: String,
    /// The true tilt (x, y), when known and the image is to be measured.
    pub truth_deg: Option<[f64; 2]>,
    pub class: Option<String>,
    /// The solved tilt and its σ, when a pose was solved.
    pub measured_deg: Option<[f64; 2]>,
    pub sigma_deg: Option<[f64; 2]>,
    pub valid: bool,
    pub reason: &'static str,
    pub inliers: usize,
}

impl PerImage {
    /// Measured − true, when both are known.
    pub fn error_deg(&self) -> Option<[f64; 2]> {
        let (t, m) = (self.truth_deg?, self.measured_deg?);
        Some([m[0] - t[0], m[1] - t[1]])
    }

    /// The datasheet's sample: a valid measurement of an image with truth.
    pub fn sample(&self) -> Option<Sample> {
        let e = self.error_deg().filter(|_| self.valid)?;
        Some(Sample { tilt_deg: self.truth_deg?, error_deg: e, class: self.class.clone() })
    }
}

pub const HEADER: &str =
    "file,tilt_x_deg,tilt_y_deg,meas_x_deg,meas_y_deg,err_x_deg,err_y_deg,sigma_x_deg,sigma_y_deg,valid,reason,inliers";

/// The CSV text (RFC 4180 quoting for the file name).
pub fn csv_string(rows: &[PerImage]) -> String {
    let mut s = String::from(HEADER);
    s.push('\n');
    let pair = |s: &mut String, v: Option<[f64; 2]>| match v {
        Some([a, b]) => {
            let _ = write!(s, ",{a:.6},{b:.6}");
        }
        None => s.push_str(",,"),
    };
    for r in rows {
        if r.file.contains([',', '"', '\n', '\r']) {
            let _ = write!(s, "\"{}\"", r.file.replace('"', "\"\""));
        } else {
            s.push_str(&r.file);
        }
        pair(&mut s, r.truth_deg);
        pair(&mut s, r.measured_deg);
        pair(&mut s, r.error_deg());
        pair(&mut s, r.sigma_deg);
        let _ = writeln!(s, ",{},{},{}", r.valid as u8, r.reason, r.inliers);
    }
    s
}

pub fn write_csv(path: &Path, rows: &[PerImage]) -> Result<(), super::eval_error::EvalError> {
    std::fs::write(path, csv_string(rows))
        .map_err(|source| super::eval_error::EvalError::PerImage { path: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_carry_every_column_and_leave_unknowns_empty() {
        let rows = vec![
            PerImage {
                file: "images/a.png".into(),
                truth_deg: Some([1.0, -2.0]),
                class: None,
                measured_deg: Some([1.0025, -2.001]),
                sigma_deg: Some([0.002, 0.003]),
                valid: true,
                reason: "none",
                inliers: 250,
            },
            PerImage {
                file: "images/b, c.png".into(),
                truth_deg: None,
                class: None,
                measured_deg: None,
                sigma_deg: None,
                valid: false,
                reason: "no_features",
                inliers: 0,
            },
        ];
        let text = csv_string(&rows);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], HEADER);
        assert_eq!(lines[0].split(',').count(), 12);
        assert_eq!(
            lines[1],
            "images/a.png,1.000000,-2.000000,1.002500,-2.001000,0.002500,-0.001000,0.002000,0.003000,1,none,250"
        );
        assert_eq!(lines[2], "\"images/b, c.png\",,,,,,,,,0,no_features,0");
        assert_eq!(rows[0].sample().map(|s| s.error_deg), rows[0].error_deg());
        // Refused, or without truth: not a datasheet sample.
        assert!(rows[1].sample().is_none());
        assert!(PerImage { valid: false, ..rows[0].clone() }.sample().is_none());
    }
}
