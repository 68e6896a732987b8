//! The level reference taught from a commissioning image (`tiltcam
//! reference`): the platform plane's pose from a chessboard lying on the
//! level platform or as given, the reference keyframe built from the image
//! through that pose, and the board's own features left out of it.

use super::orb::OrbConfig;
use super::reference::build_reference;
use crate::camera::chessboard::{find_corners, Board, BoardSize, GrayImage};
use crate::camera::CameraModel;
use crate::measure::error::{MeasureError, Result};
use crate::reference::teach::{drop_board_features, plane_from_board, plane_pose};
use crate::reference::{PlanePose, ReferenceKeyframe, MIN_REFERENCE_FEATURES};
use std::path::Path;

/// How the level platform's plane is known.
#[derive(Debug, Clone, Copy)]
pub enum PlaneFrom<'a> {
    /// A chessboard lying flat on the level platform: its inner corners and
    /// the side of a square (mm). It is found in the image taught from, or
    /// in `image` (photographed separately before it was taken away: then
    /// the taught image has no board features to leave out).
    Board { size: BoardSize, square_mm: f64, image: Option<(&'a [u8], &'a Path)> },
    /// A known pose, platform → camera: Rodrigues vector (rad) and translation (m).
    Pose { rvec: [f64; 3], tvec: [f64; 3] },
}

/// What a reference is taught from.
#[derive(Debug, Clone, Copy)]
pub struct TeachInput<'a> {
    /// The level platform as the camera delivers it (distorted).
    pub image: &'a [u8],
    /// Where `image` came from (errors name it).
    pub image_path: &'a Path,
    pub plane: PlaneFrom<'a>,
    /// The point the platform tilts about (m, platform frame).
    pub pivot: [f64; 3],
    /// Where the platform is on its plane: xmin, xmax, ymin, ymax (m, platform frame).
    pub extent: Option<[f64; 4]>,
}

/// The taught reference.
pub struct Taught {
    pub plane: PlanePose,
    pub keyframe: ReferenceKeyframe,
    pub board_features_dropped: usize,
    pub board_rms_px: Option<f64>,
}

/// Build the reference keyframe of a level platform image, from a board or a given pose.
pub fn teach(cam: &CameraModel, input: &TeachInput, orb: &OrbConfig) -> Result<Taught> {
    let image = input.image;
    // A covered lens, lights off or a wrong exposure: say so before anything else.
    let n = image.len().max(1) as f64;
    let mean = image.iter().map(|&v| v as f64).sum::<f64>() / n;
    let sd = (image.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
    if sd < 2.0 {
        return Err(MeasureError::BlankImage { image: input.image_path.to_path_buf(), mean, sd });
    }
    let (plane, board) = match input.plane {
        PlaneFrom::Board { size, square_mm, image: board_image } => {
            if !(square_mm.is_finite() && square_mm > 0.0) {
                return Err(MeasureError::BadSquare { square_mm });
            }
            let board = Board::new(size, square_mm / 1000.0);
            let (src, which) = board_image.unwrap_or((image, input.image_path));
            let g = GrayImage { width: cam.width, height: cam.height, pixels: src.to_vec() };
            let corners = find_corners(&g, size, false)?
                .ok_or_else(|| MeasureError::NoBoard { image: which.to_path_buf(), size })?;
            let bp = plane_from_board(cam, &board, &corners)?;
            let in_image = board_image.is_none();
            (plane_pose(&bp, input.pivot, input.extent), Some((board, bp, in_image)))
        }
        PlaneFrom::Pose { rvec, tvec } => {
            if tvec[2] <= 0.0 {
                return Err(MeasureError::PlaneBehind { tz: tvec[2] });
            }
            (PlanePose::from_rvec_tvec(rvec, tvec, input.pivot, input.extent), None)
        }
    };
    let mut kf = build_reference(cam, image, plane, orb).map_err(|e| {
        // OrbExtractor::extract fails inside OpenCV (an empty descriptor Mat)
        // when the image has no corner at all: say what that means.
        if chain_mentions(&e, "Mat is not continuous") {
            MeasureError::NoCorners { image: input.image_path.to_path_buf(), need: MIN_REFERENCE_FEATURES }
        } else {
            e
        }
    })?;
    let mut dropped = 0;
    if let Some((board, bp, true)) = &board {
        dropped = drop_board_features(&mut kf, board, bp);
        if kf.len() < MIN_REFERENCE_FEATURES {
            return Err(MeasureError::BoardHidesTexture {
                image: input.image_path.to_path_buf(),
                found: kf.len(),
                need: MIN_REFERENCE_FEATURES,
            });
        }
    }
    Ok(Taught { plane, keyframe: kf, board_features_dropped: dropped, board_rms_px: board.map(|(_, bp, _)| bp.rms_px) })
}

/// Whether `e` or one of its sources says `text`.
fn chain_mentions(e: &(dyn std::error::Error + 'static), text: &str) -> bool {
    std::iter::successors(Some(e), |e| e.source()).any(|e| e.to_string().contains(text))
}
