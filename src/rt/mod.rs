//! Real-time plumbing: clock, threads, channels, latest-value handoffs, whole-file writes,
//! an error chain on one line.
pub mod channel;
pub mod clock;
pub mod cut_nodes;
pub mod cut_services;
pub mod error_chain;
pub mod files;
pub mod handoff;
pub mod latest;
pub mod memory;
pub mod notify;
pub mod opencv;
pub mod stale_nodes;
pub mod thread;
pub mod triple;
