//! Every /dev/video* node with its formats, sizes and frame rates, for
//! `tiltcam check-system`.

use super::error::{io_err, open_error};
use serde::Serialize;
use std::path::{Path, PathBuf};
use v4l::video::Capture;
use v4l::Device;

#[derive(Debug, Clone, Serialize)]
pub struct DeviceInfo {
    pub path: PathBuf,
    pub card: String,
    pub driver: String,
    pub bus: String,
    /// Video capture with streaming I/O (what tiltcam needs).
    pub capture: bool,
    pub formats: Vec<FormatInfo>,
    /// Why the node could not be inspected (permission, busy, …).
    pub error: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct FormatInfo {
    pub fourcc: String,
    pub description: String,
    pub compressed: bool,
    pub emulated: bool,
    /// tiltcam can use it (GREY or YUYV).
    pub usable: bool,
    pub sizes: Vec<FrameSizeInfo>,
}

#[derive(Debug, Clone, Serialize)]
pub enum FrameSizeInfo {
    Discrete { width: u32, height: u32, fps: Vec<f64> },
    Stepwise { min_width: u32, max_width: u32, step_width: u32, min_height: u32, max_height: u32, step_height: u32 },
}

impl std::fmt::Display for FrameSizeInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameSizeInfo::Discrete { width, height, fps } => {
                write!(f, "{width}x{height}")?;
                if !fps.is_empty() {
                    let v: Vec<String> = fps.iter().map(|x| format!("{x:.0}")).collect();
                    write!(f, " @ {} fps", v.join("/"))?;
                }
                Ok(())
            }
            FrameSizeInfo::Stepwise { min_width, max_width, step_width, min_height, max_height, step_height } => {
                write!(f, "{min_width}x{min_height}..{max_width}x{max_height} step {step_width}/{step_height}")
            }
        }
    }
}

/// Every /dev/video* node with its formats, sizes and frame rates. Empty
/// when there is no camera (or no V4L2 at all).
pub fn list_devices() -> Vec<DeviceInfo> {
    let mut nodes: Vec<PathBuf> = match std::fs::read_dir("/dev") {
        Ok(rd) => rd
            .flatten()
            .filter(|e| e.file_name().to_str().is_some_and(|n| n.starts_with("video")))
            .map(|e| e.path())
            .collect(),
        Err(_) => return Vec::new(),
    };
    nodes.sort();
    nodes
        .into_iter()
        .map(|p| {
            std::panic::catch_unwind(|| inspect(&p)).unwrap_or_else(|_| DeviceInfo {
                path: p.clone(),
                card: String::new(),
                driver: String::new(),
                bus: String::new(),
                capture: false,
                formats: Vec::new(),
                error: Some("the v4l crate could not represent what the driver reported".into()),
            })
        })
        .collect()
}

fn inspect(path: &Path) -> DeviceInfo {
    let p = path.display().to_string();
    let mut info = DeviceInfo {
        path: path.to_path_buf(),
        card: String::new(),
        driver: String::new(),
        bus: String::new(),
        capture: false,
        formats: Vec::new(),
        error: None,
    };
    let dev = match Device::with_path(path) {
        Ok(d) => d,
        Err(e) => {
            info.error = Some(open_error(&p, e).to_string());
            return info;
        }
    };
    match dev.query_caps() {
        Ok(c) => {
            info.capture =
                c.capabilities.contains(v4l::capability::Flags::VIDEO_CAPTURE | v4l::capability::Flags::STREAMING);
            info.card = c.card;
            info.driver = c.driver;
            info.bus = c.bus;
        }
        Err(e) => {
            info.error = Some(io_err(&p, "VIDIOC_QUERYCAP", e).to_string());
            return info;
        }
    }
    if !info.capture {
        return info;
    }
    for d in dev.enum_formats().unwrap_or_default() {
        let mut sizes = Vec::new();
        for s in dev.enum_framesizes(d.fourcc).unwrap_or_default() {
            match s.size {
                v4l::framesize::FrameSizeEnum::Discrete(ds) => {
                    let fps = dev
                        .enum_frameintervals(d.fourcc, ds.width, ds.height)
                        .unwrap_or_default()
                        .into_iter()
                        .filter_map(|fi| match fi.interval {
                            v4l::frameinterval::FrameIntervalEnum::Discrete(fr) if fr.numerator > 0 => {
                                Some(fr.denominator as f64 / fr.numerator as f64)
                            }
                            _ => None,
                        })
                        .collect();
                    sizes.push(FrameSizeInfo::Discrete { width: ds.width, height: ds.height, fps });
                }
                v4l::framesize::FrameSizeEnum::Stepwise(sw) => sizes.push(FrameSizeInfo::Stepwise {
                    min_width: sw.min_width,
                    max_width: sw.max_width,
                    step_width: sw.step_width,
                    min_height: sw.min_height,
                    max_height: sw.max_height,
                    step_height: sw.step_height,
                }),
            }
        }
        let r = d.fourcc.repr;
        info.formats.push(FormatInfo {
            fourcc: d.fourcc.to_string(),
            description: d.description.clone(),
            compressed: d.flags.contains(v4l::format::description::Flags::COMPRESSED),
            emulated: d.flags.contains(v4l::format::description::Flags::EMULATED),
            usable: &r == b"GREY" || &r == b"YUYV",
            sizes,
        });
    }
    info
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn list_devices_is_empty_without_cameras() {
        let has_nodes = std::fs::read_dir("/dev")
            .map(|rd| rd.flatten().any(|e| e.file_name().to_string_lossy().starts_with("video")))
            .unwrap_or(false);
        let list = list_devices();
        if !has_nodes {
            assert!(list.is_empty());
        }
        assert_eq!(
            FrameSizeInfo::Discrete { width: 640, height: 480, fps: vec![30.0, 60.0] }.to_string(),
            "640x480 @ 30/60 fps"
        );
    }
}
