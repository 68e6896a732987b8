//! Latency histograms that anyone may read while the run goes on, for
//! `/metrics` (src/web): fixed buckets of relaxed atomic counters. A stage
//! records with a few atomic adds (no lock, no allocation, no hand-over);
//! the scrape reads the counters when Prometheus asks. The HDR histograms
//! stay the record of the summary and the reports; these only say, at any
//! moment, how many values fell at or under each bound so far.

use crate::messages::STAGE_COUNT;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

/// Upper bounds of the buckets, µs: from the tracked frame's fraction of a
/// millisecond to a second, dense around a 30 fps period (33 ms).
pub const BUCKETS_US: [u64; 16] = [
    100, 250, 500, 1_000, 1_500, 2_000, 3_000, 5_000, 7_500, 10_000, 20_000, 33_000, 50_000, 100_000, 250_000,
    1_000_000,
];

/// One histogram: a counter per bucket (the last one past every bound), and the sum.
#[derive(Debug, Default)]
pub struct LiveHistogram {
    counts: [AtomicU64; BUCKETS_US.len() + 1],
    sum_us: AtomicU64,
}

/// What a scrape read: per-bucket counts (not cumulative; the last is past
/// every bound), their total and the sum of the values, µs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LiveCounts {
    pub per_bucket: [u64; BUCKETS_US.len() + 1],
    pub count: u64,
    pub sum_us: u64,
}

impl LiveHistogram {
    /// One value, µs. Never blocks, never allocates.
    #[inline]
    pub fn record(&self, us: u64) {
        let i = BUCKETS_US.iter().position(|&b| us <= b).unwrap_or(BUCKETS_US.len());
        self.counts[i].fetch_add(1, Relaxed);
        self.sum_us.fetch_add(us, Relaxed);
    }

    /// The counters now. The count is the sum of the buckets read, so the
    /// histogram a scrape shows is always whole, even mid-record.
    pub fn read(&self) -> LiveCounts {
        let mut c = LiveCounts { sum_us: self.sum_us.load(Relaxed), ..Default::default() };
        for (out, n) in c.per_bucket.iter_mut().zip(&self.counts) {
            *out = n.load(Relaxed);
            c.count += *out;
        }
        c
    }
}

/// The run's live latency record: each stage's service time, each frame's
/// CPU over all stages by kind (FRAME_KIND_*), and the OPC UA server's
/// publish latency (capture → the value handed to its subscriptions,
/// recorded by its publisher). End to end over Modbus (capture → the PLC's
/// acknowledgement) is the writer's (`WriterShared::e2e_live`).
#[derive(Debug, Default)]
pub struct LiveLatency {
    pub stage_service: [LiveHistogram; STAGE_COUNT],
    pub frame_cpu: [LiveHistogram; 2],
    pub opcua_publish: LiveHistogram,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_land_in_the_first_bucket_that_holds_them() {
        let h = LiveHistogram::default();
        for us in [50, 100, 101, 33_000, 5_000_000] {
            h.record(us);
        }
        let c = h.read();
        assert_eq!(c.count, 5);
        assert_eq!(c.sum_us, 50 + 100 + 101 + 33_000 + 5_000_000);
        assert_eq!(c.per_bucket[0], 2, "50 and 100 are ≤ 100 µs");
        assert_eq!(c.per_bucket[1], 1, "101 is ≤ 250 µs");
        assert_eq!(c.per_bucket[BUCKETS_US.iter().position(|&b| b == 33_000).unwrap()], 1);
        assert_eq!(c.per_bucket[BUCKETS_US.len()], 1, "past every bound");
    }
}
