//! The stage threads: one pinned thread per stage, linked by iceoryx2
//! services, started together (they meet at a barrier before the first
//! frame) and drained in order on stop.

use super::error::PipelineError;
use super::reference::ReferenceControl;
use super::table::{self, ThreadEntry, ThreadsConfig};
use crate::camera::CameraModel;
use crate::measure::chain::VisionConfig;
use crate::measure::keyframe::{self, KeyframeMeasurer};
use crate::measure::pose::PoseSolver;
use crate::messages::{Measurement, StageId};
use crate::reference::ReferenceKeyframe;
use crate::rt::channel::{self, Links};
use crate::rt::thread::{spawn_stage, RtGrant, RtPolicy, StageThread};
use crate::source::FrameSource;
use crate::stages::capture::SourceEvents;
use crate::stages::{self, Budgets, ReferenceHandoffs, Shared, StageContext, StageReport};
use crate::telemetry::FrameCounts;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

type Result<T, E = PipelineError> = std::result::Result<T, E>;

pub struct PipelineSpec {
    /// Name space of this appliance's shared-memory links (unique per run in tests).
    pub instance: String,
    pub camera: CameraModel,
    pub vision: VisionConfig,
    pub threads: ThreadsConfig,
    pub rt_policy: RtPolicy,
    pub budgets: Budgets,
}

pub(super) enum StageOutput {
    Capture(StageReport, SourceEvents),
    Stage(StageReport),
}

/// A stage's result: its report, or the stage and why it failed (typed).
type StageResult = std::result::Result<StageOutput, stages::StageFailed>;

type StageBody = Box<dyn FnOnce() -> StageResult + Send>;

/// The stages' state, built, and their threads as they are started.
pub(super) struct StageStarter {
    shared: Arc<Shared>,
    references: Arc<ReferenceControl>,
    bodies: Vec<(StageId, StageBody)>,
    policy: RtPolicy,
    threads: Vec<(StageThread<StageResult>, Duration)>,
}

