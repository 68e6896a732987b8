//! Each stage's own latency record: service time and queue wait in HDR
//! histograms, CPU time by frame kind, and the interval histograms of the
//! periodic reports. A stage thread owns its `StageReport` and feeds it;
//! recording never allocates.

use crate::messages::{FrameHeader, StageId};
use crate::rt::clock::monotonic_ns;
use hdrhistogram::Histogram;

/// Latency of one stage: service time (in → out) and queue wait (previous
/// stage out → this stage in), in µs. Histograms are created once; recording
/// never allocates (values beyond the range saturate).
pub struct StageReport {
    pub stage: StageId,
    pub service_us: Histogram<u64>,
    pub wait_us: Histogram<u64>,
    pub frames: u64,
    /// Process CPU time this thread spent in its loop, ns.
    pub cpu_ns: u64,
    /// Frames handled and thread CPU spent on them, by FRAME_KIND_* (keyframe, tracked).
    pub frames_by_kind: [u64; 2],
    pub cpu_by_kind_ns: [u64; 2],
    /// The same values for the periodic reports, handed over per interval.
    pub interval: Option<super::interval::IntervalRecorder<super::interval::StageInterval>>,
    /// Thread CPU time when the frame in hand arrived (`arrive`), ns.
    cpu_mark_ns: u64,
    /// The last stage only (`with_frame_cpu`): each measured frame's CPU
    /// time over every stage (µs), by FRAME_KIND_* — what a frame costs,
    /// where `cpu_by_kind_ns` / frames is only a mean.
    pub frame_cpu_us: Option<[Histogram<u64>; 2]>,
    /// The match stage: keyframes matched, and those matched near a prior pose.
    pub keyframes_measured: u64,
    pub keyframes_guided: u64,
    /// The run's live histograms (`/metrics`), attached with the intervals.
    live: Option<std::sync::Arc<super::live::LiveLatency>>,
}

pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000, 3).expect("valid histogram bounds")
}

impl StageReport {
    pub fn new(stage: StageId) -> Self {
        StageReport {
            stage,
            service_us: new_histogram(),
            wait_us: new_histogram(),
            frames: 0,
            cpu_ns: 0,
            frames_by_kind: [0; 2],
            cpu_by_kind_ns: [0; 2],
            interval: None,
            cpu_mark_ns: 0,
            frame_cpu_us: None,
            keyframes_measured: 0,
            keyframes_guided: 0,
            live: None,
        }
    }

    /// A keyframe matched (by the match stage); `guided`: near a prior pose.
    pub fn count_keyframe(&mut self, guided: bool) {
        self.keyframes_measured += 1;
        self.keyframes_guided += guided as u64;
    }

    /// Also record each frame's CPU over all stages (the pose stage, where frames end).
    pub fn with_frame_cpu(mut self) -> Self {
        self.frame_cpu_us = Some([new_histogram(), new_histogram()]);
        self
    }

    /// Record a finished frame's CPU over all stages (`FrameHeader::cpu_ns`).
    pub fn record_frame_cpu(&mut self, hdr: &FrameHeader) {
        if let Some(h) = &mut self.frame_cpu_us {
            h[(hdr.kind as usize).min(1)].saturating_record((hdr.cpu_ns / 1000).max(1));
        }
        if let Some(live) = &self.live {
            live.frame_cpu[(hdr.kind as usize).min(1)].record(hdr.cpu_ns / 1000);
        }
    }

    /// Also record into this run's interval histograms (periodic reports)
    /// and its live ones (`/metrics`).
    pub fn with_intervals(mut self, intervals: &super::interval::RunIntervals) -> Self {
        self.interval = intervals.take_stage_recorder(self.stage);
        self.live = Some(intervals.live.clone());
        self
    }

    /// A frame's service time (µs), departing at `now_ns`.
    pub fn record_service(&mut self, us: u64, now_ns: u64) {
        self.service_us.saturating_record(us);
        self.frames += 1;
        if let Some(i) = &mut self.interval {
            i.record_service(us, now_ns);
        }
        if let Some(live) = &self.live {
            live.stage_service[self.stage].record(us);
        }
    }

    /// Attribute the thread CPU since `cpu0_ns` (`current_thread_cpu_time_ns()`
    /// taken when the frame arrived) to a frame of `kind`.
    pub fn charge(&mut self, kind: u8, cpu0_ns: u64) {
        let k = (kind as usize).min(1);
        self.frames_by_kind[k] += 1;
        self.cpu_by_kind_ns[k] += crate::rt::thread::current_thread_cpu_time_ns().saturating_sub(cpu0_ns);
    }

    /// The report at the end of the stage loop, with the thread's CPU time.
    pub fn closed(mut self) -> Self {
        self.cpu_ns = crate::rt::thread::current_thread_cpu_time_ns();
        self
    }

    /// Stamp arrival; returns the arrival time. `prev` = upstream stage index.
    pub fn arrive(&mut self, hdr: &mut FrameHeader, prev: StageId) -> u64 {
        self.cpu_mark_ns = crate::rt::thread::current_thread_cpu_time_ns();
        let now = monotonic_ns();
        hdr.stamps.t_in[self.stage] = now;
        let sent = hdr.stamps.t_out[prev];
        if sent != 0 {
            let us = now.saturating_sub(sent) / 1000;
            self.wait_us.saturating_record(us);
            if let Some(i) = &mut self.interval {
                i.record_wait(us);
            }
        }
        now
    }

    /// Stamp departure.
    pub fn depart(&mut self, hdr: &mut FrameHeader) {
        hdr.cpu_ns += crate::rt::thread::current_thread_cpu_time_ns().saturating_sub(self.cpu_mark_ns);
        let now = monotonic_ns();
        hdr.stamps.t_out[self.stage] = now;
        self.record_service(now.saturating_sub(hdr.stamps.t_in[self.stage]) / 1000, now);
    }
}
