//! The calibration's coverage map (a commissioning aid): where on the
//! sensor the calibration's chessboard corners were (camera.yaml's
//! `corner_coverage`), against where the platform's box lies, and the
//! share of the box's cells the calibration reached. The lens model is
//! fitted where the corners were and extrapolated elsewhere. Read with the
//! camera model (`camera::files::read_calibration`), answered once when the
//! server starts and served as JSON at `/api/coverage`.

use crate::camera::corner_map::{CalibrationSource, CornerMap};
use serde::Serialize;

/// `/api/coverage`.
#[derive(Debug, Clone, Serialize)]
pub struct CoverageAnswer {
    /// The grid of corner counts (None: no coverage recorded; `verdict` says why).
    pub map: Option<CornerMap>,
    /// The platform's box on the sensor (x0, y0, x1, y1 px), where the reference saw it.
    pub platform_box: Option<[f64; 4]>,
    /// Cells under the platform's box, and how many of them hold a calibration corner.
    pub box_cells: usize,
    pub box_covered: usize,
    /// One line for the plant engineer.
    pub verdict: String,
}

/// The answer for `source` and the platform's box.
pub fn answer(source: &CalibrationSource, platform_box: Option<[f64; 4]>) -> CoverageAnswer {
    let mut a = CoverageAnswer { map: None, platform_box, box_cells: 0, box_covered: 0, verdict: String::new() };
    a.verdict = match source {
        CalibrationSource::NotRecorded => "no coverage recorded: recalibrate with `tiltcam calibrate`".into(),
        CalibrationSource::BuiltIn => "no calibration: the built-in camera model (the demo's synthetic camera renders \
                                       with exactly this model, so no chessboard views exist)"
            .into(),
        CalibrationSource::Unreadable(e) => format!("the calibration file cannot be read again: {e}"),
        CalibrationSource::Recorded(m) => {
            a.map = Some(m.clone());
            let reached = m.counts.iter().filter(|&&n| n > 0).count();
            let whole = format!("{reached} of {} cells of the image", m.counts.len());
            match platform_box {
                Some(b) => {
                    (a.box_cells, a.box_covered) = m.covered_in(b);
                    let share = a.box_covered as f64 / a.box_cells.max(1) as f64;
                    let judged = if share >= 0.9 {
                        "the lens model is fitted where the platform is"
                    } else {
                        "the lens model is extrapolated over part of the platform: recalibrate with views there"
                    };
                    format!(
                        "the calibration's corners reached {} of {} cells under the platform's box ({:.0} %; {whole}): {judged}",
                        a.box_covered,
                        a.box_cells,
                        share * 100.0
                    )
                }
                None => format!("the calibration's corners reached {whole} (no platform box: no reference features)"),
            }
        }
    };
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_verdict_counts_the_cells_under_the_box() {
        // 160 x 120 (cells of 10 x 10 px); corners in the top-left 2 x 2 cells only.
        let corners: Vec<[f32; 2]> = vec![[1.0, 1.0], [11.0, 1.0], [1.0, 11.0], [11.0, 11.0]];
        let m = CornerMap::of(160, 120, [corners.as_slice()]);
        let a = answer(&CalibrationSource::Recorded(m), Some([0.0, 0.0, 40.0, 20.0]));
        assert_eq!((a.box_cells, a.box_covered), (8, 4));
        assert!(
            a.verdict.contains("4 of 8 cells under the platform's box (50 %") && a.verdict.contains("extrapolated")
        );
        let old = answer(&CalibrationSource::NotRecorded, Some([0.0, 0.0, 40.0, 20.0]));
        assert_eq!(
            (old.map.is_none(), old.verdict.as_str()),
            (true, "no coverage recorded: recalibrate with `tiltcam calibrate`")
        );
    }
}
