//! Latency and accuracy figures for reports: HDR histogram percentiles and
//! error statistics, in the shapes the JSON summaries use.
pub mod accounting;
pub mod accuracy_table;
pub mod check_frames;
pub mod datasheet;
pub mod eval;
pub mod eval_bound;
pub mod eval_error;
pub mod eval_reference;
pub mod hlog;
pub mod interval;
pub mod live;
pub mod per_image;
pub mod repeat;
pub mod report;
pub mod stage_report;
pub mod summary;
pub mod view_frames;

pub use accounting::{Accounting, FrameCounts};
pub use stage_report::{new_histogram, StageReport};

use hdrhistogram::Histogram;
use serde::Serialize;

/// p50/p99/p99.9/max of a µs histogram (`e2e_us` in the demo summary).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Percentiles {
    pub count: u64,
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub p9999: u64,
    pub max: u64,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Percentiles::default();
        }
        Percentiles {
            count: h.len(),
            p50: h.value_at_quantile(0.5),
            p90: h.value_at_quantile(0.9),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            p9999: h.value_at_quantile(0.9999),
            max: h.max(),
        }
    }
}

/// Per-axis error statistics (degrees).
#[derive(Debug, Clone, Copy, Default)]
pub struct ErrorStats {
    n: u64,
    sum_sq: [f64; 2],
    sum_abs: [f64; 2],
    max_abs: [f64; 2],
}

#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Axes {
    pub tilt_x: f64,
    pub tilt_y: f64,
}

impl ErrorStats {
    pub fn add(&mut self, err_x: f64, err_y: f64) {
        self.n += 1;
        for (i, e) in [err_x, err_y].into_iter().enumerate() {
            self.sum_sq[i] += e * e;
            self.sum_abs[i] += e.abs();
            self.max_abs[i] = self.max_abs[i].max(e.abs());
        }
    }
    pub fn count(&self) -> u64 {
        self.n
    }
    pub fn rms(&self) -> Axes {
        let n = self.n.max(1) as f64;
        Axes { tilt_x: (self.sum_sq[0] / n).sqrt(), tilt_y: (self.sum_sq[1] / n).sqrt() }
    }
    pub fn mean_abs(&self) -> Axes {
        let n = self.n.max(1) as f64;
        Axes { tilt_x: self.sum_abs[0] / n, tilt_y: self.sum_abs[1] / n }
    }
    pub fn max_abs(&self) -> Axes {
        Axes { tilt_x: self.max_abs[0], tilt_y: self.max_abs[1] }
    }
}

/// A histogram holding `values` (for tests of the report code).
#[cfg(test)]
pub(crate) fn histogram_of(values: impl IntoIterator<Item = u64>) -> Histogram<u64> {
    let mut h = crate::telemetry::new_histogram();
    for v in values {
        h.saturating_record(v);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn error_stats() {
        let mut s = ErrorStats::default();
        s.add(3.0, -1.0);
        s.add(-4.0, 1.0);
        assert!((s.rms().tilt_x - (12.5f64).sqrt()).abs() < 1e-12);
        assert_eq!(s.max_abs(), Axes { tilt_x: 4.0, tilt_y: 1.0 });
        assert_eq!(s.mean_abs().tilt_y, 1.0);
    }
    #[test]
    fn percentiles_of_a_histogram() {
        let mut h = crate::telemetry::new_histogram();
        for v in 1..=1000u64 {
            h.record(v).unwrap();
        }
        let p = Percentiles::of(&h);
        assert_eq!(p.count, 1000);
        assert!((495..=505).contains(&p.p50), "{p:?}");
        assert_eq!(p.max, 1000);
    }
}
