//! Fault injection through the real pipeline (`tiltcam run --inject-faults`,
//! `tiltcam demo --inject-faults`): the camera stalls, vanishes and comes
//! back, delivers corrupt, black or saturated frames; a stage gets stuck; a
//! CPU hog competes; the PLC goes away and comes back. A register observer
//! reads what the PLC sees over Modbus while it happens, and the campaign
//! reports, per fault, when it was injected, when the registers showed it,
//! and when they showed recovery.
//!
//! - `source`: the camera wrapper that stalls, vanishes or spoils frames.
//! - `observer`: polls the PLC's registers (Modbus TCP) every few ms.
//! - `campaign`: the schedule thread, the CPU hog, the PLC restart.
//! - `report`: each fault held against the registers and the measurements.
//! - `wrong_reference`: a re-reference taught at +5° on purpose (alarm 32).

pub mod campaign;
pub mod observer;
pub mod report;
pub mod source;
pub mod wrong_reference;

use crate::messages::StageId;
use serde::Serialize;
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::time::Duration;

/// One kind of fault the campaign injects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// The camera delivers nothing (the driver times out).
    CameraStall,
    /// The camera is unplugged, then plugged back in.
    CameraVanish,
    /// Frames arrive truncated (the wrong size): the source refuses them.
    CorruptFrames,
    /// All-black frames (lens covered, light off).
    BlackFrames,
    /// All-white frames (sensor saturated).
    SaturatedFrames,
    /// Frames arrive already older than the stale budget (a driver's queue
    /// backed up): every one is dropped as stale.
    StaleFrames,
    /// A stage (`--fault-stage`, ORB by default) stops, as if stuck.
    StageStall,
    /// The undistort stage (every frame passes it) takes three frame
    /// periods per frame while it goes on beating: deadlines are missed and
    /// frames dropped.
    SlowStage,
    /// Busy threads on every core compete with the pipeline.
    CpuHog,
    /// The PLC's Modbus server goes away, then comes back (built-in simulator only).
    PlcAway,
    /// A re-reference is asked for while the camera sees black: the desk
    /// refuses it (alarm 43, latched) and the reference in force stays;
    /// the drill then acknowledges alarms, as the operator would.
    RereferenceBlind,
    /// A stage (`--fault-stage`) is lowered from SCHED_FIFO to SCHED_OTHER
    /// while running, as `chrt -o -p 0 TID` would: status bit 3 while it
    /// lasts, alarm 60 until acknowledged. Needs a stage granted SCHED_FIFO.
    RtLost,
    /// The platform held at +5° and a re-reference taught there, as an
    /// operator might by mistake: the measurement reads 0° and stays valid,
    /// the classifier's cross-check disagrees (alarm 32, bit 9). Needs the
    /// synthetic cell and `[classifier] model` (campaign's wrong_reference.rs).
    WrongReference,
    /// A stage's loop (`--fault-stage`) fails with an error: alarm 23, and
    /// the appliance ends the run. The last fault of "all"; not in "recoverable".
    StageError,
}

impl FaultKind {
    /// What "all" injects, in this order: every fault, stage_error last (it ends the run).
    pub const ALL: [FaultKind; 14] = [
        FaultKind::CameraStall,
        FaultKind::CameraVanish,
        FaultKind::CorruptFrames,
        FaultKind::BlackFrames,
        FaultKind::SaturatedFrames,
        FaultKind::StaleFrames,
        FaultKind::StageStall,
        FaultKind::SlowStage,
        FaultKind::CpuHog,
        FaultKind::PlcAway,
        FaultKind::RereferenceBlind,
        FaultKind::RtLost,
        FaultKind::WrongReference,
        FaultKind::StageError,
    ];

    /// What "recoverable" injects (a soak goes round it for hours): every
    /// fault the appliance recovers from, which is `ALL` but its last,
    /// stage_error.
    pub const RECOVERABLE: [FaultKind; 13] = {
        assert!(matches!(Self::ALL[Self::ALL.len() - 1], FaultKind::StageError), "stage_error must come last in ALL");
        match Self::ALL.first_chunk() {
            Some(drill) => *drill,
            None => unreachable!(),
        }
    };

