//! Register map version 1 (DESIGN.md §4): the contract with the PLC program.
//!
//! A PLC programmer writes a UDT against this table, so it only ever changes
//! together with [`MAP_VERSION`]; new fields go at the end. Offsets are from a
//! configurable base address (0-based protocol addresses; S7 `MB_HOLD_REG`
//! word N = offset N).
//!
//! | offset | name | type | meaning |
//! |---|---|---|---|
//! | 0 | map_version | UINT16 | 1 |
//! | 1 | status | UINT16 bits | see `STATUS_*` |
//! | 2 | alarm_code | UINT16 | 0 none, else the first active alarm ([`AlarmCode`]) |
//! | 3 | heartbeat | UINT16 | +1 every write cycle, wraps |
//! | 4, 5 | tilt_x, tilt_y | INT16 | 0.01°, rounded, saturated to ±327.67° |
//! | 6–7, 8–9 | tilt_x_real, tilt_y_real | REAL | degrees (IEEE-754 single) |
//! | 10, 11 | sigma_x, sigma_y | UINT16 | 0.001°, rounded, saturated to 65.535° |
//! | 12–13 | frame_seq | UINT32 | sequence number of the measured frame (low 32 bits) |
//! | 14–15 | latency_us | UINT32 | capture → registers, this measurement |
//! | 16 | invalid_reason | UINT16 | 0 when valid, else [`crate::messages::InvalidReason`] code |
//! | 17 | inliers | UINT16 | correspondences used |
//! | 18–19 | reserved | | always 0 |
//! | 20 | command | UINT16 | written by the PLC ([`COMMAND_RE_REFERENCE`] …); tiltcam clears it |
//! | 21 | command_result | UINT16 | [`COMMAND_RESULT_IDLE`] … |
//!
//! 32-bit values take two words; [`WordOrder::Abcd`] (high word first, what
//! an S7 expects) is the default.
//!
//! When a measurement is invalid, the tilt fields (INT16, REAL and sigma) keep
//! the last *valid* values and status bit 0 is clear: the PLC never reads a
//! stale value as fresh. frame_seq, latency_us, invalid_reason and inliers are
//! always those of the measurement being sent.

use crate::messages::{AlarmCode, Measurement, FRAME_KIND_KEYFRAME, FRAME_KIND_TRACKED};
use serde::Deserialize;

pub const MAP_VERSION: u16 = 1;
/// Words in the v1 block (offsets 0..=21).
pub const BLOCK_LEN: usize = 22;
/// Words tiltcam writes every cycle as a Modbus client (offsets 0..=17, the
/// data part). Offsets 20–21 belong to the command handshake and are written
/// separately, so a cyclic write can never overwrite a command the PLC has
/// just placed in offset 20.
pub const DATA_LEN: usize = 18;

/// Word offsets from the base address.
pub mod offset {
    pub const MAP_VERSION: u16 = 0;
    pub const STATUS: u16 = 1;
    pub const ALARM_CODE: u16 = 2;
    pub const HEARTBEAT: u16 = 3;
    pub const TILT_X: u16 = 4;
    pub const TILT_Y: u16 = 5;
    pub const TILT_X_REAL: u16 = 6;
    pub const TILT_Y_REAL: u16 = 8;
    pub const SIGMA_X: u16 = 10;
    pub const SIGMA_Y: u16 = 11;
    pub const FRAME_SEQ: u16 = 12;
    pub const LATENCY_US: u16 = 14;
    pub const INVALID_REASON: u16 = 16;
    pub const INLIERS: u16 = 17;
    pub const RESERVED_18: u16 = 18;
    pub const RESERVED_19: u16 = 19;
    pub const COMMAND: u16 = 20;
    pub const COMMAND_RESULT: u16 = 21;
}