/// A running pipeline.
pub struct Running {
    shared: Arc<Shared>,
    threads: Vec<(StageThread<StageResult>, Duration)>,
    references: Arc<ReferenceControl>,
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

/// Start every stage thread (the stage rows of the table); returns when all
/// of them have their ports and the capture stage is taking frames.
pub fn start(
    spec: &PipelineSpec,
    source: Box<dyn FrameSource>,
    reference: Arc<ReferenceKeyframe>,
    tap: Option<crossbeam::channel::Sender<Measurement>>,
) -> Result<Running> {
    let mut starter = StageStarter::prepare(spec, source, reference, tap)?;
    for row in table::stage_rows(&spec.threads) {
        starter.spawn(&row)?;
    }
    starter.running()
}

impl StageStarter {
    /// Check the spec against the source and build every stage's state
    /// (matcher, keyframe measurer, tracker, solvers): nothing runs yet.
    pub(super) fn prepare(
        spec: &PipelineSpec,
        mut source: Box<dyn FrameSource>,
        reference: Arc<ReferenceKeyframe>,
        tap: Option<crossbeam::channel::Sender<Measurement>>,
    ) -> Result<StageStarter> {
        if source.width() != spec.camera.width || source.height() != spec.camera.height {
            return Err(PipelineError::SourceSize {
                described: source.describe(),
                delivers: [source.width(), source.height()],
                calibrated: [spec.camera.width, spec.camera.height],
            });
        }
        if spec.vision.tracking.enabled && spec.vision.tracking.mode != crate::measure::track::TrackMode::Reference {
            return Err(PipelineError::FrameTracking);
        }
        crate::rt::opencv::single_threaded()?;
        channel::cleanup_dead_nodes();
        let shared = Arc::new(Shared::new(spec.budgets, tap));
        shared.handoffs.snapshot.reserve((spec.camera.width * spec.camera.height) as usize);
        shared.handoffs.view.size_for(spec.camera.width, spec.camera.height);
        let handoffs = Arc::new(ReferenceHandoffs::default());
        let ctx = StageContext {
            shared: shared.clone(),
            links: Links::new(spec.instance.clone()),
            handoffs: handoffs.clone(),
            barrier: Arc::new(Barrier::new(table::STAGE_START_ORDER.len())),
        };
        let (cam, vision) = (spec.camera, &spec.vision);
        // The keyframe matcher (built here: the ORB stage needs its search bounds).
        let reference = keyframe::reference_for_keyframes(vision, &cam, reference)?;
        let matcher = keyframe::matcher(vision, &reference);
        let bounds = matcher.search_bounds();
        if let Some([x0, y0, x1, y1]) = bounds {
            let share = ((x1 - x0) * (y1 - y0)) as f64 / (cam.width * cam.height) as f64;
            tracing::info!("keyframes: ORB searches x {x0}..{x1}, y {y0}..{y1} ({:.0} % of the image: where the motion envelope can put the platform)", share * 100.0);
        }
        let mut bodies: Vec<(StageId, StageBody)> = Vec::new();
        {
            let ctx = ctx.clone();
            let (sensor_tracked, sensor_keyframes) = (vision.tracking.sensor_frames, vision.orb.sensor_frames);
            // Keyframes near a prior pose: only with tracking (else no pose is a frame old) and a prior radius.
            let m = &vision.matching;
            let prior_max_age = (vision.tracking.enabled && m.prior_radius_px > 0.0).then_some(m.prior_max_age_frames);
            bodies.push((
                StageId::Undistort,
                Box::new(move || {
                    stages::undistort::run(&ctx, &cam, sensor_tracked, sensor_keyframes, prior_max_age)
                        .map(StageOutput::Stage)
                }),
            ));
        }
        {
            let (ctx, cfg) = (ctx.clone(), keyframe::orb_config(vision));
            bodies.push((
                StageId::Orb,
                Box::new(move || stages::orb::run(&ctx, &cfg, bounds, &cam).map(StageOutput::Stage)),
            ));
        }
        {
            let (ctx, r) = (ctx.clone(), reference.clone());
            bodies.push((
                StageId::Match,
                Box::new(move || stages::matcher::run(&ctx, matcher, r).map(StageOutput::Stage)),
            ));
        }
        {
            let ctx = ctx.clone();
            // Solves tracked frames (keyframes have their own solvers in the measurer) and carries the pose on.
            let tracked_pose =
                crate::measure::track::tracked_pose_config(&vision.tracking, &vision.refine, &vision.pose);
            let mut solver = PoseSolver::new(
                &tracked_pose,
                cam.intrinsics(),
                reference.plane.r_ref,
                cam.width,
                cam.height,
                crate::messages::MAX_CORRESPONDENCES,
            );
            let tracking = vision.tracking.clone();
            let keyframes = KeyframeMeasurer::new(&reference, &cam, vision)?;
            let filter = crate::measure::filter::TemporalFilter::new(vision.pose.filter_window_s);
            bodies.push((
                StageId::Pose,
                Box::new(move || {
                    stages::pose::run(&ctx, &mut solver, keyframes, filter, &tracking).map(StageOutput::Stage)
                }),
            ));
        }
        {
            let (ctx, r) = (ctx.clone(), reference.clone());
            let (tracking, refine) = (vision.tracking.clone(), vision.refine.clone());
            bodies.push((
                StageId::Track,
                Box::new(move || stages::track::run(&ctx, &tracking, &refine, &r, &cam).map(StageOutput::Stage)),
            ));
        }
        {
            let tracking = vision.tracking.clone();
            bodies.push((
                StageId::Capture,
                Box::new(move || {
                    stages::capture::run(&ctx, source.as_mut(), &tracking).map(|(r, e)| StageOutput::Capture(r, e))
                }),
            ));
        }
        let references = Arc::new(ReferenceControl::new(shared.clone(), handoffs, cam, vision.clone(), reference));
        Ok(StageStarter { shared, references, bodies, policy: spec.rt_policy, threads: Vec::new() })
    }

