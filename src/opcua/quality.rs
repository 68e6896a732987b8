//! What a client is told about the quality of what it reads: the StatusCode
//! of the tilt and sigma values (from the measurement's validity, its
//! invalid reason and the alarm shown), the DI-style DeviceHealth, and the
//! alarm groups active now. Plain functions of the measurement and the
//! supervisor's alarm and status bits, the same inputs the register block has.

use crate::messages::{AlarmCode, InvalidReason, Measurement};
use crate::plc::registers::{
    STATUS_CAMERA_FAULT, STATUS_DEADLINE_MISSED, STATUS_DEGRADED, STATUS_REFERENCE_MISSING, STATUS_STAGE_STALLED,
};
use opcua::types::StatusCode;

/// OPC 10000-100 (Devices) DeviceHealthEnumeration: its values and names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
#[repr(i32)]
pub enum DeviceHealth {
    Normal = 0,
    Failure = 1,
    CheckFunction = 2,
    OffSpec = 3,
    MaintenanceRequired = 4,
}

impl DeviceHealth {
    pub const ALL: [DeviceHealth; 5] = [
        DeviceHealth::Normal,
        DeviceHealth::Failure,
        DeviceHealth::CheckFunction,
        DeviceHealth::OffSpec,
        DeviceHealth::MaintenanceRequired,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DeviceHealth::Normal => "NORMAL",
            DeviceHealth::Failure => "FAILURE",
            DeviceHealth::CheckFunction => "CHECK_FUNCTION",
            DeviceHealth::OffSpec => "OFF_SPEC",
            DeviceHealth::MaintenanceRequired => "MAINTENANCE_REQUIRED",
        }
    }

    pub fn meaning(self) -> &'static str {
        match self {
            DeviceHealth::Normal => "measuring, no alarm",
            DeviceHealth::Failure => "no current measurement: camera or pipeline fault, or the newest one is stale (alarms 10-12, 20, 23, 30)",
            DeviceHealth::CheckFunction => {
                "a re-reference is in progress: the level the tilt is measured from is being replaced"
            }
            DeviceHealth::OffSpec => "measuring, but behind or refusing frames (alarms 21, 22, 31)",
            DeviceHealth::MaintenanceRequired => {
                "measuring; something around it needs attention (alarms 43, 50, 60)"
            }
        }
    }

    /// How much worse than NORMAL (FAILURE worst), to take the worst of several.
    fn severity(self) -> u8 {
        match self {
            DeviceHealth::Normal => 0,
            DeviceHealth::MaintenanceRequired => 1,
            DeviceHealth::OffSpec => 2,
            DeviceHealth::CheckFunction => 3,
            DeviceHealth::Failure => 4,
        }
    }
}

/// The alarm's share of the device's health.
pub fn alarm_health(alarm: AlarmCode) -> DeviceHealth {
    match alarm {
        AlarmCode::None => DeviceHealth::Normal,
        AlarmCode::CameraStalled
        | AlarmCode::CameraLost
        | AlarmCode::CameraBadFrames
        | AlarmCode::StageStalled
        | AlarmCode::StageFailed
        | AlarmCode::MeasurementStale => DeviceHealth::Failure,
        // The classifier sees another tilt: the measurement is in doubt, not known wrong.
        AlarmCode::DeadlineMissed
        | AlarmCode::FramesDropped
        | AlarmCode::InvalidStreak
        | AlarmCode::ClassifierDisagrees => DeviceHealth::OffSpec,
        AlarmCode::ReReferenceFailed | AlarmCode::PlcLinkErrors | AlarmCode::RealtimeUnavailable => {
            DeviceHealth::MaintenanceRequired
        }
    }
}

/// The device's health from the alarm shown, the status bits of every
/// active alarm (`WriterShared::extra_status`) and whether a re-reference is
/// in progress (CHECK_FUNCTION: the measurement is deliberately not normal
/// while its level is replaced): the worst of them.
pub fn device_health(alarm: AlarmCode, status_bits: u16, rereferencing: bool) -> DeviceHealth {
    let mut worst = alarm_health(alarm);
    let mut take = |h: DeviceHealth| {
        if h.severity() > worst.severity() {
            worst = h;
        }
    };
    if status_bits & (STATUS_CAMERA_FAULT | STATUS_STAGE_STALLED) != 0 {
        take(DeviceHealth::Failure);
    }
    if rereferencing {
        take(DeviceHealth::CheckFunction);
    }
    if status_bits & STATUS_DEADLINE_MISSED != 0 {
        take(DeviceHealth::OffSpec);
    }
    if status_bits & (STATUS_DEGRADED | STATUS_REFERENCE_MISSING) != 0 {
        take(DeviceHealth::MaintenanceRequired);
    }
    worst
}

