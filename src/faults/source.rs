//! The camera wrapper of a fault campaign: passes frames through untouched
//! until the switch names a camera fault, then behaves like a camera with that
//! fault. Spoilt frames carry `expect_invalid` in their truth, so a valid
//! measurement of one counts as valid-but-wrong in every report.

use super::{FaultKind, FaultSwitch};
use crate::rt::clock::monotonic_ns;
use crate::source::{FrameMeta, FrameSource, SourceError};
use std::sync::Arc;
use std::time::Duration;

/// How old a frame of `stale_frames` is on arrival: far beyond any stage's
/// stale budget (`[budgets] stale_after_us`, 200 ms by default).
pub const STALE_BY: Duration = Duration::from_secs(1);

pub struct FaultySource {
    inner: Box<dyn FrameSource>,
    switch: Arc<FaultSwitch>,
}

impl FaultySource {
    pub fn new(inner: Box<dyn FrameSource>, switch: Arc<FaultSwitch>) -> Self {
        FaultySource { inner, switch }
    }
}

impl FrameSource for FaultySource {
    fn width(&self) -> u32 {
        self.inner.width()
    }
    fn height(&self) -> u32 {
        self.inner.height()
    }
    fn period_ns(&self) -> u64 {
        self.inner.period_ns()
    }
    fn describe(&self) -> String {
        format!("{} (with fault injection)", self.inner.describe())
    }
    fn tilt_hold(&self) -> Option<Arc<crate::source::synthetic::TiltHold>> {
        self.inner.tilt_hold()
    }

    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, SourceError> {
        match self.switch.camera() {
            Some(FaultKind::CameraStall) => {
                // A stalled driver: the wait for the next buffer times out.
                self.switch.note_onset(monotonic_ns());
                let wait =
                    Duration::from_nanos(self.inner.period_ns().max(1_000_000) * 3).min(Duration::from_millis(100));
                std::thread::sleep(wait);
                return Err(SourceError::Timeout(wait.as_millis() as u64));
            }
            Some(FaultKind::CameraVanish) => {
                self.switch.note_onset(monotonic_ns());
                return Err(SourceError::Disconnected("fault injection: the camera was unplugged".into()));
            }
            _ => {}
        }
        let mut meta = self.inner.next_frame(out)?;
        // Read again: the frame was due after the wait inside the source.
        match self.switch.camera() {
            Some(FaultKind::CorruptFrames) => {
                self.switch.note_onset(meta.t_capture_ns);
                Err(SourceError::Corrupt(format!(
                    "fault injection: a buffer of {} bytes, expected {}",
                    out.len() / 2,
                    out.len()
                )))
            }
            Some(FaultKind::StaleFrames) => {
                self.switch.note_onset(meta.t_capture_ns);
                meta.t_capture_ns = meta.t_capture_ns.saturating_sub(STALE_BY.as_nanos() as u64);
                meta.truth.expect_invalid = 1;
                Ok(meta)
            }
            Some(k @ (FaultKind::BlackFrames | FaultKind::SaturatedFrames)) => {
                self.switch.note_onset(meta.t_capture_ns);
                out.fill(if k == FaultKind::BlackFrames { 0 } else { 255 });
                meta.truth.expect_invalid = 1;
                Ok(meta)
            }
            _ => Ok(meta),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A source of flat gray frames, one per call, 10 ms apart.
    struct Gray(u64);
    impl FrameSource for Gray {
        fn width(&self) -> u32 {
            4
        }
        fn height(&self) -> u32 {
            2
        }
        fn period_ns(&self) -> u64 {
            10_000_000
        }
        fn describe(&self) -> String {
            "gray".into()
        }
        fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, SourceError> {
            self.0 += 1;
            out.fill(128);
            Ok(FrameMeta { source_seq: self.0, t_capture_ns: monotonic_ns(), ..Default::default() })
        }
    }

    #[test]
    fn each_camera_fault_behaves_like_the_camera_would() {
        let switch = Arc::new(FaultSwitch::default());
        let mut s = FaultySource::new(Box::new(Gray(0)), switch.clone());
        let mut px = [0u8; 8];
        assert!(s.next_frame(&mut px).is_ok());
        assert_eq!(px, [128; 8]);
        switch.set_camera(Some(FaultKind::BlackFrames));
        let m = s.next_frame(&mut px).unwrap();
        assert_eq!((px, m.truth.expect_invalid), ([0; 8], 1));
        assert!(switch.onset_ns().is_some());
        switch.set_camera(Some(FaultKind::SaturatedFrames));
        s.next_frame(&mut px).unwrap();
        assert_eq!(px, [255; 8]);
        switch.set_camera(Some(FaultKind::StaleFrames));
        let before = monotonic_ns();
        let m = s.next_frame(&mut px).unwrap();
        assert!(m.t_capture_ns + STALE_BY.as_nanos() as u64 <= before + 1_000_000 && m.truth.expect_invalid == 1);
        switch.set_camera(Some(FaultKind::CorruptFrames));
        assert!(matches!(s.next_frame(&mut px), Err(SourceError::Corrupt(_))));
        switch.set_camera(Some(FaultKind::CameraVanish));
        assert!(matches!(s.next_frame(&mut px), Err(SourceError::Disconnected(_))));
        switch.set_camera(Some(FaultKind::CameraStall));
        assert!(matches!(s.next_frame(&mut px), Err(SourceError::Timeout(_))));
        switch.set_camera(None);
        let m = s.next_frame(&mut px).unwrap();
        assert_eq!((px, m.truth.expect_invalid), ([128; 8], 0));
    }
}