    pub fn name(self) -> &'static str {
        match self {
            FaultKind::CameraStall => "camera_stall",
            FaultKind::CameraVanish => "camera_vanish",
            FaultKind::CorruptFrames => "corrupt_frames",
            FaultKind::BlackFrames => "black_frames",
            FaultKind::SaturatedFrames => "saturated_frames",
            FaultKind::StaleFrames => "stale_frames",
            FaultKind::StageStall => "stage_stall",
            FaultKind::SlowStage => "slow_stage",
            FaultKind::CpuHog => "cpu_hog",
            FaultKind::PlcAway => "plc_away",
            FaultKind::RereferenceBlind => "rereference_blind",
            FaultKind::RtLost => "rt_lost",
            FaultKind::WrongReference => "wrong_reference",
            FaultKind::StageError => "stage_error",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|k| k.name() == s)
    }

    /// The alarm that names this fault, for the faults that have one. Their
    /// visibility is judged on it, not on any alarm: on a loaded host the
    /// camera can run late and raise camera_stalled by itself, and that is
    /// not a stalled stage showing. The frame faults show by the valid bit.
    pub fn own_alarm(self) -> Option<crate::messages::AlarmCode> {
        use crate::messages::AlarmCode;
        match self {
            FaultKind::CameraStall => Some(AlarmCode::CameraStalled),
            FaultKind::CameraVanish => Some(AlarmCode::CameraLost),
            FaultKind::StageStall => Some(AlarmCode::StageStalled),
            FaultKind::StageError => Some(AlarmCode::StageFailed),
            FaultKind::RereferenceBlind => Some(AlarmCode::ReReferenceFailed),
            FaultKind::RtLost => Some(AlarmCode::RealtimeUnavailable),
            FaultKind::WrongReference => Some(AlarmCode::ClassifierDisagrees),
            _ => None,
        }
    }

    /// Must the registers show this fault (valid cleared, or an alarm)? A
    /// CPU hog is a stress, not a fault of the measurement; while the PLC is
    /// away nobody can show it anything.
    pub fn must_be_visible(self) -> bool {
        // A slow stage's measurements are late, not wrong: alarm 21 follows
        // once the late ones are a rate (the last second's), not within two periods.
        !matches!(self, FaultKind::CpuHog | FaultKind::PlcAway | FaultKind::SlowStage)
    }

    /// Is the measurement meant to stay valid while the fault is shown, so
    /// that "no valid block while shown" does not apply? A stage without
    /// real-time still measures correctly: late perhaps (alarms 21, 22 would
    /// say so), not wrong. A wrong reference is the mistake only the
    /// cross-check sees: the geometric method measures validly against it.
    pub fn measurement_stays_valid(self) -> bool {
        matches!(self, FaultKind::RtLost | FaultKind::WrongReference)
    }

    /// Handled by the camera wrapper.
    pub fn is_camera(self) -> bool {
        matches!(
            self,
            FaultKind::CameraStall
                | FaultKind::CameraVanish
                | FaultKind::CorruptFrames
                | FaultKind::BlackFrames
                | FaultKind::SaturatedFrames
                | FaultKind::StaleFrames
        )
    }

    fn code(self) -> u8 {
        Self::ALL.iter().position(|&k| k == self).expect("in ALL") as u8 + 1
    }

    fn from_code(c: u8) -> Option<Self> {
        (c as usize).checked_sub(1).and_then(|i| Self::ALL.get(i).copied())
    }
}

/// Why `--inject-faults` and its options were refused (the option is named in each).
#[derive(Debug, thiserror::Error)]
pub enum FaultArgsError {
    #[error("--inject-faults: unknown fault {name:?}; use \"all\", \"recoverable\" or some of {}", FaultKind::ALL.map(FaultKind::name).join(", "))]
    UnknownFault { name: String },
    #[error("--inject-faults: no fault named")]
    NoFault,
    #[error("--fault-every ({every_s} s) must be longer than --fault-duration ({duration_s} s), both > 0")]
    Timing { every_s: f64, duration_s: f64 },
    #[error("--fault-stage {named:?}: use undistort, orb, match, pose or track")]
    Stage { named: String },
}