/// The StatusCode of TiltX, TiltY, SigmaX and SigmaY:
/// - Good: a valid measurement, no alarm that invalidates it;
/// - Bad_DeviceFailure: a camera or pipeline alarm is active (nothing current is measured);
/// - Uncertain_LastUsableValue: the newest measurement is stale (alarm 30);
/// - Uncertain: measured, but not accurate enough (high sigma or reprojection, poor spread);
/// - Bad_SensorFailure: the frame could not be measured (no features, the
///   reference not found, the platform hidden, no pose, dropped).
pub fn value_status(m: &Measurement, alarm: AlarmCode) -> StatusCode {
    if alarm.invalidates_measurements() {
        return StatusCode::BadDeviceFailure;
    }
    if alarm == AlarmCode::MeasurementStale {
        return StatusCode::UncertainLastUsableValue;
    }
    if m.is_valid() {
        return StatusCode::Good;
    }
    match m.reason() {
        InvalidReason::HighSigma | InvalidReason::HighReprojection | InvalidReason::PoorSpread => StatusCode::Uncertain,
        _ => StatusCode::BadSensorFailure,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn measured(valid: bool, reason: InvalidReason) -> Measurement {
        Measurement { valid: valid as u8, invalid_reason: reason.code(), ..Default::default() }
    }

    #[test]
    fn the_value_status_follows_validity_reason_and_alarm() {
        let good = measured(true, InvalidReason::None);
        assert_eq!(value_status(&good, AlarmCode::None), StatusCode::Good);
        assert_eq!(value_status(&good, AlarmCode::PlcLinkErrors), StatusCode::Good, "advisory alarms leave it good");
        assert_eq!(value_status(&good, AlarmCode::CameraStalled), StatusCode::BadDeviceFailure);
        assert_eq!(value_status(&good, AlarmCode::MeasurementStale), StatusCode::UncertainLastUsableValue);
        assert_eq!(value_status(&measured(false, InvalidReason::HighSigma), AlarmCode::None), StatusCode::Uncertain);
        let hidden = measured(false, InvalidReason::PlatformHidden);
        assert_eq!(value_status(&hidden, AlarmCode::None), StatusCode::BadSensorFailure);
        assert!(value_status(&hidden, AlarmCode::None).is_bad());
    }

    #[test]
    fn the_health_is_the_worst_of_the_alarm_and_the_status_bits() {
        assert_eq!(device_health(AlarmCode::None, 0, false), DeviceHealth::Normal);
        assert_eq!(device_health(AlarmCode::CameraLost, 0, false), DeviceHealth::Failure);
        assert_eq!(device_health(AlarmCode::RealtimeUnavailable, 0, false), DeviceHealth::MaintenanceRequired);
        // The alarm shown is the latched 60, but a camera fault is active too: FAILURE.
        let h = device_health(AlarmCode::RealtimeUnavailable, STATUS_DEGRADED | STATUS_CAMERA_FAULT, false);
        assert_eq!(h, DeviceHealth::Failure);
        assert_eq!(device_health(AlarmCode::InvalidStreak, 0, false), DeviceHealth::OffSpec);
        // A re-reference in progress: CHECK_FUNCTION over OFF_SPEC and MAINTENANCE_REQUIRED, not over FAILURE.
        assert_eq!(device_health(AlarmCode::None, 0, true), DeviceHealth::CheckFunction);
        assert_eq!(device_health(AlarmCode::InvalidStreak, STATUS_DEGRADED, true), DeviceHealth::CheckFunction);
        assert_eq!(device_health(AlarmCode::CameraStalled, 0, true), DeviceHealth::Failure);
        for (i, h) in DeviceHealth::ALL.iter().enumerate() {
            assert_eq!(*h as i32, i as i32, "DI's numbering");
        }
    }
}
