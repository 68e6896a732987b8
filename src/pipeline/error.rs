//! Why the pipeline would not start or did not end cleanly: the setting or
//! the stage at fault, and what to do. The parts' own errors (the
//! measurement library's, the real-time threads', OpenCV's) stay typed
//! underneath.

use crate::measure::MeasureError;
use crate::messages::StageId;

/// Starting, running or stopping the stage threads.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The frame source's size is not the calibrated camera's.
    #[error("the source {described} delivers {}x{} but the camera calibration is for {}x{}: calibrate at the resolution you capture", delivers[0], delivers[1], calibrated[0], calibrated[1])]
    SourceSize { described: String, delivers: [u32; 2], calibrated: [u32; 2] },
    /// `[tracking] mode = "frame"` set for the appliance.
    #[error("tracking.mode = \"frame\" is an offline baseline (cargo bench --bench tracking); the appliance tracks against the reference: use mode = \"reference\"")]
    FrameTracking,
    /// OpenCV would not run on the calling thread only.
    #[error(transparent)]
    Pool(#[from] crate::rt::opencv::PoolError),
    /// Building a stage's measurement state (matcher, measurer, tracker) failed.
    #[error(transparent)]
    Measure(#[from] MeasureError),
    /// A stage thread could not be started with its real-time settings.
    #[error(transparent)]
    Rt(#[from] crate::rt::thread::RtError),
    /// The OS would not start a helper thread.
    #[error("starting the {thread} thread")]
    Spawn {
        thread: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// `[classifier] model`'s classes name no tilt.
    #[error("[classifier] model = {:?}: none of its classes is a tilt (0, x+K, y+K): nothing to compare the measurement with", model.display().to_string())]
    NoTiltClass { model: std::path::PathBuf },
    /// `[classifier] model` could not be built for this camera.
    #[error("[classifier] model = {:?}", model.display().to_string())]
    Classifier {
        model: std::path::PathBuf,
        #[source]
        source: crate::measure::classify::ClassifyError,
    },
    /// The thread table asks to start a row that is not a stage as one.
    #[error("{row}: not a stage")]
    NotAStage { row: &'static str },
    /// The thread table names a stage twice, or one the pipeline does not have.
    #[error("the {} stage is started twice, or is not a stage of the pipeline", stage.name())]
    StageTwice { stage: StageId },
    /// The thread table left stages out.
    #[error("the pipeline cannot run without its {} stage(s): not started", missing.join(", "))]
    StagesMissing { missing: Vec<&'static str> },
    /// Parts of the appliance that did not end in time or failed while ending.
    #[error("the appliance did not end cleanly: {} (see the log above for what was going on)", problems.join("; "))]
    Unclean { problems: Vec<String> },
    /// The PLC simulator's registers at the end are not a block of the map.
    #[error("the PLC simulator holds a block that does not decode")]
    SimulatorBlock(#[source] crate::plc::registers::DecodeError),
    /// Stages failed or did not end within their time: each named with why.
    #[error("pipeline failed: {}", failures.join("; "))]
    Failed { failures: Vec<String> },
}

/// Starting or ending the whole appliance: the part that would not start,
/// with the cause underneath.
#[derive(Debug, thiserror::Error)]
pub enum ApplianceError {
    /// `--inject-faults` without anything to read the registers from.
    #[error("--inject-faults needs a PLC link to watch: plc.mode = \"simulator\" or \"client\", or --serve")]
    FaultsWithoutPlc,
    /// A part around the stages (a server, a thread) would not start.
    #[error("starting {part}")]
    Part {
        part: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// `[rt] lock_memory`, or a thread's real-time settings, refused outright.
    #[error(transparent)]
    Rt(#[from] crate::rt::thread::RtError),
    /// `[web] listen` / `--web`.
    #[error("starting the web server ([web] / --web)")]
    Web(#[source] crate::web::error::WebError),
    /// `[opcua] endpoint` / `--opcua`.
    #[error("starting the OPC UA server ([opcua] / --opcua)")]
    Opcua(#[source] crate::opcua::error::OpcuaServerError),
    /// `--report DIR`: the latency report.
    #[error(transparent)]
    Report(#[from] crate::telemetry::report::ReportError),
    /// The stages, or the pipeline as a whole.
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// The thread table has no row for a part every appliance needs.
    #[error("the thread table has no {0} row")]
    MissingRow(&'static str),
}

impl ApplianceError {
    /// `map_err` for a part whose start fails with an io error.
    pub(super) fn part(part: &'static str) -> impl FnOnce(std::io::Error) -> ApplianceError {
        move |source| ApplianceError::Part { part, source }
    }
}
