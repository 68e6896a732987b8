//! Frames for the web page's live image, handed out of the stages without
//! ever making them wait: the capture stage offers a copy of a frame into
//! a latest-value slot (`rt::triple`), the pose stage the overlay of that
//! same frame (its pose and the points it was measured from), and the web
//! thread takes the newest of each, draws and encodes it on its own time.
//!
//! Idle unless watched: a stage's offer is one atomic load while nobody
//! watches (the web thread renews `watch` while a browser shows the image),
//! and at most one frame per `MIN_INTERVAL_NS` is copied while somebody does.

use crate::measure::track::{PointReason, Refusals};
use crate::messages::{Correspondence, MAX_CORRESPONDENCES};
use crate::rt::triple::TripleBuffer;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// At most 10 frames a second are offered: the page's MJPEG rate.
pub const MIN_INTERVAL_NS: u64 = 100_000_000;

/// How long one `watch` keeps the offers coming.
pub const WATCH_NS: u64 = 2_000_000_000;

/// Points an overlay carries (the fit's pairs, inliers first).
pub const OVERLAY_POINTS: usize = 256; // the capacity of `ViewOverlay::points`

/// One frame's gray pixels as the sensor delivered them.
#[derive(Debug, Default)]
pub struct ViewImage {
    pub seq: u64,
    pub t_capture_ns: u64,
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

impl ViewImage {
    /// A latest-value slot of images of `len` pixels, allocated here (at start).
    pub fn slot(len: usize) -> TripleBuffer<ViewImage> {
        TripleBuffer::new(|| ViewImage { pixels: Vec::with_capacity(len), ..Default::default() })
    }

    /// Copy frame `seq` into `slot`; false (nothing copied) when the slot
    /// was not sized for it: this never allocates, so a stage may call it.
    pub fn offer(
        slot: &TripleBuffer<ViewImage>,
        seq: u64,
        t_capture_ns: u64,
        width: u32,
        height: u32,
        pixels: &[u8],
    ) -> bool {
        let mut copied = false;
        slot.write(|img| {
            if img.pixels.capacity() < pixels.len() {
                return false;
            }
            img.pixels.clear();
            img.pixels.extend_from_slice(pixels);
            (img.seq, img.t_capture_ns, img.width, img.height) = (seq, t_capture_ns, width, height);
            copied = true;
            true
        });
        copied
    }
}

/// A point drawn on the live image: where it was (undistorted pixels) and
/// what became of it (kept or refused by the fit, or refused by the tracker, and why).
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct ViewPoint {
    pub u: f32,
    pub v: f32,
    pub reason: PointReason,
}

/// The tracks the track stage refused on one frame (tracked frames of the
/// tracks method), for drawing beside the fit's points.
#[derive(Debug, Default, Clone)]
pub struct ViewRefused {
    pub seq: u64,
    pub refusals: Refusals,
}

/// What the pose stage measured on one frame, for drawing over it.
#[derive(Debug, Default, Clone, Copy)]
pub struct OverlayHead {
    pub seq: u64,
    /// FRAME_KIND_*.
    pub kind: u8,
    pub valid: bool,
    /// `InvalidReason` code.
    pub invalid_reason: u16,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    /// Camera from platform: rotation (row-major) and translation; None
    /// when no pose was found.
    pub pose: Option<([f64; 9], [f64; 3])>,
}

/// A frame's overlay: the measurement and the points the fit was given.
#[derive(Debug, Default, Clone)]
pub struct ViewOverlay {
    pub head: OverlayHead,
    /// Inliers first, at most `OVERLAY_POINTS`.
    pub points: heapless::Vec<ViewPoint, 256>,
    /// Pairs the fit had (more than `points` holds when it had many).
    pub pairs: u32,
}

/// The slots between the stages and the web thread.
#[derive(Default)]
pub struct ViewFrames {
    /// Sized once for the camera (`size_for`), before the stages start.
    image: OnceLock<TripleBuffer<ViewImage>>,
    overlay: OnceLock<TripleBuffer<ViewOverlay>>,
    refused: OnceLock<TripleBuffer<ViewRefused>>,
    /// Monotonic ns until which frames are offered (0: never watched).
    watched_until_ns: AtomicU64,
    /// When the capture stage last offered a frame, and its seq.
    last_offer_ns: AtomicU64,
    offered_seq: AtomicU64,
}

impl ViewFrames {
    /// Allocate the buffers for `width` × `height` frames (at pipeline start).
    pub fn size_for(&self, width: u32, height: u32) {
        let len = (width * height) as usize;
        let _ = self.image.set(ViewImage::slot(len));
        let _ = self.overlay.set(TripleBuffer::new(ViewOverlay::default));
        let _ = self.refused.set(TripleBuffer::new(ViewRefused::default));
    }

