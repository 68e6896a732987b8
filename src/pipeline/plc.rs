//! The appliance's PLC link: where the writer sends (a PLC, the built-in
//! simulator, or nowhere), and what the summary says about it at the end.

use super::error::PipelineError;
use crate::plc::client::{PlcClientConfig, WriterStats};
use crate::plc::registers::{decode, WordOrder};
use crate::plc::server::PlcSimulator;
use crate::telemetry::summary::{PlcSummary, ReceivedBlock};

/// Where the PLC writer sends the measurements.
#[derive(Debug, Clone)]
pub enum PlcLink {
    /// No PLC: nothing is written (server mode may still serve the registers).
    Off,
    /// The PLC at the config's address.
    Client(PlcClientConfig),
    /// The built-in PLC simulator on loopback, started with the appliance;
    /// the config's address is replaced by the simulator's.
    Simulator(PlcClientConfig),
}

impl PlcLink {
    /// "off", "client" or "simulator", as the summary names it.
    pub fn mode(&self) -> &'static str {
        match self {
            PlcLink::Off => "off",
            PlcLink::Client(_) => "client",
            PlcLink::Simulator(_) => "simulator",
        }
    }

    /// The writer's settings, when there is a writer.
    pub fn client(&self) -> Option<&PlcClientConfig> {
        match self {
            PlcLink::Off => None,
            PlcLink::Client(c) | PlcLink::Simulator(c) => Some(c),
        }
    }
}

/// What the simulator holds at the end, decoded with the writer's word order.
pub(super) fn received_block(sim: &PlcSimulator, order: WordOrder) -> Result<ReceivedBlock, PipelineError> {
    let b = decode(&sim.snapshot(), order).map_err(PipelineError::SimulatorBlock)?;
    Ok(ReceivedBlock {
        writes_received: sim.writes_received(),
        heartbeat: b.heartbeat,
        frame_seq: b.frame_seq,
        tilt_x_deg: b.tilt_x_real as f64,
        tilt_y_deg: b.tilt_y_real as f64,
        valid: b.valid(),
    })
}

/// The summary's account of the link.
pub(super) fn summary(mode: &str, c: &PlcClientConfig, w: &WriterStats, received: Option<ReceivedBlock>) -> PlcSummary {
    PlcSummary {
        mode: mode.to_string(),
        addr: c.addr.to_string(),
        writes: w.written,
        measurements_sent: w.measurements_sent,
        superseded: w.superseded,
        timeouts: w.timeouts,
        errors: w.errors,
        reconnects: w.reconnects,
        last_heartbeat: w.last_heartbeat,
        received,
    }
}
