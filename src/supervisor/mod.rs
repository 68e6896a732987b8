//! The supervisor's parts: frame accounting, stage heartbeats.
pub mod accounting;

pub use accounting::{Accounting, FrameCounts};
