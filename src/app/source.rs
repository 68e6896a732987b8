//! The frame source and the reference keyframe rt-config names: the
//! synthetic cell, a recorded dataset replayed, or the V4L2 camera with the
//! reference made at commissioning (`[reference] file`).

use super::config::{AppConfig, SourceKind};
use crate::camera::corner_map::CalibrationSource;
use crate::camera::files::Calibration;
use crate::camera::CameraModel;
use crate::measure::reference::synthetic_reference;
use crate::reference::file::read_keyframe;
use crate::reference::ReferenceKeyframe;
use crate::source::synthetic::profile::TiltProfile;
use crate::source::synthetic::render::Renderer;
use crate::source::synthetic::{SceneConfig, SyntheticOptions, SyntheticSource};
use crate::source::v4l2::{V4l2Config, V4l2Source};
use crate::source::FrameSource;
use anyhow::{anyhow, bail, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The source, the camera model and calibration it is seen with, and the
/// reference keyframe it is measured against.
pub fn build_source(cfg: &AppConfig) -> Result<(Calibration, Box<dyn FrameSource>, ReferenceKeyframe)> {
    let vision = cfg.vision();
    match cfg.source.kind {
        SourceKind::Synthetic => {
            let calibration = cfg.calibration()?;
            let cam = calibration.model;
            let scene = SceneConfig::default();
            let renderer = Arc::new(Renderer::new(&cam, &scene));
            // The commissioned reference when one is given, else the cell's level image.
            let reference = match commissioned_reference(cfg, &cam)? {
                Some(r) => r,
                None => synthetic_reference(&renderer, &vision.orb)?,
            };
            let opts = SyntheticOptions {
                fps: cfg.source.fps,
                noise_sigma: cfg.source.noise,
                seed: cfg.source.seed,
                ..Default::default()
            };
            let src = SyntheticSource::with_renderer(renderer, profile_named(&cfg.source.profile)?, opts)
                .map_err(|e| anyhow!("{e}"))?;
            Ok((calibration, Box::new(src), reference))
        }
        SourceKind::Replay => {
            let dir = cfg.resolve(cfg.source.dir.as_ref().expect("checked at load"));
            // A recording measured against the commissioned reference, when one is given.
            let (model, src, reference) =
                super::replay::open(&dir, cfg.source.fps, cfg.source.looping, &vision.orb, |cam| {
                    commissioned_reference(cfg, cam)
                })?;
            // The dataset brings its camera model; the coverage is `camera.file`'s, if one is given.
            let coverage = CalibrationSource::of(cfg.camera.file.as_ref().map(|f| cfg.resolve(f)).as_deref());
            Ok((Calibration { model, coverage }, src, reference))
        }
        SourceKind::V4l2 => v4l2_source(cfg),
    }
}

fn profile_named(name: &str) -> Result<TiltProfile> {
    let usage = || {
        anyhow!("source.profile = {name:?}: use \"demo\", \"level\" or \"constant:X,Y\" (a platform held at tilt X, Y degrees)")
    };
    match name {
        "demo" => Ok(TiltProfile::demo()),
        "level" => Ok(TiltProfile::static_level()),
        other => {
            let (x, y) = other.strip_prefix("constant:").and_then(|xy| xy.split_once(',')).ok_or_else(usage)?;
            let (x, y): (f64, f64) = (x.trim().parse().map_err(|_| usage())?, y.trim().parse().map_err(|_| usage())?);
            if x.abs() > 15.0 || y.abs() > 15.0 {
                bail!("source.profile = {name:?}: the synthetic cell renders tilts up to 15°");
            }
            Ok(TiltProfile::constant(crate::geometry::tilt::Tilt { tilt_x_deg: x, tilt_y_deg: y, yaw_deg: 0.0 }))
        }
    }
}

/// The V4L2 source of `tiltcam run`, with the reference keyframe of
/// `[reference] file`, checked against the camera calibration.
pub fn v4l2_source(cfg: &AppConfig) -> Result<(Calibration, Box<dyn FrameSource>, ReferenceKeyframe)> {
    let calibration = cfg.calibration()?;
    let cam = calibration.model;
    let kf = commissioned_reference(cfg, &cam)?.ok_or_else(|| {
        anyhow!("source.kind = \"v4l2\" needs the level reference made at commissioning: add [reference] file = \"…/reference.tkf\" (written by `tiltcam reference`)")
    })?;
    let device = cfg.source.device.clone().unwrap_or_else(|| PathBuf::from("/dev/video0"));
    let fps = cfg.source.fps.round().max(1.0) as u32;
    let src = V4l2Source::open(&V4l2Config::new(&device, cam.width, cam.height, fps)).map_err(|e| anyhow!("{e}"))?;
    Ok((calibration, Box::new(src), kf))
}

/// `[reference] file`'s keyframe for `cam`, if the config names one.
pub fn commissioned_reference(cfg: &AppConfig, cam: &CameraModel) -> Result<Option<ReferenceKeyframe>> {
    cfg.reference.file.as_ref().map(|f| load_reference_file(cfg, &cfg.resolve(f), cam)).transpose()
}

/// The reference keyframe of `[reference] file`, checked against the camera
/// it will measure (and warned about when made with other ORB settings).
pub fn load_reference_file(cfg: &AppConfig, path: &Path, cam: &CameraModel) -> Result<ReferenceKeyframe> {
    let kff = read_keyframe(path)?;
    kff.check_camera(cam, &path.display().to_string())?;
    for d in kff.orb.differences(&cfg.orb.settings()) {
        eprintln!("tiltcam: warning: {}: made with other ORB settings ({d}); re-run `tiltcam reference --config` with this rt-config", path.display());
    }
    Ok(kff.keyframe)
}
