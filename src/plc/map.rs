//! Register map v1 as data: every field, status bit, alarm code, invalid
//! reason and command with what it means for the PLC programmer. `tiltcam
//! registers` prints it, and the docs' tables are checked against it
//! (tests/register_map.rs). The offsets and bit masks are those the encoder
//! uses (`registers::offset`, `registers::STATUS_*`), the codes those of
//! [`AlarmCode`] and [`InvalidReason`].

use super::registers::{self as r, alarm_status_bits, offset};
use crate::messages::{AlarmCode, InvalidReason};
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct Field {
    pub offset: u16,
    /// 1, or 2 for a 32-bit value (high word first unless `word_order = "cdab"`).
    pub words: u16,
    pub name: &'static str,
    /// As the PLC declares it: UINT16, INT16, REAL, UINT32, WORD.
    #[serde(rename = "type")]
    pub kind: &'static str,
    pub meaning: &'static str,
}

#[derive(Debug, Clone, Serialize)]
pub struct StatusBit {
    pub bit: u8,
    pub name: &'static str,
    pub meaning: &'static str,
}

#[derive(Debug, Clone, Serialize)]
pub struct Alarm {
    pub code: u16,
    pub name: &'static str,
    /// Status bits (by number) the alarm sets besides bit 15.
    pub status_bits: Vec<u8>,
    /// While it is active every block goes out with bit 0 clear (30: the
    /// measurement is stale, so it goes out invalid).
    pub clears_valid: bool,
    pub raised_when: &'static str,
}

#[derive(Debug, Clone, Serialize)]
pub struct Code {
    pub code: u16,
    pub name: &'static str,
}

/// The whole map: `tiltcam registers --json`.
#[derive(Debug, Clone, Serialize)]
pub struct RegisterMap {
    pub map_version: u16,
    /// Words tiltcam writes every cycle (offsets 0 .. data_words-1); the
    /// command handshake is written separately.
    pub data_words: usize,
    pub block_words: usize,
    pub fields: Vec<Field>,
    pub status_bits: Vec<StatusBit>,
    pub alarm_codes: Vec<Alarm>,
    pub invalid_reasons: Vec<Code>,
    pub commands: Vec<Code>,
    pub command_results: Vec<Code>,
}

const fn field(offset: u16, words: u16, name: &'static str, kind: &'static str, meaning: &'static str) -> Field {
    Field { offset, words, name, kind, meaning }
}

const FIELDS: [Field; 17] = [
    field(offset::MAP_VERSION, 1, "map_version", "UINT16", "1"),
    field(offset::STATUS, 1, "status", "WORD", "status bits (below)"),
    field(offset::ALARM_CODE, 1, "alarm_code", "UINT16", "0 none, else the most severe active alarm (below)"),
    field(offset::HEARTBEAT, 1, "heartbeat", "UINT16", "+1 every write, wraps"),
    field(offset::TILT_X, 1, "tilt_x", "INT16", "0.01 deg"),
    field(offset::TILT_Y, 1, "tilt_y", "INT16", "0.01 deg"),
    field(offset::TILT_X_REAL, 2, "tilt_x_real", "REAL", "deg"),
    field(offset::TILT_Y_REAL, 2, "tilt_y_real", "REAL", "deg"),
    field(offset::SIGMA_X, 1, "sigma_x", "UINT16", "0.001 deg, one standard deviation"),
    field(offset::SIGMA_Y, 1, "sigma_y", "UINT16", "0.001 deg"),
    field(offset::FRAME_SEQ, 2, "frame_seq", "UINT32", "sequence number of the measured frame"),
    field(offset::LATENCY_US, 2, "latency_us", "UINT32", "capture -> registers, this measurement"),
    field(offset::INVALID_REASON, 1, "invalid_reason", "UINT16", "0 when valid, else the reason (below)"),
    field(offset::INLIERS, 1, "inliers", "UINT16", "correspondences used"),
    field(offset::RESERVED_18, 2, "reserved", "WORD", "always 0"),
    field(offset::COMMAND, 1, "command", "UINT16", "written by the PLC (commands below); tiltcam clears it"),
    field(offset::COMMAND_RESULT, 1, "command_result", "UINT16", "written by tiltcam (results below)"),
];

