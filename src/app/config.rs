//! rt-config: the appliance's configuration file (TOML). Every section is
//! optional except where said; unknown keys are errors, so a typo never
//! silently falls back to a default. Errors name the file, the line and the key.

use crate::camera::corner_map::CalibrationSource;
use crate::camera::files::{read_calibration, Calibration};
use crate::camera::CameraModel;
use crate::measure::chain::VisionConfig;
use crate::messages::STAGE_COUNT;
use crate::pipeline::ThreadsConfig;
use crate::plc::client::PlcClientConfig;
use crate::rt::thread::RtPolicy;
use crate::stages::Budgets;
use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AppConfig {
    pub camera: CameraSection,
    pub source: SourceSection,
    pub rt: RtSection,
    pub threads: ThreadsConfig,
    pub budgets: BudgetSection,
    /// `[alarms]`: when the rate alarms (21, 22) and the invalid streak (31) are raised.
    pub alarms: crate::supervisor::conditions::AlarmLimits,
    pub orb: crate::measure::orb::OrbConfig,
    pub matching: crate::measure::matcher::MatchConfig,
    pub pose: crate::measure::pose::PoseConfig,
    pub tracking: crate::measure::track::TrackingConfig,
    /// `[refine]`: the keyframes' sub-pixel refinement and seed (crate::measure::refine::RefineConfig).
    pub refine: crate::measure::refine::RefineConfig,
    pub direct: crate::measure::direct::DirectConfig,
    pub plc: PlcSection,
    pub reference: ReferenceSection,
    pub control: ControlSection,
    /// `[web]`: the page and `/metrics` (crate::web::WebConfig).
    pub web: crate::web::WebConfig,
    /// `[classifier]`: the classifier's cross-check, off unless `model` is given
    /// (crate::measure::classify::cross_check::CrossCheckConfig).
    pub classifier: crate::measure::classify::cross_check::CrossCheckConfig,
    /// `[opcua]`: the OPC UA server (crate::opcua::OpcuaConfig).
    pub opcua: crate::opcua::OpcuaConfig,
    /// Where the file was read from (relative paths in it are relative to its folder).
    #[serde(skip)]
    pub path: Option<PathBuf>,
}

/// `[camera]`: `model = "study"` (the study's camera, built in) or
/// `file = "camera.yaml"` (OpenCV FileStorage or ROS camera_info).
/// Neither given: the study's camera.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraSection {
    pub model: Option<String>,
    pub file: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    Synthetic,
    Replay,
    V4l2,
}

/// `[source]`: where frames come from.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SourceSection {
    pub kind: SourceKind,
    pub fps: f64,
    /// synthetic: sensor noise σ in gray levels; seed; tilt profile ("demo" | "level").
    pub noise: f64,
    pub seed: u64,
    pub profile: String,
    /// replay: a DATASET.md directory; loop at the end.
    pub dir: Option<PathBuf>,
    #[serde(rename = "loop")]
    pub looping: bool,
    /// v4l2: the device.
    pub device: Option<PathBuf>,
}

impl Default for SourceSection {
    fn default() -> Self {
        SourceSection {
            kind: SourceKind::Synthetic,
            fps: 30.0,
            noise: 2.0,
            seed: 1,
            profile: "demo".into(),
            dir: None,
            looping: true,
            device: None,
        }
    }
}

/// `[reference]`: the level reference made at commissioning by `tiltcam
/// reference` (`file = "reference.tkf"`); what a V4L2 camera is measured
/// against (the synthetic and replay sources too, when given). A live
/// re-reference writes its new level over this file (the previous one kept
/// as `reference.tkf.prev`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReferenceSection {
    pub file: Option<PathBuf>,
}

/// `[control]`: the local socket `tiltcam ctl` talks to (re-reference,
/// force a keyframe, status). None: no socket.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlSection {
    pub socket: Option<PathBuf>,
}

/// `[rt]`: what to do when the system refuses real-time requests.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RtSection {
    pub policy: RtPolicy,
    pub lock_memory: bool,
}

impl Default for RtSection {
    fn default() -> Self {
        RtSection { policy: RtPolicy::BestEffort, lock_memory: true }
    }
}

/// `[budgets]`: a frame older than `stale_after_us` (since capture) when a
/// stage receives it is dropped as stale; a measurement later than
/// `deadline_us` (capture → measured) missed its deadline.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BudgetSection {
    pub stale_after_us: u64,
    pub deadline_us: u64,
}

impl Default for BudgetSection {
    fn default() -> Self {
        let d = Budgets::default();
        BudgetSection { stale_after_us: d.stale_after_us[0], deadline_us: d.deadline_us }
    }
}

