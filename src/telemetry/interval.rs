//! Interval histograms from a stage thread to the reporter, with no
//! allocation and no lock in the stage loop.
//!
//! Each stage owns an [`IntervalRecorder`]: the histograms it records into
//! for the current interval (`data()`), and a share of one exchange cell that
//! holds a second, pre-allocated set. The reporter owns the matching
//! [`IntervalCollector`]. One atomic says who may touch the cell:
//!
//! ```text
//!   IDLE ──request()──► REQUESTED ──poll() (stage: swap)──► READY ──take() (reporter: read, reset)──► IDLE
//! ```
//!
//! * `poll(now)` (stage loop, once per frame and when idle) is one acquire
//!   load; on a request it swaps its active set with the cell's spare
//!   (`mem::swap` of the histograms' headers: no copy, no allocation), stamps
//!   the interval's start and end, and publishes READY.
//! * `take(f)` (reporter) reads the finished interval, resets it (counts
//!   zeroed, memory kept) and gives it back as the next spare.
//!
//! The stage never waits: when the reporter is slow the cell stays READY and
//! the stage simply keeps recording into its active set (that interval gets
//! longer). The interval boundaries are the stage's own swap times.
//!
//! # One run's hand-over points: [`RunIntervals`]
//!
//! A pipeline makes one [`RunIntervals`] when it starts (it lives in
//! `stages::Shared`): a recorder/collector pair per stage and one for end to
//! end, all allocated then. Each stage thread takes its recorder once, before
//! its loop ([`RunIntervals::take_stage_recorder`]), the PLC writer takes the
//! end-to-end one, and the report thread takes the collectors of the
//! stages that run ([`RunIntervals::take_stage_collectors`],
//! [`RunIntervals::take_e2e_collector`], then `Reporter::add_collectors`). The
//! mutex inside guards those one-time takes only; the loops never touch it.
//!
//! In the stage loop: [`IntervalRecorder::record_wait`] next to the
//! cumulative queue-wait record, [`IntervalRecorder::record_service`] next to
//! the cumulative service-time record (it also hands the interval over when
//! asked). The cumulative histograms stay as they are: the summary and the
//! final report use them, and the final report logs what they hold beyond
//! the handed-over intervals as the last interval, so the log adds up.

use crate::messages::{StageId, STAGE_COUNT};
use hdrhistogram::Histogram;
use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What one interval holds. `reset` must keep the memory (no deallocation).
pub trait IntervalData: Send {
    fn reset(&mut self);
}

impl IntervalData for Histogram<u64> {
    fn reset(&mut self) {
        Histogram::reset(self);
    }
}

/// A stage's interval: service time and queue wait (µs), frames served.
#[derive(Debug, Clone)]
pub struct StageInterval {
    pub service_us: Histogram<u64>,
    pub wait_us: Histogram<u64>,
    pub frames: u64,
}

impl StageInterval {
    pub fn new() -> Self {
        StageInterval {
            service_us: crate::telemetry::new_histogram(),
            wait_us: crate::telemetry::new_histogram(),
            frames: 0,
        }
    }
}

impl Default for StageInterval {
    fn default() -> Self {
        Self::new()
    }
}

impl IntervalData for StageInterval {
    fn reset(&mut self) {
        self.service_us.reset();
        self.wait_us.reset();
        self.frames = 0;
    }
}

const IDLE: u8 = 0;
const REQUESTED: u8 = 1;
const READY: u8 = 2;

struct Slot<T> {
    data: T,
    start_ns: u64,
    end_ns: u64,
}

struct Exchange<T> {
    state: AtomicU8,
    slot: UnsafeCell<Slot<T>>,
}

// SAFETY: the slot is touched only by the side the state gives it to: the
// stage in REQUESTED, the reporter in READY (and nobody in IDLE); each hands
// it over with a release store that the other side's acquire load sees.
unsafe impl<T: Send> Sync for Exchange<T> {}

/// The stage's side: record into `data()`, call `poll(now)` every loop.
pub struct IntervalRecorder<T> {
    active: T,
    start_ns: u64,
    x: Arc<Exchange<T>>,
}

/// The reporter's side.
pub struct IntervalCollector<T> {
    x: Arc<Exchange<T>>,
}