    /// The web thread: keep the frames coming for `WATCH_NS` from `now_ns`.
    pub fn watch(&self, now_ns: u64) {
        self.watched_until_ns.fetch_max(now_ns + WATCH_NS, Ordering::Relaxed);
    }

    /// Capture stage, per frame: offer frame `seq` (captured at
    /// `t_capture_ns`), copied only when watched and due. Never blocks or allocates.
    pub fn offer_image(&self, seq: u64, t_capture_ns: u64, width: u32, height: u32, pixels: &[u8]) {
        if t_capture_ns > self.watched_until_ns.load(Ordering::Relaxed)
            || t_capture_ns < self.last_offer_ns.load(Ordering::Relaxed) + MIN_INTERVAL_NS
        {
            return;
        }
        let Some(slot) = self.image.get() else { return };
        if ViewImage::offer(slot, seq, t_capture_ns, width, height, pixels) {
            self.last_offer_ns.store(t_capture_ns, Ordering::Relaxed);
            self.offered_seq.store(seq, Ordering::Release);
        }
    }

    /// Pose stage: is the overlay of frame `seq` wanted (its image was offered)?
    pub fn wants_overlay(&self, seq: u64) -> bool {
        self.offered_seq.load(Ordering::Acquire) == seq
    }

    /// Pose stage: the overlay of the frame whose image was offered. The
    /// pairs and the fit's inlier mask go in inliers first, as many as fit.
    pub fn offer_overlay(&self, head: OverlayHead, pairs: &[Correspondence], inliers: &[bool]) {
        let Some(slot) = self.overlay.get() else { return };
        slot.write(|o| {
            o.head = head;
            o.pairs = pairs.len().min(MAX_CORRESPONDENCES) as u32;
            o.points.clear();
            for want_inlier in [true, false] {
                for (p, &inl) in pairs.iter().zip(inliers.iter().chain(std::iter::repeat(&false))) {
                    let reason = if inl { PointReason::Kept } else { PointReason::FitOutlier };
                    if inl == want_inlier && o.points.push(ViewPoint { u: p.u, v: p.v, reason }).is_err() {
                        return true;
                    }
                }
            }
            true
        });
    }

    /// Track stage: the tracks it refused on frame `seq` (whose image was
    /// offered: `wants_overlay`). A copy into the slot; never blocks or allocates.
    pub fn offer_refused(&self, seq: u64, refusals: &Refusals) {
        let Some(slot) = self.refused.get() else { return };
        slot.write(|r| {
            r.seq = seq;
            r.refusals.clone_from(refusals);
            true
        });
    }

    /// The web thread: the newest refusals offered since the last call.
    pub fn take_refused(&self) -> Option<ViewRefused> {
        self.refused.get()?.read_new(|r| r.clone())
    }

    /// The web thread: the newest frame offered since the last call.
    pub fn take_image<R>(&self, f: impl FnOnce(&ViewImage) -> R) -> Option<R> {
        self.image.get()?.read_new(f)
    }

    /// The web thread: the newest overlay offered since the last call.
    pub fn take_overlay(&self) -> Option<ViewOverlay> {
        self.overlay.get()?.read_new(|o| o.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_offered_only_while_watched_and_at_most_every_interval() {
        let v = ViewFrames::default();
        v.size_for(4, 2);
        let px = [7u8; 8];
        v.offer_image(1, 1_000, 4, 2, &px);
        assert!(v.take_image(|_| ()).is_none(), "nobody watches");
        v.watch(1_000);
        v.offer_image(2, 2_000 + MIN_INTERVAL_NS, 4, 2, &px);
        v.offer_image(3, 3_000 + MIN_INTERVAL_NS, 4, 2, &px); // too soon after 2
        assert_eq!(v.take_image(|i| (i.seq, i.pixels.len())), Some((2, 8)));
        assert!(v.wants_overlay(2) && !v.wants_overlay(3));
        let pairs = [Correspondence { u: 1.0, ..Default::default() }, Correspondence { u: 2.0, ..Default::default() }];
        v.offer_overlay(OverlayHead { seq: 2, ..Default::default() }, &pairs, &[false, true]);
        let o = v.take_overlay().unwrap();
        assert_eq!((o.head.seq, o.pairs), (2, 2));
        assert_eq!(o.points[0], ViewPoint { u: 2.0, v: 0.0, reason: PointReason::Kept }, "inliers first");
        assert_eq!(o.points[1].reason, PointReason::FitOutlier);
        let mut refused = Refusals::default();
        refused.push([3.0, 4.0], PointReason::ForwardBackward);
        v.offer_refused(2, &refused);
        let r = v.take_refused().unwrap();
        assert_eq!((r.seq, r.refusals.counts[PointReason::ForwardBackward as usize]), (2, 1));
        v.offer_image(9, 1_000 + WATCH_NS + 1, 4, 2, &px);
        assert!(v.take_image(|_| ()).is_none(), "the watch ran out");
    }
}
