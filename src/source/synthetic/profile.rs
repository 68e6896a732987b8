//! Scripted tilt motion: a sequence of segments (steps, holds, ramps, slow
//! sines, vibration), each starting where the previous one ended, plus
//! additive overlays (e.g. a vibration over a time window). `at(t)` is pure:
//! the same time always gives the same tilt.

use crate::geometry::tilt::Tilt;

/// Shorthand for a `Tilt` in degrees.
pub const fn tilt(x_deg: f64, y_deg: f64, yaw_deg: f64) -> Tilt {
    Tilt { tilt_x_deg: x_deg, tilt_y_deg: y_deg, yaw_deg }
}

#[inline]
fn add(a: Tilt, b: Tilt) -> Tilt {
    tilt(a.tilt_x_deg + b.tilt_x_deg, a.tilt_y_deg + b.tilt_y_deg, a.yaw_deg + b.yaw_deg)
}
#[inline]
fn lerp(a: Tilt, b: Tilt, s: f64) -> Tilt {
    tilt(
        a.tilt_x_deg + (b.tilt_x_deg - a.tilt_x_deg) * s,
        a.tilt_y_deg + (b.tilt_y_deg - a.tilt_y_deg) * s,
        a.yaw_deg + (b.yaw_deg - a.yaw_deg) * s,
    )
}
/// Per-axis `amp * sin(w t + phase)`.
#[inline]
fn sines(amp: Tilt, w: f64, t: f64, phase_deg: [f64; 3]) -> Tilt {
    let p = phase_deg.map(f64::to_radians);
    tilt(
        amp.tilt_x_deg * (w * t + p[0]).sin(),
        amp.tilt_y_deg * (w * t + p[1]).sin(),
        amp.yaw_deg * (w * t + p[2]).sin(),
    )
}

/// One piece of the script; it starts from the tilt the previous piece ended on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Segment {
    /// Jump to `to` at once, then hold it for `hold_s`.
    Step { to: Tilt, hold_s: f64 },
    /// Keep the current tilt.
    Hold { duration_s: f64 },
    /// Move linearly from the current tilt to `to`.
    Ramp { to: Tilt, duration_s: f64 },
    /// Oscillate about the current tilt: `amplitude·(sin(2πt/T + φ) − sin φ)`
    /// per axis, so it starts (and, after whole periods, ends) on the current tilt.
    Sine { amplitude: Tilt, period_s: f64, phase_deg: [f64; 3], duration_s: f64 },
    /// Small fast vibration about the current tilt (x and y 90° apart, the
    /// way a bolted platform shakes), e.g. 0.03° at 12 Hz.
    Vibration { amplitude: Tilt, freq_hz: f64, duration_s: f64 },
}

impl Segment {
    pub fn duration_s(&self) -> f64 {
        match *self {
            Segment::Step { hold_s, .. } => hold_s,
            Segment::Hold { duration_s } | Segment::Ramp { duration_s, .. } => duration_s,
            Segment::Sine { duration_s, .. } | Segment::Vibration { duration_s, .. } => duration_s,
        }
        .max(0.0)
    }

    /// Tilt `t` seconds into the segment, which started on `from`.
    pub fn eval(&self, from: Tilt, t: f64) -> Tilt {
        match *self {
            Segment::Step { to, .. } => to,
            Segment::Hold { .. } => from,
            Segment::Ramp { to, duration_s } => {
                if duration_s <= 0.0 {
                    to
                } else {
                    lerp(from, to, (t / duration_s).clamp(0.0, 1.0))
                }
            }
            Segment::Sine { amplitude, period_s, phase_deg, .. } => {
                let w = std::f64::consts::TAU / period_s.max(1e-9);
                let now = sines(amplitude, w, t, phase_deg);
                let at0 = sines(amplitude, w, 0.0, phase_deg);
                add(
                    from,
                    tilt(now.tilt_x_deg - at0.tilt_x_deg, now.tilt_y_deg - at0.tilt_y_deg, now.yaw_deg - at0.yaw_deg),
                )
            }
            Segment::Vibration { amplitude, freq_hz, duration_s } => {
                // x: sin, y: cos (90 deg apart), faded in and out over two
                // cycles so the motion stays continuous at both ends
                let wt = std::f64::consts::TAU * freq_hz * t;
                let ramp = (2.0 / freq_hz.max(1e-9)).min(duration_s / 4.0).max(1e-9);
                let s = |x: f64| {
                    let x = x.clamp(0.0, 1.0);
                    x * x * (3.0 - 2.0 * x)
                };
                let env = s(t / ramp) * s((duration_s - t) / ramp);
                add(
                    from,
                    tilt(
                        env * amplitude.tilt_x_deg * wt.sin(),
                        env * amplitude.tilt_y_deg * wt.cos(),
                        env * amplitude.yaw_deg * wt.sin(),
                    ),
                )
            }
        }
    }
}

