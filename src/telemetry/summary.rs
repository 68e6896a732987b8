//! The run's summary: what `tiltcam demo` / `run` print at the end and
//! write with `--json` — the frame accounting, the error against the
//! synthetic truth, latency per stage and end to end, CPU per frame, the
//! frame kinds, the PLC link, the re-references — and the [`Tally`] that
//! sums the measurements up while the run goes on.

use super::eval::WRONG_DEG;
use super::report::{RunHistograms, Snapshot, FRAME_KIND_NAMES};
use super::{Axes, ErrorStats, FrameCounts, Percentiles, StageReport};
use crate::messages::{Measurement, StageId};
use hdrhistogram::Histogram;
use serde::Serialize;
use std::collections::BTreeMap;

#[derive(Debug, Clone, Serialize)]
pub struct StageSummary {
    pub p50_us: u64,
    pub p99_us: u64,
    pub p999_us: u64,
    pub max_us: u64,
    pub count: u64,
    pub wait_p99_us: u64,
    /// The thread's CPU over the run, and its mean per frame of each kind it handled (µs).
    pub cpu_ms: f64,
    pub cpu_us_per_keyframe: f64,
    pub cpu_us_per_tracked: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PlcSummary {
    pub mode: String,
    pub addr: String,
    pub writes: u64,
    pub measurements_sent: u64,
    pub superseded: u64,
    pub timeouts: u64,
    pub errors: u64,
    pub reconnects: u64,
    pub last_heartbeat: u16,
    /// What the PLC (simulator) holds at the end, decoded.
    pub received: Option<ReceivedBlock>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ReceivedBlock {
    pub writes_received: u64,
    pub heartbeat: u16,
    pub frame_seq: u32,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub valid: bool,
}

/// One re-reference of the run (PLC command 1 or `tiltcam ctl re-reference`).
#[derive(Debug, Clone, Serialize)]
pub struct ReReferenceRecord {
    /// "plc" or "ctl".
    pub asked_by: &'static str,
    /// "teach" or "reload".
    pub request: &'static str,
    pub ok: bool,
    /// The reference epoch in force afterwards.
    pub epoch: u32,
    pub message: String,
    pub took_ms: f64,
}

/// The run's summary (`tiltcam demo --json`, with what the supervisor and
/// the fault campaign add: `pipeline::ApplianceReport`).
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub source: String,
    pub seconds: f64,
    pub frames: FrameCounts,
    pub source_skipped: u64,
    pub valid_with_truth: u64,
    pub rms_deg: Axes,
    pub max_abs_deg: Axes,
    pub mean_abs_deg: Axes,
    pub valid_but_wrong: u64,
    /// Capture → registers acknowledged by the PLC, µs.
    pub e2e_us: Percentiles,
    /// Capture → pose stage done, µs.
    pub pipeline_us: Percentiles,
    pub fps: f64,
    pub best_effort: bool,
    pub rt_grants: BTreeMap<String, String>,
    pub stages: BTreeMap<String, StageSummary>,
    /// Thread CPU per frame of all pipeline stage threads (see `CpuPerFrame`).
    pub cpu_ms_per_frame: CpuPerFrame,
    /// Tracking between keyframes on (`[tracking] enabled`; `--no-tracking` turns it off).
    pub tracking: bool,
    /// Keyframes the match stage matched, and those matched near a prior
    /// pose (the last measurement's; `[matching] prior_radius_px`).
    pub keyframes_matched: u64,
    pub keyframes_matched_near_prior: u64,
    /// Frames by kind: the capture stage's decision, and the measurements (valid or not) of each kind.
    pub frame_kinds: BTreeMap<String, KindSummary>,
    pub plc: Option<PlcSummary>,
    /// The re-references asked for during the run (the newest 64), and how they went.
    pub rereferences: Vec<ReReferenceRecord>,
    /// Valid measurements against a re-referenced level: not compared with
    /// the synthetic truth (which stays against the scene's level).
    pub valid_after_rereference: u64,
    /// Valid measurements against a reference the fault drill taught on
    /// purpose away from the level (`wrong_reference`, `Truth::reference_moved`):
    /// the drill's own mistake, counted apart and not compared with the truth.
    pub valid_against_moved_reference: u64,
    /// The raw histograms, for the latency report (`--report DIR`); not in the JSON summary.
    #[serde(skip)]
    pub histograms: RunHistograms,
}

/// Thread CPU time per frame, ms.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct CpuPerFrame {
    /// Every stage thread's CPU over the whole run (idle loops included) / captured frames.
    pub mean: f64,
    /// The stage work attributed to each kind / frames of that kind (means).
    pub keyframe: f64,
    pub tracked: f64,
    /// Per measured frame, the CPU its stages spent on it (`FrameHeader::cpu_ns`):
    /// median and p99 by kind. What a frame costs, unmoved by a few slow ones.
    pub keyframe_median: f64,
    pub keyframe_p99: f64,
    pub tracked_median: f64,
    pub tracked_p99: f64,
}

