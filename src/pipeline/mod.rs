//! Wiring the appliance: one pinned thread per stage, linked by iceoryx2
//! services, started together and drained in order on stop.

use crate::camera::CameraModel;
use crate::measure::chain::VisionConfig;
use crate::measure::pose::PoseSolver;
use crate::messages::StageId;
use crate::reference::ReferenceKeyframe;
use crate::rt::channel::{self, Links};
use crate::rt::thread::{spawn_stage, RtGrant, RtPolicy, StageThread, ThreadSpec};
use crate::source::FrameSource;
use crate::stages::capture::SourceEvents;
use crate::stages::{self, Budgets, ReferenceHandoffs, Shared, StageReport};
use crate::telemetry::FrameCounts;
use anyhow::{anyhow, Result};
use serde::Deserialize;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Barrier};

/// `[threads.*]` of rt-config: where each stage runs and at what priority.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ThreadsConfig {
    pub capture: ThreadSpec,
    pub undistort: ThreadSpec,
    pub orb: ThreadSpec,
    #[serde(rename = "match")]
    pub matcher: ThreadSpec,
    pub pose: ThreadSpec,
    pub track: ThreadSpec,
    pub plc_writer: ThreadSpec,
    /// The watchdog: light, but it must run on time to raise an alarm within two periods.
    pub supervisor: ThreadSpec,
}

pub struct PipelineSpec {
    /// Name space of this appliance's shared-memory links (unique per run in tests).
    pub instance: String,
    pub camera: CameraModel,
    pub vision: VisionConfig,
    pub threads: ThreadsConfig,
    pub rt_policy: RtPolicy,
    pub budgets: Budgets,
}

enum StageOutput {
    Capture(StageReport, SourceEvents),
    Stage(StageReport),
}

/// A running pipeline.
pub struct Running {
    shared: Arc<Shared>,
    threads: Vec<StageThread<Result<StageOutput>>>,
    references: Arc<ReferenceControl>,
}

/// Swapping the reference of the running pipeline (re-reference), from any
/// non-real-time thread.
pub struct ReferenceControl {
    shared: Arc<Shared>,
    handoffs: Arc<ReferenceHandoffs>,
    /// What a new reference's stage state is built from.
    camera: CameraModel,
    vision: VisionConfig,
    /// The reference new frames are measured against (the newest installed).
    current: std::sync::Mutex<Arc<ReferenceKeyframe>>,
    /// One swap at a time.
    swapping: std::sync::Mutex<()>,
}

/// Why `Running::install_reference` did not install.
#[derive(Debug, thiserror::Error)]
pub enum InstallError {
    #[error("a re-reference is still being taken up by the stages: try again in a moment")]
    Busy,
    #[error("the new reference is for {got_w}x{got_h} images, the camera delivers {want_w}x{want_h}")]
    WrongSize { got_w: u32, got_h: u32, want_w: u32, want_h: u32 },
    #[error("building the stages' state for the new reference: {0:#}")]
    Build(anyhow::Error),
}

/// Everything the pipeline measured about itself, after it drained.
pub struct PipelineReport {
    pub frames: FrameCounts,
    pub stages: Vec<StageReport>,
    pub source_events: SourceEvents,
    pub grants: Vec<(String, RtGrant)>,
    /// Some real-time request was refused and the pipeline ran anyway.
    pub best_effort: bool,
}