/// (mask, name, meaning) of every status bit in use.
const STATUS: [(u16, &str, &str); 10] = [
    (r::STATUS_VALID, "valid", "this measurement may be used"),
    (r::STATUS_KEYFRAME, "keyframe", "measured on a keyframe (ORB + matching)"),
    (r::STATUS_TRACKING, "tracking", "measured on a tracked frame"),
    (
        r::STATUS_DEGRADED,
        "degraded",
        "running best-effort: a real-time request refused at start, or SCHED_FIFO lost (alarm 60)",
    ),
    (r::STATUS_DEADLINE_MISSED, "behind", "deadlines missed or frames dropped (alarms 21, 22)"),
    (r::STATUS_CAMERA_FAULT, "camera_fault", "camera stalled, lost or bad frames (alarms 10-12)"),
    (r::STATUS_STAGE_STALLED, "stage_fault", "a stage stalled or failed (alarms 20, 23)"),
    (r::STATUS_REFERENCE_MISSING, "reference_fault", "a re-reference failed (alarm 43)"),
    (r::STATUS_IMPLAUSIBLE, "implausible", "the classifier's cross-check disagrees with the tilt (alarm 32)"),
    (r::STATUS_ALARM_ACTIVE, "alarm_active", "alarm_code is not 0"),
];

/// What raises each alarm, for the PLC programmer.
fn raised_when(a: AlarmCode) -> &'static str {
    match a {
        AlarmCode::None => "",
        AlarmCode::CameraStalled => "no new frame for 1.5 frame periods (2 s before the first)",
        AlarmCode::CameraLost => "no new frame, and the device is gone",
        AlarmCode::CameraBadFrames => "the last frame the camera delivered was corrupt",
        AlarmCode::StageStalled => "a working stage has not come round for 1.5 frame periods",
        AlarmCode::DeadlineMissed => {
            "over [alarms] max_deadline_miss_rate of the last second's measurements later than [budgets] deadline_us"
        }
        AlarmCode::FramesDropped => {
            "over [alarms] max_drop_rate of the last second's frames dropped, the pipeline behind"
        }
        AlarmCode::StageFailed => "a stage's loop ended with an error or a panic; tiltcam exits non-zero",
        AlarmCode::MeasurementStale => "the newest measurement is older than stale_after_ms",
        AlarmCode::InvalidStreak => "[alarms] invalid_streak measurements in a row invalid",
        AlarmCode::ClassifierDisagrees => {
            "[alarms] disagreement_streak cross-checks in a row put the frame in another class than the measured tilt's; until as many agree"
        }
        AlarmCode::ReReferenceFailed => "a re-reference was refused; latched until command 2",
        AlarmCode::PlcLinkErrors => "a request to the PLC failed; until the link has been back 2 s",
        AlarmCode::RealtimeUnavailable => {
            "a real-time request was refused at start, or a thread lost SCHED_FIFO while running; latched until command 2"
        }
    }
}

fn bits(mask: u16) -> Vec<u8> {
    (0..16).filter(|b| mask & (1 << b) != 0).collect()
}

fn code(code: u16, name: &'static str) -> Code {
    Code { code, name }
}

