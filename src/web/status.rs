//! The page's live state, sampled a few times a second on the web thread:
//! the readouts (tilt and σ against the tolerance), the alarm and what to
//! do, the frame accounting, the latency and CPU figures of the last
//! seconds (from the live histograms), and what the PLC holds. Sent to
//! every browser as one JSON object per sample (server-sent events).

use super::actions::LogLine;
use super::alarms::what_to_do;
use super::render::Aids;
use super::view::ApplianceView;
use crate::messages::{AlarmCode, DropReason, InvalidReason, FRAME_KIND_TRACKED};
use crate::plc::client::LinkState;
use crate::plc::registers::{self, DecodedBlock};
use crate::rt::clock::monotonic_ns;
use crate::telemetry::live::{LiveCounts, BUCKETS_US};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};

/// The figures of the last `WINDOW_NS` (latency percentiles, CPU, drops).
pub const WINDOW_NS: u64 = 5_000_000_000;

/// green: the tilt and 3σ around it lie inside the tolerance; amber: the
/// tilt is inside but 3σ reaches past it (not sure); red: outside, or no
/// valid measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Green,
    Amber,
    Red,
}

pub fn verdict(valid: bool, tilt_deg: f64, sigma_deg: f64, tolerance_deg: f64) -> Verdict {
    if !valid || tilt_deg.abs() > tolerance_deg {
        Verdict::Red
    } else if tilt_deg.abs() + 3.0 * sigma_deg > tolerance_deg {
        Verdict::Amber
    } else {
        Verdict::Green
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Axis {
    pub tilt_deg: f64,
    pub sigma_deg: f64,
    pub verdict: Verdict,
}

#[derive(Debug, Clone, Serialize)]
pub struct Alarm {
    pub code: u16,
    pub name: &'static str,
    pub what_to_do: &'static str,
}

/// p50 / p99 of a window, ms (None: nothing in it).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Quantiles {
    pub p50_ms: Option<f64>,
    pub p99_ms: Option<f64>,
}

/// The status word's bits by name (register map v1, offset 1).
const STATUS_BITS: [(u16, &str); 10] = [
    (registers::STATUS_VALID, "valid"),
    (registers::STATUS_KEYFRAME, "keyframe"),
    (registers::STATUS_TRACKING, "tracking"),
    (registers::STATUS_DEGRADED, "degraded"),
    (registers::STATUS_DEADLINE_MISSED, "deadline_missed"),
    (registers::STATUS_CAMERA_FAULT, "camera_fault"),
    (registers::STATUS_STAGE_STALLED, "stage_stalled"),
    (registers::STATUS_REFERENCE_MISSING, "reference_missing"),
    (registers::STATUS_IMPLAUSIBLE, "implausible"),
    (registers::STATUS_ALARM_ACTIVE, "alarm_active"),
];

/// What the PLC holds, read back from it (the words and what they mean).
#[derive(Debug, Clone, Serialize)]
pub struct RegisterBlock {
    pub words: Vec<u16>,
    /// The status bits set, by name.
    pub status_bits: Vec<&'static str>,
    pub valid: bool,
    pub tilt_x_deg: f32,
    pub tilt_y_deg: f32,
    pub sigma_x_deg: f64,
    pub sigma_y_deg: f64,
    pub alarm_code: u16,
    pub heartbeat: u16,
    pub frame_seq: u32,
    pub invalid_reason: u16,
    /// Age of the read, s.
    pub age_s: f64,
}

impl RegisterBlock {
    pub fn of(words: &[u16], b: &DecodedBlock, age_s: f64) -> Self {
        RegisterBlock {
            words: words.to_vec(),
            status_bits: STATUS_BITS.iter().filter(|(m, _)| b.status & m != 0).map(|(_, n)| *n).collect(),
            valid: b.valid(),
            tilt_x_deg: b.tilt_x_real,
            tilt_y_deg: b.tilt_y_real,
            sigma_x_deg: b.sigma_x_deg(),
            sigma_y_deg: b.sigma_y_deg(),
            alarm_code: b.alarm_code,
            heartbeat: b.heartbeat,
            frame_seq: b.frame_seq,
            invalid_reason: b.invalid_reason,
            age_s,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Plc {
    pub link: &'static str,
    pub written: u64,
    pub timeouts: u64,
    pub errors: u64,
    pub reconnects: u64,
    /// The block as read back from the PLC (None before the first read or without read-back).
    pub registers: Option<RegisterBlock>,
    pub read_back_error: Option<String>,
}

/// One sample of the page's state.
#[derive(Debug, Clone, Serialize)]
pub struct Status {
    /// Seconds since the web server started.
    pub t_s: f64,
    pub seq: u64,
    pub kind: &'static str,
    pub valid: bool,
    pub invalid_reason: &'static str,
    pub tolerance_deg: f64,
    pub x: Axis,
    pub y: Axis,
    pub reference_epoch: u32,
    pub alarm: Option<Alarm>,
    pub captured: u64,
    pub frames_per_s: f64,
    pub dropped: BTreeMap<&'static str, u64>,
    pub invalid: BTreeMap<&'static str, u64>,
    /// Dropped and refused in the window, by reason.
    pub dropped_recent: BTreeMap<&'static str, u64>,
    pub e2e: Quantiles,
    /// Mean CPU per frame in the window, ms, by kind.
    pub cpu_keyframe_ms: Option<f64>,
    pub cpu_tracked_ms: Option<f64>,
    pub plc: Option<Plc>,
    pub aids: Option<Aids>,
    /// The texture check: the accuracy the reference's texture allows
    /// (beside the measurement's own σ in `x` and `y`); None when the
    /// reference carries none (made before the check, or re-referenced live).
    pub texture: Option<crate::reference::TextureBound>,
    /// "run" or "edit".
    pub mode: &'static str,
    /// The page's actions and refusals, oldest first.
    pub log: Vec<LogLine>,
}

/// The cumulative counters one sample read, to take windows from.
#[derive(Debug, Clone)]
struct Reading {
    t_ns: u64,
    captured: u64,
    e2e: LiveCounts,
    cpu: [LiveCounts; 2],
    lost: BTreeMap<&'static str, u64>,
}

/// The sampler: keeps the readings of the window.
pub struct Sampler {
    view: ApplianceView,
    tolerance_deg: f64,
    t0_ns: u64,
    window: VecDeque<Reading>,
    /// The reference epoch the view's texture bound belongs to.
    texture_epoch: u32,
}

/// The value at quantile `q` of per-bucket counts, µs: linear within the
/// bucket it falls in (the last bucket's values are reported at its bound).
pub fn quantile_us(per_bucket: &[u64], q: f64) -> Option<f64> {
    let total: u64 = per_bucket.iter().sum();
    if total == 0 {
        return None;
    }
    let rank = q * total as f64;
    let mut below = 0u64;
    for (i, &n) in per_bucket.iter().enumerate() {
        if n > 0 && (below + n) as f64 >= rank {
            let lo = if i == 0 { 0.0 } else { BUCKETS_US[i - 1] as f64 };
            let hi = BUCKETS_US.get(i).map_or(lo, |&b| b as f64);
            return Some(lo + (hi - lo) * ((rank - below as f64) / n as f64).clamp(0.0, 1.0));
        }
        below += n;
    }
    None
}

fn delta(new: &LiveCounts, old: &LiveCounts) -> LiveCounts {
    let mut d = LiveCounts { count: new.count - old.count.min(new.count), ..Default::default() };
    d.sum_us = new.sum_us.saturating_sub(old.sum_us);
    for (o, (n, p)) in d.per_bucket.iter_mut().zip(new.per_bucket.iter().zip(&old.per_bucket)) {
        *o = n.saturating_sub(*p);
    }
    d
}

fn mean_ms(c: &LiveCounts) -> Option<f64> {
    (c.count > 0).then(|| c.sum_us as f64 / c.count as f64 / 1000.0)
}

impl Sampler {
    pub fn new(view: ApplianceView, tolerance_deg: f64) -> Self {
        let texture_epoch = (view.reference_epoch)();
        Sampler { view, tolerance_deg, t0_ns: monotonic_ns(), window: VecDeque::new(), texture_epoch }
    }

    fn read(&self) -> Reading {
        let a = &self.view.accounting;
        let mut lost = BTreeMap::new();
        for r in DropReason::ALL.iter().skip(1) {
            lost.insert(r.name(), a.dropped_for(*r));
        }
        for r in InvalidReason::ALL.iter().skip(1).filter(|r| **r != InvalidReason::Dropped) {
            lost.insert(r.name(), a.invalid_for(*r));
        }
        Reading {
            t_ns: monotonic_ns(),
            captured: a.snapshot_captured(),
            e2e: self.view.writer.e2e_live.read(),
            cpu: [self.view.latency.frame_cpu[0].read(), self.view.latency.frame_cpu[1].read()],
            lost,
        }
    }

    /// A sample now; the register block, the aids, the mode and the log
    /// come from the web thread's other tasks.
    pub fn sample(
        &mut self,
        plc_read: (Option<RegisterBlock>, Option<String>),
        aids: Option<Aids>,
        mode: &'static str,
        log: Vec<LogLine>,
    ) -> Status {
        let now = self.read();
        while self.window.front().is_some_and(|r| now.t_ns - r.t_ns > WINDOW_NS) {
            self.window.pop_front();
        }
        let first = self.window.front().cloned().unwrap_or_else(|| now.clone());
        self.window.push_back(now.clone());
        let secs = (now.t_ns - first.t_ns) as f64 / 1e9;
        let e2e = delta(&now.e2e, &first.e2e);
        let m = self.view.latest.newer_than(0).map(|(_, m)| m).unwrap_or_default();
        let epoch = (self.view.reference_epoch)();
        let valid = m.is_valid();
        let alarm = self.view.writer.alarm();
        let a = &self.view.accounting;
        let w = &self.view.writer;
        let plc = self.view.has_plc.then(|| {
            let c = w.counters();
            Plc {
                link: match w.link_state() {
                    LinkState::Connecting => "connecting",
                    LinkState::Up => "up",
                    LinkState::Down => "down",
                    LinkState::Stopped => "stopped",
                },
                written: c.written,
                timeouts: c.timeouts,
                errors: c.errors,
                reconnects: c.reconnects,
                registers: plc_read.0,
                read_back_error: plc_read.1,
            }
        });
        let nonzero = |m: BTreeMap<&'static str, u64>| m.into_iter().filter(|(_, n)| *n > 0).collect();
        Status {
            t_s: (now.t_ns - self.t0_ns) as f64 / 1e9,
            seq: m.seq,
            kind: if m.kind == FRAME_KIND_TRACKED { "tracked" } else { "keyframe" },
            valid,
            invalid_reason: if valid { "none" } else { m.reason().name() },
            tolerance_deg: self.tolerance_deg,
            x: Axis {
                tilt_deg: m.tilt_x_deg,
                sigma_deg: m.sigma_x_deg,
                verdict: verdict(valid, m.tilt_x_deg, m.sigma_x_deg, self.tolerance_deg),
            },
            y: Axis {
                tilt_deg: m.tilt_y_deg,
                sigma_deg: m.sigma_y_deg,
                verdict: verdict(valid, m.tilt_y_deg, m.sigma_y_deg, self.tolerance_deg),
            },
            reference_epoch: epoch,
            alarm: (alarm != AlarmCode::None).then(|| Alarm {
                code: alarm.code(),
                name: alarm.name(),
                what_to_do: what_to_do(alarm),
            }),
            captured: now.captured,
            frames_per_s: if secs > 0.0 { (now.captured - first.captured) as f64 / secs } else { 0.0 },
            dropped: nonzero(DropReason::ALL.iter().skip(1).map(|r| (r.name(), a.dropped_for(*r))).collect()),
            invalid: nonzero(
                InvalidReason::ALL
                    .iter()
                    .skip(1)
                    .filter(|r| **r != InvalidReason::Dropped)
                    .map(|r| (r.name(), a.invalid_for(*r)))
                    .collect(),
            ),
            dropped_recent: now
                .lost
                .iter()
                .map(|(k, v)| (*k, v - first.lost.get(k).copied().unwrap_or(0).min(*v)))
                .collect(),
            e2e: Quantiles {
                p50_ms: quantile_us(&e2e.per_bucket, 0.5).map(|u| u / 1000.0),
                p99_ms: quantile_us(&e2e.per_bucket, 0.99).map(|u| u / 1000.0),
            },
            cpu_keyframe_ms: mean_ms(&delta(&now.cpu[0], &first.cpu[0])),
            cpu_tracked_ms: mean_ms(&delta(&now.cpu[1], &first.cpu[1])),
            plc,
            aids,
            texture: self.view.texture.filter(|_| epoch == self.texture_epoch),
            mode,
            log,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_verdict_guards_the_tolerance_by_three_sigma() {
        assert_eq!(verdict(true, 0.10, 0.01, 0.5), Verdict::Green);
        assert_eq!(verdict(true, 0.45, 0.02, 0.5), Verdict::Amber, "0.45 + 3·0.02 > 0.5");
        assert_eq!(verdict(true, -0.6, 0.0, 0.5), Verdict::Red);
        assert_eq!(verdict(false, 0.0, 0.0, 0.5), Verdict::Red, "no valid measurement");
    }

    #[test]
    fn quantiles_interpolate_within_the_bucket() {
        let mut b = [0u64; BUCKETS_US.len() + 1];
        b[0] = 50; // 0..100 µs
        b[3] = 50; // 500..1000 µs
        assert_eq!(quantile_us(&b, 0.5), Some(100.0));
        let p99 = quantile_us(&b, 0.99).unwrap();
        assert!(p99 > 900.0 && p99 <= 1000.0, "{p99}");
        assert_eq!(quantile_us(&[0; 17], 0.5), None);
    }
}
