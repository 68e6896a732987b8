//! What the appliance is started with, besides its source and reference,
//! and what its run reports.

use super::plc::PlcLink;
use super::stages::PipelineSpec;
use crate::faults::campaign::CampaignReport;
use crate::faults::FaultPlan;
use crate::plc::server::PlcServerConfig;
use crate::supervisor::SupervisorStats;
use crate::telemetry::report::ReportPlan;
use crate::telemetry::summary::Summary;
use serde::Serialize;
use std::path::PathBuf;

/// Everything the appliance is started with, besides its source and reference.
pub struct ApplianceSpec {
    pub pipeline: PipelineSpec,
    /// The camera's frame rate (the watchdog's period, the fault timing).
    pub fps: f64,
    pub plc: PlcLink,
    /// Server mode: serve the registers to a PLC that polls.
    pub server: Option<PlcServerConfig>,
    /// `--report DIR`: latency reports while running and at the end.
    pub report: Option<ReportPlan>,
    /// `--inject-faults`: the faults to inject, and their timing.
    pub faults: Option<FaultPlan>,
    /// Listen for `tiltcam ctl` here.
    pub control: Option<PathBuf>,
    /// `[reference] file`: what a re-reference saves to and reloads from.
    pub reference_file: Option<PathBuf>,
    /// How long the run lasts (None: until the source ends or the caller stops it).
    pub seconds: Option<f64>,
    /// `[rt] lock_memory`: mlockall before the threads start.
    pub lock_memory: bool,
    /// `[alarms]`: when the supervisor's rate and streak alarms are raised.
    pub alarms: crate::supervisor::conditions::AlarmLimits,
    /// `[web]` / `--web`: serve the page and `/metrics` (when it has `listen`).
    pub web: Option<crate::web::WebConfig>,
    /// `[classifier] model`: the classifier's cross-check (alarm 32).
    pub cross_check: Option<super::cross_check::CrossCheckSpec>,
    /// `[opcua]` / `--opcua`: the OPC UA server (when it has an `endpoint`).
    pub opcua: Option<crate::opcua::OpcuaConfig>,
}

/// The run's report (`tiltcam demo --json`): the telemetry summary, and
/// what the supervisor, server mode and the fault campaign add.
#[derive(Debug, Clone, Serialize)]
pub struct ApplianceReport {
    #[serde(flatten)]
    pub summary: Summary,
    /// The drill's stage_error: the stage failure it injected, which ended
    /// the run (any other stage failure is the run's error, not a report).
    pub stage_failure: Option<String>,
    /// Alarms the watchdog raised during the run (when, and when they cleared).
    pub supervisor: SupervisorStats,
    /// Server mode: blocks published for polling PLCs.
    pub served_blocks: Option<u64>,
    /// `--inject-faults`: every fault, when the registers showed it and its recovery.
    pub faults: Option<CampaignReport>,
    /// `[classifier] model`: what the cross-check classified and compared.
    pub cross_check: Option<crate::measure::classify::cross_check::CrossCheckReport>,
    /// The OPC UA server: what it published, and its publish latency.
    pub opcua: Option<super::opcua::OpcuaReport>,
}
