//! The alarms as OPC UA events on the `Tiltcam` object: one when an alarm
//! is raised, one when it clears, each a SystemEventType with Severity (from
//! the alarm's DeviceHealth) and a Message naming the alarm, its code and,
//! when raised, what raises it. Every active alarm counts, not only the one
//! AlarmCode shows (the supervisor's active-alarm mask), so a camera stall
//! during a latched alarm 60 is raised and cleared on its own.

use super::quality::{alarm_health, DeviceHealth};
use crate::messages::AlarmCode;
use crate::plc::client::alarms_in;
use opcua::nodes::BaseEventType;
use opcua::types::{ByteString, DateTime, LocalizedText, NodeId, ObjectTypeId, UAString};

/// The event's Severity (1-1000, OPC 10000-5's bands), from the alarm's health.
pub fn severity(alarm: AlarmCode) -> u16 {
    match alarm_health(alarm) {
        DeviceHealth::Failure => 800,
        DeviceHealth::CheckFunction | DeviceHealth::OffSpec => 600,
        DeviceHealth::MaintenanceRequired => 400,
        DeviceHealth::Normal => 200,
    }
}

/// The event's Message.
pub fn message(alarm: AlarmCode, raised: bool) -> String {
    if !raised {
        return format!("{} ({}) cleared", alarm.name(), alarm.code());
    }
    let when =
        crate::plc::map::register_map().alarm_codes.iter().find(|a| a.code == alarm.code()).map(|a| a.raised_when);
    match when {
        Some(w) => format!("{} ({}) raised: {w}", alarm.name(), alarm.code()),
        None => format!("{} ({}) raised", alarm.name(), alarm.code()),
    }
}

/// Turns changes of the active-alarm mask into events.
pub struct AlarmEvents {
    shown: u16,
    /// EventIds: this run's start (ns since the Unix epoch) and a count, unique across restarts.
    run: u64,
    count: u64,
}

impl Default for AlarmEvents {
    fn default() -> Self {
        Self::new()
    }
}

impl AlarmEvents {
    pub fn new() -> Self {
        let run = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        AlarmEvents { shown: 0, run, count: 0 }
    }

    /// The events for what `mask` raised and cleared since the last call
    /// (clearings first), from `device`.
    pub fn changes(&mut self, mask: u16, device: &NodeId) -> Vec<BaseEventType> {
        let (cleared, raised) = (self.shown & !mask, mask & !self.shown);
        self.shown = mask;
        if cleared == 0 && raised == 0 {
            return Vec::new();
        }
        let now = DateTime::now();
        let changes = alarms_in(cleared).map(|a| (a, false)).chain(alarms_in(raised).map(|a| (a, true)));
        changes
            .map(|(alarm, up)| {
                self.count += 1;
                let id = [self.run.to_be_bytes(), self.count.to_be_bytes()].concat();
                BaseEventType::new(
                    ObjectTypeId::SystemEventType,
                    ByteString::from(id),
                    LocalizedText::new("", &message(alarm, up)),
                    now,
                )
                .set_source_node(device.clone())
                .set_source_name(UAString::from("Tiltcam"))
                .set_severity(severity(alarm))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plc::client::alarm_bit;

    #[test]
    fn each_alarm_raised_and_cleared_is_one_event() {
        let device = NodeId::new(2, "Tiltcam");
        let mut e = AlarmEvents::new();
        let latched = alarm_bit(AlarmCode::RealtimeUnavailable);
        let raised = e.changes(latched, &device);
        assert_eq!(raised.len(), 1);
        assert_eq!(raised[0].severity, 400);
        assert!(
            raised[0].message.text.as_ref().starts_with("realtime_unavailable (60) raised"),
            "{:?}",
            raised[0].message
        );
        assert!(e.changes(latched, &device).is_empty(), "no change, no event");
        let stall = e.changes(latched | alarm_bit(AlarmCode::CameraStalled), &device);
        assert_eq!(stall.len(), 1, "the stall alone, 60 stays");
        assert_eq!((stall[0].severity, &stall[0].source_node), (800, &device));
        let gone = e.changes(0, &device);
        let texts: Vec<&str> = gone.iter().map(|g| g.message.text.as_ref()).collect();
        assert_eq!(texts, ["camera_stalled (10) cleared", "realtime_unavailable (60) cleared"]);
        assert_ne!(gone[0].event_id, gone[1].event_id);
    }
}
