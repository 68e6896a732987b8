//! The camera: its model, its calibration files and (commissioning) its calibration.
pub mod calibration;
pub mod chessboard;
pub mod files;
pub mod live;
pub mod model;

pub use model::{CameraModel, Intrinsics};