// Status word (offset 1) bit masks.
/// Bit 0: this measurement may be used.
pub const STATUS_VALID: u16 = 1 << 0;
/// Bit 1: measured on a keyframe (ORB + matching).
pub const STATUS_KEYFRAME: u16 = 1 << 1;
/// Bit 2: measured on a tracked frame (LK between keyframes).
pub const STATUS_TRACKING: u16 = 1 << 2;
/// Bit 3: running degraded: a real-time request was refused (best-effort).
pub const STATUS_DEGRADED: u16 = 1 << 3;
/// Bit 4: the pipeline is behind: deadlines missed or frames dropped (alarms 21, 22).
pub const STATUS_DEADLINE_MISSED: u16 = 1 << 4;
/// Bit 5: camera fault (stalled, vanished, bad frames).
pub const STATUS_CAMERA_FAULT: u16 = 1 << 5;
/// Bit 6: a pipeline stage stalled.
pub const STATUS_STAGE_STALLED: u16 = 1 << 6;
// Bit 7 is not used (always 0): a configuration fault stops tiltcam at
// start, before any block is written.
/// Bit 8: reference fault: a re-reference failed (alarm 43).
pub const STATUS_REFERENCE_MISSING: u16 = 1 << 8;
/// Bit 9: implausible: the classifier's cross-check disagrees with the measured tilt (alarm 32).
pub const STATUS_IMPLAUSIBLE: u16 = 1 << 9;
/// Bit 15: an alarm is active (alarm_code ≠ 0).
pub const STATUS_ALARM_ACTIVE: u16 = 1 << 15;
/// Bits that come from the measurement itself; `BlockInput::extra_status`
/// cannot set them.
pub const STATUS_FROM_MEASUREMENT: u16 = STATUS_VALID | STATUS_KEYFRAME | STATUS_TRACKING;

// Command word (offset 20), written by the PLC.
pub const COMMAND_NONE: u16 = 0;
pub const COMMAND_RE_REFERENCE: u16 = 1;
pub const COMMAND_ACK_ALARMS: u16 = 2;
pub const COMMAND_FORCE_KEYFRAME: u16 = 3;
// Command result word (offset 21), written by tiltcam.
pub const COMMAND_RESULT_IDLE: u16 = 0;
pub const COMMAND_RESULT_DONE: u16 = 1;
pub const COMMAND_RESULT_REFUSED: u16 = 2;
pub const COMMAND_RESULT_BUSY: u16 = 3;

/// The status bits (besides bit 15) an active alarm implies, so the
/// supervisor raises both consistently.
pub fn alarm_status_bits(alarm: AlarmCode) -> u16 {
    match alarm {
        AlarmCode::None => 0,
        AlarmCode::CameraStalled | AlarmCode::CameraLost | AlarmCode::CameraBadFrames => STATUS_CAMERA_FAULT,
        AlarmCode::StageStalled | AlarmCode::StageFailed => STATUS_STAGE_STALLED,
        AlarmCode::DeadlineMissed | AlarmCode::FramesDropped => STATUS_DEADLINE_MISSED,
        AlarmCode::MeasurementStale | AlarmCode::InvalidStreak => 0,
        AlarmCode::ClassifierDisagrees => STATUS_IMPLAUSIBLE,
        AlarmCode::ReReferenceFailed => STATUS_REFERENCE_MISSING,
        AlarmCode::PlcLinkErrors => 0,
        AlarmCode::RealtimeUnavailable => STATUS_DEGRADED,
    }
}

/// Order of the two words of a 32-bit value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
pub enum WordOrder {
    /// High word first (big-endian words), what an S7 expects. Default.
    #[default]
    #[serde(rename = "abcd", alias = "ABCD", alias = "big")]
    Abcd,
    /// Low word first ("word swapped").
    #[serde(rename = "cdab", alias = "CDAB", alias = "little")]
    Cdab,
}

impl WordOrder {
    #[inline]
    pub fn split(self, v: u32) -> [u16; 2] {
        let hi = (v >> 16) as u16;
        let lo = v as u16;
        match self {
            WordOrder::Abcd => [hi, lo],
            WordOrder::Cdab => [lo, hi],
        }
    }

    #[inline]
    pub fn join(self, w: [u16; 2]) -> u32 {
        let (hi, lo) = match self {
            WordOrder::Abcd => (w[0], w[1]),
            WordOrder::Cdab => (w[1], w[0]),
        };
        ((hi as u32) << 16) | lo as u32
    }
}