/// One frame kind (keyframe / tracked) in the summary.
#[derive(Debug, Clone, Serialize, Default)]
pub struct KindSummary {
    /// Frames the capture stage made of this kind.
    pub captured: u64,
    /// Measurements of this kind published (valid or not), and the valid ones.
    pub measurements: u64,
    pub valid: u64,
    pub rms_deg: Axes,
    pub max_abs_deg: Axes,
    /// Capture → pose stage done, µs.
    pub pipeline_us: Percentiles,
    /// Mean stage CPU per frame of this kind, and the median per measured frame.
    pub cpu_ms_per_frame: f64,
    pub cpu_ms_median: f64,
}

/// Per-kind accumulators of the run's measurements.
struct KindStats {
    errors: ErrorStats,
    latency: Histogram<u64>,
    measurements: u64,
    valid: u64,
}

impl KindStats {
    fn new() -> Self {
        KindStats { errors: ErrorStats::default(), latency: super::new_histogram(), measurements: 0, valid: 0 }
    }

    fn add(&mut self, m: &Measurement, against_truth: bool) {
        self.measurements += 1;
        self.latency.saturating_record(m.t_measured_ns.saturating_sub(m.t_capture_ns) / 1000);
        if m.is_valid() {
            self.valid += 1;
            if m.truth.known == 1 && against_truth {
                self.errors.add(m.tilt_x_deg - m.truth.tilt_x_deg, m.tilt_y_deg - m.truth.tilt_y_deg);
            }
        }
    }
}

/// The run's measurements, summed up as they come (the run loop and the
/// final drain alike). Errors against the synthetic truth count only for
/// the first reference: after a re-reference the level is wherever the
/// platform was, and the truth is still against the scene's level.
pub struct Tally {
    errors: ErrorStats,
    valid_but_wrong: u64,
    pipeline_us: Histogram<u64>,
    kinds: [KindStats; 2],
    /// Valid measurements against a later reference (not compared with the truth).
    after_rereference: u64,
    /// Valid measurements against a reference the drill moved on purpose.
    against_moved_reference: u64,
}

impl Default for Tally {
    fn default() -> Self {
        Tally {
            errors: ErrorStats::default(),
            valid_but_wrong: 0,
            pipeline_us: super::new_histogram(),
            kinds: [KindStats::new(), KindStats::new()],
            after_rereference: 0,
            against_moved_reference: 0,
        }
    }
}

impl Tally {
    pub fn note(&mut self, m: &Measurement) {
        self.pipeline_us.saturating_record(m.t_measured_ns.saturating_sub(m.t_capture_ns) / 1000);
        let moved = m.truth.reference_moved == 1;
        let first_reference = m.ref_epoch <= 1;
        self.kinds[(m.kind as usize).min(1)].add(m, first_reference && !moved);
        if !m.is_valid() {
            return;
        }
        if moved {
            self.against_moved_reference += 1;
            return;
        }
        if !first_reference {
            self.after_rereference += 1;
            return;
        }
        let t = m.truth;
        if t.known == 1 {
            let (ex, ey) = (m.tilt_x_deg - t.tilt_x_deg, m.tilt_y_deg - t.tilt_y_deg);
            self.errors.add(ex, ey);
            if ex.abs() > WRONG_DEG || ey.abs() > WRONG_DEG || t.expect_invalid == 1 {
                self.valid_but_wrong += 1;
            }
        }
    }
}