/// A recorder/collector pair; `active` and `spare` must be alike (same
/// histogram bounds), both allocated now, never in the loop. `now_ns` starts
/// the first interval.
pub fn interval_pair<T: IntervalData>(
    active: T,
    mut spare: T,
    now_ns: u64,
) -> (IntervalRecorder<T>, IntervalCollector<T>) {
    spare.reset();
    let x = Arc::new(Exchange {
        state: AtomicU8::new(IDLE),
        slot: UnsafeCell::new(Slot { data: spare, start_ns: now_ns, end_ns: now_ns }),
    });
    (IntervalRecorder { active, start_ns: now_ns, x: x.clone() }, IntervalCollector { x })
}

/// A pair for one stage: two [`StageInterval`]s.
pub fn stage_interval_pair(now_ns: u64) -> (IntervalRecorder<StageInterval>, IntervalCollector<StageInterval>) {
    interval_pair(StageInterval::new(), StageInterval::new(), now_ns)
}

// Debug without the histograms (they are large): where the interval stands.
impl<T> std::fmt::Debug for IntervalRecorder<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IntervalRecorder")
            .field("interval_start_ns", &self.start_ns)
            .field("state", &self.x.state.load(Ordering::Relaxed))
            .finish()
    }
}

impl<T> std::fmt::Debug for IntervalCollector<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IntervalCollector").field("state", &self.x.state.load(Ordering::Relaxed)).finish()
    }
}

impl<T: IntervalData> IntervalRecorder<T> {
    /// The current interval's data, to record into.
    #[inline]
    pub fn data(&mut self) -> &mut T {
        &mut self.active
    }

    /// Hand the current interval over if the reporter asked for it. Returns
    /// true when it did. Never blocks, never allocates.
    #[inline]
    pub fn poll(&mut self, now_ns: u64) -> bool {
        if self.x.state.load(Ordering::Acquire) != REQUESTED {
            return false;
        }
        // SAFETY: in REQUESTED only this side touches the slot (see Exchange).
        let slot = unsafe { &mut *self.x.slot.get() };
        std::mem::swap(&mut slot.data, &mut self.active);
        slot.start_ns = self.start_ns;
        slot.end_ns = now_ns;
        self.start_ns = now_ns;
        self.x.state.store(READY, Ordering::Release);
        true
    }

    /// Start of the interval being recorded (monotonic ns).
    pub fn interval_start_ns(&self) -> u64 {
        self.start_ns
    }
}

impl<T: IntervalData> IntervalCollector<T> {
    /// Ask the stage for its interval (no effect when already asked or when
    /// the previous one waits to be taken).
    pub fn request(&self) {
        let _ = self.x.state.compare_exchange(IDLE, REQUESTED, Ordering::AcqRel, Ordering::Acquire);
    }

    pub fn is_ready(&self) -> bool {
        self.x.state.load(Ordering::Acquire) == READY
    }

    /// Read a finished interval (`f(data, start_ns, end_ns)`), then reset it
    /// and give it back as the stage's next spare. None when none is ready.
    pub fn take<R>(&self, f: impl FnOnce(&T, u64, u64) -> R) -> Option<R> {
        if self.x.state.load(Ordering::Acquire) != READY {
            return None;
        }
        // SAFETY: in READY only this side touches the slot (see Exchange).
        let slot = unsafe { &mut *self.x.slot.get() };
        let r = f(&slot.data, slot.start_ns, slot.end_ns);
        slot.data.reset();
        self.x.state.store(IDLE, Ordering::Release);
        Some(r)
    }

    /// Request, wait up to `timeout` for the stage to hand over (sleeping
    /// 1 ms between looks: this is the reporter's thread), and take it.
    pub fn request_and_take<R>(&self, timeout: Duration, f: impl FnOnce(&T, u64, u64) -> R) -> Option<R> {
        self.request();
        let t0 = Instant::now();
        while !self.is_ready() {
            if t0.elapsed() >= timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.take(f)
    }
}

impl IntervalRecorder<StageInterval> {
    /// A queue wait (µs) into the current interval.
    #[inline]
    pub fn record_wait(&mut self, us: u64) {
        self.active.wait_us.saturating_record(us);
    }