/// Where the block sits and how 32-bit values are laid out. The
/// `[plc.map]` table of an rt-config file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegisterMapConfig {
    /// Protocol address (0-based) of offset 0.
    pub base: u16,
    pub word_order: WordOrder,
    /// Must be 1 if given: a config written for another map version is
    /// refused by [`RegisterMapConfig::validate`].
    pub version: u16,
}

impl Default for RegisterMapConfig {
    fn default() -> Self {
        RegisterMapConfig { base: 0, word_order: WordOrder::Abcd, version: MAP_VERSION }
    }
}

impl RegisterMapConfig {
    /// Checks the version and that the block fits in the 16-bit address space.
    pub fn validate(&self) -> Result<(), String> {
        if self.version != MAP_VERSION {
            return Err(format!(
                "plc.map.version = {} but this tiltcam speaks register map version {MAP_VERSION}",
                self.version
            ));
        }
        if self.base as usize + BLOCK_LEN > 0x1_0000 {
            return Err(format!(
                "plc.map.base = {}: the {BLOCK_LEN}-word block would run past address 65535",
                self.base
            ));
        }
        Ok(())
    }

    /// Protocol address of a field offset.
    pub fn addr(&self, offset: u16) -> u16 {
        self.base.wrapping_add(offset)
    }
}

/// The tilt values shown when a measurement is invalid: those of the last
/// valid one.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TiltValue {
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub sigma_x_deg: f64,
    pub sigma_y_deg: f64,
}

impl TiltValue {
    pub fn of(m: &Measurement) -> Self {
        TiltValue {
            tilt_x_deg: m.tilt_x_deg,
            tilt_y_deg: m.tilt_y_deg,
            sigma_x_deg: m.sigma_x_deg,
            sigma_y_deg: m.sigma_y_deg,
        }
    }
}

/// Everything one block is made of.
#[derive(Debug, Clone, Copy, Default)]
pub struct BlockInput {
    pub measurement: Measurement,
    /// The last valid tilt seen (used when `measurement` is invalid; zeros if
    /// there has been none).
    pub last_valid: Option<TiltValue>,
    pub heartbeat: u16,
    /// Status bits 3..15 from the supervisor / writer (`STATUS_*`); bits 0..2
    /// are masked off (they come from the measurement).
    pub extra_status: u16,
    /// [`AlarmCode`] number; non-zero also sets [`STATUS_ALARM_ACTIVE`].
    pub alarm_code: u16,
    pub latency_us: u32,
    /// Offset 21 (only meaningful where tiltcam owns the whole block, i.e.
    /// server mode and the simulator).
    pub command_result: u16,
}

/// Degrees → INT16 in 0.01°, rounded half away from zero, saturated; NaN → 0.
#[inline]
pub fn deg_to_centideg(deg: f64) -> i16 {
    // `as` from float saturates at the integer bounds and maps NaN to 0.
    (deg * 100.0).round() as i16
}

/// Degrees → UINT16 in 0.001°, rounded, saturated at 0 and 65535; NaN →
/// 65535 (an unknown uncertainty is reported as the worst one).
#[inline]
pub fn deg_to_millideg_u16(deg: f64) -> u16 {
    if deg.is_nan() {
        return u16::MAX;
    }
    (deg * 1000.0).round() as u16
}