/// What to inject and when: fault `i` (of `faults`, in turn) starts at
/// `first_after + i * every` and lasts `duration` (the PLC stays away `plc_away`).
#[derive(Debug, Clone, Serialize)]
pub struct FaultPlan {
    pub faults: Vec<FaultKind>,
    #[serde(with = "secs")]
    pub every: Duration,
    #[serde(with = "secs")]
    pub duration: Duration,
    #[serde(with = "secs")]
    pub plc_away: Duration,
    #[serde(with = "secs")]
    pub first_after: Duration,
    /// Stop after this many faults (None: go round until the run ends).
    pub count: Option<usize>,
    /// The stage stage_stall stops and stage_error fails.
    #[serde(serialize_with = "stage_name")]
    pub stage: StageId,
}

fn stage_name<S: serde::Serializer>(s: &StageId, ser: S) -> Result<S::Ok, S::Error> {
    ser.serialize_str(s.name())
}

mod secs {
    pub fn serialize<S: serde::Serializer>(d: &std::time::Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(d.as_secs_f64())
    }
}

impl FaultPlan {
    /// `spec`: "all" (`FaultKind::ALL`), "recoverable"
    /// (`FaultKind::RECOVERABLE`), or fault names separated by commas (see
    /// `FaultKind::name`).
    pub fn parse(spec: &str, every_s: f64, duration_s: f64) -> Result<Self, FaultArgsError> {
        let faults = if spec.trim() == "all" {
            FaultKind::ALL.to_vec()
        } else if spec.trim() == "recoverable" {
            FaultKind::RECOVERABLE.to_vec()
        } else {
            let mut v = Vec::new();
            for name in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
                match FaultKind::parse(name) {
                    Some(k) => v.push(k),
                    None => return Err(FaultArgsError::UnknownFault { name: name.to_string() }),
                }
            }
            v
        };
        if faults.is_empty() {
            return Err(FaultArgsError::NoFault);
        }
        // Written so that NaN fails too.
        if duration_s.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
            || every_s.partial_cmp(&duration_s) != Some(std::cmp::Ordering::Greater)
        {
            return Err(FaultArgsError::Timing { every_s, duration_s });
        }
        // The PLC stays away 5 s (the drill) unless the slot is shorter.
        let plc_away = Duration::from_secs_f64(5.0_f64.min(every_s * 0.5).max(duration_s.min(every_s * 0.5)));
        Ok(FaultPlan {
            faults,
            every: Duration::from_secs_f64(every_s),
            duration: Duration::from_secs_f64(duration_s),
            plc_away,
            // Let the pipeline settle (first keyframe, PLC link up) first.
            first_after: Duration::from_secs_f64((every_s * 0.5).min(5.0)),
            count: None,
            stage: StageId::Orb,
        })
    }
}

/// `--inject-faults` and its timing, for `tiltcam run` and `tiltcam demo`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct FaultArgs {
    /// Inject faults while running and report on each (when injected, when the
    /// registers showed it, when they showed recovery): "all" (every one, in
    /// this order, stage_error last), "recoverable" (all but stage_error), or
    /// some of camera_stall, camera_vanish, corrupt_frames, black_frames,
    /// saturated_frames, stale_frames, stage_stall, slow_stage, cpu_hog,
    /// plc_away, rereference_blind, rt_lost, wrong_reference, stage_error
    /// (comma-separated). stage_error ends the run (alarm 23); the exit
    /// status is the drill's verdict, 0 when every fault met its targets.
    #[arg(long, value_name = "FAULTS")]
    pub inject_faults: Option<String>,
    /// The stage stage_stall stops, rt_lost lowers and stage_error fails:
    /// undistort, orb, match, pose or track.
    #[arg(long, default_value = "orb", value_name = "STAGE")]
    pub fault_stage: String,
    /// One fault every this many seconds, in turn.
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    pub fault_every: f64,
    /// How long each fault lasts (the PLC stays away 5 s, or half a slot if shorter).
    #[arg(long, default_value_t = 3.0, value_name = "S")]
    pub fault_duration: f64,
    /// Stop injecting after this many faults (default: go round until the run ends).
    #[arg(long, value_name = "N")]
    pub fault_count: Option<usize>,
}

