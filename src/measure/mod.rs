//! The measurement as a library: undistortion, ORB features and their
//! matching against the reference, the sub-pixel refinement of a keyframe,
//! tracking between keyframes, and the pose solver. It knows no threads and
//! no channels: the stage loops (crate::stages) and the offline evaluation
//! (`Chain`) call the same code.

pub mod baseline;
pub mod bound;
pub mod chain;
pub mod classify;
pub mod direct;
pub mod error;
pub mod filter;
pub mod keyframe;
pub mod lk;
pub mod lk_frame;
pub mod matcher;
pub mod noise;
pub mod orb;
pub mod policy;
pub mod pose;
pub mod prior;
pub mod reference;
pub mod refine;
pub mod teach;
pub mod texture_bound;
pub mod track;
pub mod undistort;

pub use error::MeasureError;
