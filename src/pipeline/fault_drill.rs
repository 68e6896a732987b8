//! The fault drill's parts in the running appliance (`--inject-faults`): the
//! register observer, which reads what the PLC sees, and the campaign
//! thread, which asks the dispatcher for re-references and acknowledgements
//! on a channel of its own, as an operator would.

use super::error::ApplianceError;
use crate::faults::campaign::{Campaign, CampaignReport, CampaignSetup};
use crate::faults::observer::Observer;
use crate::faults::wrong_reference::CrossCheckPace;
use crate::faults::{FaultKind, FaultPlan, FaultSwitch};
use crate::plc::registers::RegisterMapConfig;
use crate::plc::server::PlcSimulator;
use crate::rt::clock::monotonic_ns;
use crate::source::synthetic::TiltHold;
use crate::stages::Shared;
use crate::supervisor::control::Pending;
use crate::supervisor::health::StageHealth;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

/// What the drill is started with.
pub(super) struct DrillStart {
    pub plan: FaultPlan,
    /// Where the observer reads the registers, and their layout.
    pub registers: (SocketAddr, RegisterMapConfig),
    pub seconds: Option<f64>,
    pub frame_period_ns: u64,
    pub switch: Arc<FaultSwitch>,
    pub shared: Arc<Shared>,
    /// The built-in simulator, which `plc_away` takes away and brings back.
    pub sim: Option<PlcSimulator>,
    /// To the supervisor's dispatcher.
    pub requests: crossbeam::channel::Sender<Pending>,
    /// The threads granted SCHED_FIFO.
    pub realtime: crate::rt::thread::SchedWatch,
    /// What `wrong_reference` needs: the synthetic cell's platform hold, the
    /// cross-check's pace (`[alarms] disagreement_streak`, `[classifier]
    /// rate_hz`; None without a model), and whether `[reference] file` is set.
    pub wrong_reference: (Option<Arc<TiltHold>>, Option<(u64, f64)>, bool),
}

/// Start the observer, then the campaign.
pub(super) fn start(d: DrillStart) -> Result<(Campaign, Observer), ApplianceError> {
    let (addr, map) = d.registers;
    let (hold, pace, reference_file) = d.wrong_reference;
    let room = crate::faults::observer::record_room(d.seconds, d.frame_period_ns, 2.0);
    let observer = Observer::spawn(addr, map, Duration::from_millis(2), room)
        .map_err(ApplianceError::part("the register observer"))?;
    let setup = CampaignSetup {
        plan: d.plan,
        switch: d.switch,
        shared: d.shared,
        sim: d.sim,
        frame_period_ns: d.frame_period_ns,
        run_ends_ns: d.seconds.map(|s| monotonic_ns() + (s * 1e9) as u64),
        requests: d.requests,
        realtime: d.realtime,
        hold,
        cross_check: pace.map(|(streak, rate_hz)| CrossCheckPace { streak, rate_hz }),
        reference_file,
    };
    let campaign = Campaign::start(setup).map_err(ApplianceError::part("the fault injector"))?;
    Ok((campaign, observer))
}

/// The drill's injected stage failure, when it is the only way the stages
/// failed: the drill injected stage_error, the stage it named failed first,
/// and every failure is that stage's. Its text, for the report.
pub(super) fn injected_failure(
    faults: Option<&CampaignReport>,
    health: &StageHealth,
    failures: &[String],
) -> Option<String> {
    let faults = faults?;
    let injected = faults.faults.iter().any(|r| r.fault == FaultKind::StageError && r.skipped.is_none());
    let stage = faults.plan.stage;
    let only_that_stage = failures.iter().all(|f| f.starts_with(&format!("{}:", stage.name())));
    (injected && health.failed_stage() == Some(stage) && !failures.is_empty() && only_that_stage)
        .then(|| failures.join("; "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::faults::campaign::FaultRecord;
    use crate::messages::StageId;

    fn record(fault: FaultKind, skipped: Option<&str>) -> FaultRecord {
        FaultRecord {
            fault,
            injected_s: 1.0,
            lasted_s: 0.0,
            visible_after_ms: Some(5.0),
            visible_after_periods: Some(0.15),
            visible_within_ms: 66.7,
            recovered_after_ms: None,
            valid_measurements_of_faulty_frames: 0,
            valid_blocks_while_shown: 0,
            measurements: 0,
            valid: 0,
            writes_resumed_after_ms: None,
            skipped: skipped.map(str::to_string),
            problem: None,
            run_ended_after_ms: None,
            ok: true,
        }
    }

    fn report(faults: Vec<FaultRecord>) -> CampaignReport {
        let mut plan = FaultPlan::parse("stage_error", 4.0, 1.0).unwrap();
        plan.stage = StageId::Pose;
        CampaignReport {
            plan,
            frame_period_ms: 33.3,
            passed: faults.len(),
            injected: faults.len(),
            faults,
            worst_visible_periods: None,
            worst_recovery_ms: None,
            worst_writes_resumed_ms: None,
            rss_kb_first: 0,
            rss_kb_last: 0,
            rss_kb_max: 0,
            rss_kb: Vec::new(),
            register_blocks_seen: 0,
            alarm_codes_seen: Vec::new(),
            status_bits_seen: Vec::new(),
        }
    }

    /// Only the drill's own stage_error ends a run as a report; any other
    /// stage failure stays the run's error (tiltcam exits 2, systemd restarts it).
    #[test]
    fn only_the_injected_failure_of_the_named_stage_is_the_drills() {
        let pose_failed = StageHealth::default();
        pose_failed.fail(StageId::Pose);
        let failures = ["pose: an injected error".to_string()];
        let injected = report(vec![record(FaultKind::StageError, None)]);
        assert_eq!(injected_failure(Some(&injected), &pose_failed, &failures).as_deref(), Some(failures[0].as_str()));
        // No drill, or a drill that injected no stage_error: a real failure.
        assert_eq!(injected_failure(None, &pose_failed, &failures), None);
        let other = report(vec![record(FaultKind::CameraStall, None)]);
        assert_eq!(injected_failure(Some(&other), &pose_failed, &failures), None);
        let skipped = report(vec![record(FaultKind::StageError, Some("the run ended"))]);
        assert_eq!(injected_failure(Some(&skipped), &pose_failed, &failures), None);
        // Another stage failed first, or failed too: a real failure.
        let orb_failed = StageHealth::default();
        orb_failed.fail(StageId::Orb);
        assert_eq!(injected_failure(Some(&injected), &orb_failed, &failures), None);
        let both = ["pose: an injected error".to_string(), "orb: cannot run ORB".to_string()];
        assert_eq!(injected_failure(Some(&injected), &pose_failed, &both), None);
        assert_eq!(injected_failure(Some(&injected), &StageHealth::default(), &[]), None);
    }
}
