//! The camera: its model, its calibration files and (commissioning) its calibration.
pub mod files;
pub mod model;

pub use model::{CameraModel, Intrinsics};
