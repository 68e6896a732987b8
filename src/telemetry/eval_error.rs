//! `EvalError`: why `tiltcam eval` or `eval-table` could not measure a set,
//! with the file, option or part at fault.

use crate::camera::files::FileError;
use crate::dataset::synth::SynthError;
use crate::measure::MeasureError;
use crate::rt::opencv::PoolError;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Pool(#[from] PoolError),
    /// The dataset's camera.yaml, reference.yaml, truth.csv or an image.
    #[error(transparent)]
    Dataset(Box<FileError>),
    #[error(transparent)]
    Measure(Box<MeasureError>),
    /// `--reference FILE`: unreadable, or made with another camera.
    #[error("--reference: {what}")]
    Reference {
        what: String,
        #[source]
        source: Box<FileError>,
    },
    #[error("the reference image is clipped everywhere: no noise to measure")]
    NoNoise,
    #[error("--per-image {}: cannot write", path.display())]
    PerImage {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// eval-table's options.
    #[error("eval-table: {problem}")]
    Table { problem: &'static str },
    #[error("eval-table: rendering the {kind} set into {}", dir.display())]
    Render {
        kind: String,
        dir: PathBuf,
        #[source]
        source: Box<SynthError>,
    },
}

// Boxed: a report's Result stays small on the happy path.
impl From<FileError> for EvalError {
    fn from(e: FileError) -> Self {
        EvalError::Dataset(Box::new(e))
    }
}

impl From<MeasureError> for EvalError {
    fn from(e: MeasureError) -> Self {
        EvalError::Measure(Box::new(e))
    }
}
