//! What the OPC UA server is given of the running appliance: the pose
//! stage's latest-value slot, the supervisor's alarm, and a way to its
//! dispatcher for the methods (the same requests as `tiltcam ctl`'s, on a
//! channel of their own), and what its run adds to the report.

use crate::opcua::{Command, CommandRunner, OpcuaInputs, OpcuaStats};
use crate::plc::client::WriterShared;
use crate::supervisor::control::{self, ControlRequest, Pending};
use crate::telemetry::Percentiles;
use crossbeam::channel::Sender;
use serde::Serialize;
use std::sync::Arc;

/// What the server reads: the pose stage's slot, the supervisor's alarm
/// (the writer's shared state), the live latency record for `/metrics`.
pub(super) fn inputs(
    shared: &crate::stages::Shared,
    writer: &Arc<WriterShared>,
    requests: Sender<Pending>,
    rt_cores: Vec<usize>,
) -> OpcuaInputs {
    OpcuaInputs {
        latest: shared.handoffs.latest.clone(),
        writer: writer.clone(),
        commands: commands_through(requests),
        rt_cores,
        live: shared.intervals.live.clone(),
    }
}

/// Each method as the dispatcher's request; waits for its answer (a
/// re-reference answers when the job is done).
fn commands_through(requests: Sender<Pending>) -> CommandRunner {
    Arc::new(move |c| {
        let request = match c {
            Command::ReReference => ControlRequest::ReReference { reload: false },
            Command::ForceKeyframe => ControlRequest::ForceKeyframe,
            Command::AckAlarms => ControlRequest::AckAlarms,
        };
        control::ask(&requests, request)
    })
}

/// The OPC UA server's part of the run's report.
#[derive(Debug, Clone, Serialize)]
pub struct OpcuaReport {
    /// The endpoint clients connected to.
    pub url: String,
    /// Measurements published to the address space.
    pub published: u64,
    /// Measurements overwritten in the slot before the server took them.
    pub superseded: u64,
    /// Capture → the value handed to the subscriptions, µs (the Modbus
    /// writer's capture → acknowledged is `e2e_us`).
    pub publish_us: Percentiles,
}

impl OpcuaReport {
    pub(super) fn new(url: String, stats: &OpcuaStats) -> OpcuaReport {
        OpcuaReport {
            url,
            published: stats.published,
            superseded: stats.superseded,
            publish_us: Percentiles::of(&stats.publish_us),
        }
    }
}
