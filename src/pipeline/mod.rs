//! Wiring the appliance: every thread it runs, from one table
//! (`table.rs`): the stage threads (`stages.rs`: one pinned thread per
//! stage, linked by iceoryx2 services, started together and drained in
//! order on stop) and the parts around them (`appliance.rs`: the PLC
//! simulator and writer, the latency reporter, server mode, the
//! re-reference desk, the control socket, the classifier's cross-check
//! (`cross_check.rs`), the supervisor, the fault campaign). The pipeline owns their end too: each part within its time
//! (`shutdown.rs`), one that does not end named in the error.
//!
//! Also here: swapping the reference of the running stages
//! (`reference.rs`) and the re-reference job that teaches a new one
//! (`rereference.rs`).

pub mod appliance;
pub mod cross_check;
pub mod error;
mod fault_drill;
pub mod opcua;
pub mod plc;
pub mod reference;
pub mod report;
pub mod rereference;
mod shutdown;
mod spec;
pub mod stages;
pub mod table;
mod web;

pub use appliance::{Appliance, ApplianceReport, ApplianceSpec};
pub use error::{ApplianceError, PipelineError};
pub use opcua::OpcuaReport;
pub use plc::PlcLink;
pub use reference::{InstallError, ReferenceControl};
pub use stages::{start, PipelineReport, PipelineSpec, Running};
pub use table::ThreadsConfig;
