//! The appliance's alarms: what the supervisor raises and every outlet
//! (the PLC's registers, logs, reports) shows.

/// Alarm codes (register offset 2). Stable numbers: a code never changes
/// meaning; new codes get new numbers. Grouped by tens: 1x camera, 2x
/// pipeline, 3x measurement, 4x commissioning/config, 5x PLC link, 6x host.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u16)]
pub enum AlarmCode {
    None = 0,
    /// No frame from the camera within its timeout (stream stalled).
    CameraStalled = 10,
    /// The camera device vanished or cannot be opened.
    CameraLost = 11,
    /// The camera delivers corrupt frames or no usable pixel format.
    CameraBadFrames = 12,
    /// A pipeline stage missed its heartbeat (watchdog).
    StageStalled = 20,
    /// The end-to-end latency budget is being missed persistently.
    DeadlineMissed = 21,
    /// Frames are being dropped (stale on arrival) beyond the configured rate.
    FramesDropped = 22,
    /// A stage's loop failed (an error or a panic): the appliance stops and
    /// exits non-zero, so that its service manager restarts it.
    StageFailed = 23,
    /// The newest measurement is older than `stale_after`: nothing fresh to send.
    MeasurementStale = 30,
    /// Too many consecutive invalid measurements.
    InvalidStreak = 31,
    /// No reference keyframe is loaded, or it does not match the camera.
    ReferenceMissing = 40,
    /// Calibration file missing or invalid.
    CalibrationMissing = 41,
    /// rt-config invalid or inconsistent.
    ConfigFault = 42,
    /// Re-reference command failed.
    ReReferenceFailed = 43,
    /// Write errors/timeouts towards the PLC (reported once the link is back).
    PlcLinkErrors = 50,
    /// Real-time setup refused (no SCHED_FIFO / mlock): running best-effort.
    RealtimeUnavailable = 60,
}

impl AlarmCode {
    pub const ALL: [AlarmCode; 16] = [
        AlarmCode::None,
        AlarmCode::CameraStalled,
        AlarmCode::CameraLost,
        AlarmCode::CameraBadFrames,
        AlarmCode::StageStalled,
        AlarmCode::DeadlineMissed,
        AlarmCode::FramesDropped,
        AlarmCode::StageFailed,
        AlarmCode::MeasurementStale,
        AlarmCode::InvalidStreak,
        AlarmCode::ReferenceMissing,
        AlarmCode::CalibrationMissing,
        AlarmCode::ConfigFault,
        AlarmCode::ReReferenceFailed,
        AlarmCode::PlcLinkErrors,
        AlarmCode::RealtimeUnavailable,
    ];

    pub fn code(self) -> u16 {
        self as u16
    }

    pub fn from_code(code: u16) -> Option<Self> {
        Self::ALL.iter().copied().find(|a| a.code() == code)
    }

    /// snake_case name for logs and reports.
    pub fn name(self) -> &'static str {
        match self {
            AlarmCode::None => "none",
            AlarmCode::CameraStalled => "camera_stalled",
            AlarmCode::CameraLost => "camera_lost",
            AlarmCode::CameraBadFrames => "camera_bad_frames",
            AlarmCode::StageStalled => "stage_stalled",
            AlarmCode::DeadlineMissed => "deadline_missed",
            AlarmCode::FramesDropped => "frames_dropped",
            AlarmCode::StageFailed => "stage_failed",
            AlarmCode::MeasurementStale => "measurement_stale",
            AlarmCode::InvalidStreak => "invalid_streak",
            AlarmCode::ReferenceMissing => "reference_missing",
            AlarmCode::CalibrationMissing => "calibration_missing",
            AlarmCode::ConfigFault => "config_fault",
            AlarmCode::ReReferenceFailed => "re_reference_failed",
            AlarmCode::PlcLinkErrors => "plc_link_errors",
            AlarmCode::RealtimeUnavailable => "realtime_unavailable",
        }
    }

    /// Alarms under which no measurement may go out valid: the pipeline or
    /// the camera is not working, so the newest value is not current.
    pub fn invalidates_measurements(self) -> bool {
        matches!(
            self,
            AlarmCode::CameraStalled
                | AlarmCode::CameraLost
                | AlarmCode::CameraBadFrames
                | AlarmCode::StageStalled
                | AlarmCode::StageFailed
                | AlarmCode::ReferenceMissing
        )
    }
}