/// Start every stage thread; returns when all of them have their ports and
/// the capture stage is taking frames.
pub fn start(
    spec: &PipelineSpec,
    mut source: Box<dyn FrameSource>,
    reference: Arc<ReferenceKeyframe>,
    tap: Option<crossbeam::channel::Sender<crate::messages::Measurement>>,
) -> Result<Running> {
    if source.width() != spec.camera.width || source.height() != spec.camera.height {
        return Err(anyhow!(
            "the source {} delivers {}x{} but the camera calibration is for {}x{}: calibrate at the resolution you capture",
            source.describe(), source.width(), source.height(), spec.camera.width, spec.camera.height
        ));
    }
    if spec.vision.tracking.enabled && spec.vision.tracking.mode != crate::measure::track::TrackMode::Reference {
        return Err(anyhow!("tracking.mode = \"frame\" is an offline baseline (cargo bench --bench tracking); the appliance tracks against the reference: use mode = \"reference\""));
    }
    crate::rt::opencv::single_threaded()?;
    channel::cleanup_dead_nodes();
    let shared = Arc::new(Shared::new(spec.budgets, tap));
    shared.handoffs.snapshot.reserve((spec.camera.width * spec.camera.height) as usize);
    let handoffs = Arc::new(ReferenceHandoffs::default());
    let barrier = Arc::new(Barrier::new(6));
    let links = Links::new(spec.instance.clone());
    let ctx = crate::stages::StageContext {
        shared: shared.clone(),
        links: links.clone(),
        handoffs: handoffs.clone(),
        barrier: barrier.clone(),
    };
    let policy = spec.rt_policy;
    let mut threads = Vec::new();
    // The keyframe matcher (built here: the ORB stage needs its search bounds).
    let reference = crate::measure::keyframe::reference_for_keyframes(&spec.vision, &spec.camera, reference)?;
    let matcher = crate::measure::keyframe::matcher(&spec.vision, &reference);
    if let Some([x0, y0, x1, y1]) = matcher.search_bounds() {
        let share = ((x1 - x0) * (y1 - y0)) as f64 / (spec.camera.width * spec.camera.height) as f64;
        tracing::info!("keyframes: ORB searches x {x0}..{x1}, y {y0}..{y1} ({:.0} % of the image: where the motion envelope can put the platform)", share * 100.0);
    }

    let spawn = |name: &str,
                 ts: &ThreadSpec,
                 f: Box<dyn FnOnce() -> Result<StageOutput> + Send>|
     -> Result<StageThread<Result<StageOutput>>> {
        spawn_stage(name, ts, policy, f).map_err(|e| anyhow!("{e}"))
    };

    {
        let ctx = ctx.clone();
        let cam = spec.camera;
        let sensor_tracked = spec.vision.tracking.sensor_frames;
        let sensor_keyframes = spec.vision.orb.sensor_frames;
        // Keyframes near a prior pose: only with tracking (else no pose is a frame old) and a prior radius.
        let m = &spec.vision.matching;
        let prior_max_age = (spec.vision.tracking.enabled && m.prior_radius_px > 0.0).then_some(m.prior_max_age_frames);
        threads.push(spawn(
            "undistort",
            &spec.threads.undistort,
            Box::new(move || {
                crate::stages::undistort::run(&ctx, &cam, sensor_tracked, sensor_keyframes, prior_max_age)
                    .map(StageOutput::Stage)
            }),
        )?);
    }
    {
        let ctx = ctx.clone();
        let (cfg, cam) = (crate::measure::keyframe::orb_config(&spec.vision), spec.camera);
        let bounds = matcher.search_bounds();
        threads.push(spawn(
            "orb",
            &spec.threads.orb,
            Box::new(move || crate::stages::orb::run(&ctx, &cfg, bounds, &cam).map(StageOutput::Stage)),
        )?);
    }
    {
        let (ctx, r) = (ctx.clone(), reference.clone());
        threads.push(spawn(
            "match",
            &spec.threads.matcher,
            Box::new(move || crate::stages::matcher::run(&ctx, matcher, r).map(StageOutput::Stage)),
        )?);
    }
    {
        let ctx = ctx.clone();
        let cam = spec.camera;
        // Solves tracked frames (keyframes have their own solvers in the measurer) and carries the pose on.
        let tracked_pose =
            crate::measure::track::tracked_pose_config(&spec.vision.tracking, &spec.vision.refine, &spec.vision.pose);
        let mut solver = PoseSolver::new(
            &tracked_pose,
            cam.intrinsics(),
            reference.plane.r_ref,
            cam.width,
            cam.height,
            crate::messages::MAX_CORRESPONDENCES,
        );
        let tracking = spec.vision.tracking.clone();
        let keyframes = crate::measure::keyframe::KeyframeMeasurer::new(&reference, &cam, &spec.vision)?;
        let filter = crate::measure::filter::TemporalFilter::new(spec.vision.pose.filter_window_s);
        threads.push(spawn(
            "pose",
            &spec.threads.pose,
            Box::new(move || {
                crate::stages::pose::run(&ctx, &mut solver, keyframes, filter, &tracking).map(StageOutput::Stage)
            }),
        )?);
    }
    {
        let (ctx, r) = (ctx.clone(), reference.clone());
        let (tracking, refine, cam) = (spec.vision.tracking.clone(), spec.vision.refine.clone(), spec.camera);
        threads.push(spawn(
            "track",
            &spec.threads.track,
            Box::new(move || crate::stages::track::run(&ctx, &tracking, &refine, &r, &cam).map(StageOutput::Stage)),
        )?);
    }
    {
        let ctx = ctx.clone();
        let tracking = spec.vision.tracking.clone();
        threads.push(spawn(
            "capture",
            &spec.threads.capture,
            Box::new(move || {
                stages::capture::run(&ctx, source.as_mut(), &tracking).map(|(r, e)| StageOutput::Capture(r, e))
            }),
        )?);
    }
    let references = Arc::new(ReferenceControl {
        shared: shared.clone(),
        handoffs,
        camera: spec.camera,
        vision: spec.vision.clone(),
        current: std::sync::Mutex::new(reference),
        swapping: std::sync::Mutex::new(()),
    });
    Ok(Running { shared, threads, references })
}

impl Running {
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    /// Re-referencing this pipeline while it runs.
    pub fn references(&self) -> &Arc<ReferenceControl> {
        &self.references
    }

