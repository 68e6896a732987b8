//! What the measurement library refuses or fails on: one error type for the
//! part, each variant naming the config key, the file or the input at fault
//! and what to do. OpenCV's own errors stay typed underneath.

use crate::camera::chessboard::BoardSize;
use std::path::PathBuf;

/// The measurement library's result.
pub type Result<T, E = MeasureError> = std::result::Result<T, E>;

/// Why the measurement library refused an input or failed.
#[derive(Debug, thiserror::Error)]
pub enum MeasureError {
    /// An OpenCV call failed (its message names the function).
    #[error(transparent)]
    OpenCv(#[from] opencv::Error),
    /// OpenCV would not run on the calling thread only.
    #[error(transparent)]
    Pool(#[from] crate::rt::opencv::PoolError),
    /// An OpenCV call failed while the library was `doing` something.
    #[error("{doing}")]
    OpenCvWhile {
        doing: &'static str,
        #[source]
        source: opencv::Error,
    },
    /// A config section refused by its own check: `problem` names the key
    /// and the range it must be in.
    #[error("{problem}")]
    Config { section: &'static str, problem: String },
    /// The camera a part is built for is not the one the reference was taught with.
    #[error("{part}: the camera is {}x{} but the reference image {}x{}: teach the reference again with this camera", camera[0], camera[1], reference[0], reference[1])]
    CameraMismatch { part: &'static str, camera: [u32; 2], reference: [u32; 2] },
    /// The reference was taught with other intrinsics than the camera's.
    #[error("{part}: the reference was taught with other intrinsics than the camera's: teach the reference again with this camera.yaml")]
    IntrinsicsMismatch { part: &'static str },
    /// The reference keyframe has no image for a part that works on pixels.
    #[error("the reference keyframe carries no image to {purpose}: build it again with `tiltcam reference`")]
    NoReferenceImage { purpose: &'static str },
    /// The reference plane's homography is singular.
    #[error("the reference plane is seen edge-on")]
    PlaneEdgeOn,
    /// No pixel of the reference image is on the platform (its extent in reference.yaml).
    #[error("{part}: no pixel of the reference image lies on the platform: check platform_extent in reference.yaml")]
    NoPlatformPixel { part: &'static str },
    /// No pixel of the platform far enough from its edges for a window.
    #[error("{part}: no part of the reference image is on the platform far enough from its edges: check platform_extent in reference.yaml")]
    NoPlatformInterior { part: &'static str },
    /// Too few usable points on the reference platform for a part.
    #[error("{part}: only {found} {what} on the reference platform (need {need}): {hint}")]
    TooFewPoints { part: &'static str, what: &'static str, found: usize, need: usize, hint: &'static str },
    /// The reference image has too few ORB features on the platform.
    #[error("the reference image has only {found} features on the platform (need {need}): check the platform extent in reference.yaml, the lighting and the focus")]
    TooFewReferenceFeatures { found: usize, need: usize },
    /// A config key's value does not fit the image (`key` says which to lower).
    #[error("{problem}")]
    DoesNotFit { key: &'static str, problem: String },
    /// An image or buffer of another size than the part was built for.
    #[error("{part}: {what} has {got} bytes, expected {expected}")]
    WrongSize { part: &'static str, what: &'static str, got: usize, expected: usize },
    /// More points than a per-point buffer holds.
    #[error("{n} points do not fit a buffer of {capacity}")]
    TooManyPoints { n: usize, capacity: usize },
    /// A Mat that is not the 8-bit view of the size asked for.
    #[error("a {width}x{height} 8-bit view expected")]
    NotAView { width: usize, height: usize },
    /// A call out of order or buffers that do not belong together: a bug in the caller.
    #[error("{part}: {problem}")]
    Misuse { part: &'static str, problem: &'static str },
    /// OpenCV reallocated an output that must be written in place.
    #[error("track: LK reallocated its {output} output instead of writing in place")]
    Reallocated { output: &'static str },
    /// The sensor noise handed to the texture bound.
    #[error("the sensor noise must be > 0 (found {sigma})")]
    BadNoise { sigma: f64 },
    /// The reference's texture does not constrain the tilt.
    #[error("the reference's texture does not determine the tilt: no texture on the platform")]
    NoTexture,
    /// A part could not be built for the texture bound.
    #[error("{what}")]
    Building {
        what: &'static str,
        #[source]
        source: Box<MeasureError>,
    },
    /// This OpenCV lays out std::vector<cv::KeyPoint> otherwise than the ORB stage reads.
    #[error("this OpenCV build lays out std::vector<cv::KeyPoint> differently from what the ORB stage reads in place (got {got}); it was written for OpenCV 4 with libstdc++ (Debian's libopencv-dev)")]
    KeypointLayout { got: String },
    /// The epipolar baseline's fit.
    #[error(transparent)]
    Epipolar(#[from] crate::geometry::epipolar::EpipolarError),
    /// A dataset file (reference image) could not be read.
    #[error(transparent)]
    File(#[from] crate::dataset::FileError),
    /// The reference image of a dataset: `path` names it.
    #[error("{}: the reference image", path.display())]
    DatasetReference {
        path: PathBuf,
        #[source]
        source: Box<MeasureError>,
    },
    /// Teaching: the commissioning image is blank.
    #[error("{}: the image is blank (mean {mean:.0}, contrast σ {sd:.1} gray levels): lens cap, lights, exposure or the wrong camera?", image.display())]
    BlankImage { image: PathBuf, mean: f64, sd: f64 },
    /// Teaching: `--square` must be positive.
    #[error("--square {square_mm}: the side of a square in millimetres must be > 0")]
    BadSquare { square_mm: f64 },
    /// Teaching: the board was not found in `image`.
    #[error("{}: no {size} board found — --board counts the INNER corners (10x7 squares = 9x6); the whole board must be in view, flat on the platform, sharp and evenly lit", image.display())]
    NoBoard { image: PathBuf, size: BoardSize },
    /// Teaching: `--plane-tvec` puts the platform behind the camera.
    #[error("--plane-tvec: the platform must be in front of the camera (tz > 0), found tz = {tz}")]
    PlaneBehind { tz: f64 },
    /// Teaching: ORB found no corner at all in `image`.
    #[error("{}: ORB found no corners at all — 0 features on the platform (need {need}): the surface is too plain, dark or out of focus", image.display())]
    NoCorners { image: PathBuf, need: usize },
    /// Teaching: the board covers too much of the platform's texture.
    #[error("{}: without the board's own features only {found} remain on the platform (need {need}): the board hides the texture — photograph the platform again without the board and pass the board photo as --board-image", image.display())]
    BoardHidesTexture { image: PathBuf, found: usize, need: usize },
    /// Teaching: the board's corners or pose.
    #[error(transparent)]
    Board(#[from] crate::camera::chessboard::BoardError),
}

impl MeasureError {
    /// A config section's `check()` refusal.
    pub(crate) fn config(section: &'static str) -> impl FnOnce(String) -> MeasureError {
        move |problem| MeasureError::Config { section, problem }
    }

    /// Ok when `what` of `part` (an image, a buffer) has the `expected`
    /// length, else the error that names both.
    pub(crate) fn check_len(part: &'static str, what: &'static str, got: usize, expected: usize) -> Result<()> {
        match got == expected {
            true => Ok(()),
            false => Err(MeasureError::WrongSize { part, what, got, expected }),
        }
    }

    /// Adds what the library was doing to an OpenCV error.
    pub(crate) fn opencv_while(doing: &'static str) -> impl FnOnce(opencv::Error) -> MeasureError {
        move |source| MeasureError::OpenCvWhile { doing, source }
    }
}

/// `ensure!(condition, error)`: return `Err(error)` unless `condition` holds
/// (the error is built only then).
macro_rules! ensure {
    ($cond:expr, $err:expr $(,)?) => {
        // A match, not `if !cond`: the conditions compare floats, where
        // a negated comparison would hide that NaN fails them.
        match $cond {
            true => {}
            false => return Err($err),
        }
    };
}
pub(crate) use ensure;
