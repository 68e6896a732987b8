//! A hold on the synthetic cell's platform: while set, the render thread
//! renders the platform at the held tilt instead of the profile's (the fault
//! drill's `wrong_reference` stands the platform at +5° this way). It also
//! carries a mark the drill sets while the appliance measures against a
//! reference it taught on purpose away from the scene's level: frames
//! rendered meanwhile say so in their truth (`Truth::reference_moved`), so
//! that no report holds them against the scene's level.
//!
//! Set from one thread (the drill's); the render thread reads it per frame.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

#[derive(Debug, Default)]
pub struct TiltHold {
    held: AtomicBool,
    tilt_x_bits: AtomicU64,
    tilt_y_bits: AtomicU64,
    reference_moved: AtomicBool,
}

impl TiltHold {
    /// Hold the platform at (`tilt_x_deg`, `tilt_y_deg`), yaw 0, from the next frame rendered.
    pub fn hold(&self, tilt_x_deg: f64, tilt_y_deg: f64) {
        self.tilt_x_bits.store(tilt_x_deg.to_bits(), Ordering::Relaxed);
        self.tilt_y_bits.store(tilt_y_deg.to_bits(), Ordering::Relaxed);
        self.held.store(true, Ordering::Release);
    }

    /// Back to the profile.
    pub fn release(&self) {
        self.held.store(false, Ordering::Release);
    }

    /// The held tilt (x, y degrees), if any.
    pub fn held(&self) -> Option<(f64, f64)> {
        self.held.load(Ordering::Acquire).then(|| {
            (
                f64::from_bits(self.tilt_x_bits.load(Ordering::Relaxed)),
                f64::from_bits(self.tilt_y_bits.load(Ordering::Relaxed)),
            )
        })
    }

    /// Mark (or stop marking) the frames rendered from now as measured against a moved reference.
    pub fn mark_reference_moved(&self, moved: bool) {
        self.reference_moved.store(moved, Ordering::Release);
    }

    pub fn reference_moved(&self) -> bool {
        self.reference_moved.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hold_is_kept_until_released_and_the_mark_apart() {
        let h = TiltHold::default();
        assert_eq!((h.held(), h.reference_moved()), (None, false));
        h.hold(5.0, -1.5);
        h.mark_reference_moved(true);
        assert_eq!((h.held(), h.reference_moved()), (Some((5.0, -1.5)), true));
        h.release();
        assert_eq!((h.held(), h.reference_moved()), (None, true));
    }
}
