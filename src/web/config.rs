//! `[web]` of rt-config (`--web ADDR` on `run` and `demo` sets `listen`).

use crate::camera::corner_map::CalibrationSource;
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;

/// `[web]`: where the page and `/metrics` are served, and how.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct WebConfig {
    /// e.g. "127.0.0.1:8080"; "0.0.0.0:8080" to serve the plant network.
    /// None: no web server.
    pub listen: Option<SocketAddr>,
    /// The tilt readouts' tolerance, ± degrees (green, amber, red).
    pub tolerance_deg: f64,
    /// The Edit mode token, in a file only root and the service user may
    /// read (chmod 600). None: the page is read-only.
    pub token_file: Option<PathBuf>,
    /// Read the register block back from the PLC once a second (over a
    /// second Modbus connection) to show what it holds.
    pub read_back_plc: bool,
    /// What the camera model's calibration recorded of its corners (read
    /// with the model), for the coverage map. Not a key of `[web]`.
    #[serde(skip)]
    pub calibration: CalibrationSource,
}

impl Default for WebConfig {
    fn default() -> Self {
        WebConfig {
            listen: None,
            tolerance_deg: 0.5,
            token_file: None,
            read_back_plc: true,
            calibration: CalibrationSource::BuiltIn,
        }
    }
}