/// An additive sine over a time window (profile time, before repeating).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Overlay {
    pub start_s: f64,
    pub end_s: f64,
    pub amplitude: Tilt,
    pub freq_hz: f64,
    pub phase_deg: [f64; 3],
}

impl Overlay {
    fn eval(&self, t: f64) -> Option<Tilt> {
        if t < self.start_s || t >= self.end_s {
            return None;
        }
        Some(sines(self.amplitude, std::f64::consts::TAU * self.freq_hz, t - self.start_s, self.phase_deg))
    }
}

/// A scripted tilt motion. Build it with the chained methods:
///
/// ```ignore
/// let p = TiltProfile::starting_at(tilt(0.0, 0.0, 0.0))
///     .hold(1.0).step(tilt(2.0, 0.0, 0.0), 1.0).ramp(tilt(0.0, -5.0, 0.0), 2.0).repeating(true);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct TiltProfile {
    start: Tilt,
    /// (start time, tilt at start, segment)
    segments: Vec<(f64, Tilt, Segment)>,
    overlays: Vec<Overlay>,
    duration: f64,
    repeat: bool,
}

impl TiltProfile {
    /// An empty script that stays at `start` (until segments are added).
    pub fn starting_at(start: Tilt) -> Self {
        TiltProfile { start, segments: Vec::new(), overlays: Vec::new(), duration: 0.0, repeat: false }
    }

    /// Always `t`.
    pub fn constant(t: Tilt) -> Self {
        Self::starting_at(t).hold(1.0).repeating(true)
    }

    /// The level platform, forever.
    pub fn static_level() -> Self {
        Self::constant(Tilt::default())
    }

    /// Append a segment.
    pub fn then(mut self, seg: Segment) -> Self {
        let from = self.end_tilt();
        self.segments.push((self.duration, from, seg));
        self.duration += seg.duration_s();
        self
    }
    pub fn step(self, to: Tilt, hold_s: f64) -> Self {
        self.then(Segment::Step { to, hold_s })
    }
    pub fn hold(self, duration_s: f64) -> Self {
        self.then(Segment::Hold { duration_s })
    }
    pub fn ramp(self, to: Tilt, duration_s: f64) -> Self {
        self.then(Segment::Ramp { to, duration_s })
    }
    pub fn sine(self, amplitude: Tilt, period_s: f64, phase_deg: [f64; 3], duration_s: f64) -> Self {
        self.then(Segment::Sine { amplitude, period_s, phase_deg, duration_s })
    }
    pub fn vibration(self, amplitude: Tilt, freq_hz: f64, duration_s: f64) -> Self {
        self.then(Segment::Vibration { amplitude, freq_hz, duration_s })
    }
    /// Add an additive sine over a window of profile time.
    pub fn overlay(mut self, o: Overlay) -> Self {
        self.overlays.push(o);
        self
    }
    /// Repeat the script after its end (else the last tilt is held).
    pub fn repeating(mut self, repeat: bool) -> Self {
        self.repeat = repeat;
        self
    }

    pub fn duration_s(&self) -> f64 {
        self.duration
    }
    pub fn is_repeating(&self) -> bool {
        self.repeat
    }
    pub fn segments(&self) -> impl Iterator<Item = &Segment> {
        self.segments.iter().map(|(_, _, s)| s)
    }

    /// The tilt the last segment ends on.
    pub fn end_tilt(&self) -> Tilt {
        match self.segments.last() {
            Some(&(_, from, seg)) => seg.eval(from, seg.duration_s()),
            None => self.start,
        }
    }

    /// The tilt at `t_s` seconds after the start.
    pub fn at(&self, t_s: f64) -> Tilt {
        if self.segments.is_empty() || self.duration <= 0.0 {
            return self.start;
        }
        let t = if self.repeat { t_s.rem_euclid(self.duration) } else { t_s.clamp(0.0, self.duration) };
        // last segment starting at or before t
        let k = self.segments.partition_point(|&(t0, _, _)| t0 <= t).saturating_sub(1);
        let (t0, from, seg) = self.segments[k];
        let mut v = seg.eval(from, (t - t0).min(seg.duration_s()));
        for o in &self.overlays {
            if let Some(d) = o.eval(t) {
                v = add(v, d);
            }
        }
        v
    }

