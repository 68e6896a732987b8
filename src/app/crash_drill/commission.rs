//! The drill's cell under the staging root, as an install and a
//! commissioning leave it: the unit's `--config` file, a recording of the
//! cell's camera replayed in a loop as its source (a camera opens in
//! milliseconds; the synthetic cell would spend its start rendering its
//! scene), its reference and control socket where the plant cell keeps
//! them, and the commissioned reference keyframe. An existing config or
//! reference is kept (a drill may be run again on the same root, or on a
//! cell's own config).

use super::unit::UnitMirror;
use crate::app::config::AppConfig;
use crate::dataset::{write_synthetic_dataset, SynthKind, SynthOptions};
use crate::reference::file::{write_keyframe, KeyframeFile};
use anyhow::{anyhow, Context, Result};
use std::path::{Path, PathBuf};

pub struct Cell {
    pub reference: PathBuf,
    pub control_socket: PathBuf,
}

pub fn prepare_cell(unit: &UnitMirror) -> Result<Cell> {
    let config = unit.option("--config").ok_or_else(|| anyhow!("tiltcam.service: ExecStart has no --config"))?;
    if !config.exists() {
        let reference = unit.state_dir.join("reference/reference.tkf");
        let socket = unit.runtime_dir.join("control.sock");
        let recording = unit.config_dir.join("recording");
        // One frame of the platform held still, replayed: a re-reference
        // makes it the level and every later measurement stays in range,
        // whichever kill came before.
        if !recording.join("truth.csv").exists() {
            let o = SynthOptions { count: Some(1), seed: 17, progress: false, ..SynthOptions::default() };
            write_synthetic_dataset(&recording, SynthKind::Continuous, &o)?;
        }
        // demo.toml's threads, with the recording as its source and the plant's paths.
        let mut table: toml::Table = toml::from_str(crate::app::DEMO_CONFIG).context("rt-config/demo.toml")?;
        let mut source = toml::Table::new();
        source.insert("kind".into(), "replay".into());
        source.insert("dir".into(), recording.display().to_string().into());
        source.insert("loop".into(), true.into());
        let mut reference_table = toml::Table::new();
        reference_table.insert("file".into(), reference.display().to_string().into());
        let mut control = toml::Table::new();
        control.insert("socket".into(), socket.display().to_string().into());
        for (key, value) in [("source", source), ("reference", reference_table), ("control", control)] {
            if table.insert(key.into(), value.into()).is_some() {
                return Err(anyhow!(
                    "rt-config/demo.toml sets [{key}], which the crash drill writes itself: update the crash drill"
                ));
            }
        }
        let text = toml::to_string(&table).context("the drill's cell config")?;
        if let Some(d) = config.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("{}: cannot create", d.display()))?;
        }
        crate::rt::files::write_atomic(&config, text.as_bytes())
            .with_context(|| format!("{}: cannot write the drill's cell config", config.display()))?;
    }
    let cfg = AppConfig::load(&config)?;
    let reference =
        cfg.reference.file.as_ref().map(|f| cfg.resolve(f)).ok_or_else(|| {
            anyhow!("{}: the drill needs [reference] file (a re-reference writes it)", config.display())
        })?;
    let control_socket = cfg
        .control
        .socket
        .as_ref()
        .map(|f| cfg.resolve(f))
        .ok_or_else(|| anyhow!("{}: the drill needs [control] socket", config.display()))?;
    if !reference.exists() {
        commission(&cfg, &reference)?;
    }
    Ok(Cell { reference, control_socket })
}

/// The level reference of the cell's source, as `tiltcam reference` would save it.
fn commission(cfg: &AppConfig, path: &Path) -> Result<()> {
    let mut uncommissioned = cfg.clone();
    uncommissioned.reference.file = None;
    let (calibration, _, keyframe) = crate::app::source::build_source(&uncommissioned)?;
    let camera = calibration.model;
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("{}: cannot create", d.display()))?;
    }
    let created = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let orb = cfg.vision().orb.settings();
    write_keyframe(path, &KeyframeFile { camera, orb, created, note: "crash drill commissioning".into(), keyframe })?;
    Ok(())
}