/// What a summary is made of, once the run has ended.
pub struct SummaryInputs<'a> {
    /// The frame source, described.
    pub source: String,
    pub seconds: f64,
    pub frames: FrameCounts,
    /// Every stage's final report.
    pub stages: &'a [StageReport],
    /// Frames the source skipped before capture.
    pub source_skipped: u64,
    pub tally: Tally,
    /// Capture → registers acknowledged by the PLC (the writer's histogram), when a PLC link ran.
    pub e2e_us: Option<&'a Histogram<u64>>,
    pub best_effort: bool,
    pub rt_grants: BTreeMap<String, String>,
    pub tracking: bool,
    pub plc: Option<PlcSummary>,
    pub rereferences: Vec<ReReferenceRecord>,
}

impl Summary {
    pub fn build(i: SummaryInputs) -> Summary {
        let mut stages = BTreeMap::new();
        let mut cpu_total_ns = 0u64;
        let mut cpu_kind_ns = [0u64; 2];
        let mut captured_kind = [0u64; 2];
        for r in i.stages {
            let p = Percentiles::of(&r.service_us);
            cpu_total_ns += r.cpu_ns;
            cpu_kind_ns[0] += r.cpu_by_kind_ns[0];
            cpu_kind_ns[1] += r.cpu_by_kind_ns[1];
            if r.stage == StageId::Capture {
                captured_kind = r.frames_by_kind;
            }
            stages.insert(
                r.stage.name().to_string(),
                StageSummary {
                    p50_us: p.p50,
                    p99_us: p.p99,
                    p999_us: p.p999,
                    max_us: p.max,
                    count: p.count,
                    wait_p99_us: Percentiles::of(&r.wait_us).p99,
                    cpu_ms: r.cpu_ns as f64 / 1e6,
                    cpu_us_per_keyframe: r.cpu_by_kind_ns[0] as f64 / 1e3 / r.frames_by_kind[0].max(1) as f64,
                    cpu_us_per_tracked: r.cpu_by_kind_ns[1] as f64 / 1e3 / r.frames_by_kind[1].max(1) as f64,
                },
            );
        }
        let frames = i.frames;
        let histograms = RunHistograms::from_stage_reports(i.stages, i.e2e_us);
        // CPU per measured frame over its stages, by kind (ms): median and p99.
        let frame_cpu_ms = |k: usize, q: f64| {
            histograms.frame_cpu_us.get(FRAME_KIND_NAMES[k]).map_or(0.0, |h| h.value_at_quantile(q) as f64 / 1e3)
        };
        let Tally { errors, valid_but_wrong, pipeline_us, kinds, after_rereference, against_moved_reference } = i.tally;
        Summary {
            source: i.source,
            seconds: i.seconds,
            source_skipped: i.source_skipped,
            valid_with_truth: errors.count(),
            rms_deg: errors.rms(),
            max_abs_deg: errors.max_abs(),
            mean_abs_deg: errors.mean_abs(),
            valid_but_wrong,
            e2e_us: i.e2e_us.map(Percentiles::of).unwrap_or_default(),
            pipeline_us: Percentiles::of(&pipeline_us),
            fps: frames.captured as f64 / i.seconds.max(1e-9),
            cpu_ms_per_frame: CpuPerFrame {
                mean: cpu_total_ns as f64 / 1e6 / frames.captured.max(1) as f64,
                keyframe: cpu_kind_ns[0] as f64 / 1e6 / captured_kind[0].max(1) as f64,
                tracked: cpu_kind_ns[1] as f64 / 1e6 / captured_kind[1].max(1) as f64,
                keyframe_median: frame_cpu_ms(0, 0.5),
                keyframe_p99: frame_cpu_ms(0, 0.99),
                tracked_median: frame_cpu_ms(1, 0.5),
                tracked_p99: frame_cpu_ms(1, 0.99),
            },
            tracking: i.tracking,
            keyframes_matched: i.stages.iter().map(|r| r.keyframes_measured).sum(),
            keyframes_matched_near_prior: i.stages.iter().map(|r| r.keyframes_guided).sum(),
            frame_kinds: FRAME_KIND_NAMES
                .iter()
                .enumerate()
                .map(|(k, name)| {
                    let st = &kinds[k];
                    let kind = KindSummary {
                        captured: captured_kind[k],
                        measurements: st.measurements,
                        valid: st.valid,
                        rms_deg: st.errors.rms(),
                        max_abs_deg: st.errors.max_abs(),
                        pipeline_us: Percentiles::of(&st.latency),
                        cpu_ms_per_frame: cpu_kind_ns[k] as f64 / 1e6 / captured_kind[k].max(1) as f64,
                        cpu_ms_median: frame_cpu_ms(k, 0.5),
                    };
                    (name.to_string(), kind)
                })
                .collect(),
            frames,
            best_effort: i.best_effort,
            rt_grants: i.rt_grants,
            stages,
            plc: i.plc,
            rereferences: i.rereferences,
            valid_after_rereference: after_rereference,
            valid_against_moved_reference: against_moved_reference,
            histograms,
        }
    }

