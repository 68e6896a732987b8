//! What the driver says about each buffer: its capture time (the buffer's
//! CLOCK_MONOTONIC timestamp, or now when it gave none usable) and its
//! 32-bit sequence number, extended to 64 bits with the gaps counted.

pub(super) const V4L2_BUF_FLAG_ERROR: u32 = 0x0000_0040;
const V4L2_BUF_FLAG_TIMESTAMP_MASK: u32 = 0x0000_e000;
const V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;

/// The capture time of a buffer in CLOCK_MONOTONIC ns, from the driver's
/// `timeval`, or `now_ns` when the driver gave none (zero), says it is not
/// monotonic (COPY / UNKNOWN timestamp type), or gave one that cannot be on
/// our clock (in the future, or more than 10 s old). The flag says whether
/// the fallback was used.
pub fn capture_time_ns(sec: i64, usec: i64, buf_flags: u32, now_ns: u64) -> (u64, bool) {
    let monotonic = buf_flags & V4L2_BUF_FLAG_TIMESTAMP_MASK == V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC;
    if !monotonic || sec < 0 || usec < 0 || (sec == 0 && usec == 0) {
        return (now_ns, true);
    }
    let t = sec as u64 * 1_000_000_000 + usec as u64 * 1_000;
    if t > now_ns + 1_000_000 || now_ns.saturating_sub(t) > 10_000_000_000 {
        return (now_ns, true);
    }
    (t, false)
}

/// Extends the driver's 32-bit sequence to 64 bits and finds gaps.
#[derive(Debug, Default, Clone, Copy)]
pub struct SeqTracker {
    last: Option<u32>,
    seq64: u64,
}

/// What one sequence number says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeqStep {
    pub seq: u64,
    /// Frames the driver produced that we never saw (0 = contiguous).
    pub missed: u64,
    /// The driver's number did not advance (or went back): not trusted, we
    /// counted on by one.
    pub anomaly: bool,
}

impl SeqTracker {
    pub fn step(&mut self, driver_seq: u32) -> SeqStep {
        let Some(last) = self.last else {
            self.last = Some(driver_seq);
            self.seq64 = driver_seq as u64;
            return SeqStep { seq: self.seq64, missed: 0, anomaly: false };
        };
        self.last = Some(driver_seq);
        let delta = driver_seq.wrapping_sub(last);
        if delta == 0 || delta > u32::MAX / 2 {
            self.seq64 += 1;
            return SeqStep { seq: self.seq64, missed: 0, anomaly: true };
        }
        self.seq64 += delta as u64;
        SeqStep { seq: self.seq64, missed: delta as u64 - 1, anomaly: false }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps() {
        let now = 100_000_000_000u64; // 100 s
        let mono = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC;
        assert_eq!(capture_time_ns(99, 500_000, mono, now), (99_500_000_000, false));
        assert_eq!(capture_time_ns(0, 0, mono, now), (now, true), "zero = no stamp");
        assert_eq!(capture_time_ns(99, 0, 0x4000, now), (now, true), "COPY timestamps are not on our clock");
        assert_eq!(capture_time_ns(99, 0, 0, now), (now, true), "UNKNOWN timestamp type");
        assert_eq!(capture_time_ns(200, 0, mono, now), (now, true), "in the future");
        assert_eq!(capture_time_ns(50, 0, mono, now), (now, true), "too old to be a live frame");
        // Other flag bits do not matter.
        assert_eq!(capture_time_ns(99, 1, mono | 0x1 | 0x10000, now), (99_000_001_000, false));
    }

    #[test]
    fn sequence_gaps_wraps_and_anomalies() {
        let mut t = SeqTracker::default();
        assert_eq!(t.step(10), SeqStep { seq: 10, missed: 0, anomaly: false });
        assert_eq!(t.step(11), SeqStep { seq: 11, missed: 0, anomaly: false });
        assert_eq!(t.step(14), SeqStep { seq: 14, missed: 2, anomaly: false });
        assert_eq!(t.step(14), SeqStep { seq: 15, missed: 0, anomaly: true });
        assert_eq!(t.step(3), SeqStep { seq: 16, missed: 0, anomaly: true }, "went back");
        assert_eq!(t.step(4), SeqStep { seq: 17, missed: 0, anomaly: false });

        let mut t = SeqTracker::default();
        t.step(u32::MAX - 1);
        assert_eq!(t.step(u32::MAX).seq, u32::MAX as u64);
        assert_eq!(t.step(1), SeqStep { seq: u32::MAX as u64 + 2, missed: 1, anomaly: false }, "wrap past 2^32");
    }
}
