//! What the page tells the plant engineer to do about each alarm.

use crate::messages::AlarmCode;

/// The first thing to check or do when `alarm` is shown.
pub fn what_to_do(alarm: AlarmCode) -> &'static str {
    match alarm {
        AlarmCode::None => "",
        AlarmCode::CameraStalled => {
            "No frame from the camera: check its cable and power, then `tiltcam check-system` for the device."
        }
        AlarmCode::CameraLost => {
            "The camera is gone: reseat its USB cable (or replace the camera); the appliance reopens it by itself."
        }
        AlarmCode::CameraBadFrames => {
            "The camera delivers unusable frames: check the cable, and that [source] asks for a pixel format it supports."
        }
        AlarmCode::StageStalled => {
            "A pipeline stage stopped answering: look at the journal (journalctl -u tiltcam); the service restarts it if it stays."
        }
        AlarmCode::DeadlineMissed => {
            "End-to-end latency is over budget: check `tiltcam check-system` (RT scheduling, isolated cores) and the host's load."
        }
        AlarmCode::FramesDropped => {
            "Frames are dropped: the host is overloaded or a stage is too slow; compare the stage latencies below."
        }
        AlarmCode::StageFailed => {
            "A stage failed and the appliance stops: the journal names the stage and the error; the service restarts it."
        }
        AlarmCode::MeasurementStale => {
            "Nothing fresh to send: the platform is out of view, covered, or the camera stalled; look at the live image."
        }
        AlarmCode::InvalidStreak => {
            "Many measurements in a row are refused: see the invalid reason; clear the view, check focus and light below."
        }
        AlarmCode::ClassifierDisagrees => {
            "The classifier sees another tilt than the measurement: was the reference taught level? Check the platform with a spirit level, then re-reference."
        }
        AlarmCode::ReReferenceFailed => {
            "The re-reference failed (the old reference stays): make sure the whole platform is visible and level, then try again."
        }
        AlarmCode::PlcLinkErrors => {
            "Writes to the PLC failed or timed out: check the network to the PLC and its Modbus server (MB_SERVER) settings."
        }
        AlarmCode::RealtimeUnavailable => {
            "Real-time scheduling was refused: the appliance runs best-effort; see `tiltcam check-system` and deploy/RT-TUNING.md."
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_alarm_says_what_to_do() {
        for a in AlarmCode::ALL.iter().skip(1) {
            assert!(what_to_do(*a).len() > 20, "{a:?} has no advice");
        }
    }
}
