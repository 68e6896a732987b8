//! Frames for the classifier's cross-check, handed out of the stages
//! without ever making them wait: as the web page's live image
//! (`view_frames`), the capture stage copies a frame into a latest-value
//! slot (`rt::triple`), the pose stage that frame's measurement into
//! another (`rt::latest`), and the cross-check's thread takes both on its
//! own time, however late it is scheduled. At most one frame per
//! `interval_ns` is copied; while the cross-check is off an offer is one
//! atomic load.

use crate::messages::Measurement;
use crate::rt::latest::Latest;
use crate::rt::triple::TripleBuffer;
use crate::telemetry::view_frames::ViewImage;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

#[derive(Default)]
pub struct CheckFrames {
    /// Sized once for the camera (`enable`), before the stages start; unset: off.
    image: OnceLock<TripleBuffer<ViewImage>>,
    /// Least time between two offered frames (ns).
    interval_ns: AtomicU64,
    /// When the capture stage last offered a frame (its capture time), and its seq.
    last_offer_ns: AtomicU64,
    offered_seq: AtomicU64,
    /// The measurement of the frame offered last.
    measured: Latest<Measurement>,
}

impl CheckFrames {
    /// Turn the offers on for `width` × `height` frames, one per `interval_ns`
    /// at most (at pipeline start: the buffers are allocated here).
    pub fn enable(&self, width: u32, height: u32, interval_ns: u64) {
        let len = (width * height) as usize;
        self.interval_ns.store(interval_ns, Ordering::Relaxed);
        let _ = self.image.set(ViewImage::slot(len));
    }

    /// Capture stage, per frame: offer frame `seq` (captured at
    /// `t_capture_ns`), copied only when on and due. Never blocks or allocates.
    pub fn offer_image(&self, seq: u64, t_capture_ns: u64, width: u32, height: u32, pixels: &[u8]) {
        let Some(slot) = self.image.get() else { return };
        let last = self.last_offer_ns.load(Ordering::Relaxed);
        if last != 0 && t_capture_ns < last + self.interval_ns.load(Ordering::Relaxed) {
            return;
        }
        if ViewImage::offer(slot, seq, t_capture_ns, width, height, pixels) {
            self.last_offer_ns.store(t_capture_ns.max(1), Ordering::Relaxed);
            self.offered_seq.store(seq, Ordering::Release);
        }
    }

    /// Pose stage, per measurement: kept when it is the offered frame's. Never blocks or allocates.
    pub fn offer_measurement(&self, m: &Measurement) {
        if m.seq != 0 && self.offered_seq.load(Ordering::Acquire) == m.seq {
            self.measured.publish(*m);
        }
    }

    /// The cross-check's thread: the measurement of frame `seq`, once the pose stage published it.
    pub fn measurement_of(&self, seq: u64) -> Option<Measurement> {
        self.measured.newer_than(0).map(|(_, m)| m).filter(|m| m.seq == seq)
    }

    /// The cross-check's thread: the newest frame offered since the last call.
    pub fn take_image<R>(&self, f: impl FnOnce(&ViewImage) -> R) -> Option<R> {
        self.image.get()?.read_new(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_offered_only_when_on_and_at_most_every_interval() {
        let c = CheckFrames::default();
        let px = [7u8; 8];
        c.offer_image(1, 1_000, 4, 2, &px);
        assert!(c.take_image(|_| ()).is_none(), "off");
        c.enable(4, 2, 1_000_000);
        c.offer_image(2, 2_000, 4, 2, &px);
        c.offer_image(3, 3_000, 4, 2, &px); // too soon after 2
        assert_eq!(c.take_image(|i| (i.seq, i.pixels.len())), Some((2, 8)));
        assert!(c.take_image(|_| ()).is_none(), "taken once");
        c.offer_image(4, 2_000 + 1_000_000, 4, 2, &px);
        assert_eq!(c.take_image(|i| i.seq), Some(4));
        let m = |seq| Measurement { seq, tilt_x_deg: seq as f64, ..Default::default() };
        c.offer_measurement(&m(3));
        assert_eq!(c.measurement_of(4), None, "only the offered frame's measurement is kept");
        c.offer_measurement(&m(4));
        c.offer_measurement(&m(5));
        assert_eq!(c.measurement_of(4).map(|m| m.tilt_x_deg), Some(4.0));
        c.offer_image(5, 3_000_000, 4, 2, &[0u8; 16]);
        assert!(c.take_image(|_| ()).is_none(), "a frame larger than the slot is not copied");
    }
}
