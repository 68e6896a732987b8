//! The camera: its model, its calibration files and (commissioning) its calibration.
pub mod calibration;
pub mod chessboard;
pub mod corner_map;
pub mod file_storage;
pub mod files;
pub mod live;
pub mod model;
pub mod ros_camera_info;

pub use model::{CameraModel, Intrinsics};
