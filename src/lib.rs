//! tiltcam — a vision inclinometer for industrial assembly platforms.
//!
//! A fixed camera watches the platform; the pipeline (capture → undistort →
//! ORB → match/NMS → PnP-LM → PLC writer) measures the platform's tilt about
//! its own x and y axes against a level reference, and writes every
//! measurement to the cell's PLC over Modbus TCP. See DESIGN.md in the shared
//! folder and the README for the whole picture.

pub mod app;
pub mod camera;
pub mod dataset;
pub mod faults;
pub mod geometry;
pub mod measure;
pub mod messages;
pub mod opcua;
pub mod pipeline;
pub mod plc;
pub mod reference;
pub mod rt;
pub mod source;
pub mod stages;
pub mod supervisor;
pub mod telemetry;
pub mod web;

/// The checkout unit tests run from, read when the test runs (cargo sets
/// `CARGO_MANIFEST_DIR` for test processes): a warm target directory shared
/// between clones must not point the tests at the clone that built them.
#[cfg(test)]
pub(crate) fn repo_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}