impl BudgetSection {
    pub fn budgets(&self) -> Budgets {
        Budgets { stale_after_us: [self.stale_after_us; STAGE_COUNT], deadline_us: self.deadline_us }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PlcMode {
    /// The built-in PLC simulator on loopback (demo).
    #[default]
    Simulator,
    /// tiltcam writes into the PLC's holding registers (`[plc.client]`).
    Client,
    /// No PLC link.
    Off,
}

/// `[plc]`: `mode`, and `[plc.client]` for client mode.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlcSection {
    pub mode: PlcMode,
    pub client: Option<PlcClientConfig>,
    /// Server mode (`[plc.server]`, off unless given): the PLC polls tiltcam.
    pub server: Option<crate::plc::server::PlcServerConfig>,
}

impl AppConfig {
    /// Read and check an rt-config file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the rt-config file", path.display()))?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut cfg: AppConfig = toml::from_str(text).map_err(|e| {
            // file:line: the line itself (it names the field): what is wrong.
            let at = e.span().map(|s| {
                let start = s.start.min(text.len());
                let line = text[..start].matches('\n').count() + 1;
                let shown = text.lines().nth(line - 1).map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('['));
                format!(":{line}{}", shown.map(|l| format!(": `{l}`")).unwrap_or_default())
            });
            anyhow!("{}{}: {}", path.display(), at.unwrap_or_default(), e.message())
        })?;
        cfg.path = Some(path.to_path_buf());
        cfg.check().map_err(|e| anyhow!("{}: {e}", path.display()))?;
        Ok(cfg)
    }

    fn check(&self) -> Result<()> {
        if !(self.source.fps > 0.0 && self.source.fps <= 1000.0) {
            bail!("source.fps = {}: must be between 0 and 1000", self.source.fps);
        }
        if self.plc.mode == PlcMode::Client && self.plc.client.is_none() {
            bail!("plc.mode = \"client\" needs a [plc.client] table with at least addr = \"IP:PORT\"");
        }
        match self.source.kind {
            SourceKind::Replay if self.source.dir.is_none() => {
                bail!("source.kind = \"replay\" needs source.dir = \"DATASET-DIR\"")
            }
            _ => {}
        }
        self.matching.check().map_err(|e| anyhow!("{e}"))?;
        self.tracking.check().map_err(|e| anyhow!("{e}"))?;
        self.refine.check().map_err(|e| anyhow!("{e}"))?;
        self.direct.check().map_err(|e| anyhow!("{e}"))?;
        self.alarms.check().map_err(|e| anyhow!("{e}"))?;
        self.classifier.check().map_err(|e| anyhow!("{e}"))?;
        if self.camera.model.is_some() && self.camera.file.is_some() {
            bail!("camera: give either model or file, not both");
        }
        Ok(())
    }

    /// A path from the file, relative to the file's folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        match (&self.path, p.is_relative()) {
            (Some(f), true) => f.parent().unwrap_or(Path::new(".")).join(p),
            _ => p.to_path_buf(),
        }
    }

    pub fn vision(&self) -> VisionConfig {
        VisionConfig {
            orb: self.orb.clone(),
            matching: self.matching.clone(),
            pose: self.pose.clone(),
            tracking: self.tracking.clone(),
            refine: self.refine.clone(),
            direct: self.direct.clone(),
        }
    }

    pub fn camera_model(&self) -> Result<CameraModel> {
        Ok(self.calibration()?.model)
    }

    /// The camera model and what its calibration recorded of the corners'
    /// coverage (the web page's map), from one read of `camera.file`.
    pub fn calibration(&self) -> Result<Calibration> {
        if let Some(f) = &self.camera.file {
            return Ok(read_calibration(&self.resolve(f))?);
        }
        match self.camera.model.as_deref() {
            None | Some("study") => Ok(Calibration { model: CameraModel::study(), coverage: CalibrationSource::BuiltIn }),
            Some(other) => bail!("camera.model = {other:?}: the only built-in model is \"study\"; for your camera use camera.file = \"camera.yaml\""),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // The shipped files' strictness and minimality: tests/config_docs.rs.

    #[test]
    fn a_typo_is_an_error_naming_file_line_and_key() {
        let e = AppConfig::parse("[source]\nfps = 30\nnoize = 2\n", Path::new("cell.toml")).unwrap_err().to_string();
        assert!(e.starts_with("cell.toml:3:"), "{e}");
        assert!(e.contains("noize"), "{e}");
    }

    #[test]
    fn client_mode_without_address_is_refused() {
        let e = AppConfig::parse("[plc]\nmode = \"client\"\n", Path::new("x.toml")).unwrap_err().to_string();
        assert!(e.contains("[plc.client]"), "{e}");
    }
}