impl FaultArgs {
    pub fn plan(&self) -> Result<Option<FaultPlan>, FaultArgsError> {
        let plan = self
            .inject_faults
            .as_deref()
            .map(|spec| FaultPlan::parse(spec, self.fault_every, self.fault_duration))
            .transpose()?;
        let Some(plan) = plan else { return Ok(None) };
        let named =
            if self.fault_stage.is_empty() { Some(StageId::Orb) } else { StageId::from_name(&self.fault_stage) };
        let stage = match named {
            Some(s) if !matches!(s, StageId::Capture | StageId::Writer) => s,
            _ => return Err(FaultArgsError::Stage { named: self.fault_stage.clone() }),
        };
        Ok(Some(FaultPlan { count: self.fault_count, stage, ..plan }))
    }
}

/// The camera fault in force, shared by the campaign (sets it) and the
/// camera wrapper (obeys it and notes when the first frame felt it).
#[derive(Default)]
pub struct FaultSwitch {
    camera: AtomicU8,
    /// Monotonic ns when the wrapper first acted on the current camera fault (0: not yet).
    onset_ns: AtomicU64,
}

impl FaultSwitch {
    pub fn set_camera(&self, fault: Option<FaultKind>) {
        self.onset_ns.store(0, Ordering::Release);
        self.camera.store(fault.map_or(0, FaultKind::code), Ordering::Release);
    }

    pub fn camera(&self) -> Option<FaultKind> {
        FaultKind::from_code(self.camera.load(Ordering::Acquire))
    }

    /// The wrapper acted on the fault at `t_ns` (kept only the first time).
    pub fn note_onset(&self, t_ns: u64) {
        let _ = self.onset_ns.compare_exchange(0, t_ns, Ordering::AcqRel, Ordering::Acquire);
    }

    pub fn onset_ns(&self) -> Option<u64> {
        match self.onset_ns.load(Ordering::Acquire) {
            0 => None,
            t => Some(t),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_parse_names_and_refuse_unknown_ones() {
        let p = FaultPlan::parse("all", 30.0, 3.0).unwrap();
        assert_eq!(p.faults, FaultKind::ALL);
        assert_eq!(p.faults.last(), Some(&FaultKind::StageError), "stage_error ends the run: last");
        let p = FaultPlan::parse("recoverable", 30.0, 3.0).unwrap();
        assert!(!p.faults.contains(&FaultKind::StageError) && p.faults.len() == FaultKind::ALL.len() - 1);
        assert_eq!(p.plc_away, Duration::from_secs(5));
        let p = FaultPlan::parse("camera_stall, black_frames", 4.0, 1.0).unwrap();
        assert_eq!(p.faults, vec![FaultKind::CameraStall, FaultKind::BlackFrames]);
        assert_eq!(p.plc_away, Duration::from_secs(2));
        let e = FaultPlan::parse("camera_stall,lightning", 30.0, 3.0).unwrap_err().to_string();
        assert!(e.contains("lightning") && e.contains("camera_vanish"), "{e}");
        assert!(FaultPlan::parse("all", 3.0, 3.0).is_err());
    }

    #[test]
    fn the_switch_keeps_the_first_onset_only() {
        let s = FaultSwitch::default();
        assert_eq!(s.camera(), None);
        s.set_camera(Some(FaultKind::BlackFrames));
        assert_eq!(s.camera(), Some(FaultKind::BlackFrames));
        s.note_onset(10);
        s.note_onset(20);
        assert_eq!(s.onset_ns(), Some(10));
        s.set_camera(None);
        assert_eq!((s.camera(), s.onset_ns()), (None, None));
        for k in FaultKind::ALL {
            assert_eq!(FaultKind::from_code(k.code()), Some(k));
            assert_eq!(FaultKind::parse(k.name()), Some(k));
        }
    }
}
