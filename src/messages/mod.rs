//! What travels between the parts of the appliance: frame headers, features,
//! 2D–3D pairs, measurements, alarms and the stage names. A leaf: it imports
//! nothing else of the crate, and every layer may import it.
//!
//! Everything sent through shared memory (iceoryx2) is plain `#[repr(C)]`
//! data of fixed capacity, `Zeroable`, so a stage can loan a zeroed sample,
//! fill it in place and send it.

pub mod alarm;
pub mod frame;
pub mod measurement;
pub mod pairs;
pub mod stage;

pub use alarm::AlarmCode;
pub use frame::{DropReason, FrameHeader, Stamps, FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};
pub use measurement::{InvalidReason, Measurement, Truth};
pub use pairs::{Correspondence, Features, Keypoint, MatchSet, Seed, MAX_CORRESPONDENCES, MAX_FEATURES};
pub use stage::{StageId, STAGE_COUNT};