    pub(super) fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    pub(super) fn references(&self) -> &Arc<ReferenceControl> {
        &self.references
    }

    /// What each stage thread started so far was granted, by thread name.
    pub(super) fn grants(&self) -> Vec<(String, RtGrant)> {
        self.threads.iter().map(|(t, _)| (t.name().to_string(), t.grant().clone())).collect()
    }

    /// Start the thread of the stage `row` names.
    pub(super) fn spawn(&mut self, row: &ThreadEntry) -> Result<()> {
        let table::Part::Stage(stage) = row.part else {
            return Err(PipelineError::NotAStage { row: row.name });
        };
        let at = self.bodies.iter().position(|(s, _)| *s == stage).ok_or(PipelineError::StageTwice { stage })?;
        let (_, body) = self.bodies.swap_remove(at);
        let t = spawn_stage(row.name, &row.thread, self.policy, body)?;
        self.threads.push((t, row.end_within));
        Ok(())
    }

    /// The pipeline, once every stage is started.
    pub(super) fn running(self) -> Result<Running> {
        if !self.bodies.is_empty() {
            let missing = self.bodies.iter().map(|(s, _)| s.name()).collect();
            return Err(PipelineError::StagesMissing { missing });
        }
        Ok(Running { shared: self.shared, threads: self.threads, references: self.references })
    }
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
        self.threads.iter().map(|(t, _)| (t.name().to_string(), t.grant().clone())).collect()
    }

    /// Ask the capture stage to stop; the others drain what is in flight.
    pub fn stop(&self) {
        self.shared.control.stop.store(true, Ordering::SeqCst);
    }

    /// The stages' signs of life (which stage failed, and when).
    pub fn health(&self) -> Arc<crate::supervisor::health::StageHealth> {
        self.shared.health.clone()
    }

    /// Has the capture stage ended by itself (finite source, error)?
    pub fn capture_done(&self) -> bool {
        self.shared.health.done[StageId::Capture].load(Ordering::Acquire)
            || self.shared.health.failed.load(Ordering::Relaxed)
    }

    /// Stop (if not yet), wait for every stage to drain and end, each
    /// within its time (`table::STAGE_END_WITHIN`): a stage that does not
    /// end by then is named in the error (and left running).
    pub fn join(self) -> Result<PipelineReport> {
        let (report, failures) = self.join_partly();
        match failures.is_empty() {
            true => Ok(report),
            false => Err(PipelineError::Failed { failures }),
        }
    }

    /// As `join`, but the report of the stages that ended well comes back
    /// with the failures (each named with why), for a run that failed on purpose.
    pub fn join_partly(self) -> (PipelineReport, Vec<String>) {
        self.stop();
        let asked = Instant::now();
        let mut stages = Vec::new();
        let mut source_events = SourceEvents::default();
        let mut grants = Vec::new();
        let mut errors = Vec::new();
        let mut late = Vec::new();
        for (t, within) in self.threads {
            let name = t.name().to_string();
            let grant = t.grant().clone();
            while !t.is_finished() && asked.elapsed() < within {
                std::thread::sleep(Duration::from_millis(2));
            }
            if !t.is_finished() {
                late.push(format!("{name} (not ended {:.1} s after the stop)", within.as_secs_f64()));
                continue;
            }
            match t.join() {
                Ok(Ok(StageOutput::Stage(r))) => stages.push(r),
                Ok(Ok(StageOutput::Capture(r, e))) => {
                    stages.push(r);
                    source_events = e;
                }
                Ok(Err(e)) => errors.push(format!("{name}: {}", stages::error::chain(&e))),
                Err(e) => errors.push(format!("{name}: {e}")),
            }
            grants.push((name, grant));
        }
        if !late.is_empty() {
            errors.push(format!("stage threads that did not end: {}", late.join(", ")));
        }
        stages.sort_by_key(|r| r.stage);
        let best_effort = grants.iter().any(|(_, g)| g.degraded);
        let report =
            PipelineReport { frames: self.shared.accounting.snapshot(), stages, source_events, grants, best_effort };
        (report, errors)
    }
}
