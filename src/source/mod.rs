//! Frame sources: a V4L2 camera, a replayed dataset, or the synthetic
//! renderer, all behind one trait so the capture stage does not care which.

pub mod synthetic;
pub mod v4l2;

use crate::messages::Truth;

/// What a source says about a frame besides its pixels.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameMeta {
    /// The source's own sequence number (driver sequence for V4L2).
    pub source_seq: u64,
    /// CLOCK_MONOTONIC nanoseconds at which the frame was exposed / delivered
    /// (the driver's timestamp for V4L2).
    pub t_capture_ns: u64,
    /// Ground truth when the source knows it (synthetic, replay with truth.csv).
    pub truth: Truth,
}

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// No frame arrived within the source's timeout; the source may recover.
    #[error("no frame within {0} ms")]
    Timeout(u64),
    /// The device or directory is gone; the message names it.
    #[error("source disconnected: {0}")]
    Disconnected(String),
    /// A frame arrived but cannot be used (wrong size, truncated buffer, ...).
    #[error("corrupt frame: {0}")]
    Corrupt(String),
    /// A finite source (replay without loop) has no more frames.
    #[error("end of stream")]
    EndOfStream,
    #[error("{0}")]
    Other(String),
}

/// A camera or anything that behaves like one.
///
/// `next_frame` blocks until the next frame is due, writes its 8-bit gray
/// pixels (row-major, `width*height` bytes, still lens-distorted as the sensor
/// delivers them) into `out`, and returns its metadata. Implementations do
/// no allocation per frame.
pub trait FrameSource: Send {
    fn width(&self) -> u32;
    fn height(&self) -> u32;
    /// Nominal frame period in nanoseconds.
    fn period_ns(&self) -> u64;
    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, SourceError>;
    /// A short human name ("synthetic", "replay DIR", "v4l2 /dev/video0").
    fn describe(&self) -> String;
    /// The synthetic cell's platform hold (None: a camera or a recording,
    /// whose platform nobody here can move).
    fn tilt_hold(&self) -> Option<std::sync::Arc<synthetic::TiltHold>> {
        None
    }
}
