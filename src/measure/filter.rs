//! The optional temporal filter (`[pose] filter_window_s`, 0 = off): the
//! platform moves slowly and MEMS inclinometers average too, so the pose
//! stage can publish the mean tilt of the valid measurements of the last
//! `window` seconds (by capture time) instead of the frame's own.
//!
//! Its cost is latency: a moving average over W seconds lags a ramp by W/2
//! and takes W to settle after a step, so it is off by default and must be
//! off for step-response tests. An invalid frame, or a new reference epoch,
//! empties the window: a filtered value never mixes a gap or two levels.
//! σ is divided by √n (the frames' errors are mostly their own sensor noise).

use crate::messages::Measurement;
use heapless::Deque;

/// Most measurements the window holds (4 s at 60 fps); a longer window is cut to this many.
pub const MAX_WINDOW_FRAMES: usize = 256;

#[derive(Debug, Clone, Copy)]
struct Entry {
    t_ns: u64,
    x: f64,
    y: f64,
}

pub struct TemporalFilter {
    window_ns: u64,
    entries: Deque<Entry, MAX_WINDOW_FRAMES>,
    epoch: u32,
}

impl TemporalFilter {
    /// `window_s` ≤ 0: off (measurements pass unchanged).
    pub fn new(window_s: f64) -> Self {
        TemporalFilter { window_ns: (window_s.max(0.0) * 1e9) as u64, entries: Deque::new(), epoch: 0 }
    }

    pub fn enabled(&self) -> bool {
        self.window_ns > 0
    }

    /// Filter `m` in place (allocation-free): a valid measurement becomes
    /// the mean over the window ending at it.
    pub fn apply(&mut self, m: &mut Measurement) {
        if !self.enabled() {
            return;
        }
        if !m.is_valid() || m.ref_epoch != self.epoch {
            self.entries.clear();
            self.epoch = m.ref_epoch;
            if !m.is_valid() {
                return;
            }
        }
        if self.entries.is_full() {
            self.entries.pop_front();
        }
        let _ = self.entries.push_back(Entry { t_ns: m.t_capture_ns, x: m.tilt_x_deg, y: m.tilt_y_deg });
        while self.entries.front().is_some_and(|e| m.t_capture_ns.saturating_sub(e.t_ns) >= self.window_ns) {
            self.entries.pop_front();
        }
        let n = self.entries.len() as f64;
        let (sx, sy) = self.entries.iter().fold((0.0, 0.0), |(a, b), e| (a + e.x, b + e.y));
        m.tilt_x_deg = sx / n;
        m.tilt_y_deg = sy / n;
        m.sigma_x_deg /= n.sqrt();
        m.sigma_y_deg /= n.sqrt();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meas(t_ms: u64, x: f64, valid: bool) -> Measurement {
        Measurement {
            t_capture_ns: t_ms * 1_000_000,
            tilt_x_deg: x,
            tilt_y_deg: -x,
            sigma_x_deg: 0.01,
            sigma_y_deg: 0.01,
            valid: valid as u8,
            ref_epoch: 1,
            ..Default::default()
        }
    }

    #[test]
    fn the_mean_of_the_window_and_a_gap_restarts_it() {
        let mut f = TemporalFilter::new(0.1);
        let mut out = vec![];
        for (i, x) in [1.0, 2.0, 3.0, 4.0].into_iter().enumerate() {
            let mut m = meas(i as u64 * 40, x, true);
            f.apply(&mut m);
            out.push(m.tilt_x_deg);
        }
        // 100 ms window, 40 ms apart: at most three in it.
        assert_eq!(out, [1.0, 1.5, 2.0, 3.0]);
        let mut bad = meas(160, 9.0, false);
        f.apply(&mut bad);
        assert_eq!(bad.tilt_x_deg, 9.0, "an invalid measurement passes as it is");
        let mut m = meas(200, 5.0, true);
        f.apply(&mut m);
        assert_eq!(
            (m.tilt_x_deg, m.tilt_y_deg, m.sigma_x_deg),
            (5.0, -5.0, 0.01),
            "the window restarted after the gap"
        );
        let mut off = meas(0, 7.0, true);
        TemporalFilter::new(0.0).apply(&mut off);
        assert_eq!(off.tilt_x_deg, 7.0);
    }
}