/// Fills the whole v1 block. Never allocates.
pub fn encode(input: &BlockInput, cfg: &RegisterMapConfig, out: &mut [u16; BLOCK_LEN]) {
    let m = &input.measurement;
    let valid = m.is_valid();
    let shown = if valid { TiltValue::of(m) } else { input.last_valid.unwrap_or_default() };
    let wo = cfg.word_order;

    let mut status = input.extra_status & !STATUS_FROM_MEASUREMENT;
    if valid {
        status |= STATUS_VALID;
    }
    match m.kind {
        FRAME_KIND_KEYFRAME => status |= STATUS_KEYFRAME,
        FRAME_KIND_TRACKED => status |= STATUS_TRACKING,
        _ => {}
    }
    if input.alarm_code != 0 {
        status |= STATUS_ALARM_ACTIVE;
    }

    out[offset::MAP_VERSION as usize] = MAP_VERSION;
    out[offset::STATUS as usize] = status;
    out[offset::ALARM_CODE as usize] = input.alarm_code;
    out[offset::HEARTBEAT as usize] = input.heartbeat;
    out[offset::TILT_X as usize] = deg_to_centideg(shown.tilt_x_deg) as u16;
    out[offset::TILT_Y as usize] = deg_to_centideg(shown.tilt_y_deg) as u16;
    put32(out, offset::TILT_X_REAL, wo, (shown.tilt_x_deg as f32).to_bits());
    put32(out, offset::TILT_Y_REAL, wo, (shown.tilt_y_deg as f32).to_bits());
    out[offset::SIGMA_X as usize] = deg_to_millideg_u16(shown.sigma_x_deg);
    out[offset::SIGMA_Y as usize] = deg_to_millideg_u16(shown.sigma_y_deg);
    put32(out, offset::FRAME_SEQ, wo, m.seq as u32);
    put32(out, offset::LATENCY_US, wo, input.latency_us);
    out[offset::INVALID_REASON as usize] = if valid { 0 } else { m.invalid_reason };
    out[offset::INLIERS as usize] = m.inliers;
    out[offset::RESERVED_18 as usize] = 0;
    out[offset::RESERVED_19 as usize] = 0;
    out[offset::COMMAND as usize] = COMMAND_NONE;
    out[offset::COMMAND_RESULT as usize] = input.command_result;
}

#[inline]
fn put32(out: &mut [u16; BLOCK_LEN], off: u16, wo: WordOrder, v: u32) {
    let [a, b] = wo.split(v);
    out[off as usize] = a;
    out[off as usize + 1] = b;
}

/// A block read back from registers, for tests, tools and the demo.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DecodedBlock {
    pub map_version: u16,
    pub status: u16,
    pub alarm_code: u16,
    pub heartbeat: u16,
    pub tilt_x_centideg: i16,
    pub tilt_y_centideg: i16,
    pub tilt_x_real: f32,
    pub tilt_y_real: f32,
    pub sigma_x_millideg: u16,
    pub sigma_y_millideg: u16,
    pub frame_seq: u32,
    pub latency_us: u32,
    pub invalid_reason: u16,
    pub inliers: u16,
    pub reserved: [u16; 2],
    pub command: u16,
    pub command_result: u16,
}

impl DecodedBlock {
    pub fn valid(&self) -> bool {
        self.status & STATUS_VALID != 0
    }
    pub fn tilt_x_deg_int(&self) -> f64 {
        self.tilt_x_centideg as f64 / 100.0
    }
    pub fn tilt_y_deg_int(&self) -> f64 {
        self.tilt_y_centideg as f64 / 100.0
    }
    pub fn sigma_x_deg(&self) -> f64 {
        self.sigma_x_millideg as f64 / 1000.0
    }
    pub fn sigma_y_deg(&self) -> f64 {
        self.sigma_y_millideg as f64 / 1000.0
    }
    pub fn alarm(&self) -> Option<AlarmCode> {
        AlarmCode::from_code(self.alarm_code)
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("register block has {got} words, the v1 map needs at least {need}")]
    TooShort { got: usize, need: usize },
}

