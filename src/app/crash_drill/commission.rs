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

/// The source line of demo.toml the drill's cell replaces.
const DEMO_SOURCE: &str = "kind = \"synthetic\"";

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
        let demo = crate::app::DEMO_CONFIG;
        if !demo.contains(DEMO_SOURCE) {
            return Err(anyhow!("rt-config/demo.toml has no `{DEMO_SOURCE}` line: update the crash drill"));
        }
        let text = demo
            .replace(DEMO_SOURCE, &format!("kind = \"replay\"\ndir = \"{}\"\nloop = true", recording.display()))
            + &format!(
                "\n[reference]\nfile = \"{}\"\n\n[control]\nsocket = \"{}\"\n",
                reference.display(),
                socket.display()
            );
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
    let (camera, _, keyframe) = crate::app::source::build_source(&uncommissioned)?;
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("{}: cannot create", d.display()))?;
    }
    let created = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let orb = cfg.vision().orb.settings();
    write_keyframe(path, &KeyframeFile { camera, orb, created, note: "crash drill commissioning".into(), keyframe })?;
    Ok(())
}