    /// What each stage thread was granted (pinning, SCHED_FIFO), by thread name.
    pub fn grants(&self) -> Vec<(String, RtGrant)> {
        self.threads.iter().map(|t| (t.name().to_string(), t.grant().clone())).collect()
    }

    /// Ask the capture stage to stop; the others drain what is in flight.
    pub fn stop(&self) {
        self.shared.control.stop.store(true, Ordering::SeqCst);
    }

    /// Has the capture stage ended by itself (finite source, error)?
    pub fn capture_done(&self) -> bool {
        self.shared.health.done[StageId::Capture].load(Ordering::Acquire)
            || self.shared.health.failed.load(Ordering::Relaxed)
    }

    /// Stop (if not yet), wait for every stage to drain and end.
    pub fn join(self) -> Result<PipelineReport> {
        self.stop();
        let mut stages = Vec::new();
        let mut source_events = SourceEvents::default();
        let mut grants = Vec::new();
        let mut errors = Vec::new();
        for t in self.threads {
            let name = t.name().to_string();
            let grant = t.grant().clone();
            match t.join() {
                Ok(Ok(StageOutput::Stage(r))) => stages.push(r),
                Ok(Ok(StageOutput::Capture(r, e))) => {
                    stages.push(r);
                    source_events = e;
                }
                Ok(Err(e)) => errors.push(format!("{name}: {e:#}")),
                Err(e) => errors.push(format!("{name}: {e}")),
            }
            grants.push((name, grant));
        }
        if !errors.is_empty() {
            return Err(anyhow!("pipeline failed: {}", errors.join("; ")));
        }
        stages.sort_by_key(|r| r.stage);
        let best_effort = grants.iter().any(|(_, g)| g.degraded);
        Ok(PipelineReport { frames: self.shared.accounting.snapshot(), stages, source_events, grants, best_effort })
    }
}

impl ReferenceControl {
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    pub fn vision(&self) -> &VisionConfig {
        &self.vision
    }

    /// The reference new frames are measured against.
    pub fn current(&self) -> Arc<ReferenceKeyframe> {
        self.current.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Swap the reference without stopping: build every stage's state for
    /// `new` here (on the caller's thread: it allocates and takes a few ms),
    /// offer it, then publish the next epoch. Frames captured from then on
    /// are measured against `new`, each stage changing over with the epoch's
    /// first frame (a keyframe); frames already in flight finish against the
    /// old one. Returns the new epoch; `Shared::measured_epoch` reaching it
    /// says a valid measurement against `new` is out.
    pub fn install(&self, new: Arc<ReferenceKeyframe>) -> Result<u32, InstallError> {
        let _one_at_a_time = self.swapping.try_lock().map_err(|_| InstallError::Busy)?;
        self.handoffs.collect();
        if self.handoffs.pending() {
            return Err(InstallError::Busy);
        }
        if (new.width, new.height) != (self.camera.width, self.camera.height) {
            return Err(InstallError::WrongSize {
                got_w: new.width,
                got_h: new.height,
                want_w: self.camera.width,
                want_h: self.camera.height,
            });
        }
        let new = crate::measure::keyframe::reference_for_keyframes(&self.vision, &self.camera, new)
            .map_err(InstallError::Build)?;
        let matcher = crate::measure::keyframe::matcher(&self.vision, &new);
        let bounds = matcher.search_bounds();
        let keyframes = crate::measure::keyframe::KeyframeMeasurer::new(&new, &self.camera, &self.vision)
            .map_err(InstallError::Build)?;
        // Without tracking the track stage gets no frames and would never take its part.
        let tracker = match self.vision.tracking.enabled {
            true => Some(
                crate::measure::track::Follower::new(&self.vision.tracking, &self.vision.refine, &new, &self.camera)
                    .map_err(InstallError::Build)?,
            ),
            false => None,
        };
        let epoch = self.shared.control.reference_epoch.load(Ordering::Acquire) + 1;
        // The slots are empty (checked above, and only this thread offers).
        let offered =
            self.handoffs.pose.offer(epoch, crate::stages::PoseReference { level: new.plane.r_ref, keyframes }).is_ok()
                && self.handoffs.orb_bounds.offer(epoch, bounds).is_ok()
                && tracker.is_none_or(|t| self.handoffs.tracker.offer(epoch, t).is_ok())
                && self.handoffs.matcher.offer(epoch, (new.clone(), matcher)).is_ok();
        if !offered {
            self.handoffs.withdraw();
            return Err(InstallError::Busy);
        }
        *self.current.lock().unwrap_or_else(|e| e.into_inner()) = new;
        self.shared.control.reference_epoch.store(epoch, Ordering::Release);
        Ok(epoch)
    }

    /// Free the state the stages handed back after a swap.
    pub fn collect_retired(&self) {
        self.handoffs.collect();
    }
}