    /// What the latency report says about the run besides its histograms.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            source: self.source.clone(),
            frames: self.frames.clone(),
            best_effort: self.best_effort,
            rt_grants: self.rt_grants.clone(),
        }
    }

    /// The human summary printed at the end of a run.
    pub fn print(&self) {
        let f = &self.frames;
        println!();
        println!("== tiltcam summary: {} for {:.1} s", self.source, self.seconds);
        println!(
            "frames    captured {}  measured {}  dropped {} {:?}  (accounted: {})",
            f.captured,
            f.measured,
            f.dropped_total(),
            f.dropped,
            if f.balanced() { "exact" } else { "MISMATCH" }
        );
        if self.source_skipped > 0 {
            println!("          the source skipped {} frames before capture (we were late)", self.source_skipped);
        }
        println!("accuracy  rms x {:.4}°  y {:.4}°   max |err| x {:.4}°  y {:.4}°   over {} valid frames, valid-but-wrong {}",
            self.rms_deg.tilt_x, self.rms_deg.tilt_y, self.max_abs_deg.tilt_x, self.max_abs_deg.tilt_y, self.valid_with_truth, self.valid_but_wrong);
        if self.valid_after_rereference > 0 {
            println!("          {} valid frames after a re-reference are not compared with the truth (it stays against the scene's level)", self.valid_after_rereference);
        }
        if self.valid_against_moved_reference > 0 {
            println!("          {} valid frames against the fault drill's wrong reference are not compared with the truth (its own mistake)", self.valid_against_moved_reference);
        }
        for r in &self.rereferences {
            println!(
                "reference {} ({}, asked by {}): {}",
                if r.ok { "re-referenced" } else { "NOT re-referenced" },
                r.request,
                r.asked_by,
                r.message
            );
        }
        let e = &self.e2e_us;
        println!(
            "latency   capture→PLC ack  p50 {} µs  p99 {} µs  p99.9 {} µs  max {} µs ({} writes)",
            e.p50, e.p99, e.p999, e.max, e.count
        );
        let p = &self.pipeline_us;
        println!("          capture→pose     p50 {} µs  p99 {} µs  max {} µs", p.p50, p.p99, p.max);
        for (name, s) in &self.stages {
            println!(
                "  {:<10} p50 {:>6} µs  p99 {:>6} µs  max {:>6} µs  queue p99 {:>6} µs  cpu {:>8.1} ms  per keyframe {:>6.0} µs  per tracked {:>5.0} µs",
                name, s.p50_us, s.p99_us, s.max_us, s.wait_p99_us, s.cpu_ms, s.cpu_us_per_keyframe, s.cpu_us_per_tracked
            );
        }
        let c = &self.cpu_ms_per_frame;
        println!(
            "rate      {:.1} fps, {:.2} ms CPU per frame (pipeline threads; keyframe {:.2} ms, tracked {:.2} ms)",
            self.fps, c.mean, c.keyframe, c.tracked
        );
        println!(
            "cpu       per measured frame over its stages: keyframe median {:.2} ms (p99 {:.2}), tracked median {:.2} ms (p99 {:.2})",
            c.keyframe_median, c.keyframe_p99, c.tracked_median, c.tracked_p99
        );
        println!("kinds     tracking {}", if self.tracking { "on" } else { "off (ORB + matching on every frame)" });
        println!(
            "          {} of {} keyframes matched near the prior pose, the rest in the motion envelope",
            self.keyframes_matched_near_prior, self.keyframes_matched
        );
        for (name, k) in &self.frame_kinds {
            println!(
                "  {:<9} captured {:>6}  measured {:>6} valid {:>6}  rms x {:.4}° y {:.4}°  capture→pose p50 {} µs p99 {} µs  cpu {:.2} ms/frame (median {:.2})",
                name, k.captured, k.measurements, k.valid, k.rms_deg.tilt_x, k.rms_deg.tilt_y, k.pipeline_us.p50, k.pipeline_us.p99, k.cpu_ms_per_frame, k.cpu_ms_median
            );
        }
        if let Some(plc) = &self.plc {
            println!(
                "plc       {} {}: {} writes, {} timeouts, {} errors, {} reconnects, heartbeat {}",
                plc.mode, plc.addr, plc.writes, plc.timeouts, plc.errors, plc.reconnects, plc.last_heartbeat
            );
            if let Some(r) = &plc.received {
                println!(
                    "          the PLC holds frame {} tilt ({:.3}°, {:.3}°) valid={} heartbeat {} after {} writes",
                    r.frame_seq, r.tilt_x_deg, r.tilt_y_deg, r.valid, r.heartbeat, r.writes_received
                );
            }
        }
        println!(
            "real-time {}",
            if self.best_effort {
                "BEST-EFFORT (some request refused, see rt_grants)"
            } else {
                "granted as configured"
            }
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};

    fn measurement(seq: u64, kind: u8, epoch: u32, measured: (f64, f64), truth: (f64, f64)) -> Measurement {
        let mut m = Measurement {
            seq,
            kind,
            ref_epoch: epoch,
            valid: 1,
            tilt_x_deg: measured.0,
            tilt_y_deg: measured.1,
            t_capture_ns: 1_000_000,
            t_measured_ns: 3_000_000,
            ..Default::default()
        };
        m.truth.known = 1;
        m.truth.tilt_x_deg = truth.0;
        m.truth.tilt_y_deg = truth.1;
        m
    }

    #[test]
    fn the_tally_counts_errors_against_the_first_reference_only() {
        let mut t = Tally::default();
        t.note(&measurement(1, FRAME_KIND_KEYFRAME, 1, (1.01, 0.0), (1.0, 0.0)));
        t.note(&measurement(2, FRAME_KIND_TRACKED, 1, (2.0, 0.0), (1.0, 0.0)));
        // After a re-reference the level moved: counted, not compared.
        t.note(&measurement(3, FRAME_KIND_TRACKED, 2, (0.0, 0.0), (5.0, 0.0)));
        // Against the drill's wrong reference (taught at +5° on purpose): counted apart, even at epoch 1.
        let mut moved = measurement(4, FRAME_KIND_TRACKED, 1, (0.0, 0.0), (5.0, 0.0));
        moved.truth.reference_moved = 1;
        t.note(&moved);
        let s = Summary::build(SummaryInputs {
            source: "unit test".into(),
            seconds: 1.0,
            frames: FrameCounts { captured: 3, measured: 3, ..Default::default() },
            stages: &[],
            source_skipped: 0,
            tally: t,
            e2e_us: None,
            best_effort: false,
            rt_grants: BTreeMap::new(),
            tracking: true,
            plc: None,
            rereferences: Vec::new(),
        });
        assert_eq!(s.valid_with_truth, 2);
        assert_eq!(s.valid_but_wrong, 1, "the tracked frame off by 1°");
        assert_eq!(s.valid_after_rereference, 1);
        assert_eq!(s.valid_against_moved_reference, 1);
        assert!((s.max_abs_deg.tilt_x - 1.0).abs() < 1e-9, "{:?}", s.max_abs_deg);
        assert_eq!(s.frame_kinds["keyframe"].measurements, 1);
        assert_eq!(s.frame_kinds["tracked"].measurements, 3);
        assert_eq!(s.pipeline_us.count, 4);
        assert_eq!(s.fps, 3.0);
    }
}