    /// A frame's service time (µs) into the current interval, then the
    /// hand-over if the reporter asked for it (`now_ns`: the departure).
    #[inline]
    pub fn record_service(&mut self, us: u64, now_ns: u64) {
        self.active.service_us.saturating_record(us);
        self.active.frames += 1;
        self.poll(now_ns);
    }
}

impl IntervalRecorder<Histogram<u64>> {
    /// An end-to-end latency (µs) into the current interval, then the
    /// hand-over if the reporter asked for it.
    #[inline]
    pub fn record(&mut self, us: u64, now_ns: u64) {
        self.active.saturating_record(us);
        self.poll(now_ns);
    }
}

type Pair<T> = (Option<IntervalRecorder<T>>, Option<IntervalCollector<T>>);

/// The interval hand-over points of one pipeline run (see the module docs):
/// one pair per stage (`STAGE_*` index) and one for end to end.
pub struct RunIntervals {
    stages: Mutex<Vec<Pair<StageInterval>>>,
    e2e: Mutex<Pair<Histogram<u64>>>,
    /// The same stage values, readable at any time (`/metrics`): every
    /// stage records into it beside its own histograms.
    pub live: Arc<crate::telemetry::live::LiveLatency>,
}

impl RunIntervals {
    /// All pairs, allocated now; `now_ns` (monotonic) starts every first interval.
    pub fn new(now_ns: u64) -> Self {
        let stages = (0..STAGE_COUNT)
            .map(|_| {
                let (r, c) = stage_interval_pair(now_ns);
                (Some(r), Some(c))
            })
            .collect();
        let (r, c) = interval_pair(crate::telemetry::new_histogram(), crate::telemetry::new_histogram(), now_ns);
        RunIntervals { stages: Mutex::new(stages), e2e: Mutex::new((Some(r), Some(c))), live: Default::default() }
    }

    /// Stage `stage`'s recorder, for its thread (once; None afterwards or
    /// for an unknown stage).
    pub fn take_stage_recorder(&self, stage: StageId) -> Option<IntervalRecorder<StageInterval>> {
        self.stages.lock().unwrap_or_else(|e| e.into_inner()).get_mut(stage.index()).and_then(|p| p.0.take())
    }

    /// The end-to-end recorder, for the PLC writer (once).
    pub fn take_e2e_recorder(&self) -> Option<IntervalRecorder<Histogram<u64>>> {
        self.e2e.lock().unwrap_or_else(|e| e.into_inner()).0.take()
    }

    /// The collectors of `stages` (the stages the pipeline runs), for the reporter (each once). Their recorders may
    /// be taken before or after: a stage thread takes its own when it
    /// starts.
    pub fn take_stage_collectors(&self, stages: &[StageId]) -> Vec<(StageId, IntervalCollector<StageInterval>)> {
        let mut t = self.stages.lock().unwrap_or_else(|e| e.into_inner());
        stages.iter().filter_map(|&s| t.get_mut(s.index()).and_then(|p| p.1.take()).map(|c| (s, c))).collect()
    }

