//! The plant's view of a running appliance, over HTTP: the commissioning
//! and monitoring page (`routes.rs`, its assets in `assets/`), its live
//! image (`render.rs`), live state (`status.rs`) and actions behind a write
//! lock (`actions.rs`), what the PLC holds (`readback.rs`), and `/metrics`
//! for the fleet's Prometheus (`metrics.rs`).
//!
//! Everything here runs on one thread of its own (`server.rs`), at normal
//! priority and off the cores the stages are pinned to, with a tokio
//! current-thread runtime. It only reads what the appliance shares
//! lock-free (atomics, latest-value slots, the live histograms); the only
//! work a stage does for it is one atomic load per frame, and while a
//! browser watches the live image, a copy of at most 10 frames a second
//! into a pre-allocated slot. Drawing and JPEG encoding happen here.

pub mod actions;
pub mod alarms;
pub mod config;
pub mod coverage;
pub mod error;
pub mod metrics;
pub mod readback;
pub mod render;
mod routes;
pub mod server;
pub mod status;
pub mod view;

pub use config::WebConfig;
pub use server::WebServer;
pub use view::ApplianceView;
