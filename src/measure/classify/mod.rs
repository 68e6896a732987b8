//! The study's second method: tilt by classification (issue 18).
//!
//! An image becomes SIFT keypoints ([`features`]), each keypoint a visual
//! word of a K-means vocabulary ([`vocabulary`]), the words a histogram
//! ([`histogram`]: the study's pure bag of words, or one histogram per cell
//! of a grid over the platform's box, or a spatial pyramid of such grids),
//! and the histogram a class through a model: the study's MLP
//! ([`mlp_train`] trains it with candle, [`mlp`] runs the saved weights
//! without allocating) or one of its six baselines ([`baselines`]).
//! [`folds`] holds the stratified k-fold split and the scores,
//! [`crossval`] runs every model on the same folds, [`model_file`] writes
//! and reads a trained model's directory, [`classifier`] classifies a
//! frame with preallocated buffers, and [`feature_cache`] keeps a dataset's
//! SIFT output between commands.
//!
//! [`cross_check`] holds the rule by which the appliance's cross-check
//! compares a classified frame with its geometric measurement.
//!
//! No threads here: the caller decides where this runs (the command line,
//! or the appliance's low-priority cross-check thread, `pipeline::cross_check`).

pub mod baselines;
pub mod classifier;
pub mod cross_check;
pub mod crossval;
pub mod feature_cache;
pub mod features;
pub mod folds;
pub mod histogram;
pub mod mlp;
pub mod mlp_train;
pub mod model_file;
pub mod vocabulary;

use std::path::PathBuf;

/// What can go wrong in the classifier library.
#[derive(Debug, thiserror::Error)]
pub enum ClassifyError {
    #[error("OpenCV {what}: {source}")]
    OpenCv {
        what: &'static str,
        #[source]
        source: opencv::Error,
    },
    #[error("candle (MLP training): {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

impl ClassifyError {
    pub(crate) fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        ClassifyError::File { path: path.into(), message: message.into() }
    }
}

/// `.map_err(cv("what"))` on an OpenCV call.
pub(crate) fn cv(what: &'static str) -> impl FnOnce(opencv::Error) -> ClassifyError {
    move |source| ClassifyError::OpenCv { what, source }
}

pub type Result<T, E = ClassifyError> = std::result::Result<T, E>;

/// Something that shows how far a long step is (the command line draws
/// progress bars; tests pass [`NoProgress`]).
pub trait Progress {
    /// A step of `total` units begins.
    fn start(&mut self, label: &str, total: u64);
    /// `n` more units of the current step are done.
    fn advance(&mut self, n: u64);
    /// The current step is over.
    fn finish(&mut self);
}

/// Shows nothing.
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&mut self, _: &str, _: u64) {}
    fn advance(&mut self, _: u64) {}
    fn finish(&mut self) {}
}

/// The tilt a class name stands for: `0`, `x+K` (K degrees about x), `y+K`
/// (about y), also `x-K`, `y-K`, and decimals (`x+2.5`). None for other names.
pub fn class_tilt(name: &str) -> Option<(f64, f64)> {
    let name = name.trim();
    if name == "0" {
        return Some((0.0, 0.0));
    }
    let (axis, rest) = name.split_at_checked(1)?;
    let v: f64 = rest.parse().ok()?;
    if !rest.starts_with(['+', '-']) || !v.is_finite() {
        return None;
    }
    match axis {
        "x" => Some((v, 0.0)),
        "y" => Some((0.0, v)),
        _ => None,
    }
}

/// The class whose tilt (`class_tilt`) is nearest to (tilt_x, tilt_y), by
/// Euclidean distance in degrees; None when no class name is a tilt.
pub fn nearest_class(classes: &[String], tilt_x_deg: f64, tilt_y_deg: f64) -> Option<usize> {
    classes
        .iter()
        .enumerate()
        .filter_map(|(i, c)| class_tilt(c).map(|(x, y)| (i, (x - tilt_x_deg).powi(2) + (y - tilt_y_deg).powi(2))))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests;
