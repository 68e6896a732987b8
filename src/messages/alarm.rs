//! The appliance's alarms: what the supervisor raises and every outlet
//! (the PLC's registers, logs, reports) shows.

/// Alarm codes (register offset 2). Stable numbers: a code never changes
/// meaning; new codes get new numbers. Grouped by tens: 1x camera, 2x
/// pipeline, 3x measurement, 4x reference, 5x PLC link, 6x host. 40, 41
/// and 42 are not used: a missing reference or calibration, or a bad config,
/// stops tiltcam at start, before any block is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u16)]
pub enum AlarmCode {
    None = 0,
    /// No frame from the camera within its timeout (stream stalled).
    CameraStalled = 10,
    /// The camera device vanished or cannot be opened.
    CameraLost = 11,
    /// The last frame the camera delivered was corrupt (the wrong size).
    CameraBadFrames = 12,
    /// A pipeline stage missed its heartbeat (watchdog).
    StageStalled = 20,
    /// More of the last second's measurements than `[alarms]
    /// max_deadline_miss_rate` came later than `[budgets] deadline_us`.
    DeadlineMissed = 21,
    /// More of the last second's frames than `[alarms] max_drop_rate` were
    /// dropped because the pipeline was behind (stale or overrun).
    FramesDropped = 22,
    /// A stage's loop failed (an error or a panic): the appliance stops and
    /// exits non-zero, so that its service manager restarts it.
    StageFailed = 23,
    /// The newest measurement is older than `stale_after`: nothing fresh to send.
    MeasurementStale = 30,
    /// `[alarms] invalid_streak` measurements in a row were invalid.
    InvalidStreak = 31,
    /// The classifier's cross-check (`[classifier] model`): `[alarms]
    /// disagreement_streak` compared checks in a row put the frame in a
    /// class other than the measured tilt's (or its neighbours'); clears
    /// after as many in a row agree.
    ClassifierDisagrees = 32,
    /// Re-reference command failed.
    ReReferenceFailed = 43,
    /// Requests to the PLC failed (timeouts, errors): shown from the first
    /// failure until the link has been back for `PLC_LINK_ALARM_HOLD`.
    PlcLinkErrors = 50,
    /// A real-time request was refused (SCHED_FIFO, pinning, mlock): running
    /// best-effort. Raised at start, latched until the PLC acknowledges
    /// alarms; status bit 3 (degraded) stays for the whole run.
    RealtimeUnavailable = 60,
}

impl AlarmCode {
    pub const ALL: [AlarmCode; 14] = [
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
        AlarmCode::ClassifierDisagrees,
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
            AlarmCode::ClassifierDisagrees => "classifier_disagrees",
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
        )
    }

    /// Alarms about the appliance's surroundings, not about the measurement:
    /// a block with one of these and bit 0 set is a good measurement.
    pub fn is_advisory(self) -> bool {
        matches!(self, AlarmCode::PlcLinkErrors | AlarmCode::RealtimeUnavailable)
    }
}