/// The register map this tiltcam speaks.
pub fn register_map() -> RegisterMap {
    RegisterMap {
        map_version: r::MAP_VERSION,
        data_words: r::DATA_LEN,
        block_words: r::BLOCK_LEN,
        fields: FIELDS.to_vec(),
        status_bits: STATUS
            .iter()
            .map(|&(mask, name, meaning)| StatusBit { bit: mask.trailing_zeros() as u8, name, meaning })
            .collect(),
        alarm_codes: AlarmCode::ALL
            .iter()
            .filter(|&&a| a != AlarmCode::None)
            .map(|&a| Alarm {
                code: a.code(),
                name: a.name(),
                status_bits: bits(alarm_status_bits(a)),
                clears_valid: a.invalidates_measurements() || a == AlarmCode::MeasurementStale,
                raised_when: raised_when(a),
            })
            .collect(),
        invalid_reasons: InvalidReason::ALL.iter().skip(1).map(|&i| code(i.code(), i.name())).collect(),
        commands: vec![
            code(r::COMMAND_RE_REFERENCE, "re_reference"),
            code(r::COMMAND_ACK_ALARMS, "acknowledge_alarms"),
            code(r::COMMAND_FORCE_KEYFRAME, "force_keyframe"),
        ],
        command_results: vec![
            code(r::COMMAND_RESULT_IDLE, "idle"),
            code(r::COMMAND_RESULT_DONE, "done"),
            code(r::COMMAND_RESULT_REFUSED, "refused"),
            code(r::COMMAND_RESULT_BUSY, "busy"),
        ],
    }
}

impl RegisterMap {
    /// The map as tables, for a terminal.
    pub fn text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "register map v{} (offsets from [plc.map] base; 32-bit values high word first unless word_order = \"cdab\")", self.map_version);
        let _ = writeln!(
            s,
            "tiltcam writes offsets 0-{} every cycle; 20-21 are the command handshake\n",
            self.data_words - 1
        );
        let _ = writeln!(s, "{:<7} {:<15} {:<7} meaning", "offset", "name", "type");
        for f in &self.fields {
            let at =
                if f.words == 1 { f.offset.to_string() } else { format!("{}-{}", f.offset, f.offset + f.words - 1) };
            let _ = writeln!(s, "{at:<7} {:<15} {:<7} {}", f.name, f.kind, f.meaning);
        }
        let _ = writeln!(s, "\nstatus bits (offset 1):");
        for b in &self.status_bits {
            let _ = writeln!(s, "  {:>2} {:<16} {}", b.bit, b.name, b.meaning);
        }
        let _ = writeln!(s, "\nalarm codes (offset 2):");
        for a in &self.alarm_codes {
            let bits: Vec<String> = a.status_bits.iter().map(u8::to_string).collect();
            let valid = if a.clears_valid { "clears valid" } else { "" };
            let _ = writeln!(
                s,
                "  {:>2} {:<21} bits {:<3} {:<12} {}",
                a.code,
                a.name,
                bits.join(","),
                valid,
                a.raised_when
            );
        }
        let list = |v: &[Code]| v.iter().map(|c| format!("{} {}", c.code, c.name)).collect::<Vec<_>>().join(" · ");
        let _ = writeln!(s, "\ninvalid reasons (offset 16): {}", list(&self.invalid_reasons));
        let _ = writeln!(s, "commands (offset 20): {}", list(&self.commands));
        let _ = writeln!(s, "command results (offset 21): {}", list(&self.command_results));
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fields_tile_the_block_without_gaps_or_overlaps() {
        let map = register_map();
        let mut next = 0;
        for f in &map.fields {
            assert_eq!(f.offset, next, "{} starts at {}, expected {next}", f.name, f.offset);
            next += f.words;
        }
        assert_eq!(next as usize, map.block_words);
    }

    #[test]
    fn every_alarm_and_bit_is_listed_once() {
        let map = register_map();
        assert_eq!(map.alarm_codes.len(), AlarmCode::ALL.len() - 1);
        let mut all_bits: Vec<u8> = map.alarm_codes.iter().flat_map(|a| a.status_bits.clone()).collect();
        all_bits.sort();
        all_bits.dedup();
        let listed: Vec<u8> = map.status_bits.iter().map(|b| b.bit).collect();
        assert!(all_bits.iter().all(|b| listed.contains(b)), "{all_bits:?} vs {listed:?}");
        assert!(map.alarm_codes.iter().all(|a| !a.raised_when.is_empty()));
        assert!(map.text().contains("latency_us") && map.text().contains("realtime_unavailable"));
    }
}