    /// The demo script, 30 s then repeating: holds, ±2° steps on both axes,
    /// ramps to ±8° on x and on y, a slow conical sine (5° about level, 4 s
    /// period), a 0.03° 12 Hz vibration while level and a 0.02° 9 Hz one on top of the +8°
    /// hold, and a slow ±0.3° yaw drift throughout.
    pub fn demo() -> Self {
        let z = tilt(0.0, 0.0, 0.0);
        TiltProfile::starting_at(z)
            .hold(2.0) // 0.0 – 2.0
            .step(tilt(2.0, 0.0, 0.0), 1.5) // – 3.5
            .step(tilt(0.0, -2.0, 0.0), 1.5) // – 5.0
            .step(z, 1.0) // – 6.0
            .ramp(tilt(8.0, 0.0, 0.0), 2.5) // – 8.5
            .hold(1.0) // – 9.5
            .ramp(tilt(-8.0, 0.0, 0.0), 4.0) // – 13.5
            .ramp(tilt(0.0, 8.0, 0.0), 3.0) // – 16.5
            .hold(1.0) // – 17.5
            .ramp(tilt(0.0, -8.0, 0.0), 4.0) // – 21.5
            .ramp(tilt(0.0, 5.0, 0.0), 2.0) // – 23.5
            .sine(tilt(5.0, 5.0, 0.0), 4.0, [0.0, 90.0, 0.0], 4.0) // – 27.5: a cone, 5° about level
            .ramp(z, 1.0) // – 28.5
            .vibration(tilt(0.03, 0.03, 0.0), 12.0, 1.5) // – 30.0
            .overlay(Overlay {
                start_s: 8.5,
                end_s: 9.5,
                amplitude: tilt(0.02, 0.02, 0.0),
                freq_hz: 9.0,
                phase_deg: [0.0, 90.0, 0.0],
            })
            .overlay(Overlay {
                start_s: 0.0,
                end_s: 30.0,
                amplitude: tilt(0.0, 0.0, 0.3),
                freq_hz: 1.0 / 30.0,
                phase_deg: [0.0; 3],
            })
            .repeating(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Tilt, b: Tilt, tol: f64) -> bool {
        (a.tilt_x_deg - b.tilt_x_deg).abs() < tol
            && (a.tilt_y_deg - b.tilt_y_deg).abs() < tol
            && (a.yaw_deg - b.yaw_deg).abs() < tol
    }

    #[test]
    fn segments_chain_and_evaluate() {
        let p = TiltProfile::starting_at(tilt(0.0, 0.0, 0.0))
            .hold(1.0)
            .step(tilt(2.0, 0.0, 0.0), 1.0)
            .ramp(tilt(2.0, -4.0, 1.0), 2.0)
            .sine(tilt(1.0, 0.0, 0.0), 1.0, [0.0; 3], 2.0);
        assert_eq!(p.duration_s(), 6.0);
        assert!(close(p.at(0.5), tilt(0.0, 0.0, 0.0), 1e-12));
        assert!(close(p.at(1.0), tilt(2.0, 0.0, 0.0), 1e-12));
        assert!(close(p.at(3.0), tilt(2.0, -2.0, 0.5), 1e-12));
        assert!(close(p.at(4.25), tilt(3.0, -4.0, 1.0), 1e-9));
        assert!(close(p.at(6.0), tilt(2.0, -4.0, 1.0), 1e-9), "{:?}", p.at(6.0));
        // not repeating: holds the end
        assert!(close(p.at(100.0), p.at(6.0), 1e-12));
        // repeating wraps
        let r = p.clone().repeating(true);
        assert!(close(r.at(6.0 + 3.0), r.at(3.0), 1e-9));
    }

    #[test]
    fn demo_covers_the_range_and_repeats() {
        let p = TiltProfile::demo();
        assert!((p.duration_s() - 30.0).abs() < 1e-9);
        let (mut xmin, mut xmax, mut ymin, mut ymax) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let mut t = 0.0;
        while t < 30.0 {
            let v = p.at(t);
            xmin = xmin.min(v.tilt_x_deg);
            xmax = xmax.max(v.tilt_x_deg);
            ymin = ymin.min(v.tilt_y_deg);
            ymax = ymax.max(v.tilt_y_deg);
            assert!(v.tilt_x_deg.abs() <= 8.1 && v.tilt_y_deg.abs() <= 8.1);
            t += 0.01;
        }
        assert!(xmin < -7.9 && xmax > 7.9 && ymin < -7.9 && ymax > 7.9, "{xmin} {xmax} {ymin} {ymax}");
        assert!(close(p.at(31.0), p.at(1.0), 1e-9));
        // the vibration segment really vibrates, by about 0.03 deg
        let mut lo = f64::MAX;
        let mut hi = f64::MIN;
        let mut t = 28.7;
        while t < 29.8 {
            lo = lo.min(p.at(t).tilt_x_deg);
            hi = hi.max(p.at(t).tilt_x_deg);
            t += 0.001;
        }
        assert!((hi - lo - 0.06).abs() < 0.005, "vibration p-p {}", hi - lo);
        assert_eq!(TiltProfile::static_level().at(123.4), Tilt::default());
    }
}