    /// The end-to-end collector, for the reporter (once).
    pub fn take_e2e_collector(&self) -> Option<IntervalCollector<Histogram<u64>>> {
        self.e2e.lock().unwrap_or_else(|e| e.into_inner()).1.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicBool;

    #[test]
    fn state_machine_single_thread() {
        let (mut rec, col) = stage_interval_pair(100);
        rec.data().service_us.record(5).unwrap();
        assert!(!rec.poll(150), "nothing requested yet");
        assert!(col.take(|_, _, _| ()).is_none());
        col.request();
        rec.data().service_us.record(6).unwrap();
        assert!(rec.poll(200));
        // The stage now records into the (empty) spare.
        assert_eq!(rec.data().service_us.len(), 0);
        rec.data().service_us.record(7).unwrap();
        col.request(); // READY: a second request must not hand the slot back to the stage
        assert!(!rec.poll(250));
        let (n, start, end) = col.take(|d, s, e| (d.service_us.len(), s, e)).unwrap();
        assert_eq!((n, start, end), (2, 100, 200));
        assert!(col.take(|_, _, _| ()).is_none());
        col.request();
        assert!(rec.poll(300));
        let (n, max, start, end) = col.take(|d, s, e| (d.service_us.len(), d.service_us.max(), s, e)).unwrap();
        assert_eq!((n, max, start, end), (1, 7, 200, 300));
    }

    /// A real stage thread records 200 000 values while a reporter thread
    /// collects intervals every few ms: nothing is lost or counted twice, and
    /// the intervals tile the stage's time without gaps.
    #[test]
    fn threads_hand_over_every_value_exactly_once() {
        const N: u64 = 200_000;
        let (mut rec, col) = stage_interval_pair(0);
        let stop = Arc::new(AtomicBool::new(false));
        let stage = std::thread::spawn(move || {
            for i in 1..=N {
                let d = rec.data();
                d.service_us.saturating_record(i % 5000 + 1);
                d.wait_us.saturating_record(i % 7 + 1);
                d.frames += 1;
                rec.poll(i);
                if i % 2000 == 0 {
                    std::thread::sleep(Duration::from_millis(1)); // a stage that waits for frames
                }
            }
            rec
        });
        let reporter = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut total = crate::telemetry::new_histogram();
                let mut frames = 0u64;
                let mut intervals: Vec<(u64, u64)> = Vec::new();
                loop {
                    let done = stop.load(Ordering::Acquire);
                    if let Some((s, e)) = col.request_and_take(Duration::from_millis(50), |d, s, e| {
                        total.add(&d.service_us).unwrap();
                        frames += d.frames;
                        assert_eq!(d.frames, d.wait_us.len());
                        (s, e)
                    }) {
                        intervals.push((s, e));
                    }
                    if done {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(2));
                }
                (total, frames, intervals, col)
            })
        };
        let mut rec = stage.join().unwrap();
        stop.store(true, Ordering::Release);
        let (mut total, mut frames, intervals, col) = reporter.join().unwrap();
        // Whatever was handed over after the reporter's last look, and the stage's active rest.
        col.take(|d, _, _| {
            total.add(&d.service_us).unwrap();
            frames += d.frames;
        });
        total.add(&rec.data().service_us).unwrap();
        frames += rec.data().frames;
        assert_eq!(frames, N);
        let mut expected = crate::telemetry::new_histogram();
        for i in 1..=N {
            expected.saturating_record(i % 5000 + 1);
        }
        assert_eq!(total, expected);
        assert!(
            intervals.len() >= 2,
            "the reporter should have collected intervals while the stage ran: {}",
            intervals.len()
        );
        for w in intervals.windows(2) {
            assert_eq!(w[0].1, w[1].0, "intervals must tile: {:?}", w);
        }
    }

    #[test]
    fn run_intervals_hand_each_side_out_once() {
        let t = RunIntervals::new(5);
        let mut rec = t.take_stage_recorder(StageId::Orb).expect("the ORB stage's recorder");
        assert!(t.take_stage_recorder(StageId::Orb).is_none(), "a recorder is handed out once");
        let mut e2e = t.take_e2e_recorder().unwrap();
        assert!(t.take_e2e_recorder().is_none());
        let cols = t.take_stage_collectors(&[StageId::Capture, StageId::Orb]);
        assert_eq!(
            cols.iter().map(|c| c.0).collect::<Vec<_>>(),
            [StageId::Capture, StageId::Orb],
            "the stages asked for"
        );
        assert!(t.take_stage_collectors(&[StageId::Orb]).is_empty(), "a collector is handed out once");
        let e2e_col = t.take_e2e_collector();
        assert!(t.take_e2e_collector().is_none());
        let (_, col) = cols.into_iter().find(|c| c.0 == StageId::Orb).unwrap();
        let e2e_col = e2e_col.unwrap();
        rec.record_wait(3);
        rec.record_service(40, 10);
        col.request();
        e2e_col.request();
        rec.record_service(50, 20); // hands over (40, 50) and the wait
        e2e.record(900, 30);
        let got = col.take(|d, s, e| (d.frames, d.service_us.len(), d.wait_us.len(), s, e)).unwrap();
        assert_eq!(got, (2, 2, 1, 5, 20));
        assert_eq!(e2e_col.take(|d, s, e| (d.len(), d.max(), s, e)).unwrap(), (1, 900, 5, 30));
    }
}