/// Decodes a v1 block. At least [`DATA_LEN`] words are needed; offsets 18–21
/// read as 0 when the slice stops before them. The map_version word is
/// returned as read (the caller decides what to do with another version).
pub fn decode(words: &[u16], word_order: WordOrder) -> Result<DecodedBlock, DecodeError> {
    if words.len() < DATA_LEN {
        return Err(DecodeError::TooShort { got: words.len(), need: DATA_LEN });
    }
    let at = |o: u16| words.get(o as usize).copied().unwrap_or(0);
    let w32 = |o: u16| word_order.join([at(o), at(o + 1)]);
    Ok(DecodedBlock {
        map_version: at(offset::MAP_VERSION),
        status: at(offset::STATUS),
        alarm_code: at(offset::ALARM_CODE),
        heartbeat: at(offset::HEARTBEAT),
        tilt_x_centideg: at(offset::TILT_X) as i16,
        tilt_y_centideg: at(offset::TILT_Y) as i16,
        tilt_x_real: f32::from_bits(w32(offset::TILT_X_REAL)),
        tilt_y_real: f32::from_bits(w32(offset::TILT_Y_REAL)),
        sigma_x_millideg: at(offset::SIGMA_X),
        sigma_y_millideg: at(offset::SIGMA_Y),
        frame_seq: w32(offset::FRAME_SEQ),
        latency_us: w32(offset::LATENCY_US),
        invalid_reason: at(offset::INVALID_REASON),
        inliers: at(offset::INLIERS),
        reserved: [at(offset::RESERVED_18), at(offset::RESERVED_19)],
        command: at(offset::COMMAND),
        command_result: at(offset::COMMAND_RESULT),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::InvalidReason;

    fn meas(x: f64, y: f64) -> Measurement {
        Measurement {
            seq: 7,
            t_capture_ns: 1,
            t_measured_ns: 2,
            tilt_x_deg: x,
            tilt_y_deg: y,
            sigma_x_deg: 0.004,
            sigma_y_deg: 0.0056,
            inliers: 321,
            valid: 1,
            kind: FRAME_KIND_KEYFRAME,
            ..Default::default()
        }
    }

    fn enc(input: &BlockInput, wo: WordOrder) -> [u16; BLOCK_LEN] {
        let mut out = [0xFFFFu16; BLOCK_LEN];
        encode(input, &RegisterMapConfig { word_order: wo, ..Default::default() }, &mut out);
        out
    }

    #[test]
    fn layout_matches_the_v1_table() {
        let input = BlockInput {
            measurement: Measurement { seq: 0x0001_0002, ..meas(1.5, -2.25) },
            heartbeat: 0xBEEF,
            extra_status: STATUS_DEGRADED | STATUS_VALID | STATUS_TRACKING,
            alarm_code: AlarmCode::RealtimeUnavailable.code(),
            latency_us: 0x0003_0004,
            command_result: COMMAND_RESULT_DONE,
            ..Default::default()
        };
        let w = enc(&input, WordOrder::Abcd);
        assert_eq!(w[0], 1);
        // valid + keyframe from the measurement, degraded + alarm active from outside;
        // the TRACKING bit passed in extra_status is masked off.
        assert_eq!(w[1], STATUS_VALID | STATUS_KEYFRAME | STATUS_DEGRADED | STATUS_ALARM_ACTIVE);
        assert_eq!(w[2], 60);
        assert_eq!(w[3], 0xBEEF);
        assert_eq!(w[4], 150);
        assert_eq!(w[5] as i16, -225);
        assert_eq!([w[6], w[7]], [0x3FC0, 0x0000]); // 1.5f32 = 0x3FC00000
        assert_eq!([w[8], w[9]], [0xC010, 0x0000]); // -2.25f32 = 0xC0100000
        assert_eq!(w[10], 4);
        assert_eq!(w[11], 6); // 5.6 millideg rounds to 6
        assert_eq!([w[12], w[13]], [0x0001, 0x0002]);
        assert_eq!([w[14], w[15]], [0x0003, 0x0004]);
        assert_eq!(w[16], 0);
        assert_eq!(w[17], 321);
        assert_eq!([w[18], w[19], w[20], w[21]], [0, 0, 0, 1]);
    }

    #[test]
    fn int16_and_real_agree() {
        for i in -1000..=1000 {
            let deg = i as f64 * 0.0137;
            let w = enc(&BlockInput { measurement: meas(deg, -deg), ..Default::default() }, WordOrder::Abcd);
            let d = decode(&w, WordOrder::Abcd).unwrap();
            assert!((d.tilt_x_deg_int() - d.tilt_x_real as f64).abs() <= 0.005 + 1e-5, "{deg}");
            assert!((d.tilt_y_deg_int() - d.tilt_y_real as f64).abs() <= 0.005 + 1e-5, "{deg}");
            assert_eq!(d.tilt_x_real, deg as f32);
            assert_eq!(d.tilt_x_centideg, -d.tilt_y_centideg);
        }
    }

    #[test]
    fn rounding_and_saturation() {
        assert_eq!(deg_to_centideg(0.004), 0);
        assert_eq!(deg_to_centideg(0.005), 1);
        assert_eq!(deg_to_centideg(-0.005), -1);
        assert_eq!(deg_to_centideg(-0.0149), -1);
        assert_eq!(deg_to_centideg(327.67), 32767);
        assert_eq!(deg_to_centideg(400.0), i16::MAX);
        assert_eq!(deg_to_centideg(-400.0), i16::MIN);
        assert_eq!(deg_to_centideg(f64::INFINITY), i16::MAX);
        assert_eq!(deg_to_centideg(f64::NAN), 0);
        assert_eq!(deg_to_millideg_u16(0.0004), 0);
        assert_eq!(deg_to_millideg_u16(0.0005), 1);
        assert_eq!(deg_to_millideg_u16(-1.0), 0);
        assert_eq!(deg_to_millideg_u16(70.0), u16::MAX);
        assert_eq!(deg_to_millideg_u16(f64::NAN), u16::MAX);
        // Saturated INT16, but the REAL still carries the value.
        let w = enc(&BlockInput { measurement: meas(-400.0, 12.0), ..Default::default() }, WordOrder::Abcd);
        let d = decode(&w, WordOrder::Abcd).unwrap();
        assert_eq!(d.tilt_x_centideg, i16::MIN);
        assert_eq!(d.tilt_x_real, -400.0);
    }

    #[test]
    fn word_order_swaps_every_32_bit_field() {
        let input = BlockInput {
            measurement: Measurement { seq: 0xAAAA_5555, ..meas(-3.75, 0.1) },
            latency_us: 0x1234_5678,
            ..Default::default()
        };
        let a = enc(&input, WordOrder::Abcd);
        let c = enc(&input, WordOrder::Cdab);
        for off in [6usize, 8, 12, 14] {
            assert_eq!([a[off], a[off + 1]], [c[off + 1], c[off]], "offset {off}");
        }
        for off in [0usize, 1, 2, 3, 4, 5, 10, 11, 16, 17, 18, 19, 20, 21] {
            assert_eq!(a[off], c[off], "offset {off}");
        }
        assert_eq!([c[12], c[13]], [0x5555, 0xAAAA]);
        assert_eq!([c[14], c[15]], [0x5678, 0x1234]);
        let da = decode(&a, WordOrder::Abcd).unwrap();
        let dc = decode(&c, WordOrder::Cdab).unwrap();
        assert_eq!(da, dc);
        assert_eq!(da.frame_seq, 0xAAAA_5555);
        assert_eq!(da.latency_us, 0x1234_5678);
        assert_eq!(da.tilt_x_real, -3.75);
        // Read with the wrong order it is not the same value.
        assert_ne!(decode(&c, WordOrder::Abcd).unwrap().frame_seq, 0xAAAA_5555);
    }

    #[test]
    fn negative_angles_are_twos_complement() {
        let w = enc(&BlockInput { measurement: meas(-0.01, -9.99), ..Default::default() }, WordOrder::Abcd);
        assert_eq!(w[4], 0xFFFF);
        assert_eq!(w[5], (-999i16) as u16);
        let d = decode(&w, WordOrder::Abcd).unwrap();
        assert_eq!(d.tilt_x_centideg, -1);
        assert_eq!(d.tilt_y_deg_int(), -9.99);
        assert!(d.tilt_y_real < 0.0);
    }

    #[test]
    fn invalid_keeps_last_valid_tilt_but_clears_valid() {
        let good = meas(2.5, -1.25);
        let bad = Measurement {
            seq: 8,
            tilt_x_deg: 99.0,
            tilt_y_deg: 99.0,
            sigma_x_deg: 9.0,
            sigma_y_deg: 9.0,
            inliers: 5,
            valid: 0,
            invalid_reason: InvalidReason::TooFewInliers.code(),
            kind: FRAME_KIND_TRACKED,
            ..Default::default()
        };
        let w = enc(
            &BlockInput { measurement: bad, last_valid: Some(TiltValue::of(&good)), ..Default::default() },
            WordOrder::Abcd,
        );
        let d = decode(&w, WordOrder::Abcd).unwrap();
        assert!(!d.valid());
        assert_eq!(d.status & STATUS_TRACKING, STATUS_TRACKING);
        assert_eq!((d.tilt_x_centideg, d.tilt_y_centideg), (250, -125));
        assert_eq!((d.tilt_x_real, d.tilt_y_real), (2.5, -1.25));
        assert_eq!((d.sigma_x_millideg, d.sigma_y_millideg), (4, 6));
        // Per-measurement fields are this measurement's.
        assert_eq!(d.frame_seq, 8);
        assert_eq!(d.inliers, 5);
        assert_eq!(d.invalid_reason, InvalidReason::TooFewInliers.code());
        // No valid measurement yet: zeros, still invalid.
        let w = enc(&BlockInput { measurement: bad, ..Default::default() }, WordOrder::Abcd);
        let d = decode(&w, WordOrder::Abcd).unwrap();
        assert_eq!((d.tilt_x_centideg, d.tilt_x_real, d.sigma_x_millideg), (0, 0.0, 0));
        assert!(!d.valid());
    }

    #[test]
    fn valid_measurement_never_reports_a_reason() {
        let m = Measurement { invalid_reason: 5, ..meas(0.0, 0.0) };
        let w = enc(&BlockInput { measurement: m, ..Default::default() }, WordOrder::Abcd);
        assert_eq!(w[16], 0);
    }

    #[test]
    fn alarm_codes_are_stable_and_unique() {
        let expect: [(AlarmCode, u16); 13] = [
            (AlarmCode::None, 0),
            (AlarmCode::CameraStalled, 10),
            (AlarmCode::CameraLost, 11),
            (AlarmCode::CameraBadFrames, 12),
            (AlarmCode::StageStalled, 20),
            (AlarmCode::StageFailed, 23),
            (AlarmCode::DeadlineMissed, 21),
            (AlarmCode::FramesDropped, 22),
            (AlarmCode::MeasurementStale, 30),
            (AlarmCode::InvalidStreak, 31),
            (AlarmCode::ReReferenceFailed, 43),
            (AlarmCode::PlcLinkErrors, 50),
            (AlarmCode::RealtimeUnavailable, 60),
        ];
        for (a, c) in expect {
            assert_eq!(a.code(), c, "{}", a.name());
            assert_eq!(AlarmCode::from_code(c), Some(a));
        }
        let mut names: Vec<_> = AlarmCode::ALL.iter().map(|a| a.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), AlarmCode::ALL.len());
        assert_eq!(AlarmCode::from_code(1), None);
        // Never used: a config, calibration or reference fault stops tiltcam at start.
        for unused in [40, 41, 42] {
            assert_eq!(AlarmCode::from_code(unused), None);
        }
    }

    #[test]
    fn config_from_toml_shape() {
        #[derive(Deserialize)]
        struct Doc {
            map: RegisterMapConfig,
        }
        let d: Doc = toml::from_str("[map]\nbase = 100\nword_order = \"cdab\"\n").unwrap();
        assert_eq!(d.map, RegisterMapConfig { base: 100, word_order: WordOrder::Cdab, version: 1 });
        assert!(d.map.validate().is_ok());
        let d: Doc = toml::from_str("[map]\n").unwrap();
        assert_eq!(d.map, RegisterMapConfig::default());
        assert!(toml::from_str::<Doc>("[map]\nbse = 1\n").is_err());
        let d: Doc = toml::from_str("[map]\nversion = 2\n").unwrap();
        assert!(d.map.validate().unwrap_err().contains("version"));
        let d: Doc = toml::from_str("[map]\nbase = 65530\n").unwrap();
        assert!(d.map.validate().is_err());
    }

    #[test]
    fn decode_needs_the_data_part() {
        assert_eq!(decode(&[0; 17], WordOrder::Abcd), Err(DecodeError::TooShort { got: 17, need: 18 }));
        let d = decode(&[1; 18], WordOrder::Abcd).unwrap();
        assert_eq!((d.command, d.command_result), (0, 0));
    }
}
