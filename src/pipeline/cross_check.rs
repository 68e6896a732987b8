//! The classifier's cross-check thread (`[classifier] model`): off the
//! hard-real-time path. It runs at SCHED_OTHER `NICE` steps below the
//! process's other helper threads, kept off the cores the stages are pinned to when the host has
//! others, and takes frames from a latest-value slot the capture stage fills
//! at most `rate_hz` times a second (`telemetry::check_frames`), so no stage
//! ever waits for it. Per frame it waits for that frame's measurement (the
//! pose stage hands it over through the same slots), classifies the frame
//! and compares (`measure::classify::cross_check`);
//! the supervisor reads the streaks and raises alarm 32.

use super::error::PipelineError;
use crate::camera::CameraModel;
use crate::measure::classify::classifier::{Classifier, ClassifierModel};
use crate::measure::classify::cross_check::{CrossCheckCounters, CrossCheckReport, CrossChecker};
use crate::messages::Measurement;
use crate::rt::clock::monotonic_ns;
use crate::stages::Shared;
use crate::telemetry::check_frames::CheckFrames;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Nice steps below the process's own: below every other helper thread.
const NICE: i32 = 10;
/// How long a frame waits for its measurement before it counts as unmeasured.
const MEASUREMENT_WAIT_NS: u64 = 1_000_000_000;
/// How often the thread looks for a frame or a measurement while it waits.
const POLL: Duration = Duration::from_millis(2);

/// What the cross-check is started with.
#[derive(Debug, Clone)]
pub struct CrossCheckSpec {
    pub model: ClassifierModel,
    /// Where it was read from (for messages).
    pub model_dir: PathBuf,
    pub rate_hz: f64,
}

/// The running cross-check.
pub struct CrossCheck {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<()>,
    counters: Arc<CrossCheckCounters>,
}

impl CrossCheck {
    /// Build the classifier for `camera` (refused when the model was trained
    /// for another) and start the thread; the capture stage offers frames from now on.
    pub fn start(
        spec: CrossCheckSpec,
        camera: &CameraModel,
        shared: &Arc<Shared>,
        rt_cores: Vec<usize>,
    ) -> Result<Self, PipelineError> {
        if !spec.model.info.classes.iter().any(|c| crate::measure::classify::class_tilt(c).is_some()) {
            return Err(PipelineError::NoTiltClass { model: spec.model_dir });
        }
        let classifier = Classifier::new(spec.model, camera)
            .map_err(|source| PipelineError::Classifier { model: spec.model_dir.clone(), source })?;
        let counters = Arc::new(CrossCheckCounters::default());
        let mut checker = CrossChecker::new(classifier, counters.clone());
        let interval_ns = (1e9 / spec.rate_hz) as u64;
        let frames = shared.handoffs.check.clone();
        frames.enable(camera.width, camera.height, interval_ns);
        let stop = Arc::new(AtomicBool::new(false));
        let stopping = stop.clone();
        let mut frame = vec![0u8; (camera.width * camera.height) as usize];
        let thread = std::thread::Builder::new()
            .name("cross-check".into())
            .spawn(move || {
                lower_priority(&rt_cores);
                while !stopping.load(Ordering::Relaxed) {
                    let Some((seq, t_capture_ns)) = frames.take_image(|img| {
                        let n = img.pixels.len().min(frame.len());
                        frame[..n].copy_from_slice(&img.pixels[..n]);
                        (img.seq, img.t_capture_ns)
                    }) else {
                        std::thread::sleep(POLL);
                        continue;
                    };
                    let measured = measurement_of(&frames, seq, &stopping);
                    if let Err(e) = checker.check(&frame, measured.as_ref()) {
                        tracing::warn!("cross-check: frame {seq} not classified: {e}");
                    }
                    // Nothing new comes before the next frame is due.
                    let due = t_capture_ns + interval_ns;
                    let now = monotonic_ns();
                    if due > now + POLL.as_nanos() as u64 {
                        std::thread::sleep(Duration::from_nanos(due - now - POLL.as_nanos() as u64));
                    }
                }
            })
            .map_err(|source| PipelineError::Spawn { thread: "cross-check", source })?;
        Ok(CrossCheck { stop, thread, counters })
    }

    /// What the supervisor reads (alarm 32).
    pub fn counters(&self) -> &Arc<CrossCheckCounters> {
        &self.counters
    }

    /// End the thread (after the check in progress); its counters.
    pub fn stop(self) -> CrossCheckReport {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.thread.join();
        self.counters.report()
    }
}

/// The measurement of frame `seq`, as the pose stage hands it over. None
/// when none came in time (the frame was dropped unmeasured).
fn measurement_of(frames: &CheckFrames, seq: u64, stop: &AtomicBool) -> Option<Measurement> {
    let give_up = monotonic_ns() + MEASUREMENT_WAIT_NS;
    while monotonic_ns() < give_up && !stop.load(Ordering::Relaxed) {
        if let Some(m) = frames.measurement_of(seq) {
            return Some(m);
        }
        std::thread::sleep(POLL);
    }
    None
}

/// Off the stages' cores when there are others, and `NICE` below the
/// process's other helper threads (the synthetic camera's renderer, the web).
fn lower_priority(rt_cores: &[usize]) {
    if crate::rt::thread::keep_off_cores(rt_cores).is_none() && !rt_cores.is_empty() {
        tracing::info!("cross-check: every core runs a stage; the cross-check shares them, {NICE} nice steps lower");
    }
    // SAFETY: getpriority / setpriority on this thread's own id (Linux: a thread's nice value is its own).
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        let now = libc::getpriority(libc::PRIO_PROCESS, tid);
        if libc::setpriority(libc::PRIO_PROCESS, tid, (now + NICE).min(19)) != 0 {
            tracing::warn!("cross-check: setpriority refused: {}", std::io::Error::last_os_error());
        }
    }
}
