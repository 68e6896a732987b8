//! The same measurements as the Modbus link, over OPC UA: a typed,
//! self-describing server any plant client (an S7-1500, a SCADA system, a
//! historian) can browse, with engineering units, ranges, quality and
//! timestamps (docs/opcua.md).
//!
//! - `config.rs`: `[opcua]` of rt-config (`--opcua URL`);
//! - `model.rs`: the address space: the `Tiltcam` object, its variables and methods;
//! - `quality.rs`: StatusCode and DeviceHealth from the measurement and the alarms;
//! - `events.rs`: an OPC UA event per alarm raised and cleared;
//! - `users.rs`: the users file and who may call the methods;
//! - `certificate.rs`: the server's certificate, made at install (`tiltcam opcua-cert`);
//! - `server.rs`: the server's thread and the publisher.
//!
//! It runs on threads of its own at normal priority, off the cores the
//! stages are pinned to, and only reads what the appliance shares: the pose
//! stage's latest-value slot (the one the Modbus writer reads) and the
//! supervisor's alarm. No stage does anything for it.

pub mod certificate;
pub mod config;
pub mod error;
pub mod events;
pub mod model;
pub mod quality;
pub mod server;
pub mod users;

pub use config::OpcuaConfig;
pub use server::{Command, CommandRunner, OpcuaInputs, OpcuaServer, OpcuaStats};
